"""Simulated devices that speak the real wire protocols, backed by pybullet worlds."""
