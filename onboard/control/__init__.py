"""onboard/control."""
