"""Quadrotor fault cells: the catalogue under the harness's cell contract, the setpoint-stream judge
on synthetic records of the simulator, the simulator's device faults (the tether of ``stuck``
included), and lost-link cells end to end through the real processes (point-mass vehicle)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from faults.plans import FaultPlan, FaultWindow
from hil.engine import CellSpecError, load_harness, run_cell
from hil.robots.quad import QuadParams, Record, judge_setpoint_stream
from onboard.runtime.telemetry import TelemetryRecord
from sim_backends.quad.device_faults import QuadDeviceFaults
from sim_backends.quad.point_mass import PointMassVehicle, Setpoint

T0 = 1_000.0  # wall time of the synthetic records' start (s)
HARNESS = load_harness("quad")
P = QuadParams(vehicle="point-mass")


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


# -- catalogue and the cell contract ---------------------------------------------------------------
def test_contract_names_and_spec_names() -> None:
    assert "square" in HARNESS.scenarios and HARNESS.fault_names()[0] == "none"
    assert {"udp-partition", "udp-loss", "udp-delay", "udp-duplicate-reorder", "autopilot-silent", "stuck",
            "cpu-load"} <= set(HARNESS.fault_names())
    assert HARNESS.cell_spec("square").name == "quad-square"
    assert HARNESS.cell_spec("square", "udp-loss", 3).name == "quad-square-udp-loss-s3"
    for fault in HARNESS.fault_names():
        assert HARNESS.cell_spec("square", fault).plan.name == fault


def test_fault_params_override_timing_and_parameters() -> None:
    plan = HARNESS.cell_spec("square", "udp-loss", 2, fault_params={"start_s": 1.0, "duration_s": 3.0,
                                                                     "rate": 0.05}).plan
    (window,) = plan.windows
    assert (window.kind, window.start_s, window.duration_s, window.params["rate"], plan.seed) == \
        ("loss", 1.0, 3.0, 0.05, 2)
    both = HARNESS.cell_spec("square", "udp-duplicate-reorder", fault_params={"rate": 0.5}).plan
    assert [w.params["rate"] for w in both.windows] == [0.5, 0.5]
    delay = HARNESS.cell_spec("square", "udp-delay", fault_params={"duration_s": None}).plan
    assert math.isinf(delay.windows[0].duration_s)


@pytest.mark.parametrize(("call", "message"), [
    (lambda: HARNESS.cell_spec("loop"), "unknown scenario 'loop'"),
    (lambda: HARNESS.cell_spec("square", "serial-unplug"), "unknown fault 'serial-unplug'"),
    (lambda: HARNESS.cell_spec("square", "udp-loss", fault_params={"ratio": 0.1}), "unknown parameter"),
    (lambda: HARNESS.cell_spec("square", "udp-loss", fault_params={"rate": "high"}), "rate must be a finite"),
    (lambda: HARNESS.cell_spec("square", "udp-loss", fault_params={"rate": math.inf}), "rate must be a finite"),
    (lambda: HARNESS.cell_spec("square", params={"speed": 1.0}), "unknown parameter"),
    (lambda: HARNESS.cell_spec("square", params={"speed_mps": "fast"}), "speed_mps must be a finite number"),
    (lambda: HARNESS.cell_spec("square", params={"height_m": math.nan}), "height_m must be a finite number"),
    (lambda: HARNESS.cell_spec("unsigned", "udp-partition"), "cannot apply"),
    (lambda: HARNESS.cell_spec("failsafe", "autopilot-silent"), "cannot apply"),
    (lambda: HARNESS.cell_spec("square", "none", fault_params={"rate": 1}), "fault_params given for fault 'none'"),
    (lambda: HARNESS.cell_spec("square", seed=-1), "seed must be"),
    (lambda: HARNESS.cell_spec("square", control="nobody"), "unknown control"),
])
def test_cell_spec_errors_name_what_is_wrong(call, message: str) -> None:
    with pytest.raises(CellSpecError, match=message):
        call()


# -- judging on synthetic records ------------------------------------------------------------------
def test_setpoint_stream_rate_gap_latency_and_staleness() -> None:
    window = {"kind": "loss", "start_wall": T0, "end_wall": T0 + 5.0}
    steady = {"/sim/quad/setpoint": _setpoints(T0, T0 + 5.0, latency_ms=80), "/sim/quad/command": [],
              "/sim/quad/mode": [_mode(T0 - 1.0, "OFFBOARD")], "/sim/quad/failsafe": []}
    figures = _figures(judge_setpoint_stream(Record.of(steady), [window], P))
    assert all(f.passed for f in figures.values()), figures
    assert figures["autopilot_setpoint_rate_min"].value == 30.0
    assert figures["setpoint_latency_p50"].value == pytest.approx(80.0, abs=1.0)
    assert figures["stale_setpoints_applied"].value == 0

    # a gap of 0.8 s (near COM_OF_LOSS_T) and a slow bin
    gappy = dict(steady, **{"/sim/quad/setpoint": _setpoints(T0, T0 + 2.0) + _setpoints(T0 + 2.8, T0 + 5.0)})
    figures = _figures(judge_setpoint_stream(Record.of(gappy), [window], P))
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
    figures = _figures(judge_setpoint_stream(Record.of(stale), [window], P))
    assert figures["stale_setpoints_applied"].value == 14 + 1  # i = 10, 20, ... 140 and the late one
    assert figures["stale_setpoint_age_max"].value == pytest.approx(400.0, abs=40.0)
    assert not figures["stale_setpoint_age_max"].passed

    # a late OFFBOARD after the landing command is a harmful reordering
    landing = dict(steady, **{"/sim/quad/command": [_command(T0 + 4.0, 21)],
                             "/sim/quad/mode": [_mode(T0 - 1.0, "OFFBOARD"), _mode(T0 + 4.0, "AUTO.LAND"),
                                                _mode(T0 + 4.2, "OFFBOARD")],
                             "/sim/quad/failsafe": [_failsafe(T0 + 3.0, 1.0)]})
    figures = _figures(judge_setpoint_stream(Record.of(landing), [window], P))
    assert not figures["mode_changes_after_land"].passed and not figures["failsafes"].passed


# -- the simulator's device faults -----------------------------------------------------------------
def _autopilot(plant=None) -> SimpleNamespace:
    return SimpleNamespace(responsive=True, telemetry_faults={}, dropped_unresponsive=0, suppressed_sends=0,
                           plant=plant or PointMassVehicle())


def test_device_faults_count_from_the_scenario_start() -> None:
    plan = FaultPlan("p", (FaultWindow("device_silent", 1.0, 2.0),
                           FaultWindow("sensor_stuck", 0.5, 1.0, {"sensor": 0}),
                           FaultWindow("sensor_noisy", 0.0, 1.0, {"sensor": 1, "sigma_m": 0.1})), seed=1)
    faults = QuadDeviceFaults(plan, wall_offset=1000.0)
    pilot = _autopilot()
    faults(20.0, pilot)
    assert faults.scenario_start is None and pilot.responsive and pilot.telemetry_faults == {}
    faults.start_at(10.0)
    faults.start_at(15.0)  # only the first call counts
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


@pytest.mark.parametrize("vehicle", ["point-mass", "pybullet"])
def test_body_stuck_tethers_the_vehicle_where_it_is(vehicle: str) -> None:
    if vehicle == "pybullet":
        pytest.importorskip("pybullet")
        from sim_backends.quad.pybullet_quad import PybulletQuadrotor

        plant = PybulletQuadrotor()
    else:
        plant = PointMassVehicle()
    start = plant.state().position
    faults = QuadDeviceFaults(FaultPlan("stuck", (FaultWindow("body_stuck", 0.0, 3.0),)), 0.0)
    pilot = _autopilot(plant)
    faults.start_at(0.0)
    faults(0.01, pilot)
    plant.set_armed(True)
    plant.takeoff(1.0, 1.0)
    for _ in range(200):
        plant.step(0.01)
    held = plant.state()
    assert math.dist(held.position, start) < 0.01 and abs(held.velocity[2]) < 1e-6
    faults(3.5, pilot)  # released: it climbs
    plant.set_setpoint(Setpoint.hold((start[0], start[1], -1.0)))
    for _ in range(300):
        plant.step(0.01)
    assert plant.state().position[2] < -0.3
    if vehicle == "pybullet":
        plant.close()


@pytest.mark.parametrize(("window", "message"), [
    (FaultWindow("motor_error", 0.0), "cannot inject 'motor_error'"),
    (FaultWindow("sensor_stuck", 0.0, params={"sensor": 3}), "sensor must be 0"),
    (FaultWindow("sensor_noisy", 0.0, params={"sigma": 1.0}), "unknown parameter"),
    (FaultWindow("body_stuck", 0.0, params={"sensor": 1.0}), "unknown parameter"),
])
def test_device_fault_errors(window: FaultWindow, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        QuadDeviceFaults(FaultPlan("bad", (window,)), 0.0)


# -- end to end ------------------------------------------------------------------------------------
def _run(tmp_path: Path, scenario: str, fault: str, fault_params: dict | None = None, **params):
    spec = HARNESS.cell_spec(scenario, fault, 0, {"vehicle": "point-mass", **params}, fault_params)
    cell = run_cell(tmp_path / spec.name, spec, progress=lambda _m: None)
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    return spec, cell


@pytest.mark.hil
def test_udp_partition_in_offboard_flight_end_to_end(tmp_path: Path) -> None:
    """A 2 s partition 14 s after the daemon started (the second command of the square): the
    autopilot's failsafe lands, the daemon commands land once the link is back and exits 5."""
    spec, cell = _run(tmp_path, "square", "udp-partition", {"start_s": 14.0})
    assert cell.passed, cell.failures()
    figures = {f.name: f.value for f in cell.figures}
    assert figures["daemon_exit_code"] == 5 and figures["failsafe_mode_land"] == 1.0
    assert figures["commands_reached"] >= 2
    faults = json.loads((tmp_path / spec.name / "faults.json").read_text())
    assert [w["kind"] for w in faults] == ["partition"]
    assert faults[0]["end_s"] - faults[0]["start_s"] == pytest.approx(2.0, abs=0.05)
    assert faults[0]["forward_blocked"] > 0 and faults[0]["back_blocked"] > 0


@pytest.mark.hil
@pytest.mark.parametrize(("fault_params", "phase"), [
    ({"start_s": 1.5}, "takeoff"),
    pytest.param({"start_s": 3.0, "duration_s": 4.0}, "offboard, 4 s", marks=pytest.mark.slow)])
def test_partition_in_every_phase_of_takeoff_land_ends_landed_exit_5(tmp_path: Path, fault_params: dict,
                                                                     phase: str) -> None:
    _spec, cell = _run(tmp_path, "takeoff-land", "udp-partition", fault_params)
    assert cell.passed, (phase, cell.failures())
    figures = {f.name: f.value for f in cell.figures}
    assert figures["daemon_exit_code"] == 5 and figures["landed_and_disarmed"] == 1.0


@pytest.mark.hil
@pytest.mark.slow
def test_partition_during_the_landing_ends_landed_exit_0(tmp_path: Path) -> None:
    """The autopilot had the land command before the link went: it lands on its own; the daemon,
    seeing it landed and disarmed once the link is back, ends the mission as planned."""
    _spec, cell = _run(tmp_path, "takeoff-land", "udp-partition", {"start_s": 6.5, "duration_s": 2.0})
    assert cell.passed, cell.failures()
    figures = {f.name: f for f in cell.figures}
    assert figures["daemon_exit_code"].value == 0 and figures["landed_and_disarmed"].value == 1.0
    assert not figures["daemon_land_after_link_return"].judged
