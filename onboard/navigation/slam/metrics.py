"""Trajectory error metrics: ATE after SE(2) alignment, and the relation errors of Kümmerle et al.
(2009) between scans ``k`` apart.

* ATE: the rigid motion (rotation + translation, no scale) that best aligns the estimate's
  positions onto the reference's in the least-squares sense (Umeyama / Kabsch in 2-D) is applied,
  then ATE RMS = √(mean ‖p_ref − p_est‖²) (m).
* Relation error for the pairs (i, i+k): δ_est = x_i ⊖ x_{i+k}, δ_ref likewise, ε = δ_ref ⊖ δ_est;
  translational error |ε_xy| (m), rotational |ε_θ| (deg). Reported as mean and standard deviation
  (as the paper tabulates them) and RMS. Independent of any global alignment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.navigation.slam.geometry import compose, ominus

__all__ = ["RelationError", "align_se2", "ate_rms", "relation_error"]


def align_se2(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The SE(2) transform T (x, y, θ) minimising Σ‖ref_i − T·est_i‖² over positions."""
    p, q = np.asarray(est, float)[:, :2], np.asarray(ref, float)[:, :2]
    if len(p) != len(q) or len(p) == 0:
        raise ValueError(f"trajectories of {len(p)} and {len(q)} poses cannot be aligned")
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    h = (p - mp).T @ (q - mq)
    theta = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(theta), math.sin(theta)
    t = mq - np.array([[c, -s], [s, c]]) @ mp
    return np.array([t[0], t[1], theta])


def ate_rms(est: np.ndarray, ref: np.ndarray) -> float:
    """ATE RMS (m) of ``est`` against ``ref`` (both (n, 3)) after SE(2) alignment."""
    t = align_se2(est, ref)
    aligned = compose(np.broadcast_to(t, np.shape(est)), np.asarray(est, float))
    return float(np.sqrt(np.mean(np.sum((aligned[:, :2] - np.asarray(ref, float)[:, :2]) ** 2, axis=1))))


@dataclass(frozen=True)
class RelationError:
    """Relation errors over the pairs (i, i+k): translational (m) and rotational (deg)."""

    k: int
    pairs: int
    trans_mean: float
    trans_std: float
    trans_rms: float
    rot_mean_deg: float
    rot_std_deg: float


def relation_error(est: np.ndarray, ref: np.ndarray, k: int = 1) -> RelationError:
    """Kümmerle et al.'s relation error between poses ``k`` apart."""
    est, ref = np.asarray(est, float), np.asarray(ref, float)
    if est.shape != ref.shape:
        raise ValueError(f"trajectories differ in shape: {est.shape} vs {ref.shape}")
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if len(est) <= k:
        return RelationError(k, 0, math.nan, math.nan, math.nan, math.nan, math.nan)
    d_est = ominus(est[:-k], est[k:])
    d_ref = ominus(ref[:-k], ref[k:])
    e = ominus(d_ref, d_est)
    t = np.hypot(e[:, 0], e[:, 1])
    r = np.degrees(np.abs(e[:, 2]))
    return RelationError(k, len(e), float(t.mean()), float(t.std()), float(np.sqrt(np.mean(t ** 2))),
                         float(r.mean()), float(r.std()))
