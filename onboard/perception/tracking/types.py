"""What every tracker shares: the box, IoU and centre distance, and the tracker interface.

Boxes are ``(x, y, w, h)`` in pixels of the frame, 0-based, x to the right and y down, (x, y) the
top-left corner; OTB files are 1-based and are converted on reading and writing
(``onboard.perception.tracking.otb``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Box", "Tracker", "TrackerError", "centre_distance", "iou"]


class TrackerError(Exception):
    """A tracker that cannot start (a missing model, an OpenCV without it) or a bad initial box."""


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in pixels: top-left (x, y), width w and height h (0-based)."""

    x: float
    y: float
    w: float
    h: float

    @property
    def centre(self) -> tuple[float, float]:
        return self.x + 0.5 * self.w, self.y + 0.5 * self.h

    def as_tuple(self) -> tuple[float, float, float, float]:
        return self.x, self.y, self.w, self.h

    def clipped(self, width: int, height: int, min_size: float = 1.0) -> Box:
        """The box kept inside a ``width`` × ``height`` frame, at least ``min_size`` px a side."""
        w = float(np.clip(self.w, min_size, width))
        h = float(np.clip(self.h, min_size, height))
        x = float(np.clip(self.x, 0.0, width - w))
        y = float(np.clip(self.y, 0.0, height - h))
        return Box(x, y, w, h)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of boxes ``a`` (N×4) and ``b`` (N×4 or 4,), rows x, y, w, h; 0 where
    either box is empty."""
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    left = np.maximum(a[:, 0], b[:, 0])
    top = np.maximum(a[:, 1], b[:, 1])
    right = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2])
    bottom = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3])
    inter = np.clip(right - left, 0.0, None) * np.clip(bottom - top, 0.0, None)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def centre_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance (px) between the centres of boxes ``a`` and ``b`` (rows x, y, w, h)."""
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    return np.hypot(a[:, 0] + a[:, 2] / 2 - b[:, 0] - b[:, 2] / 2, a[:, 1] + a[:, 3] / 2 - b[:, 1] - b[:, 3] / 2)


class Tracker(Protocol):
    """One target in a sequence of RGB frames (H×W×3 uint8)."""

    name: str

    def init(self, frame: np.ndarray, box: Box) -> None:
        """Start on ``frame`` with the target at ``box``."""
        ...

    def update(self, frame: np.ndarray) -> Box:
        """The target's box in the next ``frame`` (the last box again if the tracker lost it)."""
        ...
