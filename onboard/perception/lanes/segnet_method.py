"""The SegNet lane method: lane-marking SegNet → threshold → ROI → top view → sliding windows → fits.

Per frame: the frame is resized to the network's input and undistorted there (with a calibration;
the same mapping as undistorting the full frame, then resizing it); the manifest model
``segnet_lanes`` gives each pixel's lane-marking probability at its input size; the probability
is resized to the 1280×720 working frame and thresholded into a binary image, masked with the
region of interest (the camera profile's trapezoid widened, cut above the bonnet) and warped to the
top view. The histogram of the bottom half gives the two boundaries' base points, 40 px sliding
windows collect their pixels and second-order fits x = A·y² + B·y + C describe them; curvature
and offset come from ``curvature``; the fits are back-projected into the working frame.

Neighbouring boundaries: the top view is warped with a margin of ``neighbour_margin_lanes`` lane
widths on either side; windows follow each ego fit shifted by one lane width (a neighbouring line
often leaves the frame beside the vehicle, so it has no histogram peak at the bottom), re-centred
on the pixels they find, and a fit is kept when it runs parallel to the ego boundary.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from onboard.perception.lanes.calibration import CameraCalibration, Undistorter
from onboard.perception.lanes.curvature import lane_width_m, lateral_offset_m, radius_of_curvature_m
from onboard.perception.lanes.drawing import draw_lane_frame
from onboard.perception.lanes.sliding_windows import (
    BoundaryPixels,
    SlidingWindowConfig,
    climb_windows,
    fit_boundary,
    histogram_peak,
    mask_points,
    window_bounds,
)
from onboard.perception.lanes.topview import CAMERA_PROFILES, TopView, TopViewConfig
from onboard.perception.lanes.types import WORK_HEIGHT, WORK_WIDTH, LaneBoundary, LaneFrame
from onboard.perception.segmenter import Segmenter
from onboard.runtime.models import LoadedModel, ModelError

LANE_CLASS = "lane_marking"


@dataclass(frozen=True)
class SegnetLaneConfig:
    """Settings of the SegNet lane method.

    threshold: lane-marking probability above which a pixel is a marking (0..1).
    windows: the sliding-window search (window width in top-view px).
    neighbours: also search the neighbouring lanes' boundaries.
    neighbour_margin_lanes: top-view margin on either side, in lane widths, for that search.
    neighbour_min_windows: windows with pixels a neighbouring boundary needs.
    neighbour_spacing_lanes: range of its distance from the ego boundary of its side (lane widths)
        over its whole length; neighbour_max_spread_lanes: how much that distance may vary (so it
        runs parallel to the ego boundary).
    lane_width_range_m: plausible ego-lane width (m) at the bottom row; outside it the side with
        fewer pixels is dropped.
    nominal_lane_width_m: lane width assumed by the confidence's width term (m).
    """

    threshold: float = 0.5
    windows: SlidingWindowConfig = field(default_factory=SlidingWindowConfig)
    neighbours: bool = True
    neighbour_margin_lanes: float = 0.75
    neighbour_min_windows: int = 3
    neighbour_spacing_lanes: tuple[float, float] = (0.6, 1.5)
    neighbour_max_spread_lanes: float = 0.3
    lane_width_range_m: tuple[float, float] = (2.4, 5.0)
    nominal_lane_width_m: float = 3.7

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"SegnetLaneConfig: threshold must be in (0, 1), got {self.threshold}")
        if self.neighbour_margin_lanes < 0 or self.neighbour_min_windows < 1:
            raise ValueError("SegnetLaneConfig: neighbour_margin_lanes >= 0 and neighbour_min_windows >= 1 required")
        lo, hi = self.lane_width_range_m
        if not 0 < lo < hi:
            raise ValueError(f"SegnetLaneConfig: lane_width_range_m must be increasing and positive, got "
                             f"{self.lane_width_range_m}")


def _padded_topview(config: TopViewConfig, margin_px: int) -> TopViewConfig:
    """The same homography shifted right by ``margin_px`` into a top view wider by 2·margin."""
    dst = tuple((x + margin_px, y) for x, y in config.dst)
    return replace(config, dst=dst, size=(config.size[0] + 2 * margin_px, config.size[1]))  # type: ignore[arg-type]


class SegnetLaneDetector:
    """Lane detector of the SegNet method (implements the LaneDetector protocol)."""

    name = "segnet"

    def __init__(self, model: LoadedModel, config: SegnetLaneConfig | None = None,
                 topview: TopViewConfig | None = None, calibration: CameraCalibration | None = None) -> None:
        self.config = config or SegnetLaneConfig()
        self.segmenter = Segmenter(model)
        if LANE_CLASS not in self.segmenter.class_names:
            raise ModelError(f"model '{model.entry.name}' has no '{LANE_CLASS}' class "
                             f"(classes: {', '.join(self.segmenter.class_names)})")
        self.lane_channel = self.segmenter.class_names.index(LANE_CLASS)
        self.topview = TopView(topview or CAMERA_PROFILES["udacity"])
        self.calibration = calibration
        self._undistorters: dict[tuple[int, int], Undistorter] = {}
        tv = self.topview.config
        self.lane_px = tv.lane_width_px
        self.margin_px = round(self.config.neighbour_margin_lanes * self.lane_px) if self.config.neighbours else 0
        self.search_view = TopView(_padded_topview(tv, self.margin_px))
        self.bottom_y = float(tv.size[1])
        self.vehicle_x = float(self.topview.to_top(np.array([[WORK_WIDTH / 2.0, WORK_HEIGHT - 1.0]]))[0, 0])
        self.roi = self.topview.roi_mask(self.margin_px + 0.5 * self.lane_px)
        self._threshold_u8 = round(self.config.threshold * 255)

    # -- stages ---------------------------------------------------------------------------
    def working_frame(self, image_rgb: np.ndarray) -> np.ndarray:
        """Undistorted (when calibrated), resized 1280×720 RGB frame."""
        _check_image(image_rgb)
        image = image_rgb
        if self.calibration is not None:
            size = (image.shape[1], image.shape[0])
            undistorter = self._undistorters.get(size)
            if undistorter is None:
                undistorter = self._undistorters[size] = Undistorter(self.calibration, size)
            image = undistorter(image)
        if image.shape[:2] != (WORK_HEIGHT, WORK_WIDTH):
            image = cv2.resize(image, (WORK_WIDTH, WORK_HEIGHT), interpolation=cv2.INTER_AREA)
        return image

    def network_input(self, image_rgb: np.ndarray) -> np.ndarray:
        """The model's input for a raw frame: resized (area) straight to the input size, undistorted there.

        Undistorting the small image with the calibration scaled to it is the same mapping as
        undistorting the full frame and then resizing it, at a sixteenth of the cost.
        """
        _check_image(image_rgb)
        spec = self.segmenter.spec
        size = (spec.input_width, spec.input_height)
        small = image_rgb
        if image_rgb.shape[:2] != (spec.input_height, spec.input_width):
            small = cv2.resize(image_rgb, size, interpolation=cv2.INTER_AREA)  # the manifest's preprocessing
        if self.calibration is not None:
            undistorter = self._undistorters.get(size)
            if undistorter is None:
                undistorter = self._undistorters[size] = Undistorter(self.calibration, size)
            small = undistorter(small)
        return self.segmenter.preprocess(small)

    def lane_probability(self, image_rgb: np.ndarray, timings: dict[str, float] | None = None) -> np.ndarray:
        """Lane-marking probability of a raw frame at the model's input size (float32 h×w)."""
        t0 = time.perf_counter()
        network_input = self.network_input(image_rgb)
        t1 = time.perf_counter()
        probabilities = self.segmenter.infer(network_input)
        t2 = time.perf_counter()
        if timings is not None:
            timings["preprocess"] = 1e3 * (t1 - t0)
            timings["inference"] = 1e3 * (t2 - t1)
        return probabilities[self.lane_channel]

    def binary_image(self, probability: np.ndarray) -> np.ndarray:
        """Thresholded lane mask at the working size (uint8, 255 = marking), not yet masked by the ROI."""
        scaled = np.clip(probability * 255.0 + 0.5, 0, 255).astype(np.uint8)
        if scaled.shape != (WORK_HEIGHT, WORK_WIDTH):
            scaled = cv2.resize(scaled, (WORK_WIDTH, WORK_HEIGHT), interpolation=cv2.INTER_LINEAR)
        _, binary = cv2.threshold(scaled, self._threshold_u8, 255, cv2.THRESH_BINARY)
        return binary

    def detect(self, image_rgb: np.ndarray) -> LaneFrame:
        timings: dict[str, float] = {}
        probability = self.lane_probability(image_rgb, timings)
        t = time.perf_counter()
        binary = self.binary_image(probability)
        timings["threshold"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        binary = cv2.bitwise_and(binary, self.roi)
        timings["roi"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        top = self.search_view.warp(binary, cv2.INTER_NEAREST)
        timings["warp"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        left_pixels, right_pixels, totals, points = self._search(top)
        timings["windows"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        left_fit = self._fit(left_pixels)
        right_fit = self._fit(right_pixels)
        left_fit, right_fit = self._check_width(left_fit, right_fit, left_pixels, right_pixels)
        timings["fit"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        neighbour_fits = self._neighbours(left_fit, right_fit, points, top.shape[0]) if self.config.neighbours else []
        timings["neighbours"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        radius, offset, width = self._geometry(left_fit, right_fit)
        timings["curvature"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        left = self._boundary(left_fit, left_pixels, totals[0])
        right = self._boundary(right_fit, right_pixels, totals[1])
        neighbours = tuple(b for b in (self._boundary(f, None, 0) for f in neighbour_fits)
                           if b is not None and len(b.image_points) >= 2)
        neighbours = tuple(sorted(neighbours, key=lambda b: float(b.image_points[-1, 0])))
        timings["backproject"] = 1e3 * (time.perf_counter() - t)
        confidence = self._confidence(left_pixels if left else None, right_pixels if right else None, width)
        return LaneFrame(left, right, radius, offset, confidence, timings, neighbours)

    # -- helpers --------------------------------------------------------------------------
    def _search(self, top: np.ndarray) -> tuple[BoundaryPixels | None, BoundaryPixels | None, tuple[int, int],
                                                tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Ego boundaries from the histogram left/right of the vehicle; also the mask's points
        (x, y, window bounds) for the neighbour search."""
        cfg = self.config.windows
        height, width = top.shape
        xs, ys = mask_points(top)
        bottom = ys >= height - round(height * cfg.histogram_fraction)
        histogram = np.bincount(xs[bottom], minlength=width)
        split = round(self.vehicle_x + self.margin_px)
        inner = round(0.5 * self.lane_px * 1.6)  # ego bases lie within ~0.8 lane width of the vehicle
        smooth = cfg.window_width_px // 2
        totals = (int(np.count_nonzero(xs < split)), int(np.count_nonzero(xs >= split)))
        bases = [histogram_peak(histogram, split - inner, split, smooth), histogram_peak(histogram, split, split
                                                                                          + inner, smooth)]
        bounds = window_bounds(ys, height, cfg)
        ego: list[BoundaryPixels | None] = []
        for base in bases:
            if base is None or histogram[max(0, base - smooth):base + smooth + 1].max() < cfg.min_peak_pixels:
                ego.append(None)
            else:
                ego.append(climb_windows(xs, ys, base, height, cfg, bounds))
        return ego[0], ego[1], totals, (xs, ys, bounds)

    def _fit(self, pixels: BoundaryPixels | None) -> tuple[float, float, float] | None:
        """The fit in the configured top view's coordinates (the search view is shifted by the margin)."""
        fit = fit_boundary(pixels, self.config.windows)
        if fit is None:
            return None
        return fit[0], fit[1], fit[2] - self.margin_px

    def _neighbours(self, left: tuple[float, float, float] | None, right: tuple[float, float, float] | None,
                    points: tuple[np.ndarray, np.ndarray, np.ndarray], height: int) -> list[tuple[float, float, float]]:
        """Boundaries one lane width beyond the ego ones: windows that follow the ego fit shifted by the
        lane width (a neighbour often leaves the frame near the vehicle, so it has no base point at
        the bottom), re-centred on their pixels as the line shows."""
        xs, ys, bounds = points
        cfg = self.config.windows
        spacing = self.lane_px
        if left is not None and right is not None:
            spacing = float(np.clip(np.polyval(right, self.bottom_y) - np.polyval(left, self.bottom_y),
                                    0.6 * self.lane_px, 1.5 * self.lane_px))
        half = cfg.window_width_px  # twice the ego windows' width: the prior is only a guess
        window_height = height / cfg.windows
        found: list[tuple[float, float, float]] = []
        for ego, direction in ((left, -1), (right, +1)):
            if ego is None:
                continue
            correction = 0.0
            selected: list[np.ndarray] = []
            with_pixels = 0
            for k in range(cfg.windows):
                lo, hi = int(bounds[k + 1]), int(bounds[k])
                y_mid = height - (k + 0.5) * window_height
                centre = float(np.polyval(ego, y_mid)) + self.margin_px + direction * spacing + correction
                row_x = xs[lo:hi]
                inside = np.flatnonzero(np.abs(row_x - centre) <= half)
                if len(inside) >= cfg.min_pixels_to_recentre:
                    centre = float(row_x[inside].mean())
                    inside = np.flatnonzero(np.abs(row_x - centre) <= cfg.window_width_px / 2)
                    if len(inside) >= cfg.min_pixels_to_recentre:
                        with_pixels += 1
                        correction = float(row_x[inside].mean()) - (float(np.polyval(ego, y_mid)) + self.margin_px
                                                                     + direction * spacing)
                        selected.append(inside + lo)
            if not selected:
                continue
            index = np.concatenate(selected)
            pixels = BoundaryPixels(xs[index], ys[index], float("nan"), np.empty(0), with_pixels)
            fit = self._neighbour_fit(pixels, ego, direction)
            if fit is not None:
                found.append(fit)
        return found

    def _neighbour_fit(self, pixels: BoundaryPixels, ego: tuple[float, float, float] | None, direction: int
                       ) -> tuple[float, float, float] | None:
        """A neighbouring boundary's fit, kept only when it runs beside the ego boundary of its side
        at about one lane width (``neighbour_spacing_lanes``) and roughly parallel to it."""
        fit = self._fit(pixels)
        if fit is None or ego is None or pixels.windows_with_pixels < self.config.neighbour_min_windows:
            return None
        ys = np.linspace(float(pixels.ys.min()), self.bottom_y, 16)
        gap = direction * (np.polyval(fit, ys) - np.polyval(ego, ys)) / self.lane_px
        lo, hi = self.config.neighbour_spacing_lanes
        if gap.min() < lo or gap.max() > hi or np.ptp(gap) > self.config.neighbour_max_spread_lanes:
            return None
        return fit

    def _check_width(self, left: tuple[float, float, float] | None, right: tuple[float, float, float] | None,
                     left_pixels: BoundaryPixels | None, right_pixels: BoundaryPixels | None
                     ) -> tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]:
        if left is None or right is None or left_pixels is None or right_pixels is None:
            return left, right
        width = lane_width_m(left, right, self.bottom_y, self.topview.config.xm_per_px)
        lo, hi = self.config.lane_width_range_m
        if lo <= width <= hi:
            return left, right
        return (left, None) if left_pixels.count >= right_pixels.count else (None, right)

    def _geometry(self, left: tuple[float, float, float] | None, right: tuple[float, float, float] | None
                  ) -> tuple[float | None, float | None, float | None]:
        """Radius (m, mean curvature of the sides found), offset (m) and lane width (m) at the bottom row."""
        tv = self.topview.config
        curvatures = [1.0 / radius_of_curvature_m(f, self.bottom_y, tv.xm_per_px, tv.ym_per_px)
                      for f in (left, right) if f is not None]
        if not curvatures:
            return None, None, None
        mean_curvature = float(np.mean(curvatures))
        radius = math.inf if mean_curvature == 0.0 else 1.0 / mean_curvature
        if left is None or right is None:
            return radius, None, None
        offset = lateral_offset_m(left, right, self.bottom_y, self.vehicle_x, tv.xm_per_px)
        return radius, offset, lane_width_m(left, right, self.bottom_y, tv.xm_per_px)

    def _boundary(self, fit: tuple[float, float, float] | None, pixels: BoundaryPixels | None,
                  side_total: int) -> LaneBoundary | None:
        if fit is None:
            return None
        image_points = self.topview.boundary_image_points(fit, (self.topview.far_y, self.bottom_y), count=96)
        inside = (image_points[:, 0] >= 0) & (image_points[:, 0] <= WORK_WIDTH - 1)
        inliers = pixels.count if pixels is not None else 0
        return LaneBoundary(coefficients=fit, image_points=image_points[inside], inliers=inliers,
                            support=inliers / side_total if side_total else 0.0)

    def _confidence(self, left: BoundaryPixels | None, right: BoundaryPixels | None, width_m: float | None) -> float:
        """Share of windows that held marking pixels (both sides; a missing side counts 0), times the
        plausibility of the lane width."""
        windows = self.config.windows.windows
        coverage = sum(p.windows_with_pixels / windows for p in (left, right) if p is not None) / 2.0
        if width_m is None:
            return float(np.clip(coverage, 0.0, 1.0))
        width_term = math.exp(-(((width_m - self.config.nominal_lane_width_m) / 0.8) ** 2))
        return float(np.clip(coverage * width_term, 0.0, 1.0))

    # -- drawing --------------------------------------------------------------------------
    def draw(self, image_rgb: np.ndarray, frame: LaneFrame) -> np.ndarray:
        """Working frame with the lane area (green, semi-transparent), the boundaries and the figures."""
        return draw_lane_frame(self.working_frame(image_rgb), frame, self.topview, self.bottom_y)

    def draw_mask(self, image_rgb: np.ndarray, alpha: float = 0.6) -> np.ndarray:
        """Working frame with the thresholded lane-marking mask in magenta (to inspect the network)."""
        work = self.working_frame(image_rgb).copy()
        selected = self.binary_image(self.lane_probability(image_rgb)).astype(bool)
        work[selected] = (work[selected] * (1 - alpha) + np.array((255, 0, 255)) * alpha).astype(np.uint8)
        return work


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        shape = getattr(image, "shape", None)
        raise ValueError(f"expected an H×W×3 uint8 RGB image, got {shape} {getattr(image, 'dtype', type(image))}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ValueError(f"image too small: {image.shape}")
