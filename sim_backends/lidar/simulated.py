"""A simulated RPLIDAR A1 on its own pty, measuring a pybullet world from a moving pose.

:class:`SimulatedRplidar` joins the device state machine (:mod:`sim_backends.lidar.device`), a batch ray
caster (:mod:`sim_backends.lidar.raycast`) and the measurement model (:mod:`sim_backends.lidar.noise`)
behind a :class:`~sim_backends.transport.pty.PtySerialEndpoint`, so an unmodified host opens
:attr:`SimulatedRplidar.serial_path` as it would ``/dev/ttyUSB0``.

Geometry: the pose provider gives the robot's planar pose (x, y, yaw; m, rad, yaw counter-clockwise);
the LiDAR sits at (``mount_x``, ``mount_y``) in the robot frame, ``mount_z`` above the floor, its 0°
along the robot's heading turned by ``mount_yaw``. A node's device angle α (clockwise) looks along the
world heading yaw + mount_yaw − α. The pose is read once per tick and interpolated linearly (x, y and
yaw) between the previous tick's and this one's at each node's time, so a robot that moves during a
revolution gives the distorted scan a real spinning LiDAR gives; ticks of 10–20 ms are fine.

Two ways to run it: ``start()`` runs the stream on a thread of its own (tests, a stand-alone device);
``start(thread=False)`` leaves ``tick(now)`` to the simulator's physics loop, which must then call it
every 10–20 ms from the thread that steps pybullet (pybullet clients are not meant to be shared across
threads).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from sim_backends.lidar.device import RplidarDevice, RplidarDeviceConfig
from sim_backends.lidar.noise import LidarNoiseConfig, noisy_ranges
from sim_backends.lidar.raycast import PybulletRayCaster
from sim_backends.transport.pty import PtySerialEndpoint

__all__ = ["PoseProvider", "SimLidarConfig", "SimulatedRplidar"]

log = logging.getLogger(__name__)

#: () → (x, y, yaw) of the robot in the world (m, m, rad).
PoseProvider = Callable[[], tuple[float, float, float]]


@dataclass(frozen=True)
class SimLidarConfig:
    """The device (rates, identity), the measurement model, the mount on the robot (m, rad), the tick of
    the stream's own thread (s), the reflectivity of bodies without one, the noise generator's seed."""

    device: RplidarDeviceConfig = field(default_factory=RplidarDeviceConfig)
    noise: LidarNoiseConfig = field(default_factory=LidarNoiseConfig)
    mount_x: float = 0.0
    mount_y: float = 0.0
    mount_z: float = 0.18
    mount_yaw: float = 0.0
    tick_s: float = 0.01
    default_reflectivity: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0005 <= self.tick_s <= 0.05:
            raise ValueError(f"SimLidarConfig.tick_s must be in 0.0005..0.05 s, got {self.tick_s!r}")
        if not 0.0 <= self.default_reflectivity <= 1.0:
            raise ValueError(f"SimLidarConfig.default_reflectivity must be in 0..1, got {self.default_reflectivity!r}")
        if not self.mount_z > 0.0:
            raise ValueError(f"SimLidarConfig.mount_z must be > 0 m, got {self.mount_z!r}")


class SimulatedRplidar:
    """An RPLIDAR A1 on a pty, ray-casting pybullet client ``client_id`` from ``pose()``.

    ``reflectivity`` maps body ids to ρ ∈ [0, 1] (see :func:`sim_backends.indoor_worlds.build_world`).
    ``link``: a stable path kept pointing at the current pty (as udev's /dev/serial/by-id/… names a
    USB device), so an unplugged and replugged device comes back under the same name.
    """

    def __init__(self, pose: PoseProvider, client_id: int, config: SimLidarConfig | None = None, *,
                 reflectivity: Mapping[int, float] | None = None, clock: Callable[[], float] = time.monotonic,
                 lock: threading.Lock | threading.RLock | None = None, link: Path | None = None) -> None:
        self.config = cfg = config or SimLidarConfig()
        self._pose = pose
        self._clock = clock
        self._rng = np.random.default_rng(cfg.seed)
        self.caster = PybulletRayCaster(client_id, reflectivity=reflectivity,
                                        default_reflectivity=cfg.default_reflectivity,
                                        max_range_m=cfg.noise.range_max_m + 0.5)
        self.device = RplidarDevice(self._measure, cfg.device)
        self.lock = lock if lock is not None else threading.RLock()
        self.link = link
        self.endpoint = self._new_endpoint()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        #: The last pose read (x, y, yaw) and the device time (s) of the last node measured from it.
        self.last_pose: tuple[float, float, float] | None = None
        self.last_pose_time = math.nan
        #: CPU seconds spent in ticks (ray casts included) by the stream's own thread.
        self.busy_s = 0.0

    # --- endpoints -----------------------------------------------------------------------------------
    def _new_endpoint(self) -> PtySerialEndpoint:
        endpoint = PtySerialEndpoint(self.device.handle_bytes, lock=self.lock, clock=self._clock, name="rplidar-pty")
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

    @property
    def path(self) -> str:
        """The current pty's path."""
        return self.endpoint.path

    # --- lifetime ------------------------------------------------------------------------------------
    def start(self, *, thread: bool = True) -> SimulatedRplidar:
        """Start the pty; with ``thread`` also the stream's own thread (else call :meth:`tick`)."""
        if self._closed:
            raise RuntimeError("SimulatedRplidar is closed")
        self.endpoint.start()
        if thread and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="rplidar-stream", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the stream thread and the pty; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.endpoint.stop()
        if self.link is not None and self.link.is_symlink():
            self.link.unlink(missing_ok=True)

    stop = close

    def __enter__(self) -> SimulatedRplidar:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- faults --------------------------------------------------------------------------------------
    def unplug(self) -> None:
        """The USB cable comes out: the pty closes (the host's reads fail), the link goes, the device
        loses power (it comes back idle with its motor off)."""
        self.endpoint.stop()
        if self.link is not None:
            self.link.unlink(missing_ok=True)
        with self.lock:
            self.device.reset_state()

    def replug(self) -> None:
        """The cable goes back in: a new pty, the link pointing at it."""
        self.endpoint.stop()
        self.endpoint = self._new_endpoint()
        self.endpoint.start()

    def send_garbage(self, data: bytes) -> None:
        """Write raw bytes towards the host (line noise in the middle of the stream)."""
        self.endpoint.send(data)

    # --- the stream ----------------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> None:
        """Send the scan nodes due by ``now`` (s, the device's clock; default: now)."""
        t = self._clock() if now is None else now
        with self.lock:
            out = self.device.tick(t)
        if out:
            with contextlib.suppress(OSError, ValueError):  # the pty may be gone (unplugged)
                self.endpoint.send(out)

    def _run(self) -> None:
        period = self.config.tick_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            c0 = time.thread_time()
            try:
                self.tick()
            except Exception:
                log.exception("simulated RPLIDAR tick failed")
            self.busy_s += time.thread_time() - c0
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -0.1:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _measure(self, angles_cw: NDArray[np.float64], times: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
        cfg = self.config
        pose = tuple(float(v) for v in self._pose())
        t_now = float(times[-1])
        prev, t_prev = self.last_pose, self.last_pose_time
        self.last_pose, self.last_pose_time = pose, t_now  # type: ignore[assignment]
        if prev is None or not t_now > t_prev or t_now - t_prev > 0.2:
            x = np.full(times.size, pose[0])
            y = np.full(times.size, pose[1])
            yaw = np.full(times.size, pose[2])
        else:  # the pose moves through the tick: interpolate it at each node's time
            a = np.clip((times - t_prev) / (t_now - t_prev), 0.0, 1.0)
            x = prev[0] + a * (pose[0] - prev[0])
            y = prev[1] + a * (pose[1] - prev[1])
            yaw = prev[2] + a * math.remainder(pose[2] - prev[2], 2.0 * math.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        origin = np.column_stack((x + c * cfg.mount_x - s * cfg.mount_y, y + s * cfg.mount_x + c * cfg.mount_y,
                                  np.full(times.size, cfg.mount_z)))
        headings = yaw + cfg.mount_yaw - np.asarray(angles_cw, dtype=np.float64)
        true_m, rho, _ = self.caster.cast(origin, headings)
        return noisy_ranges(true_m, rho, self._rng, cfg.noise)
