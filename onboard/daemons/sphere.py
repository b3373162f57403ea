"""The ``sphere`` daemon: the spherical robot's control process (paper system 5).

One CAN bus (SocketCAN ``can0`` on the robot; any python-can endpoint) carries the two motor
controllers (ODrive CANSimple 0.6, nodes ``can.nodes`` = left, right) and the IMU node
(``drivers/canmotor/sphere_imu.dbc``). At start the daemon waits for the IMU's readings, then
brings both axes up (velocity control, CLOSED_LOOP_CONTROL confirmed by heartbeats). Every
control tick (100 Hz, absolute deadlines) it

1. reads the IMU (heading θ_b = yaw, pitch, fan tilt φ_b) and both encoders;
2. dead-reckons the ball's centre: distance = (R/h)·r_w·(mean wheel angle change) + R·(pitch
   change), along the IMU heading (``SphereOdometry``; there is no other position onboard);
3. follows the reference path: the target direction θ is the direction from the estimated
   position to the point ``lookahead`` m further along the path than the estimate's projection
   (``guidance = "lookahead"``), or the path's own direction there (``"direction"``, the paper's
   straight-line target); the ball's reference speed ramps up over ``ramp_s``, down over the last
   ``stop_s`` of the path, and is turned into the car's speed by ÷ R/h;
4. runs the fuzzy motion controller (e_θ = θ − θ_b → Δv_y) when ``control.motion`` is on (off:
   the car drives straight at the reference speed) and the balance controller (e_φ = φ − φ_b →
   Δv_x) when ``control.balance`` is on, combines them and converts with eq. 2
   (``onboard.control.sphere_fuzzy``);
5. turns the wheel speeds into motor speeds (× ``drive.gear_ratio``, × ``drive.motor_direction``)
   and stores them as the axes' setpoints.

Output timing: each tick *begins* by sending, as Set_Input_Vel to both axes, the setpoints the
previous tick computed (``send_velocities``), and only then receives and computes. The frames
leave on the loop's absolute deadlines, at a fixed point of the tick, whatever the step's compute
time (a few ms at p99 on a loaded computer), at the cost of one period (10 ms at 100 Hz) of fixed
latency between the readings and the setpoints computed from them, as in control loops on
fixed-rate I/O. The client's stream thread feeds the axes (and with them the controllers'
watchdogs) on its own only when a tick is more than half a period late; after a fault nothing is
streamed.

Safety: both axes go to IDLE on SIGTERM/SIGINT, on any error in the control step, when the IMU
goes silent (a reading older than ``imu.max_age_s``) or freezes (identical readings for
``imu.frozen_after_s``), and when an axis is lost (no heartbeat), drops out of
closed loop (watchdog, fault) or the bus fails (``CanMotorClient.health``). After a fault the
daemon exits with code 3 (``safety.on_fault = "exit"``, health "fault", for systemd to restart
it) or stays up with the axes idle (``"hold"``, health "safe"). Exit codes: 0 stopped by a signal
or done, 1 an unexpected exception, 2 configuration or outputs, 3 bus, axes or IMU absent or lost.

Lifecycle (``onboard.runtime.lifecycle``, health states of ``HEALTH_STATES``): configuring (the
outputs, then the CAN bus and the client: :class:`SphereDaemon`'s ``on_configure``) → inactive →
``[realtime]`` → activate (the IMU, the bring-up) → active (the control loop) → deactivating
(both axes to IDLE, the client closed) → finalized, or fault.

Scheduling: ``[realtime]`` (:class:`onboard.runtime.realtime.RealtimeConfig`; default SCHED_FIFO
priority 50 and locked memory, falling back to SCHED_OTHER with the reason logged and in the health
file; the interpreter's switch interval ``switch_interval_s``, 0.5 ms, so the stream thread gets the
interpreter within that of its deadline while the step runs), applied by the lifecycle after
configure to every thread of the process, so the control loop, the Set_Input_Vel stream, the
receiver and the telemetry writer all run under it before the loop starts; after the bring-up the
objects built so far are frozen out of the garbage collector's full collections (``gc.freeze``).
The ``slcan`` link is read in whole reads (:mod:`drivers.canmotor.slcan_reader`), not one byte per
call.

Telemetry (MCAP): ``/sphere/state`` and ``/sphere/cmd`` every tick, ``/sphere/bus`` every second
(frame counters), ``/sphere/event``, and at the end ``/sphere/loop`` (loop timing) and
``/sphere/summary``, and ``/sphere/lifecycle`` (the state changes); ``/sphere/pose`` and ``/tf`` in
Foxglove's schemas at ``output.foxglove_pose_hz`` (docs/telemetry.md); the health file carries the
state, the phase, the errors, the path progress, the CPU share and the loop statistics.
Units: m, s, rad (degrees only where a name says ``_deg``), rev and rev/s at the motors.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.clock import Clock, WallClock
from core.logging import get_logger
from drivers.canmotor import imu as imu_codec
from drivers.canmotor.client import CanMotorClient, open_bus
from drivers.canmotor.config import AxisConfig, CanBusConfig
from drivers.canmotor.errors import BringUpError, BusOpenError, BusSendError, CanMotorError, NodeNotFoundError
from drivers.canmotor.imu import ImuReceiver, ImuSnapshot, ImuTap
from drivers.canmotor.protocol import InputMode
from onboard.control.sphere_fuzzy import (
    BalanceFuzzyConfig,
    Combination,
    MotionFuzzyConfig,
    SphereCommand,
    SphereDriveConfig,
    SphereFuzzyController,
)
from onboard.control.sphere_paths import PathConfig
from onboard.control.two_wheel import TwoWheelGeometry
from onboard.navigation.sphere_odometry import SphereOdometry
from onboard.runtime import foxglove
from onboard.runtime.config import bounded
from onboard.runtime.daemon import OutputConfig as BaseOutputConfig
from onboard.runtime.daemon import module_cli
from onboard.runtime.health import HealthReporter
from onboard.runtime.lifecycle import LifecycleDaemon, LifecycleError, Phase
from onboard.runtime.loop import LoopStats, LoopTick
from onboard.runtime.metrics import MetricsConfig, MetricsSample
from onboard.runtime.realtime import RealtimeConfig
from onboard.runtime.telemetry import TelemetryWriter

log = get_logger("jetbridge.sphere")

_TWO_PI = 2.0 * math.pi
#: The path counts as done when the ball's estimated projection is this close to its end (m).
DONE_TOLERANCE_M = 0.01
#: Least fraction of the reference speed during the final ramp-down, so the ball reaches the end.
MIN_END_SPEED_FRACTION = 0.15


def _wrap(angle: float) -> float:
    """Angle wrapped to [−π, π) (rad)."""
    return (angle + math.pi) % _TWO_PI - math.pi


#: The daemon's reference path section (``[trajectory]``).
TrajectoryConfig = PathConfig


# ---------------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class CanLinkConfig:
    """The CAN bus (a python-can interface and channel: ``socketcan``/``can0`` on the robot) and the
    motor controllers' node ids, left then right. ``sleep_after_open`` and ``tty_baudrate`` are for
    the ``slcan`` interface (None: python-can's defaults, 2 s and 115200)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = bounded(1_000_000, gt=0, doc="CAN bit rate (bit/s)")
    sleep_after_open: float | None = bounded(None, ge=0.0, le=10.0, doc="slcan: wait after opening (s)")
    tty_baudrate: int | None = bounded(None, gt=0, doc="slcan: serial baud rate")
    nodes: tuple[int, int] = bounded((0, 1), ge=0, le=63, doc="motor controller node ids: left, right")

    def __post_init__(self) -> None:
        self.bus()
        if self.nodes[0] == self.nodes[1]:
            raise ValueError(f"nodes must differ, got {list(self.nodes)}")

    def bus(self) -> CanBusConfig:
        return CanBusConfig(self.interface, self.channel, self.bitrate, self.sleep_after_open, self.tty_baudrate)


@dataclass(frozen=True)
class AxesConfig:
    """The settings of both axes (``drivers.canmotor.config.AxisConfig``): motor limits (rev/s, A),
    input mode, Set_Input_Vel period (s), the controllers' watchdog timeout (s, ≤ 1) and the
    heartbeat timing and bring-up waits (s)."""

    vel_limit: float = bounded(10.0, gt=0.0, doc="motor velocity limit (rev/s)")
    current_limit: float = bounded(10.0, gt=0.0, doc="motor current limit (A)")
    input_mode: Literal["passthrough", "vel_ramp"] = "passthrough"
    stream_period_s: float = bounded(0.01, gt=0.0, le=0.1, doc="Set_Input_Vel period (s)")
    watchdog_timeout_s: float = bounded(0.5, gt=0.0, le=1.0, doc="the controllers' axis watchdog (s)")
    heartbeat_period_s: float = bounded(0.1, gt=0.0, le=1.0, doc="the controllers' heartbeat period (s)")
    heartbeat_lost_periods: float = bounded(3.0, ge=1.5, le=20.0, doc="heartbeat periods before an axis is lost")
    heartbeat_wait_s: float = bounded(2.0, gt=0.0, le=30.0, doc="bring-up: wait for the first heartbeat (s)")
    state_timeout_s: float = bounded(0.5, gt=0.0, le=5.0, doc="wait for a requested state (s)")
    closed_loop_attempts: int = bounded(3, ge=1, le=10, doc="CLOSED_LOOP_CONTROL requests at most")

    def __post_init__(self) -> None:
        self.axis(0)

    def axis(self, node: int) -> AxisConfig:
        return AxisConfig(
            node_id=node, vel_limit=self.vel_limit, current_limit=self.current_limit,
            input_mode=InputMode.PASSTHROUGH if self.input_mode == "passthrough" else InputMode.VEL_RAMP,
            stream_period_s=self.stream_period_s, watchdog_timeout_s=self.watchdog_timeout_s,
            heartbeat_period_s=self.heartbeat_period_s, heartbeat_lost_periods=self.heartbeat_lost_periods,
            heartbeat_wait_s=self.heartbeat_wait_s, state_timeout_s=self.state_timeout_s,
            closed_loop_attempts=self.closed_loop_attempts,
        )  # fmt: skip


@dataclass(frozen=True)
class DriveConfig:
    """Wheel → motor: motor rev = ``gear_ratio`` × wheel rev; ``motor_direction`` (left, right) is
    the motor's sign for a wheel rolling the car forward (−1: a mirrored motor)."""

    gear_ratio: float = bounded(1.0, gt=0.0, le=1000.0, doc="motor rev per wheel rev")
    motor_direction: tuple[int, int] = (1, -1)

    def __post_init__(self) -> None:
        if any(d not in (1, -1) for d in self.motor_direction):
            raise ValueError(f"motor_direction must be +1 or -1 each, got {list(self.motor_direction)}")


@dataclass(frozen=True)
class ImuConfig:
    """The IMU node: its id block (``base_id``, a multiple of 0x20; 0x700 = 1792 by default), its
    send rate (Hz), how long to wait for it at start (s), and the offset (deg) added to its yaw to
    give the heading in the field frame.

    Lost: a reading older than ``max_age_s`` = ``missed_periods`` / ``rate_hz`` + ``transport_allowance_s``
    (default 8 × 10 ms + 70 ms = 0.15 s: eight frames in a row missing, plus what the bus, the
    USB adapter and the scheduler of a loaded computer may add to a frame's way; ``timeout_s``
    overrides the sum). Frozen: the orientation and the rates both bit-identical for
    ``frozen_after_s`` (0.3 s, 30 readings at 100 Hz; None: not checked). A live gyroscope's noise
    (σ ≥ 1 LSB = 0.001 rad/s for a MEMS gyro at 100 Hz) makes three identical rates in a row
    unlikely (< 0.3³ per reading) and 30 impossible in practice; a frozen sensor repeats them
    exactly."""

    base_id: int = bounded(imu_codec.IMU_BASE_ID, ge=0, le=0x7E0, doc="first id of the IMU's block")
    rate_hz: float = bounded(100.0, gt=0.0, le=1000.0, doc="the IMU's send rate (Hz)")
    missed_periods: float = bounded(8.0, ge=1.0, le=100.0, doc="IMU periods without a reading before it is lost")
    transport_allowance_s: float = bounded(0.07, ge=0.0, le=1.0, doc="delay allowed on a reading's way (s)")
    timeout_s: float | None = bounded(None, gt=0.0, le=1.0, doc="override: IMU lost when its reading is older (s)")
    frozen_after_s: float | None = bounded(0.3, gt=0.0, le=10.0, doc="IMU frozen: readings identical this long (s)")
    startup_timeout_s: float = bounded(5.0, gt=0.0, le=120.0, doc="wait for the IMU at start (s)")
    yaw_offset_deg: float = bounded(0.0, ge=-180.0, le=180.0, doc="heading = IMU yaw + this (deg)")

    def __post_init__(self) -> None:
        imu_codec.check_base_id(self.base_id)

    @property
    def max_age_s(self) -> float:
        """The oldest reading still in use (s): ``timeout_s``, or missed periods + transport allowance."""
        if self.timeout_s is not None:
            return self.timeout_s
        return self.missed_periods / self.rate_hz + self.transport_allowance_s


@dataclass(frozen=True)
class CombinationConfig:
    """How the two fuzzy outputs become (v, ω) (``onboard.control.sphere_fuzzy.Combination``):
    ``heading`` (eqs. 1–2 as printed), ``steer`` or ``yaw_rate``; τ (s) and k_ω (rad/s per m/s)."""

    combination: Literal["heading", "steer", "yaw_rate"] = "yaw_rate"
    heading_time_constant: float = bounded(1.0, gt=0.0, doc="τ of heading and steer (s)")
    yaw_gain: float = bounded(1.0, gt=0.0, doc="k_ω of yaw_rate (rad/s per m/s)")

    def build(self) -> SphereDriveConfig:
        return SphereDriveConfig(Combination(self.combination), self.heading_time_constant, self.yaw_gain)


@dataclass(frozen=True)
class ControlConfig:
    """The control loop: rate (Hz), which fuzzy controllers run, the fan's target tilt (deg), the
    ball-speed ratio R/h (ball speed over the wheels' mean rim speed; 0.20/0.1639 for the paper's
    robot), the start delay (s) and the speed ramps at the start and at the end of the path (s)."""

    rate_hz: float = bounded(100.0, ge=20.0, le=500.0, doc="control loop rate (Hz)")
    motion: bool = True
    balance: bool = False
    fan_tilt_target_deg: float = bounded(0.0, ge=-45.0, le=45.0, doc="φ, the fan's target tilt (deg)")
    speed_ratio: float = bounded(1.2202, gt=0.5, le=2.0, doc="R/h: ball speed / mean wheel rim speed")
    start_delay_s: float = bounded(0.5, ge=0.0, le=60.0, doc="hold at rest after bring-up (s)")
    ramp_s: float = bounded(2.0, ge=0.0, le=30.0, doc="reference speed ramp at the start (s)")
    stop_s: float = bounded(1.5, ge=0.0, le=30.0, doc="reference speed ramp down before the end (s)")
    send_yield_s: float = bounded(
        0.0002, ge=0.0, le=0.002,
        doc="sleep after sending a tick's frames (s, wall time only): the kernel's tty worker hands them to "
            "the adapter before the step computes")


@dataclass(frozen=True)
class OdometryConfig:
    """Dead reckoning of the ball's centre: its position at start (m, field frame) and the shell's
    radius R (m, for the car-pitch term)."""

    start: tuple[float, float] = (0.0, 0.0)
    shell_radius: float = bounded(0.20, gt=0.0, le=5.0, doc="shell radius R (m)")
    pitch_correction: bool = True


@dataclass(frozen=True)
class SafetyConfig:
    """What happens at the path's end (``hold``: zero speed, axes armed; ``idle``: axes idle; ``exit``:
    axes idle, exit 0) and after a fault (``exit`` with code 3; ``hold``: stay up, axes idle)."""

    when_done: Literal["hold", "idle", "exit"] = "hold"
    on_fault: Literal["exit", "hold"] = "exit"


@dataclass(frozen=True)
class SphereOutputConfig(BaseOutputConfig):
    """The daemon's outputs (:class:`onboard.runtime.daemon.OutputConfig`: the telemetry log and the
    health file, unset = not written) and the period of ``/sphere/bus`` (s)."""

    bus_stats_period_s: float = bounded(1.0, gt=0.0, doc="/sphere/bus period (s)")


#: The ``[output]`` table under the name the harness and older code import.
OutputConfig = SphereOutputConfig


@dataclass(frozen=True)
class SphereConfig:
    can: CanLinkConfig = field(default_factory=CanLinkConfig)
    axes: AxesConfig = field(default_factory=AxesConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    geometry: TwoWheelGeometry = field(default_factory=TwoWheelGeometry)
    motion: MotionFuzzyConfig = field(default_factory=MotionFuzzyConfig)
    balance: BalanceFuzzyConfig = field(default_factory=BalanceFuzzyConfig)
    combine: CombinationConfig = field(default_factory=CombinationConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    output: SphereOutputConfig = field(default_factory=SphereOutputConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self) -> None:
        top = self.geometry.max_wheel_speed / _TWO_PI * self.drive.gear_ratio
        if top > self.axes.vel_limit:
            raise ValueError(
                f"geometry.max_wheel_speed {self.geometry.max_wheel_speed:g} rad/s × gear ratio "
                f"{self.drive.gear_ratio:g} is {top:.3g} motor rev/s, beyond axes.vel_limit {self.axes.vel_limit:g}"
            )
        for node in self.can.nodes:
            if imu_codec.is_imu_id(node << 5, self.imu.base_id):
                raise ValueError(f"motor node {node} uses the IMU's id block 0x{self.imu.base_id:03X}")


# -------------------------------------------------------------------------------------- daemon
class ImuLostError(CanMotorError):
    """No usable IMU reading (at start, or older than ``imu.max_age_s``, or frozen)."""


def required_imu_messages(config: SphereConfig) -> tuple[str, ...]:
    """The IMU messages the configured control needs."""
    return (imu_codec.ORIENTATION, imu_codec.FAN_TILT) if config.control.balance else (imu_codec.ORIENTATION,)


def open_client(config: SphereConfig, clock: Clock, *, background: bool = True,
                bus: Any | None = None) -> tuple[CanMotorClient, ImuReceiver]:
    """The motor client on an :class:`ImuTap` over the configured bus (or ``bus``, then owned too)
    and the IMU receiver it feeds. BusOpenError when the bus cannot be opened."""
    raw = bus if bus is not None else open_bus(config.can.bus())
    receiver = ImuReceiver(clock, base_id=config.imu.base_id)
    tap = ImuTap(raw, receiver, owns_bus=True)
    axes = [config.axes.axis(n) for n in config.can.nodes]
    try:
        client = CanMotorClient(tap, axes, clock=clock, background=background, owns_bus=True,
                                description=config.can.bus().describe(), close_timeout_s=1.0)
    except BaseException:
        tap.shutdown()
        raise
    return client, receiver


class SphereFaultError(LifecycleError):
    """The control step found a fault and idled both axes; with ``safety.on_fault = "exit"`` the
    daemon stops with exit code 3."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason, code=3)


class SphereDaemon(LifecycleDaemon[SphereConfig]):
    """The spherical robot's daemon on the one lifecycle (``onboard.runtime.lifecycle``).

    ``on_configure`` opens the CAN client (unless ``client`` and ``imu`` are given: a lock-step
    test's, on a SimClock ``clock``); ``on_activate`` is :meth:`start` (the IMU, the bring-up);
    ``step`` is :meth:`control_step` at ``control.rate_hz``; ``on_deactivate`` brings both axes to
    IDLE and closes the client; ``on_finalize`` writes the summary. A caller that owns the loop
    (a test) calls ``start()``, ``control_step()`` and ``shutdown()`` itself.
    """

    name = "sphere"
    config_type = SphereConfig

    def __init__(self, config: SphereConfig, client: CanMotorClient | None = None, imu: ImuReceiver | None = None,
                 clock: Clock | None = None, telemetry: TelemetryWriter | None = None,
                 health: HealthReporter | None = None) -> None:
        super().__init__(config, clock=clock)
        if (client is None) != (imu is None):
            raise ValueError("give both the client and its IMU receiver (open_client), or neither")
        self._client = client
        self._imu = imu
        if telemetry is not None:
            self.telemetry = telemetry
        if health is not None:
            self.health = health
        self.path = config.trajectory.build()
        self.controller = SphereFuzzyController(config.geometry, config.motion, config.balance, config.combine.build())
        self.odometry = SphereOdometry(config.odometry.start, config.control.speed_ratio,
                                       config.geometry.wheel_radius, config.odometry.shell_radius,
                                       config.odometry.pitch_correction)
        self.required = required_imu_messages(config)
        self.phase = "starting"
        self.fault: str | None = None
        self.last_command: SphereCommand | None = None
        self.ticks = 0
        #: The stream thread sends on its own only when a tick is this late (s): half a period.
        self._hold_off_s = 0.5 / config.control.rate_hz
        #: The pause after each tick's send (s); only in wall time (a simulated clock has no kernel workers).
        self._send_yield_s = config.control.send_yield_s if isinstance(self.clock, WallClock) else 0.0
        self._t_start: float | None = None
        self._s = 0.0
        self._cross = 0.0
        self._done_at: float | None = None
        self._cross_sq = 0.0
        self._cross_max = 0.0
        self._cross_n = 0
        self._fan_max = 0.0
        self._next_bus_stats = -math.inf
        self._cpu0 = time.process_time()
        self._wall0 = time.monotonic()
        self._foxglove_pose: foxglove.PosePublisher | None = None
        self._summarised = False

    @property
    def client(self) -> CanMotorClient:
        """The CAN motor client (LifecycleError before ``on_configure`` opened it)."""
        if self._client is None:
            raise LifecycleError("the CAN client is not open", code=3)
        return self._client

    @property
    def imu(self) -> ImuReceiver:
        """The IMU receiver the client's bus feeds."""
        if self._imu is None:
            raise LifecycleError("the CAN client is not open", code=3)
        return self._imu

    @property
    def loop_stats(self) -> LoopStats | None:
        """The control loop's timing statistics (None before it ran)."""
        return self.loop.stats if self.loop is not None else None

    # --- the lifecycle hooks -----------------------------------------------------------------
    def loop_rate_hz(self) -> float:
        return self.config.control.rate_hz

    def on_configure(self) -> None:
        """Open the CAN bus and the client (its receive and stream threads start here; the
        scaffold applies ``[realtime]`` to them before ``on_activate``)."""
        if self._client is None:
            self._client, self._imu = open_client(self.config, self.clock)

    def on_activate(self) -> None:
        """Wait for the IMU and bring both axes up (:meth:`start`)."""
        try:
            self.start()
        except ImuLostError:
            if self.stop_requested:  # stopped while waiting: a clean stop
                return
            raise
        cfg = self.config
        log.info("running", extra={"trajectory": cfg.trajectory.kind, "rate_hz": cfg.control.rate_hz,
                                   "motion": cfg.control.motion, "balance": cfg.control.balance})

    def step(self, tick: LoopTick | None) -> bool:
        """One control cycle (:meth:`control_step`); after a fault with ``safety.on_fault = "exit"``
        raises SphereFaultError (exit code 3)."""
        keep_going = self.control_step(tick)
        if not keep_going and self.fault is not None:
            raise SphereFaultError(self.fault)
        return keep_going

    def on_deactivate(self) -> None:
        """Zero setpoints, both axes to IDLE and the client closed."""
        self._rest()

    def on_finalize(self) -> None:
        """Close the client if still open; the summary to the log, the telemetry and the health file."""
        self._rest()
        self._summarise()

    def health_fields(self) -> dict[str, Any]:
        return {
            "phase": self.phase, "fault": self.fault, "last_error": self.last_error,
            "path_progress_m": round(self._s, 3), "cross_track_m": round(self._cross, 4),
            "cpu_percent": self.cpu_percent(),
        }

    def metrics_sample(self, sample: MetricsSample) -> None:
        """At a scrape: the CAN link (every axis heard within its heartbeat timeout), the
        Set_Input_Vel frames sent, the bus errors, the age (s) of the IMU's orientation and of each
        axis's encoder estimates."""
        client, imu = self._client, self._imu
        if client is None or imu is None:
            return
        now = self.clock.now()
        axes = [client.status(n, now) for n in self.config.can.nodes]
        sample.link("can", client.is_open and not any(a.lost for a in axes))
        counters = client.counters()
        sample.commands_sent(counters.sent.get("Set_Input_Vel", 0), "set_input_vel")
        sample.counter("can_bus_errors", "CAN frames that could not be sent.", counters.bus_errors)
        sample.sensor_age("imu_orientation", imu.snapshot(now).age_s(imu_codec.ORIENTATION))
        for axis in axes:
            sample.sensor_age(f"encoder_{axis.node_id}", axis.encoder_age_s)

    def on_error(self, exc: Exception, phase: Phase) -> int:
        """Exit codes: 3 for the bus, the axes or the IMU (absent or lost) and a fault in the loop,
        2 for the outputs, 1 for anything else (logged with its traceback)."""
        if isinstance(exc, SphereFaultError):
            log.error("stopping after the fault", extra={"error": str(exc)})
            return exc.code
        if isinstance(exc, LifecycleError):
            return super().on_error(exc, phase)
        if isinstance(exc, BusOpenError):
            self.last_error = str(exc)
            log.error("CAN bus unavailable", extra={"error": self.last_error})
            return 3
        if isinstance(exc, ImuLostError):
            self.last_error = str(exc)
            log.error("IMU unavailable", extra={"error": self.last_error})
            return 3
        if isinstance(exc, CanMotorError):
            self.fault = self.last_error = f"{type(exc).__name__}: {exc}"
            lost = "motor controllers unavailable" if isinstance(exc, NodeNotFoundError | BringUpError) else None
            log.error(lost or "CAN link failed", extra={"error": self.last_error})
            return 3
        if isinstance(exc, OSError) and phase == "configure":
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.error("cannot write the daemon's outputs", extra={"error": self.last_error})
            return 2
        log.exception(f"{phase} failed; bringing both axes to IDLE")
        self.last_error = "unexpected exception (see the log)"
        return 1

    # --- start and stop ----------------------------------------------------------------------
    def wait_for_imu(self) -> ImuSnapshot:
        """Until every required IMU message has a fresh reading (ImuLostError after
        ``imu.startup_timeout_s``); receives through the client (lock step or background)."""
        cfg = self.config.imu
        deadline = self.clock.now() + cfg.startup_timeout_s
        while True:
            self.client.service()
            snap = self.imu.snapshot()
            if snap.fresh(self.required, cfg.max_age_s):
                return snap
            if self.stop_requested:
                raise ImuLostError("stop requested while waiting for the IMU")
            if self.clock.now() >= deadline:
                counters = self.imu.counters()
                raise ImuLostError(
                    f"no usable IMU reading of {', '.join(self.required)} (base id 0x{cfg.base_id:03X}) within "
                    f"{cfg.startup_timeout_s:g} s; received {dict(counters.received)}, not valid "
                    f"{dict(counters.not_valid)}, rejected {counters.rejected}"
                )
            self.clock.sleep(0.01)

    def start(self) -> None:
        """Wait for the IMU, bring both axes up (zero velocity), start the odometry."""
        self._set_phase("waiting for the IMU")
        snap = self.wait_for_imu()
        self._event("imu found", yaw=snap.orientation.yaw if snap.orientation else None,
                    fan=snap.fan is not None)
        self._set_phase("bringing the axes up")
        reports = self.client.bring_up()
        self._event("axes up", **{f"node_{n}": {"attempts": r.attempts, "cleared": r.cleared,
                                                 "duration_s": round(r.duration_s, 4)} for n, r in reports.items()})
        for node in self.config.can.nodes:
            self.client.set_velocity(node, 0.0)
        self._t_start = self.clock.now() + self.config.control.start_delay_s
        self._cpu0, self._wall0 = time.process_time(), time.monotonic()
        self._set_phase("holding the start")

    def shutdown(self) -> None:
        """Both axes to IDLE (the client's close), the final figures to the log and the outputs: for
        a caller that owns the loop (the lifecycle does the same in deactivate and finalize)."""
        self._rest()
        self._summarised = False
        self._summarise()
        self.health.update(state="fault" if self.fault else "finalized")
        self.health.maybe_publish(force=True)

    def _rest(self) -> None:
        """Zero setpoints, then the client's close: both axes to IDLE (best effort), the link closed."""
        if self._client is None or not self._client.is_open:
            return
        with contextlib.suppress(Exception):
            for node in self.config.can.nodes:
                self._client.set_velocity(node, 0.0)
        try:
            self._client.close()
        except Exception as exc:  # close is best effort; the controllers' watchdogs cover the rest
            self.last_error = f"close: {type(exc).__name__}: {exc}"
            log.warning("closing the CAN client failed", extra={"error": self.last_error})

    def _summarise(self) -> None:
        """The summary to the log, ``/sphere/event`` and ``/sphere/summary``, and the health file."""
        if self._summarised or self._client is None:
            return
        self._summarised = True
        summary = self.summary()
        log.info("sphere stopped", extra=summary)
        if self.telemetry is not None:
            self.telemetry.log("/sphere/event", {"event": "stopped", **summary})
            self.telemetry.log("/sphere/summary", summary)
        self.health.update(**summary)

    # --- the control step ----------------------------------------------------------------------
    def control_step(self, tick: LoopTick | None = None) -> bool:
        """One control cycle; returns False when the daemon should exit.

        It first sends the setpoints the previous cycle computed (Set_Input_Vel to both axes), so
        the frames leave at the tick's start whatever this cycle's compute time; then it receives,
        checks the link and the IMU, and computes the setpoints the next tick sends.
        """
        now = self.clock.now()
        with contextlib.suppress(BusSendError):  # a failed send: the stream retries, health judges the link
            self.client.send_velocities(now, hold_off_s=self._hold_off_s)
        if self._send_yield_s > 0.0:
            # A serial adapter's bytes leave through a kernel worker of ordinary priority; computing
            # straight on at SCHED_FIFO holds it off on this core (up to the step's length, 2-3 ms).
            time.sleep(self._send_yield_s)
        self.ticks += 1
        self.client.service(now)
        if self.fault is not None:  # holding after a fault: nothing is driven
            return self.config.safety.on_fault == "hold"
        try:
            keep_going = self._control(now)
        except ImuLostError as exc:
            self.count_error("imu_lost")
            return self._fault(str(exc))
        except (CanMotorError, ValueError) as exc:
            self.count_error("can_motor" if isinstance(exc, CanMotorError) else "implausible_state")
            return self._fault(f"{type(exc).__name__}: {exc}")
        self._bus_stats(now)
        return keep_going

    def _control(self, now: float) -> bool:
        cfg = self.config
        if self._done_at is not None and cfg.safety.when_done != "hold":
            return True  # done, axes idle: nothing is driven
        health = self.client.health(now=now)
        health.check()  # AxisLostError for a silent axis, CanMotorError for any other problem
        snap = self.imu.snapshot(now)
        if not snap.fresh(self.required, cfg.imu.max_age_s):
            ages = ", ".join(f"{n} {snap.age_s(n):.3f} s" for n in self.required)
            raise ImuLostError(f"IMU silent: last readings {ages} old (limit {cfg.imu.max_age_s:g} s)")
        frozen_after = cfg.imu.frozen_after_s
        if frozen_after is not None:
            frozen = min(snap.unchanged_s(imu_codec.ORIENTATION), snap.unchanged_s(imu_codec.RATES))
            if frozen >= frozen_after:
                raise ImuLostError(f"IMU frozen: orientation and rates identical for {frozen:.3f} s "
                                   f"(limit {frozen_after:g} s)")
        assert snap.orientation is not None and self._t_start is not None
        yaw = _wrap(snap.orientation.yaw + math.radians(cfg.imu.yaw_offset_deg))
        enc = [health.axes[n].encoder for n in cfg.can.nodes]
        if any(e is None for e in enc):
            raise CanMotorError("no encoder estimates")
        k = [d / cfg.drive.gear_ratio for d in cfg.drive.motor_direction]
        wheel_rev = [e.position * g for e, g in zip(enc, k, strict=True) if e is not None]
        wheel_speed = [e.velocity * g for e, g in zip(enc, k, strict=True) if e is not None]
        x, y = self.odometry.update(wheel_rev[0], wheel_rev[1], yaw, snap.orientation.pitch)
        self._s, self._cross = self.path.project(x, y, self._s)
        t = now - self._t_start
        keep_going = True
        if t >= 0.0 and self._done_at is None and self._s >= self.path.length - DONE_TOLERANCE_M:
            self._done_at = now
            self._event("path done", s=self._s, cross_track_m=self._cross)
            keep_going = self._end_of_path()
            if cfg.safety.when_done != "hold":
                return keep_going
        v_ball = 0.0 if self._done_at is not None else self._reference_speed(t)
        if cfg.trajectory.guidance == "lookahead":
            tx, ty = self.path.point_at(self._s + cfg.trajectory.lookahead)
            target = math.atan2(ty - y, tx - x)
        else:
            target = self.path.direction_at(self._s)
        fan = snap.fan.tilt if snap.fan is not None else None
        command = self.controller.command(
            target if cfg.control.motion else yaw, yaw, v_ball / cfg.control.speed_ratio,
            fan_tilt=fan if cfg.control.balance else None,
            fan_tilt_target=math.radians(cfg.control.fan_tilt_target_deg),
        )
        moving = t >= 0.0 and self._done_at is None
        wheels = command.wheel_speeds_rev_s if moving else np.zeros(2)
        motors = [float(w) * cfg.drive.gear_ratio * d for w, d in zip(wheels, cfg.drive.motor_direction, strict=True)]
        for node, value in zip(cfg.can.nodes, motors, strict=True):
            self.client.set_velocity(node, value)  # sent at the next tick's start
        self.last_command = command
        if moving:
            self._cross_sq += self._cross**2
            self._cross_n += 1
            self._cross_max = max(self._cross_max, abs(self._cross))
            self._set_phase(f"following the {self.path.kind} {self._s:.2f}/{self.path.length:.2f} m", quiet=True)
        if fan is not None:
            self._fan_max = max(self._fan_max, abs(fan))
        self._log(snap, yaw, wheel_rev, wheel_speed, x, y, t, v_ball, target, fan, command, motors)
        return keep_going

    def _reference_speed(self, t: float) -> float:
        """The ball's reference speed (m/s) at ``t`` s after the start: smooth ramps up over
        ``ramp_s`` and down over the path's last ``stop_s``·speed metres."""
        cfg = self.config
        v = cfg.trajectory.speed
        if t < 0.0:
            return 0.0
        scale = 1.0
        if cfg.control.ramp_s > 0.0 and t < cfg.control.ramp_s:
            u = t / cfg.control.ramp_s
            scale = u * u * (3.0 - 2.0 * u)
        remaining = self.path.length - self._s
        stop_distance = 0.5 * v * cfg.control.stop_s
        if stop_distance > 0.0 and remaining < stop_distance:
            scale = min(scale, max(MIN_END_SPEED_FRACTION, math.sqrt(max(remaining, 0.0) / stop_distance)))
        return v * scale

    def _end_of_path(self) -> bool:
        """The path's end: ``hold`` keeps the axes armed at zero speed, ``idle`` and ``exit`` idle them."""
        mode = self.config.safety.when_done
        if mode == "hold":
            for node in self.config.can.nodes:
                self.client.set_velocity(node, 0.0)
            self._set_phase("done, holding")
            return True
        self.client.idle()
        self._set_phase("done, axes idle")
        return mode != "exit"

    def _fault(self, reason: str) -> bool:
        """A fault: both axes to IDLE (best effort), logged; returns whether to keep running
        (``safety.on_fault = "hold"``: the daemon stays up, health "safe")."""
        self.fault = reason
        self.last_error = reason
        log.error("fault: bringing both axes to IDLE", extra={"error": reason})
        try:
            self.client.idle(timeout_s=self.config.axes.state_timeout_s)
        except CanMotorError as exc:
            log.warning("IDLE not confirmed (the controllers' watchdogs disarm the axes)", extra={"error": str(exc)})
        self._event("fault", error=reason)
        self._set_phase("fault: axes idle")
        if self.config.safety.on_fault != "hold":
            return False  # step() raises SphereFaultError: health "fault", exit code 3
        self.set_safe(reason)
        self.publish_health(force=True)
        return True

    # --- reporting ---------------------------------------------------------------------------
    def cpu_percent(self) -> float | None:
        wall = time.monotonic() - self._wall0
        return round(100.0 * (time.process_time() - self._cpu0) / wall, 2) if wall >= 1.0 else None

    def summary(self) -> dict[str, Any]:
        counters = self.client.counters()
        imu = self.imu.counters()
        return {
            "ticks": self.ticks,
            "phase": self.phase,
            "fault": self.fault,
            "last_error": self.last_error,
            "path_progress_m": round(self._s, 4),
            "estimated_rms_cross_track_m": math.sqrt(self._cross_sq / self._cross_n) if self._cross_n else None,
            "estimated_max_cross_track_m": self._cross_max if self._cross_n else None,
            "fan_tilt_max_deg": math.degrees(self._fan_max) if self._fan_max else None,
            "frames_sent": sum(counters.sent.values()),
            "frames_received": sum(counters.received.values()),
            "frames_rejected": counters.rejected + imu.rejected,
            "frames_unexpected": counters.unexpected,
            "bus_errors": counters.bus_errors,
            "imu_frames": sum(imu.received.values()),
            "imu_lost": sum(imu.lost.values()),
            "cpu_percent": self.cpu_percent(),
            "loop": self.loop_stats.summary() if self.loop_stats is not None else None,
        }

    def _set_phase(self, phase: str, quiet: bool = False) -> None:
        if phase != self.phase and not quiet:
            log.info(phase)
        self.phase = phase

    def _event(self, name: str, **fields: Any) -> None:
        log.info(name, extra=fields)
        if self.telemetry is not None:
            self.telemetry.log("/sphere/event", {"event": name, **fields})

    def _bus_stats(self, now: float) -> None:
        if self.telemetry is None or now < self._next_bus_stats:
            return
        self._next_bus_stats = now + self.config.output.bus_stats_period_s
        c, i = self.client.counters(), self.imu.counters()
        self.telemetry.log("/sphere/bus", {
            "sent": dict(c.sent), "received": dict(c.received), "rejected": c.rejected,
            "unexpected": c.unexpected, "bus_errors": c.bus_errors, "imu_received": dict(i.received),
            "imu_lost": dict(i.lost), "imu_not_valid": dict(i.not_valid), "imu_rejected": i.rejected,
        }, t=self.clock.wall())

    def _log(self, snap: ImuSnapshot, yaw: float, wheel_rev: list[float], wheel_speed: list[float],
             x: float, y: float, t: float, v_ball: float, target: float, fan: float | None,
             command: SphereCommand, motors: list[float]) -> None:
        if self.telemetry is None:
            return
        wall = self.clock.wall()
        o, r = snap.orientation, snap.rates
        self.telemetry.log("/sphere/state", {
            "t_path": t, "yaw": yaw, "roll": o.roll if o else None, "pitch": o.pitch if o else None,
            "rates": [r.x, r.y, r.z] if r else None, "fan_tilt": fan,
            "wheel_position": wheel_rev, "wheel_velocity": wheel_speed,
            "position": [x, y], "s": self._s, "cross_track": self._cross,
            "imu_age": snap.age_s(imu_codec.ORIENTATION),
            "encoder_age": [self.client.status(n, snap.now).encoder_age_s for n in self.config.can.nodes],
        }, t=wall)
        self.telemetry.log("/sphere/cmd", {
            "t_path": t, "v_ref": v_ball, "heading_target": target, "heading_error": _wrap(target - yaw),
            "e_theta_deg": command.e_theta_deg, "e_phi_deg": command.e_phi_deg,
            "delta_vy": command.delta_vy, "delta_vx": command.delta_vx, "v": command.v, "omega": command.omega,
            "wheel_speed": command.wheel_speeds_rev_s, "motor_speed": motors,
            "saturation_scale": command.saturation_scale,
        }, t=wall)
        if self.config.output.foxglove_topics:
            if self._foxglove_pose is None:
                self._foxglove_pose = foxglove.PosePublisher(self.telemetry, "/sphere/pose",
                                                             self.config.output.foxglove_pose_hz)
            self._foxglove_pose.update(snap.now, wall, x, y, roll=o.roll if o else 0.0, pitch=o.pitch if o else 0.0,
                                       yaw=yaw)


def run(config: SphereConfig, clock: Clock | None = None) -> int:
    """Run the daemon until SIGINT/SIGTERM (or the path's end with ``when_done = "exit"``); the exit codes
    of the module docstring."""
    return SphereDaemon(config, clock=clock).run()


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon sphere --config FILE``."""
    return SphereDaemon.main(config_path, log_format=log_format, log_level=log_level)


if __name__ == "__main__":
    sys.exit(module_cli("onboard.daemons.sphere", __doc__.splitlines()[0], main))
