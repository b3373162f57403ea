"""The small core below ``drivers/`` and ``onboard/`` (and the simulators): the injectable clock,
structured logging and JSON helpers. It imports nothing of the project."""
