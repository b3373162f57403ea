"""Files a SLAM run writes: TUM trajectories, ROS map_server maps (PGM + YAML), a picture.

map_server convention (negate 0): occupancy p = (255 − v)/255, p > occupied_thresh (0.65) is
occupied, p < free_thresh (0.196) free, the rest unknown. The grid's cells are written as 0
(p > 0.65), 254 (p < 0.196) or 205 (unknown); row 0 of the image is the top (largest y), and
``origin`` is the world pose of the lower-left pixel. The map is cropped to the cells that were
observed, plus a margin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from onboard.navigation.slam.grid import OccupancyGrid

__all__ = ["FREE_THRESH", "OCCUPIED_THRESH", "UNKNOWN", "map_image", "render_map", "write_map", "write_tum"]

OCCUPIED_THRESH, FREE_THRESH, UNKNOWN = 0.65, 0.196, 205


def write_tum(path: Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """``timestamp tx ty tz qx qy qz qw`` per pose (z = 0, rotation about z by θ)."""
    lines = []
    for t, (x, y, th) in zip(timestamps, poses, strict=True):
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} 0 0 0 {math.sin(th / 2):.9f} {math.cos(th / 2):.9f}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")


def map_image(grid: OccupancyGrid, margin: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The map_server image (uint8, row 0 = top) cropped to the observed cells, and the world
    (x, y) of its lower-left pixel's corner."""
    if grid.logodds.size == 0:
        return np.full((1, 1), UNKNOWN, np.uint8), grid.origin.copy()
    touched = grid.logodds != 0
    rows, cols = np.flatnonzero(touched.any(axis=1)), np.flatnonzero(touched.any(axis=0))
    if len(rows) == 0:
        return np.full((1, 1), UNKNOWN, np.uint8), grid.origin.copy()
    i0, i1 = max(0, rows[0] - margin), min(grid.shape[0], rows[-1] + 1 + margin)
    j0, j1 = max(0, cols[0] - margin), min(grid.shape[1], cols[-1] + 1 + margin)
    p = grid.probability()[i0:i1, j0:j1]
    img = np.full(p.shape, UNKNOWN, np.uint8)
    img[p > OCCUPIED_THRESH] = 0
    img[p < FREE_THRESH] = 254
    return np.ascontiguousarray(img[::-1]), grid.origin + np.array([j0, i0]) * grid.res


def write_map(grid: OccupancyGrid, out_dir: Path, name: str = "map") -> tuple[Path, Path]:
    """Write ``name.pgm`` and ``name.yaml`` (map_server format) into ``out_dir``."""
    out_dir = Path(out_dir)
    img, origin = map_image(grid)
    pgm, yaml = out_dir / f"{name}.pgm", out_dir / f"{name}.yaml"
    header = f"P5\n# jetbridge slam map\n{img.shape[1]} {img.shape[0]}\n255\n".encode("ascii")
    pgm.write_bytes(header + img.tobytes())
    yaml.write_text(
        f"image: {pgm.name}\nresolution: {grid.res:.6f}\norigin: [{origin[0]:.6f}, {origin[1]:.6f}, 0.0]\n"
        f"negate: 0\noccupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n", encoding="ascii")
    return pgm, yaml


def render_map(grid: OccupancyGrid, trajectories: Sequence[tuple[np.ndarray, tuple[int, int, int]]],
               max_size: int = 1200) -> np.ndarray:
    """The map as a BGR picture with trajectories ((n, 3) poses, BGR colour) drawn on it, scaled
    down so that its longer side is at most ``max_size`` pixels."""
    img, origin = map_image(grid)
    h, w = img.shape
    scale = min(1.0, max_size / max(h, w))
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if scale < 1.0:
        out = cv2.resize(out, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    for poses, colour in trajectories:
        if len(poses) < 2:
            continue
        u = (poses[:, 0] - origin[0]) / grid.res * scale
        v = (h - (poses[:, 1] - origin[1]) / grid.res) * scale
        pts = np.round(np.column_stack((u, v))).astype(np.int32)
        cv2.polylines(out, [pts.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
    return out
