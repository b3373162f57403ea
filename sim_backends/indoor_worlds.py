"""Indoor worlds for the Mecanum robot (MWOR): an office floor, a corridor loop, a furnished room.

Each world is a list of static boxes and cylinders standing on the floor (or raised, like a table top),
each with a reflectivity ρ ∈ [0, 1] for the simulated LiDAR (white walls 0.8, wood 0.4–0.5, dark
furniture ≤ 0.15: those miss 2–8 % of the beams, see :mod:`sim_backends.lidar.noise`). The same
geometry gives

* the pybullet bodies (:func:`build_world` adds them to a client, e.g. a ``MecanumWorld``'s), and
* the ground-truth occupancy grid (:func:`rasterise`): the cross-section of the shapes at the LiDAR's
  scan height (``DEFAULT_SCAN_HEIGHT``, 0.18 m: a table top above it is not in the grid, its legs are),
  at 0.05 m cells. A cell is occupied when any of its 5 × 5 sub-cell sample points lies inside a
  shape's footprint. ``reachable`` marks the free cells connected to the start poses, ``surface`` the
  occupied cells next to them: what a LiDAR driven through the world can see.

Grid alignment: wall centre lines and box centres lie on multiples of 0.05 m and box sizes are odd
multiples of 0.05 m (walls 0.15 m thick), so every flat face runs through the *centres* of a row of
cells; a beam that ends on a face then lands inside the face's cell, not on a cell boundary. Start
poses lie on multiples of 0.05 m with a yaw that is a multiple of π/2, so a map built in the start
pose's frame keeps that alignment.

Each world also has a closed ``route`` of waypoints with at least ``ROUTE_CLEARANCE`` (0.4 m) to
every obstacle, for a mapping drive. Frames: x, y in m on the floor, yaw counter-clockwise (rad).
The grid's cell (iy, ix) spans x ∈ origin_x + [ix, ix + 1)·res, y ∈ origin_y + [iy, iy + 1)·res
(row 0 at the lowest y; :meth:`OccupancyGrid.write_map_server` flips it into an image).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_RESOLUTION",
    "DEFAULT_SCAN_HEIGHT",
    "ROUTE_CLEARANCE",
    "WORLDS",
    "Box",
    "BuiltWorld",
    "Cylinder",
    "IndoorWorld",
    "OccupancyGrid",
    "build_world",
    "corridor_loop",
    "furnished_room",
    "get_world",
    "office_floor",
    "rasterise",
    "route_points",
    "visible_surface",
]

DEFAULT_RESOLUTION = 0.05
#: Height of the LiDAR's scan plane above the floor (m); SimLidarConfig.mount_z must equal it.
DEFAULT_SCAN_HEIGHT = 0.18
#: Least distance (m) from a route or a start pose to any obstacle.
ROUTE_CLEARANCE = 0.4
_SUB = 5  # sub-samples per cell side in rasterise()

WALL_T = 0.15
WALL_H = 2.5
WALL_RHO = 0.8


@dataclass(frozen=True)
class Box:
    """A box: centre (m), full sizes along its own x and y (m), yaw (rad), bottom z0 and height (m)."""

    cx: float
    cy: float
    sx: float
    sy: float
    yaw: float = 0.0
    height: float = 1.0
    z0: float = 0.0
    reflectivity: float = 0.5
    name: str = ""

    def contains(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether points (x, y) lie inside the footprint (edges included)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.cx, y - self.cy
        u, v = c * dx + s * dy, -s * dx + c * dy
        eps = 1e-9
        return (np.abs(u) <= self.sx / 2 + eps) & (np.abs(v) <= self.sy / 2 + eps)

    def bounds(self) -> tuple[float, float, float, float]:
        """Axis-aligned footprint bounds (xmin, ymin, xmax, ymax)."""
        c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        hx = (c * self.sx + s * self.sy) / 2
        hy = (s * self.sx + c * self.sy) / 2
        return self.cx - hx, self.cy - hy, self.cx + hx, self.cy + hy


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder: centre (m), radius (m), bottom z0 and height (m)."""

    cx: float
    cy: float
    radius: float
    height: float = 1.0
    z0: float = 0.0
    reflectivity: float = 0.5
    name: str = ""

    def contains(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether points (x, y) lie inside the footprint (edge included)."""
        return (x - self.cx) ** 2 + (y - self.cy) ** 2 <= self.radius**2 + 1e-12

    def bounds(self) -> tuple[float, float, float, float]:
        """Axis-aligned footprint bounds (xmin, ymin, xmax, ymax)."""
        r = self.radius
        return self.cx - r, self.cy - r, self.cx + r, self.cy + r


Shape = Box | Cylinder


@dataclass(frozen=True)
class IndoorWorld:
    """A world: its shapes, the grid's extent (xmin, ymin, xmax, ymax; m), start poses (x, y, yaw) and
    a closed route of waypoints (x, y) for a mapping drive (driven in order, back to the first)."""

    name: str
    description: str
    shapes: tuple[Shape, ...]
    extent: tuple[float, float, float, float]
    start_poses: tuple[tuple[float, float, float], ...]
    route: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class OccupancyGrid:
    """Ground-truth occupancy: ``occupied[iy, ix]`` (row 0 at the lowest y), resolution (m/cell), the
    lower-left corner of cell (0, 0) (m), the free cells reachable from the start poses, and the
    occupied cells next to them (``surface``)."""

    occupied: NDArray[np.bool_]
    resolution: float
    origin: tuple[float, float]
    reachable: NDArray[np.bool_] = field(repr=False)
    surface: NDArray[np.bool_] = field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns)."""
        return self.occupied.shape  # type: ignore[return-value]

    def world_to_cell(self, x: NDArray[np.float64] | float, y: NDArray[np.float64] | float
                      ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Cell indices (iy, ix) of world points (may fall outside the grid)."""
        ix = np.floor((np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution).astype(np.int64)
        iy = np.floor((np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution).astype(np.int64)
        return iy, ix

    def occupied_at(self, x: NDArray[np.float64] | float, y: NDArray[np.float64] | float) -> NDArray[np.bool_]:
        """Whether world points fall in occupied cells (False outside the grid)."""
        iy, ix = self.world_to_cell(x, y)
        ny, nx = self.shape
        inside = (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)
        out = np.zeros(np.shape(iy), dtype=bool)
        out[inside] = self.occupied[iy[inside], ix[inside]]
        return out

    def clearance_map(self) -> NDArray[np.float64]:
        """Per cell, the distance (m) from its centre to the nearest occupied cell's centre (0 if occupied)."""
        free = (~self.occupied).astype(np.uint8)
        return cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64) * self.resolution

    def clearance_at(self, x: NDArray[np.float64] | float, y: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Clearance (m) at world points (0 outside the grid), from :meth:`clearance_map`."""
        dist = self.clearance_map()
        iy, ix = self.world_to_cell(x, y)
        ny, nx = self.shape
        inside = (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)
        out = np.zeros(np.shape(iy), dtype=np.float64)
        out[inside] = dist[iy[inside], ix[inside]]
        return out

    def write_map_server(self, stem: Path | str) -> tuple[Path, Path]:
        """Write ``stem.pgm`` + ``stem.yaml`` in the ROS map_server format (occupied 0, free 254; origin is
        the lower-left pixel); returns both paths."""
        stem = Path(stem)
        pgm, yaml = stem.with_suffix(".pgm"), stem.with_suffix(".yaml")
        image = np.where(self.occupied, 0, 254).astype(np.uint8)[::-1]
        ny, nx = image.shape
        pgm.write_bytes(f"P5\n{nx} {ny}\n255\n".encode() + image.tobytes())
        yaml.write_text(f"image: {pgm.name}\nresolution: {self.resolution}\n"
                        f"origin: [{self.origin[0]}, {self.origin[1]}, 0.0]\nnegate: 0\n"
                        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
        return pgm, yaml


@dataclass(frozen=True)
class BuiltWorld:
    """A world built into a pybullet client: body ids (one per shape, in order), reflectivity per body
    id (for the simulated LiDAR), the ground-truth grid and the free start poses."""

    world: IndoorWorld
    client_id: int
    body_ids: tuple[int, ...]
    reflectivity: dict[int, float]
    grid: OccupancyGrid
    scan_height: float

    @property
    def start_poses(self) -> tuple[tuple[float, float, float], ...]:
        """Free start poses (x, y, yaw)."""
        return self.world.start_poses


# --- geometry helpers ------------------------------------------------------------------------------
def _wall(x0: float, y0: float, x1: float, y1: float, name: str = "wall", rho: float = WALL_RHO) -> Box:
    """An axis-aligned wall along the centre line (x0, y0)–(x1, y1), 0.15 m thick, ends capped by
    half the thickness (so walls meeting at a corner close it)."""
    if abs(x1 - x0) > 1e-9 and abs(y1 - y0) > 1e-9:
        raise ValueError("walls are axis-aligned")
    if abs(y1 - y0) <= 1e-9:  # along x
        return Box((x0 + x1) / 2, y0, abs(x1 - x0) + WALL_T, WALL_T, height=WALL_H, reflectivity=rho, name=name)
    return Box(x0, (y0 + y1) / 2, WALL_T, abs(y1 - y0) + WALL_T, height=WALL_H, reflectivity=rho, name=name)


def _wall_with_doors(x0: float, x1: float, y: float, doors: tuple[float, ...], width: float = 1.05,
                     name: str = "wall") -> list[Box]:
    """A wall along x at ``y`` from x0 to x1 with door openings of ``width`` (between the jambs) centred
    at ``doors``."""
    out: list[Box] = []
    start = x0 - WALL_T / 2
    for d in sorted(doors):
        end = d - width / 2
        if end - start > 1e-9:
            out.append(Box((start + end) / 2, y, end - start, WALL_T, height=WALL_H, reflectivity=WALL_RHO,
                           name=name))
        start = d + width / 2
    end = x1 + WALL_T / 2
    if end - start > 1e-9:
        out.append(Box((start + end) / 2, y, end - start, WALL_T, height=WALL_H, reflectivity=WALL_RHO, name=name))
    return out


def _table(cx: float, cy: float, sx: float, sy: float, name: str, rho: float = 0.45,
           leg_r: float = 0.035) -> list[Shape]:
    """A table: a top 0.72 m up (above the scan plane) and four legs inset 0.08 m from its corners."""
    dx, dy = sx / 2 - 0.08, sy / 2 - 0.08
    legs: list[Shape] = [Cylinder(cx + ix * dx, cy + iy * dy, leg_r, height=0.72, reflectivity=rho,
                                  name=f"{name} leg") for ix in (-1, 1) for iy in (-1, 1)]
    return [Box(cx, cy, sx, sy, height=0.04, z0=0.72, reflectivity=rho, name=f"{name} top"), *legs]


# --- the worlds ------------------------------------------------------------------------------------
def furnished_room() -> IndoorWorld:
    """An 8 m × 6 m living room: a dining table (legs only at scan height), a black sofa, a dark cabinet,
    an armchair, a bookshelf, a round bin."""
    shapes: list[Shape] = [
        _wall(0.0, 0.0, 8.0, 0.0), _wall(0.0, 6.0, 8.0, 6.0), _wall(0.0, 0.0, 0.0, 6.0), _wall(8.0, 0.0, 8.0, 6.0),
        *_table(4.0, 3.0, 1.6, 0.9, "dining table"),
        Box(2.0, 5.45, 2.05, 0.85, height=0.8, reflectivity=0.08, name="black sofa"),
        Box(0.5, 0.5, 0.75, 0.75, height=1.1, reflectivity=0.12, name="dark cabinet"),
        Box(0.7, 3.0, 0.75, 0.75, height=0.9, reflectivity=0.25, name="armchair"),
        Box(7.55, 3.0, 0.55, 1.85, height=1.9, reflectivity=0.4, name="bookshelf"),
        Cylinder(6.5, 0.8, 0.2, height=0.6, reflectivity=0.6, name="bin"),
        Cylinder(6.9, 5.3, 0.25, height=1.2, reflectivity=0.35, name="plant pot"),
    ]
    return IndoorWorld(
        name="room", description="8 m × 6 m furnished room",
        shapes=tuple(shapes), extent=(-0.5, -0.5, 8.5, 6.5),
        start_poses=((2.0, 1.5, 0.0), (6.0, 4.5, math.pi)),
        route=((2.0, 1.5), (6.0, 1.5), (6.0, 4.5), (2.0, 4.5)),
    )


def corridor_loop() -> IndoorWorld:
    """A 16 m × 10 m corridor ring, about 2 m wide, round a closed core: columns along the outer walls
    (placed asymmetrically), dark benches, cabinets and plant pots."""
    shapes: list[Shape] = [
        _wall(0.0, 0.0, 16.0, 0.0), _wall(0.0, 10.0, 16.0, 10.0), _wall(0.0, 0.0, 0.0, 10.0),
        _wall(16.0, 0.0, 16.0, 10.0),
        _wall(2.2, 2.2, 13.8, 2.2, "core wall"), _wall(2.2, 7.8, 13.8, 7.8, "core wall"),
        _wall(2.2, 2.2, 2.2, 7.8, "core wall"), _wall(13.8, 2.2, 13.8, 7.8, "core wall"),
    ]
    for x in (4.0, 8.0, 12.0):
        shapes.append(Box(x, 0.3, 0.45, 0.45, height=WALL_H, reflectivity=0.7, name="column"))
    for x in (3.0, 9.0, 13.5):
        shapes.append(Box(x, 9.7, 0.45, 0.45, height=WALL_H, reflectivity=0.7, name="column"))
    shapes += [
        Box(0.3, 5.0, 0.45, 0.45, height=WALL_H, reflectivity=0.7, name="column"),
        Box(15.7, 3.5, 0.45, 0.45, height=WALL_H, reflectivity=0.7, name="column"),
        Box(6.0, 1.9, 1.55, 0.45, height=0.45, reflectivity=0.1, name="dark bench"),
        Box(11.0, 8.1, 1.55, 0.45, height=0.45, reflectivity=0.1, name="dark bench"),
        Box(15.7, 7.0, 0.45, 0.95, height=1.2, reflectivity=0.15, name="dark cabinet"),
        Box(1.9, 6.5, 0.45, 0.75, height=1.0, reflectivity=0.5, name="cabinet"),
        Cylinder(0.45, 0.45, 0.25, height=1.0, reflectivity=0.35, name="plant pot"),
        Cylinder(15.55, 9.55, 0.25, height=1.0, reflectivity=0.35, name="plant pot"),
    ]
    return IndoorWorld(
        name="corridor", description="16 m × 10 m corridor loop round a closed core",
        shapes=tuple(shapes), extent=(-0.5, -0.5, 16.5, 10.5),
        start_poses=((1.1, 5.0, math.pi / 2), (8.0, 1.1, 0.0)),
        route=((1.1, 1.1), (14.9, 1.1), (14.9, 8.9), (1.1, 8.9)),
    )


def office_floor() -> IndoorWorld:
    """A 20 m × 12 m office floor: a corridor along its length, four rooms on each side behind doors,
    desks, cabinets, a meeting table, shelves, a sofa, a water cooler."""
    doors = (2.5, 7.5, 12.5, 17.5)
    shapes: list[Shape] = [
        _wall(0.0, 0.0, 20.0, 0.0), _wall(0.0, 12.0, 20.0, 12.0), _wall(0.0, 0.0, 0.0, 12.0),
        _wall(20.0, 0.0, 20.0, 12.0),
        *_wall_with_doors(0.0, 20.0, 5.0, doors, name="corridor wall"),
        *_wall_with_doors(0.0, 20.0, 7.0, doors, name="corridor wall"),
    ]
    for x in (5.0, 10.0, 15.0):
        shapes += [_wall(x, 0.0, x, 5.0, "partition"), _wall(x, 7.0, x, 12.0, "partition")]
    shapes += [
        # room B1 (x 0–5, y 0–5): two desks, a dark cabinet
        Box(1.5, 1.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        Box(3.5, 1.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        Box(4.5, 3.5, 0.45, 0.95, height=1.6, reflectivity=0.1, name="dark cabinet"),
        # room B2 (5–10): a meeting table, a round pillar
        *_table(7.5, 2.5, 2.0, 1.0, "meeting table"),
        Cylinder(6.0, 4.0, 0.2, height=WALL_H, reflectivity=0.7, name="pillar"),
        # room B3 (10–15): shelves along the outer wall, a desk
        Box(12.5, 0.35, 3.05, 0.45, height=1.9, reflectivity=0.4, name="shelves"),
        Box(11.5, 3.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        # room B4 (15–20): a black sofa, a round coffee table
        Box(17.5, 1.0, 2.05, 0.85, height=0.8, reflectivity=0.08, name="black sofa"),
        Cylinder(17.5, 2.5, 0.35, height=0.45, reflectivity=0.5, name="coffee table"),
        # rooms T1..T4 (y 7–12): desks and cabinets
        Box(1.5, 11.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        Box(0.5, 8.5, 0.75, 0.45, height=1.2, reflectivity=0.15, name="dark cabinet"),
        Box(7.5, 11.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        Box(9.5, 9.5, 0.45, 1.55, height=1.6, reflectivity=0.4, name="cabinet"),
        *_table(12.5, 10.0, 1.6, 0.9, "table"),
        Box(17.5, 11.0, 1.55, 0.75, height=0.75, reflectivity=0.5, name="desk"),
        Box(19.5, 8.5, 0.45, 0.95, height=1.6, reflectivity=0.12, name="dark cabinet"),
        # the corridor
        Cylinder(10.0, 6.7, 0.15, height=1.1, reflectivity=0.6, name="water cooler"),
    ]
    return IndoorWorld(
        name="office", description="20 m × 12 m office floor: corridor, eight rooms",
        shapes=tuple(shapes), extent=(-0.5, -0.5, 20.5, 12.5),
        start_poses=((1.5, 6.0, 0.0), (12.5, 6.0, math.pi)),
        route=((1.5, 6.0), (2.5, 6.0), (2.5, 3.0), (2.5, 6.0), (7.5, 6.0), (7.5, 8.5), (7.5, 6.0), (12.5, 6.0),
               (12.5, 4.2), (12.5, 6.0), (17.5, 6.0), (17.5, 3.5), (17.5, 8.5), (17.5, 6.0)),
    )


#: World name → factory.
WORLDS: dict[str, Callable[[], IndoorWorld]] = {
    "office": office_floor,
    "corridor": corridor_loop,
    "room": furnished_room,
}


def get_world(name: str | IndoorWorld) -> IndoorWorld:
    """The world of that name (``office``, ``corridor``, ``room``), or the world itself."""
    if isinstance(name, IndoorWorld):
        return name
    try:
        return WORLDS[name]()
    except KeyError:
        raise ValueError(f"unknown indoor world {name!r}: choose one of {', '.join(WORLDS)}") from None


# --- ground truth ------------------------------------------------------------------------------------
def rasterise(world: str | IndoorWorld, resolution: float = DEFAULT_RESOLUTION,
              scan_height: float = DEFAULT_SCAN_HEIGHT) -> OccupancyGrid:
    """The world's ground-truth grid: the shapes that cross ``scan_height`` (m), at ``resolution`` (m)."""
    w = get_world(world)
    if not resolution > 0.0:
        raise ValueError(f"resolution must be > 0 m, got {resolution}")
    x0, y0, x1, y1 = w.extent
    nx = round((x1 - x0) / resolution)
    ny = round((y1 - y0) / resolution)
    occupied = np.zeros((ny, nx), dtype=bool)
    offsets = (np.arange(_SUB) + 0.5) / _SUB
    for shape in w.shapes:
        if not shape.z0 <= scan_height <= shape.z0 + shape.height:
            continue
        bx0, by0, bx1, by1 = shape.bounds()
        ix0 = max(0, math.floor((bx0 - x0) / resolution))
        iy0 = max(0, math.floor((by0 - y0) / resolution))
        ix1 = min(nx, math.ceil((bx1 - x0) / resolution))
        iy1 = min(ny, math.ceil((by1 - y0) / resolution))
        if ix1 <= ix0 or iy1 <= iy0:
            continue
        xs = x0 + (np.arange(ix0, ix1)[:, None] + offsets[None, :]) * resolution  # (cols, sub)
        ys = y0 + (np.arange(iy0, iy1)[:, None] + offsets[None, :]) * resolution  # (rows, sub)
        X = xs[None, :, None, :]
        Y = ys[:, None, :, None]
        inside = shape.contains(np.broadcast_to(X, (ys.shape[0], xs.shape[0], _SUB, _SUB)),
                                np.broadcast_to(Y, (ys.shape[0], xs.shape[0], _SUB, _SUB)))
        occupied[iy0:iy1, ix0:ix1] |= inside.any(axis=(2, 3))
    reachable = np.zeros_like(occupied)
    free = (~occupied).astype(np.uint8)
    for sx, sy, _ in w.start_poses:
        ix = math.floor((sx - x0) / resolution)
        iy = math.floor((sy - y0) / resolution)
        if not (0 <= ix < nx and 0 <= iy < ny) or occupied[iy, ix]:
            raise ValueError(f"world {w.name}: start pose ({sx}, {sy}) is not in a free cell")
        if reachable[iy, ix]:
            continue
        mask = np.zeros((ny + 2, nx + 2), dtype=np.uint8)
        cv2.floodFill(free.copy(), mask, (ix, iy), 2, flags=4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
        reachable |= mask[1:-1, 1:-1].astype(bool)
    near_free = cv2.dilate(reachable.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return OccupancyGrid(occupied=occupied, resolution=float(resolution), origin=(float(x0), float(y0)),
                         reachable=reachable, surface=occupied & near_free)


def build_world(world: str | IndoorWorld, client_id: int, *, resolution: float = DEFAULT_RESOLUTION,
                scan_height: float = DEFAULT_SCAN_HEIGHT) -> BuiltWorld:
    """Add the world's shapes to pybullet client ``client_id`` as static bodies (the client keeps its own
    floor); returns the body ids, reflectivity per body id, the ground-truth grid and the start poses."""
    w = get_world(world)
    grid = rasterise(w, resolution, scan_height)
    bodies: list[int] = []
    reflectivity: dict[int, float] = {}
    for shape in w.shapes:
        if isinstance(shape, Box):
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[shape.sx / 2, shape.sy / 2, shape.height / 2],
                                         physicsClientId=client_id)
            orn = p.getQuaternionFromEuler((0.0, 0.0, shape.yaw))
        else:
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=shape.radius, height=shape.height,
                                         physicsClientId=client_id)
            orn = (0.0, 0.0, 0.0, 1.0)
        body = p.createMultiBody(0.0, col, basePosition=[shape.cx, shape.cy, shape.z0 + shape.height / 2],
                                 baseOrientation=orn, physicsClientId=client_id)
        if body < 0:
            raise RuntimeError(f"pybullet could not create {shape.name or type(shape).__name__} in world {w.name}")
        bodies.append(body)
        reflectivity[body] = float(shape.reflectivity)
    return BuiltWorld(world=w, client_id=int(client_id), body_ids=tuple(bodies), reflectivity=reflectivity,
                      grid=grid, scan_height=float(scan_height))


def route_points(world: str | IndoorWorld, spacing: float = 0.25) -> NDArray[np.float64]:
    """(n, 2) points every ``spacing`` m along the world's closed route (m)."""
    w = get_world(world)
    loop = [*w.route, w.route[0]]
    pts: list[NDArray[np.float64]] = []
    for (ax, ay), (bx, by) in itertools.pairwise(loop):
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / spacing))
        s = np.arange(n) / n
        pts.append(np.column_stack((ax + s * (bx - ax), ay + s * (by - ay))))
    return np.concatenate(pts)


def visible_surface(built: BuiltWorld, points: NDArray[np.float64] | None = None, *, rays: int = 720,
                    max_range: float = 12.0) -> NDArray[np.bool_]:
    """The surface cells a LiDAR at the scan height sees from ``points`` ((n, 2), m; default: the route every
    0.25 m) with ``rays`` beams a turn out to ``max_range`` (m), by ray casts in the built world: the part of
    the ground truth a mapping drive along those points can map."""
    from sim_backends.lidar.raycast import PybulletRayCaster

    pts = route_points(built.world) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 2)
    caster = PybulletRayCaster(built.client_id, max_range_m=max_range + 0.5)
    heading = np.linspace(-math.pi, math.pi, rays, endpoint=False)
    grid = built.grid
    seen = np.zeros(grid.shape, dtype=bool)
    ny, nx = grid.shape
    for x, y in pts:
        d, _, _ = caster.cast((float(x), float(y), built.scan_height), heading)
        ok = np.isfinite(d) & (d <= max_range)
        # a hair past the surface, so a beam that grazes a cell boundary lands in the occupied cell
        r = d[ok] + 1e-6
        iy, ix = grid.world_to_cell(x + r * np.cos(heading[ok]), y + r * np.sin(heading[ok]))
        inside = (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)
        seen[iy[inside], ix[inside]] = True
    return seen & grid.surface
