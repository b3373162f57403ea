"""Errors of the RPLIDAR client.

Every one derives from :class:`LidarError`, itself a :class:`drivers.base.DriverError`; a lost port
is a :class:`drivers.base.LinkLostError` (the driver contract, ``drivers.base``).
"""

from __future__ import annotations

from drivers.base import DriverError, LinkLostError

__all__ = ["LidarError", "LidarHealthError", "LidarPortLostError", "LidarProtocolError", "LidarTimeoutError"]


class LidarError(DriverError):
    """Base of every error the RPLIDAR client raises."""


class LidarProtocolError(LidarError):
    """Bytes that are not a valid RPLIDAR layout (descriptor, payload or node), or an answer of the
    wrong type or length for the request."""


class LidarTimeoutError(LidarError):
    """The device did not answer (a descriptor, a payload, or scans) within the timeout."""


class LidarHealthError(LidarError):
    """The device reports an error status in GET_HEALTH (protection stop); ``.error_code`` is its code."""

    def __init__(self, error_code: int, detail: str = "") -> None:
        self.error_code = int(error_code)
        message = f"device health is ERROR (error code 0x{self.error_code:04X})"
        super().__init__(f"{detail}: {message}" if detail else message)


class LidarPortLostError(LidarError, LinkLostError):
    """The serial port is gone (unplugged, hung up, I/O error): reopen it or go safe."""
