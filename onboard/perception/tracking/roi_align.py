"""RoIAlign in numpy with the ONNX operator's semantics (opset 16, ``coordinate_transformation_mode
= "half_pixel"``, ``mode = "avg"``): the reference the feature model's graph is checked against.

Each region (x1, y1, x2, y2, in input pixels) is scaled by ``spatial_scale`` and shifted by half a
cell, split into ``pooled`` × ``pooled`` bins, and every bin is the mean of ``sampling_ratio`` ×
``sampling_ratio`` bilinear samples at the centres of its sub-cells. A sample more than one cell
outside the map is 0; one within a cell of the border is clamped to it (as the operator does).
"""

from __future__ import annotations

import numpy as np

__all__ = ["roi_align"]


def _bilinear(feature: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Samples of ``feature`` (C×H×W) at points (y, x) (arrays of one shape S): C×S."""
    _, height, width = feature.shape
    outside = (y < -1.0) | (y > height) | (x < -1.0) | (x > width)
    y = np.clip(y, 0.0, None)
    x = np.clip(x, 0.0, None)
    y_low = np.floor(y).astype(np.int64)
    x_low = np.floor(x).astype(np.int64)
    at_bottom = y_low >= height - 1
    at_right = x_low >= width - 1
    y_low = np.where(at_bottom, height - 1, y_low)
    x_low = np.where(at_right, width - 1, x_low)
    y = np.where(at_bottom, y_low.astype(np.float64), y)
    x = np.where(at_right, x_low.astype(np.float64), x)
    y_high = np.where(at_bottom, y_low, y_low + 1)
    x_high = np.where(at_right, x_low, x_low + 1)
    ly, lx = y - y_low, x - x_low
    hy, hx = 1.0 - ly, 1.0 - lx
    value = (hy * hx * feature[:, y_low, x_low] + hy * lx * feature[:, y_low, x_high]
             + ly * hx * feature[:, y_high, x_low] + ly * lx * feature[:, y_high, x_high])
    return np.where(outside, 0.0, value)


def roi_align(feature: np.ndarray, rois: np.ndarray, pooled: int, spatial_scale: float,
              sampling_ratio: int) -> np.ndarray:
    """Pool ``rois`` (K×4: x1, y1, x2, y2 in input pixels) from ``feature`` (C×H×W): K×C×pooled×pooled."""
    if sampling_ratio < 1:
        raise ValueError("this reference needs a fixed sampling_ratio >= 1")
    feature = np.asarray(feature, np.float64)
    rois = np.atleast_2d(np.asarray(rois, np.float64)) * spatial_scale - 0.5
    k = len(rois)
    sub = (np.arange(sampling_ratio) + 0.5) / sampling_ratio  # sub-cell centres within a bin, 0..1
    steps = (np.arange(pooled)[:, None] + sub[None, :]).reshape(-1)  # pooled·ratio offsets in bins
    bin_w = (rois[:, 2] - rois[:, 0]) / pooled
    bin_h = (rois[:, 3] - rois[:, 1]) / pooled
    ys = rois[:, 1, None] + steps[None, :] * bin_h[:, None]  # K × (pooled·ratio)
    xs = rois[:, 0, None] + steps[None, :] * bin_w[:, None]
    n = pooled * sampling_ratio
    y = np.broadcast_to(ys[:, :, None], (k, n, n))
    x = np.broadcast_to(xs[:, None, :], (k, n, n))
    samples = _bilinear(feature, y, x)  # C × K × n × n
    samples = samples.reshape(feature.shape[0], k, pooled, sampling_ratio, pooled, sampling_ratio)
    return samples.mean(axis=(3, 5)).transpose(1, 0, 2, 3).astype(np.float32)
