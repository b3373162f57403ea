"""The RANSAC lane method: undistort → resize → ROI → top view → Sobel features → RANSAC pair fit.

Per frame: undistort with the camera calibration (if given) at the input size, resize to the
1280×720 working frame, warp the region of interest to the top view, build the Sobel feature
mask on the grayscale and HLS-saturation images (features.py), split the points left/right of
the top view's centre, fit both boundaries with Algorithm 1 (ransac.py), compute curvature and
offset (curvature.py), back-project the boundaries and score a confidence.

The feature mask is computed on a top view sampled at ``feature_scale`` of the configured
top-view size (the homography is composed with the scaling, so nothing is warped twice); the
feature points are scaled back, so every coefficient is in the configured top-view pixels.

Neighbouring boundaries (``find_neighbours``) come from a second, wider top view (two lane
widths either side of the centre, at half the horizontal scale): its feature points beyond the
ego boundaries are fitted parallel to the nearer ego boundary at one lane width's distance.

Stages timed (``LaneFrame.timings_ms``): undistort_resize_top_view (one remap, see
``fused_remap``; or undistort, resize, roi_top_view as separate stages), features, split,
ransac_fit, geometry (curvature, offset, back-projection, confidence), neighbours, total.

``python -m onboard.perception.lanes.ransac_method --bench`` prints per-stage latencies.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from onboard.perception.lanes.calibration import CameraCalibration, Undistorter, load_camera
from onboard.perception.lanes.curvature import lane_width_m, lateral_offset_m, radius_of_curvature_m
from onboard.perception.lanes.drawing import draw_lane_frame
from onboard.perception.lanes.features import FeatureConfig, feature_mask
from onboard.perception.lanes.ransac import (
    Coefficients,
    NoFitError,
    PairedFit,
    RansacConfig,
    fit_lane_pair,
    fit_parallel,
    fit_polynomial_ransac,
    refine_fit,
)
from onboard.perception.lanes.topview import CAMERA_PROFILES, TopView, TopViewConfig
from onboard.perception.lanes.types import WORK_HEIGHT, WORK_WIDTH, LaneBoundary, LaneFrame


@dataclass(frozen=True)
class RansacLaneConfig:
    """Configuration of the RANSAC lane method.

    features / ransac: the nested stage configurations (widths and thresholds in top-view px).
    feature_scale: sampling of the top view the features are computed on (0.5 = half size).
    roi_margin_px: top-view px the region of interest extends beyond the trapezoid on each side.
    lane_width_range_m: plausible lane widths (m); pairs outside are rejected.
    nominal_lane_width_m: the width the confidence is centred on; lane_width_tolerance_m its spread.
    expected_inliers: inliers (both sides together) at which the support term of the confidence saturates.
    find_neighbours: also look for the boundaries one lane further out on each side.
    fused_remap: undistort, resize and warp in one remap of the raw frame (same result, a fraction
        of the time); False runs them as separate stages.
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    feature_scale: float = 0.5
    roi_margin_px: float = 250.0
    lane_width_range_m: tuple[float, float] = (2.7, 4.8)
    nominal_lane_width_m: float = 3.7
    lane_width_tolerance_m: float = 0.6
    expected_inliers: int = 600
    find_neighbours: bool = True
    fused_remap: bool = True

    def __post_init__(self) -> None:
        if not 0.1 <= self.feature_scale <= 1.0:
            raise ValueError("RansacLaneConfig: feature_scale must be in [0.1, 1]")
        lo, hi = self.lane_width_range_m
        if not 0 < lo < hi:
            raise ValueError("RansacLaneConfig: lane_width_range_m must be (min, max) with 0 < min < max")
        if self.roi_margin_px < 0 or self.lane_width_tolerance_m <= 0 or self.expected_inliers < 1:
            raise ValueError("RansacLaneConfig: roi_margin_px ≥ 0, lane_width_tolerance_m > 0, expected_inliers ≥ 1")


class _FeatureView:
    """A top view resampled by an axis-aligned affine map A (view px = A · top-view px).

    ``sample`` reads the view straight from a raw input frame with one remap whose table composes
    the inverse homography, the resize to 1280×720 and (with a calibration) the lens distortion,
    so the full-frame undistortion and resize are never materialised.
    """

    def __init__(
        self,
        topview: TopView,
        scale: tuple[float, float],
        centre_x: float,
        size: tuple[int, int],
        calibration: CameraCalibration | None,
    ):
        self.size = size
        self.topview = topview
        self.calibration = calibration
        self.scale = np.array(scale, dtype=float)
        self.shift = np.array([size[0] / 2.0 - centre_x * scale[0], 0.0])
        affine = np.array([[scale[0], 0.0, self.shift[0]], [0.0, scale[1], 0.0], [0.0, 0.0, 1.0]])
        self.matrix = affine @ topview.to_top_matrix
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def warp(self, work_image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """The view of a working frame (undistorted, 1280×720)."""
        return cv2.warpPerspective(work_image, self.matrix, self.size, flags=interpolation)

    def to_top(self, points_view: np.ndarray) -> np.ndarray:
        return (points_view - self.shift) / self.scale

    def sample(self, raw_image: np.ndarray) -> np.ndarray:
        """The view of a raw input frame (any size, distorted as recorded)."""
        size = (raw_image.shape[1], raw_image.shape[0])
        maps = self._maps.get(size)
        if maps is None:
            maps = self._maps[size] = self._source_maps(size)
        return cv2.remap(raw_image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def _source_maps(self, input_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        view = np.column_stack([u.ravel(), v.ravel()])
        work = self.topview.to_image(self.to_top(view))
        # working frame → input frame (cv2.resize maps pixel centres)
        sx, sy = input_size[0] / WORK_WIDTH, input_size[1] / WORK_HEIGHT
        src = np.column_stack([(work[:, 0] + 0.5) * sx - 0.5, (work[:, 1] + 0.5) * sy - 0.5])
        if self.calibration is not None:
            cal = self.calibration
            matrix = cal.camera_matrix.copy()
            matrix[0] *= input_size[0] / cal.image_size[0]
            matrix[1] *= input_size[1] / cal.image_size[1]
            # undistorted px (new camera matrix = K, as Undistorter) → normalised → distorted px
            xn = (src[:, 0] - matrix[0, 2]) / matrix[0, 0]
            yn = (src[:, 1] - matrix[1, 2]) / matrix[1, 1]
            normalised = np.column_stack([xn, yn, np.ones(len(src))])
            projected, _ = cv2.projectPoints(
                normalised.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), matrix, cal.distortion_coefficients
            )
            src = projected.reshape(-1, 2)
        table = src.reshape(h, w, 2).astype(np.float32)
        return cv2.convertMaps(table, None, cv2.CV_16SC2)


class RansacLaneDetector:
    """Lane detector of the paper's RANSAC method (implements the LaneDetector protocol)."""

    name = "ransac"

    def __init__(
        self,
        config: RansacLaneConfig | None = None,
        topview: TopViewConfig | None = None,
        calibration: CameraCalibration | None = None,
    ) -> None:
        self.config = config or RansacLaneConfig()
        self.topview = TopView(topview or CAMERA_PROFILES["udacity"])
        self.calibration = calibration
        self._undistorters: dict[tuple[int, int], Undistorter] = {}
        tv = self.topview.config
        dst = np.asarray(tv.dst, dtype=float)
        self.centre_x = float(0.5 * (dst[0, 0] + dst[1, 0]))
        self.lane_px = tv.lane_width_px
        self.vehicle_x = float(self.topview.to_top(np.array([[WORK_WIDTH / 2.0, WORK_HEIGHT - 1.0]]))[0, 0])
        self.bottom_y = float(tv.size[1])
        self.feature_bottom_y = min(self.topview.top_y_of_image_row(tv.roi_bottom_y), self.bottom_y)
        s = self.config.feature_scale
        size = (round(tv.size[0] * s), round(tv.size[1] * s))
        self._ego = _FeatureView(self.topview, (s, s), self.centre_x, size, calibration)
        self._ego_roi = self._roi_in(self._ego, self.config.roi_margin_px)
        self._ego_features = self._scaled_features(s)
        # the wide view: half the scale, centred, ±2 lane widths
        self._wide = _FeatureView(self.topview, (s / 2.0, s / 2.0), self.centre_x, (size[0], size[1] // 2), calibration)
        self._wide_roi = self._roi_in(self._wide, 1.5 * self.lane_px)
        self._wide_features = self._scaled_features(s / 2.0)

    # -- set-up helpers -------------------------------------------------------------------
    def _scaled_features(self, scale_x: float) -> FeatureConfig:
        f = self.config.features
        lo = max(1, round(f.min_marking_width_px * scale_x))
        hi = max(lo + 1, round(f.max_marking_width_px * scale_x))
        return replace(f, min_marking_width_px=lo, max_marking_width_px=hi)

    def _roi_in(self, view: _FeatureView, margin_px: float) -> np.ndarray:
        """ROI of the view: the widened trapezoid cut at the hood, inside the frame, eroded off its border."""
        roi = self.topview.roi_mask(margin_px)
        inside = view.warp(roi, cv2.INTER_NEAREST)
        return cv2.erode(inside, np.ones((5, 5), np.uint8))

    # -- stages ---------------------------------------------------------------------------
    def working_frame(self, image_rgb: np.ndarray) -> np.ndarray:
        """Undistorted (when calibrated), resized 1280×720 RGB frame."""
        _check_image(image_rgb)
        image = self._undistort(image_rgb)
        if image.shape[:2] != (WORK_HEIGHT, WORK_WIDTH):
            image = cv2.resize(image, (WORK_WIDTH, WORK_HEIGHT), interpolation=cv2.INTER_AREA)
        return image

    def _undistort(self, image: np.ndarray) -> np.ndarray:
        if self.calibration is None:
            return image
        size = (image.shape[1], image.shape[0])
        undistorter = self._undistorters.get(size)
        if undistorter is None:
            undistorter = self._undistorters[size] = Undistorter(self.calibration, size)
        return undistorter(image)

    def _points(self, view: _FeatureView, image: np.ndarray, roi: np.ndarray, features: FeatureConfig) -> np.ndarray:
        """Feature points (top-view px) of a view; image is the raw frame (fused remap) or the working frame."""
        top = view.sample(image) if self.config.fused_remap else view.warp(image)
        mask = feature_mask(top, features, roi)
        found = cv2.findNonZero(mask)
        if found is None:
            return np.zeros((0, 2))
        return view.to_top(found.reshape(-1, 2).astype(np.float64))

    def detect(self, image_rgb: np.ndarray) -> LaneFrame:
        """Lane boundaries, curvature, offset and confidence of one RGB frame (any size)."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        _check_image(image_rgb)
        if self.config.fused_remap:
            image = image_rgb
            top = self._ego.sample(image_rgb)
            t3 = time.perf_counter()
            timings["undistort_resize_top_view"] = (t3 - t0) * 1e3
        else:
            image = self._undistort(image_rgb)
            t1 = time.perf_counter()
            timings["undistort"] = (t1 - t0) * 1e3
            if image.shape[:2] != (WORK_HEIGHT, WORK_WIDTH):
                image = cv2.resize(image, (WORK_WIDTH, WORK_HEIGHT), interpolation=cv2.INTER_AREA)
            t2 = time.perf_counter()
            timings["resize"] = (t2 - t1) * 1e3
            top = self._ego.warp(image)
            t3 = time.perf_counter()
            timings["roi_top_view"] = (t3 - t2) * 1e3
        mask = feature_mask(top, self._ego_features, self._ego_roi)
        found = cv2.findNonZero(mask)
        points = np.zeros((0, 2)) if found is None else self._ego.to_top(found.reshape(-1, 2).astype(np.float64))
        t4 = time.perf_counter()
        timings["features"] = (t4 - t3) * 1e3
        left_pts, right_pts = _split(points, self.centre_x, self.config.features.max_points_per_side)
        t5 = time.perf_counter()
        timings["split"] = (t5 - t4) * 1e3
        rng = np.random.default_rng(self.config.ransac.seed)
        tv = self.topview.config
        try:
            pair: PairedFit | None = fit_lane_pair(
                left_pts,
                right_pts,
                self.config.ransac,
                tv.xm_per_px,
                tv.ym_per_px,
                self.config.lane_width_range_m,
                (0.0, self.feature_bottom_y),
                rng,
            )
        except NoFitError:
            pair = None
        t6 = time.perf_counter()
        timings["ransac_fit"] = (t6 - t5) * 1e3

        if pair is None:
            frame = self._single_side(left_pts, right_pts, rng, timings)
            timings["geometry"] = (time.perf_counter() - t6) * 1e3
            timings["total"] = (time.perf_counter() - t0) * 1e3
            return frame

        left = self._boundary(pair.left, int(pair.left_inliers.sum()), len(left_pts))
        right = self._boundary(pair.right, int(pair.right_inliers.sum()), len(right_pts))
        y = self.bottom_y
        radius = _mean_radius(
            radius_of_curvature_m(pair.left, y, tv.xm_per_px, tv.ym_per_px),
            radius_of_curvature_m(pair.right, y, tv.xm_per_px, tv.ym_per_px),
        )
        offset = lateral_offset_m(pair.left, pair.right, y, self.vehicle_x, tv.xm_per_px)
        width = lane_width_m(pair.left, pair.right, y, tv.xm_per_px)
        confidence = self._confidence(left, right, width)
        t7 = time.perf_counter()
        timings["geometry"] = (t7 - t6) * 1e3
        neighbours: tuple[LaneBoundary, ...] = ()
        if self.config.find_neighbours:
            neighbours = self._neighbours(image, pair, rng)
            timings["neighbours"] = (time.perf_counter() - t7) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return LaneFrame(
            left=left,
            right=right,
            radius_m=radius,
            offset_m=offset,
            confidence=confidence,
            timings_ms=timings,
            neighbours=neighbours,
        )

    def _single_side(
        self, left_pts: np.ndarray, right_pts: np.ndarray, rng: np.random.Generator, timings: dict[str, float]
    ) -> LaneFrame:
        """No pair: report whichever side fits alone (no offset; confidence halved), or nothing."""
        tv = self.topview.config
        sides: dict[str, LaneBoundary | None] = {"left": None, "right": None}
        for name, pts in (("left", left_pts), ("right", right_pts)):
            try:
                coeffs, inliers = fit_polynomial_ransac(pts, self.config.ransac, rng)
            except NoFitError:
                continue
            sides[name] = self._boundary(coeffs, int(inliers.sum()), len(pts))
        found = [b for b in sides.values() if b is not None]
        if len(found) != 1:  # none, or two that are no plausible lane
            return LaneFrame(left=None, right=None, radius_m=None, offset_m=None, confidence=0.0, timings_ms=timings)
        only = found[0]
        radius = radius_of_curvature_m(only.coefficients, self.bottom_y, tv.xm_per_px, tv.ym_per_px)
        count_term = min(1.0, 2 * only.inliers / self.config.expected_inliers)
        confidence = 0.25 * (count_term + only.support)
        return LaneFrame(
            left=sides["left"],
            right=sides["right"],
            radius_m=radius,
            offset_m=None,
            confidence=float(confidence),
            timings_ms=timings,
        )

    def _boundary(self, coeffs: Coefficients, inliers: int, points: int) -> LaneBoundary:
        image_points = self.topview.boundary_image_points(coeffs, (self.topview.far_y, self.bottom_y), count=96)
        inside = (image_points[:, 0] >= 0) & (image_points[:, 0] <= WORK_WIDTH - 1)
        return LaneBoundary(
            coefficients=tuple(float(v) for v in coeffs),  # type: ignore[arg-type]
            image_points=image_points[inside],
            inliers=inliers,
            support=inliers / points if points else 0.0,
        )

    def _confidence(self, left: LaneBoundary, right: LaneBoundary, width_m: float) -> float:
        """Inlier support (count and fraction, both sides) times the plausibility of the lane width."""
        cfg = self.config
        count_term = min(1.0, (left.inliers + right.inliers) / cfg.expected_inliers)
        support_term = 0.5 * (left.support + right.support)
        width_term = math.exp(-(((width_m - cfg.nominal_lane_width_m) / cfg.lane_width_tolerance_m) ** 2))
        return float(np.clip(width_term * (0.5 * count_term + 0.5 * support_term), 0.0, 1.0))

    def _neighbours(self, image: np.ndarray, pair: PairedFit, rng: np.random.Generator) -> tuple[LaneBoundary, ...]:
        """Boundaries one lane width beyond the ego ones, fitted parallel to them in the wide view."""
        tv = self.topview.config
        points = self._points(self._wide, image, self._wide_roi, self._wide_features)
        if len(points) == 0:
            return ()
        ys = points[:, 1]
        left_x = pair.left[0] * ys**2 + pair.left[1] * ys + pair.left[2]
        right_x = pair.right[0] * ys**2 + pair.right[1] * ys + pair.right[2]
        gap = 0.5 * self.lane_px
        limit = self.config.features.max_points_per_side
        found: list[LaneBoundary] = []
        lo, hi = self.config.lane_width_range_m
        for ref, select, offsets in (
            (pair.left, points[:, 0] < left_x - gap, (-hi, -lo)),
            (pair.right, points[:, 0] > right_x + gap, (lo, hi)),
        ):
            candidates = _limit(points[select], limit)
            try:
                fit = fit_parallel(
                    ref,
                    candidates,
                    self.config.ransac,
                    tv.xm_per_px,
                    tv.ym_per_px,
                    offsets,
                    (0.0, self.feature_bottom_y),
                )
            except NoFitError:
                continue
            coeffs, inliers = fit.coefficients, fit.inliers
            if self.config.ransac.refine_other_side:
                coeffs, inliers = refine_fit(coeffs, candidates, self.config.ransac.inlier_threshold_px)
            boundary = self._boundary(coeffs, int(inliers.sum()), len(candidates))
            if len(boundary.image_points) >= 2:
                found.append(boundary)
        return tuple(found)

    # -- drawing --------------------------------------------------------------------------
    def draw(self, image_rgb: np.ndarray, frame: LaneFrame) -> np.ndarray:
        """Working frame with the lane area (green, semi-transparent), the boundaries and the figures."""
        return draw_lane_frame(self.working_frame(image_rgb), frame, self.topview, self.bottom_y)


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        shape = getattr(image, "shape", None)
        raise ValueError(f"expected an H×W×3 uint8 RGB image, got {shape} {getattr(image, 'dtype', type(image))}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ValueError(f"image too small: {image.shape}")


def _limit(points: np.ndarray, max_points: int) -> np.ndarray:
    if len(points) <= max_points:
        return points
    return points[np.linspace(0, len(points) - 1, max_points).astype(np.intp)]


def _split(points: np.ndarray, split_x: float, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    left = points[:, 0] < split_x
    return _limit(points[left], max_points), _limit(points[~left], max_points)


def _mean_radius(a: float, b: float) -> float:
    """Mean of the two sides' radii, taken as the mean curvature (so one straight side does not give inf)."""
    curvature = 0.5 * ((0.0 if math.isinf(a) else 1.0 / a) + (0.0 if math.isinf(b) else 1.0 / b))
    return math.inf if curvature == 0.0 else 1.0 / curvature


# -- benchmark ------------------------------------------------------------------------------
def _percentiles(values: list[float]) -> tuple[float, float, float]:
    arr = np.asarray(values)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 95)), float(np.percentile(arr, 99))


def bench(frames: list[np.ndarray], detector: RansacLaneDetector, repeat: int) -> dict[str, tuple[float, float, float]]:
    """Per-stage p50/p95/p99 (ms) of ``detector`` over ``frames`` × ``repeat`` (after one warm-up pass)."""
    for frame in frames:
        detector.detect(frame)
    stages: dict[str, list[float]] = {}
    wall: list[float] = []
    for _ in range(repeat):
        for frame in frames:
            t = time.perf_counter()
            result = detector.detect(frame)
            wall.append((time.perf_counter() - t) * 1e3)
            for name, ms in result.timings_ms.items():
                stages.setdefault(name, []).append(ms)
    out = {name: _percentiles(v) for name, v in stages.items()}
    out["wall"] = _percentiles(wall)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="RANSAC lane method: per-frame results or a latency benchmark")
    parser.add_argument("--frames", type=Path, default=Path("../shared/data/lanes/highway_frames/test_images"))
    parser.add_argument("--camera", default="udacity", choices=sorted(CAMERA_PROFILES))
    parser.add_argument("--bench", action="store_true", help="print per-stage p50/p95/p99 latencies")
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--no-neighbours", action="store_true", help="skip the neighbouring boundaries")
    parser.add_argument("--staged", action="store_true", help="undistort, resize and warp as separate stages")
    args = parser.parse_args(argv)
    paths = sorted(p for p in args.frames.iterdir() if p.suffix.lower() in {".jpg", ".png"})
    if not paths:
        parser.error(f"no .jpg/.png frames in {args.frames}")
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    calibration = load_camera(args.camera) if args.camera == "udacity" else None
    config = RansacLaneConfig(find_neighbours=not args.no_neighbours, fused_remap=not args.staged)
    detector = RansacLaneDetector(config, CAMERA_PROFILES[args.camera], calibration)
    if args.bench:
        stats = bench(frames, detector, args.repeat)
        print(f"{len(frames)} frames × {args.repeat}, {cv2.getNumThreads()} OpenCV threads, camera {args.camera}")
        print(f"{'stage':<28}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}")
        for name, (p50, p95, p99) in stats.items():
            print(f"{name:<28}{p50:9.2f}{p95:9.2f}{p99:9.2f}")
        p50 = stats["wall"][0]
        print(f"frames/s at p50: {1000.0 / p50:.1f}")
        return 0
    for path, frame in zip(paths, frames, strict=True):
        result = detector.detect(frame)
        radius = "-" if result.radius_m is None else f"{result.radius_m:.0f}"
        offset = "-" if result.offset_m is None else f"{result.offset_m:+.2f}"
        print(
            f"{path.name}: found={result.found} radius_m={radius} offset_m={offset} "
            f"confidence={result.confidence:.2f} neighbours={len(result.neighbours)} "
            f"total_ms={result.timings_ms['total']:.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
