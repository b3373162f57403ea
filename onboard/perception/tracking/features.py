"""One feature map per frame, every candidate pooled from it (RT-MDNet's shared map).

The search region is a square around the last box, of side ``sqrt((w + p)(h + p)) · 255 / 127``
with ``p = (w + h) / 2`` (NanoTrack's search region: the backbone was trained on crops of that
scale, where the target spans about 4 of the 16 feature cells). It is resampled to 255×255 (BGR,
0..255, outside the frame the frame's mean colour) and runs once through the feature model
(``tracker_features_v2`` in the manifest); candidate boxes go in as RoIs in crop pixels and come
out as C×5×5 pooled features each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.perception.tracking import head
from onboard.perception.tracking.roi_align import roi_align
from onboard.perception.tracking.types import Box
from onboard.runtime.models import LoadedModel

__all__ = ["CROP_SIZE", "FeaturePooler", "SearchRegion", "search_region"]

CROP_SIZE = 255
EXEMPLAR_SIZE = 127
STRIDE = 16
POOLED = head.POOLED  # the side the head takes
SAMPLING_RATIO = 2  # the graph's RoiAlign (models_onnx.tracking.features builds it with these)


@dataclass(frozen=True)
class SearchRegion:
    """A square of ``side`` frame pixels centred at (cx, cy), mapped onto the 255×255 crop."""

    cx: float
    cy: float
    side: float

    @property
    def scale(self) -> float:
        """Crop pixels per frame pixel."""
        return CROP_SIZE / self.side

    def to_crop(self, boxes: np.ndarray) -> np.ndarray:
        """Frame boxes (K×4 x, y, w, h) → RoIs in crop pixels (K×4 x1, y1, x2, y2), float32."""
        boxes = np.atleast_2d(np.asarray(boxes, np.float64))
        s = self.scale
        x1 = (boxes[:, 0] - (self.cx - self.side / 2)) * s
        y1 = (boxes[:, 1] - (self.cy - self.side / 2)) * s
        return np.stack([x1, y1, x1 + boxes[:, 2] * s, y1 + boxes[:, 3] * s], axis=1).astype(np.float32)


def search_region(box: Box) -> SearchRegion:
    """The search region around ``box`` (NanoTrack's context: p = (w + h)/2, 255/127 of the exemplar)."""
    pad = 0.5 * (box.w + box.h)
    exemplar = math.sqrt((box.w + pad) * (box.h + pad))
    cx, cy = box.centre
    return SearchRegion(cx, cy, exemplar * CROP_SIZE / EXEMPLAR_SIZE)


class FeaturePooler:
    """Crops a frame's search region, runs the feature model once, pools candidates from its map."""

    def __init__(self, model: LoadedModel) -> None:
        names = {t.name for t in model.entry.inputs}
        if names != {"crop", "rois"}:
            raise ValueError(f"{model.entry.name} is not a tracker feature model (inputs {sorted(names)})")
        self.model = model
        self.channels = int(model.entry.outputs[1].shape[1]) if len(model.entry.outputs) > 1 else 0
        self._map: np.ndarray | None = None
        self._region: SearchRegion | None = None

    def crop(self, frame_rgb: np.ndarray, region: SearchRegion) -> np.ndarray:
        """The region resampled to 1×3×255×255 float32 BGR (bilinear; the mean colour outside)."""
        s = region.scale
        matrix = np.array([[s, 0.0, -(region.cx - region.side / 2) * s],
                           [0.0, s, -(region.cy - region.side / 2) * s]])
        mean = cv2.mean(frame_rgb)[:3]
        patch = cv2.warpAffine(frame_rgb, matrix, (CROP_SIZE, CROP_SIZE), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=mean)
        return np.ascontiguousarray(patch[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32)

    def pool(self, frame_rgb: np.ndarray, region: SearchRegion, boxes: np.ndarray) -> np.ndarray:
        """Pooled features (K×C×5×5) of frame boxes ``boxes`` (K×4): the region's crop runs through
        the model once; its feature map is kept for :meth:`pool_more`."""
        outputs = self.model.run({"crop": self.crop(frame_rgb, region), "rois": region.to_crop(boxes)})
        self._map, self._region = outputs["feature_map"][0], region
        return outputs["pooled"]

    def pool_more(self, boxes: np.ndarray) -> np.ndarray:
        """More boxes pooled from the last :meth:`pool`'s feature map (the numpy RoIAlign the graph's
        operator is checked against), without running the backbone again."""
        if self._map is None or self._region is None:
            raise RuntimeError("pool_more before any pool")
        return roi_align(self._map, self._region.to_crop(boxes), POOLED, 1.0 / STRIDE, SAMPLING_RATIO)
