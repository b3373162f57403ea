"""Simulated ODrive motor controllers (CANSimple, firmware 0.6 layout) on a python-can bus.

One :class:`SimulatedMotorController` is one axis (one CAN node) driving a :class:`MotorPlant`;
:class:`SimulatedMotorControllers` puts several of them on one bus (the spherical robot has two,
nodes 0 and 1 by default). Every frame goes through :mod:`drivers.canmotor.protocol` (the DBC).

Semantics (a subset of firmware 0.6, what the spherical robot uses):

* Axis states IDLE (1) and CLOSED_LOOP_CONTROL (8). A request for another state is refused:
  the state stays, Procedure_Result becomes INVALID_STATE (0.6 has no axis-error bit for it).
  CLOSED_LOOP_CONTROL with an error active is refused (Procedure_Result DISARMED) until
  Clear_Errors. Entering closed loop zeroes the velocity input and setpoint, feeds the watchdog,
  and Procedure_Result becomes BUSY; a requested IDLE ends it with CANCELLED, an error with
  DISARMED.
* Controller modes: VELOCITY_CONTROL with input mode PASSTHROUGH (the setpoint is Input_Vel) or
  VEL_RAMP (the setpoint moves to Input_Vel at ``vel_ramp_rate``); others are refused. The
  setpoint is clamped to ±Velocity_Limit (Set_Limits). Set_Input_Pos, Set_Input_Torque, the
  trajectory limits and gains are stored and have no effect in velocity control.
* Watchdog: fed by Set_Input_Vel; in closed loop, ``watchdog_timeout_s`` (≤ 1 s) without a feed
  disarms the axis (IDLE) and sets WATCHDOG_TIMER_EXPIRED in the heartbeat's Axis_Error.
* Estop: IDLE and ESTOP_REQUESTED. Clear_Errors clears the active errors and the disarm reason
  (the axis stays IDLE). Reboot (action 0 or 2): silent for ``reboot_time_s``, then a fresh
  boot (IDLE, no errors, configured limits and modes, encoder position restarting at 0).
* Cyclic: Heartbeat every ``heartbeat_period_s`` (100 ms), Get_Encoder_Estimates every
  ``encoder_period_s`` (10 ms); the other Get_* messages are off by default. Every Get_* and
  Heartbeat is answered at once when asked with an RTR frame (or an empty data frame).
* Malformed frames (anything :func:`~drivers.canmotor.protocol.from_message` rejects, non-finite
  values, data frames of messages only a controller sends, frames while rebooting) are counted
  in ``frames_rejected`` / ``rejections`` and ignored. Well-formed commands the state machine
  refuses are counted in ``commands_refused`` and logged; they change only Procedure_Result.

Time: everything is driven by the time passed in (s, a :class:`~core.clock.Clock`'s
``now()``), never by a clock read inside the logic. :meth:`SimulatedMotorController.handle_frame`
and :meth:`~SimulatedMotorController.update` first run the controller up to that time, event by
event in time order (watchdog expiry, reboot end, each cyclic message at its own due time, the
plant integrated between them), and return the frames to transmit, each stamped with its event
time. A frame is taken to arrive at the time it is handled. So the same code runs

* in lock step (tests, in-process HIL): the caller advances a ``SimClock`` and calls
  ``step(now)`` (or :meth:`~SimulatedMotorControllers.follow` the clock), and every cyclic
  message comes out exactly on schedule, however coarse the steps (a stream more than
  ``max_catch_up_s`` behind skips ahead instead, counted in ``cyclic_skipped``);
* in real time: :meth:`~SimulatedMotorControllers.serve` (or ``start()``, a thread) blocks on
  the bus until the next frame or the next event, with a ``WallClock``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Protocol, runtime_checkable

import can

from core.clock import Clock, SimClock, WallClock
from drivers.canmotor import protocol
from drivers.canmotor.errors import ProtocolError
from drivers.canmotor.protocol import (
    AxisError,
    AxisState,
    ControlMode,
    DecodedFrame,
    InputMode,
    ProcedureResult,
    RebootAction,
)

_log = logging.getLogger(__name__)

#: Upper bound of the watchdog timeout (s): the project never lets a motor run longer unfed.
MAX_WATCHDOG_TIMEOUT_S = 1.0
#: Longest plant integration step while a velocity ramp is moving (s).
RAMP_SUBSTEP_S = 1e-3
#: Events due within this much (s) after the time run to are taken as due (float rounding of
#: a lock-step caller's times).
TIME_EPSILON_S = 1e-9
#: Default length of the command log (entries).
HISTORY_LENGTH = 100_000
_TWO_PI = 2.0 * math.pi
_SUPPORTED_INPUT_MODES = frozenset({InputMode.PASSTHROUGH, InputMode.VEL_RAMP})


# --------------------------------------------------------------------------------------- plant
@dataclass(frozen=True, slots=True)
class MotorMeasurement:
    """What the axis measures: shaft position (rev, unwrapped), velocity (rev/s), torque (Nm)."""

    position: float
    velocity: float
    torque: float


@runtime_checkable
class MotorPlant(Protocol):
    """The mechanics behind one axis. The controller sets the velocity setpoint, advances the
    plant between its events, and reads the measurement; a plant stepped by an outer world
    (e.g. a pybullet robot on the simulation clock) may do nothing in ``advance``."""

    def set_velocity_setpoint(self, velocity: float | None) -> None:
        """Velocity setpoint (rev/s) of the closed loop; None: disarmed, no torque (coasting)."""
        ...

    def advance(self, dt: float) -> None:
        """Integrate ``dt`` > 0 s under the current setpoint."""
        ...

    def measure(self) -> MotorMeasurement:
        """The current measurement."""
        ...


@dataclass(frozen=True)
class FirstOrderPlantConfig:
    """First-order velocity lag: ``time_constant_s`` (s) when armed, ``coast_time_constant_s`` (s)
    of the velocity decay when disarmed, shaft ``inertia_kgm2`` (kg·m², for the torque)."""

    time_constant_s: float = 0.05
    coast_time_constant_s: float = 0.5
    inertia_kgm2: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("time_constant_s", "coast_time_constant_s", "inertia_kgm2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")


class FirstOrderPlant:
    """Default plant: the velocity follows the setpoint with a first-order lag (exact
    discretisation, any step size); the torque is inertia × angular acceleration."""

    def __init__(self, config: FirstOrderPlantConfig | None = None, position: float = 0.0) -> None:
        self.config = config if config is not None else FirstOrderPlantConfig()
        self.position = float(position)
        self.velocity = 0.0
        self.setpoint: float | None = None

    def set_velocity_setpoint(self, velocity: float | None) -> None:
        self.setpoint = None if velocity is None else float(velocity)

    def advance(self, dt: float) -> None:
        if dt <= 0.0:
            return
        armed = self.setpoint is not None
        target = self.setpoint if self.setpoint is not None else 0.0
        tau = self.config.time_constant_s if armed else self.config.coast_time_constant_s
        decay = math.exp(-dt / tau)
        error = self.velocity - target
        self.position += target * dt + error * tau * (1.0 - decay)
        self.velocity = target + error * decay

    def measure(self) -> MotorMeasurement:
        torque = 0.0
        if self.setpoint is not None:
            acceleration = (self.setpoint - self.velocity) / self.config.time_constant_s  # rev/s²
            torque = self.config.inertia_kgm2 * _TWO_PI * acceleration
        return MotorMeasurement(self.position, self.velocity, torque)


# ---------------------------------------------------------------------------------- controller
def _cycle(name: str, fallback: float) -> float:
    cycle = protocol.cycle_time_s(name)
    return cycle if cycle is not None else fallback


@dataclass(frozen=True)
class ControllerConfig:
    """One simulated axis. Periods and times in s (a period of 0 turns that cyclic message off),
    velocities in rev/s, ``vel_ramp_rate`` in rev/s², currents in A, ``torque_constant`` in Nm/A,
    ``bus_voltage`` in V, temperatures in °C; versions are (major, minor, revision/variant)."""

    node_id: int = 0
    heartbeat_period_s: float = _cycle("Heartbeat", 0.1)
    encoder_period_s: float = _cycle("Get_Encoder_Estimates", 0.01)
    error_period_s: float = 0.0
    iq_period_s: float = 0.0
    temperature_period_s: float = 0.0
    bus_voltage_period_s: float = 0.0
    torques_period_s: float = 0.0
    powers_period_s: float = 0.0
    watchdog_timeout_s: float = 0.5
    vel_limit: float = 10.0
    current_limit: float = 10.0
    vel_ramp_rate: float = 10.0
    control_mode: ControlMode = ControlMode.VELOCITY_CONTROL
    input_mode: InputMode = InputMode.PASSTHROUGH
    torque_constant: float = 0.05
    bus_voltage: float = 24.0
    fet_temperature: float = 30.0
    motor_temperature: float = 30.0
    reboot_time_s: float = 0.5
    max_catch_up_s: float = 0.1
    protocol_version: int = 2
    hardware_version: tuple[int, int, int] = (4, 4, 58)
    firmware_version: tuple[int, int, int] = (0, 6, 10)
    history: int = HISTORY_LENGTH

    def __post_init__(self) -> None:
        if isinstance(self.node_id, bool) or not 0 <= self.node_id <= protocol.NODE_ID_MAX:
            raise ValueError(f"node_id must be in 0..{protocol.NODE_ID_MAX}, got {self.node_id!r}")
        for name, _ in _CYCLIC:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0 (0 = off), got {value!r}")
        if not (0.0 < self.watchdog_timeout_s <= MAX_WATCHDOG_TIMEOUT_S):
            raise ValueError(f"watchdog_timeout_s must be in (0, {MAX_WATCHDOG_TIMEOUT_S}] s, "
                             f"got {self.watchdog_timeout_s!r}")
        for name in ("vel_limit", "current_limit", "vel_ramp_rate", "torque_constant", "bus_voltage",
                     "max_catch_up_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.reboot_time_s) and self.reboot_time_s >= 0):
            raise ValueError(f"reboot_time_s must be finite and >= 0, got {self.reboot_time_s!r}")
        if self.control_mode != ControlMode.VELOCITY_CONTROL or self.input_mode not in _SUPPORTED_INPUT_MODES:
            raise ValueError(f"only VELOCITY_CONTROL with PASSTHROUGH or VEL_RAMP is simulated, got "
                             f"{self.control_mode!r} / {self.input_mode!r}")
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history!r}")


#: (config field, message) of every cyclic message, in the order sent when due together.
_CYCLIC: tuple[tuple[str, str], ...] = (
    ("heartbeat_period_s", "Heartbeat"),
    ("encoder_period_s", "Get_Encoder_Estimates"),
    ("error_period_s", "Get_Error"),
    ("iq_period_s", "Get_Iq"),
    ("temperature_period_s", "Get_Temperature"),
    ("bus_voltage_period_s", "Get_Bus_Voltage_Current"),
    ("torques_period_s", "Get_Torques"),
    ("powers_period_s", "Get_Powers"),
)

# Event priorities at equal times: state changes first, so a heartbeat due then reports them.
_EV_REBOOT_DONE, _EV_WATCHDOG, _EV_CYCLIC = 0, 1, 2


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """A well-formed command at ``time`` (s): message name, its signals, whether the controller
    carried it out (``accepted``), a short ``note`` (why refused, or what it did) and ``bus_time``:
    the frame's timestamp on the bus (s, the sender's clock: UNIX s on a python-can bus), when it
    had one."""

    time: float
    name: str
    signals: Mapping[str, float | int]
    accepted: bool
    note: str = ""
    bus_time: float | None = None


@dataclass
class _Input:
    """The command inputs and settings a host writes (reset to the configuration on boot)."""

    control_mode: ControlMode
    input_mode: InputMode
    vel_limit: float
    current_limit: float
    input_vel: float = 0.0
    input_torque_ff: float = 0.0
    input_pos: float = 0.0
    input_torque: float = 0.0
    stored: dict[str, float] = field(default_factory=dict)


class SimulatedMotorController:
    """One simulated ODrive axis (one CAN node); see the module docstring for its semantics.

    ``plant`` defaults to a :class:`FirstOrderPlant`; ``clock`` (default ``WallClock``) gives the
    boot time and the time of :meth:`step` when none is passed; ``bus``, when given, is the
    python-can bus :meth:`step` and :meth:`serve` receive from and send on. Thread-safe.
    """

    def __init__(
        self,
        config: ControllerConfig | None = None,
        *,
        plant: MotorPlant | None = None,
        clock: Clock | None = None,
        bus: can.BusABC | None = None,
    ) -> None:
        self.config = config if config is not None else ControllerConfig()
        self.plant: MotorPlant = plant if plant is not None else FirstOrderPlant()
        self.clock: Clock = clock if clock is not None else WallClock()
        self.node_id = self.config.node_id
        self._lock = threading.RLock()
        self._bus = bus
        self._pump: SimulatedMotorControllers | None = None
        #: Well-formed commands, accepted or refused, oldest first.
        self.command_log: deque[CommandRecord] = deque(maxlen=self.config.history)
        self.frames_received = 0
        self.frames_other_node = 0
        self.frames_rejected = 0
        self.rejections: Counter[str] = Counter()
        self.last_rejection = ""
        self.frames_sent = 0
        self.requests_answered = 0
        self.commands_accepted = 0
        self.commands_refused = 0
        self.cyclic_skipped = 0
        self.boots = 0
        self._t = self.clock.now()
        self._reboot_done_at: float | None = None
        self._boot(self._t)

    # ------------------------------------------------------------------------- state (read)
    @property
    def axis_state(self) -> AxisState:
        return self._state

    @property
    def active_errors(self) -> AxisError:
        return AxisError(self._errors)

    @property
    def disarm_reason(self) -> AxisError:
        return AxisError(self._disarm_reason)

    @property
    def procedure_result(self) -> ProcedureResult:
        return self._procedure_result

    @property
    def control_mode(self) -> ControlMode:
        return self._in.control_mode

    @property
    def input_mode(self) -> InputMode:
        return self._in.input_mode

    @property
    def input_vel(self) -> float:
        """The last accepted Input_Vel (rev/s)."""
        return self._in.input_vel

    @property
    def vel_setpoint(self) -> float | None:
        """The velocity setpoint (rev/s) the plant is driven with; None while disarmed."""
        return self._setpoint if self._state == AxisState.CLOSED_LOOP_CONTROL else None

    @property
    def vel_limit(self) -> float:
        return self._in.vel_limit

    @property
    def current_limit(self) -> float:
        return self._in.current_limit

    @property
    def is_rebooting(self) -> bool:
        return self._reboot_done_at is not None

    @property
    def time(self) -> float:
        """The time (s) the controller has been run up to."""
        return self._t

    def estimates(self) -> MotorMeasurement:
        """Position (rev, from boot or Set_Absolute_Position), velocity (rev/s) and torque (Nm)
        as the controller reports them."""
        m = self.plant.measure()
        armed = self._state == AxisState.CLOSED_LOOP_CONTROL
        return MotorMeasurement(m.position - self._position_offset, m.velocity, m.torque if armed else 0.0)

    def next_event_time(self) -> float:
        """When (s) the next cyclic message, watchdog expiry or reboot end is due (inf: none)."""
        with self._lock:
            event = self._next_event()
            return event[0] if event is not None else math.inf

    # ------------------------------------------------------------------------- driving
    def handle_frame(self, msg: can.Message, now: float) -> list[can.Message]:
        """Run up to ``now`` (s), then take ``msg`` as arriving then; returns the frames to send."""
        with self._lock:
            out = self._run_until(now)
            now = self._t
            if msg.is_error_frame or msg.is_fd or msg.is_extended_id or not 0 <= msg.arbitration_id <= 0x7FF:
                routed_here = True  # no node id to route by: every node sees it as garbage
            else:
                routed_here = msg.arbitration_id >> protocol.CMD_ID_BITS == self.node_id
            if not routed_here:
                self.frames_other_node += 1
                return out
            self.frames_received += 1
            if self._reboot_done_at is not None:
                self._reject("rebooting", f"frame 0x{msg.arbitration_id:03X} while rebooting")
                return out
            try:
                frame = protocol.from_message(msg)
            except ProtocolError as exc:
                self._reject("malformed", str(exc))
                return out
            if frame.is_request:
                answer = self._build(frame.name, now)
                if answer is not None:
                    self.requests_answered += 1
                    out.append(answer)
                return out
            if protocol.is_requestable(frame.name):
                self._reject("unexpected", f"{frame.name} data frame for node {self.node_id}: a controller's message")
                return out
            self._command(frame, now, float(msg.timestamp) if msg.timestamp else None)
            return out

    def update(self, now: float) -> list[can.Message]:
        """Run up to ``now`` (s); returns the frames due by then (cyclic messages)."""
        with self._lock:
            return self._run_until(now)

    def inject_error(self, error: AxisError, now: float) -> None:
        """A device fault at ``now`` (s): the axis reports ``error`` (e.g. DRV_FAULT) as the firmware
        does for a motor or gate-driver failure: the bits go into Axis_Error (heartbeat) and, when
        armed, Disarm_Reason; the axis goes IDLE and refuses closed loop until Clear_Errors."""
        with self._lock:
            self._fault(AxisError(int(error)), now)

    def step(self, now: float | None = None) -> int:
        """With a bus: handle every frame waiting on it, run up to ``now`` (default the clock's
        ``now()``) and send what is due. Returns the number of frames received."""
        return self._bus_pump().step(now)

    def serve(self, stop: threading.Event, *, max_wait_s: float = 0.005) -> None:
        """With a bus: real-time loop until ``stop`` is set (see SimulatedMotorControllers.serve)."""
        self._bus_pump().serve(stop, max_wait_s=max_wait_s)

    def _bus_pump(self) -> SimulatedMotorControllers:
        if self._bus is None:
            raise RuntimeError("this controller has no bus: use handle_frame()/update(), or pass bus=")
        if self._pump is None:
            self._pump = SimulatedMotorControllers(self._bus, [self], clock=self.clock)
        return self._pump

    # ------------------------------------------------------------------------- time and events
    def _boot(self, now: float) -> None:
        cfg = self.config
        self.boots += 1
        self._state = AxisState.IDLE
        self._procedure_result = ProcedureResult.SUCCESS
        self._errors = 0
        self._disarm_reason = 0
        self._in = _Input(cfg.control_mode, cfg.input_mode, cfg.vel_limit, cfg.current_limit)
        self._setpoint = 0.0
        self._fed_at = now
        self._position_offset = self.plant.measure().position
        #: Cyclic schedule: message → (origin s, period s, k); due at origin + k·period (no drift).
        self._cyclic: dict[str, tuple[float, float, int]] = {
            name: (now, getattr(cfg, period), 1) for period, name in _CYCLIC if getattr(cfg, period) > 0
        }
        self._apply_setpoint()

    def _next_event(self) -> tuple[float, int, str] | None:
        events: list[tuple[float, int, str]] = []
        if self._reboot_done_at is not None:
            return (self._reboot_done_at, _EV_REBOOT_DONE, "")
        if self._state == AxisState.CLOSED_LOOP_CONTROL:
            events.append((self._fed_at + self.config.watchdog_timeout_s, _EV_WATCHDOG, ""))
        order = {name: i for i, (_, name) in enumerate(_CYCLIC)}
        for name, (t0, period, k) in self._cyclic.items():
            events.append((t0 + k * period, _EV_CYCLIC + order[name], name))
        return min(events) if events else None

    def _run_until(self, now: float) -> list[can.Message]:
        out: list[can.Message] = []
        if not math.isfinite(now) or now <= self._t:
            return out
        horizon = now - self.config.max_catch_up_s
        self._skip_stale(horizon)
        while (event := self._next_event()) is not None and event[0] <= now + TIME_EPSILON_S:
            at, kind, name = event
            self._integrate_to(at)
            if kind == _EV_REBOOT_DONE:
                self._reboot_done_at = None
                self._boot(at)
                self._skip_stale(horizon)
            elif kind == _EV_WATCHDOG:
                self._fault(AxisError.WATCHDOG_TIMER_EXPIRED, at)
            else:
                t0, period, k = self._cyclic[name]
                self._cyclic[name] = (t0, period, k + 1)
                msg = self._build(name, at)
                if msg is not None:
                    out.append(msg)
        self._integrate_to(now)
        return out

    def _skip_stale(self, horizon: float) -> None:
        """Move every cyclic message due before ``horizon`` (s) up to it: a stalled caller gets the
        schedule resumed, not a burst."""
        if self._reboot_done_at is not None:
            return
        for name, (t0, period, k) in self._cyclic.items():
            due = t0 + k * period
            if due < horizon:
                missed = math.ceil((horizon - due) / period)
                self._cyclic[name] = (t0, period, k + missed)
                self.cyclic_skipped += missed

    def _integrate_to(self, t: float) -> None:
        dt = t - self._t
        if dt <= 0.0:
            return
        ramping = (
            self._state == AxisState.CLOSED_LOOP_CONTROL
            and self._in.input_mode == InputMode.VEL_RAMP
            and self._setpoint != self._target()
        )
        if not ramping:
            self.plant.advance(dt)
        else:
            remaining = dt
            while remaining > 0.0:
                h = min(remaining, RAMP_SUBSTEP_S)
                target = self._target()
                delta = self.config.vel_ramp_rate * h
                self._setpoint = min(target, self._setpoint + delta) if target > self._setpoint \
                    else max(target, self._setpoint - delta)
                self._apply_setpoint()
                self.plant.advance(h)
                remaining -= h
        self._t = t

    def _target(self) -> float:
        limit = self._in.vel_limit
        return min(max(self._in.input_vel, -limit), limit)

    def _apply_setpoint(self) -> None:
        armed = self._state == AxisState.CLOSED_LOOP_CONTROL
        self.plant.set_velocity_setpoint(self._setpoint if armed else None)

    def _disarm(self, result: ProcedureResult) -> None:
        if self._state == AxisState.CLOSED_LOOP_CONTROL:
            self._procedure_result = result
        self._state = AxisState.IDLE
        self._setpoint = 0.0
        self._apply_setpoint()

    def _fault(self, error: AxisError, at: float) -> None:
        self._errors |= int(error)
        if self._state == AxisState.CLOSED_LOOP_CONTROL:
            self._disarm_reason |= int(error)
            _log.info("node %d: disarmed at %.3f s: %s", self.node_id, at, protocol.describe_axis_error(error))
        self._disarm(ProcedureResult.DISARMED)

    # ------------------------------------------------------------------------- frames out
    def _signals(self, name: str) -> dict[str, float | int]:
        cfg = self.config
        est = self.estimates()
        armed = self._state == AxisState.CLOSED_LOOP_CONTROL
        torque_target = est.torque + (self._in.input_torque_ff if armed else 0.0)
        mechanical = est.torque * est.velocity * _TWO_PI
        if name == "Heartbeat":
            return {"Axis_Error": self._errors, "Axis_State": int(self._state),
                    "Procedure_Result": int(self._procedure_result), "Trajectory_Done_Flag": 1}
        if name == "Get_Encoder_Estimates":
            return {"Pos_Estimate": est.position, "Vel_Estimate": est.velocity}
        if name == "Get_Error":
            return {"Active_Errors": self._errors, "Disarm_Reason": self._disarm_reason}
        if name == "Get_Version":
            hw, fw = cfg.hardware_version, cfg.firmware_version
            return {"Protocol_Version": cfg.protocol_version, "Hw_Version_Major": hw[0], "Hw_Version_Minor": hw[1],
                    "Hw_Version_Variant": hw[2], "Fw_Version_Major": fw[0], "Fw_Version_Minor": fw[1],
                    "Fw_Version_Revision": fw[2], "Fw_Version_Unreleased": 0}
        if name == "Get_Iq":
            return {"Iq_Setpoint": torque_target / cfg.torque_constant, "Iq_Measured": est.torque / cfg.torque_constant}
        if name == "Get_Temperature":
            return {"FET_Temperature": cfg.fet_temperature, "Motor_Temperature": cfg.motor_temperature}
        if name == "Get_Bus_Voltage_Current":
            return {"Bus_Voltage": cfg.bus_voltage, "Bus_Current": mechanical / cfg.bus_voltage}
        if name == "Get_Torques":
            return {"Torque_Target": torque_target, "Torque_Estimate": est.torque}
        if name == "Get_Powers":
            return {"Electrical_Power": mechanical, "Mechanical_Power": mechanical}
        raise ProtocolError(f"{name} is not a message this controller sends")

    def _build(self, name: str, at: float) -> can.Message | None:
        try:
            msg = protocol.to_message(self.node_id, name, **self._signals(name))
        except ProtocolError as exc:  # e.g. a plant that measured NaN
            self._reject("unencodable", f"cannot send {name}: {exc}")
            return None
        msg.timestamp = at
        self.frames_sent += 1
        return msg

    # ------------------------------------------------------------------------- commands
    def _reject(self, reason: str, detail: str) -> None:
        self.frames_rejected += 1
        self.rejections[reason] += 1
        self.last_rejection = detail
        _log.debug("node %d: ignored frame (%s): %s", self.node_id, reason, detail)

    def _command(self, frame: DecodedFrame, now: float, bus_time: float | None = None) -> None:
        signals = frame.signals
        floats = [v for v in signals.values() if isinstance(v, float)]
        if not all(math.isfinite(v) for v in floats):
            self._reject("non-finite", f"{frame.name} with a non-finite value: {dict(signals)}")
            return
        handler = _HANDLERS.get(frame.name)
        if handler is None:
            accepted, note = True, "stored; no effect in velocity control"
            self._in.stored.update({k: float(v) for k, v in signals.items()})
        else:
            accepted, note = handler(self, signals, now)
        if accepted:
            self.commands_accepted += 1
        else:
            self.commands_refused += 1
        self.command_log.append(CommandRecord(now, frame.name, MappingProxyType(dict(signals)), accepted, note,
                                              bus_time))

    def _on_estop(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._fault(AxisError.ESTOP_REQUESTED, now)
        return True, "IDLE, ESTOP_REQUESTED"

    def _on_set_axis_state(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        requested = int(signals["Axis_Requested_State"])
        if requested == AxisState.IDLE:
            self._disarm(ProcedureResult.CANCELLED)
            return True, "IDLE"
        if requested == AxisState.CLOSED_LOOP_CONTROL:
            if self._state == AxisState.CLOSED_LOOP_CONTROL:
                return True, "already CLOSED_LOOP_CONTROL"
            if self._errors:
                self._procedure_result = ProcedureResult.DISARMED
                return False, f"errors active: {protocol.describe_axis_error(self._errors)}"
            self._state = AxisState.CLOSED_LOOP_CONTROL
            self._procedure_result = ProcedureResult.BUSY
            self._in.input_vel = 0.0
            self._setpoint = 0.0
            self._fed_at = now
            self._apply_setpoint()
            return True, "CLOSED_LOOP_CONTROL"
        try:
            label = AxisState(requested).name
        except ValueError:
            label = str(requested)
        self._procedure_result = ProcedureResult.INVALID_STATE
        return False, f"axis state {label} is not simulated"

    def _on_set_controller_mode(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        control, mode = int(signals["Control_Mode"]), int(signals["Input_Mode"])
        if control != ControlMode.VELOCITY_CONTROL or mode not in _SUPPORTED_INPUT_MODES:
            return False, f"control mode {control} / input mode {mode} not simulated (velocity, passthrough|vel_ramp)"
        self._in.control_mode = ControlMode(control)
        self._in.input_mode = InputMode(mode)
        if self._in.input_mode == InputMode.PASSTHROUGH and self._state == AxisState.CLOSED_LOOP_CONTROL:
            self._setpoint = self._target()
            self._apply_setpoint()
        return True, f"{self._in.control_mode.name} / {self._in.input_mode.name}"

    def _on_set_input_vel(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._in.input_vel = float(signals["Input_Vel"])
        self._in.input_torque_ff = float(signals["Input_Torque_FF"])
        self._fed_at = now
        if self._state != AxisState.CLOSED_LOOP_CONTROL:
            return True, "stored (axis IDLE)"
        if self._in.input_mode == InputMode.PASSTHROUGH:
            self._setpoint = self._target()
            self._apply_setpoint()
        clamped = self._target() != self._in.input_vel
        return True, f"clamped to {self._target():g} rev/s" if clamped else ""

    def _on_set_input_pos(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._in.input_pos = float(signals["Input_Pos"])
        return True, "stored; no effect in velocity control"

    def _on_set_input_torque(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._in.input_torque = float(signals["Input_Torque"])
        return True, "stored; no effect in velocity control"

    def _on_set_limits(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        vel, current = float(signals["Velocity_Limit"]), float(signals["Current_Limit"])
        if vel <= 0 or current <= 0:
            return False, f"limits must be > 0, got {vel:g} rev/s, {current:g} A"
        self._in.vel_limit, self._in.current_limit = vel, current
        if self._state == AxisState.CLOSED_LOOP_CONTROL:
            self._setpoint = min(max(self._setpoint, -vel), vel)
            if self._in.input_mode == InputMode.PASSTHROUGH:
                self._setpoint = self._target()
            self._apply_setpoint()
        return True, ""

    def _on_set_absolute_position(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._position_offset = self.plant.measure().position - float(signals["Position"])
        return True, "position estimate set"

    def _on_clear_errors(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        self._errors = 0
        self._disarm_reason = 0
        return True, "errors cleared" + (", identify" if int(signals["Identify"]) else "")

    def _on_reboot(self, signals: Mapping[str, float | int], now: float) -> tuple[bool, str]:
        action = int(signals["Action"])
        if action in (RebootAction.REBOOT, RebootAction.ERASE_CONFIGURATION):
            self._disarm(ProcedureResult.CANCELLED)
            self._reboot_done_at = now + self.config.reboot_time_s
            return True, f"{RebootAction(action).name}: silent for {self.config.reboot_time_s:g} s"
        if action == RebootAction.SAVE_CONFIGURATION:
            return True, "SAVE_CONFIGURATION: nothing persists in the simulation"
        return False, f"reboot action {action} not simulated"


_Handler = Callable[[SimulatedMotorController, Mapping[str, float | int], float], tuple[bool, str]]
_HANDLERS: dict[str, _Handler] = {
    "Estop": SimulatedMotorController._on_estop,
    "Set_Axis_State": SimulatedMotorController._on_set_axis_state,
    "Set_Controller_Mode": SimulatedMotorController._on_set_controller_mode,
    "Set_Input_Vel": SimulatedMotorController._on_set_input_vel,
    "Set_Input_Pos": SimulatedMotorController._on_set_input_pos,
    "Set_Input_Torque": SimulatedMotorController._on_set_input_torque,
    "Set_Limits": SimulatedMotorController._on_set_limits,
    "Set_Absolute_Position": SimulatedMotorController._on_set_absolute_position,
    "Clear_Errors": SimulatedMotorController._on_clear_errors,
    "Reboot": SimulatedMotorController._on_reboot,
}


# ------------------------------------------------------------------------------ several nodes
class SimulatedMotorControllers:
    """Several simulated axes on one python-can bus, as on the robot (every node hears every
    frame; each acts only on its own node id).

    ``step(now)`` is the lock-step driver, ``serve(stop)`` / ``start()`` the real-time one (see
    the module docstring). ``owns_bus``: :meth:`close` shuts the bus down too.
    """

    def __init__(
        self,
        bus: can.BusABC,
        controllers: Sequence[SimulatedMotorController],
        *,
        clock: Clock | None = None,
        owns_bus: bool = False,
    ) -> None:
        ids = [c.node_id for c in controllers]
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"need at least one controller and distinct node ids, got {ids}")
        self.bus = bus
        self.clock: Clock = clock if clock is not None else controllers[0].clock
        self.nodes: Mapping[int, SimulatedMotorController] = MappingProxyType({c.node_id: c for c in controllers})
        self._controllers = tuple(controllers)
        self._owns_bus = owns_bus
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_received = 0
        self.send_errors = 0

    @classmethod
    def create(
        cls,
        bus: can.BusABC,
        node_ids: Iterable[int] = (0, 1),
        *,
        config: ControllerConfig | None = None,
        plants: Mapping[int, MotorPlant] | None = None,
        clock: Clock | None = None,
        owns_bus: bool = False,
    ) -> SimulatedMotorControllers:
        """One controller per node id, all from ``config`` (its node_id replaced); ``plants`` by node id."""
        base = config if config is not None else ControllerConfig()
        clock = clock if clock is not None else WallClock()
        plants = plants or {}
        controllers = [
            SimulatedMotorController(_with_node(base, n), plant=plants.get(n), clock=clock) for n in node_ids
        ]
        return cls(bus, controllers, clock=clock, owns_bus=owns_bus)

    @classmethod
    def open(
        cls,
        channel: str,
        *,
        interface: str = "virtual",
        node_ids: Iterable[int] = (0, 1),
        config: ControllerConfig | None = None,
        plants: Mapping[int, MotorPlant] | None = None,
        clock: Clock | None = None,
    ) -> SimulatedMotorControllers:
        """Open the python-can endpoint (``interface``, ``channel``) and put the nodes on it."""
        bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        return cls.create(bus, node_ids, config=config, plants=plants, clock=clock, owns_bus=True)

    def __getitem__(self, node_id: int) -> SimulatedMotorController:
        return self.nodes[node_id]

    def step(self, now: float | None = None) -> int:
        """Handle every frame waiting on the bus, run every node up to ``now`` (default the
        clock's ``now()``; frames are taken to arrive then) and send what is due."""
        with self._lock:
            now = self.clock.now() if now is None else now
            received = 0
            while (msg := self.bus.recv(timeout=0.0)) is not None:
                received += 1
                self._deliver(msg, now)
            for controller in self._controllers:
                self._send(controller.update(now))
            return received

    def follow(self, clock: SimClock) -> Callable[[float, float], None]:
        """Step on every advance of a ``SimClock``; returns the listener (for ``remove_listener``)."""

        def listener(t_old: float, t_new: float) -> None:
            self.step(t_new)

        clock.add_listener(listener)
        return listener

    def serve(self, stop: threading.Event, *, max_wait_s: float = 0.005) -> None:
        """Real time (a wall clock): until ``stop`` is set, block on the bus until a frame comes or
        the next event is due (at most ``max_wait_s`` s), and handle it at once."""
        while not stop.is_set():
            due = min(c.next_event_time() for c in self._controllers)
            wait = min(max_wait_s, max(0.0, due - self.clock.now()))
            try:
                msg = self.bus.recv(timeout=wait)
            except can.CanError as exc:
                _log.warning("bus receive failed: %s", exc)
                stop.wait(max_wait_s)
                continue
            with self._lock:
                if msg is not None:
                    self._deliver(msg, self.clock.now())
                self.step()

    def start(self) -> SimulatedMotorControllers:
        """Run :meth:`serve` in a daemon thread."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self.serve, args=(self._stop,), name="sim-canmotor", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the :meth:`start` thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def close(self) -> None:
        """Stop, and shut the bus down when this object owns it."""
        self.stop()
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> SimulatedMotorControllers:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _deliver(self, msg: can.Message, now: float) -> None:
        self.frames_received += 1
        for controller in self._controllers:
            self._send(controller.handle_frame(msg, now))

    def _send(self, frames: list[can.Message]) -> None:
        for msg in frames:
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.send_errors += 1
                _log.warning("bus send failed: %s", exc)


def _with_node(config: ControllerConfig, node_id: int) -> ControllerConfig:
    return dataclasses.replace(config, node_id=node_id)
