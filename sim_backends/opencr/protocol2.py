"""DYNAMIXEL Protocol 2.0 framing, device side: CRC, byte stuffing, packet builders, parser.

Wire format (DESIGN.md, "OpenCR (MWOR base)")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | params ... | CRC_L CRC_H

LEN counts INST, the (stuffed) params and the two CRC bytes. Byte stuffing covers the body
after ID and LEN (INST and params, and so a status packet's error byte): every ``FF FF FD``
there gets an extra ``FD``, so a stuffed body never holds ``FF FF FD 00``. LEN and the CRC are
computed over the stuffed bytes that go on the wire; the CRC spans header .. last param.

Nothing here knows the control table; :mod:`sim_backends.opencr.device` does.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE

# Instructions.
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93

# Status error byte (bit 7 = hardware alert; low 7 bits = one of these).
ERR_NONE = 0x00
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_HARDWARE_ALERT = 0x80

#: Largest LEN the parser accepts (bytes); dynamixel-sdk's own limit is 1024.
DEFAULT_MAX_LENGTH = 1024
#: A partial packet whose bytes stop arriving for longer than this (s) is dropped.
DEFAULT_INTERBYTE_TIMEOUT_S = 0.1

_STUFF_PATTERN = b"\xff\xff\xfd"
_STUFF_BYTE = 0xFD


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS of ``data`` (poly 0x8005, init ``crc`` = 0, not reflected, no xor-out)."""
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ byte) & 0xFF]
    return crc


def add_stuffing(body: bytes | bytearray) -> bytes:
    """``body`` with an extra ``FD`` after every ``FF FF FD`` (matched on the unstuffed bytes)."""
    if _STUFF_PATTERN not in body:
        return bytes(body)
    out = bytearray()
    for i, byte in enumerate(body):
        out.append(byte)
        if byte == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(_STUFF_BYTE)
    return bytes(out)


def remove_stuffing(body: bytes | bytearray) -> bytes:
    """Inverse of :func:`add_stuffing`: drops the ``FD`` that follows each ``FF FF FD``.

    Lenient on malformed input (an ``FF FF FD`` not followed by ``FD`` is kept as it is);
    never raises.
    """
    if _STUFF_PATTERN not in body:
        return bytes(body)
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        byte = body[i]
        out.append(byte)
        i += 1
        if (
            byte == 0xFD
            and len(out) >= 3
            and out[-2] == 0xFF
            and out[-3] == 0xFF
            and i < n
            and body[i] == _STUFF_BYTE
        ):
            i += 1  # the stuffing byte
    return bytes(out)


def build_packet(device_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """A complete, stuffed Protocol 2.0 packet; ValueError on an ID/instruction out of 0..255
    or a packet longer than :data:`DEFAULT_MAX_LENGTH`."""
    if not 0 <= device_id <= 0xFF or not 0 <= instruction <= 0xFF:
        raise ValueError(f"device_id and instruction must be bytes, got {device_id}, {instruction}")
    body = add_stuffing(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    if length > DEFAULT_MAX_LENGTH:
        raise ValueError(f"packet LEN {length} exceeds {DEFAULT_MAX_LENGTH}")
    frame = HEADER + bytes([device_id, length & 0xFF, length >> 8]) + body
    crc = crc16(frame)
    return frame + bytes([crc & 0xFF, crc >> 8])


def build_status(device_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet (instruction 0x55): ``error`` byte, then ``params``."""
    if not 0 <= error <= 0xFF:
        raise ValueError(f"error must be a byte, got {error}")
    return build_packet(device_id, INST_STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True, slots=True)
class ParseEvent:
    """One framed packet. ``crc_ok`` False: the CRC did not match, so ``device_id``,
    ``instruction`` and ``params`` are what the bytes said, not to be trusted or acted on.
    ``params`` are unstuffed; ``raw`` is the packet as received (stuffed, with CRC)."""

    device_id: int
    instruction: int
    params: bytes
    crc_ok: bool
    raw: bytes


class PacketParser:
    """Streaming Protocol 2.0 framer; :meth:`feed` never raises and always regains sync.

    Resynchronisation rules: bytes before a header ``FF FF FD 00`` are garbage; a LEN below 3
    or above ``max_length`` rejects the header (the scan restarts one byte later); a header
    inside a candidate's body (impossible in a correctly stuffed packet) abandons the
    candidate at once; a CRC mismatch reports a ``crc_ok=False`` event and restarts the scan
    one byte after that header; a partial packet is dropped when ``now`` advanced more than
    ``timeout`` s past its last byte (only when the caller passes ``now``).
    """

    def __init__(
        self, max_length: int = DEFAULT_MAX_LENGTH, timeout: float = DEFAULT_INTERBYTE_TIMEOUT_S
    ) -> None:
        self.max_length = max(3, int(max_length))
        self.timeout = float(timeout)
        self._buf = bytearray()
        self._last_rx: float | None = None
        #: Counters: valid packets, CRC mismatches, bytes not part of a valid packet,
        #: headers rejected for their LEN, candidates abandoned (embedded header / timeout).
        self.packets = 0
        self.crc_errors = 0
        self.garbage_bytes = 0
        self.bad_lengths = 0
        self.abandoned = 0
        self.timeouts = 0

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial packet (counted as garbage)."""
        self._discard(len(self._buf))

    def feed(self, data: bytes | bytearray | memoryview, now: float | None = None) -> list[ParseEvent]:
        """Add received bytes; returns the packets completed by them, in order.

        ``now`` (s, any monotonic clock) enables the inter-byte timeout.
        """
        if now is not None:
            if self._buf and self._last_rx is not None and now - self._last_rx > self.timeout:
                self.timeouts += 1
                self.abandoned += 1
                self._discard(len(self._buf))
            if data:
                self._last_rx = now
        if data:
            self._buf += data
        events: list[ParseEvent] = []
        self._scan(events)
        return events

    def _discard(self, count: int) -> None:
        if count > 0:
            del self._buf[:count]
            self.garbage_bytes += count

    def _scan(self, events: list[ParseEvent]) -> None:
        buf = self._buf
        while buf:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a tail that may be the beginning of a header.
                keep = 0
                for k in (3, 2, 1):
                    if buf.endswith(HEADER[:k]):
                        keep = k
                        break
                self._discard(len(buf) - keep)
                return
            self._discard(start)
            if len(buf) < 7:
                return
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > self.max_length:
                self.bad_lengths += 1
                self._discard(1)
                continue
            crc_at = 5 + length  # index of CRC_L; the body is buf[7:crc_at]
            inner = buf.find(HEADER, 7, min(len(buf), crc_at + 1))
            if inner >= 0:
                self.abandoned += 1
                self._discard(inner)
                continue
            total = crc_at + 2
            if len(buf) < total:
                return
            raw = bytes(buf[:total])
            crc_ok = crc16(memoryview(raw)[:crc_at]) == (raw[crc_at] | (raw[crc_at + 1] << 8))
            body = remove_stuffing(raw[7:crc_at])
            event = ParseEvent(raw[4], body[0] if body else -1, body[1:], crc_ok, raw)
            events.append(event)
            if crc_ok:
                self.packets += 1
                del buf[:total]
            else:
                self.crc_errors += 1
                self._discard(1)
