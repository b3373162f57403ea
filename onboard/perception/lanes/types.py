"""Types shared by the lane detectors, the CLI, the daemon and the evaluation.

Coordinates: *image* pixels are those of the 1280×720 working frame (x right, y down), after
undistortion; *top-view* pixels are those of the inverse-perspective-mapped image of the same
size. A lane boundary is the second-order polynomial x = A·y² + B·y + C in top-view pixels.
Distances in metres use the configured metres per top-view pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

WORK_WIDTH = 1280
WORK_HEIGHT = 720


@dataclass(frozen=True)
class LaneBoundary:
    """One lane boundary.

    coefficients: (A, B, C) of x = A·y² + B·y + C in top-view pixels.
    image_points: N×2 float array of (x, y) image pixels along the boundary (back-projected),
        ordered by increasing y; used for drawing and for TuSimple x-at-h-samples output.
    inliers: feature points that support the fit; support: inliers / feature points on that side.
    """

    coefficients: tuple[float, float, float]
    image_points: np.ndarray
    inliers: int
    support: float

    def x_at(self, y_top: float | np.ndarray) -> float | np.ndarray:
        """Top-view x (px) at top-view y (px)."""
        a, b, c = self.coefficients
        return a * np.asarray(y_top) ** 2 + b * np.asarray(y_top) + c

    def image_x_at(self, y_image: np.ndarray) -> np.ndarray:
        """Image x (px) at image rows y_image by interpolation along image_points; NaN outside them."""
        pts = self.image_points
        if len(pts) < 2:
            return np.full(np.shape(y_image), np.nan)
        order = np.argsort(pts[:, 1])
        ys, xs = pts[order, 1], pts[order, 0]
        out = np.interp(y_image, ys, xs, left=np.nan, right=np.nan)
        return np.asarray(out, dtype=float)


@dataclass(frozen=True)
class LaneFrame:
    """Result of one frame.

    left/right: the ego lane's boundaries (None where not found).
    neighbours: boundaries of the neighbouring lanes found beyond left and right (the next
        boundary one lane width further out on either side), ordered left to right.
    radius_m: radius of curvature at the bottom of the image (the mean of the two sides where both
        exist; inf for a straight lane). offset_m: vehicle (image centre) minus lane centre at the
        bottom row, positive when the vehicle is right of the centre. confidence: 0..1.
    timings_ms: stage name → milliseconds, in pipeline order.
    """

    left: LaneBoundary | None
    right: LaneBoundary | None
    radius_m: float | None
    offset_m: float | None
    confidence: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    neighbours: tuple[LaneBoundary, ...] = ()

    def boundaries(self) -> list[LaneBoundary]:
        """Every boundary found (neighbours and ego), ordered by image x at the bottom."""
        found = [b for b in (self.left, self.right, *self.neighbours) if b is not None]
        return sorted(found, key=lambda b: float(b.image_points[-1, 0]) if len(b.image_points) else 0.0)

    @property
    def found(self) -> bool:
        return self.left is not None and self.right is not None


class LaneDetector(Protocol):
    """A lane method: RGB uint8 frame of any size → LaneFrame (in 1280×720 working coordinates)."""

    name: str

    def detect(self, image_rgb: np.ndarray) -> LaneFrame: ...

    def draw(self, image_rgb: np.ndarray, frame: LaneFrame) -> np.ndarray:
        """The working-size frame with the lane area and boundaries drawn (RGB uint8)."""
        ...
