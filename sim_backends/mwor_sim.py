"""The MWOR simulator process: a pybullet Mecanum base behind a simulated OpenCR on a pty.

The physics runs in real time (absolute deadlines) on the main thread; the OpenCR's serial
side answers on the pty endpoint's thread; the firmware's 20 ms tick (heartbeat rule, wheel
goals, sensor refresh) runs on the physics thread under the endpoint's lock. Ground truth and
the device's own record of what it received and applied go to an MCAP file (``--record``),
which the HIL harness judges a run by.

Device faults (``fault_plan``, a ``faults.plans.FaultPlan``; see :class:`DeviceFaultSchedule` for
its time origin): ``lidar_unplug`` — the LiDAR's USB cable is out for the window (its pty closes,
the stable link goes; it comes back idle, motor off); ``lidar_garbage`` — bursts of random bytes in
the LiDAR's stream (``bytes`` every ``period_s``); ``device_silent`` — the board's serial side hangs
for the window: it reads and answers nothing (the firmware's tick keeps running, so its 500 ms heartbeat rule stops the
wheels); ``body_stuck`` — the base is pinned where it stands for the window (an immovable obstacle:
:meth:`MecanumWorld.hold_in_place`), while the wheels, odometry and firmware keep running. Each
window's start and end go to ``/sim/fault`` in the record.

Indoor world and LiDAR (``MworSimConfig.indoor_world``, ``jetbridge sim mwor --world NAME``): the
base starts at the world's start pose (``start_index``), the world's static bodies
(:func:`sim_backends.indoor_worlds.build_world`) join its pybullet client, and a simulated RPLIDAR A1
(:class:`sim_backends.lidar.SimulatedRplidar`, ``lidar``) serves its own pty, ticked on the physics
thread at every firmware tick (pybullet is only ever called from that thread). The record then also
carries ``/sim/world`` once (the world's name, start pose and its ground-truth occupancy grid: shape,
resolution, origin and the occupied cells as a packed bit string, base64) and ``/sim/lidar`` once a
second (the device's counters). Without ``indoor_world`` the world is the empty floor of before.

The scenario's start (the plan's t = 0, SIGUSR1 from the harness or ``--fault-epoch``) is recorded
once on ``/sim/scenario`` (``{"event": "start"}`` at that moment's wall time), whether or not the plan
has windows: the judge's fallback origin for the reference trajectory.
"""

from __future__ import annotations

import base64
import contextlib
import gc
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import serial

from faults.clock import DeviceFaultSchedule
from faults.plans import NO_FAULT, FaultPlan
from onboard.runtime.telemetry import TelemetryWriter
from sim_backends.mecanum_world import MecanumWorld, MecanumWorldConfig
from sim_backends.opencr.device import SimulatedOpenCR
from sim_backends.opencr.protocol2 import build_packet
from sim_backends.plant import Pose2D
from sim_backends.transport.pty import PtySerialEndpoint

if TYPE_CHECKING:
    from core.clock import SimClock
    from sim_backends.indoor_worlds import BuiltWorld
    from sim_backends.lidar import SimLidarConfig, SimulatedRplidar

log = logging.getLogger("jetbridge.sim.mwor")

INST_PING = 0x01


@dataclass(frozen=True)
class MworSimConfig:
    """Physics world, firmware tick (s), physics chunk per pacing step (s), record rate (Hz), and
    Python's thread switch interval while the real-time simulator runs (s): the pty thread that
    answers the host (and time-stamps what arrives) must not wait the default 5 ms for the GIL
    while the physics thread computes."""

    world: MecanumWorldConfig = field(default_factory=MecanumWorldConfig)
    firmware_tick_s: float = 0.02
    chunk_s: float = 0.004
    record_rate_hz: float = 100.0
    gil_switch_interval_s: float = 2e-4
    #: an indoor world of :mod:`sim_backends.indoor_worlds` (office, corridor, room), or None: the empty floor
    indoor_world: str | None = None
    #: which of the world's start poses the base starts at
    start_index: int = 0
    #: the simulated RPLIDAR (used with an indoor world; None: no LiDAR): :func:`default_lidar_config`
    lidar: SimLidarConfig | None = None
    #: counters of the LiDAR to the record every this many seconds
    lidar_record_period_s: float = 1.0

    def __post_init__(self) -> None:
        if self.indoor_world is not None:
            from sim_backends.indoor_worlds import get_world

            starts = get_world(self.indoor_world).start_poses  # ValueError/KeyError: unknown world
            if not 0 <= self.start_index < len(starts):
                raise ValueError(f"world {self.indoor_world} has {len(starts)} start poses; "
                                 f"start_index {self.start_index} is out of range")
        elif self.lidar is not None:
            raise ValueError("a simulated LiDAR needs an indoor world to measure (indoor_world)")


def default_lidar_config() -> SimLidarConfig:
    """The simulated A1 of the indoor worlds: 5.5 Hz (the A1's default) at 2000 samples/s (364 samples a
    revolution), at the scan height of the worlds' ground truth (``DEFAULT_SCAN_HEIGHT``), the documented
    noise. (At 10 Hz a revolution has 200 samples, 1.8° apart; the SLAM then under-estimates motion along
    a long corridor by about 1 %: measured in the office's corridor, 16 m, perfect odometry.)"""
    from sim_backends.indoor_worlds import DEFAULT_SCAN_HEIGHT
    from sim_backends.lidar import SimLidarConfig
    from sim_backends.lidar.device import RplidarDeviceConfig

    return SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=5.5), mount_z=DEFAULT_SCAN_HEIGHT)


def grid_record(built: BuiltWorld) -> dict[str, object]:
    """The ground-truth grid of ``built`` as a JSON-able record (occupied cells, the surface, and the surface
    seen from the world's route (:func:`~sim_backends.indoor_worlds.visible_surface`), each packed row-major,
    row 0 at the lowest y, base64), for the simulator's ``/sim/world``; :func:`grid_from_record` reads it back."""
    from sim_backends.indoor_worlds import visible_surface

    g = built.grid
    return {"world": built.world.name, "shape": list(g.shape), "resolution": g.resolution,
            "origin": list(g.origin), "scan_height": built.scan_height,
            "occupied": base64.b64encode(np.packbits(g.occupied.reshape(-1))).decode("ascii"),
            "surface": base64.b64encode(np.packbits(g.surface.reshape(-1))).decode("ascii"),
            "visible": base64.b64encode(np.packbits(visible_surface(built).reshape(-1))).decode("ascii")}


def grid_from_record(rec: dict[str, object], key: str = "occupied") -> np.ndarray:
    """The boolean grid (rows, cols) ``key`` ("occupied", "surface" or "visible") of a :func:`grid_record`."""
    rows, cols = (int(v) for v in rec["shape"])  # type: ignore[union-attr]
    bits = np.unpackbits(np.frombuffer(base64.b64decode(str(rec[key])), dtype=np.uint8))
    if bits.size < rows * cols:
        raise ValueError(f"/sim/world {key}: {bits.size} bits for a {rows}×{cols} grid")
    return bits[:rows * cols].astype(bool).reshape(rows, cols)


class _MworRig:
    """World + firmware + pty endpoint, shared by the real-time and the lock-step simulators.

    ``link``: a stable path (like udev's /dev/serial/by-id/…) kept pointing at the current pty, so
    an unplugged and replugged board comes back under the same name, as on the robot.
    """

    def __init__(self, config: MworSimConfig | None, link: Path | None,
                 clock: Callable[[], float] = time.monotonic, lidar_link: Path | None = None) -> None:
        self.config = cfg = config or MworSimConfig()
        self.built: BuiltWorld | None = None
        self.lidar: SimulatedRplidar | None = None
        self.lidar_busy_s = 0.0  # s spent in the LiDAR's ticks (ray casts included)
        world_cfg = cfg.world
        if cfg.indoor_world is not None:
            from sim_backends.indoor_worlds import get_world

            x, y, yaw = get_world(cfg.indoor_world).start_poses[cfg.start_index]
            world_cfg = replace(world_cfg, start_pose=Pose2D(x, y, yaw))
        self.world = MecanumWorld(world_cfg)
        if cfg.indoor_world is not None:
            from sim_backends.indoor_worlds import build_world

            self.built = build_world(cfg.indoor_world, self.world.client_id)
            if cfg.lidar is not None:
                from sim_backends.lidar import SimulatedRplidar

                self.lidar = SimulatedRplidar(self._lidar_pose, self.world.client_id, cfg.lidar,
                                              reflectivity=self.built.reflectivity, clock=clock, link=lidar_link)
        self.device = SimulatedOpenCR(self.world, self.config.world.geometry)
        self._lock = threading.RLock()
        self._clock = clock
        self.link = link
        self.endpoint = self._new_endpoint()

    def _lidar_pose(self) -> tuple[float, float, float]:
        pose = self.world.pose()
        return pose.x, pose.y, pose.theta

    @property
    def lidar_path(self) -> str | None:
        """What a host opens for the LiDAR (its stable link when there is one), None without a LiDAR."""
        return None if self.lidar is None else self.lidar.serial_path

    def _new_endpoint(self) -> PtySerialEndpoint:
        endpoint = PtySerialEndpoint(self.device.handle_bytes, lock=self._lock, clock=self._clock,
                                     name="opencr-pty")
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.tmp{os.getpid()}")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(endpoint.path)
            os.replace(tmp, self.link)
        return endpoint

    @property
    def serial_path(self) -> str:
        """What a host opens: the stable link when there is one, else the pty itself."""
        return str(self.link) if self.link is not None else self.endpoint.path

    def unplug(self) -> None:
        """The USB cable comes out: the pty closes (the host's reads fail) and the link goes."""
        self.endpoint.stop()
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    def replug(self) -> None:
        """The cable goes back in: a new pty, the link pointing at it; the board kept its state."""
        self.endpoint.stop()
        self.endpoint = self._new_endpoint()
        self.endpoint.start()

    def _start_rig(self, now: float) -> None:
        self.endpoint.start()
        if self.lidar is not None:
            self.lidar.start(thread=False)
        with self._lock:
            self.device.tick(now)

    def _tick_lidar(self, now: float) -> None:
        if self.lidar is not None:
            c0 = time.perf_counter()
            self.lidar.tick(now)
            self.lidar_busy_s += time.perf_counter() - c0

    def _close_rig(self) -> None:
        if self.lidar is not None:
            self.lidar.close()
        self.endpoint.stop()
        if self.link is not None and self.link.is_symlink():
            self.link.unlink(missing_ok=True)
        self.world.close()


class MworSimulator(_MworRig):
    """``run()`` paces the physics in real time until ``stop()``; the firmware ticks on this thread."""

    def __init__(self, config: MworSimConfig | None = None, record: Path | None = None,
                 link: Path | None = None, fault_plan: FaultPlan = NO_FAULT, lidar_link: Path | None = None) -> None:
        super().__init__(config, link, lidar_link=lidar_link)
        self.recorder = TelemetryWriter(record) if record is not None else None
        self.faults = DeviceFaultSchedule(fault_plan, {"device_silent", "body_stuck", "lidar_unplug", "lidar_garbage"})
        self._garbage_rng = np.random.default_rng(fault_plan.seed)
        self._next_garbage = 0.0
        self._stop = threading.Event()
        self._start_recorded = False
        self.busy_s = 0.0
        self.wall_s = 0.0
        self._next_lidar_record = 0.0

    def start(self) -> None:
        self._start_rig(time.monotonic())
        if self.recorder is not None and self.built is not None:
            pose = self.world.pose()
            self.recorder.log("/sim/world", {**grid_record(self.built), "start_pose": [pose.x, pose.y, pose.theta],
                                             "lidar": self.lidar is not None})

    def check_answers(self, timeout: float = 2.0) -> None:
        """PING the device through its own pty, as a host would; raises when it does not answer."""
        ping = build_packet(200, INST_PING, b"")
        with serial.Serial(self.serial_path, 1_000_000, timeout=timeout) as port:
            port.reset_input_buffer()
            port.write(ping)
            reply = port.read(14)
        if len(reply) < 14 or reply[7] != 0x55:
            raise RuntimeError(f"the simulated OpenCR did not answer PING on {self.serial_path}: {reply!r}")

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Step physics in real time; firmware ticks every ``firmware_tick_s``."""
        cfg = self.config
        t0 = time.monotonic()
        next_deadline = t0
        next_tick = t0
        next_record = t0
        record_period = 1.0 / cfg.record_rate_hz
        previous_interval = sys.getswitchinterval()
        sys.setswitchinterval(cfg.gil_switch_interval_s)
        gc.collect()
        gc.freeze()  # start-up's objects out of the collector's way: no full-heap pause holds the GIL
        try:
            self._run_loop(cfg, t0, duration, next_deadline, next_tick, next_record, record_period)
        finally:
            sys.setswitchinterval(previous_interval)
        self.wall_s = time.monotonic() - t0

    def _run_loop(self, cfg: MworSimConfig, t0: float, duration: float | None, next_deadline: float,
                  next_tick: float, next_record: float, record_period: float) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            if now < next_deadline:
                self._stop.wait(next_deadline - now)
                continue
            busy0 = time.perf_counter()
            self.world.step(cfg.chunk_s)
            next_deadline += cfg.chunk_s
            if next_deadline < now - 0.1:  # fell far behind (machine overloaded): do not burst
                next_deadline = now
            if now >= next_tick:
                with self._lock:
                    self._apply_faults(now)
                    self.device.tick(now)
                    self._drain_device_record()
                self._tick_lidar(now)
                next_tick += cfg.firmware_tick_s
            if self.recorder is not None and now >= next_record:
                self._record_ground_truth()
                next_record += record_period
                if self.lidar is not None and now >= self._next_lidar_record:
                    self._next_lidar_record = now + cfg.lidar_record_period_s
                    self.recorder.log("/sim/lidar", self.lidar_figures())
            self.busy_s += time.perf_counter() - busy0

    def _apply_faults(self, now: float) -> None:
        """Device faults at a firmware tick: the serial side hangs while a device_silent window is on,
        the base is held in place while a body_stuck window is on, the LiDAR's cable is out while a
        lidar_unplug window is on, and a lidar_garbage window sends ``bytes`` random bytes on the LiDAR's
        line every ``period_s``. Records the scenario's start once."""
        offset = time.time() - time.monotonic()
        if not self._start_recorded and self.faults.t0 is not None:
            self._start_recorded = True
            if self.recorder is not None:
                self.recorder.log("/sim/scenario", {"event": "start"}, t=self.faults.t0 + offset)
        edges = self.faults.edges(now)
        if self.lidar is not None:
            for window in self.faults.active(now, "lidar_garbage"):
                if now >= self._next_garbage:
                    self._next_garbage = now + float(window.params.get("period_s", 0.5))
                    n = max(1, int(window.params.get("bytes", 64)))
                    with contextlib.suppress(OSError, ValueError):  # the pty may be gone
                        self.lidar.send_garbage(self._garbage_rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if not edges:
            return
        if self.lidar is not None:
            for window, starting in edges:
                if window.kind == "lidar_unplug":
                    (self.lidar.unplug if starting else self.lidar.replug)()
        self.device.responsive = not self.faults.active(now, "device_silent")
        self.world.hold_in_place(bool(self.faults.active(now, "body_stuck")))
        for window, starting in edges:
            log.info("device fault %s %s", window.kind, "starts" if starting else "ends")
            if self.recorder is not None:
                self.recorder.log("/sim/fault", {"kind": window.kind, "edge": "start" if starting else "end",
                                                 "plan_t": self.faults.plan_time(now),
                                                 "params": dict(window.params)}, t=now + offset)

    def _record_ground_truth(self) -> None:
        assert self.recorder is not None
        pose = self.world.pose()
        vx, vy, wz = self.world.body_velocity()
        self.recorder.log("/sim/ground_truth", {
            "sim_time": self.world.time, "x": pose.x, "y": pose.y, "theta": pose.theta,
            "body_velocity": [vx, vy, wz],
        })

    def _drain_device_record(self) -> None:
        """Move the device's record of READs and WRITEs received and goals applied into the MCAP."""
        dev = self.device
        offset = time.time() - time.monotonic()
        while dev.command_log:
            rec = dev.command_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/command", {"values": dict(rec.values)}, t=rec.time + offset)
        while dev.read_log:
            read = dev.read_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/read", {"address": read.address, "length": read.length},
                                  t=read.time + offset)
        while dev.goal_log:
            goal = dev.goal_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/goal", {"wheel_goals": list(goal.wheel_goals),
                                                       "reason": goal.reason}, t=goal.time + offset)

    def lidar_figures(self) -> dict[str, float | int]:
        """The simulated LiDAR's counters (empty without one)."""
        if self.lidar is None:
            return {}
        dev = self.lidar.device
        names = ("nodes_sent", "nodes_skipped", "revolutions", "requests_ok", "garbage_bytes", "checksum_errors",
                 "ignored_requests", "resets", "motor_on", "scanning")
        out: dict[str, float | int] = {}
        for name in names:
            value = getattr(dev, name)
            out[name] = int(value) if isinstance(value, bool) else value
        out["busy_s"] = round(self.lidar_busy_s, 4)
        return out

    def figures(self) -> dict[str, float | int]:
        """Real-time factor achieved, the headroom (sim s per compute s) and device counters."""
        sim_time = self.world.time
        dev = self.device
        lidar = {f"lidar_{k}": v for k, v in self.lidar_figures().items()}
        return {**lidar,
            "sim_time_s": round(sim_time, 3),
            "real_time_factor": round(sim_time / self.wall_s, 4) if self.wall_s else 0.0,
            "compute_real_time_factor": round(sim_time / self.busy_s, 2) if self.busy_s else 0.0,
            "packets_ok": dev.packets_ok, "crc_errors": dev.crc_errors,
            "garbage_bytes": dev.garbage_bytes, "access_errors": dev.access_errors,
            "ignored_bytes": dev.ignored_bytes, "range_errors": dev.range_errors,
            "length_errors": dev.length_errors, "instruction_errors": dev.instruction_errors,
        }

    def close(self) -> None:
        if self.recorder is not None:
            if self.lidar is not None:
                self.recorder.log("/sim/lidar", self.lidar_figures())  # the counters at the end
            self.recorder.log("/sim/summary", self.figures())
            self.recorder.close()
        self._close_rig()


class LockstepMworSimulator(_MworRig):
    """The same world, firmware and pty, stepped by a simulated clock instead of real time.

    Register it on a ``SimClock`` (``core.clock``): every advance of the clock steps
    the physics by exactly that interval and runs the firmware ticks that fall inside it, so an
    in-process test of a daemon is deterministic in simulated time while the bytes still cross a
    real pty through the unmodified driver.
    """

    def __init__(self, clock: SimClock, config: MworSimConfig | None = None, link: Path | None = None,
                 lidar_link: Path | None = None) -> None:
        super().__init__(config, link, clock=clock.now, lidar_link=lidar_link)
        self.clock = clock
        self._next_tick = clock.now()
        self.trace: list[tuple[float, float, float, float]] = []  # (t, x, y, θ) at every firmware tick
        clock.add_listener(self._advance)

    def start(self) -> LockstepMworSimulator:
        self._start_rig(self.clock.now())
        self._next_tick = self.clock.now() + self.config.firmware_tick_s
        return self

    def _advance(self, t_old: float, t_new: float) -> None:
        t = t_old
        while self._next_tick <= t_new:
            self.world.step(self._next_tick - t)
            t = self._next_tick
            with self._lock:
                self.device.tick(t)
            self._tick_lidar(t)
            pose = self.world.pose()
            self.trace.append((t, pose.x, pose.y, pose.theta))
            self._next_tick += self.config.firmware_tick_s
        if t_new > t:
            self.world.step(t_new - t)

    def close(self) -> None:
        self.clock.remove_listener(self._advance)
        self._close_rig()
