"""OpenCR (MWOR base) driver: DYNAMIXEL Protocol 2.0 client on dynamixel-sdk (ID 200, 1 Mbaud)."""

from drivers.opencr.client import (
    BatteryState,
    DeviceIdentity,
    ImuState,
    OpenCRClient,
    OpenCRState,
    TransactionStats,
    WheelState,
    decode_state,
)
from drivers.opencr.errors import (
    CommError,
    DeviceError,
    IdentityError,
    OpenCRError,
    PortLostError,
    describe_error_byte,
)
from drivers.opencr.port import BlockingPortHandler, StuffingPacketHandler

__all__ = [
    "BatteryState",
    "BlockingPortHandler",
    "CommError",
    "DeviceError",
    "DeviceIdentity",
    "IdentityError",
    "ImuState",
    "OpenCRClient",
    "OpenCRError",
    "OpenCRState",
    "PortLostError",
    "StuffingPacketHandler",
    "TransactionStats",
    "WheelState",
    "decode_state",
    "describe_error_byte",
]
