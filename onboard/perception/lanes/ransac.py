"""RANSAC second-order fits and the paired fit with a shared centre of curvature (Algorithm 1).

Model: x = A·y² + B·y + C in top-view pixels (x across, y along the road), fitted to feature
points (x, y). The residual of a point is its horizontal distance |x − f(y)| (px).

``fit_polynomial_ransac`` draws all minimal subsets (3 points with distinct y) at once, solves
the 3×3 systems in one batch, scores every candidate against every point in one matrix, keeps
the candidate with most inliers and refits it by least squares on its inliers, recounting and
refitting while the consensus set grows.

Paired fit (Algorithm 1, steps 4–5 and 8–9). Two boundaries share a centre of curvature when
one is the other offset along its normal by a constant distance d: offset curves of a curve
have the same centres of curvature (the evolute), with radii differing by d. Parallelism is a
metric notion and the top view's pixels are not square, so the paired fit works in metres:
with X = x·xm, Y = y·ym the reference is X = g(Y) = a·Y² + b·Y + c (a = A·xm/ym²,
b = B·xm/ym, c = C·xm). The other boundary is parametrised by the reference's own Y and d:

    P(Y) = (g(Y), Y) + d · n(Y),    n(Y) = (1, −g'(Y)) / √(1 + g'(Y)²)

(n is the unit normal pointing towards +X, so d > 0 puts it right of the reference). For each
point of the other side its signed normal distance s to the reference curve is found (foot point
by Newton's method); a point lies on P within t metres exactly when |s − d| ≤ t. d is found
by one-dimensional consensus — every point's s is a minimal sample; the window of half-width
t holding most points wins — and refined as the mean s of its inliers (least squares). For
output P is resampled and refitted as x = A·y² + B·y + C in pixels (the offset of a parabola is
not exactly a parabola; over a lane's length the difference is far below a pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Coefficients = tuple[float, float, float]


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC parameters.

    iterations: number of minimal subsets drawn. inlier_threshold_px: maximum horizontal
    residual (top-view px) of an inlier. min_inliers: fewer inliers than this is no fit.
    seed: seed of the generator when none is passed. max_slope: validity bound, the largest
    |dx/dy| a candidate may have at the top or bottom of the fitted range (rejects
    near-horizontal curves through a few points). refine_other_side: after Algorithm 1 has
    chosen the pair, refit the non-reference side by least squares on the points near its
    parallel curve, while that gains inliers (see ``refine_fit``); False keeps the strictly
    parallel pair.
    """

    iterations: int = 100
    inlier_threshold_px: float = 20.0
    min_inliers: int = 40
    seed: int = 0
    max_slope: float = 1.0
    refine_other_side: bool = True

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError("RansacConfig: iterations must be at least 1")
        if self.inlier_threshold_px <= 0:
            raise ValueError("RansacConfig: inlier_threshold_px must be positive")
        if self.min_inliers < 3:
            raise ValueError("RansacConfig: min_inliers must be at least 3")
        if self.max_slope <= 0:
            raise ValueError("RansacConfig: max_slope must be positive")


class NoFitError(ValueError):
    """Too few points, or no candidate with enough inliers."""


def _check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be N×2 (x, y), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points must be finite")
    return pts


def least_squares_polynomial(points: np.ndarray) -> Coefficients:
    """Least-squares (A, B, C) of x = A·y² + B·y + C through N ≥ 3 points (x, y)."""
    pts = _check_points(points)
    if len(pts) < 3:
        raise NoFitError("least_squares_polynomial: need at least 3 points")
    y = pts[:, 1]
    scale = max(float(np.max(np.abs(y))), 1.0)  # condition the normal equations
    u = y / scale
    design = np.column_stack([u * u, u, np.ones_like(u)])
    (a, b, c), _, rank, _ = np.linalg.lstsq(design, pts[:, 0], rcond=None)
    if rank < 3:
        raise NoFitError("least_squares_polynomial: need points on at least 3 distinct rows")
    return (float(a / scale**2), float(b / scale), float(c))


def fit_polynomial_ransac(
    points: np.ndarray, config: RansacConfig, rng: np.random.Generator | None = None
) -> tuple[Coefficients, np.ndarray]:
    """RANSAC fit of x = A·y² + B·y + C to N×2 points (x, y) in px.

    Returns the coefficients refitted on the inliers and the inlier mask (bool, length N).
    Raises NoFitError when fewer than ``config.min_inliers`` points support the best candidate.
    """
    pts = _check_points(points)
    n = len(pts)
    if n < max(3, config.min_inliers):
        raise NoFitError(f"fit_polynomial_ransac: {n} points, need at least {max(3, config.min_inliers)}")
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    x, y = pts[:, 0], pts[:, 1]
    y_lo, y_hi = float(y.min()), float(y.max())
    scale = max(abs(y_lo), abs(y_hi), 1.0)
    u = y / scale

    # minimal subsets of 3 points; a subset with a repeated point or row is singular and dropped
    samples = rng.integers(0, n, size=(config.iterations, 3))
    us = u[samples]
    design = np.stack([us * us, us, np.ones_like(us)], axis=2)  # k×3×3
    det = np.linalg.det(design)
    spread = np.ptp(us, axis=1)
    valid = (np.abs(det) > 1e-9) & (spread > 1e-3)
    if not np.any(valid):
        raise NoFitError("fit_polynomial_ransac: every subset was degenerate (points on fewer than 3 rows)")
    design = design[valid]
    coeffs_u = np.linalg.solve(design, x[samples[valid]][:, :, None])[:, :, 0]  # k×3, in u
    a = coeffs_u[:, 0] / scale**2
    b = coeffs_u[:, 1] / scale
    # validity bound on the slope at both ends of the data
    slope_lo = np.abs(2 * a * y_lo + b)
    slope_hi = np.abs(2 * a * y_hi + b)
    plausible = (slope_lo <= config.max_slope) & (slope_hi <= config.max_slope)
    if not np.any(plausible):
        raise NoFitError("fit_polynomial_ransac: no candidate within the slope bound")
    coeffs_u = coeffs_u[plausible]
    # residuals of every point under every candidate: k×N
    predicted = coeffs_u[:, 0:1] * (u * u)[None, :] + coeffs_u[:, 1:2] * u[None, :] + coeffs_u[:, 2:3]
    inliers_all = np.abs(predicted - x[None, :]) <= config.inlier_threshold_px
    counts = inliers_all.sum(axis=1)
    best = int(np.argmax(counts))
    inliers = inliers_all[best]
    if counts[best] < config.min_inliers:
        raise NoFitError(f"fit_polynomial_ransac: best candidate has {counts[best]} inliers, need {config.min_inliers}")
    # least-squares refit on the inliers; recount and refit while the consensus grows
    coeffs = least_squares_polynomial(pts[inliers])
    for _ in range(5):
        refined = np.abs(polyval(coeffs, y) - x) <= config.inlier_threshold_px
        if refined.sum() < inliers.sum() or np.array_equal(refined, inliers):
            break
        inliers = refined
        coeffs = least_squares_polynomial(pts[inliers])
    return coeffs, inliers


def polyval(coeffs: Coefficients | np.ndarray, y: np.ndarray | float) -> np.ndarray:
    """x = A·y² + B·y + C."""
    a, b, c = coeffs
    y = np.asarray(y, dtype=np.float64)
    return a * y * y + b * y + c


def to_metric(coeffs_px: Coefficients, xm_per_px: float, ym_per_px: float) -> Coefficients:
    """(A, B, C) of x = A·y² + B·y + C in px → (a, b, c) of X = a·Y² + b·Y + c in metres."""
    a, b, c = coeffs_px
    return (a * xm_per_px / ym_per_px**2, b * xm_per_px / ym_per_px, c * xm_per_px)


def signed_normal_distance(coeffs_m: Coefficients, points_m: np.ndarray, newton_steps: int = 4) -> np.ndarray:
    """Signed distance (m) of points (X, Y) to the curve X = g(Y), positive on the +X side of it.

    The foot point t minimises (X − g(t))² + (Y − t)²; Newton's method from t = Y.
    """
    a, b, c = coeffs_m
    px, py = points_m[:, 0], points_m[:, 1]
    t = py.copy()
    for _ in range(newton_steps):
        g = a * t * t + b * t + c
        dg = 2 * a * t + b
        ex = px - g
        # derivative of the half squared distance, and of that
        f1 = -ex * dg - (py - t)
        f2 = dg * dg - ex * 2 * a + 1.0
        t = t - f1 / np.where(np.abs(f2) < 1e-12, 1e-12, f2)
    g = a * t * t + b * t + c
    dg = 2 * a * t + b
    norm = np.sqrt(1.0 + dg * dg)
    return ((px - g) - dg * (py - t)) / norm


def offset_curve_px(
    coeffs_px: Coefficients, offset_m: float, y_range_px: tuple[float, float], xm_per_px: float, ym_per_px: float
) -> Coefficients:
    """The curve at normal distance offset_m (m, + towards +x) from x = A·y² + B·y + C, refitted in px."""
    a, b, c = to_metric(coeffs_px, xm_per_px, ym_per_px)
    y_lo, y_hi = y_range_px
    t = np.linspace(y_lo * ym_per_px, y_hi * ym_per_px, 50)
    dg = 2 * a * t + b
    norm = np.sqrt(1.0 + dg * dg)
    xs = (a * t * t + b * t + c + offset_m / norm) / xm_per_px
    ys = (t - offset_m * dg / norm) / ym_per_px
    return least_squares_polynomial(np.column_stack([xs, ys]))


@dataclass(frozen=True)
class ParallelFit:
    """A boundary fitted parallel to a reference: its coefficients (px), inlier mask, and the offset d (m)."""

    coefficients: Coefficients
    inliers: np.ndarray
    offset_m: float


def fit_parallel(
    reference_px: Coefficients,
    points: np.ndarray,
    config: RansacConfig,
    xm_per_px: float,
    ym_per_px: float,
    offset_range_m: tuple[float, float],
    y_range_px: tuple[float, float],
) -> ParallelFit:
    """Fit the other boundary as the reference offset along its normal by a constant d (m).

    offset_range_m: allowed (min, max) of d, e.g. (2.5, 5.0) for a right boundary and
    (−5.0, −2.5) for a left one. y_range_px: rows (top-view px) over which the output is refitted.
    """
    pts = _check_points(points)
    if len(pts) < config.min_inliers:
        raise NoFitError(f"fit_parallel: {len(pts)} points, need at least {config.min_inliers}")
    lo, hi = offset_range_m
    if not lo < hi:
        raise ValueError(f"fit_parallel: empty offset range {offset_range_m}")
    ref_m = to_metric(reference_px, xm_per_px, ym_per_px)
    s = signed_normal_distance(ref_m, pts * np.array([xm_per_px, ym_per_px]))
    threshold_m = config.inlier_threshold_px * xm_per_px
    # 1-D consensus: each s is a candidate d; count points within ±threshold of it
    order = np.sort(s)
    candidates = order[(order >= lo) & (order <= hi)]
    if len(candidates) == 0:
        raise NoFitError("fit_parallel: no point at a plausible offset from the reference")
    counts = np.searchsorted(order, candidates + threshold_m, side="right") - np.searchsorted(
        order, candidates - threshold_m, side="left"
    )
    best = int(np.argmax(counts))
    d = float(candidates[best])
    inliers = np.abs(s - d) <= threshold_m
    d = float(np.clip(np.mean(s[inliers]), lo, hi))
    inliers = np.abs(s - d) <= threshold_m
    if inliers.sum() < config.min_inliers:
        raise NoFitError(f"fit_parallel: {inliers.sum()} inliers at d = {d:.2f} m, need {config.min_inliers}")
    coeffs = offset_curve_px(reference_px, d, y_range_px, xm_per_px, ym_per_px)
    return ParallelFit(coefficients=coeffs, inliers=inliers, offset_m=d)


def refine_fit(
    coeffs: Coefficients, points: np.ndarray, threshold_px: float, rounds: int = 3
) -> tuple[Coefficients, np.ndarray]:
    """Least-squares refit on the points within 2·threshold of the curve, kept while inliers (within threshold) grow.

    A fixed homography makes real boundaries only nearly parallel in the top view (the camera
    pitches with the road); this lets the non-reference side follow its own markings once the
    parallel fit has found them. Returns the coefficients and the inlier mask (horizontal residual).
    """
    pts = _check_points(points)
    x, y = pts[:, 0], pts[:, 1]
    current = coeffs
    inliers = np.abs(polyval(current, y) - x) <= threshold_px
    for _ in range(rounds):
        band = np.abs(polyval(current, y) - x) <= 2.0 * threshold_px
        try:
            candidate = least_squares_polynomial(pts[band])
        except NoFitError:
            break
        candidate_inliers = np.abs(polyval(candidate, y) - x) <= threshold_px
        if candidate_inliers.sum() <= inliers.sum():
            break
        current, inliers = candidate, candidate_inliers
    return current, inliers


@dataclass(frozen=True)
class PairedFit:
    """Result of Algorithm 1: both boundaries (px), their inlier masks, the reference side and lane width (m)."""

    left: Coefficients
    right: Coefficients
    left_inliers: np.ndarray
    right_inliers: np.ndarray
    reference: str
    width_m: float

    @property
    def total_inliers(self) -> int:
        return int(self.left_inliers.sum() + self.right_inliers.sum())


def fit_lane_pair(
    left_points: np.ndarray,
    right_points: np.ndarray,
    config: RansacConfig,
    xm_per_px: float,
    ym_per_px: float,
    width_range_m: tuple[float, float] = (2.5, 5.0),
    y_range_px: tuple[float, float] = (0.0, 720.0),
    rng: np.random.Generator | None = None,
) -> PairedFit:
    """Algorithm 1: RANSAC-fit one side, fit the other parallel to it; both ways; keep the pair with more inliers.

    width_m of the result is the normal offset d of the parallel fit (m). With
    ``config.refine_other_side`` the chosen pair's non-reference side is then refined
    (``refine_fit``). Raises NoFitError when neither side yields a pair.
    """
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    lo, hi = width_range_m
    pairs: list[PairedFit] = []
    failures: list[str] = []
    for reference, ref_pts, other_pts, offsets in (
        ("left", left_points, right_points, (lo, hi)),
        ("right", right_points, left_points, (-hi, -lo)),
    ):
        try:
            ref_coeffs, ref_inliers = fit_polynomial_ransac(ref_pts, config, rng)
            other = fit_parallel(ref_coeffs, other_pts, config, xm_per_px, ym_per_px, offsets, y_range_px)
        except NoFitError as exc:
            failures.append(f"{reference} as reference: {exc}")
            continue
        if reference == "left":
            pairs.append(PairedFit(ref_coeffs, other.coefficients, ref_inliers, other.inliers, "left", other.offset_m))
        else:
            pairs.append(
                PairedFit(other.coefficients, ref_coeffs, other.inliers, ref_inliers, "right", -other.offset_m)
            )
    if not pairs:
        raise NoFitError("; ".join(failures))
    best = max(pairs, key=lambda p: p.total_inliers)
    if not config.refine_other_side:
        return best
    if best.reference == "left":
        coeffs, inliers = refine_fit(best.right, _check_points(right_points), config.inlier_threshold_px)
        refined = PairedFit(best.left, coeffs, best.left_inliers, inliers, "left", best.width_m)
    else:
        coeffs, inliers = refine_fit(best.left, _check_points(left_points), config.inlier_threshold_px)
        refined = PairedFit(coeffs, best.right, inliers, best.right_inliers, "right", best.width_m)
    return refined
