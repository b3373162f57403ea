"""Temporal smoothing of the ego lane over the last frames.

Each frame's pair of fits (left and right boundary) joins a history of the last ``frames``
accepted pairs; the output is their weighted mean (``weights``, newest first, renormalised over
the pairs there are): the top-view coefficients (A, B, C), the image x of each boundary at the
rows of the newest one, the offset (m) and the curvature 1/radius (1/m; a mean of radii would be
dominated by near-straight frames).

A frame is accepted when it has both boundaries and neither moves more than ``max_jump_px``
(top-view px, at the bottom, middle and top rows) from the running estimate. A frame that is not
accepted (a boundary missing, or a jump) keeps the last output for up to ``hold_frames`` frames,
its confidence multiplied by ``hold_confidence_decay`` per held frame, then reports no lane.
After ``reset_after_frames`` frames in a row without an accepted pair the history is cleared, so
the next detected pair is taken as it is (a lane change, or a new road after a gap).
Neighbouring boundaries pass through from the current frame unsmoothed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from onboard.perception.lanes.types import WORK_HEIGHT, LaneBoundary, LaneFrame
from onboard.runtime.config import bounded

SmoothingState = Literal["accepted", "rejected", "held", "lost"]
#: Top-view rows (px) where a jump is measured: bottom, middle, top of the working frame.
JUMP_ROWS = (WORK_HEIGHT - 1.0, WORK_HEIGHT / 2.0, 0.0)


@dataclass(frozen=True)
class SmoothingConfig:
    """History length, weights (newest first; empty = equal), the jump that rejects a frame (top-view
    px), how long the last output is held (frames) and when the history is cleared (frames)."""

    enabled: bool = True
    frames: int = bounded(5, ge=1, le=100, doc="pairs of fits averaged (N)")
    weights: tuple[float, ...] = bounded((), gt=0.0, doc="weights of the last N pairs, newest first")
    max_jump_px: float = bounded(80.0, gt=0.0, doc="a boundary moving more from the estimate is rejected (px)")
    hold_frames: int = bounded(5, ge=0, doc="frames the last output is kept when detection fails")
    hold_confidence_decay: float = bounded(0.8, ge=0.0, le=1.0, doc="confidence factor per held frame")
    reset_after_frames: int = bounded(10, ge=1, doc="frames without an accepted pair before the history is cleared")

    def __post_init__(self) -> None:
        if self.weights and len(self.weights) != self.frames:
            raise ValueError(f"weights has {len(self.weights)} values for frames = {self.frames}")
        if self.reset_after_frames < self.hold_frames:
            raise ValueError(f"reset_after_frames ({self.reset_after_frames}) must be >= hold_frames "
                             f"({self.hold_frames})")

    def weight_vector(self) -> np.ndarray:
        return np.asarray(self.weights if self.weights else (1.0,) * self.frames, dtype=float)


@dataclass(frozen=True)
class SmoothedFrame:
    """The smoothed frame, what happened to the input (``state``), the pairs averaged
    (``history``) and how many frames in a row had no accepted pair (``misses``)."""

    frame: LaneFrame
    state: SmoothingState
    history: int
    misses: int
    jump_px: float | None = None


def _curvature(radius_m: float | None) -> float | None:
    if radius_m is None or math.isnan(radius_m):
        return None
    return 0.0 if math.isinf(radius_m) else 1.0 / radius_m


def _weighted(values: list[float | None], weights: np.ndarray) -> float | None:
    pairs = [(v, w) for v, w in zip(values, weights, strict=False) if v is not None and math.isfinite(v)]
    if not pairs:
        return None
    total = sum(w for _, w in pairs)
    return sum(v * w for v, w in pairs) / total


def boundary_jump_px(new: LaneBoundary, estimate: LaneBoundary) -> float:
    """Largest top-view x difference (px) of two boundaries at the bottom, middle and top rows."""
    rows = np.asarray(JUMP_ROWS)
    return float(np.max(np.abs(np.asarray(new.x_at(rows)) - np.asarray(estimate.x_at(rows)))))


class LaneSmoother:
    """Feed it every frame in order (``update``); ``reset`` between unrelated frames or sources."""

    def __init__(self, config: SmoothingConfig | None = None) -> None:
        self.config = config or SmoothingConfig()
        self._history: deque[LaneFrame] = deque(maxlen=self.config.frames)
        self._last_output: LaneFrame | None = None
        self._misses = 0

    def reset(self) -> None:
        self._history.clear()
        self._last_output = None
        self._misses = 0

    @property
    def estimate(self) -> LaneFrame | None:
        """The last smoothed pair (None before the first accepted pair or after a reset)."""
        return self._last_output if self._history else None

    def update(self, frame: LaneFrame) -> SmoothedFrame:
        cfg = self.config
        if not cfg.enabled:
            return SmoothedFrame(frame, "accepted" if frame.found else "lost", 0, 0)
        jump = None
        estimate = self.estimate
        if frame.found and estimate is not None:
            assert frame.left and frame.right and estimate.left and estimate.right
            jump = max(boundary_jump_px(frame.left, estimate.left), boundary_jump_px(frame.right, estimate.right))
        if frame.found and (jump is None or jump <= cfg.max_jump_px):
            self._history.appendleft(frame)
            self._misses = 0
            self._last_output = self._mean(frame)
            return SmoothedFrame(self._last_output, "accepted", len(self._history), 0, jump)
        self._misses += 1
        state: SmoothingState = "rejected" if frame.found else "lost"
        if self._misses >= cfg.reset_after_frames:
            self._history.clear()
        if self._last_output is not None and self._misses <= cfg.hold_frames:
            held = replace(self._last_output,
                           confidence=self._last_output.confidence * cfg.hold_confidence_decay ** self._misses,
                           timings_ms=dict(frame.timings_ms), neighbours=())
            return SmoothedFrame(held, "held" if state == "lost" else "rejected", len(self._history),
                                 self._misses, jump)
        empty = LaneFrame(None, None, None, None, 0.0, dict(frame.timings_ms))
        return SmoothedFrame(empty, state, len(self._history), self._misses, jump)

    def _mean(self, newest: LaneFrame) -> LaneFrame:
        w = self.config.weight_vector()[: len(self._history)]
        frames = list(self._history)
        assert newest.left is not None and newest.right is not None
        left = _mean_boundary([f.left for f in frames if f.left is not None], w, newest.left)
        right = _mean_boundary([f.right for f in frames if f.right is not None], w, newest.right)
        offset = _weighted([f.offset_m for f in frames], w)
        curvature = _weighted([_curvature(f.radius_m) for f in frames], w)
        radius = None if curvature is None else (math.inf if curvature == 0.0 else 1.0 / curvature)
        confidence = _weighted([f.confidence for f in frames], w) or 0.0
        return LaneFrame(left, right, radius, offset, float(confidence), dict(newest.timings_ms), newest.neighbours)


def _mean_boundary(boundaries: list[LaneBoundary], weights: np.ndarray, newest: LaneBoundary) -> LaneBoundary:
    """Weighted mean of boundaries: coefficients, and image x at the newest boundary's rows."""
    w = weights[: len(boundaries)]
    coefficients = np.average(np.asarray([b.coefficients for b in boundaries], dtype=float), axis=0, weights=w)
    points = np.asarray(newest.image_points, dtype=float)
    if len(points) >= 2:
        rows = points[:, 1]
        xs = np.asarray([b.image_x_at(rows) for b in boundaries], dtype=float)
        mask = np.isfinite(xs)
        weight_grid = np.where(mask, w[:, None], 0.0)
        mean_x = np.sum(np.where(mask, xs, 0.0) * weight_grid, axis=0) / np.maximum(weight_grid.sum(axis=0), 1e-12)
        points = np.column_stack([mean_x, rows])
    a, b, c = (float(v) for v in coefficients)
    return LaneBoundary((a, b, c), points, newest.inliers, newest.support)
