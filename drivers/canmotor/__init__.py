"""CAN motor controllers of the spherical robot: ODrive CANSimple, firmware 0.6 layout.

The protocol is data: ``odrive_cansimple_0_6.dbc`` (the project's own DBC, messages defined
for node 0; the codec adds ``node_id << 5``), loaded with cantools by :mod:`.protocol`. The host
client (:mod:`.client`) follows the driver contract of :mod:`drivers.base`; its errors
(:mod:`.errors`) derive from ``DriverError``, a lost bus or axis from ``LinkLostError``.
"""

from drivers.canmotor.errors import AxisLostError, BusLostError, CanMotorError, ProtocolError
from drivers.canmotor.protocol import (
    AxisError,
    AxisState,
    ControlMode,
    DecodedFrame,
    InputMode,
    ProcedureResult,
    RebootAction,
    decode,
    describe_axis_error,
    encode,
    from_message,
    rtr_request,
    to_message,
)

__all__ = [
    "AxisError",
    "AxisLostError",
    "AxisState",
    "BusLostError",
    "CanMotorError",
    "ControlMode",
    "DecodedFrame",
    "InputMode",
    "ProcedureResult",
    "ProtocolError",
    "RebootAction",
    "decode",
    "describe_axis_error",
    "encode",
    "from_message",
    "rtr_request",
    "to_message",
]
