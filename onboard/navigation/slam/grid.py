"""Log-odds occupancy grid, ray-traced with vectorised numpy (no per-beam Python loop).

Cell (row i, column j) covers world x ∈ [ox + j·res, ox + (j+1)·res), y ∈ [oy + i·res, oy + (i+1)·res)
(row 0 at the bottom; the map_server picture flips it). Integrating a scan at a pose adds
``l_free`` once to every cell a beam crosses before its end point and ``l_occ`` to the end point's
cell, clamped to [l_min, l_max]; a beam longer than ``max_range`` (or without a return, when
``trace_no_return``) only clears the cells up to ``max_range``. The grid grows in whole chunks
when a scan reaches past its edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.runtime.config import bounded

__all__ = ["GridConfig", "OccupancyGrid"]


@dataclass(frozen=True)
class GridConfig:
    resolution: float = bounded(0.05, gt=0.0, le=1.0, doc="cell size (m)")
    l_occ: float = bounded(0.9, gt=0.0, le=10.0, doc="log-odds added to a beam's end cell")
    l_free: float = bounded(-0.4, lt=0.0, ge=-10.0, doc="log-odds added to each cell a beam crosses")
    l_min: float = bounded(-4.0, lt=0.0, doc="lower clamp of the log-odds")
    l_max: float = bounded(4.0, gt=0.0, doc="upper clamp of the log-odds")
    max_range: float = bounded(25.0, gt=0.0, doc="beams are used up to this range (m); longer ones only clear")
    trace_no_return: bool = False
    chunk: float = bounded(10.0, gt=0.0, doc="the grid grows by multiples of this (m)")


class OccupancyGrid:
    """A growing log-odds grid (float32)."""

    def __init__(self, cfg: GridConfig | None = None) -> None:
        self.cfg = cfg or GridConfig()
        self.res = self.cfg.resolution
        self.origin = np.zeros(2)  # world (x, y) of cell (0, 0)'s lower-left corner
        self.logodds = np.zeros((0, 0), dtype=np.float32)

    # -------------------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int]:
        return self.logodds.shape  # (rows = y, cols = x)

    def ensure(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow so that the box [xmin, xmax] × [ymin, ymax] (m) lies inside the grid."""
        res, chunk = self.res, max(1, round(self.cfg.chunk / self.res))
        if self.logodds.size == 0:
            self.origin = np.array([math.floor(xmin / self.cfg.chunk) * self.cfg.chunk,
                                    math.floor(ymin / self.cfg.chunk) * self.cfg.chunk])
            rows = chunk * max(1, math.ceil((ymax - self.origin[1]) / self.cfg.chunk))
            cols = chunk * max(1, math.ceil((xmax - self.origin[0]) / self.cfg.chunk))
            self.logodds = np.zeros((rows, cols), dtype=np.float32)
            return
        rows, cols = self.shape
        left = max(0, math.ceil((self.origin[0] - xmin) / res / chunk)) * chunk
        below = max(0, math.ceil((self.origin[1] - ymin) / res / chunk)) * chunk
        right = max(0, math.ceil((xmax - (self.origin[0] + cols * res)) / res / chunk)) * chunk
        above = max(0, math.ceil((ymax - (self.origin[1] + rows * res)) / res / chunk)) * chunk
        if left or below or right or above:
            self.logodds = np.pad(self.logodds, ((below, above), (left, right)))
            self.origin = self.origin - np.array([left, below]) * res

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """World points (k, 2) → integer (row, col) indices (k, 2); not bounds-checked."""
        return np.floor((xy[:, ::-1] - self.origin[::-1]) / self.res).astype(np.int64)

    # -------------------------------------------------------------------------- update
    def integrate(self, pose: np.ndarray, ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray) -> None:
        """Add one scan taken at sensor pose (x, y, θ)."""
        cfg, res = self.cfg, self.res
        x, y, th = (float(v) for v in pose)
        hit = valid & (ranges <= cfg.max_range)
        clear = valid | cfg.trace_no_return
        r = np.where(hit, ranges, cfg.max_range)[clear]
        a = angles[clear] + th
        hit = hit[clear]
        if r.size == 0:
            return
        reach = cfg.max_range + res
        self.ensure(x - reach, y - reach, x + reach, y + reach)
        cos, sin = np.cos(a), np.sin(a)
        # free cells: samples every half cell from the sensor to half a cell before the end point
        step = 0.5 * res
        n = np.maximum(0, np.floor((r - 0.5 * res) / step).astype(np.int64))
        total = int(n.sum())
        cols = self.shape[1]
        flat = self.logodds.reshape(-1)
        if total:
            beam = np.repeat(np.arange(r.size), n)
            first = np.cumsum(n) - n
            t = (np.arange(total) - first[beam]) * step
            xy = np.column_stack((x + t * cos[beam], y + t * sin[beam]))
            ij = self.cells(xy)
            idx = ij[:, 0] * cols + ij[:, 1]
            flat[idx] += np.float32(cfg.l_free)  # buffered: a cell crossed several times gets it once
        if hit.any():
            end = np.column_stack((x + r[hit] * cos[hit], y + r[hit] * sin[hit]))
            ij = self.cells(end)
            idx = ij[:, 0] * cols + ij[:, 1]
            flat[idx] += np.float32(cfg.l_occ)
        np.clip(self.logodds, cfg.l_min, cfg.l_max, out=self.logodds)

    # -------------------------------------------------------------------------- views
    def probability(self) -> np.ndarray:
        """Occupancy probability per cell (rows = y upwards)."""
        return 1.0 / (1.0 + np.exp(-self.logodds.astype(np.float64)))

    def occupied_window(self, xmin: float, ymin: float, xmax: float, ymax: float,
                        threshold: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The cells with log-odds above ``threshold`` in a box (clipped to the grid), and the
        world (x, y) of the window's cell (0, 0) corner."""
        rows, cols = self.shape
        j0 = max(0, math.floor((xmin - self.origin[0]) / self.res))
        i0 = max(0, math.floor((ymin - self.origin[1]) / self.res))
        j1 = min(cols, math.ceil((xmax - self.origin[0]) / self.res))
        i1 = min(rows, math.ceil((ymax - self.origin[1]) / self.res))
        if j1 <= j0 or i1 <= i0:
            return np.zeros((0, 0), dtype=bool), self.origin.copy()
        win = self.logodds[i0:i1, j0:j1] > threshold
        return win, self.origin + np.array([j0, i0]) * self.res
