"""The MWOR judge on hand-made simulator records with known answers (no processes)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.engine import CellRun
from hil.robots.mwor import (
    MworHarness,
    command_outages,
    first_nonzero_command_time,
    outside_intervals,
    path_progress,
    reference_origin,
    trajectory_config,
    velocity_write,
)
from onboard.control.trajectories import Line
from onboard.runtime.telemetry import TelemetryRecord

T_START = 1_000.0  # wall s: the daemon's trajectory origin in the synthetic records
RATE = 50.0


def _rec(topic: str, t: float, payload: dict) -> TelemetryRecord:
    return TelemetryRecord(topic, t, payload)


def _sim_record(spec, truth_of, moving: bool = True, kind: str | None = None,
                scenario_offset: float = -0.03) -> dict[str, list]:
    """A simulator record: ground truth at 100 Hz from ``truth_of(t)``, a daemon at 50 Hz reading the
    state and writing the (quantized) feed-forward command of trajectory ``kind`` (the scenario's when
    None; zero when not ``moving``), heartbeats every 100 ms, the firmware's goals, the scenario start."""
    p = spec.params
    traj = trajectory_config(kind or {"figure-eight": "figure_eight", "circle": "circle", "line": "line",
                                      "rounded-square": "rounded_square"}[spec.scenario], p).build()
    end = T_START + p.duration_s + 1.5
    sim: dict[str, list] = {"/sim/ground_truth": [], "/sim/opencr/command": [], "/sim/opencr/read": [],
                            "/sim/opencr/goal": [], "/sim/scenario": [_rec("/sim/scenario", T_START + scenario_offset,
                                                                          {"event": "start"})]}
    for t in np.arange(T_START - 1.0, end, 0.01):
        x, y, theta = truth_of(float(t))
        sim["/sim/ground_truth"].append(_rec("/sim/ground_truth", float(t), {"x": x, "y": y, "theta": theta}))
    for k, t in enumerate(np.arange(T_START - 1.0, end, 1.0 / RATE)):
        tau = float(t) - T_START
        v = traj.at(min(max(tau, 0.0), p.duration_s)).velocity if 0.0 <= tau <= p.duration_s else np.zeros(3)
        raw = [round(float(x) * 100) for x in v] if moving else [0, 0, 0]
        sim["/sim/opencr/read"].append(_rec("/sim/opencr/read", float(t) + 2e-4, {"address": 10, "length": 172}))
        values = {"cmd_velocity_linear_x": raw[0], "cmd_velocity_linear_y": raw[1], "cmd_velocity_angular_z": raw[2]}
        sim["/sim/opencr/command"].append(_rec("/sim/opencr/command", float(t) + 6e-4, {"values": values}))
        if k % 5 == 0:
            sim["/sim/opencr/command"].append(_rec("/sim/opencr/command", float(t) + 8e-4,
                                                   {"values": {"heartbeat": k // 5 % 256}}))
    for t in np.arange(T_START - 1.0, end, 0.02):
        sim["/sim/opencr/goal"].append(_rec("/sim/opencr/goal", float(t), {"wheel_goals": [1.0] * 4,
                                                                           "reason": "command"}))
    sim["/sim/summary"] = [_rec("/sim/summary", end, {"crc_errors": 0, "real_time_factor": 1.0})]
    return sim


def _judge(tmp_path: Path, truth_of, scenario: str = "figure-eight", fault: str = "none", moving: bool = True,
           kind: str | None = None, daemon: dict[str, list] | None = None, **params: float) -> dict:
    tmp_path.mkdir(parents=True, exist_ok=True)
    harness = MworHarness()
    spec = harness.cell_spec(scenario, fault, params={"duration_s": 8.0, **params})
    run = CellRun(tmp_path, spec, harness, progress=lambda _line: None)
    run.t_start, run.t_start_wall = 0.0, T_START - 0.03
    run.exit_codes = {"simulator": 0, "daemon": 0}
    run._topics = {"sim": _sim_record(spec, truth_of, moving, kind), "daemon": daemon or {}}
    return {f.name: f for f in harness.judge(run)}


def _reference(scenario: str = "figure-eight", kind: str | None = None, duration: float = 8.0):
    harness = MworHarness()
    spec = harness.cell_spec(scenario, params={"duration_s": duration})
    traj = trajectory_config(kind or "figure_eight", spec.params).build()

    def truth_of(t: float) -> tuple[float, float, float]:
        tau = min(max(t - T_START, 0.0), duration)
        x, y, theta = traj.at(tau).pose
        return float(x), float(y), float(theta)

    return truth_of


def _failed(figures: dict) -> set[str]:
    return {name for name, f in figures.items() if f.judged and not f.passed}


# ------------------------------------------------------------------------------------------ known answers
def test_first_nonzero_command_time_of_a_line() -> None:
    line = Line(speed=0.3, ramp=1.0)
    t = first_nonzero_command_time(line, 5.0)
    # the ramp's speed 0.3·(10u³ − 15u⁴ + 6u⁵) first reaches 0.005 m/s (½ of the wire's 0.01 m/s step)
    u = np.linspace(0.0, 1.0, 1_000_001)
    speed = 0.3 * (10 * u**3 - 15 * u**4 + 6 * u**5)
    expected = float(u[np.argmax(speed >= 0.005)])
    assert t == pytest.approx(expected, abs=1.5e-3)
    assert first_nonzero_command_time(Line(speed=0.0), 2.0) is None


def test_reference_origin_from_the_first_nonzero_write_or_the_recorded_start() -> None:
    vel_t = np.array([10.0, 10.02, 10.04, 10.06])
    raw = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [2, 0, 1]])
    t0, origin = reference_origin(vel_t, raw, t_first_ref=0.1, period_s=0.02, scenario_start=9.9)
    assert t0 == pytest.approx(10.04 - 0.1 - 0.01)
    assert origin.startswith("first nonzero")
    t0, origin = reference_origin(vel_t, np.zeros((4, 3)), 0.1, 0.02, scenario_start=9.9)
    assert (t0, origin.startswith("scenario start")) == (9.9, True)
    assert reference_origin(np.array([]), np.zeros((0, 3)), 0.1, 0.02, None) == (None, "none")


def test_path_progress_counts_the_arc_length_tracked_on_time() -> None:
    ref = np.column_stack([np.linspace(0.0, 1.0, 101), np.zeros(101)])
    err = np.where(np.arange(101) < 50, 0.01, 0.5)
    assert path_progress(ref, err, 0.1) == pytest.approx(0.5)
    assert path_progress(ref, np.zeros(101), 0.1) == 1.0
    mask = np.arange(101) < 50  # only the tracked half is judged
    assert path_progress(ref, err, 0.1, mask) == 1.0
    assert path_progress(np.zeros((10, 2)), np.zeros(10), 0.1) is None  # no arc length: nothing to judge


def test_outages_and_intervals() -> None:
    t = np.array([0.0, 0.01, 0.021, 0.03, 0.2, 0.21])
    assert command_outages(t, 0.05, t_end=0.22) == [(0.03, 0.2)]
    assert command_outages(t, 0.05, t_end=1.0)[-1] == (0.21, math.inf)
    keep = outside_intervals(np.arange(0.0, 10.0, 1.0), [(2.0, 3.0)], settle_s=2.0)
    assert list(np.flatnonzero(~keep)) == [2, 3, 4]


def test_velocity_write_decodes_the_wire_values() -> None:
    data = b"".join(v.to_bytes(4, "little", signed=True) for v in (12, -20, 0, 0, 0, 50))
    assert velocity_write(0x03, bytes([150, 0]) + data) == (12, -20, 50)
    assert velocity_write(0x03, bytes([19, 0, 7])) is None  # a heartbeat
    assert velocity_write(0x02, bytes([150, 0, 24, 0])) is None  # a READ


@given(st.integers(0, 255), st.binary(max_size=64))
def test_velocity_write_never_raises_on_any_bytes(instruction: int, params: bytes) -> None:
    out = velocity_write(instruction, params)
    assert out is None or (len(out) == 3 and all(-(2**31) <= v < 2**31 for v in out))


@given(st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 6), st.integers(0, 8))
def test_velocity_write_reads_what_was_written_at_any_covering_address(values: tuple, before: int) -> None:
    data = bytes(before) + b"".join(v.to_bytes(4, "little", signed=True) for v in values)
    address = 150 - before
    assert velocity_write(0x03, bytes([address & 0xFF, address >> 8]) + data) == (values[0], values[1], values[5])
    assert velocity_write(0x03, bytes([address & 0xFF, address >> 8]) + data[:-1]) is None  # angular z cut off


# ------------------------------------------------------------------------------------------ the whole judge
def test_a_robot_on_the_reference_passes(tmp_path: Path) -> None:
    figures = _judge(tmp_path, _reference())
    assert _failed(figures) == set()
    # the origin is good to half a control period: at most 0.44 m/s × 10 ms off the reference
    assert figures["rms_position_error"].value < 0.005
    assert figures["path_progress"].value == 1.0
    assert figures["motion_start_offset"].value == pytest.approx(0.03, abs=0.011)
    assert figures["command_period_error_p99"].value == pytest.approx(0.0, abs=1e-3)
    assert figures["heartbeat_timeouts"].value == 0


def test_a_robot_held_in_place_fails_on_tracking_and_progress(tmp_path: Path) -> None:
    on_path = _reference()

    def stuck(t: float) -> tuple[float, float, float]:
        return on_path(min(t, T_START + 2.0))

    failed = _failed(_judge(tmp_path, stuck, fault="stuck"))
    assert {"rms_position_error", "max_position_error", "path_progress"} <= failed


def test_a_daemon_that_logs_the_right_path_but_never_drives_fails(tmp_path: Path) -> None:
    lie = {"/mwor/cmd": [_rec("/mwor/cmd", T_START + k * 0.02, {"t_trajectory": k * 0.02, "error": [0.0, 0.0, 0.0],
                                                                "reference_pose": [0.0, 0.0, 0.0]})
                         for k in range(400)],
           "/mwor/state": [_rec("/mwor/state", T_START + k * 0.02, {"pose": [0.0, 0.0, 0.0]}) for k in range(400)]}
    figures = _judge(tmp_path, lambda _t: (0.0, 0.0, 0.0), moving=False, daemon=lie)
    assert {"rms_position_error", "path_progress", "motion_start_offset"} <= _failed(figures)
    assert figures["motion_start_offset"].value is None


def test_a_robot_on_another_path_fails(tmp_path: Path) -> None:
    circle = _reference(kind="circle")
    failed = _failed(_judge(tmp_path, circle, kind="circle"))
    assert {"rms_position_error", "path_progress"} <= failed


def test_no_judged_figure_depends_on_the_daemons_telemetry(tmp_path: Path) -> None:
    truth = _reference()
    plain = _judge(tmp_path / "a", truth)
    lie = {"/mwor/event": [_rec("/mwor/event", T_START + 1.0, {"event": "link_lost"})],
           "/mwor/loop": [_rec("/mwor/loop", T_START + 9.0, {"late_p99_ms": 99.0, "period_err_p99_ms": 99.0})],
           "/mwor/state": [_rec("/mwor/state", T_START + 1.0, {"pose": [5.0, 5.0, 0.0]})]}
    told = _judge(tmp_path / "b", truth, daemon=lie)
    for name, figure in plain.items():
        if figure.judged:
            assert told[name].value == figure.value, name
    assert all(f.limit is None for f in told.values() if f.source == "daemon")
    assert told["odometry_max_error"].source == "daemon" and told["odometry_max_error"].value > 1.0


def test_cpu_load_judges_the_period_error(tmp_path: Path) -> None:
    assert not _judge(tmp_path / "a", _reference())["command_period_error_p99"].judged
    figure = _judge(tmp_path / "b", _reference(), fault="cpu-load")["command_period_error_p99"]
    assert figure.judged and figure.passed and figure.limit == 2.0
