"""The occupancy grid, the scan matcher, landmark extraction and the map files, on a synthetic room."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.navigation.slam.geometry import compose
from onboard.navigation.slam.grid import GridConfig, OccupancyGrid
from onboard.navigation.slam.landmarks import LandmarkConfig, extract_landmarks
from onboard.navigation.slam.mapio import map_image, render_map, write_map, write_tum
from onboard.navigation.slam.scanmatch import ScanMatcherConfig, match_scan, thin_points

# a 12 m × 8 m room with a free-standing 2 m board inside (x, y of segment ends, metres)
ROOM = np.array([[-6, -4, 6, -4], [6, -4, 6, 4], [6, 4, -6, 4], [-6, 4, -6, -4], [2, 1.5, 2, 2.5],
                 [-3, -1, -2, -2]], dtype=float)


def raycast(pose: np.ndarray, n: int = 361, segments: np.ndarray = ROOM, max_range: float = 30.0,
            noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ranges of an n-beam scan over −90°…+90° from ``pose`` against line segments."""
    angles = np.linspace(-math.pi / 2, math.pi / 2, n)
    a = angles + pose[2]
    d = np.column_stack((np.cos(a), np.sin(a)))  # (n, 2)
    p0, p1 = segments[:, :2], segments[:, 2:]
    e = p1 - p0  # (s, 2)
    w = p0 - pose[:2]  # (s, 2)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    r = np.where(ok, t, np.inf).min(axis=1)
    if noise:
        r = r + np.random.default_rng(seed).normal(0, noise, n)
    valid = np.isfinite(r) & (r < max_range)
    return np.where(valid, r, max_range), angles, valid


def test_grid_marks_walls_occupied_and_the_room_free() -> None:
    grid = OccupancyGrid(GridConfig())
    for th in (0.0, math.pi / 2, math.pi, -math.pi / 2):
        grid.integrate(np.array([0.0, 0.0, th]), *raycast(np.array([0.0, 0.0, th])))
    p = grid.probability()

    def prob(x: float, y: float) -> float:
        i, j = grid.cells(np.array([[x, y]]))[0]
        return float(p[i, j])

    assert prob(6.01, 0.0) > 0.65 and prob(0.0, 4.01) > 0.65 and prob(2.01, 2.0) > 0.65
    assert prob(0.0, 0.0) < 0.5 and prob(4.0, -2.0) < 0.5
    assert prob(8.0, 0.0) == 0.5  # behind the wall: never seen


def test_grid_grows_and_keeps_what_it_had() -> None:
    grid = OccupancyGrid(GridConfig(max_range=10.0))
    pose = np.zeros(3)
    grid.integrate(pose, *raycast(pose))
    before = grid.logodds.copy()
    origin = grid.origin.copy()
    far = np.array([40.0, -30.0, 0.0])
    grid.integrate(far, *raycast(np.zeros(3)))
    assert grid.shape[0] > before.shape[0] and grid.shape[1] > before.shape[1]
    off = np.round((origin - grid.origin) / grid.res).astype(int)
    assert np.array_equal(grid.logodds[off[1]:off[1] + before.shape[0], off[0]:off[0] + before.shape[1]], before)


def test_matcher_recovers_a_known_offset() -> None:
    # (walls off the cell boundaries: a wall on a boundary is drawn half a cell off, the grid's resolution limit)
    room = ROOM + np.array([0.013, 0.021, 0.013, 0.021])
    grid = OccupancyGrid(GridConfig())
    a = np.array([0.0, 0.0, 0.1])
    grid.integrate(a, *raycast(a, segments=room))
    b = np.array([0.35, -0.2, 0.1 + math.radians(4.0)])
    r, ang, v = raycast(b, segments=room, noise=0.01, seed=2)
    pts = thin_points(np.column_stack((r[v] * np.cos(ang[v]), r[v] * np.sin(ang[v]))), 0.05, 500)
    prior_cov = np.diag([0.15 ** 2, 0.15 ** 2, math.radians(3.0) ** 2])
    m = match_scan(grid, pts, a, prior_cov, ScanMatcherConfig())
    assert m is not None and m.accepted and m.inliers > 0.9
    assert np.hypot(*(m.pose[:2] - b[:2])) < 0.02 and abs(math.degrees(m.pose[2] - b[2])) < 0.2
    assert np.all(np.linalg.eigvalsh(m.cov) > 0) and np.all(np.linalg.eigvalsh(m.lik_cov) > 0)
    assert match_scan(OccupancyGrid(), pts, a, prior_cov, ScanMatcherConfig()) is None  # empty map


def test_corners_and_free_end_points() -> None:
    pose = np.array([0.0, 0.0, 0.0])
    r, a, v = raycast(pose, n=361)
    lms = extract_landmarks(r, a, v, LandmarkConfig(max_range=12.0))
    corners = lms.xy[lms.kind == 0]
    ends = lms.xy[lms.kind == 1]
    for c in ([6.0, -4.0], [6.0, 4.0]):  # the two room corners ahead
        assert np.min(np.hypot(*(corners - c).T)) < 0.03
    for e in ([2.0, 1.5], [2.0, 2.5]):  # the board's free ends
        assert np.min(np.hypot(*(ends - e).T)) < 0.06
    assert np.allclose(lms.rb[:, 0], np.hypot(*lms.xy.T)) and np.allclose(lms.rb[:, 1], np.arctan2(lms.xy[:, 1],
                                                                                                   lms.xy[:, 0]))
    # none from the edges of the field of view, where the walls are only cut by the scan's limits
    assert not np.any(np.abs(np.abs(lms.rb[:, 1]) - math.pi / 2) < math.radians(1.0))
    empty = extract_landmarks(r, a, np.zeros_like(v), LandmarkConfig())
    assert len(empty) == 0


def test_landmarks_follow_the_pose() -> None:
    p1, p2 = np.array([-1.0, -1.0, 0.2]), np.array([0.5, -0.5, -0.3])
    world = []
    for p in (p1, p2):
        lms = extract_landmarks(*raycast(p), LandmarkConfig())
        c = lms.xy[lms.kind == 0]
        world.append(compose(np.broadcast_to(p, (len(c), 3)), np.column_stack((c, np.zeros(len(c)))))[:, :2])
    d = np.hypot(*(world[0][:, None] - world[1][None]).transpose(2, 0, 1))
    assert np.sum(d.min(axis=1) < 0.05) >= 2  # the same corners, seen from two poses


def test_map_server_files_and_picture(tmp_path: Path) -> None:
    grid = OccupancyGrid(GridConfig())
    pose = np.zeros(3)
    for _ in range(4):
        grid.integrate(pose, *raycast(pose))
    pgm, yaml = write_map(grid, tmp_path)
    text = yaml.read_text()
    assert "image: map.pgm" in text and "occupied_thresh: 0.65" in text and "free_thresh: 0.196" in text
    assert "negate: 0" in text and "resolution: 0.050000" in text
    data = pgm.read_bytes()
    assert data.startswith(b"P5\n")
    img, origin = map_image(grid)
    assert set(np.unique(img).tolist()) == {0, 205, 254}
    # the wall at x = 6 m: its pixel (row 0 = top) is occupied
    col = int((6.01 - origin[0]) / grid.res)
    row = img.shape[0] - 1 - int((0.0 - origin[1]) / grid.res)
    assert img[row, col] == 0
    assert f"origin: [{origin[0]:.6f}, {origin[1]:.6f}, 0.0]" in text
    pic = render_map(grid, [(np.array([[0, 0, 0], [1, 1, 0.0]]), (0, 0, 255))], max_size=200)
    assert pic.shape[2] == 3 and max(pic.shape[:2]) <= 200
    tum = tmp_path / "t.tum"
    write_tum(tum, np.array([1.5, 2.5]), np.array([[1.0, 2.0, math.pi / 2], [0, 0, 0]]))
    first = tum.read_text().splitlines()[0].split()
    assert [float(v) for v in first] == pytest.approx([1.5, 1.0, 2.0, 0, 0, 0, math.sin(math.pi / 4),
                                                       math.cos(math.pi / 4)])
