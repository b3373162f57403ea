"""The CARMEN log reader: hand-made lines, gzip, comments, errors with line numbers, fuzzing."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.navigation.carmen import (
    FLASER_NO_RETURN_M,
    CarmenFormatError,
    LaserScan,
    OdomRecord,
    flaser_angles,
    parse_line,
    read_carmen,
)

FLASER = "FLASER 5 1.0 2.0 81.91 3.5 0.0 1.5 -2.0 0.25 1.4 -1.9 0.2 12.5 pippo 12.6"
ODOM = "ODOM 0.5 -0.25 0.1 0.3 0.05 0 7.25 pippo 7.26"
ROBOTLASER = ("ROBOTLASER1 0 -1.5707963 3.1415926 1.5707963 8.0 0.01 0 3 1.0 8.0 2.5 2 0.1 0.2 "
              "1.0 2.0 0.5 0.9 1.9 0.45 0.2 0.1 0.3 0.4 0.5 33.5 host 33.6")


def test_flaser_fields_and_angle_convention() -> None:
    scan = parse_line(FLASER, 7)
    assert isinstance(scan, LaserScan) and scan.kind == "FLASER" and scan.line == 7
    # five beams from -90° to +90°, both ends included: steps of 45°
    assert np.allclose(np.degrees(scan.angles), [-90, -45, 0, 45, 90])
    assert np.allclose(scan.ranges, [1.0, 2.0, 81.91, 3.5, 0.0])
    assert scan.valid.tolist() == [True, True, False, True, False]  # 81.91 and 0: no return
    assert scan.pose == (1.5, -2.0, 0.25) and scan.odom == (1.4, -1.9, 0.2)
    assert scan.timestamp == 12.5
    pts = scan.points()
    h = math.sqrt(0.5)
    assert np.allclose(pts, [[0.0, -1.0], [2 * h, -2 * h], [3.5 * h, 3.5 * h]], atol=1e-12)


def test_flaser_max_range_is_a_parameter() -> None:
    scan = parse_line("FLASER 2 3.0 9.0 0 0 0 0 0 0 1 h 1", flaser_max_range=8.0)
    assert scan.valid.tolist() == [True, False]
    assert flaser_angles(181)[90] == 0.0 and len(flaser_angles(361)) == 361
    assert FLASER_NO_RETURN_M == 81.91


def test_odom_and_robotlaser() -> None:
    odom = parse_line(ODOM)
    assert odom == OdomRecord(0.5, -0.25, 0.1, 0.3, 0.05, 0.0, 7.25)
    scan = parse_line(ROBOTLASER)
    assert isinstance(scan, LaserScan) and scan.kind == "ROBOTLASER1"
    assert np.allclose(scan.angles, [-1.5707963, 0.0, 1.5707963])
    assert scan.valid.tolist() == [True, False, True]  # 8.0 = max_range: no return
    assert scan.pose == (1.0, 2.0, 0.5) and scan.odom == (0.9, 1.9, 0.45) and scan.timestamp == 33.5


def test_comments_params_and_other_messages_are_skipped(tmp_path: Path) -> None:
    text = "\n".join([
        "# message formats defined: FLASER ODOM PARAM",
        "# FLASER num_readings [range_readings] x y theta odom_x odom_y odom_theta",
        "PARAM robot_front_laser_max 81.91 nohost 0",
        "", ODOM, FLASER, "NEFF 29.5", FLASER, "SYNC x y", ""])
    path = tmp_path / "log.log.gz"
    with gzip.open(path, "wt") as fh:
        fh.write(text)
    log = read_carmen(path)
    assert len(log.scans) == 2 and len(log.odometry) == 1
    assert log.skipped == {"PARAM": 1, "NEFF": 1, "SYNC": 1}
    assert log.poses().shape == (2, 3) and log.timestamps().tolist() == [12.5, 12.5]
    assert log.scans[0].line == 6


@pytest.mark.parametrize("line, needle", [
    ("FLASER 5 1 2 3", "5 beams need 16 fields"),
    ("FLASER x 1 2", "not a count"),
    ("FLASER 1 1 0 0 0 0 0 0 1 h 1", "1 beams"),
    ("FLASER 2 1.0 abc 0 0 0 0 0 0 1 h 1", "'abc' is not a number"),
    ("FLASER 2 1.0 -1.0 0 0 0 0 0 0 1 h 1", "negative range"),
    ("FLASER 2 1.0 nan 0 0 0 0 0 0 1 h 1", "not finite"),
    ("ODOM 1 2 3", "expected 10 fields"),
    ("ROBOTLASER1 0 0 3 1 8 0 0 3 1 2", "only 2 fields"),
    ("\x00\x01garbage", "not a CARMEN message"),
])
def test_malformed_lines_name_file_and_line(line: str, needle: str) -> None:
    with pytest.raises(CarmenFormatError) as exc:
        parse_line(line, 42, "run.log")
    assert str(exc.value).startswith("run.log:42: ") and needle in str(exc.value)


def test_bad_file_line_number_and_unreadable(tmp_path: Path) -> None:
    path = tmp_path / "bad.log"
    path.write_text(f"{ODOM}\n# ok\nFLASER 3 1 2\n")
    with pytest.raises(CarmenFormatError, match=r"bad.log:3: FLASER"):
        read_carmen(path)
    with pytest.raises(CarmenFormatError, match="no such file"):
        read_carmen(tmp_path / "absent.log")
    broken = tmp_path / "broken.log.gz"
    broken.write_bytes(b"not gzip at all")
    with pytest.raises(CarmenFormatError, match="cannot read"):
        read_carmen(broken)


_token = st.one_of(st.sampled_from(["FLASER", "ODOM", "ROBOTLASER1", "PARAM", "#", "nan", "-1", "3", "81.91"]),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 400).map(str),
                   st.text(max_size=6))


@settings(max_examples=300, deadline=None)
@given(st.lists(_token, max_size=30))
def test_fuzzed_lines_parse_or_fail_clearly(tokens: list[str]) -> None:
    line = " ".join(tokens)
    try:
        rec = parse_line(line, 1, "fuzz")
    except CarmenFormatError as exc:
        assert str(exc).startswith("fuzz:1: ")
        return
    if isinstance(rec, LaserScan):
        assert len(rec.ranges) == len(rec.angles) == len(rec.valid) >= 2
        assert np.all(np.isfinite(rec.ranges)) and np.all(rec.ranges >= 0)
        assert all(math.isfinite(v) for v in (*rec.pose, *rec.odom, rec.timestamp))
    elif isinstance(rec, OdomRecord):
        assert all(math.isfinite(v) for v in (rec.x, rec.y, rec.theta, rec.timestamp))
    else:
        assert rec is None or isinstance(rec, str)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 90.0), min_size=2, max_size=40), st.floats(-100, 100), st.floats(-3.2, 3.2))
def test_flaser_round_trip(ranges: list[float], x: float, th: float) -> None:
    line = f"FLASER {len(ranges)} " + " ".join(repr(r) for r in ranges) + f" {x!r} 0 {th!r} 0 0 0 5.0 h 5.0"
    scan = parse_line(line)
    assert np.array_equal(scan.ranges, np.array(ranges))
    assert scan.valid.tolist() == [0.01 <= r < 81.91 for r in ranges]
    assert scan.pose == (x, 0.0, th)
