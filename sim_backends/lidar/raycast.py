"""Batch ray casts in a pybullet world: the true distances and surface reflectivities a LiDAR sees."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pybullet as p
from numpy.typing import NDArray

__all__ = ["PybulletRayCaster"]

#: pybullet's largest batch for one rayTestBatch call.
_BATCH = int(getattr(p, "MAX_RAY_INTERSECTION_BATCH_SIZE", 16384))


class PybulletRayCaster:
    """Horizontal rays from one point against every body of a pybullet client.

    ``reflectivity`` maps a body id to its reflectivity ρ ∈ [0, 1]; other bodies have
    ``default_reflectivity``. Rays run ``max_range_m`` long; a ray that hits nothing gives NaN. A ray
    starting inside a body does not see that body (Bullet's ray test), so the LiDAR must sit clear of
    the robot's own collision shapes (above the chassis).
    """

    def __init__(self, client_id: int, *, reflectivity: Mapping[int, float] | None = None,
                 default_reflectivity: float = 0.5, max_range_m: float = 12.5) -> None:
        if client_id < 0:
            raise ValueError(f"pybullet client id must be >= 0, got {client_id}")
        if not max_range_m > 0.0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
        self.client_id = int(client_id)
        self.reflectivity = dict(reflectivity or {})
        self.default_reflectivity = float(default_reflectivity)
        self.max_range_m = float(max_range_m)

    def cast(self, origin: tuple[float, float, float] | NDArray[np.float64], headings: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """Distances (m, NaN: no hit), reflectivities and body ids (−1: none) of rays along world
        ``headings`` (rad, counter-clockwise from x) from ``origin``: one point (x, y, z) for every ray, or
        an (n, 3) array of one point per ray (world frame, m)."""
        h = np.asarray(headings, dtype=np.float64).reshape(-1)
        n = h.size
        dist = np.full(n, np.nan)
        rho = np.full(n, self.default_reflectivity)
        bodies = np.full(n, -1, dtype=np.int64)
        if n == 0:
            return dist, rho, bodies
        starts = np.broadcast_to(np.asarray(origin, dtype=np.float64), (n, 3))
        ends = starts + np.column_stack((self.max_range_m * np.cos(h), self.max_range_m * np.sin(h), np.zeros(n)))
        for lo in range(0, n, _BATCH):
            hi = min(n, lo + _BATCH)
            results = p.rayTestBatch(starts[lo:hi].tolist(), ends[lo:hi].tolist(), physicsClientId=self.client_id)
            for i, res in enumerate(results):
                body = res[0]
                if body < 0:
                    continue
                bodies[lo + i] = body
                dist[lo + i] = res[2] * self.max_range_m
                rho[lo + i] = self.reflectivity.get(body, self.default_reflectivity)
        return dist, rho, bodies
