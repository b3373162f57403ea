"""The head's meta-training: Reptile's outer step on a toy problem with a known answer, the
synthetic sequences (objects from label masks, boxes inside the frame, seeded), and a short run
that resumes to exactly where a straight run gets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models_onnx.tracking import synthetic
from models_onnx.tracking.train import ReptileConfig, epsilon_at, outer_step, train


def _adapt(theta: np.ndarray, optimum: np.ndarray, steps: int, lr: float) -> np.ndarray:
    """k steps of gradient descent on ½‖θ − c‖²: θ̃ = c + (1 − lr)^k (θ − c)."""
    for _ in range(steps):
        theta = theta - lr * (theta - optimum)
    return theta


def test_reptile_outer_step_by_hand_and_its_fixed_point_on_quadratic_tasks() -> None:
    theta = {"w5": np.array([4.0, -2.0]), "mean5": np.array([9.0])}
    optimum = np.array([1.0, 1.0])
    adapted = {"w5": _adapt(theta["w5"], optimum, 3, 0.5), "mean5": np.array([0.0])}
    np.testing.assert_allclose(adapted["w5"], optimum + 0.125 * (theta["w5"] - optimum))  # (1 − 0.5)³
    stepped = outer_step(theta, adapted, 0.4)
    np.testing.assert_allclose(stepped["w5"], theta["w5"] + 0.4 * (adapted["w5"] - theta["w5"]))
    assert stepped["mean5"][0] == 9.0  # statistics are not stepped
    # Tasks whose optima scatter around c* = (2, −1): Reptile settles at their mean.
    rng = np.random.default_rng(0)
    optima = np.array([2.0, -1.0]) + rng.normal(0, 1.0, (4000, 2))
    config = ReptileConfig(iterations=len(optima), outer_step_start=0.5, outer_step_end=0.001)
    params = {"w5": np.zeros(2)}
    for i, c in enumerate(optima):
        params = outer_step(params, {"w5": _adapt(params["w5"], c, 5, 0.1)}, epsilon_at(i, config))
    np.testing.assert_allclose(params["w5"], optima.mean(axis=0), atol=0.1)


def test_objects_are_the_label_masks_connected_regions_large_enough() -> None:
    image = np.zeros((60, 80, 3), np.uint8)
    label = np.zeros((60, 80), np.uint8)
    label[10:40, 5:25] = synthetic.OBJECT_CLASSES["Car"]  # 30×20: kept
    label[50:55, 60:64] = synthetic.OBJECT_CLASSES["Pedestrian"]  # 5×4: too small
    label[5:30, 50:70] = 3  # road: not an object class
    cuts = synthetic.objects_in(image, label, synthetic.SyntheticConfig())
    assert [(c.kind, c.mask.shape) for c in cuts] == [("Car", (30, 20))]


@pytest.fixture(scope="module")
def source() -> synthetic.SyntheticSource:
    try:
        return synthetic.SyntheticSource("val", synthetic.SyntheticConfig(frames=6))
    except FileNotFoundError as exc:
        pytest.skip(f"CamVid not available: {exc}")


def test_synthetic_sequences_keep_the_target_in_the_frame_and_are_seeded(source: synthetic.SyntheticSource) -> None:
    a = synthetic.make_sequence(source, np.random.default_rng(3))
    b = synthetic.make_sequence(source, np.random.default_rng(3))
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames, strict=True))
    for seed in range(5):
        sequence = synthetic.make_sequence(source, np.random.default_rng(seed))
        assert len(sequence.frames) == 6 and sequence.frames[0].shape == (360, 480, 3)
        boxes = sequence.boxes
        assert np.all(boxes[:, 2:] >= 8)
        assert np.all(boxes[:, 0] >= 0) and np.all(boxes[:, 0] + boxes[:, 2] <= 480)
        assert np.all(boxes[:, 1] >= 0) and np.all(boxes[:, 1] + boxes[:, 3] <= 360)


def test_a_resumed_run_ends_where_a_straight_run_does(tmp_path: Path, source: synthetic.SyntheticSource) -> None:
    config = ReptileConfig(iterations=6, dev_tasks=2, dev_frames=3, dev_every=3, checkpoint_every=3, task_frames=3,
                           tracking_dev_sequences=1, tracking_dev_frames=4)
    straight = train(tmp_path / "straight", config, resume=False, threads=1)
    train(tmp_path / "resumed", config, resume=False, threads=1, stop_after=4)
    assert (tmp_path / "resumed" / "checkpoint.npz").is_file()
    resumed = train(tmp_path / "resumed", config, resume=True, threads=1)
    assert resumed["iterations_done"] == straight["iterations_done"] == 6
    assert resumed["curve"] == straight["curve"]
    assert resumed["tracking_dev_auc"] == straight["tracking_dev_auc"] and set(straight["tracking_dev_auc"]) == \
        {"final", "best_candidate_score", "random_init"}
    with np.load(tmp_path / "straight" / "checkpoint.npz") as a, np.load(tmp_path / "resumed" / "checkpoint.npz") as b:
        for key in a.files:
            if key.startswith("p_"):
                np.testing.assert_array_equal(a[key], b[key])
