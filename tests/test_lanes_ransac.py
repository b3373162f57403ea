"""RANSAC fits, the paired fit of Algorithm 1, and the RANSAC lane method on real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.perception.lanes.calibration import load_camera
from onboard.perception.lanes.curvature import radius_of_curvature_m
from onboard.perception.lanes.ransac import (
    NoFitError,
    RansacConfig,
    fit_lane_pair,
    fit_polynomial_ransac,
    offset_curve_px,
    polyval,
    signed_normal_distance,
    to_metric,
)
from onboard.perception.lanes.ransac_method import RansacLaneConfig, RansacLaneDetector, bench
from onboard.perception.lanes.topview import CAMERA_PROFILES

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lanes"
TEST_IMAGES = SHARED / "highway_frames" / "test_images"
TUSIMPLE = SHARED / "tusimple_labelled"
XM, YM = 3.7 / 640, 12.0 / 340


def _with_outliers(
    x: np.ndarray, y: np.ndarray, fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) with `fraction` of them replaced by uniform clutter; returns points and the true-inlier mask."""
    outlier = rng.random(len(x)) < fraction
    x = x.copy()
    x[outlier] = rng.uniform(0, 1280, outlier.sum())
    return np.column_stack([x, y]), ~outlier


def test_ransac_recovers_a_known_polynomial_with_40_percent_outliers() -> None:
    rng = np.random.default_rng(42)
    truth = (2.0e-4, -0.15, 420.0)
    y = rng.uniform(0, 720, 1500)
    x = polyval(truth, y) + rng.normal(0, 2.0, len(y))
    points, clean = _with_outliers(x, y, 0.4, rng)
    assert 0.37 < 1 - clean.mean() < 0.43
    coeffs, inliers = fit_polynomial_ransac(points, RansacConfig(seed=7), np.random.default_rng(7))
    rows = np.linspace(0, 720, 50)
    assert np.max(np.abs(polyval(coeffs, rows) - polyval(truth, rows))) < 1.5
    # the inliers are the clean points (plus the few clutter points that fall inside the band)
    assert (inliers & clean).sum() / clean.sum() > 0.99
    assert (inliers & ~clean).sum() / (~clean).sum() < 0.05
    # seeded: the same answer again
    again, again_inliers = fit_polynomial_ransac(points, RansacConfig(seed=7), np.random.default_rng(7))
    assert again == coeffs and np.array_equal(again_inliers, inliers)


def test_ransac_least_squares_alone_would_fail_on_this_data() -> None:
    """The check above is meaningful: an ordinary fit of the same points is far off."""
    rng = np.random.default_rng(42)
    truth = (2.0e-4, -0.15, 420.0)
    y = rng.uniform(0, 720, 1500)
    points, _ = _with_outliers(polyval(truth, y), y, 0.4, rng)
    a, b, c = np.polyfit(points[:, 1], points[:, 0], 2)
    assert np.max(np.abs(polyval((a, b, c), np.linspace(0, 720, 50)) - polyval(truth, np.linspace(0, 720, 50)))) > 50


def test_ransac_rejects_too_few_or_degenerate_points() -> None:
    config = RansacConfig(min_inliers=10)
    with pytest.raises(NoFitError):
        fit_polynomial_ransac(np.array([[1.0, 2.0], [3.0, 4.0]]), config)
    same_row = np.column_stack([np.arange(50.0), np.full(50, 100.0)])
    with pytest.raises(NoFitError):
        fit_polynomial_ransac(same_row, config)
    with pytest.raises(ValueError):
        fit_polynomial_ransac(np.array([[np.nan, 1.0]] * 20), config)
    with pytest.raises(ValueError):
        RansacConfig(iterations=0)


def test_signed_normal_distance_and_offset_curve() -> None:
    """Points built at a known normal distance from a curve measure that distance; offset curves share centres."""
    ref_px = (3.0e-4, -0.2, 330.0)
    a, b, c = to_metric(ref_px, XM, YM)
    t = np.linspace(0, 720 * YM, 100)
    dg = 2 * a * t + b
    n = np.column_stack([np.ones_like(dg), -dg]) / np.sqrt(1 + dg * dg)[:, None]
    on_curve = np.column_stack([a * t * t + b * t + c, t])
    for d in (-3.7, 1.2, 3.7):
        pts = on_curve + d * n
        np.testing.assert_allclose(signed_normal_distance((a, b, c), pts), d, atol=1e-6)
    other_px = offset_curve_px(ref_px, 3.7, (0.0, 720.0), XM, YM)
    # sampled along its own rows, the refitted offset curve stays 3.7 m from the reference
    rows = np.linspace(0, 720, 60)
    pts_m = np.column_stack([polyval(other_px, rows) * XM, rows * YM])
    np.testing.assert_allclose(signed_normal_distance((a, b, c), pts_m), 3.7, atol=0.01)
    # shared centre of curvature: at corresponding points the radii differ by the offset (a > 0: the
    # centre lies on the +x side, so moving 3.7 m towards +x moves 3.7 m towards the centre)
    r_ref = radius_of_curvature_m(ref_px, 360.0, XM, YM)
    t0 = 360.0 * YM
    slope = 2 * a * t0 + b
    other_row = (t0 - 3.7 * slope / np.sqrt(1 + slope**2)) / YM
    r_other = radius_of_curvature_m(other_px, other_row, XM, YM)
    assert r_ref - r_other == pytest.approx(3.7, abs=0.5)


def _lane_points(rng: np.random.Generator, outliers: float, dashed_right: bool) -> tuple[np.ndarray, np.ndarray, tuple]:
    left_truth = (2.5e-4, -0.25, 380.0)
    right_truth = offset_curve_px(left_truth, 3.6, (0.0, 720.0), XM, YM)
    yl = rng.uniform(0, 720, 1200)
    left, _ = _with_outliers(polyval(left_truth, yl) + rng.normal(0, 2, len(yl)), yl, outliers, rng)
    yr = rng.uniform(0, 720, 1200)
    if dashed_right:
        yr = yr[(yr % 340) < 90]  # 3 m dashes every 12 m
    right, _ = _with_outliers(polyval(right_truth, yr) + rng.normal(0, 2, len(yr)), yr, outliers, rng)
    left = left[left[:, 0] < 640]
    right = right[right[:, 0] >= 640]
    return left, right, (left_truth, right_truth)


@pytest.mark.parametrize("refine", [False, True])
def test_paired_fit_keeps_parallel_curves(refine: bool) -> None:
    rng = np.random.default_rng(5)
    left, right, (left_truth, right_truth) = _lane_points(rng, 0.4, dashed_right=True)
    pair = fit_lane_pair(left, right, RansacConfig(refine_other_side=refine), XM, YM, (2.5, 5.0), (0.0, 720.0))
    rows = np.linspace(0, 720, 40)
    assert np.max(np.abs(polyval(pair.left, rows) - polyval(left_truth, rows))) < 3
    assert np.max(np.abs(polyval(pair.right, rows) - polyval(right_truth, rows))) < 3
    assert pair.width_m == pytest.approx(3.6, abs=0.05)
    if not refine:
        # strictly parallel: every point of the right curve is at one normal distance from the left one
        dist = signed_normal_distance(
            to_metric(pair.left, XM, YM), np.column_stack([polyval(pair.right, rows) * XM, rows * YM])
        )
        assert np.ptp(dist) < 0.02


def test_paired_fit_takes_the_better_side_as_reference() -> None:
    """A strong clutter line on the left wins the left side's own RANSAC; the right-referenced pair wins overall."""
    rng = np.random.default_rng(11)
    left, right, (left_truth, right_truth) = _lane_points(rng, 0.2, dashed_right=False)
    sparse_left = left[rng.random(len(left)) < 0.3]
    yc = rng.uniform(0, 720, 700)
    clutter = np.column_stack([100.0 + 0.5 * yc + rng.normal(0, 2, len(yc)), yc])  # e.g. a shadow's edge
    left_side = np.vstack([sparse_left, clutter])
    config = RansacConfig()
    own_left, _ = fit_polynomial_ransac(left_side, config, np.random.default_rng(0))
    assert abs(polyval(own_left, 600.0) - (100 + 0.5 * 600)) < 5, "alone, the left side fits the clutter"
    pair = fit_lane_pair(left_side, right, config, XM, YM, (2.5, 5.0), (0.0, 720.0))
    assert pair.reference == "right"
    rows = np.linspace(0, 720, 40)
    # within 5 px (3 cm): the clutter crosses the true line near row 400 and pulls the fit a little
    assert np.max(np.abs(polyval(pair.left, rows) - polyval(left_truth, rows))) < 5
    assert np.max(np.abs(polyval(pair.right, rows) - polyval(right_truth, rows))) < 3


def test_paired_fit_fails_cleanly_without_a_plausible_pair() -> None:
    rng = np.random.default_rng(2)
    left, right, _ = _lane_points(rng, 0.0, dashed_right=False)
    with pytest.raises(NoFitError):
        fit_lane_pair(left, right, RansacConfig(), XM, YM, (6.0, 9.0), (0.0, 720.0))  # no 6–9 m lanes here


# -- the method on real frames ------------------------------------------------------------
def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def udacity_detector() -> RansacLaneDetector:
    return RansacLaneDetector(RansacLaneConfig(), CAMERA_PROFILES["udacity"], load_camera("udacity"))


@pytest.mark.skipif(not TEST_IMAGES.is_dir(), reason="shared lane frames absent")
@pytest.mark.parametrize(
    "name", sorted(p.name for p in TEST_IMAGES.glob("*.jpg")) if TEST_IMAGES.is_dir() else ["absent"]
)
def test_ransac_method_finds_sane_lanes_on_highway_frames(udacity_detector: RansacLaneDetector, name: str) -> None:
    """test2, test5 and test6 are curved; test1 and test5 have light concrete and shadows."""
    frame = udacity_detector.detect(_rgb(TEST_IMAGES / name))
    assert frame.found
    assert frame.offset_m is not None and abs(frame.offset_m) < 1.0
    assert frame.radius_m is not None and frame.radius_m > 100.0
    assert frame.left is not None and frame.right is not None
    width = (frame.right.x_at(720.0) - frame.left.x_at(720.0)) * CAMERA_PROFILES["udacity"].xm_per_px
    assert 3.0 < width < 4.5
    assert frame.confidence > 0.3
    # boundaries back-projected into the frame, left of right on every common row
    rows = np.arange(470.0, 700.0, 20.0)
    assert np.all(frame.left.image_x_at(rows) < frame.right.image_x_at(rows))
    assert set(frame.timings_ms) >= {"features", "ransac_fit", "geometry", "total"}


@pytest.mark.skipif(not TEST_IMAGES.is_dir(), reason="shared lane frames absent")
def test_straight_frame_is_straight_and_curved_frame_is_curved(udacity_detector: RansacLaneDetector) -> None:
    straight = udacity_detector.detect(_rgb(TEST_IMAGES / "straight_lines2.jpg"))
    curved = udacity_detector.detect(_rgb(TEST_IMAGES / "test2.jpg"))
    assert straight.radius_m is not None and curved.radius_m is not None
    assert straight.radius_m > 2000.0 > curved.radius_m


@pytest.mark.skipif(not TEST_IMAGES.is_dir(), reason="shared lane frames absent")
def test_fused_remap_matches_the_stage_by_stage_pipeline(udacity_detector: RansacLaneDetector) -> None:
    rgb = _rgb(TEST_IMAGES / "test3.jpg")
    view = udacity_detector._ego
    fused = view.sample(rgb).astype(int)
    staged = view.warp(udacity_detector.working_frame(rgb)).astype(int)
    inner = (slice(10, 330), slice(20, 620))
    assert np.mean(np.abs(fused[inner] - staged[inner])) < 2.0
    stepwise = RansacLaneDetector(
        RansacLaneConfig(fused_remap=False), CAMERA_PROFILES["udacity"], load_camera("udacity")
    ).detect(rgb)
    fast = udacity_detector.detect(rgb)
    assert fast.offset_m == pytest.approx(stepwise.offset_m, abs=0.05)
    assert "undistort" in stepwise.timings_ms


@pytest.mark.skipif(not TEST_IMAGES.is_dir(), reason="shared lane frames absent")
def test_draw_fills_the_lane_and_accepts_other_sizes(udacity_detector: RansacLaneDetector) -> None:
    rgb = _rgb(TEST_IMAGES / "straight_lines1.jpg")
    small = cv2.resize(rgb, (960, 540), interpolation=cv2.INTER_AREA)
    frame = udacity_detector.detect(small)
    assert frame.found
    drawn = udacity_detector.draw(small, frame)
    assert drawn.shape == (720, 1280, 3) and drawn.dtype == np.uint8
    plain = udacity_detector.working_frame(small)
    inside = (slice(640, 660), slice(620, 660))  # the lane centre just above the hood
    assert drawn[inside][..., 1].mean() > plain[inside][..., 1].mean() + 20


@pytest.mark.skipif(not TUSIMPLE.is_dir(), reason="shared TuSimple frames absent")
def test_ransac_method_on_tusimple_frames_follows_the_labelled_ego_lane() -> None:
    detector = RansacLaneDetector(RansacLaneConfig(), CAMERA_PROFILES["tusimple"])
    rows = np.arange(400, 711, 10)
    errors = []
    for i in range(6):
        frame = detector.detect(_rgb(TUSIMPLE / "image" / f"{i:04d}.png"))
        assert frame.found and frame.offset_m is not None and abs(frame.offset_m) < 1.0
        instance = cv2.imread(str(TUSIMPLE / "gt_instance_image" / f"{i:04d}.png"), cv2.IMREAD_GRAYSCALE)
        labelled = []
        for value in np.unique(instance)[1:]:
            xs = np.array(
                [np.mean(np.nonzero(instance[r] == value)[0]) if (instance[r] == value).any() else np.nan for r in rows]
            )
            if np.isfinite(xs).sum() >= 5:
                labelled.append(xs)
        for boundary in (frame.left, frame.right):
            assert boundary is not None
            ours = boundary.image_x_at(rows.astype(float))
            errors.append(min(np.nanmedian(np.abs(ours - xs)) for xs in labelled))
    # TuSimple's accuracy threshold is 20 px per point; the median error per boundary stays inside it
    assert max(errors) < 20.0, errors


def test_ransac_method_rejects_bad_input_and_reports_no_lanes_on_a_blank_frame() -> None:
    detector = RansacLaneDetector(RansacLaneConfig(), CAMERA_PROFILES["tusimple"])
    with pytest.raises(ValueError):
        detector.detect(np.zeros((720, 1280), np.uint8))
    with pytest.raises(ValueError):
        detector.detect(np.zeros((720, 1280, 3), np.float32))
    frame = detector.detect(np.full((720, 1280, 3), 90, np.uint8))
    assert not frame.found and frame.confidence == 0.0 and frame.offset_m is None


def test_bench_reports_percentiles_per_stage() -> None:
    detector = RansacLaneDetector(RansacLaneConfig(), CAMERA_PROFILES["tusimple"])
    road = np.full((720, 1280, 3), 80, np.uint8)
    stats = bench([road], detector, repeat=2)
    assert {"features", "total", "wall"} <= set(stats)
    assert all(p50 <= p95 <= p99 for p50, p95, p99 in stats.values())


def test_ransac_method_reports_a_single_visible_side() -> None:
    """One marking only (the other side blank): that side is reported, without an offset, at low confidence."""
    detector = RansacLaneDetector(RansacLaneConfig(find_neighbours=False), CAMERA_PROFILES["tusimple"])
    top = np.zeros((720, 1280), np.uint8)
    top[:, 948:973] = 255  # a 0.14 m wide marking on the road plane
    painted = detector.topview.unwarp(top) > 127
    road = np.full((720, 1280, 3), 85, np.uint8)
    road[painted] = 240
    line = detector.topview.boundary_image_points((0.0, 0.0, 960.5), (0.0, 720.0))
    frame = detector.detect(road)
    assert frame.left is None and frame.right is not None
    assert frame.offset_m is None and 0.0 < frame.confidence <= 0.5
    assert np.nanmax(np.abs(frame.right.image_x_at(line[:, 1]) - line[:, 0])) < 6
