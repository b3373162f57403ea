"""Top view, curvature, camera calibration and Sobel features of the RANSAC lane method."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.perception.lanes.calibration import (
    CameraCalibration,
    calibrate_from_chessboards,
    load_camera,
    undistort,
)
from onboard.perception.lanes.curvature import lane_width_m, lateral_offset_m, radius_of_curvature_m
from onboard.perception.lanes.features import (
    FeatureConfig,
    feature_mask,
    gradient_mask,
    sobel_gradients,
    split_points,
)
from onboard.perception.lanes.ransac import least_squares_polynomial
from onboard.perception.lanes.topview import CAMERA_PROFILES, TopView, TopViewConfig

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lanes" / "highway_frames"
CAMERA_CAL = DATA / "camera_cal"


# -- top view -----------------------------------------------------------------------------
@pytest.mark.parametrize("profile", sorted(CAMERA_PROFILES))
def test_homography_round_trip(profile: str) -> None:
    tv = TopView(CAMERA_PROFILES[profile])
    rng = np.random.default_rng(3)
    top = rng.uniform([0, 0], [1280, 720], size=(200, 2))
    np.testing.assert_allclose(tv.to_top(tv.to_image(top)), top, atol=1e-6)
    image = rng.uniform([0, 460], [1280, 720], size=(200, 2))
    np.testing.assert_allclose(tv.to_image(tv.to_top(image)), image, atol=1e-6)
    # the configured correspondences themselves
    np.testing.assert_allclose(tv.to_top(np.array(tv.config.src)), np.array(tv.config.dst), atol=1e-3)


def test_vertical_top_view_line_is_the_trapezoid_side() -> None:
    tv = TopView(CAMERA_PROFILES["udacity"])
    src = np.array(tv.config.src)
    pts = tv.boundary_image_points((0.0, 0.0, 320.0), (0.0, 720.0), count=30)
    assert np.all(np.diff(pts[:, 1]) >= 0), "ordered by image y"
    np.testing.assert_allclose(pts[0], src[0], atol=1e-3)
    np.testing.assert_allclose(pts[-1], src[3], atol=1e-3)
    # every point lies on the straight side src[0]–src[3]
    direction = (src[3] - src[0]) / np.linalg.norm(src[3] - src[0])
    rel = pts - src[0]
    assert np.max(np.abs(rel[:, 0] * direction[1] - rel[:, 1] * direction[0])) < 1e-4  # float32 corners


def test_warp_unwarp_maps_a_marked_point() -> None:
    tv = TopView(CAMERA_PROFILES["tusimple"])
    image = np.zeros((720, 1280), np.uint8)
    point = np.array([[700.0, 600.0]])
    cv2.circle(image, (700, 600), 4, 255, -1)
    top = tv.warp(image)
    ys, xs = np.nonzero(top > 128)
    expected = tv.to_top(point)[0]
    assert abs(xs.mean() - expected[0]) < 3 and abs(ys.mean() - expected[1]) < 3
    back = tv.unwarp(top)
    ys, xs = np.nonzero(back > 128)
    assert abs(xs.mean() - 700) < 3 and abs(ys.mean() - 600) < 3


def test_roi_polygon_is_the_trapezoid_cut_at_the_hood() -> None:
    cfg = CAMERA_PROFILES["tusimple"]
    np.testing.assert_allclose(TopView(cfg).roi_polygon(), np.array(cfg.src), atol=1e-3)
    udacity = TopView(CAMERA_PROFILES["udacity"])
    poly = udacity.roi_polygon(100.0)
    assert poly[2, 1] == pytest.approx(665.0) and poly[3, 1] == pytest.approx(665.0)
    assert poly[0, 0] < CAMERA_PROFILES["udacity"].src[0][0], "widened by the margin"
    mask = udacity.roi_mask()
    assert mask[600, 640] == 255 and mask[700, 640] == 0 and mask[300, 640] == 0


def test_topview_config_rejects_bad_quadrilaterals() -> None:
    with pytest.raises(ValueError, match="convex"):
        TopViewConfig(src=((600, 460), (700, 460), (200, 720), (1100, 720)))  # crossed corners
    with pytest.raises(ValueError, match="positive"):
        TopViewConfig(src=CAMERA_PROFILES["udacity"].src, xm_per_px=0.0)
    with pytest.raises(ValueError):
        TopView(CAMERA_PROFILES["udacity"]).to_top(np.zeros((3, 3)))


@pytest.mark.skipif(not DATA.is_dir(), reason="shared lane data absent")
@pytest.mark.parametrize("name", ["straight_lines1.jpg", "straight_lines2.jpg"])
def test_udacity_straight_lanes_are_parallel_in_the_top_view(name: str) -> None:
    """The measured trapezoid makes the straight frames' lane lines vertical and 640 px apart."""
    rgb = cv2.cvtColor(cv2.imread(str(DATA / "test_images" / name)), cv2.COLOR_BGR2RGB)
    top = TopView(CAMERA_PROFILES["udacity"]).warp(undistort(rgb, load_camera("udacity")))
    mask = feature_mask(top, FeatureConfig())
    rows = slice(0, 650)
    centres = []
    for x0, x1 in ((220, 420), (860, 1060)):
        ys, xs = np.nonzero(mask[rows, x0:x1])
        a, b, c = least_squares_polynomial(np.column_stack([xs + x0, ys]))
        centres.append((a, b, c))
        assert abs(2 * a * 650 + b) < 0.05 and abs(b) < 0.05, "near-vertical line"
    width_px = centres[1][2] - centres[0][2]
    assert width_px == pytest.approx(640, abs=40)


# -- curvature ----------------------------------------------------------------------------
def test_curvature_of_a_parabola_vertex_is_exact() -> None:
    xm, ym = 3.7 / 640, 12.0 / 340
    a = 1e-4  # px⁻¹
    # x = a·y² (px) → X = (a·xm/ym²)·Y² → R at the vertex = ym² / (2·a·xm)
    assert radius_of_curvature_m((a, 0.0, 0.0), 0.0, xm, ym) == pytest.approx(ym**2 / (2 * a * xm), rel=1e-12)
    assert radius_of_curvature_m((0.0, 0.3, 100.0), 500.0, xm, ym) == math.inf


@pytest.mark.parametrize("radius_m", [150.0, 500.0, 2000.0])
def test_curvature_against_a_circle_of_known_radius(radius_m: float) -> None:
    """Points of a circular arc (metres) → pixels → parabola fit → R at the bottom row ≈ the circle's radius."""
    xm, ym = 3.7 / 640, 12.0 / 340
    bottom_px = 720.0
    y_m = np.linspace(0.0, 720 * ym, 200)
    y_bottom_m = bottom_px * ym
    # circle tangent to the vertical at the bottom row, centre to its right
    x_m = 5.0 + radius_m - np.sqrt(radius_m**2 - (y_m - y_bottom_m) ** 2)
    coeffs = least_squares_polynomial(np.column_stack([x_m / xm, y_m / ym]))
    # over a 25 m arc the parabola approximates the circle; at the tangent point within 2 %
    assert radius_of_curvature_m(coeffs, bottom_px, xm, ym) == pytest.approx(radius_m, rel=0.02)


def test_curvature_formula_against_three_point_circle() -> None:
    """R from the corrected eq. 6 at a sloped point equals the circumradius of three close points on the curve."""
    a, b, c = 2e-3, 0.4, 10.0
    y0, h = 30.0, 1e-3
    pts = np.array([[a * y * y + b * y + c, y] for y in (y0 - h, y0, y0 + h)])
    p, q, r = pts
    ab, bc, ca = np.linalg.norm(p - q), np.linalg.norm(q - r), np.linalg.norm(r - p)
    area = 0.5 * abs((q - p)[0] * (r - p)[1] - (q - p)[1] * (r - p)[0])
    circumradius = ab * bc * ca / (4 * area)
    assert radius_of_curvature_m((a, b, c), y0, 1.0, 1.0) == pytest.approx(circumradius, rel=1e-4)


def test_lateral_offset_sign_and_value() -> None:
    xm = 3.7 / 640
    left, right = (0.0, 0.0, 320.0), (0.0, 0.0, 960.0)
    assert lateral_offset_m(left, right, 720.0, 700.0, xm) == pytest.approx(60 * xm)
    assert lateral_offset_m(left, right, 720.0, 600.0, xm) == pytest.approx(-40 * xm)
    assert lane_width_m(left, right, 720.0, xm) == pytest.approx(3.7)


# -- calibration --------------------------------------------------------------------------
def test_calibration_json_round_trip(tmp_path: Path) -> None:
    cal = CameraCalibration(
        matrix=((1000.0, 0.0, 640.0), (0.0, 1000.0, 360.0), (0.0, 0.0, 1.0)),
        distortion=(-0.2, 0.05, 0.0, 0.0, 0.0),
        image_size=(1280, 720),
        rms_error_px=0.5,
        boards_used=("a.jpg",),
    )
    path = tmp_path / "cam.json"
    cal.save(path)
    assert CameraCalibration.load(path) == cal
    path.write_text('{"matrix": [[1, 0]]}')
    with pytest.raises(ValueError, match=r"cam\.json"):
        CameraCalibration.load(path)
    path.write_text("not json")
    with pytest.raises(ValueError, match="JSON"):
        CameraCalibration.load(path)
    with pytest.raises(ValueError, match="no shipped calibration"):
        load_camera("nonexistent")


def test_undistort_matches_opencv() -> None:
    cal = load_camera("udacity")
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8), (9, 9), 3)
    ours = undistort(image, cal)
    reference = cv2.undistort(image, cal.camera_matrix, cal.distortion_coefficients)
    inner = (slice(40, -40), slice(40, -40))
    assert np.mean(np.abs(ours[inner].astype(int) - reference[inner].astype(int))) < 1.0


@pytest.mark.skipif(not CAMERA_CAL.is_dir(), reason="shared chessboards absent")
def test_calibration_from_the_shared_chessboards() -> None:
    paths = sorted(CAMERA_CAL.glob("*.jpg"))
    cal = calibrate_from_chessboards(paths, (9, 6))
    assert cal.image_size == (1280, 720)
    assert cal.rms_error_px < 1.5
    assert len(cal.boards_used) >= 15
    skipped = " ".join(cal.boards_skipped)
    assert "calibration1.jpg" in skipped  # board cut by the frame edge
    assert any("resized from 1281×721" in name for name in cal.boards_used)
    # barrel distortion of a wide-angle lens
    assert cal.distortion[0] < 0
    shipped = load_camera("udacity")
    np.testing.assert_allclose(cal.camera_matrix, shipped.camera_matrix, rtol=1e-3)
    # undistortion straightens the chessboard's rows
    gray = cv2.imread(str(CAMERA_CAL / "calibration2.jpg"), cv2.IMREAD_GRAYSCALE)
    found, corners = cv2.findChessboardCorners(gray, (9, 6))
    assert found
    straight = cv2.undistortPoints(corners, cal.camera_matrix, cal.distortion_coefficients, P=cal.camera_matrix)

    def row_residual(points: np.ndarray) -> float:
        res = []
        for row in points.reshape(6, 9, 2):
            centred = row - row.mean(axis=0)
            res.append(np.linalg.svd(centred, compute_uv=False)[-1] / math.sqrt(len(row)))
        return float(np.mean(res))

    assert row_residual(straight) < 0.6 * row_residual(corners)


# -- features -----------------------------------------------------------------------------
def test_sobel_gradients_of_a_plane_follow_eqs_1_to_4() -> None:
    """I = 3x + 4y: Gx = 8·3, Gy = 8·4 (kernel weights 1+2+1 over a 2 px difference), G = 40, θ = atan(4/3)."""
    ys, xs = np.mgrid[0:20, 0:20]
    image = (3 * xs + 4 * ys).astype(np.uint8)
    grad = sobel_gradients(image)
    inner = (slice(2, -2), slice(2, -2))
    assert np.all(grad.gx[inner] == 24) and np.all(grad.gy[inner] == 32)
    np.testing.assert_allclose(grad.magnitude[inner], 40.0)
    np.testing.assert_allclose(grad.direction[inner], math.atan(4 / 3), rtol=1e-6)
    rising, falling = gradient_mask(grad, 39.0, math.atan(4 / 3) + 0.01)
    assert np.all(rising[inner] == 255) and not falling.any()
    rising, _ = gradient_mask(grad, 41.0, math.pi / 2)
    assert not rising[inner].any(), "below the magnitude threshold"
    rising, _ = gradient_mask(grad, 10.0, 0.8)
    assert not rising[inner].any(), "too far from a vertical edge"


def _synthetic_road() -> np.ndarray:
    top = np.full((720, 1280, 3), (70, 70, 75), np.uint8)
    top[:, 310:330] = (235, 235, 235)  # white marking
    top[:, 950:972] = (220, 190, 30)  # yellow marking (RGB)
    top[:, 1100:] //= 2  # a shadow edge: one-sided step
    return top


def test_feature_mask_finds_white_and_yellow_markings_only() -> None:
    mask = feature_mask(_synthetic_road(), FeatureConfig()) > 0
    cols = np.nonzero(mask.any(axis=0))[0]
    assert set(cols) <= set(range(305, 336)) | set(range(945, 978))
    assert mask[:, 305:336].any(axis=1).mean() > 0.95
    assert mask[:, 945:978].any(axis=1).mean() > 0.95
    unpaired = feature_mask(_synthetic_road(), FeatureConfig(pair_edges=False)) > 0
    assert unpaired[:, 1095:1105].any(), "the shadow edge is an edge, dropped only by the pairing"


def test_split_points_by_column_and_by_midline() -> None:
    mask = np.zeros((10, 20), np.uint8)
    mask[2, 3] = mask[5, 15] = mask[8, 9] = 255
    left, right = split_points(mask, 10.0)
    assert left.tolist() == [[3.0, 2.0], [9.0, 8.0]] and right.tolist() == [[15.0, 5.0]]
    midline = np.full(10, 10.0)
    midline[8] = 5.0
    left, right = split_points(mask, midline)
    assert left.tolist() == [[3.0, 2.0]] and sorted(right.tolist()) == [[9.0, 8.0], [15.0, 5.0]]


@given(
    st.recursive(
        st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
        lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=6),
        max_leaves=20,
    )
)
@settings(max_examples=200, deadline=None)
def test_calibration_from_arbitrary_json_is_valid_or_a_value_error(data: object) -> None:
    for candidate in (data, {"matrix": data, "distortion": data, "image_size": data, "rms_error_px": data}):
        try:
            cal = CameraCalibration.from_dict(candidate)  # type: ignore[arg-type]
        except ValueError:
            continue
        assert np.all(np.isfinite(cal.camera_matrix)) and cal.image_size[0] > 0


def test_look_ahead_extends_reported_boundaries_beyond_the_trapezoid() -> None:
    """With look_ahead_m the boundary is sampled past the top view's far edge (y < 0), so its
    back-projected points reach image rows above the trapezoid's top; without, they stop there."""
    from dataclasses import replace

    from onboard.perception.lanes.topview import CAMERA_PROFILES, TopView

    base = CAMERA_PROFILES["tusimple"]
    top_row = base.src[0][1]
    straight = (0.0, 0.0, 320.0)  # the left boundary of the rectangle, a straight lane
    near = TopView(replace(base, look_ahead_m=0.0))
    far = TopView(replace(base, look_ahead_m=20.0))
    assert far.far_y == pytest.approx(-20.0 / base.ym_per_px)
    pts_near = near.boundary_image_points(straight, (near.far_y, 720.0))
    pts_far = far.boundary_image_points(straight, (far.far_y, 720.0))
    assert pts_near[:, 1].min() == pytest.approx(top_row, abs=1.0)
    assert pts_far[:, 1].min() < top_row - 20.0
    # the extension continues the same straight image line towards the vanishing point
    slope = np.polyfit(pts_near[:, 1], pts_near[:, 0], 1)
    assert np.allclose(np.polyval(slope, pts_far[:, 1]), pts_far[:, 0], atol=0.5)
    with pytest.raises(ValueError, match="look_ahead_m"):
        replace(base, look_ahead_m=-1.0)
