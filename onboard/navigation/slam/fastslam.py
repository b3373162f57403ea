"""FastSLAM 2.0 (Montemerlo et al. 2003) with a scan-matched proposal, and the occupancy grid
along the best particle.

Each of the N particles holds a pose, its path, and its own map of point landmarks, each a 2×2
EKF. One update, given the odometry increment u = (dx, dy, dθ) since the last scan and the scan:

1. **Motion**: μ̄_i = x_i ⊕ u with covariance R_i (σ_xy = ``trans_noise``·d + ``trans_floor``,
   σ_θ = ``rot_noise``·|dθ| + ``rot_per_m``·d + ``rot_floor``, rotated into the world frame).
2. **Scan-matched proposal** (``scan_matching``): the scan is matched once against the grid,
   starting from the best particle's μ̄ and searching its 3σ window with its motion prior; the
   match is the mode z_s of scan likelihood × motion prior, with posterior covariance P and the
   scan's own covariance S (the Gauss–Newton Hessian with and without the prior). The proposal of
   every particle is N(z_s, P) (the improved proposal of GMapping-style filters, shared because the
   grid is), and its weight is multiplied by N(z_s − μ̄_i; 0, R_i + S), the match's likelihood
   under that particle's own motion prediction. Without an accepted match the proposal is the
   motion model alone.
3. **FastSLAM 2.0 step**: corner and end-point landmarks are extracted from the scan
   (``landmarks``) and associated per particle by nearest neighbour under the Mahalanobis
   distance with L = G_x Σ G_xᵀ + G_m Σ_m G_mᵀ + Q: accepted below ``gate`` (χ², 2 dof),
   a new landmark above ``new_gate``, ignored in between; one landmark takes at most one
   observation per scan. For each associated observation in turn, the pose Gaussian is
   conditioned on it (Σ ← (G_xᵀ Z⁻¹ G_x + Σ⁻¹)⁻¹, μ ← μ + Σ G_xᵀ Z⁻¹ (z − ẑ)) and the weight is
   multiplied by N(z − ẑ; 0, L); a new landmark multiplies it by the constant density at
   ``new_gate``. The pose is then sampled from the resulting Gaussian.
4. **Map update**: associated landmarks take the EKF update from the sampled pose; new ones are
   initialised; the existence counter of a landmark goes +1 when observed and −1 when it lies in
   the field of view, unoccluded by the scan, and was not observed; at 0 it is removed.
5. **Resampling**: low-variance resampling when N_eff = 1/Σw̃² < ``resample_threshold``·N.
6. **Grid**: the scan is ray-traced into the log-odds grid at the best particle's pose (``grid``,
   the one the matcher reads; with ``online_map`` also into ``map_grid``, the planning map).
   :meth:`FastSlam.final_map` rebuilds a ``map_grid`` along the best particle's whole path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from onboard.navigation.slam.ekf import (
    ekf_update,
    gauss_loglik,
    init_landmark,
    inv2,
    jacobians,
    n_eff,
    predict_observation,
    proposal_update,
    systematic_resample,
)
from onboard.navigation.slam.geometry import compose, wrap
from onboard.navigation.slam.grid import GridConfig, OccupancyGrid
from onboard.navigation.slam.landmarks import LandmarkConfig, extract_landmarks
from onboard.navigation.slam.scanmatch import ScanMatcherConfig, match_scan, thin_points
from onboard.runtime.config import bounded

__all__ = ["FastSlam", "FastSlamConfig", "MotionConfig", "UpdateInfo"]


@dataclass(frozen=True)
class MotionConfig:
    """The filter's odometry motion model (σ per step)."""

    trans_noise: float = bounded(0.10, ge=0.0, le=2.0, doc="σ of x and y as a fraction of the step's translation")
    rot_noise: float = bounded(0.10, ge=0.0, le=2.0, doc="σ of θ as a fraction of the step's rotation")
    rot_per_m_deg: float = bounded(1.5, ge=0.0, le=90.0, doc="σ of θ per metre driven (deg/m)")
    trans_floor: float = bounded(0.02, ge=0.0, doc="σ of x and y added to every step (m)")
    rot_floor_deg: float = bounded(0.5, ge=0.0, doc="σ of θ added to every step (deg)")


@dataclass(frozen=True)
class FastSlamConfig:
    particles: int = bounded(30, ge=1, le=10000, doc="number of particles")
    seed: int = bounded(0, ge=0, doc="seed of the filter's random numbers")
    resample_threshold: float = bounded(0.5, gt=0.0, le=1.0, doc="resample when N_eff < this × N")
    scan_matching: bool = True
    use_landmarks: bool = True
    range_sigma: float = bounded(0.05, gt=0.0, doc="σ of a landmark's measured range (m)")
    bearing_sigma_deg: float = bounded(1.0, gt=0.0, doc="σ of a landmark's measured bearing (deg)")
    gate: float = bounded(9.21, gt=0.0, doc="association gate on the squared Mahalanobis distance (χ² 2 dof, 99 %)")
    new_gate: float = bounded(18.4, gt=0.0, doc="above this squared distance to every landmark: a new one")
    match_cov_scale: float = bounded(0.1, gt=0.0, doc="scale of the proposal's covariance (from the match)")
    motion: MotionConfig = field(default_factory=MotionConfig)
    matcher: ScanMatcherConfig = field(default_factory=ScanMatcherConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    #: the grid the matcher reads; cleared cells lose little (l_free −0.1) so that walls seen at grazing
    #: angles are not erased by rays passing their cells (GridConfig's own default is −0.4)
    grid: GridConfig = field(default_factory=lambda: GridConfig(l_free=-0.1))
    #: the map for the user and for planning (map.pgm): the standard log-odds increments
    map_grid: GridConfig = field(default_factory=GridConfig)
    online_map: bool = False  # also keep map_grid up to date at every update (the daemon's planning map)

    def __post_init__(self) -> None:
        if self.new_gate < self.gate:
            raise ValueError(f"new_gate ({self.new_gate}) must be at least gate ({self.gate})")


@dataclass(frozen=True)
class UpdateInfo:
    """What one update did: the best particle's pose, whether the scan matched, landmarks seen and
    associated (by the best particle), N_eff before resampling, whether it resampled."""

    pose: np.ndarray
    matched: bool
    observed: int
    associated: int
    n_eff: float
    resampled: bool


def _rot3(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    r = np.zeros((*np.shape(theta), 3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1] = c, -s, s, c
    r[..., 2, 2] = 1.0
    return r


def _gauss3_loglik(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    ci = np.linalg.inv(cov)
    maha = np.einsum("...i,...ij,...j->...", e, ci, e)
    return -0.5 * maha - 0.5 * np.log(np.maximum(np.linalg.det(cov), 1e-300))


class FastSlam:
    """The filter; call :meth:`update` once per scan (the first call initialises the map)."""

    def __init__(self, cfg: FastSlamConfig | None = None, start: np.ndarray | None = None) -> None:
        self.cfg = cfg or FastSlamConfig()
        n = self.cfg.particles
        self.rng = np.random.default_rng(self.cfg.seed)
        self.poses = np.tile(np.zeros(3) if start is None else np.asarray(start, float), (n, 1))
        self.logw = np.zeros(n)
        self._path = np.zeros((64, n, 3))
        self.steps = 0  # updates done; the path holds self.steps poses per particle
        cap = 64
        self.lm_mu = np.zeros((n, cap, 2))
        self.lm_cov = np.tile(np.eye(2), (n, cap, 1, 1))
        self.lm_count = np.zeros((n, cap), dtype=np.int64)  # 0 = free slot
        self.lm_next = np.zeros(n, dtype=np.int64)  # first never-used slot per particle
        self.grid = OccupancyGrid(self.cfg.grid)
        self.map = OccupancyGrid(self.cfg.map_grid) if self.cfg.online_map else None
        self.resamplings = 0
        b = math.radians(self.cfg.bearing_sigma_deg)
        self.q = np.diag([self.cfg.range_sigma ** 2, b * b])
        self._new_loglik = float(-0.5 * self.cfg.new_gate - 0.5 * math.log(np.linalg.det(self.q)))

    # ------------------------------------------------------------------ accessors
    @property
    def best(self) -> int:
        return int(np.argmax(self.logw))

    def path(self, particle: int | None = None) -> np.ndarray:
        """The path (steps, 3) of ``particle`` (default: the best)."""
        p = self.best if particle is None else particle
        return self._path[:self.steps, p].copy()

    def landmarks(self, particle: int | None = None) -> np.ndarray:
        """The landmark means (k, 2) of ``particle`` (default: the best)."""
        p = self.best if particle is None else particle
        return self.lm_mu[p][self.lm_count[p] > 0].copy()

    # ------------------------------------------------------------------ internals
    def _motion_cov(self, u: np.ndarray) -> np.ndarray:
        m = self.cfg.motion
        d = math.hypot(u[0], u[1])
        st = m.trans_noise * d + m.trans_floor
        sr = m.rot_noise * abs(u[2]) + math.radians(m.rot_per_m_deg) * d + math.radians(m.rot_floor_deg)
        local = np.diag([st * st, st * st, sr * sr])
        rot = _rot3(self.poses[:, 2])
        return rot @ local @ np.swapaxes(rot, -1, -2)

    def _record(self) -> None:
        if self.steps == len(self._path):
            self._path = np.concatenate((self._path, np.zeros_like(self._path)), axis=0)
        self._path[self.steps] = self.poses
        self.steps += 1

    def _ensure_capacity(self, extra: int) -> None:
        n, cap = self.lm_count.shape
        if int(self.lm_next.max()) + extra <= cap:
            return
        # compact every particle's live landmarks to the front, then grow if still short
        live = self.lm_count > 0
        counts = live.sum(axis=1)
        new_cap = cap
        while int(counts.max()) + extra > new_cap // 2 or new_cap < 64:
            new_cap *= 2
        mu = np.zeros((n, new_cap, 2))
        cov = np.tile(np.eye(2), (n, new_cap, 1, 1))
        cnt = np.zeros((n, new_cap), dtype=np.int64)
        for i in range(n):
            k = int(counts[i])
            mu[i, :k] = self.lm_mu[i, live[i]]
            cov[i, :k] = self.lm_cov[i, live[i]]
            cnt[i, :k] = self.lm_count[i, live[i]]
        self.lm_mu, self.lm_cov, self.lm_count, self.lm_next = mu, cov, cnt, counts.astype(np.int64)

    def _scan_points(self, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> np.ndarray:
        mc = self.cfg.matcher
        use = valid & (ranges < mc.max_range)
        r, a = ranges[use], angles[use]
        return thin_points(np.column_stack((r * np.cos(a), r * np.sin(a))), mc.point_spacing, mc.max_points)

    # ------------------------------------------------------------------ the update
    def update(self, u: np.ndarray | None, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> UpdateInfo:
        """One filter step with odometry increment ``u`` (dx, dy, dθ in the previous pose's frame;
        None for the first scan) and one scan (ranges m, angles rad, valid mask)."""
        cfg = self.cfg
        ranges = np.asarray(ranges, float)
        angles = np.asarray(angles, float)
        valid = np.asarray(valid, bool)
        if self.steps == 0:
            self._record()
            self.grid.integrate(self.poses[0], ranges, angles, valid)
            if self.map is not None:
                self.map.integrate(self.poses[0], ranges, angles, valid)
            self._observe_landmarks(ranges, angles, valid, first=True)
            return UpdateInfo(self.poses[0].copy(), False, 0, 0, float(cfg.particles), False)
        u = np.zeros(3) if u is None else np.asarray(u, float)
        n = cfg.particles
        pred = compose(self.poses, np.broadcast_to(u, (n, 3)))
        rcov = self._motion_cov(u)
        mu, sigma = pred.copy(), rcov.copy()
        matched = False
        best = self.best
        if cfg.scan_matching:
            pts = self._scan_points(ranges, angles, valid)
            m = match_scan(self.grid, pts, pred[best], rcov[best], cfg.matcher)
            if m is not None and m.accepted:
                matched = True
                e = m.pose - pred
                e[:, 2] = wrap(e[:, 2])
                mu = np.broadcast_to(m.pose, (n, 3)).copy()
                sigma = np.broadcast_to(m.cov * cfg.match_cov_scale, (n, 3, 3)).copy()
                self.logw += _gauss3_loglik(e, rcov + m.lik_cov)
        observed = associated = 0
        if cfg.use_landmarks:
            mu, sigma, observed, associated = self._landmark_step(mu, sigma, ranges, angles, valid)
        else:
            self.poses = self._sample(mu, sigma)
        self._record()
        neff = n_eff(np.exp(self.logw - self.logw.max()))
        resampled = False
        if n > 1 and neff < cfg.resample_threshold * n:
            self._resample()
            resampled = True
        pose = self.poses[self.best]
        self.grid.integrate(pose, ranges, angles, valid)
        if self.map is not None:
            self.map.integrate(pose, ranges, angles, valid)
        return UpdateInfo(pose.copy(), matched, observed, associated, neff, resampled)

    def _sample(self, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        try:
            chol = np.linalg.cholesky(sigma + np.eye(3) * 1e-12)
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(sigma)
            chol = v * np.sqrt(np.maximum(w, 0.0))[..., None, :]
        x = mu + (chol @ self.rng.standard_normal((len(mu), 3, 1)))[..., 0]
        x[:, 2] = wrap(x[:, 2])
        return x

    def _resample(self) -> None:
        w = np.exp(self.logw - self.logw.max())
        idx = systematic_resample(w, self.rng)
        self.poses = self.poses[idx]
        self._path[:self.steps] = self._path[:self.steps, idx]
        self.lm_mu, self.lm_cov = self.lm_mu[idx], self.lm_cov[idx]
        self.lm_count, self.lm_next = self.lm_count[idx], self.lm_next[idx]
        self.logw = np.zeros(len(idx))
        self.resamplings += 1

    # ------------------------------------------------------------------ landmarks
    def _candidates(self, centre: np.ndarray) -> np.ndarray:
        """Columns of the landmark arrays that any particle has live within sensor range."""
        reach = self.cfg.landmarks.max_range + 1.0
        nxt = int(self.lm_next.max())
        if nxt == 0:
            return np.zeros(0, dtype=np.int64)
        d = np.hypot(self.lm_mu[:, :nxt, 0] - centre[0], self.lm_mu[:, :nxt, 1] - centre[1])
        near = (self.lm_count[:, :nxt] > 0) & (d < reach)
        return np.flatnonzero(near.any(axis=0))

    def _observe_landmarks(self, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray, first: bool) -> None:
        if not (self.cfg.use_landmarks and first):
            return
        lms = extract_landmarks(ranges, angles, valid, self.cfg.landmarks)
        if len(lms) == 0:
            return
        self._ensure_capacity(len(lms))
        n = self.cfg.particles
        for k in range(len(lms)):
            self._add(np.arange(n), self.poses, np.broadcast_to(lms.rb[k], (n, 2)))

    def _add(self, rows: np.ndarray, pose: np.ndarray, z: np.ndarray) -> None:
        m, c = init_landmark(pose, z, self.q)
        slot = self.lm_next[rows]
        self.lm_mu[rows, slot] = m
        self.lm_cov[rows, slot] = c
        self.lm_count[rows, slot] = 1
        self.lm_next[rows] += 1

    def _landmark_step(self, mu: np.ndarray, sigma: np.ndarray, ranges: np.ndarray | None, angles: np.ndarray | None,
                       valid: np.ndarray | None, obs: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, int, int]:
        cfg = self.cfg
        n = cfg.particles
        rb = extract_landmarks(ranges, angles, valid, cfg.landmarks).rb if obs is None else obs
        k_obs = len(rb)
        self._ensure_capacity(k_obs)  # before any column index is taken: it may compact the arrays
        best = self.best
        cols = self._candidates(mu[best])
        assoc = np.full((n, k_obs), -1, dtype=np.int64)  # column index, −1 none
        is_new = np.zeros((n, k_obs), dtype=bool)
        if k_obs and len(cols):
            lm = self.lm_mu[:, cols]  # (N, C, 2)
            lc = self.lm_cov[:, cols]
            live = self.lm_count[:, cols] > 0
            zhat = predict_observation(mu[:, None, :], lm)  # (N, C, 2)
            gx, gm = jacobians(mu[:, None, :], lm)
            lcov = (gx @ sigma[:, None] @ np.swapaxes(gx, -1, -2) + gm @ lc @ np.swapaxes(gm, -1, -2) + self.q)
            li = inv2(lcov)
            nu = rb[None, :, None, :] - zhat[:, None]  # (N, K, C, 2)
            nu[..., 1] = wrap(nu[..., 1])
            d2 = np.einsum("nkci,ncij,nkcj->nkc", nu, li, nu)
            d2 = np.where(live[:, None, :], d2, np.inf)
            taken = np.zeros((n, len(cols)), dtype=bool)
            order = np.argsort(d2.min(axis=(0, 2)))  # most certain observations first
            rows = np.arange(n)
            for k in order:
                dk = np.where(taken, np.inf, d2[:, k])
                j = np.argmin(dk, axis=1)
                dmin = dk[rows, j]
                ok = dmin < cfg.gate
                assoc[ok, k] = cols[j[ok]]
                taken[rows[ok], j[ok]] = True
                is_new[:, k] = d2[:, k].min(axis=1) > cfg.new_gate
        elif k_obs:
            is_new[:] = True
        # the 2.0 proposal: condition the pose Gaussian on each associated observation in turn
        for k in range(k_obs):
            rows = np.flatnonzero(assoc[:, k] >= 0)
            if len(rows) == 0:
                continue
            a = assoc[rows, k]
            m, mc = self.lm_mu[rows, a], self.lm_cov[rows, a]
            z = np.broadcast_to(rb[k], (len(rows), 2))
            zhat = predict_observation(mu[rows], m)
            gx, gm = jacobians(mu[rows], m)
            lcov = gx @ sigma[rows] @ np.swapaxes(gx, -1, -2) + gm @ mc @ np.swapaxes(gm, -1, -2) + self.q
            nu = z - zhat
            nu[:, 1] = wrap(nu[:, 1])
            self.logw[rows] += gauss_loglik(nu, lcov)
            mu[rows], sigma[rows] = proposal_update(mu[rows], sigma[rows], m, mc, z, self.q)
        self.logw += self._new_loglik * is_new.sum(axis=1)
        self.poses = self._sample(mu, sigma)
        # map update from the sampled poses
        seen = np.zeros(self.lm_count.shape, dtype=bool)
        for k in range(k_obs):
            rows = np.flatnonzero(assoc[:, k] >= 0)
            if len(rows):
                a = assoc[rows, k]
                z = np.broadcast_to(rb[k], (len(rows), 2))
                self.lm_mu[rows, a], self.lm_cov[rows, a] = ekf_update(
                    self.lm_mu[rows, a], self.lm_cov[rows, a], self.poses[rows], z, self.q)
                self.lm_count[rows, a] += 1
                seen[rows, a] = True
            rows = np.flatnonzero(is_new[:, k])
            if len(rows):
                self._add(rows, self.poses[rows], np.broadcast_to(rb[k], (len(rows), 2)))
                seen[rows, self.lm_next[rows] - 1] = True
        self._existence(cols, seen, ranges, angles, valid)
        return mu, sigma, k_obs, int((assoc[best] >= 0).sum())

    def update_observations(self, u: np.ndarray | None, observations: np.ndarray) -> UpdateInfo:
        """One FastSLAM 2.0 step from landmark observations alone (no scan, no grid): odometry
        increment ``u`` and observations (k, 2) of (range m, bearing rad). Landmarks in view
        (within ``landmarks.max_range`` and ±90°) that were not observed lose existence."""
        cfg = self.cfg
        obs = np.asarray(observations, float).reshape(-1, 2)
        if self.steps == 0:
            self._record()
            self._ensure_capacity(len(obs))
            for k in range(len(obs)):
                self._add(np.arange(cfg.particles), self.poses, np.broadcast_to(obs[k], (cfg.particles, 2)))
            return UpdateInfo(self.poses[0].copy(), False, len(obs), 0, float(cfg.particles), False)
        u = np.zeros(3) if u is None else np.asarray(u, float)
        n = cfg.particles
        pred = compose(self.poses, np.broadcast_to(u, (n, 3)))
        _, _, observed, associated = self._landmark_step(pred, self._motion_cov(u), None, None, None, obs)
        self._record()
        neff = n_eff(np.exp(self.logw - self.logw.max()))
        resampled = n > 1 and neff < cfg.resample_threshold * n
        if resampled:
            self._resample()
        return UpdateInfo(self.poses[self.best].copy(), False, observed, associated, neff, resampled)

    def _existence(self, cols: np.ndarray, seen: np.ndarray, ranges: np.ndarray | None,
                   angles: np.ndarray | None, valid: np.ndarray | None) -> None:
        """−1 to every live landmark in view, unoccluded and not observed; 0 removes it."""
        if len(cols) == 0 or (angles is not None and np.any(np.diff(angles) <= 0)):
            return  # (the beam look-up needs increasing angles)
        lm = self.lm_mu[:, cols]
        z = predict_observation(self.poses[:, None, :], lm)  # (N, C, 2)
        lo, hi = (-math.pi / 2, math.pi / 2) if angles is None else (float(angles.min()), float(angles.max()))
        margin = math.radians(3.0)
        in_fov = (z[..., 0] < self.cfg.landmarks.max_range) & (z[..., 1] > lo + margin) & (z[..., 1] < hi - margin)
        if angles is None:
            unoccluded = np.ones(in_fov.shape, dtype=bool)
        else:
            beam = np.clip(np.searchsorted(angles, z[..., 1]), 0, len(angles) - 1)
            measured = np.where(valid[beam], ranges[beam], np.inf)
            unoccluded = measured > z[..., 0] - 0.3
        miss = in_fov & unoccluded & (self.lm_count[:, cols] > 0) & ~seen[:, cols]
        cnt = self.lm_count[:, cols]
        cnt[miss] -= 1
        self.lm_count[:, cols] = cnt

    # ------------------------------------------------------------------ map
    def final_map(self, scans: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  particle: int | None = None) -> OccupancyGrid:
        """A ``map_grid`` rebuilt along the path of ``particle`` (default: the best) from ``scans``
        ((ranges, angles, valid) per step, in update order)."""
        path = self.path(particle)
        if len(scans) != len(path):
            raise ValueError(f"{len(scans)} scans for a path of {len(path)} poses")
        grid = OccupancyGrid(self.cfg.map_grid)
        for pose, (r, a, v) in zip(path, scans, strict=True):
            grid.integrate(pose, r, a, v)
        return grid
