"""onboard/navigation."""
