"""Errors of the OpenCR client: communication results, device error bytes, identity, lost port.

Every one derives from :class:`OpenCRError`, itself a :class:`drivers.base.DriverError`; a lost port
is a :class:`drivers.base.LinkLostError` (the driver contract, ``drivers.base``).
"""

from __future__ import annotations

from dynamixel_sdk import (
    COMM_NOT_AVAILABLE,
    COMM_PORT_BUSY,
    COMM_RX_CORRUPT,
    COMM_RX_FAIL,
    COMM_RX_TIMEOUT,
    COMM_RX_WAITING,
    COMM_SUCCESS,
    COMM_TX_ERROR,
    COMM_TX_FAIL,
)

from drivers.base import DriverError, LinkLostError

#: dynamixel-sdk COMM_* result code → (name, meaning).
COMM_RESULTS: dict[int, tuple[str, str]] = {
    COMM_SUCCESS: ("COMM_SUCCESS", "communication succeeded"),
    COMM_PORT_BUSY: ("COMM_PORT_BUSY", "port busy: another transaction is in progress"),
    COMM_TX_FAIL: ("COMM_TX_FAIL", "failed to transmit the instruction packet"),
    COMM_RX_FAIL: ("COMM_RX_FAIL", "failed to receive the status packet"),
    COMM_TX_ERROR: ("COMM_TX_ERROR", "incorrect instruction packet"),
    COMM_RX_WAITING: ("COMM_RX_WAITING", "still receiving the status packet"),
    COMM_RX_TIMEOUT: ("COMM_RX_TIMEOUT", "timeout: no status packet from the device"),
    COMM_RX_CORRUPT: ("COMM_RX_CORRUPT", "corrupt status packet (bad header, length or CRC)"),
    COMM_NOT_AVAILABLE: ("COMM_NOT_AVAILABLE", "function not available in this protocol"),
}

#: Status-packet error byte: bit 7 is the hardware alert; the low 7 bits hold one error number.
HARDWARE_ALERT_BIT = 0x80
DEVICE_ERRORS: dict[int, str] = {
    1: "result fail (the instruction could not be processed)",
    2: "instruction error (undefined or wrong instruction)",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error (address not readable/writable)",
}


class OpenCRError(DriverError):
    """Base of every error the OpenCR client raises."""


class CommError(OpenCRError):
    """A transaction failed at the communication level; ``.result`` is the SDK's COMM_* code."""

    def __init__(self, result: int, detail: str = "") -> None:
        self.result = result
        name, meaning = COMM_RESULTS.get(result, (f"COMM_{result}", "unknown communication result"))
        self.name = name
        message = f"{name} ({result}): {meaning}"
        super().__init__(f"{detail}: {message}" if detail else message)

    @property
    def is_timeout(self) -> bool:
        """True when the device did not answer at all."""
        return self.result == COMM_RX_TIMEOUT


def describe_error_byte(error_byte: int) -> str:
    """Readable names of what a status packet's error byte reports ("no error" for 0)."""
    parts = []
    number = error_byte & ~HARDWARE_ALERT_BIT & 0xFF
    if number:
        parts.append(DEVICE_ERRORS.get(number, f"unknown error {number}"))
    if error_byte & HARDWARE_ALERT_BIT:
        parts.append("hardware alert (check device_status)")
    return ", ".join(parts) if parts else "no error"


class DeviceError(OpenCRError):
    """The device answered with a non-zero error number in its status packet."""

    def __init__(self, error_byte: int, detail: str = "") -> None:
        self.error_byte = error_byte & 0xFF
        self.error_number = self.error_byte & ~HARDWARE_ALERT_BIT
        self.hardware_alert = bool(self.error_byte & HARDWARE_ALERT_BIT)
        self.description = describe_error_byte(self.error_byte)
        message = f"device error 0x{self.error_byte:02X}: {self.description}"
        super().__init__(f"{detail}: {message}" if detail else message)


class IdentityError(OpenCRError):
    """The device is not an MWOR OpenCR table (model number, model_information or firmware)."""


class PortLostError(OpenCRError, LinkLostError):
    """The serial port is gone (unplugged, hung up, I/O error); call ``reopen()``."""
