"""Robot- and sensor-facing drivers and their wire protocols (no simulation, no torch)."""
