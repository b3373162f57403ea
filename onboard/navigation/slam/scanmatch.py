"""Scan-to-map matching: the scan's end points against a distance field of the occupied cells.

Given a prior pose and its 3σ window, :func:`match_scan`

1. crops the occupied cells of the grid around the prior and computes the Euclidean distance
   d(c) from every cell to the nearest occupied one (OpenCV's 5×5 chamfer distance transform);
2. searches the window exhaustively on a lattice (``coarse_step`` m, ``coarse_step_deg``) for the
   pose that maximises Σ exp(−d²/2σ_c²) over the (thinned) points — a correlative search that does
   not depend on a good start (with ``search_prior``: the points' log-likelihood −Σ min(d, 4σ_c)²/2σ_c²,
   tempered by ``correlation``, minus ½ the prior's Mahalanobis distance);
3. refines that pose by Gauss–Newton on Σ min(d, d_max)² with bilinear interpolation of d (sub-cell
   accuracy), with the prior as a weak Gaussian term;
4. returns the pose, its posterior covariance and the scan's own (from the Gauss–Newton Hessian
   with and without the prior, inflated by ``correlation`` for correlated beams, with a floor) and
   the fraction of points within ``inlier_dist`` of the map; the match is accepted when that
   fraction reaches ``min_inliers``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.navigation.slam.geometry import wrap
from onboard.navigation.slam.grid import OccupancyGrid
from onboard.runtime.config import bounded

__all__ = ["MatchResult", "ScanMatcherConfig", "match_scan", "thin_points"]


@dataclass(frozen=True)
class ScanMatcherConfig:
    point_spacing: float = bounded(0.05, gt=0.0, doc="scan points are thinned to about this spacing (m)")
    max_points: int = bounded(500, ge=10, doc="at most this many points are matched")
    search_points: int = bounded(100, ge=10, doc="at most this many of them in the exhaustive search")
    max_range: float = bounded(20.0, gt=0.0, doc="points farther than this (m) are not matched")
    coarse_step: float = bounded(0.05, gt=0.0, doc="translation step of the exhaustive search (m; rounded to cells)")
    coarse_step_deg: float = bounded(0.5, gt=0.0, doc="rotation step of the exhaustive search (deg)")
    coarse_sigma: float = bounded(0.10, gt=0.0, doc="σ of the search's score exp(−d²/2σ²) (m)")
    search_prior: bool = True  # search on the points' tempered log-likelihood + the motion prior, not the overlap
    max_window: float = bounded(0.6, gt=0.0, doc="largest half-width of the translation search (m)")
    max_window_deg: float = bounded(12.0, gt=0.0, doc="largest half-width of the rotation search (deg)")
    min_window: float = bounded(0.10, ge=0.0, doc="smallest half-width of the translation search (m)")
    min_window_deg: float = bounded(2.0, ge=0.0, doc="smallest half-width of the rotation search (deg)")
    refine_iterations: int = bounded(8, ge=0, le=100, doc="Gauss–Newton iterations")
    d_max: float = bounded(0.15, gt=0.0, doc="distance (m) beyond which a point is an outlier in the refinement")
    sigma_hit: float = bounded(0.05, gt=0.0, doc="σ of a point's distance to the map (m), for the covariance")
    correlation: float = bounded(10.0, ge=1.0, doc="covariance inflation for correlated beams")
    min_cov_xy: float = bounded(0.002, gt=0.0, doc="floor of the match's position σ (m)")
    min_cov_deg: float = bounded(0.02, gt=0.0, doc="floor of the match's heading σ (deg)")
    inlier_dist: float = bounded(0.10, gt=0.0, doc="a point within this of an occupied cell is an inlier (m)")
    min_inliers: float = bounded(0.2, ge=0.0, le=1.0, doc="accept the match at this inlier fraction")
    occupied_logodds: float = bounded(0.0, doc="a cell with log-odds above this is occupied for matching")
    min_map_cells: int = bounded(50, ge=1, doc="fewer occupied cells around the prior: no match")


@dataclass(frozen=True)
class MatchResult:
    """A scan match: pose (x, y, θ); ``cov`` the posterior covariance (scan and prior, 3×3),
    ``lik_cov`` the scan's own (the Gauss–Newton Hessian without the prior); inlier fraction;
    accepted flag."""

    pose: np.ndarray
    cov: np.ndarray
    lik_cov: np.ndarray
    inliers: float
    accepted: bool


def thin_points(pts: np.ndarray, spacing: float, max_points: int) -> np.ndarray:
    """Keep one point (in scan order) per ``spacing`` metres of arc length along the scan, then at
    most ``max_points`` evenly."""
    if len(pts) == 0:
        return pts
    # one point per ``spacing`` of arc length along the scan (a vectorised proxy for the spacing test)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate(([0.0], np.cumsum(seg)))
    bins = np.floor(arc / spacing).astype(np.int64)
    first = np.flatnonzero(np.concatenate(([True], bins[1:] != bins[:-1])))
    out = pts[first]
    if len(out) > max_points:
        out = out[np.linspace(0, len(out) - 1, max_points).astype(np.int64)]
    return out


def _bilinear(field: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value and gradient (d/du, d/dv, per cell) of ``field`` at fractional (col u, row v), clamped."""
    h, w = field.shape
    u = np.clip(u, 0.0, w - 1.001)
    v = np.clip(v, 0.0, h - 1.001)
    j, i = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - j, v - i
    f00, f01 = field[i, j], field[i, j + 1]
    f10, f11 = field[i + 1, j], field[i + 1, j + 1]
    val = (f00 * (1 - fu) + f01 * fu) * (1 - fv) + (f10 * (1 - fu) + f11 * fu) * fv
    du = (f01 - f00) * (1 - fv) + (f11 - f10) * fv
    dv = (f10 - f00) * (1 - fu) + (f11 - f01) * fu
    return val, du, dv


def match_scan(grid: OccupancyGrid, pts: np.ndarray, prior: np.ndarray, prior_cov: np.ndarray,
               cfg: ScanMatcherConfig) -> MatchResult | None:
    """Match sensor-frame points ``pts`` (k, 2) against ``grid`` near ``prior`` (3,) with covariance
    ``prior_cov`` (3×3). None when the map has too few occupied cells there or too few points."""
    if len(pts) < 10 or grid.logodds.size == 0:
        return None
    res = grid.res
    sig = np.sqrt(np.maximum(np.diag(prior_cov), 0.0))
    win = float(np.clip(3.0 * max(sig[0], sig[1]), cfg.min_window, cfg.max_window))
    win_a = float(np.clip(3.0 * sig[2], math.radians(cfg.min_window_deg), math.radians(cfg.max_window_deg)))
    # the window: the points' bounding box at the prior, grown by what the search can move them
    rmax = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    c0, s0 = math.cos(prior[2]), math.sin(prior[2])
    wpx = prior[0] + c0 * pts[:, 0] - s0 * pts[:, 1]
    wpy = prior[1] + s0 * pts[:, 0] + c0 * pts[:, 1]
    grow = win + rmax * win_a + cfg.d_max + 4 * res
    occ, corner = grid.occupied_window(float(wpx.min()) - grow, float(wpy.min()) - grow,
                                       float(wpx.max()) + grow, float(wpy.max()) + grow, cfg.occupied_logodds)
    if occ.size == 0 or int(occ.sum()) < cfg.min_map_cells:
        return None
    # 5×5 chamfer distance (within 2 % of the Euclidean one, 5× faster than the exact transform)
    dist = cv2.distanceTransform((~occ).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    dist *= np.float32(res)  # metres, from each cell's centre to the nearest occupied cell's centre
    # cell-centre coordinates: u = (x - corner_x)/res - 0.5
    cx, cy = corner[0] + 0.5 * res, corner[1] + 0.5 * res

    # ---- 1) exhaustive search on a lattice (offsets in whole cells, flat indices)
    h, w = dist.shape
    clipped = np.minimum(dist, np.float32(4 * cfg.coarse_sigma))
    score_field = np.exp(np.float32(-0.5 / cfg.coarse_sigma ** 2) * clipped * clipped)
    step_cells = max(1, round(cfg.coarse_step / res))
    n_t = math.floor(win / (step_cells * res))
    n_a = math.floor(win_a / math.radians(cfg.coarse_step_deg))
    dth = prior[2] + np.arange(-n_a, n_a + 1) * math.radians(cfg.coarse_step_deg)
    sp = pts if len(pts) <= cfg.search_points else pts[np.linspace(0, len(pts) - 1, cfg.search_points).astype(int)]
    c, s = np.cos(dth)[:, None], np.sin(dth)[:, None]
    ju = np.rint((prior[0] + c * sp[:, 0] - s * sp[:, 1] - cx) / res).astype(np.int64)  # (A, P)
    iv = np.rint((prior[1] + s * sp[:, 0] + c * sp[:, 1] - cy) / res).astype(np.int64)
    np.clip(ju, n_t * step_cells, w - 1 - n_t * step_cells, out=ju)
    np.clip(iv, n_t * step_cells, h - 1 - n_t * step_cells, out=iv)
    cells = np.arange(-n_t, n_t + 1) * step_cells
    oi, oj = np.meshgrid(cells, cells, indexing="ij")
    off = (oi * w + oj).ravel()  # (T,)
    flat_field = score_field.reshape(-1)
    scores = flat_field[(iv * w + ju)[:, None, :] + off[None, :, None]].sum(axis=2)  # (A, T)
    if cfg.search_prior:  # log-likelihood of the points (tempered by ``correlation``) + log prior
        ll_field = np.float32(-0.5 / cfg.coarse_sigma ** 2) * clipped * clipped
        ll = ll_field.reshape(-1)[(iv * w + ju)[:, None, :] + off[None, :, None]].sum(axis=2)
        info = np.linalg.inv(prior_cov + np.diag([1e-6, 1e-6, 1e-8]))
        e = np.stack(np.broadcast_arrays((oj.ravel() * res)[None, :], (oi.ravel() * res)[None, :],
                                         (dth - prior[2])[:, None]), axis=-1)  # (A, T, 3)
        maha = np.einsum("ati,ij,atj->at", e, info, e)
        scores = ll * (len(pts) / len(sp) / cfg.correlation) - 0.5 * maha
    a_best, t_best = np.unravel_index(int(np.argmax(scores)), scores.shape)
    pose = np.array([prior[0] + oj.ravel()[t_best] * res, prior[1] + oi.ravel()[t_best] * res, dth[a_best]])

    # ---- 2) Gauss–Newton refinement on the distance field (with the prior as a weak term)
    info_prior = np.linalg.inv(prior_cov + np.diag([1e-6, 1e-6, 1e-8]))
    w_pt = 1.0 / (cfg.sigma_hit ** 2 * cfg.correlation)
    hess = np.eye(3)
    for _ in range(cfg.refine_iterations):
        c0, s0 = math.cos(pose[2]), math.sin(pose[2])
        px = pose[0] + c0 * pts[:, 0] - s0 * pts[:, 1]
        py = pose[1] + s0 * pts[:, 0] + c0 * pts[:, 1]
        d, du, dv = _bilinear(dist, (px - cx) / res, (py - cy) / res)
        inl = d < cfg.d_max
        if int(inl.sum()) < 10:
            break
        gx, gy = du[inl] / res, dv[inl] / res  # ∂d/∂x, ∂d/∂y (d in metres, u and v in cells)
        rx, ry = px[inl] - pose[0], py[inl] - pose[1]
        jac = np.column_stack((gx, gy, -gx * ry + gy * rx))  # (k, 3)
        r = d[inl]
        hess = w_pt * jac.T @ jac + info_prior
        e = pose - prior
        e[2] = wrap(e[2])
        grad = w_pt * jac.T @ r + info_prior @ e
        try:
            step = -np.linalg.solve(hess, grad)
        except np.linalg.LinAlgError:
            break
        pose = pose + step
        pose[2] = float(wrap(pose[2]))
        if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) < 1e-5:
            break

    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    px = pose[0] + c0 * pts[:, 0] - s0 * pts[:, 1]
    py = pose[1] + s0 * pts[:, 0] + c0 * pts[:, 1]
    d, _, _ = _bilinear(dist, (px - cx) / res, (py - cy) / res)
    inliers = float(np.mean(d < cfg.inlier_dist))
    floor = np.diag([cfg.min_cov_xy ** 2, cfg.min_cov_xy ** 2, math.radians(cfg.min_cov_deg) ** 2])
    post = np.linalg.inv(hess) + floor  # the posterior (scan × motion prior) at the match
    lik_info = hess - info_prior
    try:
        lik = np.linalg.inv(lik_info) + floor if np.linalg.cond(lik_info) < 1e12 else None
    except np.linalg.LinAlgError:
        lik = None
    if lik is None:
        lik = np.diag([1e6, 1e6, 1e6])  # the scan does not constrain the pose at all
    return MatchResult(pose, post, lik, inliers, inliers >= cfg.min_inliers)
