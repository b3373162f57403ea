"""The HIL matrices that ship with the project (``quick.toml``, ``full.toml``), read by ``hil.matrix``."""
