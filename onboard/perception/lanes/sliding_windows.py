"""Histogram base points and sliding windows on a top-view binary lane mask, then second-order fits.

The column histogram of the bottom part of the top-view mask peaks where the lane boundaries
meet the bottom of the image: the highest peak left of the reference column (the vehicle's
centre) is the left boundary's base, the highest peak right of it the right one's. From each
base a stack of windows climbs the image; the pixels inside a window belong to that boundary,
and when there are at least ``min_pixels_to_recentre`` of them the window is re-centred on
their mean x (and takes its pixels again from there); the next window starts where that centre,
moved by the last step between windows, predicts the line. Through a gap (a dashed line's) the
windows keep moving by the last step.
The boundary is the least-squares fit x = A·y² + B·y + C (top-view px) to its pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SlidingWindowConfig:
    """Sliding-window search.

    windows: number of windows stacked over the mask's height.
    window_width_px: full width of a window (px, top view; 40 as in the paper).
    min_pixels_to_recentre: pixels a window needs before the next one is centred on their mean x.
    histogram_fraction: bottom share of the rows whose column sums give the base points (0.5 = half).
    min_pixels_to_fit: pixels a boundary needs in all to be fitted at all.
    min_windows_with_pixels: windows that must hold at least ``min_pixels_to_recentre`` pixels.
    min_peak_pixels: minimum histogram height (pixels in a column) of a base point.
    max_points_to_fit: pixels used by a fit at most (evenly strided along y), bounding its cost.
    """

    windows: int = 12
    window_width_px: int = 40
    min_pixels_to_recentre: int = 30
    histogram_fraction: float = 0.5
    min_pixels_to_fit: int = 150
    min_windows_with_pixels: int = 2
    min_peak_pixels: int = 5
    max_points_to_fit: int = 4000

    def __post_init__(self) -> None:
        if self.windows < 1 or self.window_width_px < 2:
            raise ValueError("SlidingWindowConfig: windows >= 1 and window_width_px >= 2 are required")
        if not 0.0 < self.histogram_fraction <= 1.0:
            raise ValueError(f"SlidingWindowConfig: histogram_fraction must be in (0, 1], got "
                             f"{self.histogram_fraction}")
        if self.min_pixels_to_recentre < 1 or self.min_pixels_to_fit < 3 or self.min_windows_with_pixels < 1 or \
                self.max_points_to_fit < 3:
            raise ValueError("SlidingWindowConfig: pixel and window minimums must be positive (fit needs >= 3)")


@dataclass(frozen=True)
class BoundaryPixels:
    """The pixels one window stack collected: x, y (top-view px), the base x, and per window its
    centre x and whether it held enough pixels to re-centre."""

    xs: np.ndarray
    ys: np.ndarray
    base_x: float
    window_centres: np.ndarray
    windows_with_pixels: int

    @property
    def count(self) -> int:
        return len(self.xs)


@dataclass(frozen=True)
class LanePixels:
    """Result of the search on one mask: the left and right boundary's pixels (None where no base),
    the histogram, and how many mask pixels there were in all on each side of the reference column."""

    left: BoundaryPixels | None
    right: BoundaryPixels | None
    histogram: np.ndarray
    side_totals: tuple[int, int]


def mask_points(binary_top: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x and y (int arrays) of the nonzero pixels of a 2-D mask, ordered by y then x."""
    if binary_top.ndim != 2:
        raise ValueError(f"expected a 2-D mask, got shape {binary_top.shape}")
    points = cv2.findNonZero((binary_top != 0).view(np.uint8) if binary_top.dtype == bool else binary_top)
    if points is None:
        empty = np.empty(0, dtype=np.int32)
        return empty, empty.copy()
    points = points.reshape(-1, 2)
    return np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])


def column_histogram(xs: np.ndarray, ys: np.ndarray, shape: tuple[int, int], fraction: float) -> np.ndarray:
    """Pixels per column over the bottom ``fraction`` of the rows."""
    height, width = shape
    bottom = ys >= height - round(height * fraction)
    return np.bincount(xs[bottom], minlength=width).astype(np.int64)


def histogram_peak(histogram: np.ndarray, start: int, stop: int, smooth_px: int = 0) -> int | None:
    """Column of the highest (optionally box-smoothed) histogram value in [start, stop), None if empty."""
    start, stop = max(0, start), min(len(histogram), stop)
    if stop <= start:
        return None
    values = histogram[start:stop].astype(np.float64)
    if smooth_px > 1:
        values = np.convolve(values, np.ones(smooth_px) / smooth_px, mode="same")
    if values.max() <= 0:
        return None
    return start + int(np.argmax(values))


def window_bounds(ys: np.ndarray, height: int, config: SlidingWindowConfig) -> np.ndarray:
    """Index range [bounds[k], bounds[k-1]) in the y-ordered points of window k (0 = the bottom one)."""
    edges = np.ceil(height - np.arange(config.windows + 1) * (height / config.windows)).astype(ys.dtype)
    return np.searchsorted(ys, edges, side="left")


def climb_windows(xs: np.ndarray, ys: np.ndarray, base_x: float, height: int,
                  config: SlidingWindowConfig, bounds: np.ndarray | None = None) -> BoundaryPixels:
    """Collect the pixels of one boundary with windows climbing from (base_x, bottom) to the top.

    ``xs``/``ys`` must be ordered by y (as ``mask_points`` gives them); ``bounds`` is
    ``window_bounds(ys, height, config)``, computed here when not given.
    """
    if bounds is None:
        bounds = window_bounds(ys, height, config)
    half = config.window_width_px / 2
    centre = float(base_x)
    step = 0.0
    selected: list[np.ndarray] = []
    centres = np.empty(config.windows)
    with_pixels = 0
    for k in range(config.windows):
        lo, hi = int(bounds[k + 1]), int(bounds[k])
        row_x = xs[lo:hi]
        inside = np.flatnonzero(np.abs(row_x - centre) <= half)
        if len(inside) >= config.min_pixels_to_recentre:
            # Centre the window on its pixels and take them again from there (follows a slanted line).
            recentred = float(row_x[inside].mean())
            inside = np.flatnonzero(np.abs(row_x - recentred) <= half)
            if len(inside) >= config.min_pixels_to_recentre:
                with_pixels += 1
                new_centre = float(row_x[inside].mean())
                step = new_centre - centres[k - 1] if k > 0 else 0.0
                centre = new_centre
        centres[k] = centre
        selected.append(inside + lo)
        centre += step  # where the next window should find the line
    index = np.concatenate(selected) if selected else np.empty(0, dtype=np.int64)
    return BoundaryPixels(xs[index], ys[index], float(base_x), centres, with_pixels)


def find_lane_pixels(binary_top: np.ndarray, config: SlidingWindowConfig = SlidingWindowConfig(),
                     reference_x: float | None = None) -> LanePixels:
    """Left and right boundary pixels of a top-view binary mask (nonzero = lane marking).

    reference_x: the column that separates left from right (default: the image's centre column).
    """
    height, width = binary_top.shape
    xs, ys = mask_points(binary_top)
    histogram = column_histogram(xs, ys, (height, width), config.histogram_fraction)
    split = round(width / 2 if reference_x is None else reference_x)
    totals = (int(np.count_nonzero(xs < split)), int(np.count_nonzero(xs >= split)))
    sides: list[BoundaryPixels | None] = []
    bounds = window_bounds(ys, height, config)
    for start, stop in ((0, split), (split, width)):
        peak = histogram_peak(histogram, start, stop, smooth_px=config.window_width_px // 2)
        if peak is None or histogram[max(0, peak - config.window_width_px // 2):peak
                                     + config.window_width_px // 2 + 1].max() < config.min_peak_pixels:
            sides.append(None)
            continue
        sides.append(climb_windows(xs, ys, peak, height, config, bounds))
    return LanePixels(sides[0], sides[1], histogram, totals)


def fit_boundary(pixels: BoundaryPixels | None, config: SlidingWindowConfig = SlidingWindowConfig()
                 ) -> tuple[float, float, float] | None:
    """(A, B, C) of x = A·y² + B·y + C fitted to the pixels, or None when there are too few."""
    if pixels is None or pixels.count < config.min_pixels_to_fit or \
            pixels.windows_with_pixels < config.min_windows_with_pixels:
        return None
    ys, xs = pixels.ys, pixels.xs
    if len(ys) > config.max_points_to_fit:
        keep = np.linspace(0, len(ys) - 1, config.max_points_to_fit).astype(np.intp)
        ys, xs = ys[keep], xs[keep]
    ys = ys.astype(np.float64)
    if np.ptp(ys) < 2:
        return None
    a, b, c = np.polyfit(ys, xs.astype(np.float64), 2)
    return float(a), float(b), float(c)
