"""The quadrotor judge on hand-made simulator records with known answers (no process started)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from faults.catalogue import fault_plan
from faults.plans import FaultPlan
from hil.engine import CellSpecError, load_harness
from hil.robots.quad import (
    SCRIPTS,
    WRONG_SCRIPTS,
    QuadHarness,
    QuadParams,
    Record,
    command_ends,
    commands_due,
    path_progress,
    rebuild_goals,
)
from onboard.control.quad_commands import Pose
from onboard.runtime.telemetry import TelemetryRecord as R

T0 = 1_000.0
P = QuadParams(vehicle="point-mass")
H = QuadHarness()
COMMANDS = H.command_config(P)


def _target(pose: Pose, velocity: tuple[float, float] = (0.0, 0.0)) -> list[float]:
    return [pose.x, pose.y, pose.z, velocity[0], velocity[1], 0.0, pose.yaw, 2496.0]


def _flight(script: tuple[str, ...], truth_script: tuple[str, ...] | None = None, stuck: bool = False,
            hz: float = 30.0, jitter_s: float = 0.0) -> dict[str, list]:
    """A simulator record of a flight that sends ``script``'s setpoints (goal runs of 1 s with a 1 s
    move between) while the vehicle follows ``truth_script`` (default the same; ``stuck``: on the floor)."""
    origin = Pose(0.0, 0.0, -1.0, 0.0)
    goals = rebuild_goals(script, origin, COMMANDS)
    flown = rebuild_goals(truth_script or script, origin, COMMANDS)
    rng = np.random.default_rng(0)
    setpoints, truth = [], []
    t = T0 + 5.0
    modes = [R("/sim/quad/mode", T0 + 5.0, {"mode": "OFFBOARD"})]
    targets: list[tuple[float, Pose, Pose]] = [(t, origin, origin)]
    for (_, goal), (_, where) in zip(goals, flown, strict=True):
        t += 1.0  # moving
        targets.append((t, goal, where))
        t += 1.0  # settled at the goal
        targets.append((t, goal, where))
    t_land = t + 0.5
    k = 0
    now = T0 + 5.0
    while now < t_land:
        while k + 1 < len(targets) and targets[k + 1][0] <= now:
            k += 1
        _, goal, where = targets[k]
        setpoints.append(R("/sim/quad/setpoint", now, {"time_boot_ms": int(now * 1000), "outcome": "applied",
                                                        "received_ms": int(now * 1000), "target": _target(goal),
                                                        "signed": False,
                                                        "arrival_wall": now + rng.uniform(0, jitter_s)}))
        now += 1.0 / hz
    for i in range(int((t_land + 3.0 - T0) * 50)):
        ts = T0 + i / 50
        if ts < T0 + 3.0 or stuck:
            pos, yaw, landed, armed = (0.0, 0.0, 0.0), 0.0, True, ts < t_land
        elif ts < T0 + 5.0:
            pos, yaw, landed, armed = (0.0, 0.0, -(ts - T0 - 3.0) / 2.0), 0.0, False, True
        elif ts < t_land:
            j = max(i for i, (tt, _, _) in enumerate(targets) if tt <= ts)
            where = targets[j][2]
            if j % 2 == 1 and j + 1 < len(targets):  # moving: from the previous pose to this one over 1 s
                before, f = targets[j - 1][2], min(1.0, ts - targets[j][0])
                where = Pose(before.x + f * (where.x - before.x), before.y + f * (where.y - before.y), where.z,
                             before.yaw + f * math.remainder(where.yaw - before.yaw, 2 * math.pi))
            pos, yaw, landed, armed = (where.x, where.y, where.z), where.yaw, False, True
        else:
            last = targets[-1][2]
            pos, yaw, landed, armed = (last.x, last.y, 0.0), last.yaw, ts > t_land + 2.0, ts <= t_land + 2.5
        truth.append(R("/sim/quad/ground_truth", ts, {"position_ned": list(pos), "attitude_rpy": [0.0, 0.0, yaw],
                                                       "landed": landed, "armed": armed, "collision": False}))
    modes.append(R("/sim/quad/mode", t_land, {"mode": "AUTO.LAND"}))
    return {"/sim/quad/ground_truth": truth, "/sim/quad/setpoint": setpoints, "/sim/quad/mode": modes,
            "/sim/quad/command": [R("/sim/quad/command", t_land, {"command": 21, "result": 0, "signed": False})],
            "/sim/scenario": [R("/sim/scenario", T0, {"start_wall": T0})]}


def _run(scenario: str = "square", plan: FaultPlan | None = None) -> SimpleNamespace:
    return SimpleNamespace(spec=SimpleNamespace(scenario=scenario, plan=plan or FaultPlan()))


def _figures(figures) -> dict:
    return {f.name: f for f in figures}


# ------------------------------------------------------------------------------ the pieces


def test_rebuilt_square_goals_close_the_square() -> None:
    goals = rebuild_goals(SCRIPTS["square"], Pose(0.0, 0.0, -1.0, 0.0), COMMANDS)
    corners = [(round(g.x, 6), round(g.y, 6)) for name, g in goals if name == "forward"]
    assert corners == [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0)]
    assert math.isclose(goals[1][1].yaw, math.pi / 2)
    wrong = rebuild_goals(WRONG_SCRIPTS["square"], Pose(0.0, 0.0, -1.0, 0.0), COMMANDS)
    assert (round(wrong[2][1].x, 6), round(wrong[2][1].y, 6)) == (1.0, -1.0)


def test_command_ends_take_the_last_setpoint_of_each_goal_run_and_stop_at_a_missing_goal() -> None:
    a, b, c = Pose(0, 0, -1, 0), Pose(1, 0, -1, 0), Pose(1, 0, -1, math.pi / 2)
    applied = [(1.0, _target(a)), (2.0, _target(b)), (3.0, _target(b)), (4.0, _target(c)), (5.0, _target(c))]
    assert command_ends(applied, [("forward", b), ("turn_right", c)]) == [3.0, 5.0]
    assert command_ends(applied, [("forward", c), ("turn_right", b)]) == [5.0, None]
    assert command_ends(applied, [("forward", Pose(5, 5, -1, 0)), ("turn_right", c)]) == [None, None]


def test_path_progress_is_one_for_the_path_zero_for_a_held_vehicle_and_a_quarter_for_the_mirror() -> None:
    path = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=float)
    s = np.linspace(0, 1, 101)
    along = np.concatenate([np.c_[s, 0 * s], np.c_[1 + 0 * s, s], np.c_[1 - s, 1 + 0 * s], np.c_[0 * s, 1 - s]])
    z = np.full(len(along), -1.0)
    assert path_progress(along, z, path, -1.0, 0.15, 0.15) == pytest.approx(1.0)
    assert path_progress(along, np.zeros(len(along)), path, -1.0, 0.15, 0.15) == 0.0  # on the floor
    mirrored = along * np.array([1.0, -1.0])
    assert path_progress(mirrored, z, path, -1.0, 0.15, 0.15) == pytest.approx(0.25 + 0.15 / 4, abs=0.01)
    assert path_progress(along, z, path[:1], -1.0, 0.15, 0.15) is None


def test_commands_due() -> None:
    # forward 3.75 s + settle 1 s, turn 2.8125 s + settle 1 s, after a heartbeat and a margin
    assert commands_due(SCRIPTS["square"], COMMANDS, 1.0, 100.0, 100.0 + 1.5 + 4.75 + 3.8125 + 0.01) == 2
    assert commands_due(SCRIPTS["square"], COMMANDS, 1.0, None, 200.0) == 0


# ------------------------------------------------------------------------------ whole judgements


def test_a_good_square_passes_every_flight_figure() -> None:
    rec = Record.of(_flight(SCRIPTS["square"]))
    figures = _figures(H.judge_flight(_run(), rec, P, []))
    assert all(f.passed for f in figures.values() if f.judged), [f for f in figures.values() if not f.passed]
    assert figures["commands_reached"].value == 8
    assert figures["path_progress"].value == pytest.approx(1.0)


def test_the_wrong_path_fails_goals_and_progress() -> None:
    rec = Record.of(_flight(WRONG_SCRIPTS["square"]))
    figures = _figures(H.judge_flight(_run(), rec, P, []))
    assert figures["commands_reached"].value == 1 and not figures["commands_reached"].passed
    assert not figures["path_progress"].passed and figures["path_progress"].value < 0.3
    assert not figures["position_error_max"].passed  # no value: the goals were never sent


def test_setpoints_right_but_the_vehicle_held_fails_height_goals_and_progress() -> None:
    rec = Record.of(_flight(SCRIPTS["square"], stuck=True))
    figures = _figures(H.judge_flight(_run(), rec, P, []))
    for name in ("height_reached", "commands_reached", "path_progress", "position_error_max"):
        assert not figures[name].passed, name


def test_logged_right_but_flown_wrong_fails() -> None:
    """The setpoints name the square's goals but the vehicle flies the mirror (a lying record of
    setpoints cannot pass: ground truth decides)."""
    rec = Record.of(_flight(SCRIPTS["square"], truth_script=WRONG_SCRIPTS["square"]))
    figures = _figures(H.judge_flight(_run(), rec, P, []))
    assert not figures["commands_reached"].passed and not figures["path_progress"].passed


def test_no_offboard_flight_fails_with_the_reason() -> None:
    record = _flight(SCRIPTS["takeoff-land"], stuck=True)
    record["/sim/quad/setpoint"] = []
    record["/sim/quad/mode"] = []
    figures = _figures(H.judge_flight(_run("takeoff-land"), Record.of(record), P, []))
    assert figures["plan_origin_offset"].value is None and not figures["plan_origin_offset"].passed
    assert not figures["commands_reached"].passed and not figures["height_reached"].passed


def test_stream_period_error_is_judged_from_arrival_times() -> None:
    good = _figures(H.judge_stream(Record.of(_flight(SCRIPTS["takeoff-land"])), P))
    assert good["command_period_error_p99"].passed and good["setpoint_rate"].passed
    late = _figures(H.judge_stream(Record.of(_flight(SCRIPTS["takeoff-land"], jitter_s=0.008)), P))
    assert not late["command_period_error_p99"].passed


def test_unsigned_judge_refusals_and_signed_acceptance() -> None:
    refused = [R("/sim/quad/refused", T0 + i * 0.1, {"message": "COMMAND_LONG"}) for i in range(6)]
    refused += [R("/sim/quad/refused", T0 + 1 + i * 0.03, {"message": "SET_POSITION_TARGET_LOCAL_NED"})
                for i in range(30)]
    signed = [R("/sim/quad/command", T0 + 5, {"command": 400, "result": 0, "signed": True}),
              R("/sim/quad/command", T0 + 6, {"command": 22, "result": 0, "signed": True})]
    arms = [R("/sim/quad/arm", T0 + 5, {"armed": True})]
    record = {"/sim/quad/refused": refused, "/sim/quad/command": signed, "/sim/quad/arm": arms}
    good = _figures(H.judge_unsigned(Record.of(record), {"commands": 6}))
    assert all(f.passed for f in good.values()), good
    # an autopilot that took the unsigned arm
    record = {"/sim/quad/refused": refused[3:], "/sim/quad/arm": [R("/sim/quad/arm", T0 + 0.1, {"armed": True})],
              "/sim/quad/command": [R("/sim/quad/command", T0 + 0.1, {"command": 400, "result": 0, "signed": False})]}
    bad = _figures(H.judge_unsigned(Record.of(record), {"commands": 6}))
    for name in ("unsigned_commands_refused", "unsigned_commands_executed", "armed_by_unsigned",
                 "signed_arm_accepted"):
        assert not bad[name].passed, name


def _lost_link_record(reenter: bool = False, land_after_s: float | None = 1.0) -> dict[str, list]:
    record = _flight(SCRIPTS["square"])
    start, end = T0 + 8.0, T0 + 10.0
    record["/sim/quad/setpoint"] = [r for r in record["/sim/quad/setpoint"] if r.t < start]
    last = record["/sim/quad/setpoint"][-1].t
    record["/sim/quad/failsafe"] = [R("/sim/quad/failsafe", last + 1.0, {"mode": "AUTO.LAND",
                                                                        "seconds_after_last_setpoint": 1.0})]
    record["/sim/quad/mode"] = [record["/sim/quad/mode"][0], R("/sim/quad/mode", last + 1.0, {"mode": "AUTO.LAND"})]
    if reenter:
        record["/sim/quad/mode"].append(R("/sim/quad/mode", end + 0.5, {"mode": "OFFBOARD"}))
    record["/sim/quad/command"] = [] if land_after_s is None else [
        R("/sim/quad/command", end + land_after_s, {"command": 21, "result": 0, "signed": False})]
    return record


def test_lost_link_judge() -> None:
    window = [{"kind": "partition", "start_wall": T0 + 8.0, "end_wall": T0 + 10.0}]
    good = _figures(H.judge_lost_link(Record.of(_lost_link_record()), P, window, frozenset({"partition"})))
    assert all(f.passed for f in good.values() if f.judged), good
    assert good["failsafe_latency"].value == pytest.approx(1.0)
    retaken = _figures(H.judge_lost_link(Record.of(_lost_link_record(reenter=True)), P, window,
                                         frozenset({"partition"})))
    assert not retaken["offboard_reentries"].passed
    silent_daemon = _figures(H.judge_lost_link(Record.of(_lost_link_record(land_after_s=None)), P, window,
                                               frozenset({"partition"})))
    assert not silent_daemon["daemon_land_after_link_return"].passed


# ------------------------------------------------------------------------------ the cell contract


def test_cell_specs_every_fault_with_every_scenario_or_a_reason() -> None:
    harness = load_harness("quad")
    assert isinstance(harness, QuadHarness)
    for scenario in harness.scenarios:
        for fault in harness.fault_names():
            why = harness.not_applicable(scenario, fault)
            if why:
                with pytest.raises(CellSpecError, match="cannot apply"):
                    harness.cell_spec(scenario, fault)
            else:
                spec = harness.cell_spec(scenario, fault, params={"vehicle": "point-mass"})
                assert spec.plan == fault_plan("quad", fault)
    assert harness.not_applicable("square", "udp-partition") is None
    assert harness.not_applicable("takeoff-land", "stuck") is None


@pytest.mark.parametrize("bad", [{"height_m": math.inf}, {"speed_mps": math.nan}, {"vehicle": "boat"},
                                 {"nonsense": 1.0}, {"setpoint_hz": 500.0}, {"height_m": "high"}])
def test_build_params_refuses_bad_values(bad: dict) -> None:
    with pytest.raises(CellSpecError):
        load_harness("quad").cell_spec("square", params=bad)


def test_expected_exit_codes() -> None:
    def code(scenario: str, fault: str) -> int | None:
        return H.expected_exit_code(SimpleNamespace(spec=SimpleNamespace(scenario=scenario,
                                                                         plan=fault_plan("quad", fault))))
    assert code("square", "none") == 0
    assert code("square", "udp-partition") == 5
    assert code("takeoff-land", "autopilot-silent") == 5
    assert code("square", "stuck") == 7
    assert code("failsafe", "none") is None
    # the link lost after the autopilot took the land command: the landing goes on, the mission ends as planned
    landing = SimpleNamespace(spec=SimpleNamespace(scenario="takeoff-land", plan=fault_plan("quad", "udp-partition")))
    assert H.expected_exit_code(landing, landing_before_loss=True) == 0
