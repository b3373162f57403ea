"""Bounding-box regression trained on the first frame (MDNet's): ridge regression from a box's
pooled features to the correction that takes it to the target,
``dx = (gx − px)/pw, dy = (gy − py)/ph`` (centres), ``dw = log(gw/pw), dh = log(gh/ph)``.
Features are standardised with the first frame's mean and deviation before the ridge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BoxRegressor", "BoxRegressorConfig"]


@dataclass(frozen=True)
class BoxRegressorConfig:
    """samples: boxes drawn on the first frame with IoU >= min_iou; ridge: the L2 weight."""

    samples: int = 256
    min_iou: float = 0.6
    ridge: float = 1000.0
    max_log_scale: float = 0.3  # a correction never scales a side by more than e^0.3 (1.35×)
    max_shift: float = 0.5  # nor moves the centre by more than half a side


def _targets(boxes: np.ndarray, target: np.ndarray) -> np.ndarray:
    pc = boxes[:, :2] + boxes[:, 2:] / 2
    gc = target[:2] + target[2:] / 2
    return np.concatenate([(gc - pc) / boxes[:, 2:], np.log(target[2:] / boxes[:, 2:])], axis=1)


class BoxRegressor:
    """Fit on (features K×D, boxes K×4, target box 4); correct boxes from their features."""

    def __init__(self, config: BoxRegressorConfig = BoxRegressorConfig()) -> None:
        self.config = config
        self.weights: np.ndarray | None = None
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None

    def fit(self, features: np.ndarray, boxes: np.ndarray, target: np.ndarray) -> None:
        x = features.reshape(len(features), -1).astype(np.float64)
        self.mean = x.mean(axis=0)
        self.std = x.std(axis=0) + 1e-6
        z = np.c_[(x - self.mean) / self.std, np.ones(len(x))]
        y = _targets(np.asarray(boxes, np.float64), np.asarray(target, np.float64))
        penalty = self.config.ridge * np.eye(z.shape[1])
        penalty[-1, -1] = 0.0  # the intercept is not shrunk
        self.weights = np.linalg.solve(z.T @ z + penalty, z.T @ y)

    def predict(self, features: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """The corrected boxes (K×4); the boxes unchanged before :meth:`fit`."""
        boxes = np.asarray(boxes, np.float64)
        if self.weights is None or self.mean is None or self.std is None:
            return boxes.copy()
        x = features.reshape(len(features), -1).astype(np.float64)
        d = np.c_[(x - self.mean) / self.std, np.ones(len(x))] @ self.weights
        cfg = self.config
        shift = np.clip(d[:, :2], -cfg.max_shift, cfg.max_shift)
        log_scale = np.clip(d[:, 2:], -cfg.max_log_scale, cfg.max_log_scale)
        centre = boxes[:, :2] + boxes[:, 2:] / 2 + shift * boxes[:, 2:]
        size = boxes[:, 2:] * np.exp(log_scale)
        return np.concatenate([centre - size / 2, size], axis=1)
