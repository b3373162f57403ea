"""Typed LiDAR revolutions and the assembler that cuts the node stream into them.

Conventions of :class:`LidarScan`:

* ``angles``: the device's own angle of each node in rad, [0, 2π), **clockwise seen from above**
  from the device's 0° direction (Slamtec's convention, as on the wire);
* ``bearings``: the same directions counter-clockwise in (−π, π] (x forward, y left, as ROS REP 103
  and the rest of this project use): ``bearing = −angle`` wrapped;
* ``ranges``: m, **NaN where the device reported no return** (distance 0); ``valid`` is the mask of
  real returns;
* ``times``: s on the reader's monotonic clock, when each node's last byte arrived (estimated from
  the chunk's arrival time and the serial line's byte time), ``t_first``/``t_last`` the first and
  last of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.lidar.protocol import DecodedNodes

__all__ = ["LidarScan", "ScanAssembler"]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class LidarScan:
    """One revolution: node angles (rad, clockwise), ranges (m, NaN = no return), qualities (0..63),
    node times (s, monotonic), the revolution rate (Hz) and the revolution's index since the scan began."""

    angles: NDArray[np.float64]
    ranges: NDArray[np.float64]
    qualities: NDArray[np.uint8]
    times: NDArray[np.float64]
    rate_hz: float
    index: int

    def __len__(self) -> int:
        return int(self.angles.size)

    @property
    def t_first(self) -> float:
        """Time of the revolution's first node (s, monotonic)."""
        return float(self.times[0])

    @property
    def t_last(self) -> float:
        """Time of the revolution's last node (s, monotonic)."""
        return float(self.times[-1])

    @property
    def valid(self) -> NDArray[np.bool_]:
        """True where the node has a return (a finite range)."""
        return np.isfinite(self.ranges)

    @property
    def bearings(self) -> NDArray[np.float64]:
        """Counter-clockwise directions (rad, (−π, π]): −angle, wrapped."""
        b = -self.angles
        return np.where(b <= -math.pi, b + _TWO_PI, b)

    def points(self) -> NDArray[np.float64]:
        """(n, 2) end points of the valid returns in the sensor frame (x forward, y left), m."""
        ok = self.valid
        r = self.ranges[ok]
        b = self.bearings[ok]
        return np.column_stack((r * np.cos(b), r * np.sin(b)))


class ScanAssembler:
    """Collects decoded nodes into revolutions; a revolution ends where the next one's start flag is.

    Nodes before the first start flag (a partial revolution) are dropped. A start flag is taken only
    where the angle wrapped (it is below the previous node's angle); a flag elsewhere (a corrupted node
    that passed the check bits) is counted in :attr:`false_starts` and the node kept as an ordinary one.
    A revolution of fewer than ``min_nodes`` nodes is dropped and counted in :attr:`short_revolutions`.
    The revolution rate is 1 / (time of the next revolution's first node − time of this one's).
    """

    def __init__(self, *, min_nodes: int = 10) -> None:
        if min_nodes < 1:
            raise ValueError(f"min_nodes must be >= 1, got {min_nodes}")
        self.min_nodes = int(min_nodes)
        self._parts: list[tuple[NDArray[np.bool_], NDArray[np.uint8], NDArray[np.uint16], NDArray[np.uint16],
                                NDArray[np.float64]]] = []
        self._started = False
        self._last_angle = -1
        self._index = 0
        self.false_starts = 0
        self.short_revolutions = 0

    def reset(self) -> None:
        """Forget the revolution in progress (a new scan begins)."""
        self._parts.clear()
        self._started = False
        self._last_angle = -1
        self._index = 0

    def add(self, nodes: DecodedNodes, times: NDArray[np.float64]) -> list[LidarScan]:
        """Add nodes with their times (s); returns the revolutions they complete."""
        n = len(nodes)
        if n == 0:
            return []
        angle = nodes.angle_q6.astype(np.int64)
        prev = np.concatenate(([self._last_angle], angle[:-1]))
        flagged = nodes.start.copy()
        # The first node of a revolution wraps past 0°: its angle is below the previous node's.
        accepted = flagged & ((prev < 0) | (angle < prev))
        self.false_starts += int(np.count_nonzero(flagged & ~accepted))
        self._last_angle = int(angle[-1])
        out: list[LidarScan] = []
        cuts = np.flatnonzero(accepted)
        edges = [0, *cuts.tolist(), n]
        for k in range(len(edges) - 1):
            lo, hi = edges[k], edges[k + 1]
            if k > 0:  # nodes[lo] starts a new revolution: finish the current one
                scan = self._finish(float(times[lo]))
                if scan is not None:
                    out.append(scan)
                self._started = True
            if hi > lo and self._started:
                self._parts.append((nodes.start[lo:hi], nodes.quality[lo:hi], nodes.angle_q6[lo:hi],
                                    nodes.distance_q2[lo:hi], np.asarray(times[lo:hi], dtype=np.float64)))
        return out

    def _finish(self, t_next_start: float) -> LidarScan | None:
        if not self._started or not self._parts:
            self._parts.clear()
            return None
        quality = np.concatenate([p[1] for p in self._parts])
        angle_q6 = np.concatenate([p[2] for p in self._parts])
        dist_q2 = np.concatenate([p[3] for p in self._parts])
        times = np.concatenate([p[4] for p in self._parts])
        self._parts.clear()
        if quality.size < self.min_nodes:
            self.short_revolutions += 1
            return None
        ranges = dist_q2.astype(np.float64) / 4000.0
        ranges[dist_q2 == 0] = np.nan
        span = t_next_start - float(times[0])
        scan = LidarScan(angles=np.deg2rad(angle_q6.astype(np.float64) / 64.0), ranges=ranges,
                         qualities=quality.astype(np.uint8), times=times,
                         rate_hz=1.0 / span if span > 0.0 else math.nan, index=self._index)
        self._index += 1
        return scan
