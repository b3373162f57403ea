"""The pieces of FastSLAM 2.0 that have closed forms (Montemerlo et al. 2003), batched over
leading axes.

Observation model of a point landmark m = (m_x, m_y) from pose x = (x, y, θ): δ = m − (x, y),
q = δᵀδ, z = h(x, m) = (√q, atan2(δ_y, δ_x) − θ), with the Jacobians

    G_m = ∂h/∂m = [[ δ_x/√q,  δ_y/√q], [−δ_y/q, δ_x/q]],    G_x = ∂h/∂x = [[−δ_x/√q, −δ_y/√q, 0], [δ_y/q, −δ_x/q, −1]].

Landmark EKF (2×2): Z = G_m Σ_m G_mᵀ + Q, K = Σ_m G_mᵀ Z⁻¹, μ_m ← μ_m + K(z − ẑ), Σ_m ← (I − K G_m) Σ_m.
The 2.0 proposal step (pose prior N(μ, Σ)): Σ ← (G_xᵀ Z⁻¹ G_x + Σ⁻¹)⁻¹, μ ← μ + Σ G_xᵀ Z⁻¹ (z − ẑ).
Importance weight factor: N(z − ẑ; 0, L) with L = G_x Σ G_xᵀ + G_m Σ_m G_mᵀ + Q.
"""

from __future__ import annotations

import numpy as np

from onboard.navigation.slam.geometry import wrap

__all__ = [
    "ekf_update",
    "gauss_loglik",
    "init_landmark",
    "inv2",
    "jacobians",
    "n_eff",
    "predict_observation",
    "proposal_update",
    "systematic_resample",
]


def inv2(a: np.ndarray) -> np.ndarray:
    """Inverse of (..., 2, 2) matrices in closed form."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    out = np.empty_like(a)
    out[..., 0, 0] = a[..., 1, 1]
    out[..., 1, 1] = a[..., 0, 0]
    out[..., 0, 1] = -a[..., 0, 1]
    out[..., 1, 0] = -a[..., 1, 0]
    return out / det[..., None, None]


def predict_observation(pose: np.ndarray, m: np.ndarray) -> np.ndarray:
    """ẑ = (range, bearing) of landmarks ``m`` (..., 2) from ``pose`` (..., 3)."""
    dx, dy = m[..., 0] - pose[..., 0], m[..., 1] - pose[..., 1]
    return np.stack((np.hypot(dx, dy), wrap(np.arctan2(dy, dx) - pose[..., 2])), axis=-1)


def jacobians(pose: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G_x (..., 2, 3), G_m (..., 2, 2)) at ``pose`` (..., 3) and landmarks ``m`` (..., 2)."""
    dx, dy = m[..., 0] - pose[..., 0], m[..., 1] - pose[..., 1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    sq = np.sqrt(q)
    gm = np.empty((*dx.shape, 2, 2))
    gm[..., 0, 0], gm[..., 0, 1] = dx / sq, dy / sq
    gm[..., 1, 0], gm[..., 1, 1] = -dy / q, dx / q
    gx = np.zeros((*dx.shape, 2, 3))
    gx[..., :, :2] = -gm
    gx[..., 1, 2] = -1.0
    return gx, gm


def init_landmark(pose: np.ndarray, z: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A new landmark from observation ``z`` (range, bearing) at ``pose``: mean (..., 2) and
    covariance G_m⁻¹ Q G_m⁻ᵀ (..., 2, 2)."""
    a = pose[..., 2] + z[..., 1]
    m = np.stack((pose[..., 0] + z[..., 0] * np.cos(a), pose[..., 1] + z[..., 0] * np.sin(a)), axis=-1)
    _, gm = jacobians(pose, m)
    gi = inv2(gm)
    return m, gi @ q @ np.swapaxes(gi, -1, -2)


def ekf_update(mu: np.ndarray, cov: np.ndarray, pose: np.ndarray, z: np.ndarray,
               q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The landmark EKF update with observation ``z`` from a known ``pose``; returns (μ, Σ)."""
    zhat = predict_observation(pose, mu)
    _, gm = jacobians(pose, mu)
    gmt = np.swapaxes(gm, -1, -2)
    s = gm @ cov @ gmt + q
    k = cov @ gmt @ inv2(s)
    nu = z - zhat
    nu[..., 1] = wrap(nu[..., 1])
    mu_new = mu + (k @ nu[..., None])[..., 0]
    cov_new = (np.eye(2) - k @ gm) @ cov
    cov_new = 0.5 * (cov_new + np.swapaxes(cov_new, -1, -2))
    return mu_new, cov_new


def proposal_update(mu: np.ndarray, sigma: np.ndarray, m: np.ndarray, m_cov: np.ndarray, z: np.ndarray,
                    q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One FastSLAM 2.0 proposal step: pose Gaussian (μ (..., 3), Σ (..., 3, 3)) conditioned on
    observation ``z`` of landmark (m, m_cov), linearised at μ."""
    zhat = predict_observation(mu, m)
    gx, gm = jacobians(mu, m)
    zc = gm @ m_cov @ np.swapaxes(gm, -1, -2) + q
    zi = inv2(zc)
    gxt = np.swapaxes(gx, -1, -2)
    sigma_new = np.linalg.inv(gxt @ zi @ gx + np.linalg.inv(sigma))
    sigma_new = 0.5 * (sigma_new + np.swapaxes(sigma_new, -1, -2))
    nu = z - zhat
    nu[..., 1] = wrap(nu[..., 1])
    mu_new = mu + (sigma_new @ gxt @ zi @ nu[..., None])[..., 0]
    mu_new[..., 2] = wrap(mu_new[..., 2])
    return mu_new, sigma_new


def gauss_loglik(nu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(ν; 0, C) for 2-vectors ν (..., 2) and 2×2 covariances (..., 2, 2)."""
    ci = inv2(cov)
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]
    maha = np.einsum("...i,...ij,...j->...", nu, ci, nu)
    return -0.5 * maha - 0.5 * np.log(np.maximum(det, 1e-300)) - np.log(2 * np.pi)


def n_eff(weights: np.ndarray) -> float:
    """Effective sample size 1/Σ w̃² of the normalised weights."""
    w = np.asarray(weights, dtype=float)
    total = w.sum()
    if not total > 0:
        raise ValueError("weights must have a positive sum")
    w = w / total
    return float(1.0 / np.sum(w * w))


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Low-variance (systematic) resampling: indices of the N survivors, one random offset u ∈ [0, 1/N)
    and the comb u + k/N over the cumulative normalised weights."""
    w = np.asarray(weights, dtype=float)
    n = len(w)
    c = np.cumsum(w / w.sum())
    c[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(c, u, side="right").astype(np.int64)
