"""Mapping for the ``mwor`` daemon: the LiDAR link, the SLAM worker process, the pose fusion, routes.

Pieces (each small, each configured by a frozen dataclass of the daemon's configuration):

* :class:`LidarLink` — the RPLIDAR through :class:`drivers.lidar.RplidarClient`. The blocking parts
  (open, STOP, GET_HEALTH, SCAN's descriptor) run on a supervisor thread; the control loop only calls
  :meth:`LidarLink.poll` (never blocks: the client's queue). A lost link (``LinkLostError``: the cable
  out, the port hung up) or a stream that stops (no revolution for ``stall_s``) closes the client and
  reopens it with an exponential backoff from ``reconnect_min_s`` to ``reconnect_max_s``; ``state`` is
  "connecting", "up" or "lost" (the health file's ``lidar``).
* :class:`OdometryHistory` — the odometry poses of the last seconds, interpolated at each LiDAR node's
  time, so the worker can undo the scan's motion distortion (de-skew).
* :class:`SlamWorker` — FastSLAM 2.0 (:mod:`onboard.navigation.slam`) in a separate process (spawned,
  niced, not real-time), fed through a bounded queue: a scan that finds the queue full is dropped and
  counted, so the 100 Hz loop never waits for the filter (an update takes 10–45 ms of CPU). The map
  frame is the odometry frame at the first scan. Each scan is de-skewed to the odometry pose at its
  middle node, the odometry increment since the previous scan is the filter's motion input, and the
  worker answers with the filter's pose for that scan time. At ``map_period_s`` it sends the map
  (the planning grid, map_server PNG); on exit it rebuilds the map along the best particle's path
  and writes ``map.pgm`` + ``map.yaml`` (and ``trajectory.tum``) into ``map_dir``.
* :class:`PoseFusion` — the complementary correction of odometry by SLAM. The fused pose is
  C ⊕ o (o the odometry pose, C an SE(2) correction, identity at start). A SLAM result for a scan at
  odometry pose o_s with SLAM pose m_s sets the target correction C* = m_s ⊖⁻¹ o_s (so C* ⊕ o_s = m_s).
  At each control step of dt seconds the fused pose p = C ⊕ o moves towards p* = C* ⊕ o by the
  fraction 1 − exp(−dt/τ) of the difference, each component clipped to ``max_rate_m_s``·dt and
  ``max_rate_rad_s``·dt, and C is recomputed from the new fused pose: the controller sees a pose that
  follows SLAM with time constant τ and never jumps by more than those rates. A result that differs
  from the current fused pose by more than ``max_offset_m`` / ``max_offset_rad`` is refused (counted);
  so is one whose scan the matcher did not accept.
* :class:`RouteTrajectory` — a polyline of waypoints driven segment by segment with a trapezoidal
  speed profile (stop at every waypoint; heading fixed: the base is omnidirectional), the route of a
  mapping drive.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from drivers.base import DriverError, LinkLostError
from drivers.lidar import LidarError, LidarScan, RplidarClient
from onboard.control.trajectories import Reference
from onboard.navigation.slam.fastslam import FastSlamConfig
from onboard.navigation.slam.geometry import compose, ominus, wrap
from onboard.runtime.config import bounded

__all__ = ["LidarConfig", "LidarLink", "OdometryHistory", "PoseFusion", "RouteTrajectory", "SlamConfig",
           "SlamResult", "SlamWorker", "deskew_scan", "fusion_step"]

log = logging.getLogger("jetbridge.mwor.mapping")

LidarState = Literal["connecting", "up", "lost"]


# ------------------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class LidarConfig:
    """The RPLIDAR's serial endpoint (a /dev/ttyUSB* device, a stable /dev/serial/by-id/… link, or a
    simulator's pty), its mount on the base (m, rad; 0° along the heading, device angles clockwise) and
    the reconnection's backoff (s)."""

    port: str = "/dev/ttyUSB0"
    baudrate: int = bounded(115200, gt=0, doc="serial baud rate")
    motor: Literal["auto", "dtr", "pwm", "none"] = "auto"
    mount_x: float = bounded(0.0, ge=-1.0, le=1.0, doc="LiDAR position ahead of the base's centre (m)")
    mount_y: float = bounded(0.0, ge=-1.0, le=1.0, doc="LiDAR position left of the base's centre (m)")
    mount_yaw: float = bounded(0.0, ge=-math.pi, le=math.pi, doc="LiDAR's 0° against the heading (rad, ccw)")
    reconnect_min_s: float = bounded(0.5, gt=0.0, le=10.0, doc="first reopen after a loss (s)")
    reconnect_max_s: float = bounded(5.0, gt=0.0, le=60.0, doc="longest wait between reopen tries (s)")
    stall_s: float = bounded(2.0, gt=0.0, le=30.0, doc="no revolution for this long counts as a lost link (s)")


@dataclass(frozen=True)
class CorrectionConfig:
    """The fusion of the SLAM pose with odometry (:class:`PoseFusion`)."""

    time_constant_s: float = bounded(1.0, gt=0.0, le=60.0, doc="τ of the complementary correction (s)")
    max_rate_m_s: float = bounded(0.03, gt=0.0, le=1.0, doc="fastest the correction moves the pose (m/s)")
    max_rate_rad_s: float = bounded(0.03, gt=0.0, le=1.0, doc="fastest the correction turns the pose (rad/s)")
    max_offset_m: float = bounded(0.5, gt=0.0, doc="a SLAM pose farther than this from the fused pose is refused (m)")
    max_offset_rad: float = bounded(0.3, gt=0.0, doc="... or turned more than this (rad)")


@dataclass(frozen=True)
class SlamConfig:
    """SLAM in the daemon (used when the ``[lidar]`` table is present and ``enabled``)."""

    enabled: bool = True
    fuse: bool = True  # track on the fused pose (False: SLAM maps but the controller keeps odometry alone)
    filter: FastSlamConfig = field(default_factory=lambda: FastSlamConfig(particles=30, online_map=True))
    correction: CorrectionConfig = field(default_factory=CorrectionConfig)
    queue_size: int = bounded(2, ge=1, le=16, doc="scans waiting for the worker; a scan finding it full is dropped")
    map_dir: Path | None = None  # map.pgm, map.yaml and trajectory.tum are written here on exit
    map_period_s: float = bounded(5.0, ge=0.5, doc="period of the map on /mwor/map (s)")
    min_valid: int = bounded(30, ge=3, doc="scans with fewer returns are not used")
    history_s: float = bounded(3.0, gt=0.5, le=30.0, doc="odometry kept for de-skewing scans (s)")
    worker_nice: int = bounded(5, ge=0, le=19, doc="niceness of the worker process")
    finish_timeout_s: float = bounded(30.0, gt=0.0, doc="longest wait for the final map on exit (s)")


# ------------------------------------------------------------------------------------------- route


class RouteTrajectory:
    """Waypoints (m) driven in order at ``speed`` (m/s) with acceleration ``accel`` (m/s²), stopping at
    each; heading fixed at ``heading`` (rad). Starts at the first waypoint at t = 0."""

    def __init__(self, waypoints: Sequence[Sequence[float]], speed: float = 0.3, accel: float = 0.3,
                 heading: float = 0.0) -> None:
        pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 2:
            raise ValueError("a route needs at least two waypoints")
        if not (speed > 0.0 and accel > 0.0):
            raise ValueError(f"route speed and acceleration must be > 0, got {speed!r}, {accel!r}")
        keep = np.concatenate(([True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9))
        self.points = pts[keep]
        if len(self.points) < 2:
            raise ValueError("a route needs two distinct waypoints")
        self.speed, self.accel, self.heading = float(speed), float(accel), float(heading)
        lengths = np.hypot(*np.diff(self.points, axis=0).T)
        self._lengths = lengths
        self._durations = np.array([self._segment_time(d) for d in lengths])
        self._t0 = np.concatenate(([0.0], np.cumsum(self._durations)))
        self.duration = float(self._t0[-1])
        self.length = float(lengths.sum())

    def _segment_time(self, d: float) -> float:
        v, a = self.speed, self.accel
        if d >= v * v / a:  # reaches cruise speed
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)

    def _profile(self, d: float, t: float) -> tuple[float, float]:
        """(distance m, speed m/s) at time t into a segment of length d."""
        v, a = self.speed, self.accel
        if d >= v * v / a:
            ta, total = v / a, d / v + v / a
            vp = v
        else:
            ta = math.sqrt(d / a)
            total, vp = 2.0 * ta, a * ta
        t = min(max(t, 0.0), total)
        if t < ta:
            return 0.5 * a * t * t, a * t
        if t > total - ta:
            r = total - t
            return d - 0.5 * a * r * r, a * r
        return 0.5 * a * ta * ta + vp * (t - ta), vp

    def at(self, t: float) -> Reference:
        """The reference pose (x, y, heading) and velocity at ``t`` s (held at the end)."""
        t = min(max(float(t), 0.0), self.duration)
        k = int(min(np.searchsorted(self._t0, t, side="right") - 1, len(self._lengths) - 1))
        d, v = self._profile(float(self._lengths[k]), t - float(self._t0[k]))
        a, b = self.points[k], self.points[k + 1]
        u = (b - a) / self._lengths[k]
        pos = a + d * u
        return Reference(np.array([pos[0], pos[1], self.heading]), np.array([v * u[0], v * u[1], 0.0]))


# ------------------------------------------------------------------------------------------- fusion


def fusion_step(fused: np.ndarray, target: np.ndarray, dt: float, cfg: CorrectionConfig) -> np.ndarray:
    """The fused pose moved towards ``target`` over ``dt`` s: the fraction 1 − exp(−dt/τ) of the
    difference, each component clipped to the configured rates."""
    e = np.asarray(target, float) - np.asarray(fused, float)
    e[2] = float(wrap(e[2]))
    gain = 1.0 - math.exp(-max(dt, 0.0) / cfg.time_constant_s)
    step = e * gain
    lim_xy, lim_th = cfg.max_rate_m_s * dt, cfg.max_rate_rad_s * dt
    step[:2] = np.clip(step[:2], -lim_xy, lim_xy)
    step[2] = min(max(step[2], -lim_th), lim_th)
    out = np.asarray(fused, float) + step
    out[2] = float(wrap(out[2]))
    return out


class PoseFusion:
    """Odometry corrected by SLAM (see the module's docstring); identity until a SLAM result comes."""

    def __init__(self, cfg: CorrectionConfig | None = None) -> None:
        self.cfg = cfg or CorrectionConfig()
        self.correction = np.zeros(3)  # C: fused = C ⊕ odometry
        self.target: np.ndarray | None = None  # C*
        self.accepted = 0
        self.refused = 0
        self.last_offset_m = 0.0  # |m_s − fused pose at the scan| of the last result (m)

    def fused(self, odom: np.ndarray) -> np.ndarray:
        return compose(self.correction, np.asarray(odom, float))

    def observe(self, odom_at_scan: np.ndarray, slam_pose: np.ndarray) -> bool:
        """A SLAM pose for the scan taken at odometry pose ``odom_at_scan``; False when refused."""
        o, m = np.asarray(odom_at_scan, float), np.asarray(slam_pose, float)
        current = self.fused(o)
        off = m - current
        self.last_offset_m = float(math.hypot(off[0], off[1]))
        if self.last_offset_m > self.cfg.max_offset_m or abs(float(wrap(off[2]))) > self.cfg.max_offset_rad:
            self.refused += 1
            return False
        # C* ⊕ o = m  ⇒  C* = m ⊕ o⁻¹
        self.target = compose(m, ominus(o, np.zeros(3)))
        self.accepted += 1
        return True

    def step(self, odom: np.ndarray, dt: float) -> np.ndarray:
        """Advance the correction by one control step of ``dt`` s; the fused pose for ``odom``."""
        o = np.asarray(odom, float)
        current = self.fused(o)
        if self.target is None or dt <= 0.0:
            return current
        new = fusion_step(current, compose(self.target, o), dt, self.cfg)
        self.correction = compose(new, ominus(o, np.zeros(3)))
        return new


# ------------------------------------------------------------------------------------------- odometry history


class OdometryHistory:
    """(time s, odometry pose) of the last ``span_s`` seconds, interpolated at given times."""

    def __init__(self, span_s: float = 3.0, rate_hz: float = 100.0) -> None:
        n = max(16, int(span_s * rate_hz * 1.5))
        self._t: deque[float] = deque(maxlen=n)
        self._p: deque[tuple[float, float, float]] = deque(maxlen=n)
        self._unwrapped = 0.0

    def add(self, t: float, pose: np.ndarray) -> None:
        th = float(pose[2])
        if self._p:  # keep θ continuous so that interpolation never crosses ±π the long way
            th = self._p[-1][2] + float(wrap(th - self._p[-1][2]))
        self._t.append(float(t))
        self._p.append((float(pose[0]), float(pose[1]), th))

    def __len__(self) -> int:
        return len(self._t)

    def at(self, times: np.ndarray) -> np.ndarray:
        """Poses (n, 3) at ``times`` (held at the ends); ValueError when empty."""
        if not self._t:
            raise ValueError("no odometry recorded yet")
        t = np.fromiter(self._t, float, len(self._t))
        p = np.array(self._p)
        times = np.asarray(times, float)
        return np.column_stack([np.interp(times, t, p[:, k]) for k in range(3)])


# ------------------------------------------------------------------------------------------- de-skew


def deskew_scan(ranges: np.ndarray, angles_cw: np.ndarray, node_poses: np.ndarray, mount: np.ndarray,
                ref_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each node's end point (range m, device angle rad clockwise, NaN = no return) taken at the robot's
    pose ``node_poses[i]`` with the LiDAR at ``mount`` on the robot, re-expressed from ``ref_pose``:
    (ranges, bearings counter-clockwise, valid), sorted by bearing. Nodes without a return keep their
    bearing from the mount (range 0, not valid)."""
    r = np.asarray(ranges, float)
    bearing = -np.asarray(angles_cw, float)
    valid = np.isfinite(r) & (r > 0.0)
    rr = np.where(valid, r, 1.0)
    sensor = compose(compose(node_poses, np.broadcast_to(mount, node_poses.shape)),
                     np.column_stack((rr * np.cos(bearing), rr * np.sin(bearing), np.zeros(len(r)))))
    local = ominus(np.asarray(ref_pose, float), sensor)
    out_r = np.hypot(local[:, 0], local[:, 1])
    out_b = np.arctan2(local[:, 1], local[:, 0])
    mount_b = float(wrap(mount[2])) + bearing  # no return: the beam's direction from the robot
    out_b = np.where(valid, out_b, np.asarray(wrap(mount_b)))
    out_r = np.where(valid, out_r, 0.0)
    order = np.argsort(out_b, kind="stable")
    return out_r[order], out_b[order], valid[order]


# ------------------------------------------------------------------------------------------- the LiDAR link


class LidarLink:
    """The RPLIDAR, opened and reopened on a supervisor thread; :meth:`poll` never blocks."""

    def __init__(self, cfg: LidarConfig, clock: Callable[[], float] = time.monotonic,
                 client_factory: Callable[[LidarConfig], RplidarClient] | None = None) -> None:
        self.cfg = cfg
        self._clock = clock
        self._factory = client_factory or (lambda c: RplidarClient(c.port, baudrate=c.baudrate, motor=c.motor,
                                                                   clock=clock))
        self._client: RplidarClient | None = None  # set (scanning) by the supervisor, cleared by poll on a loss
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.state: LidarState = "connecting"
        self.losses = 0
        self.reconnects = 0
        self.scans = 0
        self.last_error: str | None = None
        self._last_scan_at = math.inf
        self._old_clients: list[RplidarClient] = []

    def start(self) -> LidarLink:
        if self._thread is None:
            self._thread = threading.Thread(target=self._supervise, name="lidar-link", daemon=True)
            self._thread.start()
        return self

    def _supervise(self) -> None:
        backoff = self.cfg.reconnect_min_s
        first = True
        while not self._stop.is_set():
            with self._lock:
                needed = self._client is None
                old, self._old_clients = self._old_clients, []
            for c in old:  # close lost clients here: closing may wait on the reader
                with contextlib.suppress(Exception):
                    c.close()
            if not needed:
                self._wake.wait(0.2)
                self._wake.clear()
                continue
            if not first:
                if self._stop.wait(backoff):
                    break
                backoff = min(2.0 * backoff, self.cfg.reconnect_max_s)
            first = False
            client = self._factory(self.cfg)
            try:
                client.open()
                client.start_scan()
            except (DriverError, OSError) as exc:
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.info("LiDAR not available", extra={"port": self.cfg.port, "error": self.last_error,
                                                       "retry_in_s": backoff})
                with contextlib.suppress(Exception):
                    client.close()
                continue
            backoff = self.cfg.reconnect_min_s
            with self._lock:
                if self._stop.is_set():
                    self._old_clients.append(client)
                    break
                self._client = client
                self._last_scan_at = self._clock()
                if self.state == "lost":
                    self.reconnects += 1
                self.state = "up"
            log.info("LiDAR scanning", extra={"port": self.cfg.port})
        with self._lock:
            old, self._old_clients = self._old_clients, []
        for c in old:
            with contextlib.suppress(Exception):
                c.close()

    def _lost(self, why: str) -> None:
        with self._lock:
            if self._client is not None:
                self._old_clients.append(self._client)
            self._client = None
            self.state = "lost"
            self.losses += 1
            self.last_error = why
        self._wake.set()
        log.warning("LiDAR link lost; reconnecting", extra={"port": self.cfg.port, "error": why})

    def poll(self) -> LidarScan | None:
        """The newest revolution, if any (never blocks); a loss is handled here and the link reopened."""
        client = self._client
        if client is None:
            return None
        try:
            scan = client.latest_scan()
        except LinkLostError as exc:
            self._lost(f"{type(exc).__name__}: {exc}")
            return None
        except LidarError as exc:
            self._lost(f"{type(exc).__name__}: {exc}")
            return None
        now = self._clock()
        if scan is None:
            if now - self._last_scan_at > self.cfg.stall_s:
                self._lost(f"no revolution for {now - self._last_scan_at:.1f} s")
            return None
        self._last_scan_at = now
        self.scans += 1
        return scan

    def stats(self) -> dict[str, Any]:
        client = self._client
        st = client.stats() if client is not None else None
        return {"state": self.state, "scans": self.scans, "losses": self.losses, "reconnects": self.reconnects,
                "bad_nodes": None if st is None else st.bad_nodes,
                "skipped_bytes": None if st is None else st.skipped_bytes,
                "resyncs": None if st is None else st.resyncs, "last_error": self.last_error}

    def close(self) -> None:
        """Stop the supervisor and close the client; idempotent."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        with self._lock:
            clients = [*self._old_clients, *([self._client] if self._client is not None else [])]
            self._old_clients, self._client = [], None
        for c in clients:
            with contextlib.suppress(Exception):
                c.close()


# ------------------------------------------------------------------------------------------- the SLAM worker


@dataclass(frozen=True)
class SlamResult:
    """The filter's answer for one scan: the scan's reference time (s, daemon clock), the odometry pose
    it was de-skewed to, the SLAM pose (map frame), whether the match was accepted, the update's time
    (ms, worker's CPU), N_eff and the scans the worker dropped so far."""

    t: float
    odom: np.ndarray
    pose: np.ndarray
    matched: bool
    update_ms: float
    n_eff: float
    index: int


def _encode_png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    return bytes(buf) if ok else b""


def _worker_main(cfg: SlamConfig, inbox: Any, outbox: Any) -> None:  # pragma: no cover - in the child
    """The worker process: FastSLAM over the scans it receives until "finish" (or None)."""
    import signal

    from onboard.navigation.slam.fastslam import FastSlam
    from onboard.navigation.slam.mapio import map_image, write_map, write_tum
    from onboard.runtime.foxglove import map_image_cells

    # the daemon decides when the worker ends (a SIGTERM to the process group must not lose the map); a
    # worker whose daemon is gone ends by itself
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    with contextlib.suppress(OSError):
        os.nice(cfg.worker_nice)
    slam: FastSlam | None = None
    scans: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    stamps: list[float] = []
    prev: np.ndarray | None = None
    last_map = -math.inf
    index = 0
    while True:
        try:
            msg = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:
                return
            continue
        if msg is None:
            return
        kind = msg[0]
        if kind == "scan":
            _, t, ref, ranges, bearings, valid = msg
            c0 = time.thread_time()
            if slam is None:
                slam = FastSlam(cfg.filter, start=ref)
                info = slam.update(None, ranges, bearings, valid)
            else:
                assert prev is not None
                info = slam.update(ominus(prev, ref), ranges, bearings, valid)
            prev = ref
            ms = (time.thread_time() - c0) * 1e3
            scans.append((ranges.astype(np.float32), bearings.astype(np.float32), valid))
            stamps.append(t)
            outbox.put(("pose", SlamResult(t, ref, info.pose, bool(info.matched) or index == 0, ms,
                                           float(info.n_eff), index)))
            index += 1
            if slam.map is not None and t - last_map >= cfg.map_period_s:
                last_map = t
                img, origin = map_image(slam.map)
                outbox.put(("map", t, _encode_png(img), [float(origin[0]), float(origin[1])], slam.map.res,
                            map_image_cells(img)))
        elif kind == "finish":
            _, map_dir = msg
            out: dict[str, Any] = {"scans": index}
            try:
                if slam is not None and map_dir is not None:
                    d = Path(map_dir)
                    d.mkdir(parents=True, exist_ok=True)
                    grid = slam.final_map([(r.astype(float), b.astype(float), v) for r, b, v in scans])
                    pgm, yaml = write_map(grid, d)
                    write_tum(d / "trajectory.tum", np.array(stamps), slam.path())
                    out.update(map=str(pgm), yaml=str(yaml), resamplings=slam.resamplings)
            except Exception as exc:
                out["error"] = f"{type(exc).__name__}: {exc}"
            outbox.put(("done", out))
            return


class SlamWorker:
    """The SLAM worker process and its two queues (scans in, bounded; results out)."""

    def __init__(self, cfg: SlamConfig) -> None:
        self.cfg = cfg
        ctx = mp.get_context("spawn")  # no fork of a process with threads (telemetry, LiDAR reader)
        self._in = ctx.Queue(maxsize=cfg.queue_size)
        self._out = ctx.Queue()
        self._proc = ctx.Process(target=_worker_main, args=(cfg, self._in, self._out), name="mwor-slam",
                                 daemon=True)
        self.sent = 0
        self.dropped = 0
        self.results = 0
        self.update_ms: deque[float] = deque(maxlen=10_000)
        self.last_map: tuple[float, bytes, list[float], float] | None = None
        #: the same map as a Foxglove Grid's RGBA cells (base64) and columns (onboard.runtime.foxglove)
        self.last_map_cells: tuple[str, int] | None = None
        self.finished: dict[str, Any] | None = None
        self._started = False

    def start(self) -> SlamWorker:
        self._proc.start()
        self._started = True
        return self

    @property
    def alive(self) -> bool:
        return self._started and self._proc.is_alive()

    def submit(self, t: float, ref: np.ndarray, ranges: np.ndarray, bearings: np.ndarray, valid: np.ndarray) -> bool:
        """Queue one de-skewed scan; False (dropped, counted) when the queue is full or the worker gone."""
        if not self.alive:
            self.dropped += 1
            return False
        try:
            self._in.put_nowait(("scan", float(t), np.asarray(ref, float), ranges, bearings, valid))
        except queue.Full:
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def poll(self) -> list[SlamResult]:
        """The results that arrived (never blocks); maps are kept in ``last_map``."""
        out: list[SlamResult] = []
        while True:
            try:
                msg = self._out.get_nowait()
            except (queue.Empty, OSError, ValueError):
                return out
            if msg[0] == "pose":
                out.append(msg[1])
                self.results += 1
                self.update_ms.append(msg[1].update_ms)
            elif msg[0] == "map":
                self.last_map = (msg[1], msg[2], msg[3], msg[4])
                self.last_map_cells = msg[5]
            elif msg[0] == "done":
                self.finished = msg[1]

    def finish(self, map_dir: Path | None, timeout_s: float) -> dict[str, Any] | None:
        """Ask for the final map (written into ``map_dir``), wait up to ``timeout_s`` for it, stop the worker."""
        if not self._started:
            return None
        deadline = time.monotonic() + timeout_s
        if self._proc.is_alive():
            while time.monotonic() < deadline:
                try:
                    self._in.put(("finish", None if map_dir is None else str(map_dir)), timeout=0.5)
                    break
                except queue.Full:
                    continue
            while self.finished is None and time.monotonic() < deadline and self._proc.is_alive():
                try:
                    msg = self._out.get(timeout=0.2)
                except queue.Empty:
                    continue
                if msg[0] == "done":
                    self.finished = msg[1]
                elif msg[0] == "pose":
                    self.results += 1
        self.close()
        return self.finished

    def close(self) -> None:
        """Stop the worker (terminate it if it does not end); idempotent."""
        if not self._started:
            return
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        for q in (self._in, self._out):
            with contextlib.suppress(Exception):
                q.cancel_join_thread()
                q.close()
        self._started = False

    def stats(self) -> dict[str, Any]:
        ms = np.array(self.update_ms) if self.update_ms else None
        return {"scans_sent": self.sent, "scans_dropped": self.dropped, "results": self.results,
                "update_p50_ms": None if ms is None else round(float(np.percentile(ms, 50)), 2),
                "update_p99_ms": None if ms is None else round(float(np.percentile(ms, 99)), 2)}
