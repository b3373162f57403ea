"""The TuSimple metric on hand-made cases, its file formats, and lanes from instance masks."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.perception.lanes import tusimple
from onboard.perception.lanes.tusimple import ABSENT, TusimpleFormatError, TusimpleMetricConfig, TusimpleRecord
from onboard.perception.lanes.types import LaneBoundary

H = list(tusimple.DEFAULT_H_SAMPLES)  # 160..710, 56 rows
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lanes" / "tusimple_labelled"


def vertical(x: float) -> list[float]:
    return [float(x)] * len(H)


def slanted(x_at_710: float, slope: float) -> list[float]:
    """x = x_at_710 + slope·(y − 710): slope is dx/dy, so the lane's angle is atan(slope)."""
    return [x_at_710 + slope * (y - 710) for y in H]


def test_threshold_is_scaled_by_the_lanes_angle() -> None:
    assert tusimple.lane_angle(vertical(300), H) == pytest.approx(0.0)
    assert tusimple.lane_threshold(vertical(300), H) == pytest.approx(20.0)
    assert tusimple.lane_angle(slanted(900, 1.0), H) == pytest.approx(math.pi / 4)
    assert tusimple.lane_threshold(slanted(900, 1.0), H) == pytest.approx(20.0 * math.sqrt(2.0))
    # the fit uses labelled points only: absent ones (-2) do not bend the line
    lane = slanted(900, 1.0)
    lane[:10] = [ABSENT] * 10
    assert tusimple.lane_angle(lane, H) == pytest.approx(math.pi / 4)


def test_perfect_prediction_scores_one() -> None:
    gt = [vertical(300), slanted(1000, 0.8)]
    score = tusimple.score_image(gt, gt, H)
    assert (score.accuracy, score.fp, score.fn) == (1.0, 0.0, 0.0)
    assert score.found_lanes == 2 and score.best_prediction == (0, 1)


def test_25_px_shift_fails_on_a_vertical_lane() -> None:
    gt = [vertical(300)]
    score = tusimple.score_image([vertical(325)], gt, H)
    assert score.accuracy == 0.0 and score.fn == 1.0 and score.fp == 1.0
    # threshold 20 px, strict: 19 px matches, 20 px does not
    assert tusimple.score_image([vertical(319)], gt, H).accuracy == 1.0
    assert tusimple.score_image([vertical(320)], gt, H).accuracy == 0.0


def test_25_px_shift_passes_on_a_steep_lane() -> None:
    gt = [slanted(900, 1.0)]  # 45°: threshold 28.3 px
    score = tusimple.score_image([slanted(925, 1.0)], gt, H)
    assert (score.accuracy, score.fp, score.fn) == (1.0, 0.0, 0.0)
    assert tusimple.score_image([slanted(930, 1.0)], gt, H).accuracy == 0.0  # 30 px > 28.3 px


def test_missing_lane_is_a_false_negative() -> None:
    gt = [vertical(300), vertical(900)]
    score = tusimple.score_image([vertical(300)], gt, H)
    assert score.accuracy == pytest.approx(0.5) and score.fn == pytest.approx(0.5) and score.fp == 0.0
    nothing = tusimple.score_image([], gt, H)
    assert (nothing.accuracy, nothing.fp, nothing.fn) == (0.0, 0.0, 1.0)


def test_extra_lane_is_a_false_positive() -> None:
    gt = [vertical(300), vertical(900)]
    score = tusimple.score_image([vertical(300), vertical(600), vertical(900)], gt, H)
    assert score.accuracy == 1.0 and score.fn == 0.0 and score.fp == pytest.approx(1 / 3)


def test_partly_matching_lane_counts_in_the_accuracy_but_is_not_found() -> None:
    gt = [vertical(300)]
    pred = vertical(300)
    pred[:28] = [400.0] * 28  # half of the rows off by 100 px
    score = tusimple.score_image([pred], gt, H)
    assert score.accuracy == pytest.approx(0.5) and score.fn == 1.0 and score.fp == 1.0


def test_absent_points_ignored_by_default_and_counted_by_the_official_rule() -> None:
    gt = vertical(300)
    gt[:16] = [ABSENT] * 16  # labelled on 40 of 56 rows
    beyond = vertical(305)  # predicted on every row, also where the lane is not labelled
    assert tusimple.line_accuracy(beyond, gt, 20.0) == 1.0
    assert tusimple.line_accuracy(beyond, gt, 20.0, "official") == pytest.approx(40 / 56)
    same_extent = list(gt)
    assert tusimple.line_accuracy(same_extent, gt, 20.0, "official") == 1.0  # both absent: a match
    # an absent prediction where the lane is labelled is a miss in both rules
    holes = list(gt)
    holes[16:26] = [ABSENT] * 10
    assert tusimple.line_accuracy(holes, gt, 20.0) == pytest.approx(30 / 40)
    assert tusimple.line_accuracy(holes, gt, 20.0, "official") == pytest.approx(46 / 56)
    score = tusimple.score_image([holes], [gt], H)
    assert score.accuracy == pytest.approx(0.75) and score.fn == 1.0


def test_too_many_predictions_score_zero() -> None:
    gt = [vertical(300), vertical(900)]
    four = [vertical(x) for x in (300, 500, 700, 900)]
    assert tusimple.score_image(four, gt, H).accuracy == 1.0  # gt + 2 is still judged
    five = [*four, vertical(1100)]
    score = tusimple.score_image(five, gt, H)
    assert (score.accuracy, score.fp, score.fn, score.capped) == (0.0, 0.0, 1.0, True)
    slow = tusimple.score_image(gt, gt, H, run_time_ms=250.0, config=TusimpleMetricConfig(max_run_time_ms=200.0))
    assert slow.capped and slow.accuracy == 0.0
    assert not tusimple.score_image(gt, gt, H, run_time_ms=250.0).capped  # no time limit by default


def test_more_than_four_lanes_drops_the_worst() -> None:
    gt = [vertical(x) for x in (100, 350, 600, 850, 1100)]
    pred = gt[:4]  # the fifth lane missed
    score = tusimple.score_image(pred, gt, H)
    assert score.accuracy == 1.0 and score.fn == 0.0 and score.fp == 0.0


def test_lanes_of_the_wrong_length_are_an_error() -> None:
    with pytest.raises(TusimpleFormatError, match="points"):
        tusimple.score_image([[1.0, 2.0]], [vertical(300)], H)


def test_summary_is_the_mean_over_images() -> None:
    gt = [vertical(300), vertical(900)]
    scores = [tusimple.score_image(gt, gt, H), tusimple.score_image([vertical(300)], gt, H)]
    summary = tusimple.summarize(scores)
    assert summary is not None
    assert summary.accuracy == pytest.approx(0.75) and summary.fn == pytest.approx(0.25) and summary.images == 2
    assert tusimple.summarize([]) is None


# ------------------------------------------------------------------------------ roles
def test_ego_lane_and_neighbours_from_the_bottom_row() -> None:
    lanes = [
        slanted(1200, 1.6),   # right ego boundary
        slanted(-300, -3.0),  # leaves the image through the left side: bottom x far left, a neighbour
        slanted(100, -1.2),   # left ego boundary
        slanted(1900, 4.0),   # right neighbour, leaves through the right side
    ]
    for lane in (lanes[1], lanes[3]):
        for i, x in enumerate(lane):
            if not 0 <= x < 1280:
                lane[i] = ABSENT
    roles = tusimple.lane_roles(lanes, H)
    assert (roles.ego_left, roles.ego_right, roles.left_neighbour, roles.right_neighbour) == (2, 0, 1, 3)
    assert tusimple.bottom_x(lanes[3], H) == pytest.approx(1900 + 4.0 * 9, abs=1e-6)
    assert tusimple.bottom_x([ABSENT] * len(H), H) is None
    only_right = tusimple.lane_roles([slanted(900, 0.5)], H)
    assert only_right.ego == [0] and only_right.ego_left is None and only_right.neighbours == []


def test_score_groups_compare_ego_with_ego_and_neighbours_with_neighbours() -> None:
    gt = [vertical(100), vertical(400), vertical(900), vertical(1200)]
    pred = [vertical(405), vertical(895)]  # the ego lane only
    groups = tusimple.score_groups(pred, gt, H)
    assert groups["ego"] is not None and groups["ego"].accuracy == 1.0 and groups["ego"].fp == 0.0
    assert groups["all"] is not None and groups["all"].accuracy == pytest.approx(0.5)
    assert groups["neighbours"] is not None and groups["neighbours"].fn == 1.0
    assert tusimple.score_groups(pred, gt[1:3], H)["neighbours"] is None  # none labelled: not judged


# ------------------------------------------------------------------------------ ground truth
def test_lanes_from_a_synthetic_instance_mask() -> None:
    mask = np.zeros((720, 1280), np.uint8)
    cv2.line(mask, (200, 719), (600, 300), 20, thickness=5)   # x = 200 + (719 − y)·400/419
    cv2.line(mask, (1000, 719), (700, 400), 70, thickness=5)
    lanes = tusimple.lanes_from_instance_mask(mask, H)
    assert len(lanes) == 2
    for lane, (x0, y0, x1, y1) in zip(lanes, [(200, 719, 600, 300), (1000, 719, 700, 400)], strict=True):
        for y, x in zip(H, lane, strict=True):
            if y < y1 - 2:
                assert x == ABSENT, (y, x)
            elif y > y1 + 2:
                expected = x0 + (y0 - y) * (x1 - x0) / (y0 - y1)
                assert x == pytest.approx(expected, abs=1.5), (y, x, expected)
    with pytest.raises(ValueError, match="one channel"):
        tusimple.lanes_from_instance_mask(np.zeros((720, 1280, 3), np.uint8), H)


@pytest.mark.skipif(not DATA.is_dir(), reason=f"labelled TuSimple frames not found at {DATA}")
def test_lanes_of_a_labelled_frame() -> None:
    mask = cv2.imread(str(DATA / "gt_instance_image" / "0000.png"), cv2.IMREAD_GRAYSCALE)
    lanes = tusimple.lanes_from_instance_mask(mask, H)
    assert len(lanes) == 4
    roles = tusimple.lane_roles(lanes, H)
    # grey levels 20, 70, 120, 170 from left to right: 70 and 120 bound the ego lane
    assert (roles.left_neighbour, roles.ego_left, roles.ego_right, roles.right_neighbour) == (0, 1, 2, 3)
    assert tusimple.score_image(lanes, lanes, H).accuracy == 1.0


# ------------------------------------------------------------------------------ predictions
def test_boundary_xs_at_h_samples() -> None:
    ys = np.linspace(400, 719, 30)
    boundary = LaneBoundary((0.0, 0.0, 0.0), np.column_stack([300 + 0.5 * (ys - 400), ys]), 10, 1.0)
    xs = tusimple.boundary_xs(boundary, H)
    for y, x in zip(H, xs, strict=True):
        assert x == (ABSENT if y < 400 else round(300 + 0.5 * (y - 400))), (y, x)
    # a frame of another size: rows and x scale with it
    assert tusimple.boundary_xs(boundary, [300], image_size=(640, 360)) == [200]  # work row 600: x 400
    off_image = LaneBoundary((0.0, 0.0, 0.0), np.column_stack([1300 + 0 * ys, ys]), 10, 1.0)
    assert set(tusimple.boundary_xs(off_image, H)) == {ABSENT}


def test_prediction_file_round_trip(tmp_path: Path) -> None:
    records = [TusimpleRecord("clips/a/20.jpg", ((ABSENT, 300.0, 310.5), (900.0, 910.0, ABSENT)), (690, 700, 710),
                              12.5),
               TusimpleRecord("clips/b/20.jpg", (), (690, 700, 710), 8.0)]
    path = tmp_path / "pred.json"
    assert tusimple.write_records(path, records) == 2
    lines = path.read_text().splitlines()
    assert len(lines) == 2 and lines[0].startswith('{"raw_file":"clips/a/20.jpg","lanes":[[-2,300,310.5]')
    assert '"run_time":12.5' in lines[0]
    back = tusimple.read_records(path)
    assert [(r.raw_file, r.lanes, r.h_samples, r.run_time_ms) for r in back] == \
        [(r.raw_file, r.lanes, r.h_samples, r.run_time_ms) for r in records]


def test_h_samples_of_a_label_file(tmp_path: Path) -> None:
    labels = tmp_path / "label.json"
    labels.write_text('{"lanes": [[-2, 5, 6]], "h_samples": [240, 250, 260], "raw_file": "a.jpg"}\n'
                      '{"lanes": [], "h_samples": [240, 250, 260], "raw_file": "b.jpg"}\n')
    assert tusimple.h_samples_of_labels(labels) == (240, 250, 260)
    labels.write_text('{"lanes": [], "h_samples": [240], "raw_file": "a.jpg"}\n'
                      '{"lanes": [], "h_samples": [250], "raw_file": "b.jpg"}\n')
    with pytest.raises(TusimpleFormatError, match="different h_samples"):
        tusimple.h_samples_of_labels(labels)


@pytest.mark.parametrize(("line", "message"), [
    ("not json", "not JSON"),
    ("[1, 2]", "JSON object"),
    ('{"lanes": [], "h_samples": []}', "raw_file"),
    ('{"raw_file": "a", "lanes": [[1, 2]], "h_samples": [1]}', "lane 0"),
    ('{"raw_file": "a", "lanes": [["x"]], "h_samples": [1]}', "lane 0"),
    ('{"raw_file": "a", "lanes": [], "h_samples": [true]}', "h_samples"),
    ('{"raw_file": "a", "lanes": [], "h_samples": [1], "run_time": "fast"}', "run_time"),
])
def test_malformed_records_are_named(line: str, message: str) -> None:
    with pytest.raises(TusimpleFormatError, match=message):
        tusimple.parse_record(line, "file:1")


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=200),
                 st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                              lambda c: st.lists(c, max_size=4) | st.dictionaries(
                                  st.sampled_from(["raw_file", "lanes", "h_samples", "run_time", "x"]), c,
                                  max_size=5), max_leaves=20).map(json.dumps)))
def test_parser_raises_only_format_errors(line: str) -> None:
    try:
        record = tusimple.parse_record(line)
    except TusimpleFormatError:
        return
    assert all(len(lane) == len(record.h_samples) for lane in record.lanes)
