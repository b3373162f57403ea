"""The ``mwor`` daemon: the Mecanum base's control process.

Every control tick (50–100 Hz, absolute deadlines) it reads the OpenCR's control-table block
in one READ, estimates the pose from wheel odometry and IMU yaw, runs the PI tracking law on
the configured reference trajectory, and writes the body velocity in one WRITE; every 100 ms
it writes the heartbeat. Every command sent and every state read goes to the telemetry log.

Lifecycle (``onboard.runtime.lifecycle``; the health file's ``state`` is one of
``onboard.runtime.health.HEALTH_STATES``): ``configuring`` (outputs opened, the board waited for
up to ``opencr.startup_timeout_s`` and identified) → ``inactive`` → ``[realtime]`` applied →
activation (zero velocity, torque on, first heartbeat) → ``active`` (the control loop at
``control.rate_hz``) → ``deactivating`` (zero velocity written, a few tries) → ``finalized``, or
``fault`` on an error. While the link is lost the state is ``safe``.

Safety: the wheels are stopped (zero velocity written) on SIGTERM/SIGINT, on any error in the
control step, and when the read stream fails; after ``safety.max_consecutive_failures``
failed transactions, or at once when the driver reports the link itself gone
(:class:`drivers.base.LinkLostError`: the port unplugged or hung up), the link counts as lost:
the daemon goes ``safe``, stops sending heartbeats (so the firmware holds the wheels at zero even
if a write gets through) and reopens the port at the next step, then every
``opencr.reconnect_period_s`` until the board answers again, then resumes tracking (``active``).

Mapping (``onboard.daemons.mwor_mapping``): with a ``[lidar]`` table the daemon reads the RPLIDAR
(scans polled from the driver's queue, never waited for; the port opened and reopened on a supervisor
thread with a backoff, so an unplugged LiDAR never stops the loop), runs FastSLAM 2.0 on every scan
in a worker process behind a bounded queue (``[slam]``), and tracks on the odometry corrected by the
SLAM pose (a complementary correction bounded per step, ``[slam.correction]``). It logs
``/mwor/slam_pose`` per SLAM result and ``/mwor/map`` (the planning map, PNG) every
``slam.map_period_s`` (and, in Foxglove's schemas, ``/mwor/scan``, ``/mwor/pose_slam``, ``/mwor/grid``;
``/mwor/pose`` and ``/tf`` with or without a LiDAR: docs/telemetry.md), and writes ``map.pgm`` +
``map.yaml`` (ROS map_server) and ``trajectory.tum`` into ``slam.map_dir`` on exit. Without the table:
no LiDAR, odometry alone, as before. While the LiDAR is lost the daemon keeps driving on odometry
(and the last correction).

Scheduling: ``[realtime]`` (:class:`onboard.runtime.realtime.RealtimeConfig`; default SCHED_FIFO
priority 50, locked memory, a 0.5 ms interpreter switch interval) is applied by the lifecycle
scaffold between configuration and activation, to every thread of the process (the telemetry
writer's included), before the loop's first tick; the status (what was applied, and why not the
rest) is logged and written to the health file (``realtime``).

Health file fields (besides those of the scaffold: ``state``, ``realtime``, ``loop``): ``phase``,
``link`` ("up"/"lost"), ``last_error``, ``tracking_error_m`` (the daemon's own estimate, m),
``cpu_percent`` (% of one core since activation), ``safe_reason``; at the end also the summary:
``driver_cycle_p50_ms``/``driver_cycle_p99_ms`` (READ + WRITE, ms), ``state_reads``,
``commands_sent``, ``link_losses``, ``estimated_rms_error_m``, ``estimated_max_error_m``. With a LiDAR:
``lidar`` ("connecting", "up", "lost"), ``lidar_losses``, ``slam`` (its counters: scans sent, dropped,
results, update time p50/p99 in ms, corrections accepted and refused, the last offset in m) and at
the end ``map`` (the map file written).

Exit codes: 0 stopped cleanly (SIGTERM/SIGINT, or the mission's end with ``when_done = "exit"``);
1 an unexpected error (the wheels stopped first); 2 a configuration error (file and key named)
or a telemetry log that cannot be opened (before the board is touched); 3 the OpenCR unavailable
at start (absent, silent or not an MWOR table within ``opencr.startup_timeout_s``).
"""

from __future__ import annotations

import base64
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from core.clock import Clock
from drivers.base import DriverError, LinkLostError
from drivers.lidar import LidarScan
from drivers.opencr import DeviceIdentity, OpenCRClient, OpenCRError, OpenCRState
from drivers.opencr.errors import CommError
from onboard.control.mecanum import MecanumGeometry
from onboard.control.pi_tracking import PITrackingConfig, PITrackingController, TrackingCommand
from onboard.control.trajectories import Reference, Trajectory, make_trajectory
from onboard.daemons.mwor_mapping import (
    LidarConfig,
    LidarLink,
    OdometryHistory,
    PoseFusion,
    RouteTrajectory,
    SlamConfig,
    SlamWorker,
    deskew_scan,
)
from onboard.navigation.odometry import WheelImuOdometry, yaw_from_quaternion
from onboard.runtime import foxglove
from onboard.runtime.config import bounded
from onboard.runtime.daemon import OutputConfig
from onboard.runtime.lifecycle import LifecycleDaemon, Phase
from onboard.runtime.loop import LoopTick
from onboard.runtime.metrics import MetricsConfig, MetricsSample
from onboard.runtime.realtime import RealtimeConfig

__all__ = ["ControlConfig", "LidarConfig", "MworConfig", "MworDaemon", "OpenCRLinkConfig", "OutputConfig",
           "SafetyConfig", "SlamConfig", "TrajectoryConfig", "main", "run"]

#: Tries of each write of the start (zero velocity, torque on) before the board counts as unavailable.
START_ATTEMPTS = 3

TrajectoryKind = Literal["line", "circle", "figure_eight", "rounded_square", "route"]
WhenDone = Literal["hold", "stop", "exit"]


@dataclass(frozen=True)
class OpenCRLinkConfig:
    """Serial endpoint of the OpenCR (a /dev/ttyACM* device, or a simulator's pty)."""

    port: str = "/dev/ttyACM0"
    baudrate: int = bounded(1_000_000, gt=0, doc="serial baud rate")
    response_timeout_s: float = bounded(0.02, gt=0.0, le=1.0, doc="bound on one transaction (s)")
    heartbeat_period_s: float = bounded(0.1, gt=0.0, le=0.4, doc="heartbeat write period (s)")
    reconnect_period_s: float = bounded(0.5, gt=0.0, le=10.0, doc="port reopen interval (s)")
    startup_timeout_s: float = bounded(10.0, gt=0.0, doc="how long to wait for the board at start (s)")


@dataclass(frozen=True)
class ControlConfig:
    """Control loop rate (Hz) and PI gains per axis x, y, θ."""

    rate_hz: float = bounded(50.0, ge=10.0, le=200.0, doc="control loop rate (Hz)")
    kp: tuple[float, float, float] = (3.0, 3.0, 3.0)
    ki: tuple[float, float, float] = (1.5, 1.5, 1.5)
    integral_limit: tuple[float, float, float] = (0.1, 0.1, 0.2)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Reference trajectory; unset parameters take the trajectory's own defaults. ``route``: the
    ``waypoints`` (m, in the frame of the start pose, the first one (0, 0)) at ``speed`` (default 0.3
    m/s) with ``accel`` (m/s²), heading fixed; its duration is the route's own."""

    kind: TrajectoryKind = "figure_eight"
    duration: float = bounded(30.0, gt=0.0, doc="tracking time (s)")
    start_delay_s: float = bounded(1.0, ge=0.0, doc="hold at the start before tracking (s)")
    heading: Literal["fixed", "tangent"] = "fixed"
    speed: float | None = None
    radius: float | None = None
    half_length: float | None = None
    half_width: float | None = None
    period: float | None = None
    side: float | None = None
    corner_radius: float | None = None
    direction: float | None = None
    waypoints: tuple[tuple[float, float], ...] = ()
    accel: float = bounded(0.3, gt=0.0, le=5.0, doc="route: acceleration at each waypoint (m/s²)")

    def __post_init__(self) -> None:
        self.build()  # an impossible combination is a configuration error, found at load time

    def build(self) -> Trajectory:
        if self.kind == "route":
            return RouteTrajectory(self.waypoints, speed=0.3 if self.speed is None else self.speed, accel=self.accel)
        if self.waypoints:
            raise ValueError(f"trajectory {self.kind!r} takes no waypoints (only kind = \"route\")")
        params = {k: v for k, v in asdict(self).items()
                  if k not in ("kind", "start_delay_s", "waypoints", "accel") and v is not None}
        try:
            return make_trajectory(self.kind, **params)
        except TypeError as exc:
            raise ValueError(f"trajectory {self.kind!r} does not take these parameters: {exc}") from None


@dataclass(frozen=True)
class SafetyConfig:
    max_consecutive_failures: int = bounded(3, ge=1, le=50, doc="failed reads before the link counts as lost")
    when_done: WhenDone = "hold"


@dataclass(frozen=True)
class MworConfig:
    opencr: OpenCRLinkConfig = field(default_factory=OpenCRLinkConfig)
    geometry: MecanumGeometry = field(default_factory=MecanumGeometry)
    control: ControlConfig = field(default_factory=ControlConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    lidar: LidarConfig | None = None
    slam: SlamConfig = field(default_factory=SlamConfig)


class MworDaemon(LifecycleDaemon[MworConfig]):
    """The control process on the one lifecycle (``onboard.runtime.lifecycle``): configure waits for
    the board and identifies it, activate enables the wheels, each step is one control cycle,
    deactivate stops the wheels, finalize logs the summary and closes the port.

    ``client``: use this OpenCR client instead of one made from ``config.opencr``; ``clock``: the
    loop's and the driver's clock (default wall time; a ``SimClock`` runs the daemon in simulated
    time). A test that owns the loop calls the hooks itself (``on_configure``, ``on_activate``,
    ``step``, ``on_deactivate``, ``on_finalize``).
    """

    name = "mwor"
    config_type = MworConfig

    def __init__(self, config: MworConfig, *, client: OpenCRClient | None = None,
                 clock: Clock | None = None) -> None:
        super().__init__(config, clock=clock)
        self.client = client if client is not None else OpenCRClient(
            config.opencr.port, baudrate=config.opencr.baudrate,
            response_timeout_s=config.opencr.response_timeout_s,
            heartbeat_period_s=config.opencr.heartbeat_period_s, clock=self.clock.now)
        self.trajectory = config.trajectory.build()
        #: tracking time (s): the configured duration, or a route's own
        self.duration = (float(self.trajectory.duration) if config.trajectory.kind == "route"
                         else config.trajectory.duration)
        self.controller = PITrackingController(
            PITrackingConfig(kp=config.control.kp, ki=config.control.ki,
                             integral_limit=config.control.integral_limit), config.geometry)
        self.odometry = WheelImuOdometry(config.geometry)
        self.identity: DeviceIdentity | None = None
        self.link_up = True
        self.failures = 0
        self.link_losses = 0
        self.state_reads = 0
        self.commands_sent = 0
        self.last_command: TrackingCommand | None = None
        self._t_start: float | None = None
        self._reference = Reference(np.zeros(3), np.zeros(3))
        self._last_step: float | None = None
        self._last_read_at: float | None = None
        self._last_reconnect = -math.inf
        self._errors_sq_sum = 0.0
        self._errors_n = 0
        self._error_max = 0.0
        self._io_times: deque[float] = deque(maxlen=10_000)  # read + command (+ heartbeat) per cycle (s)
        self._cpu0 = time.process_time()
        self._wall0 = time.monotonic()
        # mapping: present with a [lidar] table
        self.lidar: LidarLink | None = None
        self.slam: SlamWorker | None = None
        self.fusion = PoseFusion(config.slam.correction)
        self.history = OdometryHistory(config.slam.history_s, config.control.rate_hz)
        self._odom_pose = np.zeros(3)
        self._last_map_t: float | None = None
        self.map_written: str | None = None
        self.scans_short = 0
        self._foxglove_pose: foxglove.PosePublisher | None = None

    @property
    def mapping(self) -> bool:
        """Whether the daemon runs the LiDAR and the SLAM."""
        return self.config.lidar is not None

    # --- lifecycle hooks ---------------------------------------------------------------------
    def loop_rate_hz(self) -> float:
        """The control rate (Hz)."""
        return self.config.control.rate_hz

    def on_configure(self) -> None:
        """Wait for the board (up to ``opencr.startup_timeout_s``, or until a stop is requested)
        and identify it; an OpenCRError when it does not answer in time (exit code 3)."""
        deadline = self.clock.now() + self.config.opencr.startup_timeout_s
        while True:
            try:
                self.client.open()
                identity = self.client.identify()
                break
            except OpenCRError as exc:
                if self.clock.now() >= deadline:
                    raise
                if self.stop_requested:
                    self.log.info("stop requested while waiting for the OpenCR")
                    return
                self.log.info("waiting for the OpenCR", extra={"port": self.config.opencr.port, "error": str(exc)})
                self.client.close()
                self.clock.sleep(0.2)
        self.identity = identity
        self._start_mapping()
        # np.percentile imports numpy.ma on its first call (20–40 ms here): paid now, not in the loop's
        # first health publication (the loop statistics' percentiles), where it overran a period.
        np.percentile(np.zeros(1), 50.0)
        self.log.info("OpenCR identified", extra={"model_number": identity.model_number,
                                                  "model_information": identity.model_information,
                                                  "firmware_version": identity.firmware_version})

    def _start_mapping(self) -> None:
        """Start the SLAM worker (before real-time scheduling is applied: it stays a normal, niced
        process) and the LiDAR's supervisor thread."""
        cfg = self.config
        if cfg.lidar is None:
            return
        if cfg.slam.enabled and self.slam is None:
            self.slam = SlamWorker(cfg.slam).start()
        if self.lidar is None:
            self.lidar = LidarLink(cfg.lidar, clock=self.clock.now).start()
        self.log.info("mapping", extra={"lidar": cfg.lidar.port, "slam": cfg.slam.enabled,
                                        "particles": cfg.slam.filter.particles})

    def on_activate(self) -> None:
        """Command zero velocity, enable torque, send the first heartbeat (each write tried up to
        :data:`START_ATTEMPTS` times: one status packet lost at the start is not a dead board)."""
        self._start_write("zero velocity", lambda: self.client.set_body_velocity(0.0, 0.0, 0.0))
        self._start_write("torque on", lambda: self.client.set_torque(True))
        self.client.send_heartbeat(self.clock.now())
        self._cpu0, self._wall0 = time.process_time(), time.monotonic()  # CPU use counts from here
        if self.telemetry is not None:
            identity = asdict(self.identity) if self.identity is not None else {}
            self.telemetry.log("/mwor/event", {"event": "started", **identity})
        self.log.info("tracking", extra={"trajectory": self.config.trajectory.kind,
                                         "rate_hz": self.config.control.rate_hz})

    def _start_write(self, what: str, write: Callable[[], object]) -> None:
        for attempt in range(1, START_ATTEMPTS + 1):
            try:
                write()
                return
            except CommError as exc:  # a timeout or a damaged answer; a lost port is not retried
                if attempt == START_ATTEMPTS or isinstance(exc, LinkLostError):
                    raise
                self.log.warning(f"{what}: no valid answer (attempt {attempt} of {START_ATTEMPTS}), again",
                                 extra={"error": str(exc)})

    def step(self, tick: LoopTick | None = None) -> bool:
        """One control cycle; returns False when the mission asks the daemon to exit."""
        now = self.clock.now()
        if not self.link_up:
            self._try_reconnect(now)
            return True
        io_start = time.perf_counter()
        try:
            state = self.client.read_state()
        except OpenCRError as exc:
            self._read_failed(now, exc)
            return True
        io_read = time.perf_counter() - io_start
        self.failures = 0
        self.state_reads += 1
        self._last_read_at = now
        if self._t_start is None:
            self._t_start = now + self.config.trajectory.start_delay_s
        try:  # a reading that passed the CRC can still be implausible (NaN from a faulty IMU)
            yaw = yaw_from_quaternion(*state.imu.orientation_wxyz)
            odom = self.odometry.update(np.array([w.position for w in state.wheels]), yaw)
            pose = self._fuse(now, odom)
            keep_going, command = self._command(now, pose)
        except ValueError as exc:
            self._read_failed(now, exc)
            return True
        io_start = time.perf_counter()
        beat: int | None = None
        try:
            self.client.set_body_velocity(*command.body_velocity)
            self.commands_sent += 1
            beat = self.client.heartbeat_value if self.client.service(now) else None  # fixed 100 ms grid
            self._io_times.append(io_read + time.perf_counter() - io_start)
        except OpenCRError as exc:
            self._read_failed(now, exc)
        self.last_command = command
        self._log(now, state, pose, command, beat)
        if self.mapping:
            self._mapping_step(now)
        return keep_going

    # --- mapping --------------------------------------------------------------------------------
    def _fuse(self, now: float, odom: np.ndarray) -> np.ndarray:
        """The pose the controller tracks: odometry, corrected by SLAM when mapping with ``slam.fuse``."""
        odom = np.asarray(odom, dtype=np.float64)
        dt = 0.0 if self._last_step is None else now - self._last_step
        self._odom_pose = odom
        if not self.mapping:
            return odom
        self.history.add(now, odom)
        if not (self.config.slam.enabled and self.config.slam.fuse):
            return odom
        if self._t_start is None or now < self._t_start:  # the start hold: the map begins where the robot stands
            return self.fusion.fused(odom)
        return self.fusion.step(odom, dt)

    def _mapping_step(self, now: float) -> None:
        """Hand the newest scan (de-skewed by the odometry) to the worker; take the worker's results."""
        assert self.lidar is not None
        scan = self.lidar.poll()
        cfg = self.config
        if scan is not None and self.telemetry is not None and cfg.output.foxglove_topics:
            self._publish_scan(scan)
        if scan is not None and self.slam is not None:
            if int(scan.valid.sum()) < cfg.slam.min_valid or not len(self.history):
                self.scans_short += 1
            else:
                lc = cfg.lidar
                assert lc is not None
                node_poses = self.history.at(scan.times)
                mid = len(scan.times) // 2
                ref = node_poses[mid].copy()
                ranges, bearings, valid = deskew_scan(scan.ranges, scan.angles, node_poses,
                                                      np.array([lc.mount_x, lc.mount_y, lc.mount_yaw]), ref)
                self.slam.submit(float(scan.times[mid]), ref, ranges, bearings, valid)
        if self.slam is None:
            return
        for result in self.slam.poll():
            accepted = result.matched and self.fusion.observe(result.odom, result.pose)
            if self.telemetry is not None:
                self.telemetry.log("/mwor/slam_pose", {
                    "t_scan": result.t, "t_scan_wall": self.clock.wall() - (self.clock.now() - result.t),
                    "pose": result.pose, "odometry": result.odom, "matched": result.matched,
                    "accepted": accepted, "update_ms": result.update_ms, "n_eff": result.n_eff,
                    "index": result.index, "correction": self.fusion.correction,
                }, t=self.clock.wall())
                if self.config.output.foxglove_topics:
                    self._publish_slam_pose(result.t, result.pose)
        m = self.slam.last_map
        if m is not None and m[0] != self._last_map_t:
            self._last_map_t = m[0]
            if self.telemetry is not None:
                self.telemetry.log("/mwor/map", {"t": m[0], "format": "png", "origin": m[2], "resolution": m[3],
                                                 "image": base64.b64encode(m[1]).decode("ascii")},
                                   t=self.clock.wall())
                if self.config.output.foxglove_topics and self.slam.last_map_cells is not None:
                    self._publish_grid(*self.slam.last_map_cells, m[2], m[3])

    def mapping_fields(self) -> dict[str, Any]:
        """The health file's LiDAR and SLAM fields (empty without a LiDAR)."""
        if not self.mapping:
            return {}
        lidar = self.lidar
        out: dict[str, Any] = {"lidar": None if lidar is None else lidar.state,
                               "lidar_losses": None if lidar is None else lidar.losses}
        if self.slam is not None:
            out["slam"] = {**self.slam.stats(), "accepted": self.fusion.accepted, "refused": self.fusion.refused,
                           "last_offset_m": round(self.fusion.last_offset_m, 4), "short_scans": self.scans_short}
        return out

    def _stop_mapping(self) -> None:
        """Close the LiDAR; ask the worker for the final map (into ``slam.map_dir``) and stop it."""
        if self.lidar is not None:
            self.lidar.close()
        if self.slam is not None:
            cfg = self.config.slam
            done = self.slam.finish(cfg.map_dir, cfg.finish_timeout_s)
            if done is not None:
                self.map_written = done.get("map")
                if done.get("error"):
                    self.log.error("the final map could not be written", extra={"error": done["error"]})
                else:
                    self.log.info("map written", extra=done)

    def on_deactivate(self) -> None:
        """Stop the wheels (three tries; a link already gone leaves them to the heartbeat rule)."""
        for _ in range(3):
            try:
                self.client.stop()
                break
            except OpenCRError as exc:
                self.last_error = f"{type(exc).__name__}: {exc}"

    def on_finalize(self) -> None:
        """Log the final figures (also to the health file) and close the port."""
        try:
            if self.mapping:
                self._stop_mapping()
            summary = self.summary()
            self.log.info("mwor stopped", extra=summary)
            if self.telemetry is not None:
                self.telemetry.log("/mwor/event", {"event": "stopped", **summary})
            self.health.update(**summary)
        finally:
            self.client.close()

    def health_fields(self) -> dict[str, Any]:
        """Phase, link, last error, the daemon's tracking error estimate (m) and its CPU use (%)."""
        t = None if self._t_start is None else self.clock.now() - self._t_start
        if self.identity is None:
            phase = "waiting for the OpenCR"
        elif t is None or t < 0.0:
            phase = "holding the start"
        elif t <= self.duration:
            phase = f"tracking {self.config.trajectory.kind} {t:.1f}/{self.duration:g} s"
        else:
            phase = f"done ({self.config.safety.when_done})"
        return {
            "phase": phase,
            "link": "up" if self.link_up else "lost",
            "last_error": self.last_error,
            "tracking_error_m": None if self.last_command is None else float(np.hypot(*self.last_command.error[:2])),
            "cpu_percent": self.cpu_percent(),
            **self.mapping_fields(),
        }

    def metrics_sample(self, sample: MetricsSample) -> None:
        """At a scrape: the OpenCR link (and the LiDAR's), the velocity commands written, the age of
        the last state read (s)."""
        sample.link("opencr", self.link_up, self.link_losses)
        sample.commands_sent(self.commands_sent, "body_velocity")
        read_at = self._last_read_at
        sample.sensor_age("opencr_state", None if read_at is None else self.clock.now() - read_at)
        lidar = self.lidar
        if lidar is not None:
            sample.link("lidar", lidar.state == "up", lidar.losses)

    def on_error(self, exc: Exception, phase: Phase) -> int:
        """3 for the OpenCR unavailable (a driver error out of a hook), 2 for outputs that cannot
        be written, 1 for anything else (logged with its traceback)."""
        self.last_error = f"{type(exc).__name__}: {exc}"
        if isinstance(exc, DriverError):
            self.log.error("OpenCR unavailable", extra={"error": self.last_error, "phase": phase})
            return 3
        if isinstance(exc, OSError) and phase == "configure":  # the scaffold opens the outputs first
            self.log.error("cannot write the daemon's outputs", extra={"error": self.last_error})
            return 2
        self.log.exception("control step failed; stopping the wheels", extra={"phase": phase})
        return 1

    # --- the control law ---------------------------------------------------------------------
    def _command(self, now: float, pose: np.ndarray) -> tuple[bool, TrackingCommand]:
        """The command for this tick; the reference it tracked is kept in ``self._reference``."""
        assert self._t_start is not None
        t = now - self._t_start
        dt = 0.0 if self._last_step is None else now - self._last_step
        self._last_step = now
        duration = self.duration
        if t < 0.0:
            self._reference = Reference(self.trajectory.at(0.0).pose, np.zeros(3))
            return True, self.controller.update(pose, self._reference, 0.0)
        if t <= duration:
            ref = self._reference = self.trajectory.at(t)
            command = self.controller.update(pose, ref, dt)
            self._errors_sq_sum += float(command.error[0] ** 2 + command.error[1] ** 2)
            self._errors_n += 1
            self._error_max = max(self._error_max, float(np.hypot(*command.error[:2])))
            return True, command
        self._reference = Reference(self.trajectory.at(duration).pose, np.zeros(3))
        hold = self.controller.update(pose, self._reference, dt)
        if self.config.safety.when_done == "hold":
            return True, hold
        zero = TrackingCommand(np.zeros(4), np.zeros(3), np.zeros(3), hold.error, hold.integral, 1.0)
        return self.config.safety.when_done != "exit", zero

    # --- link loss and recovery ------------------------------------------------------------
    def _read_failed(self, now: float, exc: Exception) -> None:
        """A transaction failed or the state read was unusable: stop the wheels, count it; the link
        is lost after ``safety.max_consecutive_failures`` of them, or at once when the driver says
        the link itself is gone (LinkLostError)."""
        self.failures += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.count_error("implausible_state" if isinstance(exc, ValueError) else "opencr_transaction")
        self.log.warning("OpenCR transaction failed", extra={"error": self.last_error, "consecutive": self.failures})
        self._best_effort_stop()
        gone = isinstance(exc, LinkLostError)
        if (gone or self.failures >= self.config.safety.max_consecutive_failures) and self.link_up:
            self.link_up = False
            self.link_losses += 1
            # The first reopen at the next step: a burst of corrupted packets on a live line costs one
            # control period, not reconnect_period_s; a board that stays away is retried at that period.
            self._last_reconnect = -math.inf
            self.log.error("OpenCR link lost; wheels commanded to stop, heartbeat withheld, reconnecting",
                           extra={"error": self.last_error, "port": self.config.opencr.port})
            if self.telemetry is not None:
                self.telemetry.log("/mwor/event", {"event": "link_lost", "error": self.last_error})
            self.set_safe(f"OpenCR link lost ({self.last_error})")

    def _try_reconnect(self, now: float) -> None:
        if now - self._last_reconnect < self.config.opencr.reconnect_period_s:
            return
        self._last_reconnect = now
        try:
            self.client.reopen(attempts=1)
            self.client.set_body_velocity(0.0, 0.0, 0.0)
            self.client.set_torque(True)
        except OpenCRError as exc:
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.log.info("OpenCR not back yet", extra={"error": self.last_error})
            return
        self.link_up = True
        self.failures = 0
        self.odometry.resync(self._outage_wheel_bound(now))
        self.controller.reset()
        self._last_step = None
        self.log.info("OpenCR link restored; tracking resumes", extra={"port": self.config.opencr.port})
        if self.telemetry is not None:
            self.telemetry.log("/mwor/event", {"event": "link_restored"})
        self.set_active()

    def _outage_wheel_bound(self, now: float) -> float:
        """Most a wheel can have turned (rad) since the last good reading: the board drives the
        last command until its 500 ms heartbeat rule stops it, so no more than 1.5 × the last
        commanded wheel speed for min(outage, 1 s), plus 0.05 rad of encoder noise."""
        outage = math.inf if self._last_read_at is None else max(0.0, now - self._last_read_at)
        speed = 0.0 if self.last_command is None else float(np.max(np.abs(self.last_command.wheel_speeds)))
        return 1.5 * speed * min(outage, 1.0) + 0.05

    def _best_effort_stop(self) -> None:
        with contextlib.suppress(OpenCRError):
            self.client.stop()

    # --- reporting ---------------------------------------------------------------------------
    def cpu_percent(self) -> float | None:
        """Process CPU time / wall time since activation (%); None in the first second."""
        wall = time.monotonic() - self._wall0
        return round(100.0 * (time.process_time() - self._cpu0) / wall, 2) if wall >= 1.0 else None

    def summary(self) -> dict[str, float | int | str | None]:
        """The run's figures: driver cycle percentiles (ms), counters, the daemon's own tracking
        error (m), CPU use (%) and the last error."""
        rms = math.sqrt(self._errors_sq_sum / self._errors_n) if self._errors_n else None
        io_ms = np.percentile(np.array(self._io_times), [50, 99]) * 1e3 if self._io_times else [None, None]
        return {
            "driver_cycle_p50_ms": None if io_ms[0] is None else round(float(io_ms[0]), 4),
            "driver_cycle_p99_ms": None if io_ms[1] is None else round(float(io_ms[1]), 4),
            "state_reads": self.state_reads,
            "commands_sent": self.commands_sent,
            "link_losses": self.link_losses,
            "estimated_rms_error_m": rms,
            "estimated_max_error_m": self._error_max if self._errors_n else None,
            "cpu_percent": self.cpu_percent(),
            "last_error": self.last_error,
            **({"map": self.map_written, **self.mapping_fields()} if self.mapping else {}),
        }

    def _log(self, now: float, state: OpenCRState, pose: np.ndarray, command: TrackingCommand,
             heartbeat: int | None) -> None:
        if self.telemetry is None:
            return
        wall = self.clock.wall()
        self.telemetry.log("/mwor/state", {
            "millis": state.millis,
            "wheel_position": [w.position for w in state.wheels],
            "wheel_velocity": [w.velocity for w in state.wheels],
            "wheel_current": [w.current for w in state.wheels],
            "imu_angular_velocity": state.imu.angular_velocity,
            "imu_linear_acceleration": state.imu.linear_acceleration,
            "imu_orientation_wxyz": state.imu.orientation_wxyz,
            "battery_voltage": state.battery.voltage,
            "pose": pose,
            "odometry_pose": self._odom_pose,
        }, t=wall)
        t_traj = now - self._t_start if self._t_start is not None else 0.0
        ref = self._reference
        self.telemetry.log("/mwor/cmd", {
            "t_trajectory": t_traj,
            "reference_pose": ref.pose,
            "reference_velocity": ref.velocity,
            "body_velocity": command.body_velocity,
            "wheel_speeds": command.wheel_speeds,
            "error": command.error,
            "saturation_scale": command.saturation_scale,
            "heartbeat": heartbeat,
        }, t=wall)
        if self.config.output.foxglove_topics:
            self._publish_pose(now, wall, pose)

    # --- Foxglove topics (docs/telemetry.md, "Foxglove topics") ---------------------------------
    def _publish_pose(self, now: float, wall: float, pose: np.ndarray) -> None:
        """``/mwor/pose`` and ``/tf`` (world → base_link, base_link → laser) at ``output.foxglove_pose_hz``."""
        assert self.telemetry is not None
        if self._foxglove_pose is None:
            lc = self.config.lidar
            static = [] if lc is None else [(foxglove.FRAME_BASE, foxglove.FRAME_LASER, (lc.mount_x, lc.mount_y, 0.0),
                                             foxglove.quaternion(yaw=lc.mount_yaw))]
            self._foxglove_pose = foxglove.PosePublisher(self.telemetry, "/mwor/pose",
                                                         self.config.output.foxglove_pose_hz, static=static)
        self._foxglove_pose.update(now, wall, float(pose[0]), float(pose[1]), yaw=float(pose[2]))

    def _publish_scan(self, scan: LidarScan) -> None:
        """``/mwor/scan``: the revolution as a LaserScan in the laser frame, stamped at its middle node."""
        assert self.telemetry is not None
        wall = self.clock.wall() - (self.clock.now() - float(scan.times[len(scan.times) // 2]))
        foxglove.publish(self.telemetry, "/mwor/scan", "foxglove.LaserScan",
                         foxglove.laser_scan(wall, foxglove.FRAME_LASER, scan.bearings, scan.ranges, scan.qualities),
                         wall)

    def _publish_slam_pose(self, t_scan: float, pose: np.ndarray) -> None:
        """``/mwor/pose_slam``: the SLAM filter's pose at its scan's time."""
        assert self.telemetry is not None
        wall = self.clock.wall() - (self.clock.now() - t_scan)
        foxglove.publish(self.telemetry, "/mwor/pose_slam", "foxglove.PoseInFrame",
                         foxglove.pose_in_frame(wall, foxglove.FRAME_WORLD, float(pose[0]), float(pose[1]),
                                                yaw=float(pose[2])), wall)

    def _publish_grid(self, cells: str, columns: int, origin: list[float], resolution: float) -> None:
        """``/mwor/grid``: the planning map as a Foxglove Grid (RGBA cells, unknown transparent; the worker
        built them)."""
        assert self.telemetry is not None
        wall = self.clock.wall()
        foxglove.publish(self.telemetry, "/mwor/grid", "foxglove.Grid",
                         foxglove.grid(wall, foxglove.FRAME_WORLD, cells, columns, origin, resolution), wall)


def run(config: MworConfig, clock: Clock | None = None) -> int:
    """Run the daemon until SIGINT/SIGTERM (or the mission's end with ``when_done = "exit"``); the
    exit codes of the module docstring."""
    return MworDaemon(config, clock=clock).run()


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon mwor --config FILE``."""
    return MworDaemon.main(config_path, log_format=log_format, log_level=log_level)
