"""The odometry noise model: odometry made from a log's corrected poses, seeded.

The corrected poses P_0 … P_n give the true relative motions u_k = P_{k-1} ⊖ P_k = (dx, dy, dθ)
(in the frame of P_{k-1}); with d = √(dx² + dy²) the step's translation, each is perturbed as

    dx' = (1 + scale)·dx + n_x,   dy' = (1 + scale)·dy + n_y,   n_x, n_y ~ N(0, (σ_t·d)²)
    dθ' = dθ + drift·d + n_θ,     n_θ ~ N(0, (σ_r·|dθ| + σ_rt·d)²)

(random part: ``trans_noise`` σ_t and ``rot_noise`` σ_r, fractions of the step; ``rot_per_m_noise``
σ_rt rad/m of translation, 0 by default; systematic part: ``scale`` and ``drift_deg_per_m``), and
the odometry trajectory is P_0 ⊕ u'_1 ⊕ … ⊕ u'_k. Defaults: 5 % random, 1 % scale, 0.5°/m drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.navigation.slam.geometry import compose, ominus
from onboard.runtime.config import bounded

__all__ = ["OdometryNoiseConfig", "accumulate", "noisy_increments", "relative_motions"]


@dataclass(frozen=True)
class OdometryNoiseConfig:
    trans_noise: float = bounded(0.05, ge=0.0, le=1.0, doc="random translation noise, σ as a fraction of the step")
    rot_noise: float = bounded(0.05, ge=0.0, le=1.0, doc="random rotation noise, σ as a fraction of the step's turn")
    rot_per_m_noise: float = bounded(0.0, ge=0.0, le=1.0, doc="random rotation noise per metre driven (rad/m, σ)")
    scale: float = bounded(0.01, ge=-0.5, le=0.5, doc="systematic translation scale error (fraction)")
    drift_deg_per_m: float = bounded(0.5, ge=-20.0, le=20.0, doc="systematic rotational drift (deg per metre)")
    seed: int = bounded(0, ge=0, doc="random seed")


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """(n, 3) poses → (n−1, 3) relative motions P_{k-1} ⊖ P_k."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    return ominus(poses[:-1], poses[1:])


def noisy_increments(poses: np.ndarray, cfg: OdometryNoiseConfig) -> np.ndarray:
    """The perturbed relative motions u'_k (n−1, 3) of ``poses`` under ``cfg`` (seeded)."""
    u = relative_motions(poses)
    rng = np.random.default_rng(cfg.seed)
    d = np.hypot(u[:, 0], u[:, 1])
    out = u.copy()
    out[:, :2] *= 1.0 + cfg.scale
    out[:, :2] += rng.standard_normal((len(u), 2)) * (cfg.trans_noise * d)[:, None]
    sig_th = cfg.rot_noise * np.abs(u[:, 2]) + cfg.rot_per_m_noise * d
    out[:, 2] += math.radians(cfg.drift_deg_per_m) * d + rng.standard_normal(len(u)) * sig_th
    return out


def accumulate(start: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """The trajectory (n+1, 3) start ⊕ u_1 ⊕ … ⊕ u_n."""
    out = np.empty((len(increments) + 1, 3))
    out[0] = start
    for k, u in enumerate(increments):
        out[k + 1] = compose(out[k], u)
    return out
