"""onboard/perception."""
