"""Lane-marking feature points from Sobel gradient masks (paper eqs. 1–4).

On the top-view image, the grayscale image and the S channel of HLS are each convolved with
the 3×3 Sobel kernels, giving Gx (eq. 1) and Gy (eq. 2); magnitude G = √(Gx² + Gy²) (eq. 3)
and direction θ = atan(Gy / Gx) (eq. 4). A pixel is an edge of a lane marking where G is above
a threshold and |θ| is small (lane markings run along the top view's y axis, so their edges
are near-vertical and the gradient near-horizontal). A marking is a bright stripe: a rising
edge (Gx > 0) with a falling edge (Gx < 0) at most ``max_marking_width_px`` to its right, so
edges without a partner (shadow borders, seams, car outlines) are dropped when
``pair_edges`` is set. The grayscale and saturation masks are combined with OR (white markings
stand out in grayscale, yellow ones in saturation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FeatureConfig:
    """Thresholds of the gradient masks.

    gray_magnitude_min, saturation_magnitude_min: minimum Sobel magnitude (eq. 3) on the 8-bit
        grayscale and S channel (the 3×3 Sobel of an 8-bit image spans 0..1443).
    max_direction_rad: maximum |θ| (eq. 4); 0 is a vertical edge in the top view.
    pair_edges: keep only edges that have the opposite edge of a marking beside them.
    min_marking_width_px, max_marking_width_px: distance (top-view px) from a marking's rising to
        its falling edge.
    min_saturation_level: S level (0..255) below which saturation edges are ignored (grey
        asphalt and concrete have little saturation; yellow paint has much).
    max_points_per_side: feature points kept per side (evenly strided) to bound the fit's cost.
    """

    gray_magnitude_min: float = 60.0
    saturation_magnitude_min: float = 60.0
    max_direction_rad: float = 0.8
    pair_edges: bool = True
    min_marking_width_px: int = 4
    max_marking_width_px: int = 48
    min_saturation_level: int = 60
    max_points_per_side: int = 2000

    def __post_init__(self) -> None:
        if self.gray_magnitude_min <= 0 or self.saturation_magnitude_min <= 0:
            raise ValueError("FeatureConfig: magnitude thresholds must be positive")
        if not 0 < self.max_direction_rad <= np.pi / 2:
            raise ValueError("FeatureConfig: max_direction_rad must be in (0, π/2]")
        if not 1 <= self.min_marking_width_px < self.max_marking_width_px:
            raise ValueError("FeatureConfig: need 1 ≤ min_marking_width_px < max_marking_width_px")
        if self.max_points_per_side < 10:
            raise ValueError("FeatureConfig: max_points_per_side must be at least 10")


@dataclass(frozen=True)
class Gradients:
    """Sobel gradients of one channel (eqs. 1–4): gx, gy (int16), magnitude (float32 px⁻¹·level), direction (rad)."""

    gx: np.ndarray
    gy: np.ndarray

    @property
    def magnitude(self) -> np.ndarray:
        return np.sqrt(self.gx.astype(np.float32) ** 2 + self.gy.astype(np.float32) ** 2)

    @property
    def direction(self) -> np.ndarray:
        """θ = atan(Gy / Gx) in (−π/2, π/2]; π/2 where Gx = 0."""
        gx = self.gx.astype(np.float32)
        gy = self.gy.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.arctan(gy / gx)
        return np.where(gx == 0, np.float32(np.pi / 2), theta)


def sobel_gradients(channel: np.ndarray) -> Gradients:
    """Gx, Gy of an 8-bit single-channel image with the 3×3 Sobel kernels (eqs. 1–2).

    cv2.Sobel correlates with [−1 0 +1; −2 0 +2; −1 0 +1], which is the paper's kernel of eq. 1
    under convolution; Gx > 0 where the image gets brighter to the right, Gy > 0 downwards.
    """
    if channel.ndim != 2 or channel.dtype != np.uint8:
        raise ValueError(f"sobel_gradients: expected an H×W uint8 image, got {channel.shape} {channel.dtype}")
    gx = cv2.Sobel(channel, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(channel, cv2.CV_16S, 0, 1, ksize=3)
    return Gradients(gx=gx, gy=gy)


def gradient_mask(grad: Gradients, magnitude_min: float, max_direction_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Rising-edge and falling-edge masks (uint8, 255 = edge): G ≥ magnitude_min and |θ| ≤ max_direction_rad.

    |θ| ≤ θmax is tested as |Gy| ≤ tan(θmax)·|Gx| (eq. 4 without the arctangent); G is eq. 3.
    """
    fx = grad.gx.astype(np.float32)
    fy = grad.gy.astype(np.float32)
    strong = cv2.compare(cv2.magnitude(fx, fy), float(magnitude_min), cv2.CMP_GE)
    if max_direction_rad < np.pi / 2:
        limit = cv2.absdiff(fx, 0.0) * np.float32(np.tan(max_direction_rad))
        strong &= cv2.compare(cv2.absdiff(fy, 0.0), limit, cv2.CMP_LE)
    rising = strong & cv2.compare(grad.gx, 0, cv2.CMP_GT)
    falling = strong & cv2.compare(grad.gx, 0, cv2.CMP_LT)
    return rising, falling


def _paired(rising: np.ndarray, falling: np.ndarray, min_w: int, max_w: int) -> np.ndarray:
    """Edges with their partner (uint8 masks): a rising edge with a falling one min_w..max_w px to
    its right, and a falling edge with a rising one min_w..max_w px to its left."""
    span = max_w - min_w + 1
    kernel = np.ones((1, span), np.uint8)
    width = rising.shape[1]
    # dilate looks at src(x + k − anchor), k = 0..span−1: anchor 0 covers [x, x + span − 1]
    falling_right = np.zeros_like(falling)
    falling_right[:, : width - min_w] = cv2.dilate(falling, kernel, anchor=(0, 0))[:, min_w:]
    rising_left = np.zeros_like(rising)
    rising_left[:, min_w:] = cv2.dilate(rising, kernel, anchor=(span - 1, 0))[:, : width - min_w]
    return (rising & falling_right) | (falling & rising_left)


def channels(top_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grayscale and HLS saturation of an RGB uint8 image."""
    if top_rgb.ndim != 3 or top_rgb.shape[2] != 3 or top_rgb.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 RGB image, got {top_rgb.shape} {top_rgb.dtype}")
    gray = cv2.cvtColor(top_rgb, cv2.COLOR_RGB2GRAY)
    saturation = cv2.cvtColor(top_rgb, cv2.COLOR_RGB2HLS)[:, :, 2]
    return gray, saturation


def feature_mask(top_rgb: np.ndarray, config: FeatureConfig, roi: np.ndarray | None = None) -> np.ndarray:
    """Combined binary (uint8 H×W, 255 = feature) of lane-marking edge pixels of a top-view RGB image.

    roi: optional uint8 mask (non-zero inside); pixels outside it are never features.
    """
    gray, saturation = channels(top_rgb)
    combined = None
    for channel, threshold in ((gray, config.gray_magnitude_min), (saturation, config.saturation_magnitude_min)):
        rising, falling = gradient_mask(sobel_gradients(channel), threshold, config.max_direction_rad)
        if channel is saturation and config.min_saturation_level > 0:
            # a saturation edge counts only next to saturated paint
            saturated = cv2.dilate(
                cv2.compare(saturation, config.min_saturation_level, cv2.CMP_GE), np.ones((1, 5), np.uint8)
            )
            rising &= saturated
            falling &= saturated
        if config.pair_edges:
            mask = _paired(rising, falling, config.min_marking_width_px, config.max_marking_width_px)
        else:
            mask = rising | falling
        combined = mask if combined is None else combined | mask
    assert combined is not None
    if roi is not None:
        if roi.shape != combined.shape:
            raise ValueError(f"feature_mask: roi shape {roi.shape} differs from image {combined.shape}")
        combined &= cv2.compare(roi.astype(np.uint8), 0, cv2.CMP_GT)
    return combined


def _limit(points: np.ndarray, max_points: int) -> np.ndarray:
    if len(points) <= max_points:
        return points
    idx = np.linspace(0, len(points) - 1, max_points).astype(np.intp)
    return points[idx]


def split_points(
    mask: np.ndarray, split_x: float | np.ndarray, max_points_per_side: int = 3000
) -> tuple[np.ndarray, np.ndarray]:
    """Feature points (N×2 float, (x, y) top-view px) left and right of ``split_x``.

    split_x: a column (e.g. the top view's centre) or, per row, an array of length H (e.g. the
    lane midline of the previous frame).
    """
    found = cv2.findNonZero(mask.astype(np.uint8, copy=False))
    points = np.zeros((0, 2)) if found is None else found.reshape(-1, 2).astype(np.float64)
    ys = points[:, 1].astype(np.intp)
    if np.ndim(split_x) == 0:
        boundary = np.full(len(points), float(split_x))
    else:
        split_arr = np.asarray(split_x, dtype=float)
        if split_arr.shape != (mask.shape[0],):
            raise ValueError(f"split_points: split_x must be a scalar or length {mask.shape[0]}")
        boundary = split_arr[ys]
    left = points[points[:, 0] < boundary]
    right = points[points[:, 0] >= boundary]
    return _limit(left, max_points_per_side), _limit(right, max_points_per_side)
