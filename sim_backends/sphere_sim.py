"""The spherical robot's simulator process: pybullet sphere behind two CAN motor controllers and a CAN IMU.

One python-can ``virtual`` bus inside the process is the robot's CAN bus. On it:

* two :class:`~sim_backends.canmotor.controller.SimulatedMotorController` (CANSimple 0.6), node 0
  the left wheel, node 1 the right, each driving its wheel of the :class:`SphereWorld` through a
  :class:`GearedWheelPlant`: motor = ``gear_ratio`` × wheel (1: direct drive, as the paper's car),
  the right motor mounted mirrored (``motor_direction`` = (1, −1): a positive motor speed rolls the
  left wheel forward and the right wheel backward), as the daemon's configuration says;
* the IMU node (:class:`SimulatedImuNode`, ``drivers/canmotor/sphere_imu.dbc``): Imu_Orientation,
  Imu_Rates and, with the fan, Fan_Tilt every 10 ms from the world's IMU and fan;
* the USB-CAN adapter (:class:`~sim_backends.canmotor.slcan.SlcanPtyAdapter`) bridging the bus to
  a pty that a separate process opens with python-can's ``slcan`` interface;
* a monitor (:class:`BusMonitor`) that sees every frame: frames per second, bits on the wire
  (exact, with stuff bits, :func:`can_frame_bits`) and bus load, each node's last Set_Input_Vel
  and every change of state its heartbeat reports.

Time: :class:`SphereSimulator` steps the world in real time in fixed physics steps (1/240 s) on
one thread, sleeping to absolute deadlines (no busy waiting); the IMU publishes on its own 10 ms
grid from the same thread; the controllers run on their own thread
(``SimulatedMotorControllers.start``). :class:`LockstepSphereSimulator` runs the same rig on a
``SimClock`` for in-process tests. Ground truth (ball centre position and velocity, heading, car
pitch, fan tilt, wheel speeds and setpoints, axis states and errors), the controllers' record of
the commands they received (every Set_Input_Vel too, on ``/sim/canmotor/input_vel``, with
``bus_t``: when the adapter put the frame on the bus, UNIX s, the moment it came off the pty), axis-state
changes and the bus statistics go to MCAP (``record``).

Device faults (``fault_plan``, a ``faults.plans.FaultPlan``; t = 0 as in
:class:`sim_backends.mwor_sim.DeviceFaultSchedule`), each edge recorded on ``/sim/fault``:

* ``motor_error`` — at the window's start axis ``node`` (default the first, left) reports ``error``
  (default 0x20 DRV_FAULT) as the firmware does: Axis_Error in its heartbeat, axis IDLE, closed loop
  refused until Clear_Errors (the error stays after the window; the daemon must stop both axes);
* ``sensor_stuck`` — the IMU node keeps sending (counters advance, Status VALID) but repeats the
  readings of the last sample before the window;
* ``sensor_noisy`` — zero-mean Gaussian noise of ``sigma`` (rad, default 0.02) on roll, pitch, yaw
  and fan tilt and of ``rate_sigma`` (rad/s, default 0) on the rates, seeded by the plan's seed;
* ``body_stuck`` — the shell's centre is held where it is (:meth:`SphereWorld.hold_shell`) for the
  window: the motors still turn and the IMU and encoders still report, the ball cannot roll.

The scenario's start (the plan's t = 0, SIGUSR1 from the harness) is recorded once on
``/sim/scenario`` (``{"event": "start", "t_wall": UNIX s}``): the judge's time origin.

The IMU's gyroscope has white noise (``SphereSimConfig.for_run``: σ 0.003 rad/s, a MEMS gyro's
at 100 Hz), so that two successive readings are never bit-identical unless the sensor is frozen.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pybullet as p

from core.clock import SimClock, WallClock
from drivers.canmotor import imu as imu_codec
from drivers.canmotor import protocol
from drivers.canmotor.errors import ProtocolError
from drivers.canmotor.protocol import AxisError, AxisState
from faults.clock import DeviceFaultSchedule
from faults.plans import NO_FAULT, FaultPlan
from onboard.runtime.telemetry import TelemetryWriter
from sim_backends.canmotor.controller import (
    ControllerConfig,
    MotorMeasurement,
    SimulatedMotorController,
    SimulatedMotorControllers,
)
from sim_backends.canmotor.slcan import SlcanPtyAdapter
from sim_backends.plant import Pose2D
from sim_backends.sphere_world import FanConfig, SphereWheelPlant, SphereWorld, SphereWorldConfig, WheelSide

log = logging.getLogger("jetbridge.sim.sphere")

BITRATE = 1_000_000
#: White noise of the simulated gyroscope (rad/s, σ per sample at 100 Hz): a MEMS gyro's
#: (e.g. 0.014 °/s/√Hz over a 100 Hz bandwidth ≈ 0.0025 rad/s), 3 LSB of Imu_Rates.
GYRO_NOISE_STD = 0.003
_TWO_PI = 2.0 * math.pi


# ------------------------------------------------------------------------------ bits on the wire
def _crc15(bits: list[int]) -> int:
    """CAN CRC-15 (polynomial 0x4599) over ``bits``."""
    crc = 0
    for bit in bits:
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def can_frame_bits(msg: can.Message) -> int:
    """Bits a classic CAN frame takes on the wire, stuff bits and the 3-bit interframe space included.

    The bit stream from SOF to the end of the CRC is built (11- or 29-bit id, RTR, DLC, data,
    CRC-15) and its stuff bits counted (one after every 5 equal bits, the stuff bit starting the
    next run); then CRC delimiter, ACK slot and delimiter, 7 EOF bits and 3 IFS bits. A data frame
    of n bytes with an 11-bit id takes 47 + 8n bits plus 0 to ⌊(34 + 8n − 1)/4⌋ stuff bits.
    """
    dlc = min(int(msg.dlc), 15)
    data = b"" if msg.is_remote_frame else bytes(msg.data)[:8]
    rtr = 1 if msg.is_remote_frame else 0
    if msg.is_extended_id:
        ident = msg.arbitration_id & 0x1FFFFFFF
        head = [0, *_bits(ident >> 18, 11), 1, 1, *_bits(ident & 0x3FFFF, 18), rtr, 0, 0]
    else:
        head = [0, *_bits(msg.arbitration_id & 0x7FF, 11), rtr, 0, 0]
    stream = head + _bits(dlc, 4)
    for byte in data:
        stream += _bits(byte, 8)
    stream += _bits(_crc15(stream), 15)
    stuff, run_bit, run = 0, -1, 0
    for bit in stream:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:
            stuff += 1
            run_bit, run = 1 - bit, 1
    return len(stream) + stuff + 13


def nominal_frame_bits(msg: can.Message) -> int:
    """The same without stuff bits: 47 + 8n (11-bit id) or 67 + 8n (29-bit id)."""
    n = 0 if msg.is_remote_frame else len(msg.data)
    return (67 if msg.is_extended_id else 47) + 8 * n


# ------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SphereSimConfig:
    """The simulated robot: world, motor node ids (left, right), the controllers' settings, gear
    ratio (motor rev per wheel rev) and motor directions (+1 / −1: motor sign for a forward wheel),
    IMU id block and rate (Hz), ground-truth record rate (Hz), bus statistics window (s) and the
    longest burst of physics steps (s) run at once after a stall before the simulation skips
    ahead."""

    world: SphereWorldConfig = field(default_factory=SphereWorldConfig)
    nodes: tuple[int, int] = (0, 1)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    gear_ratio: float = 1.0
    motor_direction: tuple[int, int] = (1, -1)
    imu_base_id: int = imu_codec.IMU_BASE_ID
    imu_rate_hz: float = 100.0
    record_rate_hz: float = 100.0
    stats_window_s: float = 1.0
    max_burst_s: float = 0.1

    def __post_init__(self) -> None:
        if len(self.nodes) != 2 or self.nodes[0] == self.nodes[1]:
            raise ValueError(f"nodes must be two distinct node ids (left, right), got {self.nodes!r}")
        for node in self.nodes:
            if not 0 <= node <= protocol.NODE_ID_MAX or imu_codec.is_imu_id(node << 5, self.imu_base_id):
                raise ValueError(f"node id {node} is not a motor node id (0..63, outside the IMU's block)")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ValueError(f"gear_ratio must be finite and > 0, got {self.gear_ratio!r}")
        if len(self.motor_direction) != 2 or any(d not in (1, -1) for d in self.motor_direction):
            raise ValueError(f"motor_direction must be two of +1/-1, got {self.motor_direction!r}")
        imu_codec.check_base_id(self.imu_base_id)
        for name in ("imu_rate_hz", "record_rate_hz", "stats_window_s", "max_burst_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")

    @classmethod
    def for_run(cls, *, fan: bool = False, start: tuple[float, float] = (0.0, 0.0), heading_deg: float = 0.0,
                **overrides: Any) -> SphereSimConfig:
        """The paper's robot (with or without the fan) placed at ``start`` (m) facing ``heading_deg``."""
        world = SphereWorldConfig(fan=FanConfig() if fan else None, imu_gyro_noise_std=GYRO_NOISE_STD,
                                  start_pose=Pose2D(float(start[0]), float(start[1]), math.radians(heading_deg)))
        return cls(world=world, **overrides)


# ------------------------------------------------------------------------------------- plants
class GearedWheelPlant:
    """A motor behind a gearbox on one wheel of the world (MotorPlant protocol): motor speed (rev/s)
    = direction × gear × wheel speed; ``lock`` is held around every access to the world."""

    def __init__(self, wheel: SphereWheelPlant, gear_ratio: float, direction: int, lock: threading.RLock) -> None:
        self.wheel = wheel
        self.gear_ratio = gear_ratio
        self.direction = direction
        self._lock = lock

    def set_velocity_setpoint(self, velocity: float | None) -> None:
        """Motor setpoint (rev/s); None disarms the wheel's motor."""
        with self._lock:
            self.wheel.set_velocity_setpoint(None if velocity is None else velocity * self.direction / self.gear_ratio)

    def advance(self, dt: float) -> None:
        """Nothing: the world's step integrates."""

    def measure(self) -> MotorMeasurement:
        """Motor position (rev), speed (rev/s) and torque (N·m) from the wheel's."""
        with self._lock:
            m = self.wheel.measure()
        k = self.direction * self.gear_ratio
        return MotorMeasurement(m.position * k, m.velocity * k, m.torque * self.direction / self.gear_ratio)


# ----------------------------------------------------------------------------------------- IMU
def euler_zyx(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) (rad) of a unit quaternion, Z-Y-X convention (yaw in (−π, π])."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, math.pi if yaw <= -math.pi else yaw


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class SimulatedImuNode:
    """The robot's IMU node: the three messages of ``sphere_imu.dbc`` from the world's state.

    Orientation from the world's IMU quaternion (Z-Y-X Euler), rates from its gyroscope, and,
    with a fan, the fan's tilt φ_b (the world's ground truth), its rate (difference of successive
    samples) and the hinge joint's angle. Values beyond a signal's range are clipped to it.
    """

    def __init__(self, world: SphereWorld, base_id: int = imu_codec.IMU_BASE_ID) -> None:
        self.world = world
        self.base_id = base_id
        self.counters: Counter[str] = Counter()
        self.frames_sent = 0
        self._last_tilt: tuple[float, float] | None = None
        #: Sensor faults: ``stuck`` repeats the last sample; ``noise_sigma`` (rad) and
        #: ``rate_noise_sigma`` (rad/s) add Gaussian noise drawn from ``rng``.
        self.stuck = False
        self.noise_sigma = 0.0
        self.rate_noise_sigma = 0.0
        self.rng = np.random.default_rng(0)
        self._last_sample: dict[str, dict[str, float]] | None = None

    def _sample(self, t: float) -> dict[str, dict[str, float]]:
        world = self.world
        sample = world.imu()
        roll, pitch, yaw = euler_zyx(*(float(v) for v in sample.orientation_wxyz))
        gyro = [float(v) for v in sample.angular_velocity]
        out = {imu_codec.ORIENTATION: {"Roll": roll, "Pitch": pitch, "Yaw": yaw},
               imu_codec.RATES: {"Rate_X": gyro[0], "Rate_Y": gyro[1], "Rate_Z": gyro[2]}}
        tilt = world.fan_tilt()
        if tilt is not None and world.fan_link is not None:
            hinge = p.getJointState(world.body_id, world.fan_link, physicsClientId=world.client_id)[0]
            rate = 0.0
            if self._last_tilt is not None and t > self._last_tilt[0]:
                rate = (tilt - self._last_tilt[1]) / (t - self._last_tilt[0])
            self._last_tilt = (t, tilt)
            out[imu_codec.FAN_TILT] = {"Tilt": tilt, "Tilt_Rate": rate, "Hinge_Angle": float(hinge)}
        return out

    def frames(self, t: float) -> list[can.Message]:
        """The frames of one sample at time ``t`` (s, for the tilt rate), sensor faults applied."""
        if self.stuck and self._last_sample is not None:
            values = {name: dict(v) for name, v in self._last_sample.items()}
        else:
            values = self._sample(t)
            self._last_sample = {name: dict(v) for name, v in values.items()}
        if self.noise_sigma > 0.0:
            for name, key in ((imu_codec.ORIENTATION, "Roll"), (imu_codec.ORIENTATION, "Pitch"),
                              (imu_codec.ORIENTATION, "Yaw"), (imu_codec.FAN_TILT, "Tilt")):
                if name in values:
                    values[name][key] += float(self.rng.normal(0.0, self.noise_sigma))
        if self.rate_noise_sigma > 0.0:
            for key in ("Rate_X", "Rate_Y", "Rate_Z"):
                values[imu_codec.RATES][key] += float(self.rng.normal(0.0, self.rate_noise_sigma))
        o, r = values[imu_codec.ORIENTATION], values[imu_codec.RATES]
        out = [
            self._frame(imu_codec.ORIENTATION, Roll=_clip(o["Roll"], 3.1416), Pitch=_clip(o["Pitch"], 1.5708),
                        Yaw=_clip(o["Yaw"], 3.1416)),
            self._frame(imu_codec.RATES, **{k: _clip(v, 32.767) for k, v in r.items()}),
        ]
        if imu_codec.FAN_TILT in values:
            f = values[imu_codec.FAN_TILT]
            out.append(self._frame(imu_codec.FAN_TILT, Tilt=_clip(f["Tilt"], 3.1416),
                                   Tilt_Rate=_clip(f["Tilt_Rate"], 32.767),
                                   Hinge_Angle=_clip(f["Hinge_Angle"], 3.1416)))
        return out

    def _frame(self, name: str, **signals: float) -> can.Message:
        counter = self.counters[name] % 256
        self.counters[name] += 1
        self.frames_sent += 1
        return imu_codec.to_message(name, base_id=self.base_id, Counter=counter,
                                    Status=int(imu_codec.ImuStatus.VALID), **signals)


# ------------------------------------------------------------------------------------- monitor
_CMD_NAMES = {protocol.cmd_id(n): n for n in protocol.message_names()}
Recorder = Callable[[str, Mapping[str, Any], float], None]


class BusMonitor(can.Listener):
    """Sees every frame on the bus: counts (per message, per window), bits, each node's last
    Set_Input_Vel (wall s) and the changes of state its heartbeats report.

    ``record(topic, payload, t)`` receives the windows (``/sim/can/stats``) and state changes
    (``/sim/can/heartbeat_state``); ``wall()`` gives the time of a frame (default its timestamp).
    """

    def __init__(self, nodes: tuple[int, ...], imu_base_id: int, record: Recorder | None = None,
                 window_s: float = 1.0, wall: Callable[[can.Message], float] | None = None) -> None:
        self.nodes = nodes
        self.imu_base_id = imu_base_id
        self.record = record
        self.window_s = window_s
        self._wall = wall if wall is not None else (lambda msg: float(msg.timestamp) or time.time())
        self._lock = threading.Lock()
        self.frames = 0
        self.bits = 0
        self.bits_nominal = 0
        self.by_name: Counter[str] = Counter()
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.last_feed: dict[int, float] = {}
        self.heartbeat_state: dict[int, tuple[int, int]] = {}
        self.state_changes: list[dict[str, Any]] = []
        self.peak_load = 0.0
        self.peak_fps = 0.0
        self._win_start: float | None = None
        self._win_frames = 0
        self._win_bits = 0
        self._win_names: Counter[str] = Counter()

    def _name(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return "error frame"
        if imu_codec.is_imu_id(msg.arbitration_id, self.imu_base_id, is_extended_id=msg.is_extended_id):
            offset = msg.arbitration_id - self.imu_base_id
            names = {imu_codec.frame_id(n) - imu_codec.IMU_BASE_ID: n for n in imu_codec.message_names()}
            return names.get(offset, "IMU other")
        if msg.is_extended_id or msg.arbitration_id > 0x7FF:
            return "extended"
        name = _CMD_NAMES.get(msg.arbitration_id & protocol.CMD_ID_MASK, "CANSimple other")
        return f"{name} (RTR)" if msg.is_remote_frame else name

    def on_message_received(self, msg: can.Message) -> None:
        t = self._wall(msg)
        name = self._name(msg)
        bits = can_frame_bits(msg)
        window: dict[str, Any] | None = None
        change: dict[str, Any] | None = None
        node = msg.arbitration_id >> protocol.CMD_ID_BITS
        with self._lock:
            self.frames += 1
            self.bits += bits
            self.bits_nominal += nominal_frame_bits(msg)
            self.by_name[name] += 1
            self.first_t = t if self.first_t is None else self.first_t
            self.last_t = t
            if self._win_start is None:
                self._win_start = t
            if t - self._win_start >= self.window_s:
                window = self._close_window(t)
            self._win_frames += 1
            self._win_bits += bits
            self._win_names[name] += 1
            if node in self.nodes and not msg.is_remote_frame:
                if name == "Set_Input_Vel":
                    self.last_feed[node] = t
                elif name == "Heartbeat":
                    change = self._heartbeat(node, msg, t)
        if self.record is not None:
            if window is not None:
                self.record("/sim/can/stats", window, t)
            if change is not None:
                self.record("/sim/can/heartbeat_state", change, t)

    def _heartbeat(self, node: int, msg: can.Message, t: float) -> dict[str, Any] | None:
        try:
            frame = protocol.from_message(msg)
        except ProtocolError:
            return None
        state = (int(frame.signals["Axis_State"]), int(frame.signals["Axis_Error"]))
        if self.heartbeat_state.get(node) == state:
            return None
        self.heartbeat_state[node] = state
        feed = self.last_feed.get(node)
        change = {"node": node, "t": t, "axis_state": state[0], "axis_error": state[1],
                  "errors": protocol.describe_axis_error(state[1]),
                  "last_set_input_vel_t": feed, "since_last_set_input_vel_s": None if feed is None else t - feed}
        self.state_changes.append(change)
        return change

    def _close_window(self, t: float) -> dict[str, Any]:
        assert self._win_start is not None
        span = t - self._win_start
        fps = self._win_frames / span
        load = self._win_bits / span / BITRATE
        self.peak_fps, self.peak_load = max(self.peak_fps, fps), max(self.peak_load, load)
        out = {"window_s": span, "frames": self._win_frames, "bits": self._win_bits, "frames_per_s": fps,
               "load": load, "by_name": dict(self._win_names)}
        self._win_start, self._win_frames, self._win_bits = t, 0, 0
        self._win_names = Counter()
        return out

    def summary(self) -> dict[str, Any]:
        """Totals: frames, bits, mean frames/s and load over the monitored span, peaks of the windows."""
        with self._lock:
            span = (self.last_t - self.first_t) if self.first_t is not None and self.last_t is not None else 0.0
            return {
                "frames": self.frames, "bits": self.bits, "bits_nominal": self.bits_nominal, "span_s": span,
                "frames_per_s": self.frames / span if span > 0 else None,
                "load": self.bits / span / BITRATE if span > 0 else None,
                "load_nominal": self.bits_nominal / span / BITRATE if span > 0 else None,
                "peak_frames_per_s": self.peak_fps, "peak_load": self.peak_load,
                "by_name": dict(self.by_name),
            }


# ----------------------------------------------------------------------------------------- rig
class _SphereRig:
    """World, bus, controllers, IMU node and monitor, shared by the real-time and lock-step simulators."""

    def __init__(self, config: SphereSimConfig | None, clock: WallClock | SimClock, channel: str | None,
                 record: Path | None, fault_plan: FaultPlan = NO_FAULT) -> None:
        self.config = cfg = config if config is not None else SphereSimConfig()
        self.faults = DeviceFaultSchedule(fault_plan, {"motor_error", "sensor_stuck", "sensor_noisy", "body_stuck"})
        self._start_recorded = False
        self.clock = clock
        self.channel = channel or f"sphere-{uuid.uuid4().hex[:12]}"
        self.lock = threading.RLock()
        self.world = SphereWorld(cfg.world)
        self.recorder = TelemetryWriter(record, clock=clock) if record is not None else None
        self._bus_ctl = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self._bus_mon = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        plants = {
            node: GearedWheelPlant(self.world.wheel_plant(side), cfg.gear_ratio, direction, self.lock)
            for node, side, direction in zip(cfg.nodes, (WheelSide.LEFT, WheelSide.RIGHT), cfg.motor_direction,
                                             strict=True)
        }
        self.controllers = SimulatedMotorControllers.create(self._bus_ctl, cfg.nodes, config=cfg.controller,
                                                            plants=plants, clock=clock)
        self.imu = SimulatedImuNode(self.world, cfg.imu_base_id)
        self.imu.rng = np.random.default_rng([fault_plan.seed, 0x1A0])
        for window in self.faults.plan.windows:
            if window.kind == "motor_error" and int(window.param("node", cfg.nodes[0])) not in cfg.nodes:
                raise ValueError(f"fault motor_error: node {window.param('node', 0):g} is not one of {list(cfg.nodes)}")
        self.monitor = BusMonitor(cfg.nodes, cfg.imu_base_id, record=self._record if self.recorder else None,
                                  window_s=cfg.stats_window_s, wall=self._frame_wall())
        self._imu_period = 1.0 / cfg.imu_rate_hz
        self._record_period = 1.0 / cfg.record_rate_hz
        self._axis_seen: dict[int, tuple[int, int]] = {}
        self._commands_seen: dict[int, int] = dict.fromkeys(cfg.nodes, 0)
        self.axis_events: list[dict[str, Any]] = []
        #: (sim time s, x, y, heading, fan tilt or None) at every ground-truth sample.
        self.trace: list[tuple[float, float, float, float, float | None]] = []
        self.imu_send_errors = 0

    def _frame_wall(self) -> Callable[[can.Message], float] | None:
        return None

    def _record(self, topic: str, payload: Mapping[str, Any], t: float | None = None) -> None:
        if self.recorder is not None:
            self.recorder.log(topic, payload, t=t)

    def wall_of(self, monotonic_t: float) -> float:
        """Wall time (UNIX s) of a time on the simulation clock."""
        return monotonic_t + (self.clock.wall() - self.clock.now())

    # -- per-step work --------------------------------------------------------------------------
    def _apply_faults(self, t: float) -> None:
        """Device faults at ``t`` (s, the clock's): window edges switch them, each edge is recorded.
        The scenario's start is recorded once, when the plan clock has started."""
        if not self._start_recorded and self.faults.t0 is not None:
            self._start_recorded = True
            start_wall = self.wall_of(self.faults.t0)
            self._record("/sim/scenario", {"event": "start", "t_wall": start_wall}, start_wall)
        edges = self.faults.edges(t)
        if not edges:
            return
        with self.lock:
            self.imu.stuck = bool(self.faults.active(t, "sensor_stuck"))
            noisy = self.faults.active(t, "sensor_noisy")
            self.imu.noise_sigma = max((w.param("sigma", 0.02) for w in noisy), default=0.0)
            self.imu.rate_noise_sigma = max((w.param("rate_sigma", 0.0) for w in noisy), default=0.0)
            self.world.hold_shell(bool(self.faults.active(t, "body_stuck")))
        for window, starting in edges:
            if window.kind == "motor_error" and starting:
                node = int(window.param("node", self.config.nodes[0]))
                self.controllers[node].inject_error(AxisError(int(window.param("error", int(AxisError.DRV_FAULT)))), t)
            log.info("device fault %s %s", window.kind, "starts" if starting else "ends")
            self._record("/sim/fault", {"kind": window.kind, "edge": "start" if starting else "end",
                                        "plan_t": self.faults.plan_time(t), "params": dict(window.params)},
                         self.wall_of(t))

    def _publish_imu(self, t: float) -> None:
        self._apply_faults(t)
        with self.lock:
            frames = self.imu.frames(t)
        for msg in frames:  # on the controllers' bus object: the one the simulator reads anyway
            try:
                self._bus_ctl.send(msg)
            except can.CanError as exc:
                self.imu_send_errors += 1
                log.warning("IMU frame not sent: %s", exc)

    def _sample(self, t: float) -> None:
        """Ground truth at ``t`` (s, the clock's) and the controllers' state changes and commands."""
        with self.lock:
            ball = self.world.ball_state()
            tilt = self.world.fan_tilt()
            wheels = [self.world.wheel_state(side) for side in (WheelSide.LEFT, WheelSide.RIGHT)]
            sim_time = self.world.time
        ctl = [self.controllers[n] for n in self.config.nodes]
        self.trace.append((sim_time, float(ball.position[0]), float(ball.position[1]), ball.heading, tilt))
        self._check_axes(t)
        if self.recorder is None:
            return
        self.recorder.log("/sim/sphere/ground_truth", {
            "sim_time": sim_time,
            "position": ball.position, "velocity": ball.velocity, "heading": ball.heading,
            "car_pitch": ball.car_pitch, "fan_tilt": tilt,
            "wheel_speed": [w.velocity for w in wheels],
            "wheel_setpoint": [w.setpoint for w in wheels],
            "axis_state": [int(c.axis_state) for c in ctl],
            "axis_error": [int(c.active_errors) for c in ctl],
            "input_vel": [c.input_vel for c in ctl],
        }, t=self.wall_of(t))
        self._drain_commands()

    def _check_axes(self, t: float) -> None:
        for node in self.config.nodes:
            c = self.controllers[node]
            state = (int(c.axis_state), int(c.active_errors))
            if self._axis_seen.get(node, (int(AxisState.IDLE), 0)) == state:
                continue
            self._axis_seen[node] = state
            feed = self._last_command_time(c, "Set_Input_Vel")
            event = {"node": node, "t": self.wall_of(t), "axis_state": state[0], "axis_error": state[1],
                     "errors": protocol.describe_axis_error(state[1]),
                     "disarm_reason": int(c.disarm_reason),
                     "last_set_input_vel_t": None if feed is None else self.wall_of(feed),
                     "since_last_set_input_vel_s": None if feed is None else t - feed}
            self.axis_events.append(event)
            self._record("/sim/axis/state", event, self.wall_of(t))

    @staticmethod
    def _last_command_time(controller: SimulatedMotorController, name: str) -> float | None:
        with contextlib.suppress(RuntimeError):  # the deque changed while read: try the next sample
            for record in reversed(controller.command_log):
                if record.name == name:
                    return record.time
        return None

    def _drain_commands(self) -> None:
        """Every command the controllers received since the last call except the Set_Input_Vel
        stream (which the bus statistics count), to ``/sim/canmotor/command``."""
        for node in self.config.nodes:
            c = self.controllers[node]
            total = c.commands_accepted + c.commands_refused
            new = total - self._commands_seen[node]
            if new <= 0:
                continue
            self._commands_seen[node] = total
            records = []
            with contextlib.suppress(RuntimeError):
                for record in reversed(c.command_log):
                    if len(records) >= new:
                        break
                    records.append(record)
            for record in reversed(records):
                if record.name == "Set_Input_Vel":
                    self._record("/sim/canmotor/input_vel", {
                        "node": node, "input_vel": record.signals["Input_Vel"],
                        "torque_ff": record.signals["Input_Torque_FF"], "accepted": record.accepted,
                        "bus_t": record.bus_time,
                    }, self.wall_of(record.time))
                else:
                    self._record("/sim/canmotor/command", {
                        "node": node, "name": record.name, "signals": dict(record.signals),
                        "accepted": record.accepted, "note": record.note,
                    }, self.wall_of(record.time))

    # -- reporting ------------------------------------------------------------------------------
    def endpoint_nodes(self) -> list[int]:
        return list(self.config.nodes)

    def figures(self) -> dict[str, Any]:
        ctl = {str(n): {"frames_received": c.frames_received, "frames_rejected": c.frames_rejected,
                        "commands_accepted": c.commands_accepted, "commands_refused": c.commands_refused,
                        "frames_sent": c.frames_sent, "cyclic_skipped": c.cyclic_skipped,
                        "axis_state": int(c.axis_state), "active_errors": int(c.active_errors)}
               for n, c in self.controllers.nodes.items()}
        return {"sim_time_s": round(self.world.time, 3), "bus": self.monitor.summary(), "controllers": ctl,
                "imu_frames_sent": self.imu.frames_sent, "imu_send_errors": self.imu_send_errors,
                "fan": self.config.world.fan is not None}

    def _close_rig(self) -> None:
        if self.recorder is not None:
            self.recorder.log("/sim/summary", self.figures())
            self.recorder.close()
            self.recorder = None
        self.controllers.close()
        for bus in (self._bus_ctl, self._bus_mon):
            with contextlib.suppress(Exception):
                bus.shutdown()
        self.world.close()


class SphereSimulator(_SphereRig):
    """Real time: ``start()`` (adapter, controllers, monitor), ``check_answers()``, ``run()`` until
    ``stop()``, ``close()``. ``endpoints()`` is what the endpoints file gets."""

    def __init__(self, config: SphereSimConfig | None = None, record: Path | None = None,
                 channel: str | None = None, fault_plan: FaultPlan = NO_FAULT) -> None:
        super().__init__(config, WallClock(), channel, record, fault_plan)
        self._bus_adapter = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.adapter = SlcanPtyAdapter(self._bus_adapter)
        self._notifier: can.Notifier | None = None
        self._stop = threading.Event()
        self.busy_s = 0.0
        self.wall_s = 0.0
        self.physics_steps = 0
        self.skipped_steps = 0

    @property
    def path(self) -> str:
        """The pty a host opens with python-can's slcan interface."""
        return self.adapter.path

    def endpoints(self) -> dict[str, Any]:
        """Exactly the CAN endpoint contract: ``{"can": {"interface": "slcan", "channel", "bitrate"}, "nodes"}``."""
        return {"can": {"interface": "slcan", "channel": self.path, "bitrate": BITRATE},
                "nodes": self.endpoint_nodes()}

    def start(self) -> SphereSimulator:
        self._notifier = can.Notifier(self._bus_mon, [self.monitor], timeout=0.1)
        self.adapter.start()
        self.controllers.start()
        self._publish_imu(self.clock.now())
        return self

    def check_answers(self, timeout_s: float = 5.0) -> dict[int, str]:
        """Open the pty with python-can's slcan interface, as a host does, and wait for a heartbeat
        of every node; returns each node's state. RuntimeError when one stays silent."""
        bus = can.Bus(interface="slcan", channel=self.path, bitrate=BITRATE, sleep_after_open=0)
        seen: dict[int, str] = {}
        try:
            deadline = time.monotonic() + timeout_s
            while len(seen) < len(self.config.nodes) and time.monotonic() < deadline:
                msg = bus.recv(timeout=0.1)
                if msg is None or msg.arbitration_id >> protocol.CMD_ID_BITS not in self.config.nodes:
                    continue
                with contextlib.suppress(ProtocolError):
                    frame = protocol.from_message(msg)
                    if frame.name == "Heartbeat" and not frame.is_request:
                        seen[frame.node_id] = AxisState(int(frame.signals["Axis_State"])).name
        finally:
            bus.shutdown()
        missing = [n for n in self.config.nodes if n not in seen]
        if missing:
            raise RuntimeError(f"no heartbeat of node(s) {missing} through the adapter on {self.path}")
        return seen

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Physics in real time (one fixed step per deadline), the IMU on its 10 ms grid, ground
        truth at ``record_rate_hz``, until ``stop()`` or ``duration`` s."""
        cfg = self.config
        h = cfg.world.physics_dt
        t0 = time.monotonic()
        k = 0
        next_imu = t0 + self._imu_period
        next_record = t0
        max_burst = max(1, int(cfg.max_burst_s / h))
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            step_due = t0 + (k + 1) * h
            wake = min(step_due, next_imu, next_record)
            if now < wake:
                self._stop.wait(wake - now)
                continue
            busy0 = time.perf_counter()
            due_steps = math.floor((now - t0) / h) - k
            if due_steps > max_burst:  # fell far behind (machine overloaded): skip, do not burst
                self.skipped_steps += due_steps - 1
                k += due_steps - 1
            if now >= step_due:
                with self.lock:
                    self.world.step(h)
                k += 1
                self.physics_steps += 1
                self._check_axes(now)
            if now >= next_imu:
                self._publish_imu(now)
                next_imu += self._imu_period
                if next_imu < now:
                    next_imu = now + self._imu_period
            if now >= next_record:
                self._sample(now)
                next_record += self._record_period
                if next_record < now:
                    next_record = now + self._record_period
            self.busy_s += time.perf_counter() - busy0
        self.wall_s = time.monotonic() - t0

    def figures(self) -> dict[str, Any]:
        out = super().figures()
        out.update({
            "real_time_factor": round(self.world.time / self.wall_s, 4) if self.wall_s else None,
            "compute_real_time_factor": round(self.world.time / self.busy_s, 1) if self.busy_s else None,
            "skipped_steps": self.skipped_steps,
            "adapter": dataclasses.asdict(self.adapter.adapter.counters),
        })
        return out

    def close(self) -> None:
        self._stop.set()
        self.controllers.stop()
        self.adapter.stop()
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        with contextlib.suppress(Exception):
            self._bus_adapter.shutdown()
        self._close_rig()


class LockstepSphereSimulator(_SphereRig):
    """The same rig on a ``SimClock``: every advance of the clock steps the physics in fixed steps,
    runs the controllers to each step's end, publishes the IMU and samples the ground truth when
    due, and hands the monitor every frame sent. A host in the same process reaches the bus as
    ``{"can": {"interface": "virtual", "channel": <channel>}, "nodes": [...]}``."""

    def __init__(self, clock: SimClock, config: SphereSimConfig | None = None, record: Path | None = None,
                 channel: str | None = None) -> None:
        super().__init__(config, clock, channel, record)
        self.sim_clock = clock
        self._t = clock.now()
        self._t_phys = clock.now()
        self._next_imu = clock.now()
        self._next_record = clock.now()
        clock.add_listener(self._advance)

    def _frame_wall(self) -> Callable[[can.Message], float] | None:
        return lambda _msg: self.clock.wall()

    def endpoint(self) -> dict[str, Any]:
        return {"can": {"interface": "virtual", "channel": self.channel, "bitrate": BITRATE},
                "nodes": self.endpoint_nodes()}

    def _advance(self, t_old: float, t_new: float) -> None:
        h = self.config.world.physics_dt
        while True:
            t_step = self._t_phys + h
            t_next = min(t_step, self._next_imu, self._next_record)
            if t_next > t_new + 1e-12:
                break
            self.controllers.step(t_next)
            self._drain_monitor()
            if t_next >= t_step - 1e-12:
                with self.lock:
                    self.world.step(h)
                self._t_phys = t_step
                self._check_axes(t_next)
            if t_next >= self._next_imu - 1e-12:
                self._publish_imu(t_next)
                self._next_imu += self._imu_period
            if t_next >= self._next_record - 1e-12:
                self._sample(t_next)
                self._next_record += self._record_period
        self.controllers.step(t_new)
        self._drain_monitor()
        self._t = t_new

    def _drain_monitor(self) -> None:
        while (msg := self._bus_mon.recv(timeout=0.0)) is not None:
            self.monitor.on_message_received(msg)

    def close(self) -> None:
        with contextlib.suppress(ValueError):
            self.sim_clock.remove_listener(self._advance)
        self._close_rig()


__all__ = [
    "BusMonitor",
    "GearedWheelPlant",
    "LockstepSphereSimulator",
    "SimulatedImuNode",
    "SphereSimConfig",
    "SphereSimulator",
    "can_frame_bits",
    "euler_zyx",
    "nominal_frame_bits",
]
