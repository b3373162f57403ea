"""Running the filter over a recorded log: odometry made with the noise model, timings, scores."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from onboard.navigation.carmen import CarmenLog
from onboard.navigation.slam.fastslam import FastSlam, FastSlamConfig, UpdateInfo
from onboard.navigation.slam.grid import OccupancyGrid
from onboard.navigation.slam.metrics import ate_rms, relation_error
from onboard.navigation.slam.noise import OdometryNoiseConfig, accumulate, noisy_increments, relative_motions

__all__ = ["ReplayResult", "replay_log", "score"]


@dataclass
class ReplayResult:
    """Trajectories (n, 3): ``slam`` (best particle's path), ``odometry`` (the noisy input),
    ``truth`` (the log's poses); per-update wall times (s, first scan excluded); the final map."""

    timestamps: np.ndarray
    slam: np.ndarray
    odometry: np.ndarray
    truth: np.ndarray
    update_s: np.ndarray
    infos: list[UpdateInfo]
    grid: OccupancyGrid
    resamplings: int
    filter: FastSlam = field(repr=False)


def replay_log(log: CarmenLog, cfg: FastSlamConfig, noise: OdometryNoiseConfig | None,
               limit: int | None = None, progress: Callable[[int, int], None] | None = None,
               final_map: bool = True) -> ReplayResult:
    """Run FastSLAM over the first ``limit`` scans of ``log``. With ``noise`` the odometry is made
    from the log's poses by the noise model; with None the log's own odometry fields are used."""
    scans = log.scans[:limit] if limit else log.scans
    if len(scans) < 2:
        raise ValueError(f"{log.source}: {len(scans)} laser scans; need at least 2")
    truth = np.array([s.pose for s in scans], dtype=float)
    if noise is None:
        odo_raw = np.array([s.odom for s in scans], dtype=float)
        inc = relative_motions(odo_raw)
    else:
        inc = noisy_increments(truth, noise)
    odometry = accumulate(truth[0], inc)
    slam = FastSlam(cfg, start=truth[0])
    times, infos = [], []
    for k, s in enumerate(scans):
        t0 = time.perf_counter()
        info = slam.update(None if k == 0 else inc[k - 1], s.ranges, s.angles, s.valid)
        if k:
            times.append(time.perf_counter() - t0)
        infos.append(info)
        if progress is not None:
            progress(k + 1, len(scans))
    grid = slam.final_map([(s.ranges, s.angles, s.valid) for s in scans]) if final_map else slam.grid
    return ReplayResult(np.array([s.timestamp for s in scans]), slam.path(), odometry, truth,
                        np.array(times), infos, grid, slam.resamplings, slam)


def score(est: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """ATE RMS (m) after SE(2) alignment and the relation errors for k = 1 and k = 10."""
    out = {"ate_rms_m": ate_rms(est, truth)}
    for k in (1, 10):
        r = relation_error(est, truth, k)
        out[f"rel{k}_trans_mean_m"] = r.trans_mean
        out[f"rel{k}_trans_std_m"] = r.trans_std
        out[f"rel{k}_rot_mean_deg"] = r.rot_mean_deg
        out[f"rel{k}_rot_std_deg"] = r.rot_std_deg
    return out
