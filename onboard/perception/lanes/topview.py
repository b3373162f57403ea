"""Inverse perspective mapping between the 1280×720 working frame and the top view.

A homography maps a trapezoid on the road (``src``, image px) to a rectangle (``dst``, top-view
px). With the trapezoid's sides laid along the two boundaries of a straight ego lane, the lane
boundaries become vertical, parallel lines in the top view, and the top view is a metric map of
the road plane with ``xm_per_px`` / ``ym_per_px`` metres per pixel across / along the road.

The camera profiles were measured on the shared frames:

* ``udacity`` (the CarND camera, frames undistorted with ``cameras/udacity.json``): the lane
  lines of ``straight_lines1.jpg`` and ``straight_lines2.jpg`` fitted as straight lines meet at
  (639, 419); the trapezoid runs along the mean of the two frames' lines from y = 460 to y = 720.
  In the top view the lane (3.7 m) is 640 px wide and the dashed line repeats every 340 px
  (3 m dash + 9 m gap = 12 m). The hood covers the rows below about y = 665.
* ``tusimple`` (TuSimple's camera, used as recorded): the ego boundaries of the straight
  labelled frames (instance masks 0000, 0001, 0004) meet at (656, 231) and cross y = 710 at
  x = 108 and x = 1206; the trapezoid runs along them from y = 300 to y = 720. The dashes repeat
  every ~232 px near the vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from onboard.perception.lanes.types import WORK_HEIGHT, WORK_WIDTH

Point = tuple[float, float]


@dataclass(frozen=True)
class TopViewConfig:
    """Homography of the inverse perspective mapping.

    src: trapezoid in working-frame px (top-left, top-right, bottom-right, bottom-left).
    dst: the rectangle it maps to in top-view px, same corner order.
    size: top-view image (width, height) px.
    xm_per_px, ym_per_px: metres per top-view pixel across (x) and along (y) the road.
    roi_bottom_y: working-frame row (px) below which the image shows the vehicle itself; rows at
        and below it are left out of the region of interest.
    look_ahead_m: how far (m) beyond the top view's far edge the reported boundaries reach, by
        extrapolating each fitted polynomial; 0 keeps them to the region the features came from.
        TuSimple labels run nearly to the horizon, far above any usable trapezoid, so the
        ``tusimple`` profile reports 20 m further (a straight or gently curved road ahead is assumed
        there; no feature supports that part).
    """

    src: tuple[Point, Point, Point, Point]
    dst: tuple[Point, Point, Point, Point] = ((320.0, 0.0), (960.0, 0.0), (960.0, 720.0), (320.0, 720.0))
    size: tuple[int, int] = (WORK_WIDTH, WORK_HEIGHT)
    xm_per_px: float = 3.7 / 640.0
    ym_per_px: float = 12.0 / 340.0
    roi_bottom_y: float = float(WORK_HEIGHT)
    look_ahead_m: float = 0.0

    def __post_init__(self) -> None:
        src = np.asarray(self.src, dtype=float)
        dst = np.asarray(self.dst, dtype=float)
        if src.shape != (4, 2) or dst.shape != (4, 2):
            raise ValueError("TopViewConfig: src and dst must each be 4 (x, y) points")
        if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
            raise ValueError("TopViewConfig: src and dst must be finite")
        if self.size[0] <= 0 or self.size[1] <= 0:
            raise ValueError(f"TopViewConfig: size must be positive, got {self.size}")
        if not (self.xm_per_px > 0 and self.ym_per_px > 0):
            raise ValueError("TopViewConfig: xm_per_px and ym_per_px must be positive")
        if not (0.0 <= self.look_ahead_m < 200.0):
            raise ValueError(f"TopViewConfig: look_ahead_m must be in [0, 200) m, got {self.look_ahead_m!r}")
        for name, quad in (("src", src), ("dst", dst)):
            # corners must go round the quadrilateral without crossing (convex, one orientation)
            edges = np.roll(quad, -1, axis=0) - quad
            nxt = np.roll(edges, -1, axis=0)
            cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
            if not (np.all(cross > 0) or np.all(cross < 0)):
                raise ValueError(f"TopViewConfig: {name} is not a convex quadrilateral: {quad.tolist()}")

    @property
    def lane_width_px(self) -> float:
        """Top-view width (px) of the rectangle, i.e. of the ego lane the trapezoid was laid on."""
        dst = np.asarray(self.dst, dtype=float)
        return float(dst[1, 0] - dst[0, 0])


CAMERA_PROFILES: dict[str, TopViewConfig] = {
    "udacity": TopViewConfig(
        src=((581.5, 460.0), (702.3, 460.0), (1105.6, 720.0), (212.1, 720.0)),
        ym_per_px=12.0 / 340.0,
        roi_bottom_y=665.0,
    ),
    "tusimple": TopViewConfig(
        src=((577.1, 300.0), (735.2, 300.0), (1217.5, 720.0), (96.6, 720.0)),
        ym_per_px=12.0 / 232.0,
        look_ahead_m=20.0,
    ),
}


def _apply(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be N×2, got shape {pts.shape}")
    homog = pts @ h[:, :2].T + h[:, 2]
    w = homog[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return homog[:, :2] / w


class TopView:
    """Warps between the working frame and the top view, and maps points both ways."""

    def __init__(self, config: TopViewConfig) -> None:
        self.config = config
        src = np.asarray(config.src, dtype=np.float32)
        dst = np.asarray(config.dst, dtype=np.float32)
        self.to_top_matrix = cv2.getPerspectiveTransform(src, dst)
        self.to_image_matrix = np.linalg.inv(self.to_top_matrix)

    @property
    def far_y(self) -> float:
        """Top-view y (px) up to which boundaries are reported: 0, or beyond it by look_ahead_m."""
        return -self.config.look_ahead_m / self.config.ym_per_px

    @property
    def size(self) -> tuple[int, int]:
        return self.config.size

    def warp(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Working-frame image → top-view image of ``config.size``."""
        return cv2.warpPerspective(image, self.to_top_matrix, self.config.size, flags=interpolation)

    def unwarp(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Top-view image → working-frame image (1280×720)."""
        return cv2.warpPerspective(image, self.to_image_matrix, (WORK_WIDTH, WORK_HEIGHT), flags=interpolation)

    def to_image(self, points_top: np.ndarray) -> np.ndarray:
        """N×2 top-view (x, y) px → N×2 working-frame (x, y) px."""
        return _apply(self.to_image_matrix, points_top)

    def to_top(self, points_image: np.ndarray) -> np.ndarray:
        """N×2 working-frame (x, y) px → N×2 top-view (x, y) px."""
        return _apply(self.to_top_matrix, points_image)

    def top_y_of_image_row(self, y_image: float) -> float:
        """Top-view y (px) of the working-frame row y_image on the vertical through the image centre."""
        x_mid = float(np.mean(np.asarray(self.config.src, dtype=float)[2:, 0]))
        return float(self.to_top(np.array([[x_mid, y_image]]))[0, 1])

    def boundary_image_points(
        self, coeffs: tuple[float, float, float] | np.ndarray, y_top_range: tuple[float, float], count: int = 72
    ) -> np.ndarray:
        """Sample x = A·y² + B·y + C over top-view y in y_top_range, back-project, sort by image y.

        Returns an N×2 array of working-frame (x, y) px; points that fall behind the camera or
        outside the working frame's rows (0..720) are dropped.
        """
        a, b, c = (float(v) for v in coeffs)
        ys = np.linspace(float(y_top_range[0]), float(y_top_range[1]), count)
        xs = a * ys**2 + b * ys + c
        img = self.to_image(np.column_stack([xs, ys]))
        tolerance = 1e-6  # rounding of the homography at the trapezoid's own rows
        keep = np.all(np.isfinite(img), axis=1) & (img[:, 1] >= -tolerance) & (img[:, 1] <= WORK_HEIGHT + tolerance)
        img = img[keep]
        img[:, 1] = np.clip(img[:, 1], 0.0, WORK_HEIGHT)
        return img[np.argsort(img[:, 1], kind="stable")]

    def roi_polygon(self, margin_top_px: float = 0.0) -> np.ndarray:
        """Region of interest as a 4×2 working-frame polygon (float px).

        It is the image of the top-view band x ∈ [dst left − margin, dst right + margin] over the
        rectangle's rows, cut at ``roi_bottom_y``: the trapezoid widened by ``margin_top_px``
        top-view pixels on either side.
        """
        dst = np.asarray(self.config.dst, dtype=float)
        x0, x1 = dst[0, 0] - margin_top_px, dst[1, 0] + margin_top_px
        y0, y1 = dst[0, 1], dst[2, 1]
        corners = self.to_image(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
        bottom = min(self.config.roi_bottom_y, WORK_HEIGHT)
        if corners[2, 1] > bottom:
            # cut the two sides at the bottom row
            for i_top, i_bot in ((1, 2), (0, 3)):
                p, q = corners[i_top], corners[i_bot]
                t = (bottom - p[1]) / (q[1] - p[1])
                corners[i_bot] = p + t * (q - p)
        return corners

    def roi_mask(self, margin_top_px: float = 0.0) -> np.ndarray:
        """uint8 1280×720 mask, 255 inside ``roi_polygon(margin_top_px)``."""
        mask = np.zeros((WORK_HEIGHT, WORK_WIDTH), dtype=np.uint8)
        poly = np.round(self.roi_polygon(margin_top_px)).astype(np.int32)
        cv2.fillConvexPoly(mask, poly, 255)
        return mask
