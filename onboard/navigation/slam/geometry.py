"""SE(2) helpers on poses ``(x m, y m, theta rad)``; every function accepts (3,) or (n, 3) arrays."""

from __future__ import annotations

import numpy as np

__all__ = ["compose", "ominus", "transform_points", "wrap"]


def wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊕ b: pose ``b`` (expressed in frame ``a``) in the frame ``a`` is expressed in."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack((x, y, wrap(a[..., 2] + b[..., 2])), axis=-1)


def ominus(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊖ b = a⁻¹ ⊕ b: pose ``b`` expressed in the frame of pose ``a``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack((c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])), axis=-1)


def transform_points(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (k, 2) of the frame at ``pose`` (3,) into the world frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.column_stack((pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]))
