"""Temporal smoothing of the ego lane and the lane-departure warning: known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.perception.lanes.departure import (
    DepartureConfig,
    DepartureState,
    DepartureWarning,
    time_to_line_crossing,
)
from onboard.perception.lanes.smoothing import LaneSmoother, SmoothingConfig, boundary_jump_px
from onboard.perception.lanes.types import LaneBoundary, LaneFrame

ROWS = np.linspace(450.0, 719.0, 10)


def boundary(c: float, image_x: float | None = None, a: float = 0.0) -> LaneBoundary:
    """A top-view boundary x = a·y² + c, with image points at x = image_x (default c) on ROWS."""
    x = c if image_x is None else image_x
    return LaneBoundary((a, 0.0, c), np.column_stack([np.full(ROWS.shape, x), ROWS]), 50, 0.9)


def frame(left_c: float | None, right_c: float | None = None, offset: float | None = 0.1,
          radius: float | None = math.inf, confidence: float = 0.9) -> LaneFrame:
    left = None if left_c is None else boundary(left_c)
    right = None if right_c is None and left_c is None else boundary(right_c if right_c is not None else left_c + 640)
    return LaneFrame(left, right, radius, offset, confidence, {"detect": 1.0})


# ------------------------------------------------------------------------------ smoothing
def test_equal_weights_average_the_last_n_pairs() -> None:
    smoother = LaneSmoother(SmoothingConfig(frames=3))
    for c, offset in ((300.0, 0.1), (310.0, 0.2), (320.0, 0.3), (330.0, 0.4)):
        out = smoother.update(frame(c, offset=offset))
    assert out.state == "accepted" and out.history == 3
    assert out.frame.left is not None and out.frame.right is not None
    assert out.frame.left.coefficients[2] == pytest.approx(320.0)  # (310 + 320 + 330) / 3
    assert out.frame.right.coefficients[2] == pytest.approx(960.0)
    assert out.frame.offset_m == pytest.approx(0.3)
    np.testing.assert_allclose(out.frame.left.image_points[:, 0], 320.0)
    np.testing.assert_allclose(out.frame.left.image_points[:, 1], ROWS)


def test_weights_newest_first() -> None:
    smoother = LaneSmoother(SmoothingConfig(frames=3, weights=(0.5, 0.3, 0.2)))
    for c in (100.0, 110.0, 120.0):
        out = smoother.update(frame(c))
    assert out.frame.left is not None
    assert out.frame.left.coefficients[2] == pytest.approx(0.5 * 120 + 0.3 * 110 + 0.2 * 100)  # 113
    # with fewer pairs than weights, the weights there are renormalise
    first = LaneSmoother(SmoothingConfig(frames=3, weights=(0.5, 0.3, 0.2)))
    first.update(frame(100.0))
    two = first.update(frame(110.0))
    assert two.frame.left is not None
    assert two.frame.left.coefficients[2] == pytest.approx((0.5 * 110 + 0.3 * 100) / 0.8)


def test_curvature_not_radius_is_averaged() -> None:
    smoother = LaneSmoother(SmoothingConfig(frames=2))
    smoother.update(frame(300.0, radius=1000.0))
    out = smoother.update(frame(300.0, radius=math.inf))
    assert out.frame.radius_m == pytest.approx(2000.0)  # mean curvature 0.0005 1/m
    straight = LaneSmoother(SmoothingConfig(frames=2))
    straight.update(frame(300.0))
    assert straight.update(frame(300.0)).frame.radius_m == math.inf


def test_a_jump_is_rejected_and_the_estimate_held() -> None:
    smoother = LaneSmoother(SmoothingConfig(frames=3, max_jump_px=50.0, hold_frames=2, hold_confidence_decay=0.5))
    for _ in range(3):
        smoother.update(frame(300.0, confidence=0.8))
    jumped = smoother.update(frame(400.0, confidence=0.9))  # 100 px > 50 px
    assert jumped.state == "rejected" and jumped.jump_px == pytest.approx(100.0)
    assert jumped.frame.left is not None and jumped.frame.left.coefficients[2] == pytest.approx(300.0)
    assert jumped.frame.confidence == pytest.approx(0.4)
    small = smoother.update(frame(340.0))  # 40 px: accepted
    assert small.state == "accepted" and small.frame.left is not None
    assert small.frame.left.coefficients[2] == pytest.approx((340 + 300 + 300) / 3)


def test_the_jump_is_the_largest_over_the_rows() -> None:
    straight, curved = boundary(300.0), boundary(300.0, a=1e-4)  # top: 0, bottom: 1e-4·719² ≈ 51.7 px
    assert boundary_jump_px(curved, straight) == pytest.approx(1e-4 * 719.0**2)


def test_missed_detections_hold_then_lose_then_reset() -> None:
    cfg = SmoothingConfig(frames=4, max_jump_px=50.0, hold_frames=2, hold_confidence_decay=0.5, reset_after_frames=4)
    smoother = LaneSmoother(cfg)
    smoother.update(frame(300.0, confidence=1.0))
    states = []
    for _ in range(4):
        out = smoother.update(frame(None, offset=None))
        states.append((out.state, out.frame.found, round(out.frame.confidence, 3), out.misses))
    assert states == [("held", True, 0.5, 1), ("held", True, 0.25, 2), ("lost", False, 0.0, 3),
                      ("lost", False, 0.0, 4)]
    # after the reset a pair far from the old estimate is taken as it is
    out = smoother.update(frame(600.0))
    assert out.state == "accepted" and out.history == 1 and out.frame.left is not None
    assert out.frame.left.coefficients[2] == pytest.approx(600.0)


def test_before_the_reset_a_far_pair_is_still_rejected() -> None:
    cfg = SmoothingConfig(frames=4, max_jump_px=50.0, hold_frames=1, reset_after_frames=3)
    smoother = LaneSmoother(cfg)
    smoother.update(frame(300.0))
    smoother.update(frame(None, offset=None))
    assert smoother.update(frame(600.0)).state == "rejected"  # miss 2 of 3
    assert smoother.update(frame(600.0)).state == "rejected"  # miss 3: history cleared
    assert smoother.update(frame(600.0)).state == "accepted"


def test_one_side_only_is_not_a_pair() -> None:
    smoother = LaneSmoother(SmoothingConfig(hold_frames=0))
    one = LaneFrame(boundary(300.0), None, None, None, 0.5)
    out = smoother.update(one)
    assert out.state == "lost" and not out.frame.found


def test_disabled_smoothing_passes_frames_through() -> None:
    smoother = LaneSmoother(SmoothingConfig(enabled=False))
    f = frame(300.0)
    assert smoother.update(f).frame is f
    assert smoother.update(frame(900.0)).frame.left.coefficients[2] == 900.0  # type: ignore[union-attr]


def test_smoothing_config_checks() -> None:
    with pytest.raises(ValueError, match="weights"):
        SmoothingConfig(frames=3, weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="reset_after_frames"):
        SmoothingConfig(hold_frames=5, reset_after_frames=3)


# ------------------------------------------------------------------------------ departure
EXACT = DepartureConfig(rate_time_constant_s=0.0)  # no filtering: the rate is the finite difference


def test_time_to_line_crossing() -> None:
    margin = EXACT.margin_m
    assert margin == pytest.approx(0.95)  # (3.7 − 1.8) / 2
    ttlc, side = time_to_line_crossing(0.45, 0.5, margin)
    assert side is DepartureState.RIGHT and ttlc == pytest.approx(1.0)
    ttlc, side = time_to_line_crossing(-0.15, -0.4, margin)
    assert side is DepartureState.LEFT and ttlc == pytest.approx(2.0)
    assert time_to_line_crossing(0.3, 0.01, margin, min_rate_mps=0.05) == (None, DepartureState.NONE)
    assert time_to_line_crossing(1.2, 0.3, margin)[0] == 0.0  # past the line already


def test_offset_thresholds_with_hysteresis() -> None:
    warning = DepartureWarning(EXACT)
    # the offsets step with long pauses (gaps > max_gap_s), so no rate is known: offsets alone decide
    sequence = [(0.5, "none"), (0.7, "right"), (0.5, "right"), (0.41, "right"), (0.3, "none"), (0.55, "none"),
                (-0.65, "left"), (-0.45, "left"), (-0.39, "none")]
    states = [warning.update(offset, 2.0 * i).state.value for i, (offset, _) in enumerate(sequence)]
    assert states == [s for _, s in sequence]


def test_switches_sides_when_the_other_side_warns() -> None:
    warning = DepartureWarning(EXACT)
    assert warning.update(0.8, 0.0).state is DepartureState.RIGHT
    status = warning.update(-0.8, 5.0)  # after a lane change, left of the new lane's centre
    assert status.state is DepartureState.LEFT and status.changed


def test_ttlc_warns_before_the_offset_threshold() -> None:
    warning = DepartureWarning(EXACT)
    first = None
    for k in range(20):  # drifting right at 0.4 m/s, 10 Hz: offset 0.04·k
        status = warning.update(0.04 * k, 0.1 * k)
        if status.state is DepartureState.RIGHT and first is None:
            first = k
            assert status.rate_mps == pytest.approx(0.4)
            assert status.ttlc_s == pytest.approx((0.95 - 0.56) / 0.4)  # 0.975 s < 1 s
            assert status.offset_m == pytest.approx(0.56)  # still inside the 0.6 m offset threshold
    assert first == 14  # TTLC < 1 s once 0.04·k > 0.55


def test_clearing_waits_for_offset_and_ttlc() -> None:
    warning = DepartureWarning(EXACT)
    steps = [  # (offset m, state): 10 Hz
        (0.0, "none"),
        (0.1, "right"),   # 1 m/s to the right: TTLC 0.85 / 1 = 0.85 s < 1 s, well inside the offset threshold
        (0.2, "right"),   # TTLC 0.75 s
        (0.3, "right"),   # inside off_offset_m but TTLC 0.65 s < ttlc_off_s: stays
        (0.345, "right"), # 0.45 m/s: TTLC 0.605 / 0.45 = 1.34 s, between ttlc_on_s and ttlc_off_s: stays
        (0.36, "none"),   # 0.15 m/s: TTLC 3.9 s ≥ 1.5 s and offset < 0.4 m: clears
        (0.37, "none"),   # 0.1 m/s: TTLC 5.8 s, no warning
    ]
    states = [warning.update(offset, 0.1 * k).state.value for k, (offset, _) in enumerate(steps)]
    assert states == [s for _, s in steps]
    # from NONE the same TTLC of 1.34 s does not warn: the two TTLC thresholds are a hysteresis
    fresh = DepartureWarning(EXACT)
    fresh.update(0.3, 0.0)
    assert fresh.update(0.345, 0.1).state is DepartureState.NONE


def test_rate_low_pass_known_answer() -> None:
    cfg = DepartureConfig(rate_time_constant_s=0.3)  # dt 0.1 s: α = 0.1 / 0.4 = 0.25
    warning = DepartureWarning(cfg)
    warning.update(0.0, 0.0)
    warning.update(0.0, 0.1)  # rate 0
    rates = []
    for n in range(1, 6):  # a step to 0.2 m/s
        rates.append(warning.update(0.02 * n, 0.1 + 0.1 * n).rate_mps)
    np.testing.assert_allclose(rates, [0.2 * (1 - 0.75**n) for n in range(1, 6)], rtol=1e-9)


def test_no_lane_or_a_gap_restarts_the_rate() -> None:
    warning = DepartureWarning(EXACT)
    warning.update(0.1, 0.0)
    assert warning.update(0.2, 0.1).rate_mps == pytest.approx(1.0)
    assert warning.update(0.2, 5.0).rate_mps is None  # a gap of 4.9 s > max_gap_s
    warning.update(0.7, 5.1)
    assert warning.state is DepartureState.RIGHT
    status = warning.update(None, 5.2)
    assert status.state is DepartureState.NONE and status.rate_mps is None and status.changed
    assert warning.update(0.3, 5.3).rate_mps is None


def test_departure_config_checks() -> None:
    with pytest.raises(ValueError, match="off_offset_m"):
        DepartureConfig(on_offset_m=0.4, off_offset_m=0.5)
    with pytest.raises(ValueError, match="ttlc_off_s"):
        DepartureConfig(ttlc_on_s=2.0, ttlc_off_s=1.0)
    with pytest.raises(ValueError, match="vehicle_width_m"):
        DepartureConfig(lane_width_m=2.0, vehicle_width_m=2.5)
