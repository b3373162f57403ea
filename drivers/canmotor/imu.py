"""The spherical robot's IMU node on the motor bus: the project's DBC (``sphere_imu.dbc``), loaded with cantools.

Transport: the IMU sits on the car and is a CAN node on the same 1 Mbit/s bus as the two motor
controllers (robot IMUs commonly are), so the daemon needs no second link: one python-can bus
(SocketCAN ``can0`` on the robot, the ``slcan`` adapter in HIL, ``virtual`` in-process) carries
both. The node sends three 8-byte classic frames every 10 ms (``sphere_imu.dbc`` documents every
bit):

====== =============== =============================================================== =========
id     message         signals (int16 unless noted)                                    scale
====== =============== =============================================================== =========
0x700  Imu_Orientation Roll, Pitch, Yaw (Z-Y-X Euler, car in field; Yaw = heading θ_b)  1e-4 rad
0x701  Imu_Rates       Rate_X, Rate_Y, Rate_Z (gyroscope, car axes)                     1e-3 rad/s
0x702  Fan_Tilt        Tilt φ_b (+ backward), Tilt_Rate, Hinge_Angle (hinge encoder)    1e-4 rad,
                                                                                        1e-3 rad/s
====== =============== =============================================================== =========

Each also carries Counter (u8, +1 per frame) and Status (u8: 0x01 VALID, 0x02 CALIBRATING,
0x04 FAULT). The ids are the block 0x700..0x71F (CANSimple node 56: never a motor controller's);
``base_id`` moves the block (a multiple of 0x20).

:func:`decode` refuses (:class:`~drivers.canmotor.errors.ProtocolError`, with the reason) every
frame that is not one of these: extended ids, ids outside the block or undefined in it, RTR
frames (the node answers none), payloads other than 8 bytes, error and CAN FD frames, values out
of a signal's range (the raw −32768 "not available" included) and reserved status bits.

:class:`ImuReceiver` keeps the latest reading of each message with its receive time (its clock,
s) and counts frames received, lost and repeated (from the counter), not valid (status),
and rejected (per reason); it never acts on a rejected frame. It also tracks how long each
message's values have stayed bit-identical (``ImuSnapshot.unchanged_s``): a live sensor's noise
changes its gyroscope readings every frame, so a long run of identical readings is a frozen
sensor (fresh frames, advancing counters, stale values). :class:`ImuTap` is a python-can bus
over the real one that hands the IMU's frames to a receiver and passes every other frame on,
so a :class:`~drivers.canmotor.client.CanMotorClient` on the tap sees only the motors' traffic.

Units: rad, rad/s, s.
"""

from __future__ import annotations

import enum
import functools
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from types import MappingProxyType

import can
import cantools
from cantools.database.can import Database, Message

from core.clock import Clock, WallClock
from drivers.canmotor.errors import ProtocolError

_log = logging.getLogger(__name__)

DBC_FILE = "sphere_imu.dbc"
#: Default first id of the IMU's block (the DBC's ids).
IMU_BASE_ID = 0x700
#: Ids per node block (like a CANSimple node: 5 bits of message number).
IMU_ID_BLOCK = 0x20
#: Every IMU frame carries exactly this many data bytes.
IMU_PAYLOAD = 8
ORIENTATION, RATES, FAN_TILT = "Imu_Orientation", "Imu_Rates", "Fan_Tilt"
_COUNTER_MOD = 256


class ImuStatus(enum.IntFlag):
    """Status bits of every IMU message."""

    NONE = 0
    VALID = 0x01
    CALIBRATING = 0x02
    FAULT = 0x04


_STATUS_BITS = int(ImuStatus.VALID | ImuStatus.CALIBRATING | ImuStatus.FAULT)


@dataclass(frozen=True, slots=True)
class ImuFrame:
    """One decoded IMU frame: message name, frame id, signals (DBC names, rad and rad/s),
    counter and status."""

    name: str
    frame_id: int
    signals: Mapping[str, float | int]
    counter: int
    status: ImuStatus

    @property
    def usable(self) -> bool:
        """VALID set, neither CALIBRATING nor FAULT."""
        return bool(self.status & ImuStatus.VALID) and not self.status & (ImuStatus.CALIBRATING | ImuStatus.FAULT)


@functools.cache
def database() -> Database:
    """The IMU node's database (loaded once, strict)."""
    text = resources.files("drivers.canmotor").joinpath(DBC_FILE).read_text(encoding="ascii")
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    for message in db.messages:
        if not IMU_BASE_ID <= message.frame_id < IMU_BASE_ID + IMU_ID_BLOCK or message.length != IMU_PAYLOAD:
            raise ProtocolError(f"{DBC_FILE}: {message.name} is not an 8-byte message in 0x700..0x71F")
    return db


def message_names() -> tuple[str, ...]:
    """The IMU's messages, in id order."""
    return tuple(m.name for m in sorted(database().messages, key=lambda m: m.frame_id))


def _message(name: str) -> Message:
    try:
        return database().get_message_by_name(name)
    except KeyError:
        raise ProtocolError(f"no IMU message {name!r} in {DBC_FILE} (messages: {', '.join(message_names())})") from None


def check_base_id(base_id: int) -> int:
    """``base_id`` if it starts an 11-bit id block of 0x20 ids, else ProtocolError."""
    if (
        isinstance(base_id, bool)
        or not isinstance(base_id, int)
        or not 0 <= base_id <= 0x7FF - IMU_ID_BLOCK + 1
        or base_id % IMU_ID_BLOCK
    ):
        raise ProtocolError(f"IMU base id must be a multiple of 0x20 in 0x000..0x7E0, got {base_id!r}")
    return base_id


def frame_id(name: str, base_id: int = IMU_BASE_ID) -> int:
    """11-bit id of message ``name`` for a node whose block starts at ``base_id``."""
    return check_base_id(base_id) + _message(name).frame_id - IMU_BASE_ID


def is_imu_id(arbitration_id: int, base_id: int = IMU_BASE_ID, *, is_extended_id: bool = False) -> bool:
    """True for an 11-bit id inside the IMU's block (a defined message or not)."""
    return not is_extended_id and base_id <= arbitration_id < base_id + IMU_ID_BLOCK


def signal_names(name: str) -> tuple[str, ...]:
    """The signals of ``name``, in DBC order."""
    return tuple(s.name for s in _message(name).signals)


def cycle_time_s(name: str) -> float:
    """The DBC's cycle (s) of ``name``."""
    cycle = _message(name).cycle_time
    assert cycle, f"{name} has no GenMsgCycleTime"
    return cycle / 1000.0


def encode(name: str, *, base_id: int = IMU_BASE_ID, **signals: float | int) -> tuple[int, bytes]:
    """(frame id, 8-byte payload) of ``name``; every signal by its DBC name (physical units).

    ProtocolError for an unknown message or signal, a missing, non-finite or out-of-range value.
    """
    message = _message(name)
    known = {s.name for s in message.signals}
    unknown = sorted(set(signals) - known)
    missing = sorted(known - set(signals))
    if unknown or missing:
        raise ProtocolError(f"{name}: unknown signal(s) {unknown}, missing {missing}")
    values: dict[str, float | int] = {}
    for signal in message.signals:
        value = signals[signal.name]
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ProtocolError(f"{name}.{signal.name}: expected a finite number, got {value!r}")
        if signal.scale == 1 and value != int(value):
            raise ProtocolError(f"{name}.{signal.name}: integer signal, got {value!r}")
        values[signal.name] = float(value) if signal.scale != 1 else int(value)
    try:
        data = message.encode(values, scaling=True, padding=False, strict=True)
    except (cantools.database.EncodeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"{name}: cannot encode {values}: {exc}") from exc
    return frame_id(name, base_id), bytes(data)


def to_message(name: str, *, base_id: int = IMU_BASE_ID, **signals: float | int) -> can.Message:
    """:func:`encode` as a python-can data frame."""
    arbitration_id, data = encode(name, base_id=base_id, **signals)
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def decode(
    arbitration_id: int,
    data: bytes | bytearray | memoryview,
    is_remote: bool = False,
    *,
    is_extended_id: bool = False,
    base_id: int = IMU_BASE_ID,
) -> ImuFrame:
    """Decode one received frame of the IMU's block; ProtocolError (with the reason) for anything else."""
    check_base_id(base_id)
    if is_extended_id:
        raise ProtocolError(f"extended frame 0x{int(arbitration_id):X}: the IMU sends 11-bit frames")
    if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= 0x7FF:
        raise ProtocolError(f"frame id {arbitration_id!r} is not an 11-bit id")
    if not is_imu_id(arbitration_id, base_id):
        raise ProtocolError(f"frame 0x{arbitration_id:03X} is outside the IMU's block 0x{base_id:03X}..")
    try:
        message = database().get_message_by_frame_id(arbitration_id - base_id + IMU_BASE_ID)
    except KeyError:
        raise ProtocolError(f"frame 0x{arbitration_id:03X}: no IMU message at offset "
                            f"0x{arbitration_id - base_id:02X}") from None
    if is_remote:
        raise ProtocolError(f"RTR frame 0x{arbitration_id:03X} ({message.name}): the IMU answers no requests")
    payload = bytes(data)
    if len(payload) != IMU_PAYLOAD:
        raise ProtocolError(f"{message.name}: {len(payload)} data bytes, the IMU sends {IMU_PAYLOAD}")
    raw = message.decode(payload, decode_choices=False, scaling=True)
    status = int(raw["Status"])
    if status & ~_STATUS_BITS:
        raise ProtocolError(f"{message.name}: reserved status bits set (0x{status:02X})")
    values: dict[str, float | int] = {}
    for signal in message.signals:
        value = raw[signal.name]
        assert isinstance(value, int | float)
        low, high = signal.minimum, signal.maximum
        if low is not None and high is not None and not low - 1e-9 <= value <= high + 1e-9:
            if signal.is_signed and round(value / signal.scale) == -(1 << (signal.length - 1)):
                raise ProtocolError(f"{message.name}.{signal.name}: not available (raw -32768)")
            raise ProtocolError(f"{message.name}.{signal.name} = {value:g} {signal.unit} is out of range "
                                f"[{low:g}, {high:g}]")
        values[signal.name] = value
    return ImuFrame(message.name, arbitration_id, MappingProxyType(values), int(values["Counter"]), ImuStatus(status))


def from_message(msg: can.Message, base_id: int = IMU_BASE_ID) -> ImuFrame:
    """:func:`decode` of a python-can message; error and CAN FD frames are ProtocolErrors too."""
    if msg.is_error_frame:
        raise ProtocolError("error frame")
    if msg.is_fd:
        raise ProtocolError(f"CAN FD frame 0x{msg.arbitration_id:X}: the IMU uses classic CAN")
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return decode(msg.arbitration_id, data, msg.is_remote_frame, is_extended_id=msg.is_extended_id, base_id=base_id)


# ------------------------------------------------------------------------------------ readings
@dataclass(frozen=True, slots=True)
class Orientation:
    """Imu_Orientation: roll, pitch (REP 103, + top forward), yaw (heading θ_b) in rad; ``received_at`` (s)."""

    roll: float
    pitch: float
    yaw: float
    received_at: float


@dataclass(frozen=True, slots=True)
class Rates:
    """Imu_Rates: body angular velocity x, y, z (rad/s, car axes); ``received_at`` (s)."""

    x: float
    y: float
    z: float
    received_at: float


@dataclass(frozen=True, slots=True)
class FanTilt:
    """Fan_Tilt: tilt φ_b (rad, + backward), its rate (rad/s), the hinge encoder (rad, + top forward
    relative to the car); ``received_at`` (s)."""

    tilt: float
    tilt_rate: float
    hinge_angle: float
    received_at: float


@dataclass(frozen=True, slots=True)
class ImuSnapshot:
    """The latest usable reading of each message at ``now`` (s), None before the first; ages (s,
    inf when none)."""

    now: float
    orientation: Orientation | None
    rates: Rates | None
    fan: FanTilt | None
    #: per message: for how long (s) its readings have been bit-identical, up to the latest one
    unchanged: Mapping[str, float] = field(default_factory=dict)

    def unchanged_s(self, name: str) -> float:
        """How long (s) the readings of ``name`` have repeated the same values exactly (0: the
        latest differs from the one before; a live sensor's noise changes every reading)."""
        return float(self.unchanged.get(name, 0.0))

    def age_s(self, name: str) -> float:
        reading = {ORIENTATION: self.orientation, RATES: self.rates, FAN_TILT: self.fan}[name]
        return math.inf if reading is None else self.now - reading.received_at

    def fresh(self, names: Iterable[str], max_age_s: float) -> bool:
        """True when every message of ``names`` was received within ``max_age_s``."""
        return all(self.age_s(n) <= max_age_s for n in names)


@dataclass(frozen=True, slots=True)
class ImuCounters:
    """Since the receiver started: frames used, lost (counter gaps), repeated (same counter) and not
    valid (status) per message; rejected frames (refused by the codec) per reason; the last status
    seen per message and the last rejection's text."""

    received: Mapping[str, int]
    lost: Mapping[str, int]
    repeated: Mapping[str, int]
    not_valid: Mapping[str, int]
    rejected: int
    rejections: Mapping[str, int]
    last_status: Mapping[str, int]
    last_rejection: str


class ImuReceiver:
    """Decodes the IMU's frames and keeps the latest usable reading of each (thread-safe).

    ``clock``: receive stamps (s; default WallClock); ``base_id``: the node's id block;
    ``log_interval_s``: least time (wall s) between two log records of the same kind of problem.
    """

    def __init__(self, clock: Clock | None = None, *, base_id: int = IMU_BASE_ID, log_interval_s: float = 1.0) -> None:
        self.base_id = check_base_id(base_id)
        self.clock: Clock = clock if clock is not None else WallClock()
        self._log_interval_s = log_interval_s
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._orientation: Orientation | None = None
        self._rates: Rates | None = None
        self._fan: FanTilt | None = None
        self._last_counter: dict[str, int] = {}
        self._received: Counter[str] = Counter()
        self._lost: Counter[str] = Counter()
        self._repeated: Counter[str] = Counter()
        self._not_valid: Counter[str] = Counter()
        self._rejections: Counter[str] = Counter()
        self._last_status: dict[str, int] = {}
        self._last_rejection = ""
        self._last_log: dict[str, float] = {}
        self._last_values: dict[str, tuple[float, ...]] = {}
        self._changed_at: dict[str, float] = {}

    def is_imu_frame(self, msg: can.Message) -> bool:
        """True for a frame of the IMU's id block (what :meth:`handle` consumes)."""
        return not msg.is_error_frame and is_imu_id(msg.arbitration_id, self.base_id, is_extended_id=msg.is_extended_id)

    def handle(self, msg: can.Message) -> bool:
        """Take ``msg`` if it is in the IMU's block (used, or counted as rejected) and return True;
        return False (and change nothing) for any other frame."""
        if not self.is_imu_frame(msg):
            return False
        now = self.clock.now()
        try:
            frame = from_message(msg, self.base_id)
        except ProtocolError as exc:
            text = str(exc)
            reason = "unknown message" if "no IMU message" in text else "rtr" if "RTR" in text else (
                "out of range" if "out of range" in text else "malformed")
            with self._lock:
                self._rejections[reason] += 1
                self._last_rejection = text
            self._ratelog(f"rejected:{reason}", "ignored IMU frame (%s): %s", reason, text)
            return True
        name = frame.name
        with self._cond:
            last = self._last_counter.get(name)
            if last is not None:
                gap = (frame.counter - last - 1) % _COUNTER_MOD
                if gap == _COUNTER_MOD - 1:
                    self._repeated[name] += 1
                else:
                    self._lost[name] += gap
            self._last_counter[name] = frame.counter
            self._last_status[name] = int(frame.status)
            if not frame.usable:
                self._not_valid[name] += 1
                usable = False
            else:
                usable = True
                self._received[name] += 1
                s = frame.signals
                values = tuple(float(v) for k, v in s.items() if k not in ("Counter", "Status"))
                if self._last_values.get(name) != values:
                    self._last_values[name] = values
                    self._changed_at[name] = now
                if name == ORIENTATION:
                    self._orientation = Orientation(float(s["Roll"]), float(s["Pitch"]), float(s["Yaw"]), now)
                elif name == RATES:
                    self._rates = Rates(float(s["Rate_X"]), float(s["Rate_Y"]), float(s["Rate_Z"]), now)
                else:
                    self._fan = FanTilt(float(s["Tilt"]), float(s["Tilt_Rate"]), float(s["Hinge_Angle"]), now)
                self._cond.notify_all()
        if not usable:
            self._ratelog(f"status:{name}", "IMU %s not usable: status %s", name, frame.status.name or "0")
        return True

    def snapshot(self, now: float | None = None) -> ImuSnapshot:
        """The latest usable readings at ``now`` (s, the clock's by default)."""
        now = self.clock.now() if now is None else now
        with self._lock:
            unchanged = {}
            for name, reading in ((ORIENTATION, self._orientation), (RATES, self._rates), (FAN_TILT, self._fan)):
                if reading is not None and name in self._changed_at:
                    unchanged[name] = max(0.0, reading.received_at - self._changed_at[name])
            return ImuSnapshot(now, self._orientation, self._rates, self._fan, MappingProxyType(unchanged))

    def counters(self) -> ImuCounters:
        with self._lock:
            return ImuCounters(
                received=MappingProxyType(dict(self._received)),
                lost=MappingProxyType(dict(self._lost)),
                repeated=MappingProxyType(dict(self._repeated)),
                not_valid=MappingProxyType(dict(self._not_valid)),
                rejected=sum(self._rejections.values()),
                rejections=MappingProxyType(dict(self._rejections)),
                last_status=MappingProxyType(dict(self._last_status)),
                last_rejection=self._last_rejection,
            )

    def wait_for(self, names: Iterable[str], timeout_s: float, max_age_s: float = math.inf) -> bool:
        """Block (wall time, another thread receiving) until every message of ``names`` has a
        usable reading younger than ``max_age_s``; False after ``timeout_s``."""
        wanted = tuple(names)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not ImuSnapshot(self.clock.now(), self._orientation, self._rates, self._fan).fresh(wanted, max_age_s):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, 0.05))
        return True

    def _ratelog(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last_log.get(key, -math.inf) < self._log_interval_s:
                return
            self._last_log[key] = now
        _log.warning(message, *args)


class ImuTap(can.BusABC):
    """A python-can bus over ``bus`` that gives the IMU's frames to ``receiver`` and passes every
    other frame on (receiving), and sends through ``bus``. ``owns_bus``: :meth:`shutdown` shuts
    ``bus`` down too. Whoever receives from the tap (a Notifier, or lock-step polling) thereby
    feeds the receiver; nothing else may receive from ``bus``."""

    def __init__(self, bus: can.BusABC, receiver: ImuReceiver, *, owns_bus: bool = True) -> None:
        self.bus = bus
        self.receiver = receiver
        self._owns_bus = owns_bus
        super().__init__(channel=getattr(bus, "channel_info", "CAN bus"))
        self.channel_info = f"{getattr(bus, 'channel_info', 'CAN bus')} (IMU frames taken out)"
        self.imu_frames = 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.bus.recv(remaining)
            if msg is None:
                return None, False
            if self.receiver.handle(msg):
                self.imu_frames += 1
                continue  # keep draining: only an empty bus (or the timeout) ends the call
            return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def shutdown(self) -> None:
        super().shutdown()
        if self._owns_bus:
            self.bus.shutdown()


__all__ = [
    "FAN_TILT",
    "IMU_BASE_ID",
    "IMU_ID_BLOCK",
    "ORIENTATION",
    "RATES",
    "FanTilt",
    "ImuCounters",
    "ImuFrame",
    "ImuReceiver",
    "ImuSnapshot",
    "ImuStatus",
    "ImuTap",
    "Orientation",
    "Rates",
    "cycle_time_s",
    "database",
    "decode",
    "encode",
    "frame_id",
    "from_message",
    "is_imu_id",
    "message_names",
    "signal_names",
    "to_message",
]
