"""The simulated flight controller: PX4-compatible MAVLink 2 behaviour in front of a VehiclePlant.

Identity: system 1, component 1, ``autopilot`` MAV_AUTOPILOT_PX4 (12), ``type`` MAV_TYPE_QUADROTOR
(2). The link is a pymavlink connection, given by string (``udpout:127.0.0.1:14540``, the way
PX4's simulator sends to a companion; ``udpin:``, ``tcp:``, a serial device) or as an open
``mavutil`` connection object.

Telemetry (unprompted): HEARTBEAT 1 Hz (base_mode: CUSTOM_MODE_ENABLED, the PX4 mode flags and
SAFETY_ARMED 128 when armed; custom_mode ``main << 16 | sub << 24``; system_status STANDBY
disarmed, ACTIVE armed, CRITICAL armed in a failsafe) and the streams of
:data:`DEFAULT_STREAM_RATES_HZ`: SYS_STATUS (sensor present/enabled/health bits, battery),
ATTITUDE, LOCAL_POSITION_NED (only while the position estimate is valid), EXTENDED_SYS_STATE
(landed state; disarmed is always ON_GROUND, as PX4's land detector has it), DISTANCE_SENSOR
(downward range finder, MAV_SENSOR_ROTATION_PITCH_270, distance = height above the floor in cm),
HOME_POSITION (once home is set; also at once when it is set), POSITION_TARGET_LOCAL_NED (off by
default). SET_MESSAGE_INTERVAL (511) changes a stream (interval µs; -1 disables; 0 restores the
default); a stream is sent at most once per :meth:`SimulatedAutopilot.step`, so the step rate
caps every rate.

Commands (COMMAND_LONG and COMMAND_INT alike; COMMAND_INT x, y = INT32_MAX read as NaN): every
command addressed to system 1 (or 0) and component 1 (or 0) gets one COMMAND_ACK addressed to
its sender, within the same poll. ARM_DISARM 400 (pre-arm checks: valid position, landed, no
failsafe, an offboard setpoint when in OFFBOARD; param2 21196 forces), NAV_TAKEOFF 22 (param7 a
finite AMSL altitude, else MIS_TAKEOFF_ALT above the floor), NAV_LAND 21, DO_SET_MODE 176,
SET_MESSAGE_INTERVAL 511, GET_MESSAGE_INTERVAL 510, REQUEST_MESSAGE 512 (AUTOPILOT_VERSION,
HOME_POSITION and the streams), REQUEST_AUTOPILOT_CAPABILITIES 520, GET_HOME_POSITION 410; any
other → MAV_RESULT_UNSUPPORTED. A refused command answers ``config.refusal_result`` (default
MAV_RESULT_DENIED) with a STATUSTEXT saying why. A retransmission (same sender, command and
params within ``duplicate_window_s``; for COMMAND_LONG with a higher ``confirmation``) is not
executed again: the first ACK is sent again. Parameters are NaN-safe: nothing is ``int()``-ed
before it is checked finite and integral.

Modes: MANUAL and POSCTL (no RC in the simulation: sticks centred, i.e. position hold),
AUTO.LOITER (hold), AUTO.TAKEOFF (climb, then AUTO.LOITER), AUTO.LAND, OFFBOARD. OFFBOARD is
refused unless a valid setpoint arrived within COM_OF_LOSS_T; it can be entered from any mode,
AUTO.TAKEOFF included. Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED
(any per-axis mix of position and velocity, e.g. type_mask 2552 position + yaw, 2503 velocity +
yaw, with or without yaw / yaw rate) or MAV_FRAME_BODY_NED (velocity only, rotated by the
heading); accelerations are ignored; other frames or non-finite used fields are refused
(counted). Velocities are limited to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN. While
armed in OFFBOARD, no setpoint for longer than COM_OF_LOSS_T → failsafe COM_OBL_RC_ACT (0 POSCTL
position hold, 4 AUTO.LAND, 5 AUTO.LOITER; PX4's 1–3, 6, 7 are not implemented and PARAM_SET
refuses them), with a STATUSTEXT; :attr:`SimulatedAutopilot.failsafe_log` keeps the time of the
failsafe and of the last setpoint. The failsafe stays active (arming refused) until a mode is
selected. Auto-disarm: COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after arming without
taking off (PX4's defaults 2 s and 10 s).

Signing: with ``config.signing_key`` (32 bytes) the link signs everything it sends and pymavlink
checks every received message; an unsigned (or wrongly signed) message is dropped before it is
decoded unless its id is in ``config.unsigned_allowed`` (default HEARTBEAT and RADIO_STATUS:
PX4 accepts RADIO_STATUS unsigned; heartbeats only mark a peer alive and command nothing, so a
ground station without the key still shows up). Refused messages are counted
(:attr:`SimulatedAutopilot.refused_unsigned`, by type in ``refused_by_type``); no ACK answers them.

Threading model: single-threaded. One thread owns the autopilot and calls :meth:`step` (receive
and handle every pending message, then the mode logic, then the due telemetry) at its own pace,
with the time of the step (default: ``clock.now()``); :meth:`poll` (receive and handle only) may
be called between steps to answer sooner. The autopilot never steps the plant: the simulation
does (or a ``SimClock`` listener, in lock-step tests); :meth:`run` is a real-time loop that
does both. Nothing here takes a lock; a second thread must not touch the autopilot.

Deviations from PX4 worth knowing: arming and mode refusals answer DENIED where PX4 answers
TEMPORARILY_REJECTED (set ``refusal_result`` to 1 to get PX4's); parameters are served all at
once, not paced; the position estimate is perfect (ground truth) once ``estimator_warmup_s`` has
passed, unless :attr:`SimulatedAutopilot.position_fault` is set.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import socket
import struct
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from pymavlink import mavutil

from core.clock import Clock, WallClock
from sim_backends.quad.params import (
    OBL_ACT_HOLD,
    OBL_ACT_LAND,
    OBL_ACT_POSITION,
    ParamTable,
    decode_wire_value,
)
from sim_backends.quad.point_mass import Setpoint, VehiclePlant, VehicleState, wrap_pi

log = logging.getLogger(__name__)

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pragma: no cover - depends on import order
    # pymavlink was imported before MAVLINK20=1 was set (this package's __init__ sets it): load the
    # MAVLink 2 dialect now; connections opened from here on speak MAVLink 2.
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)
    log.warning("pymavlink was loaded for MAVLink 1; switched mavutil to the MAVLink 2 dialect")
mavlink: Any = mavutil.mavlink
if mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pragma: no cover
    raise ImportError("pymavlink did not load a MAVLink 2 dialect; set MAVLINK20=1 before importing it")

#: PX4 main modes (custom_mode bits 16..23) and AUTO sub-modes (bits 24..31).
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}

#: MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the checks.
FORCE_MAGIC = 21196.0
_INT32_MAX = 2**31 - 1


@dataclass(frozen=True, slots=True)
class Px4Mode:
    """A PX4 flight mode: ``main`` mode and, for AUTO, ``sub`` mode (0 otherwise)."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: ``main << 16 | sub << 24``."""
        return ((self.main & 0xFF) << 16) | ((self.sub & 0xFF) << 24)

    @property
    def name(self) -> str:
        """E.g. ``AUTO.LOITER``, ``OFFBOARD``."""
        main = _MAIN_NAMES.get(self.main, f"MAIN{self.main}")
        if self.main == PX4_MAIN_AUTO:
            return f"{main}.{_AUTO_NAMES.get(self.sub, f'SUB{self.sub}')}"
        return main if self.sub == 0 else f"{main}.{self.sub}"

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """Inverse of :attr:`custom_mode` (sub ignored unless AUTO)."""
        main = (int(custom_mode) >> 16) & 0xFF
        sub = (int(custom_mode) >> 24) & 0xFF
        return cls(main, sub if main == PX4_MAIN_AUTO else 0)


MODE_MANUAL = Px4Mode(PX4_MAIN_MANUAL)
MODE_POSCTL = Px4Mode(PX4_MAIN_POSCTL)
MODE_HOLD = Px4Mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
MODE_TAKEOFF = Px4Mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
MODE_LAND = Px4Mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)
MODE_OFFBOARD = Px4Mode(PX4_MAIN_OFFBOARD)
#: The modes the simulation flies; DO_SET_MODE to another one is refused.
SUPPORTED_MODES = frozenset({MODE_MANUAL, MODE_POSCTL, MODE_HOLD, MODE_TAKEOFF, MODE_LAND, MODE_OFFBOARD})
_HOLDING_MODES = frozenset({MODE_MANUAL, MODE_POSCTL, MODE_HOLD})
_NEEDS_POSITION = frozenset({MODE_POSCTL, MODE_HOLD, MODE_TAKEOFF, MODE_OFFBOARD})

#: Default rate (Hz) of each stream; 0 = off until SET_MESSAGE_INTERVAL turns it on.
DEFAULT_STREAM_RATES_HZ: Mapping[str, float] = MappingProxyType(
    {
        "SYS_STATUS": 2.0,
        "ATTITUDE": 50.0,
        "LOCAL_POSITION_NED": 30.0,
        "EXTENDED_SYS_STATE": 1.0,
        "DISTANCE_SENSOR": 10.0,
        "HOME_POSITION": 0.5,
        "POSITION_TARGET_LOCAL_NED": 0.0,
    }
)
HEARTBEAT_PERIOD_S = 1.0
#: PX4 firmware version reported in AUTOPILOT_VERSION (major, minor, patch).
FLIGHT_SW_VERSION = (1, 14, 3)

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# SET_POSITION_TARGET_LOCAL_NED type_mask bits (set = ignore the field).
_MASK_POS = (1, 2, 4)
_MASK_VEL = (8, 16, 32)
_MASK_YAW = 1024
_MASK_YAW_RATE = 2048
_EARTH_RADIUS_M = 6_371_000.0
_EPS = 1e-9


#: SO_TIMESTAMPNS of Linux (x86-64, aarch64), which Python's socket module does not name: the
#: kernel's receive time of each datagram as a struct timespec (CLOCK_REALTIME).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def _as_int(value: float) -> int | None:
    """``value`` as an int when it is finite and integral, else None (never int() a NaN)."""
    if not isinstance(value, int | float) or not math.isfinite(value) or not float(value).is_integer():
        return None
    return int(value)


def _msg_name(msg_id: int) -> str:
    entry = mavlink.mavlink_map.get(msg_id)
    return entry.msgname if entry is not None else f"MSG{msg_id}"


@dataclass(frozen=True, slots=True)
class AutopilotConfig:
    """Configuration of :class:`SimulatedAutopilot` (SI units unless named otherwise).

    ``signing_key``: 32 bytes enables MAVLink 2 signing (``signing_link_id`` on our messages;
    ids in ``unsigned_allowed`` are accepted unsigned). ``stream_rates_hz``: stream name → Hz,
    overriding :data:`DEFAULT_STREAM_RATES_HZ` (0 = off). ``params``: parameter name → value,
    overriding the table's defaults. ``estimator_warmup_s``: the position estimate is invalid this
    long after start (arming refused, no LOCAL_POSITION_NED). ``refusal_result``: MAV_RESULT of a
    refused arming / mode change / takeoff. ``duplicate_window_s``: retransmissions within it
    are re-ACKed, not executed. ``takeoff_tolerance_m``: takeoff is complete this close to its
    height. ``home_*``: geodetic reference of the local origin (deg, deg, m AMSL). ``range_*_m``:
    range finder limits. ``battery_*``: what SYS_STATUS reports. ``history``: length of each log.
    ``max_messages_per_poll`` bounds one poll.
    """

    system_id: int = 1
    component_id: int = 1
    signing_key: bytes | None = None
    signing_link_id: int = 0
    unsigned_allowed: tuple[int, ...] = (0, 109)  # HEARTBEAT, RADIO_STATUS
    stream_rates_hz: Mapping[str, float] = field(default_factory=dict)
    params: Mapping[str, float] = field(default_factory=dict)
    initial_mode: Px4Mode = MODE_HOLD
    estimator_warmup_s: float = 2.0
    refusal_result: int = 2  # MAV_RESULT_DENIED
    duplicate_window_s: float = 2.5
    takeoff_tolerance_m: float = 0.1
    home_latitude_deg: float = 47.397742
    home_longitude_deg: float = 8.545594
    home_altitude_m: float = 488.0
    range_min_m: float = 0.05
    range_max_m: float = 10.0
    battery_voltage_v: float = 16.2
    battery_remaining_pct: int = 100
    history: int = 100_000
    max_messages_per_poll: int = 10_000

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{name} must be an int in 1..255, got {value!r}")
        if self.signing_key is not None and (not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32):
            raise ValueError("signing_key must be 32 bytes (or None for an unsigned link)")
        if not 0 <= self.signing_link_id <= 255:
            raise ValueError(f"signing_link_id must be in 0..255, got {self.signing_link_id}")
        object.__setattr__(self, "unsigned_allowed", tuple(int(i) for i in self.unsigned_allowed))
        rates = dict(self.stream_rates_hz)
        for name, hz in rates.items():
            if name not in DEFAULT_STREAM_RATES_HZ:
                raise ValueError(f"unknown stream {name!r}; streams: {', '.join(DEFAULT_STREAM_RATES_HZ)}")
            if not (math.isfinite(hz) and hz >= 0.0):
                raise ValueError(f"stream rate of {name} must be >= 0 Hz, got {hz}")
        object.__setattr__(self, "stream_rates_hz", MappingProxyType(rates))
        ParamTable(self.params)  # raises ValueError on an unknown name or a bad value
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))
        if self.initial_mode not in SUPPORTED_MODES:
            raise ValueError(f"initial_mode {self.initial_mode.name} is not supported")
        nonneg = ("estimator_warmup_s", "duplicate_window_s", "takeoff_tolerance_m", "range_min_m", "battery_voltage_v")
        for name in nonneg:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not self.range_max_m > self.range_min_m or self.range_max_m > 655.0:
            raise ValueError(f"need range_min_m < range_max_m <= 655 m, got {self.range_min_m}, {self.range_max_m}")
        if self.refusal_result not in (1, 2, 4):
            raise ValueError("refusal_result must be TEMPORARILY_REJECTED (1), DENIED (2) or FAILED (4)")
        if not -1 <= self.battery_remaining_pct <= 100:
            raise ValueError(f"battery_remaining_pct must be in -1..100, got {self.battery_remaining_pct}")
        if not (-90.0 <= self.home_latitude_deg <= 90.0 and -180.0 <= self.home_longitude_deg <= 180.0):
            raise ValueError("home latitude/longitude out of range")
        if self.history < 1 or self.max_messages_per_poll < 1:
            raise ValueError("history and max_messages_per_poll must be >= 1")


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True, slots=True)
class CommandRecord:
    """A command handled at ``time`` (s): COMMAND_LONG / COMMAND_INT / SET_MODE, its id and
    params (7 floats, COMMAND_INT x/y as floats), sender (system, component), the MAV_RESULT
    answered, whether it was a retransmission re-ACKed without executing, and whether signed."""

    time: float
    message: str
    command: int
    params: tuple[float, ...]
    source: tuple[int, int]
    result: int
    duplicate: bool
    signed: bool


@dataclass(frozen=True, slots=True)
class ModeRecord:
    """The mode changed at ``time`` (s) from ``previous`` to ``mode``, because of ``reason``."""

    time: float
    mode: Px4Mode
    previous: Px4Mode
    reason: str


@dataclass(frozen=True, slots=True)
class ArmRecord:
    """Armed or disarmed at ``time`` (s), and why."""

    time: float
    armed: bool
    reason: str


@dataclass(frozen=True, slots=True)
class FailsafeRecord:
    """Offboard loss detected at ``time`` (s); the last valid setpoint had come at
    ``last_setpoint_time`` (s, None if never); ``action`` = COM_OBL_RC_ACT; ``mode`` entered."""

    time: float
    last_setpoint_time: float | None
    action: int
    mode: Px4Mode


@dataclass(frozen=True, slots=True)
class SetpointRecord:
    """A SET_POSITION_TARGET_LOCAL_NED received at ``time`` (s) carrying the sender's
    ``time_boot_ms`` (``arrival_wall``: the kernel's receive time of its datagram, ``time.time()`` s,
on a UDP link); ``outcome``: "applied" (armed in OFFBOARD: the vehicle flies it), "accepted"
    (valid, but not flying offboard), "refused" (invalid) or "dropped" (the link was made
    unresponsive by a fault). ``target``: the message's x, y, z (m), vx, vy, vz (m/s), yaw (rad)
    and type_mask as received (empty when dropped); ``signed``: whether it carried a signature."""

    time: float
    time_boot_ms: int
    outcome: str
    target: tuple[float, ...] = ()
    signed: bool = False
    arrival_wall: float | None = None


@dataclass(frozen=True, slots=True)
class RefusedRecord:
    """A message refused at ``time`` (s) because it was unsigned (or badly signed) on a signed link."""

    time: float
    kind: str


@dataclass(frozen=True, slots=True)
class ParamSetRecord:
    """A PARAM_SET at ``time`` (s): name, requested value, whether stored, and why not."""

    time: float
    name: str
    value: float
    accepted: bool
    reason: str


@dataclass(frozen=True, slots=True)
class StatusTextRecord:
    """A STATUSTEXT sent at ``time`` (s) with MAV_SEVERITY ``severity``."""

    time: float
    severity: int
    text: str


@dataclass(slots=True)
class _Recent:
    time: float
    confirmation: int
    result: int


class SimulatedAutopilot:
    """PX4-compatible MAVLink endpoint of a simulated quadrotor (see the module docstring).

    ``plant`` is the vehicle it flies, ``connection`` a pymavlink connection string or an open
    mavutil connection (used as it is, with our source system/component and, with a key, our
    signing set on it; closed by :meth:`close` only when we opened it). ``clock`` gives the
    default time of :meth:`step` / :meth:`poll` (default WallClock); start = ``clock.now()``.
    """

    def __init__(
        self,
        plant: VehiclePlant,
        connection: str | Any,
        config: AutopilotConfig | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.config = cfg = config if config is not None else AutopilotConfig()
        self.plant = plant
        self.clock: Clock = clock if clock is not None else WallClock()
        self.params = ParamTable(cfg.params)
        if isinstance(connection, str):
            self.connection = mavutil.mavlink_connection(
                connection, source_system=cfg.system_id, source_component=cfg.component_id
            )
            self._own_connection = True
        else:
            self.connection = connection
            self._own_connection = False
        mav = self.connection.mav
        mav.srcSystem, mav.srcComponent = cfg.system_id, cfg.component_id
        mav.robust_parsing = True
        self.connection.robust_parsing = True
        if cfg.signing_key is not None:
            self.connection.setup_signing(
                cfg.signing_key,
                sign_outgoing=True,
                allow_unsigned_callback=self._allow_unsigned,
                link_id=cfg.signing_link_id,
            )

        #: Kernel receive time (``time.time()`` s, SO_TIMESTAMPNS) of the last datagram read on a UDP
        #: link (None on other links): when a message really arrived, not when the loop polled.
        self.last_arrival_wall: float | None = None
        self._timestamp_arrivals()

        #: False: the link is dead both ways (received messages are discarded, nothing is
        #: sent); the vehicle keeps flying and its failsafes act (fault injection).
        self.responsive = True
        #: True: the position estimate is invalid (fault injection).
        self.position_fault = False
        #: Fault injection in what the companion receives (the vehicle is still flown on the
        #: true state): "DISTANCE_SENSOR" maps the true distance (m) to the reported one,
        #: "LOCAL_POSITION_NED" maps (x, y, z, vx, vy, vz) (m, m/s) to the reported six.
        self.telemetry_faults: dict[str, Callable[[Any], Any]] = {}
        #: Battery figures that SYS_STATUS reports (V, %); may be changed at run time.
        self.battery_voltage_v = cfg.battery_voltage_v
        self.battery_remaining_pct = cfg.battery_remaining_pct

        # Counters.
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.refused_unsigned = 0
        self.refused_by_type: Counter[str] = Counter()
        self.commands_handled = 0
        self.commands_not_for_us = 0
        self.duplicate_commands = 0
        self.unsupported_commands = 0
        self.setpoints_accepted = 0
        self.setpoints_refused = 0
        self.param_errors = 0
        self.bad_data = 0
        self.receive_errors = 0
        self.send_errors = 0
        self.handler_errors = 0
        self.dropped_unresponsive = 0
        self.suppressed_sends = 0
        self.last_error: str | None = None

        # Logs.
        self.command_log: deque[CommandRecord] = deque(maxlen=cfg.history)
        self.mode_log: deque[ModeRecord] = deque(maxlen=cfg.history)
        self.arm_log: deque[ArmRecord] = deque(maxlen=cfg.history)
        self.failsafe_log: deque[FailsafeRecord] = deque(maxlen=cfg.history)
        self.param_log: deque[ParamSetRecord] = deque(maxlen=cfg.history)
        self.statustext_log: deque[StatusTextRecord] = deque(maxlen=cfg.history)
        self.setpoint_log: deque[SetpointRecord] = deque(maxlen=cfg.history)
        self.refused_log: deque[RefusedRecord] = deque(maxlen=cfg.history)
        #: Last HEARTBEAT time (s) of each peer (system, component).
        self.peer_heartbeats: dict[tuple[int, int], float] = {}

        # State.
        self._boot = self.clock.now()
        self._now = self._boot
        self._mode = cfg.initial_mode
        self._armed = False
        self._armed_at = self._boot
        self._airborne_since_arm = False
        self._landed_since: float | None = None
        self._takeoff_active = False
        self._takeoff_height = self.params["MIS_TAKEOFF_ALT"]
        self._offboard_sp: Setpoint | None = None
        self._offboard_sp_raw: tuple[int, int, tuple[float, ...]] | None = None
        self._last_setpoint_time: float | None = None
        self._failsafe_reason: str | None = None
        self._home: tuple[float, float, float, float] | None = None  # x, y, z (m), yaw (rad)
        self._landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self._recent: dict[tuple[Any, ...], _Recent] = {}
        self._statustext_id = 0
        self._intervals: dict[str, float | None] = {}
        self._next_due: dict[str, float] = {}
        for name in DEFAULT_STREAM_RATES_HZ:
            self._intervals[name] = self._default_interval(name)
            self._next_due[name] = self._boot
        self._next_heartbeat = self._boot
        self._state: VehicleState = plant.state()
        plant.set_armed(False)

        self._handlers: dict[str, Callable[[Any, float], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SET_MODE": self._on_set_mode,
        }
        self._commands: dict[int, Callable[[tuple[float, ...], float], int]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
        }
        # Answers without side effects: a repeat is answered afresh, not from the cache.
        self._queries = frozenset(
            {
                mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                mavlink.MAV_CMD_REQUEST_MESSAGE,
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                mavlink.MAV_CMD_GET_HOME_POSITION,
            }
        )
        self._senders: dict[str, Callable[[float], bool]] = {
            "HEARTBEAT": self._send_heartbeat,
            "SYS_STATUS": self._send_sys_status,
            "ATTITUDE": self._send_attitude,
            "LOCAL_POSITION_NED": self._send_local_position,
            "EXTENDED_SYS_STATE": self._send_extended_sys_state,
            "DISTANCE_SENSOR": self._send_distance_sensor,
            "HOME_POSITION": self._send_home_position,
            "POSITION_TARGET_LOCAL_NED": self._send_position_target,
            "AUTOPILOT_VERSION": self._send_autopilot_version,
        }

    # ================================================================== public state
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> Px4Mode:
        return self._mode

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE as of the last step (1 on ground, 2 in air, 3 takeoff, 4 landing)."""
        return self._landed_state

    @property
    def boot_time(self) -> float:
        """Start time (s, clock terms); time_boot_ms counts from here."""
        return self._boot

    @property
    def home(self) -> tuple[float, float, float] | None:
        """Home position (m, local NED), set when the position first becomes valid and at arming."""
        return None if self._home is None else self._home[:3]

    @property
    def last_setpoint_time(self) -> float | None:
        """Time (s) of the last valid offboard setpoint."""
        return self._last_setpoint_time

    @property
    def failsafe_active(self) -> bool:
        return self._failsafe_reason is not None

    @property
    def failsafe_time(self) -> float | None:
        """Time (s) of the last offboard-loss failsafe, None if none yet."""
        return self.failsafe_log[-1].time if self.failsafe_log else None

    def position_valid(self, now: float | None = None) -> bool:
        """The position estimate is valid at ``now`` (s): warm-up over and no injected fault."""
        t = self._now if now is None else now
        return not self.position_fault and t - self._boot >= self.config.estimator_warmup_s - _EPS

    def stream_interval(self, name: str) -> float | None:
        """Current interval (s) of stream ``name`` (a message name), None when off."""
        if name == "HEARTBEAT":
            return HEARTBEAT_PERIOD_S
        return self._intervals[name]

    def arming_blocker(self, now: float | None = None) -> str | None:
        """Why arming would be refused now (the pre-arm checks), or None when it would not be."""
        t = self._now if now is None else now
        if not self.position_valid(t):
            return "no valid position estimate"
        if not self._state.landed:
            return "not landed"
        if self._failsafe_reason is not None:
            return f"failsafe active ({self._failsafe_reason})"
        if self._mode == MODE_OFFBOARD and not self._offboard_signal(t):
            return "no offboard setpoint stream"
        return None

    # ================================================================== driving
    def step(self, now: float | None = None) -> None:
        """One cycle at ``now`` (s, default ``clock.now()``): handle every pending message, run the
        mode logic against the plant's current state, send the telemetry that is due."""
        now = self._time(now)
        self.poll(now)
        self._update(now)
        self._send_streams(now)

    def poll(self, now: float | None = None) -> int:
        """Receive and handle every pending message (answers go out at once); returns how many
        were handled. Receiving never raises: errors are counted."""
        now = self._time(now)
        self._state = self.plant.state()
        handled = 0
        for _ in range(self.config.max_messages_per_poll):
            try:
                msg = self.connection.recv_msg()
            except Exception as exc:  # a socket or parser error must not stop the vehicle
                self.receive_errors += 1
                self.last_error = f"receive: {exc!r}"
                break
            if msg is None:
                break
            handled += self._dispatch(msg, now)
        return handled

    def handle_bytes(self, data: bytes, now: float | None = None) -> int:
        """Feed raw received bytes through the link's parser and handlers, as :meth:`poll` does
        with what the link delivers; returns how many messages were handled. Never raises."""
        now = self._time(now)
        self._state = self.plant.state()
        handled = 0
        chunk = bytes(data)
        for _ in range(len(chunk) + 2):
            try:
                msg = self.connection.mav.parse_char(chunk)
            except Exception as exc:
                self.receive_errors += 1
                self.last_error = f"parse: {exc!r}"
                chunk = b""
                continue
            chunk = b""
            if msg is None:
                break
            handled += self._dispatch(msg, now)
        return handled

    def run(self, stop: threading.Event, period: float = 0.01, step_plant: bool = True,
            before_step: Callable[[float], None] | None = None) -> None:
        """Real-time loop on the calling thread until ``stop`` is set: every ``period`` s step the
        plant by the elapsed clock time (if ``step_plant``), call ``before_step(now)`` (e.g. fault
        injection, on this thread) and then :meth:`step`. Missed periods are skipped, not caught up."""
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period must be > 0 s, got {period}")
        last = self.clock.now()
        deadline = last
        while not stop.is_set():
            now = self.clock.now()
            if step_plant and now > last:
                self.plant.step(now - last)
            last = now
            if before_step is not None:
                before_step(now)
            self.step(now)
            deadline += period
            if deadline < now:
                deadline = now + period
            self.clock.sleep_until(deadline)

    def _timestamp_arrivals(self) -> None:
        """On a pymavlink UDP link: read datagrams with their kernel receive time (SO_TIMESTAMPNS)."""
        conn = self.connection
        port = getattr(conn, "port", None)
        if not isinstance(port, socket.socket) or port.type != socket.SOCK_DGRAM \
                or not sys.platform.startswith("linux"):
            return
        try:
            port.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            return
        space = socket.CMSG_SPACE(16)

        def recv(_n: int | None = None) -> bytes | str:
            try:
                data, ancillary, _flags, source = port.recvmsg(65535, space)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return ""
                raise
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                    sec, nsec = struct.unpack("qq", payload[:16])
                    self.last_arrival_wall = sec + nsec * 1e-9
            if getattr(conn, "udp_server", False):
                conn.clients.add(source)
                conn.clients_last_alive[source] = time.time()
            return data

        conn.recv = recv

    def close(self) -> None:
        """Close the link if this object opened it."""
        if self._own_connection:
            self.connection.close()

    def send_statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """Send STATUSTEXT (ASCII; texts over 50 characters go in chunks with an id)."""
        now = self._now
        self.statustext_log.append(StatusTextRecord(now, severity, text))
        log.info("statustext %d: %s", severity, text)
        raw = text.encode("ascii", errors="replace")
        if len(raw) <= 50:
            self._send(self.connection.mav.statustext_encode(severity, raw, 0, 0))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._send(self.connection.mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    # ================================================================== receive side
    def _time(self, now: float | None) -> float:
        t = self.clock.now() if now is None else float(now)
        self._now = t
        return t

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's hook for an unsigned or badly signed message: accept only the allow-list."""
        if msg_id in self.config.unsigned_allowed:
            return True
        self.refused_unsigned += 1
        self.refused_by_type[_msg_name(msg_id)] += 1
        self.refused_log.append(RefusedRecord(self._now, _msg_name(msg_id)))
        return False

    def _dispatch(self, msg: Any, now: float) -> int:
        """Count and handle one received message; returns 1 when it reached a handler."""
        try:
            kind = msg.get_type()
            self.received[kind] += 1
            if not self.responsive:
                self.dropped_unresponsive += 1
                if kind == "SET_POSITION_TARGET_LOCAL_NED":
                    self.setpoint_log.append(SetpointRecord(now, int(msg.time_boot_ms), "dropped",
                                                            arrival_wall=self.last_arrival_wall))
                return 0
            if kind == "BAD_DATA":
                self.bad_data += 1
                return 0
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src == (self.config.system_id, self.config.component_id):
                return 0  # our own echo
            if (
                self.config.signing_key is not None
                and not msg.get_signed()
                and msg.get_msgId() not in self.config.unsigned_allowed
            ):
                self.refused_unsigned += 1
                self.refused_by_type[kind] += 1
                self.refused_log.append(RefusedRecord(now, kind))
                return 0
            handler = self._handlers.get(kind)
            if handler is None:
                return 0
            handler(msg, now)
            return 1
        except Exception as exc:  # a malformed message must never stop the vehicle
            self.handler_errors += 1
            self.last_error = f"handler: {exc!r}"
            log.exception("error handling a received message")
            return 0

    def _for_us(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.config.system_id) and target_component in (0, self.config.component_id)

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        self.peer_heartbeats[(msg.get_srcSystem(), msg.get_srcComponent())] = now

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, msg: Any, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, now, "COMMAND_LONG", msg.command, params, msg.confirmation)

    def _on_command_int(self, msg: Any, now: float) -> None:
        x = math.nan if msg.x == _INT32_MAX else float(msg.x)
        y = math.nan if msg.y == _INT32_MAX else float(msg.y)
        params = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
        self._command(msg, now, "COMMAND_INT", msg.command, params, None)

    def _command(
        self, msg: Any, now: float, kind: str, command: int, params: tuple[float, ...], confirmation: int | None
    ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.commands_not_for_us += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        params = tuple(float(p) for p in params)
        key = (kind, src, command, struct.pack("<7d", *params))
        window = self.config.duplicate_window_s
        for k in [k for k, r in self._recent.items() if now - r.time > window]:
            del self._recent[k]
        prev = self._recent.get(key)
        duplicate = (
            command not in self._queries
            and prev is not None
            and (confirmation is None or confirmation > prev.confirmation)
        )
        if duplicate:
            assert prev is not None
            result = prev.result
            prev.confirmation = confirmation if confirmation is not None else prev.confirmation
            self.duplicate_commands += 1
        else:
            handler = self._commands.get(command)
            if handler is None:
                result = mavlink.MAV_RESULT_UNSUPPORTED
                self.unsupported_commands += 1
            else:
                result = handler(params, now)
            self._recent[key] = _Recent(now, confirmation or 0, result)
        self.commands_handled += 1
        self.command_log.append(CommandRecord(now, kind, command, params, src, result, duplicate, msg.get_signed()))
        self._send(
            self.connection.mav.command_ack_encode(command, result, 0, 0, src[0], src[1])
        )

    def _refuse(self, text: str) -> int:
        self.send_statustext(text, mavlink.MAV_SEVERITY_CRITICAL)
        return self.config.refusal_result

    def _cmd_arm_disarm(self, p: tuple[float, ...], now: float) -> int:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self._armed:
                return mavlink.MAV_RESULT_ACCEPTED
            blocker = None if force else self.arming_blocker(now)
            if blocker is not None:
                return self._refuse(f"Arming denied: {blocker}")
            self._set_armed(True, now, "forced arm command" if force else "arm command")
            return mavlink.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self._armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not force and not self._state.landed:
                return self._refuse("Disarming denied: not landed")
            self._set_armed(False, now, "forced disarm command" if force else "disarm command")
            return mavlink.MAV_RESULT_ACCEPTED
        self.send_statustext("Arm/disarm: param1 must be 1 or 0", mavlink.MAV_SEVERITY_WARNING)
        return mavlink.MAV_RESULT_DENIED

    def _cmd_takeoff(self, p: tuple[float, ...], now: float) -> int:
        if not self.position_valid(now):
            return self._refuse("Takeoff denied: no valid position estimate")
        altitude = p[6]  # AMSL, as PX4 reads param7; NaN: MIS_TAKEOFF_ALT above the floor
        height = altitude - self._home_amsl() if math.isfinite(altitude) else self.params["MIS_TAKEOFF_ALT"]
        if not (math.isfinite(height) and height > 0.0):
            self.send_statustext("Takeoff denied: altitude below home", mavlink.MAV_SEVERITY_CRITICAL)
            return mavlink.MAV_RESULT_DENIED
        self._takeoff_height = height
        self._clear_failsafe()
        self._set_mode(MODE_TAKEOFF, now, "NAV_TAKEOFF")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, _p: tuple[float, ...], now: float) -> int:
        self._clear_failsafe()
        self._set_mode(MODE_LAND, now, "NAV_LAND")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: tuple[float, ...], now: float) -> int:
        base, main = _as_int(p[0]), _as_int(p[1])
        sub = 0 if math.isnan(p[2]) else _as_int(p[2])
        if base is None or not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.send_statustext("Set mode: only PX4 custom modes are supported", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        if main is None or sub is None or not (0 <= main <= 255 and 0 <= sub <= 255):
            self.send_statustext("Set mode: invalid main/sub mode", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_DENIED
        return self._request_mode(Px4Mode(main, sub), now, "DO_SET_MODE")

    def _request_mode(self, mode: Px4Mode, now: float, reason: str) -> int:
        if mode not in SUPPORTED_MODES:
            return self._refuse(f"Switching to {mode.name} is not supported")
        if mode in _NEEDS_POSITION and not self.position_valid(now):
            return self._refuse(f"Switching to {mode.name} denied: no valid position estimate")
        if mode == MODE_OFFBOARD and not self._offboard_signal(now):
            return self._refuse("Switching to OFFBOARD denied: no setpoint stream")
        if mode == MODE_TAKEOFF:
            self._takeoff_height = self.params["MIS_TAKEOFF_ALT"]
        self._clear_failsafe()
        self._set_mode(mode, now, reason)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg: Any, now: float) -> None:
        if msg.target_system not in (0, self.config.system_id):
            return
        mode = Px4Mode.from_custom_mode(msg.custom_mode)
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = mavlink.MAV_RESULT_DENIED
        else:
            result = self._request_mode(mode, now, "SET_MODE")
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        params = (float(msg.base_mode), float(mode.main), float(mode.sub), math.nan, math.nan, math.nan, math.nan)
        self.commands_handled += 1
        self.command_log.append(CommandRecord(now, "SET_MODE", 11, params, src, result, False, msg.get_signed()))

    def _cmd_set_message_interval(self, p: tuple[float, ...], now: float) -> int:
        msg_id = _as_int(p[0])
        name = _msg_name(msg_id) if msg_id is not None else None
        if name not in DEFAULT_STREAM_RATES_HZ or not math.isfinite(p[1]):
            return mavlink.MAV_RESULT_DENIED  # heartbeat (fixed 1 Hz) or not a stream of ours
        assert name is not None
        interval_us = p[1]
        if interval_us == -1.0:
            interval: float | None = None
        elif interval_us == 0.0:
            interval = self._default_interval(name)
        elif interval_us > 0.0:
            interval = interval_us * 1e-6
        else:
            return mavlink.MAV_RESULT_DENIED
        self._intervals[name] = interval
        self._next_due[name] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p: tuple[float, ...], _now: float) -> int:
        msg_id = _as_int(p[0])
        if msg_id is None or not 0 <= msg_id <= 0xFFFF:
            return mavlink.MAV_RESULT_DENIED
        name = _msg_name(msg_id)
        if name == "HEARTBEAT":
            interval_us = round(HEARTBEAT_PERIOD_S * 1e6)
        elif name in DEFAULT_STREAM_RATES_HZ:
            interval = self._intervals[name]
            interval_us = -1 if interval is None else max(1, round(interval * 1e6))
        else:
            interval_us = 0  # not available
        self._send(self.connection.mav.message_interval_encode(msg_id, interval_us))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: tuple[float, ...], now: float) -> int:
        msg_id = _as_int(p[0])
        name = _msg_name(msg_id) if msg_id is not None else ""
        sender = self._senders.get(name)
        if sender is None:
            return mavlink.MAV_RESULT_DENIED
        if not sender(now):  # e.g. no home yet, no valid position: ask again later
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, _p: tuple[float, ...], now: float) -> int:
        self._send_autopilot_version(now)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, _p: tuple[float, ...], now: float) -> int:
        return mavlink.MAV_RESULT_ACCEPTED if self._send_home_position(now) else mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    # ------------------------------------------------------------------ offboard setpoints
    def _on_setpoint(self, msg: Any, now: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        sp = self._decode_setpoint(msg)
        target = (float(msg.x), float(msg.y), float(msg.z), float(msg.vx), float(msg.vy), float(msg.vz),
                  float(msg.yaw), float(msg.type_mask))
        signed = bool(msg.get_signed())
        if sp is None:
            self.setpoints_refused += 1
            self.setpoint_log.append(SetpointRecord(now, int(msg.time_boot_ms), "refused", target, signed,
                                                    self.last_arrival_wall))
            return
        applied = self._armed and self._mode == MODE_OFFBOARD
        self.setpoint_log.append(SetpointRecord(now, int(msg.time_boot_ms), "applied" if applied else "accepted",
                                                target, signed, self.last_arrival_wall))
        self.setpoints_accepted += 1
        self._offboard_sp = sp
        self._offboard_sp_raw = (
            msg.coordinate_frame,
            msg.type_mask,
            (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate),
        )
        self._last_setpoint_time = now
        if self._armed and self._mode == MODE_OFFBOARD:
            self.plant.set_setpoint(sp)

    def _decode_setpoint(self, msg: Any) -> Setpoint | None:
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return None
        pos = [math.nan] * 3
        vel = [math.nan] * 3
        for i, (value, bit) in enumerate(zip((msg.x, msg.y, msg.z), _MASK_POS, strict=True)):
            if not mask & bit:
                pos[i] = value
        for i, (value, bit) in enumerate(zip((msg.vx, msg.vy, msg.vz), _MASK_VEL, strict=True)):
            if not mask & bit:
                vel[i] = value
        yaw = msg.yaw if not mask & _MASK_YAW else math.nan
        yaw_rate = msg.yaw_rate if not mask & _MASK_YAW_RATE else math.nan
        used = [v for i, v in enumerate(pos) if not mask & _MASK_POS[i]]
        used += [v for i, v in enumerate(vel) if not mask & _MASK_VEL[i]]
        used += [v for v, bit in ((msg.yaw, _MASK_YAW), (msg.yaw_rate, _MASK_YAW_RATE)) if not mask & bit]
        if not all(math.isfinite(v) for v in used):
            return None
        if any(math.isnan(p) and math.isnan(v) for p, v in zip(pos, vel, strict=True)):
            return None  # an axis with neither position nor velocity (e.g. acceleration only)
        if frame == mavlink.MAV_FRAME_BODY_NED:
            if not all(math.isnan(p) for p in pos) or any(math.isnan(v) for v in vel[:2]):
                return None
            heading = self._state.attitude[2]
            c, s = math.cos(heading), math.sin(heading)
            vel[0], vel[1] = c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]
        # Speed limits on whatever velocity there is (targets and feed-forward alike).
        vmax = self.params["MPC_XY_VEL_MAX"]
        if not math.isnan(vel[0]) and not math.isnan(vel[1]):
            speed = math.hypot(vel[0], vel[1])
            if speed > vmax:
                vel[0], vel[1] = vel[0] * vmax / speed, vel[1] * vmax / speed
        else:
            for i in (0, 1):
                if not math.isnan(vel[i]):
                    vel[i] = min(max(vel[i], -vmax), vmax)
        if not math.isnan(vel[2]):
            vel[2] = min(max(vel[2], -self.params["MPC_Z_VEL_MAX_UP"]), self.params["MPC_Z_VEL_MAX_DN"])
        if not math.isnan(yaw):
            yaw = wrap_pi(yaw)
        return Setpoint((pos[0], pos[1], pos[2]), (vel[0], vel[1], vel[2]), yaw=yaw, yaw_rate=yaw_rate)

    def _offboard_signal(self, now: float) -> bool:
        t = self._last_setpoint_time
        return t is not None and now - t <= self.params["COM_OF_LOSS_T"] + _EPS

    # ------------------------------------------------------------------ parameters
    def _send_param(self, name: str) -> None:
        spec = self.params.spec(name)
        self._send(
            self.connection.mav.param_value_encode(
                name.encode("ascii"), self.params.wire_value(name), spec.param_type, len(self.params),
                self.params.index(name),
            )
        )

    def _on_param_request_list(self, msg: Any, _now: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.params:
            self._send_param(name)

    def _on_param_request_read(self, msg: Any, _now: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:
            if msg.param_index >= len(self.params):
                self.param_errors += 1
                return
            self._send_param(self.params.specs[msg.param_index].name)
            return
        if msg.param_id not in self.params:
            self.param_errors += 1
            return
        self._send_param(msg.param_id)

    def _on_param_set(self, msg: Any, now: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = msg.param_id
        if name not in self.params:
            self.param_errors += 1
            self.param_log.append(ParamSetRecord(now, name, math.nan, False, "unknown parameter"))
            self.send_statustext(f"Param set: unknown parameter {name}", mavlink.MAV_SEVERITY_WARNING)
            return
        spec = self.params.spec(name)
        value = decode_wire_value(msg.param_value, spec.param_type)
        if msg.param_type != spec.param_type:
            reason: str | None = f"type mismatch (is {spec.param_type}, got {msg.param_type})"
        else:
            reason = spec.check(value)
        if reason is None:
            self.params.set(name, value)
        else:
            self.param_errors += 1
            self.send_statustext(f"Param {name} refused: {reason}"[:100], mavlink.MAV_SEVERITY_WARNING)
        self.param_log.append(ParamSetRecord(now, name, value, reason is None, reason or ""))
        self._send_param(name)  # the echo: the new value, or the unchanged one when refused

    # ================================================================== vehicle logic
    def _default_interval(self, name: str) -> float | None:
        hz = self.config.stream_rates_hz.get(name, DEFAULT_STREAM_RATES_HZ[name])
        return None if hz <= 0.0 else 1.0 / hz

    def _home_amsl(self) -> float:
        z = 0.0 if self._home is None else self._home[2]
        return self.config.home_altitude_m - z

    def _set_home(self, now: float) -> None:
        st = self._state
        self._home = (st.position[0], st.position[1], st.position[2], st.attitude[2])
        self._send_home_position(now)

    def _clear_failsafe(self) -> None:
        self._failsafe_reason = None

    def _set_armed(self, armed: bool, now: float, reason: str) -> None:
        self._armed = armed
        self.plant.set_armed(armed)
        self.arm_log.append(ArmRecord(now, armed, reason))
        if armed:
            self._armed_at = now
            self._airborne_since_arm = False
            self._landed_since = None
            self._set_home(now)
            self._apply_mode(now)
            self.send_statustext(f"Armed by {reason}", mavlink.MAV_SEVERITY_INFO)
        else:
            self._takeoff_active = False
            self.send_statustext(f"Disarmed by {reason}", mavlink.MAV_SEVERITY_INFO)

    def _set_mode(
        self, mode: Px4Mode, now: float, reason: str, hold_at: tuple[float, float, float] | None = None
    ) -> None:
        previous = self._mode
        self._mode = mode
        if mode != previous:
            self.mode_log.append(ModeRecord(now, mode, previous, reason))
            log.info("mode %s -> %s (%s)", previous.name, mode.name, reason)
        self._takeoff_active = False
        self._apply_mode(now, hold_at)

    def _apply_mode(self, _now: float, hold_at: tuple[float, float, float] | None = None) -> None:
        """Tell the plant what the current mode flies (nothing while disarmed); the holding modes
        hold ``hold_at`` (m, NED) or else the current position."""
        if not self._armed:
            return
        st = self._state
        if self._mode in _HOLDING_MODES or (self._mode == MODE_OFFBOARD and self._offboard_sp is None):
            self.plant.set_setpoint(Setpoint.hold(hold_at if hold_at is not None else st.position, st.attitude[2]))
        elif self._mode == MODE_TAKEOFF:
            self._takeoff_active = True
            self._takeoff_height = max(self._takeoff_height, st.height_above_floor)  # in the air: never down
            self.plant.takeoff(self._takeoff_height, self.params["MPC_TKO_SPEED"])
        elif self._mode == MODE_LAND:
            self.plant.land(self.params["MPC_LAND_SPEED"])
        elif self._mode == MODE_OFFBOARD and self._offboard_sp is not None:
            self.plant.set_setpoint(self._offboard_sp)

    def _offboard_failsafe(self, now: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        targets = {OBL_ACT_POSITION: MODE_POSCTL, OBL_ACT_LAND: MODE_LAND, OBL_ACT_HOLD: MODE_HOLD}
        target = targets.get(action, MODE_LAND)
        self.failsafe_log.append(FailsafeRecord(now, self._last_setpoint_time, action, target))
        self._set_mode(target, now, "failsafe: offboard lost")
        self._failsafe_reason = "offboard lost"
        what = {MODE_POSCTL: "holding position", MODE_LAND: "landing", MODE_HOLD: "holding (AUTO.LOITER)"}[target]
        self.send_statustext(f"Failsafe: offboard control lost, {what}", mavlink.MAV_SEVERITY_CRITICAL)

    def _update(self, now: float) -> None:
        st = self._state = self.plant.state()
        if self._home is None and self.position_valid(now):
            self._set_home(now)
        if self._armed:
            if self._mode == MODE_OFFBOARD and not self._offboard_signal(now):
                self._offboard_failsafe(now)
            if (
                self._mode == MODE_TAKEOFF
                and self._takeoff_active
                and st.height_above_floor >= self._takeoff_height - self.config.takeoff_tolerance_m
            ):
                x, y, _ = st.position
                self._set_mode(MODE_HOLD, now, "takeoff complete", hold_at=(x, y, -self._takeoff_height))
            if not st.landed:
                self._airborne_since_arm = True
                self._landed_since = None
            elif not self._takeoff_active:
                if self._airborne_since_arm:
                    if self._landed_since is None:
                        self._landed_since = now
                    delay = self.params["COM_DISARM_LAND"]
                    if delay > 0.0 and now - self._landed_since >= delay - _EPS:
                        self._set_armed(False, now, "auto-disarm: landed")
                else:
                    delay = self.params["COM_DISARM_PRFLT"]
                    if delay > 0.0 and now - self._armed_at >= delay - _EPS:
                        self._set_armed(False, now, "auto-disarm: no takeoff")
        if self._armed and self._takeoff_active:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif st.landed or not self._armed:
            # As PX4's land detector: disarmed counts as landed (also while the vehicle settles the
            # last centimetres onto the floor after an auto-disarm, or falls after a forced one).
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self._armed and self._mode == MODE_LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        self._landed_state = landed

    # ================================================================== send side
    def _send(self, msg: Any) -> None:
        if not self.responsive:
            self.suppressed_sends += 1
            return
        try:
            self.connection.mav.send(msg)
        except OSError as exc:
            self.send_errors += 1
            self.last_error = f"send: {exc!r}"
            return
        self.sent[msg.get_type()] += 1

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._boot) * 1e3) & 0xFFFF_FFFF

    def _send_streams(self, now: float) -> None:
        if now >= self._next_heartbeat - _EPS:
            self._send_heartbeat(now)
            self._next_heartbeat += HEARTBEAT_PERIOD_S
            if self._next_heartbeat <= now:
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
        for name in DEFAULT_STREAM_RATES_HZ:
            interval = self._intervals[name]
            if interval is None or now < self._next_due[name] - _EPS:
                continue
            self._senders[name](now)
            due = self._next_due[name] + interval
            self._next_due[name] = due if due > now + _EPS else now + interval

    def _base_mode(self) -> int:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self._mode.main == PX4_MAIN_MANUAL:
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        elif self._mode.main == PX4_MAIN_POSCTL:
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        else:  # AUTO.*, OFFBOARD
            flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self._armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def _send_heartbeat(self, _now: float) -> bool:
        if not self._armed:
            status = mavlink.MAV_STATE_STANDBY
        elif self._failsafe_reason is not None:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE
        self._send(
            self.connection.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self._base_mode(), self._mode.custom_mode,
                status, 3,
            )
        )
        return True

    def _send_sys_status(self, now: float) -> bool:
        health = _SENSORS
        if not self.position_valid(now):
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if not self._armed and self.arming_blocker(now) is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        voltage_mv = min(65534, max(0, round(self.battery_voltage_v * 1000.0)))
        self._send(
            self.connection.mav.sys_status_encode(
                _SENSORS, _SENSORS, health, 250, voltage_mv, -1, int(self.battery_remaining_pct), 0, 0, 0, 0, 0, 0
            )
        )
        return True

    def _send_attitude(self, now: float) -> bool:
        st = self._state
        roll, pitch, yaw = st.attitude
        p, q, r = st.angular_velocity
        self._send(self.connection.mav.attitude_encode(self._boot_ms(now), roll, pitch, yaw, p, q, r))
        return True

    def _send_local_position(self, now: float) -> bool:
        if not self.position_valid(now):
            return False
        st = self._state
        values = (*st.position, *st.velocity)
        fault = self.telemetry_faults.get("LOCAL_POSITION_NED")
        if fault is not None:
            values = tuple(float(v) for v in fault(values))
        self._send(self.connection.mav.local_position_ned_encode(self._boot_ms(now), *values))
        return True

    def _send_extended_sys_state(self, _now: float) -> bool:
        self._send(
            self.connection.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state)
        )
        return True

    def _send_distance_sensor(self, now: float) -> bool:
        cfg = self.config
        height = self._state.height_above_floor
        fault = self.telemetry_faults.get("DISTANCE_SENSOR")
        if fault is not None:
            height = float(fault(height))
        in_range = cfg.range_min_m <= height <= cfg.range_max_m
        self._send(
            self.connection.mav.distance_sensor_encode(
                self._boot_ms(now),
                round(cfg.range_min_m * 100.0),
                round(cfg.range_max_m * 100.0),
                min(65535, max(0, round(height * 100.0))),
                mavlink.MAV_DISTANCE_SENSOR_LASER,
                0,
                mavlink.MAV_SENSOR_ROTATION_PITCH_270,
                255,
                0.0,
                0.0,
                (0.0, 0.0, 0.0, 0.0),
                100 if in_range else 1,
            )
        )
        return True

    def _send_home_position(self, now: float) -> bool:
        if self._home is None:
            return False
        x, y, z, yaw = self._home
        cfg = self.config
        lat0 = math.radians(cfg.home_latitude_deg)
        lat = cfg.home_latitude_deg + math.degrees(x / _EARTH_RADIUS_M)
        lon = cfg.home_longitude_deg + math.degrees(y / (_EARTH_RADIUS_M * max(math.cos(lat0), 1e-6)))
        q = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))
        self._send(
            self.connection.mav.home_position_encode(
                round(lat * 1e7), round(lon * 1e7), round((cfg.home_altitude_m - z) * 1e3),
                x, y, z, q, 0.0, 0.0, 0.0, int(max(0.0, now - self._boot) * 1e6),
            )
        )
        return True

    def _send_position_target(self, now: float) -> bool:
        if self._offboard_sp_raw is None or self._mode != MODE_OFFBOARD:
            return False
        frame, mask, v = self._offboard_sp_raw
        self._send(self.connection.mav.position_target_local_ned_encode(self._boot_ms(now), frame, mask, *v))
        return True

    def _send_autopilot_version(self, _now: float) -> bool:
        major, minor, patch = FLIGHT_SW_VERSION
        version = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # 0xFF: release build
        self._send(
            self.connection.mav.autopilot_version_encode(
                _CAPABILITIES, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                0x4A42_5349_4D51_5544,  # "JBSIMQUD"
                [0] * 18,
            )
        )
        return True
