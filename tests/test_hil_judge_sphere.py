"""The spherical robot's judge on hand-made simulator records with known answers
(:func:`hil.robots.sphere.judge_records`): progress, tracking, loop timing from the controllers'
record, safety trips, fault reactions, exit codes; the daemon's word never decides."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from drivers.canmotor.protocol import AxisError, AxisState
from faults.catalogue import fault_plan
from faults.plans import NO_FAULT
from hil.engine import load_harness
from hil.report import CellResult, Figure
from hil.robots.sphere import (
    SphereHarness,
    SphereParams,
    daemon_figures,
    goes_safe,
    judge_records,
    nominal_duration_s,
    reference_progress,
)

T0 = 1_000.0
IDLE, CLOSED = int(AxisState.IDLE), int(AxisState.CLOSED_LOOP_CONTROL)
PARAMS = SphereParams(length_m=2.0)
CODES = {"simulator": 0, "daemon": 0}


@dataclass
class Rec:
    t: float
    payload: dict[str, Any]


def record(xy_of_t, *, duration_s: float | None = None, period_jitter_s: float = 0.0, start: bool = True,
           axis_events: list[dict[str, Any]] | None = None, end_idle: bool = True,
           stream_until: float | None = None) -> dict[str, list]:
    """A simulator record: ground truth at 100 Hz from ``xy_of_t`` (t s since the start → x, y),
    Set_Input_Vel at 100 Hz per node (every other frame ``period_jitter_s`` late), axis events."""
    duration = duration_s if duration_s is not None else nominal_duration_s(2.0, 0.3) + 7.0
    t = np.arange(-1.0, duration, 0.01)
    truth = []
    for i, ti in enumerate(t):
        x, y = xy_of_t(max(ti, 0.0))
        last = i == len(t) - 1
        state = IDLE if last and end_idle else CLOSED
        truth.append(Rec(T0 + ti, {"position": [x, y, 0.2], "fan_tilt": None, "axis_state": [state, state]}))
    inputs = []
    for i, ti in enumerate(t):
        if stream_until is not None and ti > stream_until:
            break
        late = period_jitter_s if i % 2 else 0.0
        for node in (0, 1):
            inputs.append(Rec(T0 + ti + late, {"node": node, "input_vel": 1.0, "accepted": True,
                                                "bus_t": T0 + ti + late}))
    stats = [Rec(T0 + k, {"frames_per_s": 600.0, "load": 0.07}) for k in range(int(duration))]
    sim: dict[str, list] = {"/sim/sphere/ground_truth": truth, "/sim/canmotor/input_vel": inputs,
                            "/sim/axis/state": [Rec(e["t"], e) for e in axis_events or []], "/sim/can/stats": stats}
    if start:
        sim["/sim/scenario"] = [Rec(T0, {"event": "start", "t_wall": T0})]
    return sim


def on_reference(t: float) -> tuple[float, float]:
    return float(reference_progress(t, 0.3, 2.0)), 0.0


def by_name(figures: list[Figure]) -> dict[str, Figure]:
    return {f.name: f for f in figures}


def verdict(figures: list[Figure]) -> CellResult:
    return CellResult("c", "sphere", "s", figures=figures)


def test_reference_progress_ramps_then_cruises() -> None:
    assert reference_progress(0.4, 0.3, 6.0) == 0.0  # the start delay
    assert reference_progress(0.5 + 2.0, 0.3, 6.0) == pytest.approx(0.3)  # the ramp covers v·T/2
    assert reference_progress(0.5 + 2.0 + 10.0, 0.3, 6.0) == pytest.approx(3.3)
    assert reference_progress(1e3, 0.3, 6.0) == 6.0


def test_a_ball_on_the_reference_passes() -> None:
    figures = judge_records(record(on_reference), "line-centre-motion", PARAMS, NO_FAULT, CODES)
    f = by_name(figures)
    assert f["path_progress"].passed and f["path_progress"].value == pytest.approx(2.0, abs=0.01)
    assert f["path_completed"].value == 1.0
    assert f["rms_trajectory_error"].value == pytest.approx(0.0, abs=1e-9)
    assert f["command_period_error_p99"].value == pytest.approx(0.0, abs=1e-6)
    assert f["safety_trips"].value == 0.0
    assert verdict(figures).passed, verdict(figures).failures()


def test_a_ball_that_never_leaves_its_start_fails_on_progress() -> None:
    """At zero distance from a path that begins where it stands: the old judge passed it."""
    figures = judge_records(record(lambda t: (0.0, 0.0)), "line-centre-motion", PARAMS, NO_FAULT, CODES)
    f = by_name(figures)
    assert f["rms_trajectory_error"].passed  # the distance alone would pass it
    assert not f["path_progress"].passed and f["path_progress"].value == pytest.approx(0.0, abs=1e-6)
    assert not f["path_completed"].passed
    assert set(verdict(figures).failures()) >= {"path_progress = 0 m, must be >= 1.85 m",
                                               "path_completed = 0 , must be >= 1"}


def test_a_ball_on_another_path_fails_on_the_distance() -> None:
    def turned(t: float) -> tuple[float, float]:  # the path turned 90° left
        return 0.0, float(reference_progress(t, 0.3, 2.0))

    f = by_name(judge_records(record(turned), "line-centre-motion", PARAMS, NO_FAULT, CODES))
    assert not f["max_trajectory_error"].passed and f["max_trajectory_error"].value == pytest.approx(2.0, abs=0.01)
    assert not f["path_progress"].passed


def test_no_recorded_start_is_no_verdict() -> None:
    figures = judge_records(record(on_reference, start=False), "line-centre-motion", PARAMS, NO_FAULT, CODES)
    assert [f.name for f in figures] == ["path_progress"] and figures[0].value is None
    assert not verdict(figures).passed


def test_loop_timing_comes_from_the_controllers_record() -> None:
    f = by_name(judge_records(record(on_reference, period_jitter_s=0.003), "line-centre-motion", PARAMS, NO_FAULT,
                              CODES))
    assert f["command_period_error_p99"].value == pytest.approx(3.0, abs=0.01)
    assert not f["command_period_error_p99"].passed


def test_an_axis_leaving_closed_loop_without_a_fault_is_a_safety_trip() -> None:
    trip = {"node": 0, "t": T0 + 5.0, "axis_state": IDLE, "axis_error": int(AxisError.WATCHDOG_TIMER_EXPIRED),
            "since_last_set_input_vel_s": 0.5}
    f = by_name(judge_records(record(on_reference, axis_events=[trip]), "line-centre-motion", PARAMS, NO_FAULT,
                              CODES))
    assert f["safety_trips"].value == 1.0 and not f["safety_trips"].passed


def test_the_watchdog_scenario_judges_the_disarm_and_the_progress_before_the_kill() -> None:
    kill = T0 + 4.0
    events = [{"node": n, "t": kill + 0.5, "axis_state": IDLE, "axis_error": int(AxisError.WATCHDOG_TIMER_EXPIRED),
               "since_last_set_input_vel_s": 0.5} for n in (0, 1)]
    sim = record(on_reference, axis_events=events, duration_s=6.0, stream_until=4.0)
    f = by_name(judge_records(sim, "watchdog", PARAMS, NO_FAULT, {"simulator": 0, "daemon": -9}, kill_wall=kill))
    assert f["watchdog_disarm_node0"].passed and f["watchdog_disarm_min_node1"].passed
    assert f["path_progress"].passed and f["path_progress"].limit == pytest.approx(
        0.5 * float(reference_progress(4.0, 0.3, 2.0)), abs=1e-3)
    assert not f["daemon_exit_code"].judged  # killed by the scenario
    still = by_name(judge_records(record(lambda t: (0.0, 0.0), axis_events=events, duration_s=6.0, stream_until=4.0),
                                  "watchdog", PARAMS, NO_FAULT, {"simulator": 0, "daemon": -9}, kill_wall=kill))
    assert not still["path_progress"].passed  # a daemon streaming zeros until killed


def test_going_safe_is_judged_from_the_controllers_record() -> None:
    plan = fault_plan("sphere", "can-bus-off")
    assert goes_safe(plan) and goes_safe(fault_plan("sphere", "imu-stuck")) and goes_safe(fault_plan("sphere",
                                                                                                    "motor-error"))
    assert not goes_safe(fault_plan("sphere", "imu-noisy")) and not goes_safe(fault_plan("sphere", "stuck"))
    start = T0 + 3.0
    events = [{"node": n, "t": start + 0.5, "axis_state": IDLE, "axis_error": 0,
               "since_last_set_input_vel_s": 0.5} for n in (0, 1)]
    sim = record(on_reference, axis_events=events, duration_s=6.0, stream_until=3.1)
    f = by_name(judge_records(sim, "line-centre-motion", PARAMS, plan, {"simulator": 0, "daemon": 3}))
    assert f["stopped_driving_after"].value == pytest.approx(0.1, abs=0.011) and f["stopped_driving_after"].passed
    assert f["axes_idle_after_fault"].value == pytest.approx(0.5) and f["axes_idle_after_fault"].passed
    assert f["daemon_exit_code"].limit == 3.0 and f["daemon_exit_code"].passed
    late = by_name(judge_records(record(on_reference, axis_events=events, duration_s=6.0), "line-centre-motion",
                                 PARAMS, plan, {"simulator": 0, "daemon": 0}))
    assert not late["stopped_driving_after"].passed and not late["daemon_exit_code"].passed


def test_a_motor_errors_idle_stamped_just_before_its_fault_edge_counts() -> None:
    """The simulator stamps the fault's edge and the IDLE it causes microseconds apart in either order
    (seen in the full matrix: the IDLE 0.1 ms before the edge gave no figure and failed the cell)."""
    plan = fault_plan("sphere", "motor-error")
    edge = T0 + 3.0
    events = [{"node": 0, "t": edge - 1e-4, "axis_state": IDLE, "axis_error": 32, "since_last_set_input_vel_s": 0.007},
              {"node": 1, "t": edge + 0.095, "axis_state": IDLE, "axis_error": 0, "since_last_set_input_vel_s": 0.002}]
    sim = record(on_reference, axis_events=events, duration_s=6.0, stream_until=3.05)
    sim["/sim/fault"] = [Rec(edge, {"kind": "motor_error", "edge": "start", "plan_t": 3.0, "params": {"node": 0.0}})]
    f = by_name(judge_records(sim, "line-centre-motion", PARAMS, plan, {"simulator": 0, "daemon": 3}))
    assert f["other_axis_idle_after_motor_error"].value == pytest.approx(0.0951, abs=1e-3)
    assert f["other_axis_idle_after_motor_error"].passed and f["axes_idle_after_fault"].passed
    late = [dict(events[0], t=edge - 0.05), events[1]]  # 50 ms before the fault: not caused by it
    sim["/sim/axis/state"] = [Rec(e["t"], e) for e in late]
    f = by_name(judge_records(sim, "line-centre-motion", PARAMS, plan, {"simulator": 0, "daemon": 3}))
    assert f["other_axis_idle_after_motor_error"].value is None


def test_stuck_fails_on_progress_not_on_distance() -> None:
    def held(t: float) -> tuple[float, float]:
        return min(float(reference_progress(t, 0.3, 2.0)), 0.1), 0.0

    sim = record(held)
    sim["/sim/fault"] = [Rec(T0 + 2.0, {"kind": "body_stuck", "edge": "start"})]
    figures = judge_records(sim, "line-centre-motion", PARAMS, fault_plan("sphere", "stuck"), CODES)
    f = by_name(figures)
    assert f["rms_trajectory_error"].passed
    assert not f["path_progress"].passed and not f["path_completed"].passed
    result = CellResult("c", "sphere", "line-centre-motion", "stuck", figures=figures, expect="fail",
                        expect_failed=("path_progress", "path_completed"))
    assert result.passed


def test_daemon_figures_are_information_only() -> None:
    daemon = {"/sphere/event": [Rec(T0 + 9.0, {"event": "path done"})],
              "/sphere/loop": [Rec(T0 + 10.0, {"period_err_p99_ms": 0.1, "exec_p99_ms": 0.5, "overruns": 0})]}
    figures = daemon_figures(daemon, {}, [], T0)
    assert figures and all(f.source == "daemon" and not f.judged for f in figures)
    assert by_name(figures)["daemon_path_done"].value == 1.0


def test_the_harness_is_registered_and_validates_cells() -> None:
    harness = load_harness("sphere")
    assert isinstance(harness, SphereHarness)
    assert set(harness.control_names()) == {"none", "idle", "zero-commands", "wrong-path"}
    spec = harness.cell_spec("line-centre-motion", "stuck", params={"length_m": 3.0}, expect="fail",
                             expect_failed=["path_progress"])
    assert spec.params.length_m == 3.0 and spec.name == "sphere-line-centre-motion-stuck"
    for bad in ({"speed_mps": float("inf")}, {"length_m": "x"}, {"bogus": 1}, {"min_commands_checked": 1.5}):
        with pytest.raises(ValueError):
            harness.cell_spec("line-centre-motion", params=bad)
    refused = {(s, f) for s in harness.scenarios for f in harness.fault_names() if harness.not_applicable(s, f)}
    assert refused == {("watchdog", f) for f in ("can-loss", "can-bus-off", "motor-error", "imu-stuck")}
    for scenario in harness.scenarios:
        for fault in harness.fault_names():
            if (scenario, fault) in refused:
                with pytest.raises(ValueError, match="before the daemon is killed"):
                    harness.cell_spec(scenario, fault)
            else:
                harness.cell_spec(scenario, fault, seed=1)
