"""A dynamixel-sdk port that blocks on the serial fd instead of busy-polling.

dynamixel-sdk 4.1 opens pyserial with ``timeout=0`` and its ``rxPacket`` loop calls
``readPort`` until the packet deadline, so a transaction waiting for a status packet burns a
core. ``BlockingPortHandler.readPort`` waits in ``select()`` until bytes arrive or the packet
deadline (``packet_start_time + packet_timeout``, ms) passes; packet building, CRC and parsing
stay the SDK's (``PacketHandler(2.0)``).

``StuffingPacketHandler`` fixes one SDK 4.1 bug: ``txPacket`` discards the list returned by
``addStuffing``, so an instruction whose body holds ``FF FF FD`` goes out unstuffed.
"""

from __future__ import annotations

import select
import time

import serial
from dynamixel_sdk import PortHandler, Protocol2PacketHandler

#: Slack added to a select() wait (s) so that it ends just past the SDK's deadline.
_DEADLINE_SLACK_S = 0.0002


class BlockingPortHandler(PortHandler):
    """``PortHandler`` whose reads block (bounded) and whose clock is monotonic.

    ``response_timeout_s`` replaces the SDK's fixed 34 ms allowance for the device's answer
    (the transmit time of the expected bytes is still added); ``None`` keeps the SDK's.
    ``write_timeout_s`` bounds a write to a port nobody drains. A transaction never reads
    past ``hard_deadline_factor`` × its packet timeout, even if a device keeps streaming
    packets addressed to another ID.
    """

    def __init__(
        self,
        port_name: str,
        *,
        response_timeout_s: float | None = None,
        write_timeout_s: float = 0.1,
        hard_deadline_factor: float = 2.0,
    ) -> None:
        super().__init__(port_name)
        self.response_timeout_s = response_timeout_s
        self.write_timeout_s = write_timeout_s
        self.hard_deadline_factor = hard_deadline_factor
        self.hard_deadline_ms = 0.0

    # --- SDK overrides -------------------------------------------------------------------
    def getCurrentTime(self) -> float:  # noqa: N802 (SDK name)
        """Monotonic time in ms (the SDK uses wall time, which can jump)."""
        return time.monotonic() * 1000.0

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
        """Start the packet deadline: transmit time of ``packet_length`` bytes + response allowance (ms)."""
        if self.response_timeout_s is None:
            super().setPacketTimeout(packet_length)
        else:
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + self.response_timeout_s * 1000.0
        self.hard_deadline_ms = self.packet_start_time + self.hard_deadline_factor * self.packet_timeout

    def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802 (SDK name)
        """Start a packet deadline of ``msec`` ms."""
        super().setPacketTimeoutMillis(msec)
        self.hard_deadline_ms = self.packet_start_time + self.hard_deadline_factor * self.packet_timeout

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
        """Open the serial port as the SDK does, plus a bounded write timeout."""
        ok = bool(super().setupPort(cflag_baud))
        self.ser.write_timeout = self.write_timeout_s
        return ok

    def writePort(self, packet: list[int] | bytes) -> int:  # noqa: N802 (SDK name)
        """Write ``packet``; a write timeout reports 0 bytes written (the SDK's COMM_TX_FAIL)."""
        try:
            return int(self.ser.write(packet))
        except serial.SerialTimeoutException:
            return 0

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
        """Up to ``length`` bytes: what is buffered, else waits until bytes arrive or the deadline.

        Returns ``b""`` at the deadline; raises ``serial.SerialException`` (an ``OSError``)
        when the port is gone (hang-up or I/O error).
        """
        if length <= 0:
            return b""
        now = self.getCurrentTime()
        if now >= self.hard_deadline_ms:
            return b""
        deadline = min(self.packet_start_time + self.packet_timeout, self.hard_deadline_ms)
        wait_s = max(0.0, (deadline - now) / 1000.0) + _DEADLINE_SLACK_S
        ready, _, _ = select.select([self.ser.fd], [], [], wait_s)
        if not ready:
            return b""
        # Non-blocking (timeout=0): one os.read of what is there; b"" on readiness without
        # data makes pyserial raise SerialException, which is what a hung-up port does.
        return bytes(self.ser.read(length))


class StuffingPacketHandler(Protocol2PacketHandler):
    """``Protocol2PacketHandler`` whose ``addStuffing`` works in place, as ``txPacket`` expects."""

    def addStuffing(self, packet: list[int]) -> list[int]:  # noqa: N802 (SDK name)
        """Stuff ``packet`` in place (``FF FF FD`` → ``FF FF FD FD`` in the body, LEN updated)."""
        stuffed = super().addStuffing(list(packet))
        packet[:] = stuffed
        return packet
