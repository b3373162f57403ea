"""Errors of the CAN motor-controller layer (ODrive CANSimple 0.6).

Every one derives from :class:`CanMotorError`, itself a :class:`drivers.base.DriverError`; a bus
that cannot be reached or fails, and an axis whose heartbeat stopped, are
:class:`drivers.base.LinkLostError` (the driver contract, ``drivers.base``).
"""

from __future__ import annotations

from drivers.base import DriverError, LinkLostError


class CanMotorError(DriverError):
    """Base of every error the CAN motor-controller code raises."""


class ProtocolError(CanMotorError, ValueError):
    """A frame (or a message to encode) that is not valid CANSimple 0.6; the message says why."""


class BusLostError(CanMotorError, LinkLostError):
    """The CAN bus or its adapter is gone: it cannot be opened, or a frame cannot be sent on it."""


class BusOpenError(BusLostError):
    """The python-can interface or channel could not be opened."""


class BusSendError(BusLostError):
    """A frame could not be sent on the bus."""


class AxisLostError(CanMotorError, LinkLostError):
    """An axis is silent: no heartbeat within ``heartbeat_lost_periods`` heartbeat periods."""


class NodeNotFoundError(CanMotorError):
    """No heartbeat from a node within the bring-up timeout."""


class BringUpError(CanMotorError):
    """An axis could not be brought up (errors that do not clear, closed loop not confirmed)."""


class RequestTimeoutError(CanMotorError):
    """No answer to an RTR request within its timeout."""


class StateNotConfirmedError(CanMotorError):
    """A requested axis state was not confirmed by a later heartbeat within its timeout."""


class ClientClosedError(CanMotorError):
    """An operation on a client that is not open."""


__all__ = [
    "AxisLostError",
    "BringUpError",
    "BusLostError",
    "BusOpenError",
    "BusSendError",
    "CanMotorError",
    "ClientClosedError",
    "NodeNotFoundError",
    "ProtocolError",
    "RequestTimeoutError",
    "StateNotConfirmedError",
]
