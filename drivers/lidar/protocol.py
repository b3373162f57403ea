"""The Slamtec RPLIDAR A1/A2 serial protocol: requests, response descriptors, payloads, scan nodes.

Byte layouts (Slamtec's protocol document; all multi-byte fields little-endian):

* Request: ``A5 CMD`` (no payload), or ``A5 CMD LEN payload… CHK`` with CHK the XOR of every
  byte before it (``A5`` included). Commands with bit 7 set carry a payload.
* Response descriptor, 7 bytes: ``A5 5A``, a u32 whose low 30 bits are the response length and
  top 2 bits the send mode (0 single response, 1 multiple responses), then the data type byte.
* GET_INFO (type 0x04, 20 bytes): model, firmware minor, firmware major, hardware, 16-byte serial.
* GET_HEALTH (type 0x06, 3 bytes): status (0 good, 1 warning, 2 error), u16 error code.
* SCAN/FORCE_SCAN (type 0x81, 5-byte nodes, multiple mode): byte 0 = quality << 2 | (not S) << 1 | S
  (S = 1 on the first node of a revolution); byte 1 = (angle_q6 & 0x7F) << 1 | C with the check bit
  C = 1; byte 2 = angle_q6 >> 7; bytes 3–4 = distance_q2. Angle = angle_q6 / 64 degrees, clockwise
  seen from above; distance = distance_q2 / 4 mm; distance 0 means no return.

Everything here is pure: encoders build the bytes a device sends, decoders check and parse them and
raise :class:`~drivers.lidar.errors.LidarProtocolError` on anything that is not a valid layout.
:class:`NodeStreamDecoder` turns a byte stream of scan nodes, cut into arbitrary chunks, into nodes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from drivers.lidar.errors import LidarProtocolError

__all__ = [
    "DEFAULT_MOTOR_PWM",
    "DESCRIPTOR_LEN",
    "HEALTH_LEN",
    "INFO_LEN",
    "MAX_ANGLE_Q6",
    "MAX_MOTOR_PWM",
    "NODE_LEN",
    "SYNC",
    "SYNC2",
    "Command",
    "DataType",
    "DecodedNodes",
    "DeviceHealth",
    "DeviceInfo",
    "HealthStatus",
    "NodeStreamDecoder",
    "ResponseDescriptor",
    "ScanNode",
    "build_request",
    "checksum",
    "decode_descriptor",
    "decode_health",
    "decode_info",
    "decode_node",
    "encode_descriptor",
    "encode_health",
    "encode_info",
    "encode_node",
    "encode_nodes",
    "motor_pwm_payload",
    "node_validity",
]

SYNC = 0xA5
SYNC2 = 0x5A
DESCRIPTOR_LEN = 7
INFO_LEN = 20
HEALTH_LEN = 3
NODE_LEN = 5
#: One full turn in angle_q6 units (360 × 64); a valid node's angle is below it.
MAX_ANGLE_Q6 = 360 * 64
#: SET_MOTOR_PWM's largest duty (A2/A3); hosts send 660 to start the motor, 0 to stop it.
MAX_MOTOR_PWM = 1023
DEFAULT_MOTOR_PWM = 660


class Command(IntEnum):
    """Request command bytes (the byte after ``A5``)."""

    STOP = 0x25
    RESET = 0x40
    SCAN = 0x20
    FORCE_SCAN = 0x21
    EXPRESS_SCAN = 0x82
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    SET_MOTOR_PWM = 0xF0


class DataType(IntEnum):
    """Response descriptor data types."""

    INFO = 0x04
    HEALTH = 0x06
    SCAN = 0x81
    EXPRESS_SCAN = 0x82
    SAMPLERATE = 0x15


class HealthStatus(IntEnum):
    """GET_HEALTH status byte."""

    GOOD = 0
    WARNING = 1
    ERROR = 2


# --- requests --------------------------------------------------------------------------------
def checksum(data: bytes) -> int:
    """XOR of every byte of ``data`` (a request's CHK over ``A5 CMD LEN payload``)."""
    value = 0
    for b in data:
        value ^= b
    return value


def build_request(command: int, payload: bytes | None = None) -> bytes:
    """The bytes of one request: ``A5 CMD`` or, with a payload, ``A5 CMD LEN payload CHK``.

    ``payload=None`` sends no LEN/CHK; an empty ``b""`` payload sends ``LEN = 0`` and CHK.
    """
    if not 0 <= int(command) <= 0xFF:
        raise ValueError(f"command byte out of range: {command!r}")
    head = bytes((SYNC, int(command)))
    if payload is None:
        return head
    if len(payload) > 0xFF:
        raise ValueError(f"request payload too long: {len(payload)} bytes (at most 255)")
    body = head + bytes((len(payload),)) + bytes(payload)
    return body + bytes((checksum(body),))


def motor_pwm_payload(pwm: int) -> bytes:
    """SET_MOTOR_PWM's payload: the duty ``pwm`` (0..1023) as u16 LE."""
    if not 0 <= int(pwm) <= MAX_MOTOR_PWM:
        raise ValueError(f"motor PWM must be in 0..{MAX_MOTOR_PWM}, got {pwm!r}")
    return struct.pack("<H", int(pwm))


# --- response descriptor ---------------------------------------------------------------------
@dataclass(frozen=True)
class ResponseDescriptor:
    """A response descriptor: payload length (bytes; per node in multiple mode), mode, data type."""

    length: int
    multiple: bool
    data_type: int


def encode_descriptor(length: int, multiple: bool, data_type: int) -> bytes:
    """``A5 5A`` + u32 LE (length in the low 30 bits, send mode in the top 2) + data type."""
    if not 0 <= length < (1 << 30):
        raise ValueError(f"descriptor length out of range: {length}")
    word = length | ((1 if multiple else 0) << 30)
    return bytes((SYNC, SYNC2)) + struct.pack("<I", word) + bytes((data_type & 0xFF,))


def decode_descriptor(raw: bytes) -> ResponseDescriptor:
    """Parse a 7-byte descriptor; raises LidarProtocolError on a wrong length, sync or send mode."""
    if len(raw) != DESCRIPTOR_LEN:
        raise LidarProtocolError(f"response descriptor must be {DESCRIPTOR_LEN} bytes, got {len(raw)}: {raw.hex()}")
    if raw[0] != SYNC or raw[1] != SYNC2:
        raise LidarProtocolError(f"response descriptor must start with A5 5A, got {raw[:2].hex(' ').upper()}")
    (word,) = struct.unpack_from("<I", raw, 2)
    mode = word >> 30
    if mode not in (0, 1):
        raise LidarProtocolError(f"response descriptor send mode {mode} is not 0 (single) or 1 (multiple)")
    return ResponseDescriptor(length=word & 0x3FFFFFFF, multiple=mode == 1, data_type=raw[6])


# --- GET_INFO / GET_HEALTH ---------------------------------------------------------------------
@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO: model id, firmware (major, minor), hardware revision, 16-byte serial number."""

    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial_number: bytes

    @property
    def firmware(self) -> str:
        """Firmware version as ``major.minor`` (minor in two digits, as Slamtec prints it)."""
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    @property
    def serial_hex(self) -> str:
        """Serial number as 32 upper-case hex digits."""
        return self.serial_number.hex().upper()


def encode_info(info: DeviceInfo) -> bytes:
    """GET_INFO payload: model, firmware minor, firmware major, hardware, serial (20 bytes)."""
    if len(info.serial_number) != 16:
        raise ValueError(f"serial number must be 16 bytes, got {len(info.serial_number)}")
    fields = (info.model, info.firmware_minor, info.firmware_major, info.hardware)
    if not all(0 <= v <= 0xFF for v in fields):
        raise ValueError(f"GET_INFO fields must be bytes: {fields}")
    return bytes(fields) + bytes(info.serial_number)


def decode_info(raw: bytes) -> DeviceInfo:
    """Parse the 20-byte GET_INFO payload; raises LidarProtocolError on a wrong length."""
    if len(raw) != INFO_LEN:
        raise LidarProtocolError(f"GET_INFO payload must be {INFO_LEN} bytes, got {len(raw)}")
    return DeviceInfo(model=raw[0], firmware_minor=raw[1], firmware_major=raw[2], hardware=raw[3],
                      serial_number=bytes(raw[4:20]))


@dataclass(frozen=True)
class DeviceHealth:
    """GET_HEALTH: status (good, warning, error) and the device's error code (u16)."""

    status: HealthStatus
    error_code: int

    @property
    def ok(self) -> bool:
        """True unless the device reports an error (protection stop)."""
        return self.status != HealthStatus.ERROR


def encode_health(health: DeviceHealth) -> bytes:
    """GET_HEALTH payload: status byte, error code u16 LE (3 bytes)."""
    if not 0 <= health.error_code <= 0xFFFF:
        raise ValueError(f"health error code must be a u16, got {health.error_code}")
    return bytes((int(health.status),)) + struct.pack("<H", health.error_code)


def decode_health(raw: bytes) -> DeviceHealth:
    """Parse the 3-byte GET_HEALTH payload; raises LidarProtocolError on a wrong length or status."""
    if len(raw) != HEALTH_LEN:
        raise LidarProtocolError(f"GET_HEALTH payload must be {HEALTH_LEN} bytes, got {len(raw)}")
    try:
        status = HealthStatus(raw[0])
    except ValueError:
        raise LidarProtocolError(f"GET_HEALTH status {raw[0]} is not 0 (good), 1 (warning) or 2 (error)") from None
    (code,) = struct.unpack_from("<H", raw, 1)
    return DeviceHealth(status=status, error_code=code)


# --- scan nodes --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScanNode:
    """One SCAN measurement: start-of-revolution flag, quality (0..63), angle_q6, distance_q2."""

    start: bool
    quality: int
    angle_q6: int
    distance_q2: int

    @property
    def angle_deg(self) -> float:
        """Angle in degrees, clockwise seen from above, [0, 360)."""
        return self.angle_q6 / 64.0

    @property
    def distance_mm(self) -> float:
        """Distance in mm (0: no return)."""
        return self.distance_q2 / 4.0


def encode_node(node: ScanNode) -> bytes:
    """The 5 bytes of one SCAN node (check bit C = 1, not-S the complement of S)."""
    if not 0 <= node.quality <= 63:
        raise ValueError(f"node quality must be in 0..63, got {node.quality}")
    if not 0 <= node.angle_q6 < MAX_ANGLE_Q6:
        raise ValueError(f"node angle_q6 must be in 0..{MAX_ANGLE_Q6 - 1}, got {node.angle_q6}")
    if not 0 <= node.distance_q2 <= 0xFFFF:
        raise ValueError(f"node distance_q2 must be a u16, got {node.distance_q2}")
    s = 1 if node.start else 0
    return bytes((
        (node.quality << 2) | ((1 - s) << 1) | s,
        ((node.angle_q6 & 0x7F) << 1) | 1,
        node.angle_q6 >> 7,
        node.distance_q2 & 0xFF,
        node.distance_q2 >> 8,
    ))  # fmt: skip


def encode_nodes(start: NDArray[np.bool_], quality: NDArray[np.integer], angle_q6: NDArray[np.integer],
                 distance_q2: NDArray[np.integer]) -> bytes:
    """Vectorised :func:`encode_node` of n nodes (arrays of equal length) → 5·n bytes."""
    s = np.asarray(start, dtype=np.uint8)
    q = np.asarray(quality, dtype=np.int64)
    a = np.asarray(angle_q6, dtype=np.int64)
    d = np.asarray(distance_q2, dtype=np.int64)
    if not (s.shape == q.shape == a.shape == d.shape) or s.ndim != 1:
        raise ValueError("encode_nodes needs four 1-D arrays of one length")
    if q.size and (q.min() < 0 or q.max() > 63 or a.min() < 0 or a.max() >= MAX_ANGLE_Q6
                   or d.min() < 0 or d.max() > 0xFFFF):
        raise ValueError("encode_nodes: quality, angle_q6 or distance_q2 out of range")
    out = np.empty((s.size, NODE_LEN), dtype=np.uint8)
    out[:, 0] = (q << 2) | ((1 - s) << 1) | s
    out[:, 1] = ((a & 0x7F) << 1) | 1
    out[:, 2] = a >> 7
    out[:, 3] = d & 0xFF
    out[:, 4] = d >> 8
    return out.tobytes()


def _node_problem(raw: bytes) -> str | None:
    if (raw[0] & 1) == ((raw[0] >> 1) & 1):
        return f"start bits S and not-S are equal (byte 0 = 0x{raw[0]:02X})"
    if not raw[1] & 1:
        return f"check bit C is 0 (byte 1 = 0x{raw[1]:02X})"
    angle_q6 = (raw[1] >> 1) | (raw[2] << 7)
    if angle_q6 >= MAX_ANGLE_Q6:
        return f"angle {angle_q6 / 64.0:.2f}° is not below 360°"
    return None


def decode_node(raw: bytes) -> ScanNode:
    """Parse one 5-byte SCAN node; raises LidarProtocolError when S = not-S, C = 0 or angle ≥ 360°."""
    if len(raw) != NODE_LEN:
        raise LidarProtocolError(f"a scan node is {NODE_LEN} bytes, got {len(raw)}")
    problem = _node_problem(raw)
    if problem is not None:
        raise LidarProtocolError(f"bad scan node {raw.hex(' ').upper()}: {problem}")
    return ScanNode(start=bool(raw[0] & 1), quality=raw[0] >> 2, angle_q6=(raw[1] >> 1) | (raw[2] << 7),
                    distance_q2=raw[3] | (raw[4] << 8))


def node_validity(buf: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """For every offset i with 5 bytes after it, whether ``buf[i:i+5]`` passes the node checks."""
    n = buf.size - NODE_LEN + 1
    if n <= 0:
        return np.zeros(0, dtype=bool)
    b0 = buf[:n]
    b1 = buf[1:n + 1]
    b2 = buf[2:n + 2].astype(np.int32)
    angle = (b1 >> 1).astype(np.int32) | (b2 << 7)
    return ((b0 & 1) != ((b0 >> 1) & 1)) & ((b1 & 1) == 1) & (angle < MAX_ANGLE_Q6)


def _block_validity(block: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Node checks of the rows of a k×5 block of aligned nodes."""
    b0, b1 = block[:, 0], block[:, 1]
    angle = (b1 >> 1).astype(np.int32) | (block[:, 2].astype(np.int32) << 7)
    return ((b0 & 1) != ((b0 >> 1) & 1)) & ((b1 & 1) == 1) & (angle < MAX_ANGLE_Q6)


@dataclass(frozen=True)
class DecodedNodes:
    """Nodes decoded from one chunk, as arrays of one length n.

    ``end_offset``: the position in the whole byte stream (bytes fed so far, from 0) just past each
    node's last byte, so a reader can time-stamp a node from when its last byte arrived.
    """

    start: NDArray[np.bool_]
    quality: NDArray[np.uint8]
    angle_q6: NDArray[np.uint16]
    distance_q2: NDArray[np.uint16]
    end_offset: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.start.size)

    @staticmethod
    def empty() -> DecodedNodes:
        """No node."""
        return DecodedNodes(np.zeros(0, bool), np.zeros(0, np.uint8), np.zeros(0, np.uint16),
                            np.zeros(0, np.uint16), np.zeros(0, np.int64))

    def nodes(self) -> list[ScanNode]:
        """The nodes as :class:`ScanNode` values (for tests and logs; the arrays are the fast path)."""
        return [ScanNode(bool(s), int(q), int(a), int(d))
                for s, q, a, d in zip(self.start, self.quality, self.angle_q6, self.distance_q2, strict=True)]


class NodeStreamDecoder:
    """Stateful decoder of the SCAN node stream: feed it chunks of any size, get the valid nodes.

    While *in sync* it takes 5 bytes at a time; a node that fails the checks (S = not-S, C = 0, or an
    angle ≥ 360°) is dropped and counted in :attr:`bad_nodes`, and the decoder loses sync. Out of sync
    it looks, byte by byte, for the first offset where ``confirm`` consecutive nodes all pass the checks
    (the protocol's check bits let about one random 5-byte window in six through, so one valid-looking
    node is not enough to trust an alignment); the bytes skipped are counted in :attr:`skipped_bytes`.
    A node is only decided once the bytes it needs have arrived, so any split of a byte stream into
    chunks decodes to the same nodes. ``synced=True`` starts in sync (right after a SCAN descriptor).
    The protocol's checks cannot catch every corrupted node: a node whose bytes were changed but whose
    check bits still pass is decoded as it reads.
    """

    def __init__(self, *, synced: bool = True, confirm: int = 3) -> None:
        if confirm < 1:
            raise ValueError(f"confirm must be >= 1 node, got {confirm}")
        self.confirm = int(confirm)
        self.synced = bool(synced)
        self._buf = bytearray()
        self._offset = 0  # stream position of _buf[0]
        #: Counters: bytes fed, valid nodes decoded, nodes dropped in sync, bytes skipped resyncing, resyncs.
        self.bytes_in = 0
        self.nodes_ok = 0
        self.bad_nodes = 0
        self.skipped_bytes = 0
        self.resyncs = 0

    def reset(self, *, synced: bool = True) -> None:
        """Drop buffered bytes (e.g. after a new descriptor); counters are kept."""
        self._offset += len(self._buf)
        self._buf.clear()
        self.synced = synced

    @property
    def pending(self) -> int:
        """Bytes buffered, waiting for the rest of a node."""
        return len(self._buf)

    def feed(self, data: bytes) -> DecodedNodes:
        """Add ``data`` to the stream; returns the nodes it completes (possibly none)."""
        self.bytes_in += len(data)
        self._buf += data
        parts: list[tuple[NDArray[np.uint8], int]] = []  # (k×5 block, stream offset of its first byte)
        buf = np.frombuffer(bytes(self._buf), dtype=np.uint8)
        pos = 0
        while True:
            if self.synced:
                k = (buf.size - pos) // NODE_LEN
                if k == 0:
                    break
                block = buf[pos:pos + k * NODE_LEN].reshape(k, NODE_LEN)
                ok = _block_validity(block)
                bad = np.flatnonzero(~ok)
                n_good = int(bad[0]) if bad.size else k
                if n_good:
                    parts.append((block[:n_good], self._offset + pos))
                pos += n_good * NODE_LEN
                if bad.size:
                    self.bad_nodes += 1
                    self.synced = False
                    pos += 1  # search from the byte after the bad node's first byte
                    self.skipped_bytes += 1
                continue
            window = NODE_LEN * self.confirm
            span = buf.size - pos - window + 1  # offsets that can be decided now
            if span <= 0:
                break
            valid = node_validity(buf[pos:])
            ok = valid[:span].copy()
            for j in range(1, self.confirm):
                ok &= valid[j * NODE_LEN:j * NODE_LEN + span]
            hits = np.flatnonzero(ok)
            if hits.size == 0:
                self.skipped_bytes += span
                pos += span
                break
            skip = int(hits[0])
            self.skipped_bytes += skip
            pos += skip
            self.synced = True
            self.resyncs += 1
        del self._buf[:pos]
        self._offset += pos
        if not parts:
            return DecodedNodes.empty()
        blocks = np.concatenate([b for b, _ in parts])
        ends = np.concatenate([off + NODE_LEN * (1 + np.arange(b.shape[0], dtype=np.int64)) for b, off in parts])
        self.nodes_ok += blocks.shape[0]
        b0 = blocks[:, 0]
        angle = (blocks[:, 1] >> 1).astype(np.uint16) | (blocks[:, 2].astype(np.uint16) << 7)
        dist = blocks[:, 3].astype(np.uint16) | (blocks[:, 4].astype(np.uint16) << 8)
        return DecodedNodes(start=(b0 & 1).astype(bool), quality=(b0 >> 2).astype(np.uint8), angle_q6=angle,
                            distance_q2=dist, end_offset=ends)
