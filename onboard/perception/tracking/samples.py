"""Boxes drawn around a box, as MDNet draws them, and kept by their IoU with it.

``gaussian``: centre moved by ``translation · r · clip(0.5·N(0, 1), −1, 1)`` (r = mean of w and h;
so σ = translation/2 · r) and size scaled by ``scale_step ^ (scale_range · clip(0.5·N(0, 1), −1, 1))``;
``uniform``: centre moved by ``translation · r · U(−1, 1)``, size by ``scale_step ^ (scale_range · U(−1, 1))``.
The tracker's candidates are ``gaussian`` with translation 0.6 (σ = 0.3·r, the paper's) and
1.05^(0.5·N(0,1)) in scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from onboard.perception.tracking.types import Box, iou

__all__ = ["SampleSpec", "draw", "draw_by_iou"]


@dataclass(frozen=True)
class SampleSpec:
    """How boxes are drawn around a box (see the module's text)."""

    kind: Literal["gaussian", "uniform"] = "gaussian"
    translation: float = 0.6
    scale_step: float = 1.05
    scale_range: float = 1.0
    aspect_range: float = 0.0  # width/height ratio changed by scale_step^(aspect_range·(…)), 0 = kept

    def __post_init__(self) -> None:
        if self.kind not in ("gaussian", "uniform"):
            raise ValueError(f"kind must be gaussian or uniform, got {self.kind!r}")
        if self.translation < 0 or self.scale_step < 1 or self.scale_range < 0 or self.aspect_range < 0:
            raise ValueError("translation, scale_range and aspect_range must be >= 0 and scale_step >= 1")


def draw(box: Box, n: int, spec: SampleSpec, rng: np.random.Generator,
         frame_size: tuple[int, int] | None = None) -> np.ndarray:
    """``n`` boxes (n×4 x, y, w, h) around ``box``; kept inside a (width, height) frame when given."""
    cx, cy = box.centre
    r = 0.5 * (box.w + box.h)
    if spec.kind == "gaussian":
        jitter = np.clip(0.5 * rng.standard_normal((n, 4)), -1.0, 1.0)
    else:
        jitter = rng.uniform(-1.0, 1.0, (n, 4))
    centre_x = cx + spec.translation * r * jitter[:, 0]
    centre_y = cy + spec.translation * r * jitter[:, 1]
    scale = spec.scale_step ** (spec.scale_range * jitter[:, 2])
    aspect = spec.scale_step ** (spec.aspect_range * jitter[:, 3])
    w = box.w * scale * np.sqrt(aspect)
    h = box.h * scale / np.sqrt(aspect)
    boxes = np.stack([centre_x - w / 2, centre_y - h / 2, w, h], axis=1)
    if frame_size is not None:
        width, height = frame_size
        boxes[:, 2] = np.clip(boxes[:, 2], 5.0, width - 5.0)
        boxes[:, 3] = np.clip(boxes[:, 3], 5.0, height - 5.0)
        boxes[:, 0] = np.clip(boxes[:, 0], -boxes[:, 2] / 2, width - boxes[:, 2] / 2)
        boxes[:, 1] = np.clip(boxes[:, 1], -boxes[:, 3] / 2, height - boxes[:, 3] / 2)
    return boxes


def draw_by_iou(box: Box, n: int, spec: SampleSpec, rng: np.random.Generator, *, min_iou: float = 0.0,
                max_iou: float = 1.0, frame_size: tuple[int, int] | None = None, tries: int = 20) -> np.ndarray:
    """``n`` boxes around ``box`` whose IoU with it lies in [min_iou, max_iou]; drawn in rounds of 4n
    (at most ``tries``). If too few qualify, the rest are the closest to the band (never fewer than n)."""
    target = np.array(box.as_tuple())
    kept: list[np.ndarray] = []
    spare: list[np.ndarray] = []
    count = 0
    for _ in range(tries):
        boxes = draw(box, 4 * n, spec, rng, frame_size)
        overlap = iou(boxes, target)
        ok = (overlap >= min_iou) & (overlap <= max_iou)
        kept.append(boxes[ok])
        spare.append(boxes[~ok])
        count += int(ok.sum())
        if count >= n:
            break
    good = np.concatenate(kept)
    if len(good) >= n:
        return good[rng.permutation(len(good))[:n]]
    rest = np.concatenate(spare)
    overlap = iou(rest, target)
    distance = np.maximum(min_iou - overlap, overlap - max_iou)
    return np.concatenate([good, rest[np.argsort(distance)[: n - len(good)]]])
