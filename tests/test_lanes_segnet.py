"""The lane-marking SegNet: renderer, training code, sliding windows and the SegNet lane method."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from models_onnx.lanes.render import (
    WHITE,
    Camera,
    Car,
    Marking,
    RenderedRoads,
    RenderSettings,
    RoadScene,
    random_scene,
    render_sample,
    render_scene,
)
from onboard.perception.lanes.sliding_windows import SlidingWindowConfig, find_lane_pixels, fit_boundary
from onboard.runtime.models import LoadedModel

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lanes"
HIGHWAY = DATA / "highway_frames" / "test_images"


# -- renderer ---------------------------------------------------------------------------------

def test_seeded_renders_are_equal_and_seeds_differ() -> None:
    image_a, mask_a = render_sample(7)
    image_b, mask_b = render_sample(7)
    image_c, _ = render_sample(8)
    assert image_a.shape == (176, 320, 3) and image_a.dtype == np.uint8
    assert mask_a.shape == (176, 320) and set(np.unique(mask_a)) <= {0, 1}
    np.testing.assert_array_equal(image_a, image_b)
    np.testing.assert_array_equal(mask_a, mask_b)
    assert not np.array_equal(image_a, image_c)


def _straight_scene(**changes: object) -> RoadScene:
    scene = RoadScene(camera=Camera(focal_px=1150.0, height_m=1.5, horizon_row=400.0),
                      markings=(Marking(offset_m=1.85, width_m=0.15, colour=WHITE, pattern="solid"),
                                Marking(offset_m=-1.85, width_m=0.15, colour=WHITE, pattern="dashed", dash_m=3.0,
                                        gap_m=9.0)),
                      road_left_m=-5.5, road_right_m=5.5, lane_centres_m=(0.0,), surface=(0.3, 0.3, 0.3),
                      lighting="day", texture_seed=3)
    return replace(scene, **changes)


def test_mask_is_the_projected_marking_geometry_and_lies_on_paint() -> None:
    scene = _straight_scene()
    image, mask = render_scene(scene, RenderSettings(720, 1280, supersample=1, effects=False))
    camera = scene.camera
    # The solid marking's centre line, projected by hand: u = cx + f·X/z_c on the rows below the horizon.
    z = np.array([6.0, 10.0, 20.0, 40.0])
    pts = camera.project(np.full_like(z, 1.85), np.full_like(z, camera.height_m), z, 1.0)
    for distance, (u, v) in zip(z, pts, strict=True):
        row = mask[int(v)]
        assert row[round(u)] == 1, f"marking centre at ({u:.1f}, {v:.1f}) not in the mask"
        painted = np.flatnonzero(row[int(u) - 100:int(u) + 100])
        # The painted width in pixels is the marking width (0.15 m) at that depth.
        depth = camera.height_m * math.sin(camera.pitch_rad) + distance * math.cos(camera.pitch_rad)
        assert abs(len(painted) - camera.focal_px * 0.15 / depth) <= 1.5
    assert mask[:int(camera.horizon_row)].sum() == 0  # nothing above the horizon
    # Mask pixels are paint: far brighter than the asphalt between the markings, which is not in the mask.
    brightness = image.astype(float).mean(axis=2)
    x, _, hit = camera.ground_rays(720, 1280)
    between = hit & (np.abs(x) < 1.7)
    assert brightness[mask == 1].min() > 120
    assert mask[between].sum() == 0 and np.percentile(brightness[between], 99.9) < 110


def test_occluders_only_remove_marking_pixels() -> None:
    scene = _straight_scene(cars=(Car(offset_m=1.5, distance_m=12.0, width_m=2.0, height_m=1.6, length_m=4.5,
                                      colour=(0.6, 0.1, 0.1)),))
    settings = RenderSettings(180, 320, supersample=2, effects=False)
    _, clean = render_scene(scene, settings)
    _, occluded = render_scene(scene, replace(settings, effects=True))
    assert np.all(occluded <= clean)
    assert occluded.sum() < clean.sum()  # the car hides part of the right marking
    for seed in range(5):  # random scenes too
        rng = np.random.default_rng(seed)
        scene = random_scene(rng)
        assert np.all(render_scene(scene, replace(settings, effects=True))[1] <= render_scene(scene, settings)[1])


def test_rendered_roads_set_is_indexed_by_seed() -> None:
    roads = RenderedRoads(3, base_seed=40, settings=RenderSettings(90, 160))
    image, mask = roads[1]
    expected_image, expected_mask = render_sample(41, RenderSettings(90, 160))
    np.testing.assert_array_equal(image, expected_image)
    np.testing.assert_array_equal(mask, expected_mask)
    images, masks = roads.batch(np.array([0, 2]))
    assert images.shape == (2, 90, 160, 3) and masks.shape == (2, 90, 160)
    with pytest.raises(IndexError):
        roads[3]


def test_render_settings_refuse_nonsense() -> None:
    with pytest.raises(ValueError):
        RenderSettings(0, 320)
    with pytest.raises(ValueError):
        RenderSettings(176, 320, supersample=0)


# -- training helpers -------------------------------------------------------------------------

def test_pool_seeds_refresh_a_share_per_epoch_and_stay_out_of_validation() -> None:
    pytest.importorskip("torch")
    from models_onnx.lanes.train import VAL_SEED_BASE, LaneTrainConfig, pool_seeds

    train = LaneTrainConfig(pool_size=100, refresh_every=10)
    first, second = pool_seeds(train, 1), pool_seeds(train, 2)
    assert len(np.unique(first)) == 100
    assert int((first != second).sum()) == 10
    assert np.array_equal(pool_seeds(train, 1), first)
    assert pool_seeds(train, 50).max() < VAL_SEED_BASE


def test_lane_scores_on_hand_made_masks() -> None:
    pytest.importorskip("torch")
    from models_onnx.lanes.train import LaneCounts

    truth = np.zeros((50, 50), np.uint8)
    truth[:, 20:23] = 1  # 150 pixels
    shifted = np.roll(truth, 3, axis=1)  # the same line 3 px to the right: no overlap
    counts = LaneCounts()
    counts.add(shifted, truth, tolerance_px=2)
    scores = counts.scores()
    assert scores["iou"] == 0.0 and scores["f1"] == 0.0
    assert 0.3 < scores["tolerant_f1"] < 0.8  # within 2 px: two of the three columns on each side
    exact = LaneCounts()
    exact.add(truth, truth, tolerance_px=2)
    assert exact.scores()["iou"] == 1.0 and exact.scores()["tolerant_f1"] == 1.0
    half = LaneCounts()
    predicted = truth.copy()
    predicted[:25] = 0
    half.add(predicted, truth, tolerance_px=0)
    assert half.scores()["precision"] == 1.0 and half.scores()["recall"] == pytest.approx(0.5)


def test_tiny_training_run_writes_a_resumable_run(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from models_onnx.lanes.train import LaneTrainConfig, train_run
    from models_onnx.segnet.model import SegNetConfig

    model = SegNetConfig(num_classes=2, width=0.0625, depth=2, input_height=32, input_width=64)
    train = LaneTrainConfig(epochs=1, batch_size=2, pool_size=2, val_renders=2, supersample=1)
    run = tmp_path / "run"
    result = train_run(run, model, train, threads=1, tusimple_root=tmp_path / "absent", progress=False)
    assert result["epochs_done"] == 1 and result["best_epoch"] == 1
    for name in ("config.json", "last.pt", "best.pt", "log.jsonl", "pool_images.npy"):
        assert (run / name).is_file(), name
    assert 0.0 <= result["rendered_val"]["iou"] <= 1.0
    again = train_run(run, model, train, threads=1, tusimple_root=tmp_path / "absent", progress=False)
    assert again["epochs_done"] == 1  # resumed, nothing left to do
    with pytest.raises(SystemExit):
        train_run(run, model, replace(train, epochs=2, learning_rate=1e-2), threads=1,
                  tusimple_root=tmp_path / "absent", progress=False)


# -- sliding windows --------------------------------------------------------------------------

def _draw_parabola(mask: np.ndarray, coeffs: tuple[float, float, float], half_width: float,
                   dash_period: int | None = None) -> None:
    ys = np.arange(mask.shape[0])
    xs = coeffs[0] * ys**2 + coeffs[1] * ys + coeffs[2]
    cols = np.arange(mask.shape[1])
    for y, x in zip(ys, xs, strict=True):
        if dash_period and (y // dash_period) % 3 == 2:  # dashes 2/3 on, 1/3 off
            continue
        mask[y, np.abs(cols - x) <= half_width] = 1


def test_sliding_windows_recover_known_parabolas() -> None:
    left = (2.0e-4, -0.12, 350.0)
    right = (2.0e-4, -0.12, 990.0)
    mask = np.zeros((720, 1280), np.uint8)
    _draw_parabola(mask, left, 10.0)
    _draw_parabola(mask, right, 10.0, dash_period=80)
    pixels = find_lane_pixels(mask, SlidingWindowConfig())
    ys = np.linspace(0, 719, 50)
    for found, truth in ((pixels.left, left), (pixels.right, right)):
        fit = fit_boundary(found)
        assert fit is not None
        error = np.polyval(fit, ys) - np.polyval(truth, ys)
        assert np.abs(error).max() < 2.0, f"fit {fit} vs {truth}"
    assert pixels.left is not None and pixels.left.windows_with_pixels == SlidingWindowConfig().windows


def test_sliding_windows_ignore_far_clutter_and_handle_an_empty_mask() -> None:
    mask = np.zeros((720, 1280), np.uint8)
    _draw_parabola(mask, (0.0, 0.0, 400.0), 8.0)
    mask[100:140, 900:1100] = 1  # a blob high up on the right: outside the bottom-half histogram
    pixels = find_lane_pixels(mask)
    assert pixels.right is None and fit_boundary(pixels.left) is not None
    empty = find_lane_pixels(np.zeros((720, 1280), np.uint8))
    assert empty.left is None and empty.right is None and fit_boundary(None) is None


def test_sliding_window_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError):
        SlidingWindowConfig(windows=0)
    with pytest.raises(ValueError):
        SlidingWindowConfig(histogram_fraction=0.0)


# -- the SegNet lane method --------------------------------------------------------------------

def _shipped_lane_model() -> LoadedModel:
    from onboard.runtime.models import Manifest, SessionConfig, load_model

    manifest = Manifest.load()
    if "segnet_lanes" not in manifest.names():
        pytest.skip("segnet_lanes is not in the manifest")
    return load_model("segnet_lanes", SessionConfig(intra_op_threads=2), manifest)


def test_segnet_method_finds_the_ego_lane_on_a_real_highway_frame() -> None:
    from onboard.perception.lanes.calibration import CAMERAS_DIR, CameraCalibration
    from onboard.perception.lanes.segnet_method import SegnetLaneDetector
    from onboard.perception.lanes.topview import CAMERA_PROFILES

    if not (HIGHWAY / "straight_lines1.jpg").is_file():
        pytest.skip(f"highway frames not available under {HIGHWAY}")
    detector = SegnetLaneDetector(_shipped_lane_model(), None, CAMERA_PROFILES["udacity"],
                                  CameraCalibration.load(CAMERAS_DIR / "udacity.json"))
    for name in ("straight_lines1.jpg", "straight_lines2.jpg", "test1.jpg"):
        image = cv2.cvtColor(cv2.imread(str(HIGHWAY / name)), cv2.COLOR_BGR2RGB)
        frame = detector.detect(image)
        assert frame.found, f"{name}: both ego boundaries expected"
        assert frame.offset_m is not None and abs(frame.offset_m) < 0.8, f"{name}: offset {frame.offset_m}"
        assert frame.radius_m is not None and frame.radius_m > 150.0
        bottom_left = frame.left.image_points[-1]
        bottom_right = frame.right.image_points[-1]
        assert bottom_left[0] < 640 < bottom_right[0]
        assert {"preprocess", "inference", "threshold", "warp", "windows", "fit"} <= set(frame.timings_ms)
        drawn = detector.draw(image, frame)
        assert drawn.shape == (720, 1280, 3) and drawn.dtype == np.uint8


def test_segnet_method_refuses_a_model_without_a_lane_class() -> None:
    from onboard.perception.lanes.segnet_method import SegnetLaneConfig, SegnetLaneDetector
    from onboard.runtime.models import Manifest, ModelError, SessionConfig, load_model

    manifest = Manifest.load()
    if "segnet_camvid" not in manifest.names():
        pytest.skip("segnet_camvid is not in the manifest")
    with pytest.raises(ModelError, match="lane_marking"):
        SegnetLaneDetector(load_model("segnet_camvid", SessionConfig(intra_op_threads=1), manifest))
    with pytest.raises(ValueError):
        SegnetLaneConfig(threshold=1.5)


def test_segnet_method_rejects_a_bad_image() -> None:
    from onboard.perception.lanes.segnet_method import SegnetLaneDetector

    detector = SegnetLaneDetector(_shipped_lane_model())
    with pytest.raises(ValueError):
        detector.detect(np.zeros((720, 1280), np.uint8))
