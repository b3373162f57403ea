"""The indoor worlds: their ground-truth grids, start poses and routes, and what the simulated LiDAR sees."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pytest

from drivers.lidar import RplidarClient
from sim_backends.indoor_worlds import (
    DEFAULT_SCAN_HEIGHT,
    ROUTE_CLEARANCE,
    WORLDS,
    Box,
    Cylinder,
    IndoorWorld,
    build_world,
    get_world,
    rasterise,
    route_points,
    visible_surface,
)
from sim_backends.lidar import PybulletRayCaster, RplidarDeviceConfig, SimLidarConfig, SimulatedRplidar


def _one(shape: Box | Cylinder) -> IndoorWorld:
    return IndoorWorld("one", "", (shape,), (-0.5, -0.5, 0.5, 0.5), ((0.4, 0.4, 0.0),), ())


def test_rasterise_by_hand() -> None:
    # A 0.15 m square centred on a cell corner covers x, y ∈ [−0.075, 0.075]: the two cells each side of 0
    # fully and half of the next ones → 4 × 4 cells.
    grid = rasterise(_one(Box(0.0, 0.0, 0.15, 0.15)))
    assert grid.shape == (20, 20) and grid.origin == (-0.5, -0.5)
    assert int(grid.occupied.sum()) == 16
    assert grid.occupied[8:12, 8:12].all()
    # A table top 0.72 m up is not in the scan plane.
    assert not rasterise(_one(Box(0.0, 0.0, 0.15, 0.15, z0=0.72, height=0.04))).occupied.any()
    # A 1 × 0.5 m box at 45°: its area (200 cells) plus at most a cell's spill along its 3 m perimeter.
    n = int(rasterise(_one(Box(0.0, 0.0, 0.6, 0.3, yaw=math.pi / 4))).occupied.sum())
    assert 0.18 / 0.0025 <= n <= (0.18 + 1.8 * 0.05) / 0.0025
    # A thin leg (4 cm across) still marks its cells.
    assert rasterise(_one(Cylinder(0.01, 0.01, 0.02))).occupied.sum() >= 1


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_world_grid_starts_and_route(name: str) -> None:
    world = get_world(name)
    grid = rasterise(world)
    assert grid.resolution == 0.05
    assert grid.surface.any() and not (grid.surface & ~grid.occupied).any()
    assert not (grid.reachable & grid.occupied).any()
    clearance = grid.clearance_map()
    for x, y, yaw in world.start_poses:
        iy, ix = grid.world_to_cell(x, y)
        assert grid.reachable[iy, ix] and clearance[iy, ix] >= ROUTE_CLEARANCE
        assert round(x / 0.05, 6).is_integer() and round(y / 0.05, 6).is_integer()
        assert round(yaw / (math.pi / 2), 6).is_integer()
    loop = [*world.route, world.route[0]]
    for (ax, ay), (bx, by) in itertools.pairwise(loop):
        s = np.linspace(0.0, 1.0, int(math.hypot(bx - ax, by - ay) / 0.02) + 2)
        iy, ix = grid.world_to_cell(ax + s * (bx - ax), ay + s * (by - ay))
        assert grid.reachable[iy, ix].all()
        assert clearance[iy, ix].min() >= ROUTE_CLEARANCE
    # Every room or corridor part the route serves is one connected free region.
    n_regions, _ = cv2.connectedComponents(grid.reachable.astype(np.uint8), connectivity=4)
    assert n_regions == 2  # background + one region


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_ray_casts_land_on_the_grid(name: str) -> None:
    cid = p.connect(p.DIRECT)
    try:
        built = build_world(name, cid)
        assert len(built.body_ids) == len(built.world.shapes) == len(built.reflectivity)
        assert any(r < 0.3 for r in built.reflectivity.values())  # dark surfaces exist
        caster = PybulletRayCaster(cid, reflectivity=built.reflectivity)
        heading = np.linspace(-math.pi, math.pi, 1440, endpoint=False)
        for x, y, _ in built.start_poses:
            d, _, _ = caster.cast((x, y, DEFAULT_SCAN_HEIGHT), heading)
            ok = np.isfinite(d) & (d < 12.0)
            ex, ey = x + d[ok] * np.cos(heading[ok]), y + d[ok] * np.sin(heading[ok])
            iy, ix = built.grid.world_to_cell(ex, ey)
            assert ok.mean() > 0.95
            assert built.grid.surface[iy, ix].mean() > 0.97  # beams end on the visible surface cells
    finally:
        p.disconnect(cid)


def test_the_driver_maps_the_office_through_the_simulated_lidar() -> None:
    cid = p.connect(p.DIRECT)
    try:
        built = build_world("office", cid)
        x, y, yaw = built.start_poses[1]
        cfg = SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=10.0))  # default noise
        with SimulatedRplidar(lambda: (x, y, yaw), cid, cfg, reflectivity=built.reflectivity) as sim, \
                RplidarClient(sim.serial_path, timeout_s=0.5) as lidar:
            scans = list(lidar.iter_scans(3))
        grid = built.grid
        near = cv2.dilate(grid.occupied.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        for scan in scans:
            pts = scan.points()
            c, s = math.cos(yaw), math.sin(yaw)
            wx, wy = x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]
            iy, ix = grid.world_to_cell(wx, wy)
            inside = (iy >= 0) & (iy < grid.shape[0]) & (ix >= 0) & (ix < grid.shape[1])
            assert inside.all() and near[iy, ix].mean() > 0.97
            assert 0.85 < scan.valid.mean() < 1.0  # dropouts, dark misses, the corridor beyond 12 m
    finally:
        p.disconnect(cid)


def test_map_server_export(tmp_path: Path) -> None:
    grid = rasterise("room")
    pgm, yaml = grid.write_map_server(tmp_path / "room")
    image = cv2.imread(str(pgm), cv2.IMREAD_UNCHANGED)
    assert image.shape == grid.shape and image.dtype == np.uint8
    assert np.array_equal(image[::-1] == 0, grid.occupied)  # row 0 of the image is the top (highest y)
    text = yaml.read_text()
    assert "resolution: 0.05" in text and "origin: [-0.5, -0.5, 0.0]" in text and "image: room.pgm" in text


def test_unknown_world_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="office, corridor, room"):
        get_world("garage")


def test_visible_surface_along_the_route() -> None:
    cid = p.connect(p.DIRECT)
    try:
        built = build_world("room", cid)
        pts = route_points("room", spacing=0.5)
        assert len(pts) == 28  # a 14 m loop every 0.5 m
        seen = visible_surface(built, pts, rays=360)
        assert not (seen & ~built.grid.surface).any()
        assert 0.7 < seen.sum() / built.grid.surface.sum() < 1.0  # the sofa's back, the cabinet's wall side hide
    finally:
        p.disconnect(cid)
