"""Robot- and sensor-facing drivers and their wire protocols (no simulation, no torch).

Every driver follows the one contract of :mod:`drivers.base`: its errors derive from
``DriverError`` (a lost link is a ``LinkLostError``) and its client is a ``DriverClient``
(``open()`` returns the client, ``close()``, ``is_open``, context manager).
"""

from drivers.base import DriverClient, DriverError, LinkLostError

__all__ = ["DriverClient", "DriverError", "LinkLostError"]
