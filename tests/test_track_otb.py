"""The OTB sequences, box files and one-pass metrics (onboard.perception.tracking.otb), checked
against hand-worked cases, and the one-pass run with a scripted tracker."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.perception.tracking import otb
from onboard.perception.tracking.otb import (
    PRECISION_THRESHOLDS_PX,
    SUCCESS_THRESHOLDS,
    OtbFormatError,
    find_sequences,
    load_sequence,
    mean_score,
    read_boxes,
    run_one_pass,
    score_sequence,
    success_curve,
    write_boxes,
)
from onboard.perception.tracking.types import Box, iou

GT = [0.0, 0.0, 10.0, 10.0]


# ------------------------------------------------------------------------------------ metrics
def test_thresholds_are_the_toolkits() -> None:
    assert len(SUCCESS_THRESHOLDS) == 21 and SUCCESS_THRESHOLDS[0] == 0.0 and SUCCESS_THRESHOLDS[-1] == 1.0
    assert np.allclose(np.diff(SUCCESS_THRESHOLDS), 0.05)
    assert list(PRECISION_THRESHOLDS_PX) == list(range(51))


def test_iou_of_known_boxes() -> None:
    # Half a box's width apart: intersection 50, union 150.
    assert iou(np.array([0, 0, 10, 10]), np.array([5, 0, 10, 10]))[0] == pytest.approx(1 / 3)
    # A 10×6.2 box inside a 10×10 one: 62 / 100.
    assert iou(np.array([0, 0, 10, 6.2]), np.array(GT))[0] == pytest.approx(0.62)
    # Touching at an edge, disjoint, identical.
    assert iou(np.array([[10, 0, 10, 10], [50, 50, 5, 5], GT]), np.array(GT)).tolist() == [0.0, 0.0, 1.0]


def test_a_frame_succeeds_only_above_the_threshold() -> None:
    assert SUCCESS_THRESHOLDS[10] == 0.5
    curve = success_curve(np.array([0.5]))
    assert curve[9] == 1.0 and curve[10] == 0.0  # 0.5 > 0.45 succeeds, 0.5 > 0.5 does not


def test_four_frame_success_curve_and_auc_by_hand() -> None:
    # Frame 1 is the given box (IoU 1); then IoU 0.62, 1/3 and 0.
    boxes = np.array([GT, [0, 0, 10, 6.2], [5, 0, 10, 10], [100, 100, 10, 10]], float)
    score = score_sequence(boxes, np.array([GT] * 4))
    assert score.iou == pytest.approx([1.0, 0.62, 1 / 3, 0.0])
    # t = 0 … 0.30 (7 thresholds): 3 of 4 frames; 0.35 … 0.60 (6): 2; 0.65 … 0.95 (7): 1; t = 1: none.
    expected = [0.75] * 7 + [0.5] * 6 + [0.25] * 7 + [0.0]
    assert score.success == pytest.approx(expected)
    assert score.auc == pytest.approx((7 * 0.75 + 6 * 0.5 + 7 * 0.25) / 21)  # = 10/21
    assert score.frames == 4


def test_precision_at_20_px_around_the_threshold() -> None:
    gt = np.array([GT] * 3)
    boxes = np.array([[19.9, 0, 10, 10], [20.0, 0, 10, 10], [20.1, 0, 10, 10]])
    score = score_sequence(boxes, gt)
    assert score.centre_error == pytest.approx([19.9, 20.0, 20.1])
    assert score.precision_20 == pytest.approx(2 / 3)  # <= 20 px counts, 20.1 does not
    assert score.precision[19] == 0.0 and score.precision[21] == 1.0


def test_invalid_ground_truth_rows_are_left_out() -> None:
    gt = np.array([GT, [0, 0, 0, 10], [math.nan] * 4, [0, 0, 10, -1], GT])
    boxes = np.array([GT, GT, GT, GT, [200, 200, 10, 10]])
    score = score_sequence(boxes, gt)
    assert score.frames == 2
    assert np.isnan(score.iou[1:4]).all() and np.isnan(score.centre_error[1:4]).all()
    assert score.success[0] == 0.5 and score.precision_20 == 0.5  # 1 of the 2 valid frames
    assert score.auc == pytest.approx(20 / 21 / 2)  # frame 1 succeeds at every t but 1.0


def test_a_non_finite_tracker_box_scores_nothing() -> None:
    score = score_sequence(np.array([GT, [math.nan] * 4]), np.array([GT, GT]))
    assert score.iou.tolist() == [1.0, 0.0] and score.centre_error[1] == math.inf
    assert score.precision_20 == 0.5


def test_mean_is_over_sequences() -> None:
    good = score_sequence(np.array([GT]), np.array([GT]))
    bad = score_sequence(np.array([GT, [50, 50, 10, 10], [50, 50, 10, 10]]), np.array([GT] * 3))
    auc, p20 = mean_score([good, bad])
    assert auc == pytest.approx((good.auc + bad.auc) / 2)
    assert p20 == pytest.approx((1.0 + 1 / 3) / 2)
    assert all(math.isnan(v) for v in mean_score([]))


# ------------------------------------------------------------------------------------ box files
def test_box_file_round_trip_is_1_based(tmp_path: Path) -> None:
    boxes = np.array([[0, 0, 10, 20], [4.5, 3.25, 7, 8]])
    path = tmp_path / "boxes.txt"
    write_boxes(path, boxes)
    assert path.read_text() == "1.00,1.00,10.00,20.00\n5.50,4.25,7.00,8.00\n"
    assert read_boxes(path) == pytest.approx(boxes)


def test_read_boxes_takes_commas_tabs_and_spaces(tmp_path: Path) -> None:
    path = tmp_path / "gt.txt"
    path.write_text("1,2,3,4\n2\t3\t4\t5\n\n3 4  5 6\r\n4,\t5, 6,7")
    assert read_boxes(path).tolist() == [[0, 1, 3, 4], [1, 2, 4, 5], [2, 3, 5, 6], [3, 4, 6, 7]]


# ------------------------------------------------------------------------------------ sequences
def _sequence(folder: Path, images: int, gt_text: str, size: tuple[int, int] = (40, 30)) -> Path:
    (folder / "img").mkdir(parents=True)
    for i in range(images):
        frame = np.full((size[1], size[0], 3), (255, 0, 0), np.uint8)  # pure blue in BGR
        assert cv2.imwrite(str(folder / "img" / f"{i + 1:04d}.jpg"), frame)
    (folder / "groundtruth_rect.txt").write_text(gt_text)
    return folder


def test_load_sequence_uses_as_many_frames_as_boxes(tmp_path: Path) -> None:
    folder = _sequence(tmp_path / "Tiny", 5, "1,2,10,12\n2\t3\t10\t12\n3 4 10 12\n4,\t5,10,12\n")
    seq = load_sequence(folder)
    assert seq.name == "Tiny" and len(seq) == 4
    assert [p.name for p in seq.frames] == ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg"]
    assert seq.ground_truth.tolist() == [[0, 1, 10, 12], [1, 2, 10, 12], [2, 3, 10, 12], [3, 4, 10, 12]]
    assert seq.init_box == Box(0, 1, 10, 12)


def test_find_sequences_sorted_and_only_complete_folders(tmp_path: Path) -> None:
    _sequence(tmp_path / "b", 2, "1,1,5,5\n1,1,5,5\n")
    _sequence(tmp_path / "a", 1, "1,1,5,5\n")
    (tmp_path / "no_gt" / "img").mkdir(parents=True)
    (tmp_path / "notes.txt").write_text("x")
    assert [s.name for s in find_sequences(tmp_path)] == ["a", "b"]
    with pytest.raises(OtbFormatError, match="not a folder"):
        find_sequences(tmp_path / "missing")


@pytest.mark.parametrize(("images", "gt_text", "match"), [
    (3, "1,1,5,5\n1,1,five,5\n", r"groundtruth_rect\.txt line 2: '1,1,five,5'"),
    (3, "1,1,5,5\n1,1,5\n", r"groundtruth_rect\.txt line 2: 3 numbers"),
    (2, "1,1,5,5\n1,1,5,5\n1,1,5,5\n", r"2 images .* for 3 ground-truth boxes"),
    (2, "\n\n", r"groundtruth_rect\.txt: no boxes"),
    (2, "1,1,0,5\n1,1,5,5\n", r"line 1: the first frame's box"),
])
def test_format_errors_name_the_file(tmp_path: Path, images: int, gt_text: str, match: str) -> None:
    folder = _sequence(tmp_path / "Bad", images, gt_text)
    with pytest.raises(OtbFormatError, match=match):
        load_sequence(folder)


def test_a_folder_without_img_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "groundtruth_rect.txt").write_text("1,1,5,5\n")
    with pytest.raises(OtbFormatError, match="no img/ folder"):
        load_sequence(tmp_path)


# ------------------------------------------------------------------------------------ one pass
class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class _Scripted:
    """Returns its script's boxes in turn, advancing the fake clock 20 ms per update; a script entry
    that is an exception is raised."""

    name = "scripted"

    def __init__(self, script: list[object], clock: _Clock) -> None:
        self.script = list(script)
        self.clock = clock
        self.frames: list[np.ndarray] = []
        self.init_box: Box | None = None

    def init(self, frame: np.ndarray, box: Box) -> None:
        self.frames.append(frame)
        self.init_box = box

    def update(self, frame: np.ndarray) -> Box:
        self.frames.append(frame)
        self.clock.now += 0.02
        step = self.script.pop(0)
        if isinstance(step, Exception):
            raise step
        assert isinstance(step, Box)
        return step


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    fake = _Clock()
    monkeypatch.setattr(otb.time, "perf_counter", fake)
    return fake


def test_run_one_pass_with_a_scripted_tracker(tmp_path: Path, clock: _Clock) -> None:
    seq = load_sequence(_sequence(tmp_path / "S", 4, "1,1,10,10\n" * 4))
    tracker = _Scripted([Box(1, 1, 10, 10), Box(2, 2, 10, 10), Box(3, 3, 10, 10)], clock)
    calls: list[tuple[int, int | None]] = []
    result = run_one_pass(tracker, seq, progress=lambda done, total: calls.append((done, total)))
    assert tracker.init_box == Box(0, 0, 10, 10)
    assert result.boxes.tolist() == [[0, 0, 10, 10], [1, 1, 10, 10], [2, 2, 10, 10], [3, 3, 10, 10]]
    assert result.failure is None and result.failures == 0 and result.tracker == "scripted"
    assert result.update_s == pytest.approx([0.02] * 3)
    assert result.fps == pytest.approx(50.0)  # 3 frames after the first in 60 ms
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    frame = tracker.frames[0]
    assert frame.shape == (30, 40, 3) and frame[..., 2].mean() > 200 and frame[..., 0].mean() < 50  # RGB, blue


def test_a_raising_tracker_keeps_its_last_box(tmp_path: Path, clock: _Clock) -> None:
    seq = load_sequence(_sequence(tmp_path / "S", 5, "1,1,10,10\n" * 5))
    tracker = _Scripted([Box(1, 1, 10, 10), RuntimeError("lost the plot"), Box(9, 9, 9, 9)], clock)
    result = run_one_pass(tracker, seq)
    assert result.failure is not None and result.failure.frame == 2 and "lost the plot" in result.failure.error
    assert result.failures == 1
    assert result.boxes.tolist() == [[0, 0, 10, 10]] + [[1, 1, 10, 10]] * 4
    assert len(tracker.frames) == 3  # not called again after the failure
    assert result.fps == pytest.approx(50.0)  # two updates, 40 ms


def test_a_non_finite_box_is_a_failure(tmp_path: Path, clock: _Clock) -> None:
    seq = load_sequence(_sequence(tmp_path / "S", 3, "1,1,10,10\n" * 3))
    result = run_one_pass(_Scripted([Box(math.nan, 0, 10, 10), Box(1, 1, 1, 1)], clock), seq)
    assert result.failure is not None and result.failure.frame == 1 and "non-finite" in result.failure.error
    assert np.isfinite(result.boxes).all() and result.boxes.tolist() == [[0, 0, 10, 10]] * 3


def test_an_unreadable_frame_is_a_format_error(tmp_path: Path, clock: _Clock) -> None:
    folder = _sequence(tmp_path / "S", 2, "1,1,10,10\n" * 2)
    (folder / "img" / "0002.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(OtbFormatError, match=r"cannot read image .*0002\.jpg"):
        run_one_pass(_Scripted([Box(1, 1, 1, 1)], clock), load_sequence(folder))
