"""The shipped example configurations, installed by `jetbridge deploy` (the same files as docs/examples)."""
