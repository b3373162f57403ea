"""Errors of the MAVLink link, each saying what went wrong in terms of the protocol.

Every one derives from :class:`MavlinkError`, itself a :class:`drivers.base.DriverError`; a link that
is gone (the autopilot silent past the link timeout, never heard at all, or the socket or serial
port failing) is a :class:`drivers.base.LinkLostError` (the driver contract, ``drivers.base``).
"""

from __future__ import annotations

from drivers import base


class MavlinkError(base.DriverError):
    """Base class of every MAVLink link error."""


class NotOpenError(MavlinkError):
    """An operation on a client that is not open (call ``open()`` first)."""


class LinkLostError(MavlinkError, base.LinkLostError):
    """The autopilot went silent: no message of any kind within the link timeout (about 3 s)."""


class ConnectionLostError(LinkLostError):
    """The connection itself failed: the endpoint cannot be opened, or its socket or serial port is gone."""


class AutopilotNotFoundError(LinkLostError):
    """No autopilot heartbeat arrived within the wait (the endpoint answers nothing)."""


class CommandError(MavlinkError):
    """A COMMAND_LONG that did not succeed; ``command`` and ``result`` are MAVLink ids (result None: no ACK)."""

    def __init__(self, message: str, command: int, result: int | None) -> None:
        super().__init__(message)
        self.command = command
        self.result = result


class CommandTimeoutError(CommandError):
    """No COMMAND_ACK after every retry."""


class CommandDeniedError(CommandError):
    """The autopilot answered DENIED, TEMPORARILY_REJECTED or FAILED."""


class CommandUnsupportedError(CommandError):
    """The autopilot does not know the command (UNSUPPORTED)."""


class ParameterError(MavlinkError):
    """A parameter the autopilot did not confirm (no PARAM_VALUE, or a different value kept)."""


class SigningKeyError(MavlinkError):
    """The signing key file is missing, malformed or readable by others."""
