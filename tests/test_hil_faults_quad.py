"""Quadrotor fault cells: the catalogue and its cell contract, the judging functions on synthetic
records of the simulator, the simulator's device faults, and the udp-partition cell end to end
through the real processes (point-mass vehicle)."""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path
from types import SimpleNamespace

import pytest

from faults.plans import FaultPlan, FaultWindow
from hil.quad_run import (
    FAULT_NAMES,
    SCENARIO_NAMES,
    cell_spec,
    fault_plan,
    judge_failsafe_on_lost_stream,
    judge_link_return,
    judge_setpoint_stream,
    judge_stale_link,
    run_cell,
)
from onboard.runtime.telemetry import TelemetryRecord
from sim_backends.quad.device_faults import QuadDeviceFaults

T0 = 1_000.0  # wall time of the synthetic records' start (s)


def _figures(figures) -> dict:
    return {f.name: f for f in figures}


def _setpoints(start: float, end: float, hz: float = 30.0, outcome: str = "applied", latency_ms: int = 2,
               stamp=None) -> list[TelemetryRecord]:
    out = []
    n = round((end - start) * hz)
    for i in range(n):
        t = start + i / hz
        sent_ms = int(t * 1000) - latency_ms if stamp is None else stamp(i, t)
        out.append(TelemetryRecord("/sim/quad/setpoint", t, {"time_boot_ms": sent_ms, "outcome": outcome,
                                                             "received_ms": int(t * 1000)}))
    return out


def _mode(t: float, mode: str) -> TelemetryRecord:
    return TelemetryRecord("/sim/quad/mode", t, {"mode": mode, "previous": "", "reason": "", "failsafe": False})


def _command(t: float, command: int) -> TelemetryRecord:
    return TelemetryRecord("/sim/quad/command", t, {"command": command, "result": 0, "duplicate": False,
                                                    "message": "COMMAND_LONG", "source": [1, 191]})


def _failsafe(t: float, since: float, mode: str = "AUTO.LAND") -> TelemetryRecord:
    return TelemetryRecord("/sim/quad/failsafe", t, {"action": 4, "mode": mode, "seconds_after_last_setpoint": since,
                                                     "last_setpoint_wall": t - since})


def _partition_record(start: float = T0 + 5.0, duration: float = 2.0, failsafe_delay: float = 1.0,
                      reenter: bool = False) -> dict:
    setpoints = _setpoints(T0 + 1.0, start)  # the stream stops at the partition
    last = setpoints[-1].t
    failsafe_t = last + failsafe_delay
    modes = [_mode(T0 + 1.0, "OFFBOARD"), _mode(failsafe_t, "AUTO.LAND")]
    if reenter:
        modes.append(_mode(start + duration + 0.5, "OFFBOARD"))
        setpoints += _setpoints(start + duration + 0.5, start + duration + 1.0)
    return {"/sim/quad/setpoint": setpoints, "/sim/quad/mode": modes,
            "/sim/quad/failsafe": [_failsafe(failsafe_t, failsafe_t - last)],
            "/sim/quad/command": [_command(start + duration + 1.1, 21)]}


def _spec(fault: str = "udp-partition", **params):
    return cell_spec("square", fault, 0, {"vehicle": "point-mass", **params})


# -- catalogue and the cell contract ---------------------------------------------------------------
def test_contract_names_and_spec_names() -> None:
    assert "square" in SCENARIO_NAMES and FAULT_NAMES[0] == "none"
    assert {"udp-partition", "udp-loss", "udp-delay", "udp-duplicate-reorder", "autopilot-silent"} <= set(FAULT_NAMES)
    assert cell_spec("square").name == "quad-square-room-pybullet"
    assert cell_spec("square", "udp-loss", 3).name == "quad-square-room-pybullet-udp-loss-s3"
    for fault in FAULT_NAMES:
        assert cell_spec("square", fault).fault.name == fault


def test_fault_params_override_timing_and_parameters() -> None:
    plan = fault_plan("udp-loss", 2, {"start_s": 1.0, "duration_s": 3.0, "rate": 0.05})
    (window,) = plan.windows
    assert (window.kind, window.start_s, window.duration_s, window.params["rate"], plan.seed) == \
        ("loss", 1.0, 3.0, 0.05, 2)
    both = fault_plan("udp-duplicate-reorder", 0, {"rate": 0.5})
    assert [w.params["rate"] for w in both.windows] == [0.5, 0.5]
    assert math.isinf(fault_plan("udp-delay", 0, {"duration_s": None}).windows[0].duration_s)


@pytest.mark.parametrize(("call", "message"), [
    (lambda: cell_spec("loop"), "unknown quad scenario 'loop'"),
    (lambda: cell_spec("square", "serial-unplug"), "unknown quad fault 'serial-unplug'"),
    (lambda: cell_spec("square", "udp-loss", fault_params={"ratio": 0.1}), "unknown parameter 'ratio'"),
    (lambda: cell_spec("square", "udp-loss", fault_params={"rate": "high"}), "rate must be a number"),
    (lambda: cell_spec("square", params={"speed": 1.0}), "unknown quad parameter 'speed'"),
    (lambda: cell_spec("square", params={"speed_mps": "fast"}), "speed_mps must be a float"),
    (lambda: cell_spec("square", params={"fault": "x"}), "unknown quad parameter 'fault'"),
    (lambda: cell_spec("unsigned", "udp-partition"), "needs offboard flight"),
    (lambda: cell_spec("square", "none", fault_params={"rate": 1}), "fault_params given for fault 'none'"),
    (lambda: cell_spec("square", seed=-1), "seed must be"),
])
def test_cell_spec_errors_name_what_is_wrong(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


# -- judging on synthetic records ------------------------------------------------------------------
def _window(start: float, duration: float) -> dict:
    return {"kind": "partition", "start_wall": start, "end_wall": start + duration}


def test_partition_judged_passing_on_a_good_record() -> None:
    spec = _spec()
    sim = _partition_record()
    window = _window(T0 + 5.0, 2.0)
    figures = _figures(judge_failsafe_on_lost_stream(sim, window, spec)
                       + judge_link_return(sim, window, spec, 5, T0 + 20.0))
    assert all(f.passed for f in figures.values()), [f for f in figures.values() if not f.passed]
    assert figures["failsafe_latency"].value == pytest.approx(1.0)
    assert figures["daemon_safe_command_after_link_return"].value == pytest.approx(1.1)


def test_partition_judged_failing_when_the_failsafe_is_late_or_control_taken_back() -> None:
    spec = _spec()
    window = _window(T0 + 5.0, 2.0)
    late = _figures(judge_failsafe_on_lost_stream(_partition_record(failsafe_delay=1.6), window, spec))
    assert not late["failsafe_latency"].passed and not late["failsafe_after_fault_start"].passed
    early = _figures(judge_failsafe_on_lost_stream(_partition_record(failsafe_delay=0.5), window, spec))
    assert not early["failsafe_latency_min"].passed
    back = _figures(judge_failsafe_on_lost_stream(_partition_record(reenter=True), window, spec))
    assert back["offboard_reentries"].value == 1 and not back["offboard_reentries"].passed
    assert not back["setpoints_applied_after_failsafe"].passed
    quiet = _partition_record()
    quiet["/sim/quad/command"] = []
    ret = _figures(judge_link_return(quiet, window, spec, 0, T0 + 20.0))
    assert ret["daemon_safe_command_after_link_return"].value is None
    assert not ret["daemon_safe_command_after_link_return"].passed and not ret["daemon_exit_code"].passed
    none = _figures(judge_failsafe_on_lost_stream({"/sim/quad/setpoint": []}, window, spec))
    assert not none["failsafe_latency"].passed


def test_stale_link_judged_from_the_setpoints_at_the_simulator() -> None:
    spec = _spec("autopilot-silent")
    start = T0 + 5.0
    window = {"kind": "device_silent", "start_wall": start, "end_wall": start + 4.0}
    good = {"/sim/quad/setpoint": _setpoints(T0, start) + _setpoints(start, start + 3.05, outcome="dropped")}
    figures = _figures(judge_stale_link(good, window, spec, 1, T0 + 20.0))
    assert all(f.passed for f in figures.values()), figures
    assert figures["daemon_stream_stop_after_silence"].value == pytest.approx(3.0, abs=0.05)
    resumed = {"/sim/quad/setpoint": good["/sim/quad/setpoint"] + _setpoints(start + 4.5, start + 5.0)}
    never_stopped = {"/sim/quad/setpoint": _setpoints(T0, start + 4.0, outcome="dropped")}
    assert not _figures(judge_stale_link(resumed, window, spec, 1, T0 + 20.0))["setpoints_after_silence"].passed
    late = _figures(judge_stale_link(never_stopped, window, spec, 0, T0 + 20.0))
    assert not late["daemon_stream_stop_after_silence"].passed and not late["daemon_exit_code"].passed


def test_setpoint_stream_rate_gap_latency_and_staleness() -> None:
    spec = _spec("udp-duplicate-reorder")
    window = {"kind": "loss", "start_wall": T0, "end_wall": T0 + 5.0}
    steady = {"/sim/quad/setpoint": _setpoints(T0, T0 + 5.0, latency_ms=80), "/sim/quad/command": [],
              "/sim/quad/mode": [], "/sim/quad/failsafe": []}
    figures = _figures(judge_setpoint_stream(steady, [window], spec, T0 + 6.0))
    assert all(f.passed for f in figures.values()), figures
    assert figures["autopilot_setpoint_rate_min"].value == 30.0
    assert figures["setpoint_latency_p50"].value == pytest.approx(80.0, abs=1.0)
    assert figures["stale_setpoints_applied"].value == 0

    # a gap of 0.8 s (near COM_OF_LOSS_T) and a slow bin
    gappy = dict(steady, **{"/sim/quad/setpoint": _setpoints(T0, T0 + 2.0) + _setpoints(T0 + 2.8, T0 + 5.0)})
    figures = _figures(judge_setpoint_stream(gappy, [window], spec, T0 + 6.0))
    assert figures["autopilot_setpoint_gap_max"].value == pytest.approx(0.8, abs=0.04)
    assert not figures["autopilot_setpoint_gap_max"].passed

    # every 10th setpoint arrives after the next two (by the sender's stamps), one 400 ms late
    def stamp(i: int, t: float) -> int:
        base = int(t * 1000)
        return base - 2 * 33 if i % 10 == 0 else base
    reordered = _setpoints(T0, T0 + 5.0, stamp=stamp)
    reordered.append(TelemetryRecord("/sim/quad/setpoint", T0 + 5.0, {
        "time_boot_ms": int((T0 + 4.6) * 1000), "outcome": "applied", "received_ms": int((T0 + 5.0) * 1000)}))
    stale = dict(steady, **{"/sim/quad/setpoint": reordered})
    figures = _figures(judge_setpoint_stream(stale, [window], spec, T0 + 6.0))
    assert figures["stale_setpoints_applied"].value == 14 + 1  # i = 10, 20, ... 140 and the late one
    assert figures["stale_setpoint_age_max"].value == pytest.approx(400.0, abs=40.0)
    assert not figures["stale_setpoint_age_max"].passed

    # a late OFFBOARD after the landing command is a harmful reordering
    landing = dict(steady, **{"/sim/quad/command": [_command(T0 + 4.0, 21)],
                             "/sim/quad/mode": [_mode(T0 + 4.0, "AUTO.LAND"), _mode(T0 + 4.2, "OFFBOARD")],
                             "/sim/quad/failsafe": [_failsafe(T0 + 3.0, 1.0)]})
    figures = _figures(judge_setpoint_stream(landing, [window], spec, T0 + 6.0))
    assert not figures["mode_changes_after_land"].passed and not figures["failsafes"].passed


# -- the simulator's device faults -----------------------------------------------------------------
class _FakeAutopilot(SimpleNamespace):
    pass


def _autopilot(mode_main: int = 6, at: float = 10.0) -> _FakeAutopilot:
    record = SimpleNamespace(time=at, mode=SimpleNamespace(main=mode_main))
    return _FakeAutopilot(mode_log=deque([record]), responsive=True, telemetry_faults={},
                          dropped_unresponsive=0, suppressed_sends=0)


def test_device_faults_count_from_the_first_offboard_entry() -> None:
    plan = FaultPlan("p", (FaultWindow("device_silent", 1.0, 2.0),
                           FaultWindow("sensor_stuck", 0.5, 1.0, {"sensor": 0}),
                           FaultWindow("sensor_noisy", 0.0, 1.0, {"sensor": 1, "sigma_m": 0.1})), seed=1)
    faults = QuadDeviceFaults(plan, wall_offset=1000.0)
    idle = _autopilot(mode_main=4)
    faults(20.0, idle)
    assert faults.scenario_start is None and idle.responsive
    pilot = _autopilot(at=10.0)
    faults(10.2, pilot)
    assert faults.scenario_start == 10.0 and pilot.responsive
    noisy = pilot.telemetry_faults["LOCAL_POSITION_NED"]
    values = [noisy((1.0, 2.0, -1.0, 0.0, 0.0, 0.0)) for _ in range(400)]
    spread = sum((v[0] - 1.0) ** 2 for v in values) / len(values)
    assert 0.07 < math.sqrt(spread) < 0.13
    faults(10.6, pilot)
    stuck = pilot.telemetry_faults["DISTANCE_SENSOR"]
    assert stuck(0.9) == 0.9 and stuck(0.5) == 0.9
    pilot.dropped_unresponsive = 5
    faults(11.1, pilot)
    assert not pilot.responsive and set(pilot.telemetry_faults) == {"DISTANCE_SENSOR"}
    pilot.dropped_unresponsive, pilot.suppressed_sends = 25, 40
    faults(13.0, pilot)
    assert pilot.responsive and pilot.telemetry_faults == {}
    silent = faults.window_records()[0]
    assert silent["started_wall"] == pytest.approx(1011.0) and silent["ended_wall"] == pytest.approx(1013.0)
    assert silent["received_discarded"] == 20 and silent["sends_suppressed"] == 40


@pytest.mark.parametrize(("window", "message"), [
    (FaultWindow("motor_error", 0.0), "cannot inject 'motor_error'"),
    (FaultWindow("sensor_stuck", 0.0, params={"sensor": 3}), "sensor must be 0"),
    (FaultWindow("sensor_noisy", 0.0, params={"sigma": 1.0}), "unknown parameter"),
])
def test_device_fault_errors(window: FaultWindow, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        QuadDeviceFaults(FaultPlan("bad", (window,)), 0.0)


# -- end to end ------------------------------------------------------------------------------------
@pytest.mark.hil
def test_udp_partition_cell_end_to_end(tmp_path: Path) -> None:
    spec = cell_spec("square", "udp-partition", 0, {"vehicle": "point-mass", "speed_mps": 1.0})
    cell = run_cell(tmp_path / spec.name, spec, progress=lambda _m: None)
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    assert cell.passed, cell.failures()
    assert cell.fault == "udp-partition"
    figures = {f.name: f.value for f in cell.figures}
    assert figures["daemon_exit_code"] == 5
    faults = json.loads((tmp_path / spec.name / "faults.json").read_text())
    assert [w["kind"] for w in faults] == ["partition"]
    assert faults[0]["end_s"] - faults[0]["start_s"] == pytest.approx(2.0, abs=0.01)
    assert faults[0]["forward_blocked"] > 0 and faults[0]["back_blocked"] > 0
    assert {p.name for p in cell.plots} >= {"height.png", "stream.png"}
