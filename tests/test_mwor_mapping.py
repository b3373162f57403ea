"""Mapping pieces of the mwor daemon, by hand-worked cases: the route, the pose fusion, the odometry
history, the de-skew of a scan, the map score of the HIL judge, the route's waypoints."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.daemons.mwor import MworConfig, TrajectoryConfig
from onboard.daemons.mwor_mapping import (
    CorrectionConfig,
    OdometryHistory,
    PoseFusion,
    RouteTrajectory,
    deskew_scan,
    fusion_step,
)
from onboard.navigation.slam.geometry import compose
from onboard.runtime.config import load_config

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


# ------------------------------------------------------------------------------------------- route


def test_route_segment_follows_the_trapezoid_by_hand() -> None:
    # 4 m at 0.3 m/s with 0.3 m/s²: 1 s up (0.15 m), 12.333 s cruise, 1 s down: 14.333 s
    r = RouteTrajectory([(0, 0), (4, 0), (4, 3)], speed=0.3, accel=0.3)
    assert r.length == pytest.approx(7.0)
    assert r.duration == pytest.approx((4 / 0.3 + 1.0) + (3 / 0.3 + 1.0))
    ref = r.at(0.5)
    assert ref.pose[0] == pytest.approx(0.5 * 0.3 * 0.25) and ref.velocity[0] == pytest.approx(0.15)
    ref = r.at(5.0)
    assert ref.pose[0] == pytest.approx(0.15 + 0.3 * 4.0) and ref.velocity[0] == pytest.approx(0.3)
    corner = r.at(4 / 0.3 + 1.0)  # stopped at the corner
    assert corner.pose[:2] == pytest.approx([4.0, 0.0]) and np.allclose(corner.velocity, 0.0)
    assert r.at(r.duration + 10).pose[:2] == pytest.approx([4.0, 3.0])
    assert r.at(20.0).velocity[1] > 0 and r.at(20.0).velocity[0] == pytest.approx(0.0)
    # a short segment never reaches cruise: 0.09 m → 2·√(0.09/0.3) s, peak 0.3·√0.3 m/s
    short = RouteTrajectory([(0, 0), (0.09, 0)], speed=0.3, accel=0.3)
    assert short.duration == pytest.approx(2 * math.sqrt(0.3))
    assert short.at(math.sqrt(0.3)).velocity[0] == pytest.approx(0.3 * math.sqrt(0.3))


def test_route_velocity_is_the_derivative_of_the_pose() -> None:
    r = RouteTrajectory([(0, 0), (2, 0), (2, 1), (0, 0)], speed=0.3, accel=0.5)
    t = np.linspace(0.01, r.duration - 0.01, 400)
    h = 1e-5
    for ti in t:
        num = (r.at(ti + h).pose - r.at(ti - h).pose) / (2 * h)
        assert num[:2] == pytest.approx(r.at(ti).velocity[:2], abs=2e-3)


def test_route_config_is_checked() -> None:
    with pytest.raises(ValueError, match="two"):
        TrajectoryConfig(kind="route", waypoints=((0.0, 0.0),))
    with pytest.raises(ValueError, match="waypoints"):
        TrajectoryConfig(kind="circle", waypoints=((0.0, 0.0), (1.0, 0.0)))
    traj = TrajectoryConfig(kind="route", waypoints=((0.0, 0.0), (1.0, 0.0)), speed=0.2).build()
    assert traj.duration == pytest.approx(1 / 0.2 + 0.2 / 0.3)


def test_mapping_example_config_loads() -> None:
    cfg = load_config(EXAMPLES / "mwor_mapping.toml", MworConfig)
    assert cfg.lidar is not None and cfg.lidar.port
    assert cfg.trajectory.kind == "route" and len(cfg.trajectory.waypoints) >= 3
    assert cfg.slam.filter.particles == 30 and cfg.slam.map_dir is not None
    assert load_config(EXAMPLES / "mwor.toml", MworConfig).lidar is None  # no [lidar]: no LiDAR


# ------------------------------------------------------------------------------------------- fusion


def test_fusion_step_known_answer_and_clipping() -> None:
    cfg = CorrectionConfig(time_constant_s=1.0, max_rate_m_s=0.03, max_rate_rad_s=0.03)
    gain = 1.0 - math.exp(-0.01)
    out = fusion_step(np.zeros(3), np.array([0.02, -0.01, 0.02]), 0.01, cfg)
    assert out == pytest.approx([0.02 * gain, -0.01 * gain, 0.02 * gain])
    big = fusion_step(np.zeros(3), np.array([1.0, -1.0, 1.0]), 0.01, cfg)
    assert big == pytest.approx([3e-4, -3e-4, 3e-4])  # each component at most rate × dt
    wrapped = fusion_step(np.array([0, 0, 3.1]), np.array([0, 0, -3.1]), 0.01, cfg)
    assert wrapped[2] == pytest.approx(3.1 + 3e-4)  # the short way round, through π


def test_pose_fusion_converges_to_the_slam_pose_without_jumps() -> None:
    cfg = CorrectionConfig(time_constant_s=0.5, max_rate_m_s=0.05, max_rate_rad_s=0.05)
    fusion = PoseFusion(cfg)
    odom_scan = np.array([2.0, 1.0, 0.5])
    slam = np.array([2.08, 0.97, 0.52])  # the odometry drifted 8 cm, 3 cm and 0.02 rad
    assert fusion.observe(odom_scan, slam)
    odom = odom_scan.copy()
    last = fusion.fused(odom)
    for _ in range(600):  # 6 s at 100 Hz, the robot moving ahead
        odom = compose(odom, np.array([0.003, 0.0, 0.001]))
        fused = fusion.step(odom, 0.01)
        moved = fused - compose(last, np.array([0.003, 0.0, 0.001]))
        assert np.hypot(moved[0], moved[1]) <= math.sqrt(2) * 0.05 * 0.01 + 1e-6 + 0.003 * 0.03
        last = fused
    # at the end the fused pose is the SLAM pose carried along by the odometry since the scan
    expected = compose(fusion.target, odom)
    assert fused == pytest.approx(expected, abs=1e-4)
    assert compose(fusion.target, odom_scan) == pytest.approx(slam)


def test_pose_fusion_refuses_a_far_slam_pose() -> None:
    fusion = PoseFusion(CorrectionConfig(max_offset_m=0.5, max_offset_rad=0.3))
    assert not fusion.observe(np.zeros(3), np.array([0.6, 0.0, 0.0]))
    assert not fusion.observe(np.zeros(3), np.array([0.0, 0.0, 0.4]))
    assert fusion.refused == 2 and fusion.target is None
    assert fusion.step(np.array([1.0, 2.0, 0.3]), 0.01) == pytest.approx([1.0, 2.0, 0.3])


# ------------------------------------------------------------------------------------------- history, de-skew


def test_odometry_history_interpolates_across_pi() -> None:
    h = OdometryHistory(span_s=1.0, rate_hz=100)
    h.add(0.0, np.array([0.0, 0.0, math.pi - 0.1]))
    h.add(1.0, np.array([1.0, 2.0, -math.pi + 0.1]))
    p = h.at(np.array([0.5, -1.0, 2.0]))
    assert p[0, :2] == pytest.approx([0.5, 1.0])
    assert math.cos(p[0, 2]) == pytest.approx(-1.0)  # through π, not through 0
    assert p[1] == pytest.approx([0.0, 0.0, math.pi - 0.1]) and p[2, :2] == pytest.approx([1.0, 2.0])


def test_deskew_puts_a_moving_scan_of_a_wall_on_the_wall() -> None:
    # a wall at x = 2 (world); the robot drives along +x at 1 m per scan while 5 beams look ahead-left
    n = 5
    node_poses = np.column_stack((np.linspace(0.0, 0.4, n), np.zeros(n), np.zeros(n)))
    bearings = np.radians([-20.0, -10.0, 0.0, 10.0, 20.0])
    ranges = (2.0 - node_poses[:, 0]) / np.cos(bearings)
    ref = node_poses[2]
    r, b, v = deskew_scan(ranges, -bearings, node_poses, np.zeros(3), ref)  # device angles are clockwise
    assert v.all()
    x = r * np.cos(b) + ref[0]
    assert x == pytest.approx(np.full(n, 2.0))
    assert np.all(np.diff(b) > 0)  # sorted by bearing
    # a return missing keeps its direction, range 0, not valid; a mount turns the bearings
    ranges[1] = np.nan
    r, b, v = deskew_scan(ranges, -bearings, np.zeros((n, 3)), np.array([0.0, 0.0, 0.5]), np.zeros(3))
    assert v.sum() == 4 and r[~v] == pytest.approx([0.0])
    assert b == pytest.approx(np.sort(bearings + 0.5))


# ------------------------------------------------------------------------------------------- the judge's pieces


def test_map_score_known_answer() -> None:
    from hil.robots.mwor import map_scores

    truth = np.zeros((20, 20), bool)
    truth[5, 2:18] = True  # a wall 16 cells long at row 5 (y 0.25..0.30 m)
    visible = truth.copy()
    pred = np.zeros((20, 20), bool)
    pred[6, 2:10] = True  # half the wall, one cell off (within the tolerance)
    pred[15, 15] = True  # one false cell
    s = map_scores(pred, 0.05, (0.0, 0.0), (0.0, 0.0, 0.0), truth, visible, 0.05, (0.0, 0.0), 1)
    # TP: truth cells 2..10 within one cell of a predicted cell (columns 1..10 → 2..10): 9; FP 1
    assert s["recall"] == pytest.approx(9 / 16) and s["false_cells"] == 1
    assert s["iou"] == pytest.approx(9 / (16 + 1)) and s["strict_iou"] == pytest.approx(0.0)
    # the map in the frame of a start pose at (0.5, 0.25, π/2): a map cell at (x, y) lands at (0.5 − y, 0.25 + x)
    pred2 = np.zeros((4, 4), bool)
    pred2[0, 1] = True  # centre (0.075, 0.025) → world (0.475, 0.325): row 6, column 9
    s2 = map_scores(pred2, 0.05, (0.0, 0.0), (0.5, 0.25, math.pi / 2), truth, visible, 0.05, (0.0, 0.0), 1)
    assert s2["false_cells"] == 0 and s2["recall"] == pytest.approx(3 / 16)


def test_route_waypoints_are_in_the_start_frame() -> None:
    pytest.importorskip("pybullet")
    from hil.robots.mwor import route_waypoints
    from sim_backends.indoor_worlds import get_world

    wp = route_waypoints("corridor")  # start (1.1, 5.0) facing +y; the route's first point (1.1, 1.1)
    assert wp[0] == (0.0, 0.0) and wp[1] == pytest.approx((-3.9, 0.0)) and wp[-1] == (0.0, 0.0)
    w = get_world("room")
    sx, sy, _ = w.start_poses[0]
    assert route_waypoints("room")[:4] == tuple((x - sx, y - sy) for x, y in w.route)
