"""Package data of `jetbridge deploy` (onboard.commands.deploy)."""
