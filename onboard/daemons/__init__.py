"""onboard/daemons."""
