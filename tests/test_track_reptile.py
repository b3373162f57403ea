"""The Reptile tracker's online schedule on scripted scores (which update each frame triggers, how
many steps, the memory windows, the 0.1 blend), the box sampling, the regressor on a hand-made
case, and the tracker following a textured object over a textured background."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from onboard.perception.tracking import head
from onboard.perception.tracking.bbox_regression import BoxRegressor, BoxRegressorConfig
from onboard.perception.tracking.online import OnlineConfig, SampleMemory, next_update
from onboard.perception.tracking.reptile import ReptileTracker
from onboard.perception.tracking.samples import SampleSpec, draw, draw_by_iou
from onboard.perception.tracking.types import Box, TrackerError, iou


def test_failures_trigger_short_term_updates_and_every_tenth_frame_a_long_term_one() -> None:
    config = OnlineConfig()
    scores = {t: 1.0 for t in range(1, 31)}
    scores.update({3: -0.5, 17: 0.0, 20: -2.0})  # 0 counts as a failure; frame 20 fails on a long-term frame
    triggered = {t: next_update(t, s, config) for t, s in scores.items()}
    assert {t for t, u in triggered.items() if u == "short_term"} == {3, 17, 20}
    assert {t for t, u in triggered.items() if u == "long_term"} == {10, 30}


def _memory_with_frames(n: int, config: OnlineConfig) -> SampleMemory:
    memory = SampleMemory(config)
    for frame in range(n):  # features carry their frame index; negatives are negative
        memory.add(frame, np.full((2, 1, 5, 5), frame, np.float32), np.full((3, 1, 5, 5), -frame, np.float32))
    return memory


def test_memory_windows_are_the_papers() -> None:
    config = OnlineConfig()
    memory = _memory_with_frames(130, config)
    pos, neg = memory.window("short_term")
    assert set(pos[:, 0, 0, 0]) == set(range(110, 130)) and set(-neg[:, 0, 0, 0]) == set(range(110, 130))
    pos, neg = memory.window("long_term")
    assert set(pos[:, 0, 0, 0]) == set(range(30, 130))  # positives of the last 100 frames
    assert set(-neg[:, 0, 0, 0]) == set(range(110, 130))  # negatives of the last 20
    batch, labels = memory.batch("long_term", np.random.default_rng(0))
    assert len(batch) == 32 + 96 and labels.sum() == 32
    assert np.all(batch[labels == 1] >= 30) and np.all(batch[labels == 0] <= -110)


@dataclass
class _FixedPooler:
    channels: int = 4


def _tracker() -> ReptileTracker:
    tracker = ReptileTracker(_FixedPooler(), head.init_params(4, np.random.default_rng(0)))  # type: ignore[arg-type]
    tracker.params = {k: v.copy() for k, v in tracker.initial.items()}
    rng = np.random.default_rng(1)
    for frame in range(25):
        tracker.memory.add(frame, rng.normal(1, 0.5, (32, 4, 5, 5)).astype(np.float32),
                           rng.normal(-1, 0.5, (96, 4, 5, 5)).astype(np.float32))
    return tracker


def _adapted_by_hand(tracker: ReptileTracker, update: str, steps: int) -> head.Params:
    rng = np.random.default_rng(7)
    adapted = {k: v.copy() for k, v in tracker.params.items()}
    adam = head.Adam(tracker.config.adam)
    for _ in range(steps):
        features, labels = tracker.memory.batch(update, rng)  # type: ignore[arg-type]
        _, grads = head.loss_and_grads(adapted, features, labels)
        adam.step(adapted, grads)
    return adapted


@pytest.mark.parametrize("update", ["short_term", "long_term"])
def test_an_update_takes_five_steps_and_long_term_blends_a_tenth(update: str,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    tracker = _tracker()
    before = {k: v.copy() for k, v in tracker.params.items()}
    expected = _adapted_by_hand(tracker, update, 5)
    if update == "long_term":
        expected = head.interpolate(before, expected, 0.1)
    calls: list[int] = []
    real = head.loss_and_grads

    def counting(*args: object) -> tuple[float, head.Params]:
        calls.append(1)
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(head, "loss_and_grads", counting)
    tracker.rng = np.random.default_rng(7)
    tracker._update(update)  # type: ignore[arg-type]
    assert len(calls) == 5
    for name in head.TRAINED:
        np.testing.assert_allclose(tracker.params[name], expected[name], rtol=1e-5, atol=1e-7)
    assert np.abs(tracker.params["w5"] - before["w5"]).max() > 0


def test_candidates_spread_as_the_paper_says() -> None:
    box = Box(100.0, 100.0, 40.0, 60.0)  # r = 50
    boxes = draw(box, 20000, SampleSpec("gaussian", 0.6, 1.05, 1.0), np.random.default_rng(0))
    dx = boxes[:, 0] + boxes[:, 2] / 2 - 120.0
    log_scale = np.log(boxes[:, 2] / 40.0) / np.log(1.05)
    # 0.6·r·clip(0.5·N, −1, 1): σ = 0.3·r = 15 px before the clip at ±30 px (2σ); a normal clipped at
    # ±2σ keeps sqrt((2Φ(2) − 1) − 4φ(2) + 8(1 − Φ(2))) = 0.9595 of its σ
    clipped = 0.9595
    assert np.std(dx) == pytest.approx(15.0 * clipped, rel=0.02) and np.abs(dx).max() <= 30.0 + 1e-9
    assert np.std(log_scale) == pytest.approx(0.5 * clipped, rel=0.02)


def test_boxes_drawn_by_iou_lie_in_their_band() -> None:
    box = Box(50.0, 60.0, 30.0, 30.0)
    rng = np.random.default_rng(0)
    target = np.array(box.as_tuple())
    pos = draw_by_iou(box, 32, SampleSpec("gaussian", 0.1, 1.3, 1.0), rng, min_iou=0.7)
    neg = draw_by_iou(box, 96, SampleSpec("uniform", 1.0, 1.6, 1.0), rng, max_iou=0.3)
    assert len(pos) == 32 and iou(pos, target).min() >= 0.7
    assert len(neg) == 96 and iou(neg, target).max() <= 0.3


def test_the_regressor_learns_a_known_shift() -> None:
    """Features that are the box's offset from the target: the ridge recovers the correction."""
    rng = np.random.default_rng(0)
    target = np.array([100.0, 80.0, 40.0, 40.0])
    boxes = target + np.c_[rng.normal(0, 4, (200, 2)), np.zeros((200, 2))]
    features = np.c_[(target[:2] - boxes[:, :2]) / 40.0, rng.normal(0, 1, (200, 3))]
    regressor = BoxRegressor(BoxRegressorConfig(ridge=1.0))
    regressor.fit(features, boxes, target)
    test = target + np.array([[6.0, -5.0, 0.0, 0.0]])
    fixed = regressor.predict(np.c_[(target[:2] - test[:, :2]) / 40.0, np.zeros((1, 3))], test)
    assert np.abs(fixed[0] - target).max() < 1.0


def _sequence(n: int = 40, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    """A textured 48×64 object on a smooth random path over a textured 640×480 background."""
    rng = np.random.default_rng(seed)
    background = cv2.resize(rng.uniform(0, 255, (60, 80, 3)).astype(np.uint8), (640, 480),
                            interpolation=cv2.INTER_CUBIC)
    target = cv2.resize(rng.uniform(0, 255, (12, 8, 3)).astype(np.uint8), (48, 64), interpolation=cv2.INTER_NEAREST)
    frames, boxes = [], []
    for t in range(n):
        x, y = int(200 + 120 * np.sin(t / 15)), int(200 + 60 * np.cos(t / 11))
        frame = background.copy()
        frame[y:y + 64, x:x + 48] = target
        frames.append(frame)
        boxes.append((x, y, 48, 64))
    return frames, np.array(boxes, float)


@dataclass(frozen=True)
class _Options:
    threads: int = 1
    seed: int = 0


def test_the_tracker_follows_a_textured_object() -> None:
    frames, truth = _sequence()
    tracker = ReptileTracker.from_options(_Options(), head_init="random")  # no meta-learning: the ablation
    tracker.init(frames[0], Box(*truth[0]))
    overlaps = [iou(np.array(tracker.update(f).as_tuple()), g)[0] for f, g in zip(frames[1:], truth[1:], strict=True)]
    assert np.mean(overlaps) > 0.6 and min(overlaps) > 0.3
    assert any(u == "long_term" for _, u in tracker.updates)


def test_bad_initial_boxes_and_a_missing_head_are_clear_errors(tmp_path) -> None:
    frames, _ = _sequence(2)
    tracker = ReptileTracker.from_options(_Options(), head_init="random")
    with pytest.raises(TrackerError, match="width and height"):
        tracker.init(frames[0], Box(10.0, 10.0, 0.0, 20.0))
    with pytest.raises(TrackerError, match="update before init"):
        ReptileTracker.from_options(_Options(), head_init="random").update(frames[0])
    with pytest.raises(TrackerError, match="is not there"):
        ReptileTracker.from_options(_Options(), head_init=tmp_path / "none.npz")


def test_the_shipped_head_is_the_recorded_one_and_fits_the_feature_model() -> None:
    import hashlib
    import json
    from pathlib import Path

    from onboard.perception.tracking.reptile import HEAD_INIT, load_head

    models = Path(__file__).resolve().parents[1] / "models_onnx"
    record = json.loads((models / HEAD_INIT).with_suffix(".json").read_text())
    assert hashlib.sha256((models / HEAD_INIT).read_bytes()).hexdigest() == record["sha256"]
    assert record["feature_model"] == "tracker_features_v2" and len(record["commit"]) == 40
    assert "OTB never used" in record["data"] and record["chosen"] in record["tracking_dev_auc"]
    params = load_head(models / HEAD_INIT)
    assert params["w5"].shape == (48 * 9, head.FILTERS) and np.all(params["var5"] > 0)
    tracker = ReptileTracker.from_options(_Options())
    assert tracker.initial["wf"].shape == (head.FILTERS, 2)
