"""Fault cells of the MWOR and sphere robots: the cell contract, the judging functions on synthetic
records, and one fault cell per robot end to end through the real processes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from faults.plans import NO_FAULT
from hil import mwor_run, sphere_run
from hil.mwor_run import (
    corrupted_commands,
    first_at_or_after,
    quantized_commands,
    wheel_stop_reaction,
)
from hil.sphere_run import corrupted_input_vel, float32, reaction_between


# ------------------------------------------------------------------------------ the contract
@pytest.mark.parametrize("module", [mwor_run, sphere_run])
def test_every_scenario_and_fault_builds_a_spec(module) -> None:
    assert module.FAULT_NAMES[0] == "none"
    for scenario in module.SCENARIO_NAMES:
        for fault in module.FAULT_NAMES:
            spec = module.cell_spec(scenario, fault, seed=2)
            assert spec.seed == 2
            assert spec.fault.name == fault or (fault == "none" and spec.fault is NO_FAULT)
            assert spec.name.endswith(("" if fault == "none" else f"-{fault}") + "-s2")


def test_mwor_spec_name_and_overrides() -> None:
    spec = mwor_run.cell_spec("figure-eight", "serial-unplug", seed=1, params={"duration_s": 12.0},
                              fault_params={"start_s": 4.0, "duration_s": 1.5})
    assert spec.name == "mwor-figure-eight-serial-unplug-s1"
    assert spec.duration_s == 12.0
    (window,) = spec.fault.windows
    assert (window.kind, window.start_s, window.duration_s) == ("unplug", 4.0, 1.5)
    rate = mwor_run.cell_spec("line", "serial-bit-errors", fault_params={"rate": 1e-3}).fault.windows[0]
    assert rate.params["rate"] == 1e-3
    assert mwor_run.cell_spec("circle").name == "mwor-circle"


@pytest.mark.parametrize(("call", "message"), [
    (lambda: mwor_run.cell_spec("zigzag"), "unknown scenario 'zigzag'"),
    (lambda: mwor_run.cell_spec("line", "meteor"), "unknown fault 'meteor'"),
    (lambda: mwor_run.cell_spec("line", params={"speed": 1}), "unknown parameter"),
    (lambda: mwor_run.cell_spec("line", params={"rms_limit_m": "x"}), "rms_limit_m"),
    (lambda: mwor_run.cell_spec("line", "serial-unplug", fault_params={"rate": 0.1}), "rate"),
    (lambda: mwor_run.cell_spec("line", "serial-bit-errors", fault_params={"rate": math.nan}), "finite"),
    (lambda: sphere_run.cell_spec("line-centre", "can-loss", fault_params={"bogus": 1}), "bogus"),
    (lambda: sphere_run.cell_spec("line-centre", seed=-1), "seed"),
    (lambda: sphere_run.cell_spec("line-centre", "none", fault_params={"start_s": 1}), "none"),
])
def test_cell_spec_errors_name_the_bad_item(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


# ----------------------------------------------------------------------- judging, synthetic
def test_wheel_stop_reaction_from_the_devices_record() -> None:
    writes = np.arange(0.0, 5.0, 0.02)  # the link dies after 5.0 s
    goal_t = np.arange(0.0, 7.0, 0.02)
    zero = goal_t > 5.0 + 0.51  # the 500 ms rule at the tick after
    reaction, t_stop, t_last = wheel_stop_reaction(writes, goal_t, zero, window_start=5.0)
    assert t_last == pytest.approx(writes[-1])
    assert t_stop == pytest.approx(goal_t[zero][0])
    assert reaction == pytest.approx(t_stop - writes[-1])
    assert 0.5 < reaction < 0.56
    # A device that never stops the wheels fails the cell (None).
    assert wheel_stop_reaction(writes, goal_t, np.zeros_like(zero), 5.0)[0] is None


def test_first_command_after_the_window() -> None:
    t = np.array([1.0, 2.0, 7.4, 7.5])
    assert first_at_or_after(t, 7.0) == 7.4
    assert first_at_or_after(t, 8.0) is None


def test_corrupted_velocity_commands_are_counted() -> None:
    sent = quantized_commands(np.array([[0.123, -0.2, 0.5], [2.0, 0.0, -9.0]]))  # the second is clamped
    assert sent == {(12, -20, 50), (100, 0, -300)}
    applied = np.array([[12, -20, 50], [100, 0, -300], [0, 0, 0], [12, -20, 51], [13, -20, 50]])
    assert corrupted_commands(applied, sent) == 2


def test_corrupted_input_vel_compares_in_float32() -> None:
    commanded = {0: {float32(1.1), float32(-0.3)}, 1: {float32(2.5)}}
    applied = [(0, float32(1.1)), (0, 0.0), (1, 2.5), (1, 1.1), (0, float32(-0.3) + 1e-3)]
    assert corrupted_input_vel(applied, commanded) == 2


def test_reaction_between_the_faulted_axis_and_the_other() -> None:
    events = [{"node": 1, "t": 9.0, "axis_state": 1, "axis_error": 0},  # an earlier, unrelated idle
              {"node": 0, "t": 10.0, "axis_state": 1, "axis_error": 0x20},
              {"node": 1, "t": 10.15, "axis_state": 1, "axis_error": 0}]
    assert reaction_between(events, 0, 1, 0x20) == pytest.approx(0.15)
    assert reaction_between(events[:2], 0, 1, 0x20) is None
    assert reaction_between(events, 0, 1, 0x1000000) is None


def test_faults_json_is_on_the_cells_time_axis(tmp_path: Path) -> None:
    spans = mwor_run.write_faults_json(tmp_path, [{"kind": "unplug", "start": 105.0, "end": 107.0, "start_s": 5.0,
                                                   "end_s": 7.0, "discarded": 12}], axis_t0=100.0)
    assert spans == [(5.0, 7.0, "unplug")]
    assert json.loads((tmp_path / "faults.json").read_text()) == [
        {"kind": "unplug", "start_s": 5.0, "end_s": 7.0, "discarded": 12}]


def test_sphere_fault_windows_never_end_before_they_start() -> None:
    """A window still open when the record ends closes there, and never before its own start."""
    spec = sphere_run.cell_spec("line-centre-motion", "can-bus-off", fault_params={"start_s": 2.0,
                                                                                   "duration_s": 1.0})
    relay = [{"kind": "bus_off", "start_s": 2.0, "end_s": 3.0}, {"kind": "bus_off", "start_s": 5.0, "end_s": None}]
    windows = sphere_run._fault_windows_wall(spec, {}, relay, t0_wall=100.0, end_wall=104.0)
    assert [(w["start"], w["end"]) for w in windows] == [(102.0, 103.0), (105.0, 105.0)]


# ------------------------------------------------------------------------------ end to end
def _figures(result) -> dict:
    assert result.error is None, result.error
    return {f.name: f for f in result.figures}


def test_mwor_serial_unplug_cell_stops_the_wheels_and_recovers(tmp_path: Path) -> None:
    spec = mwor_run.cell_spec("figure-eight", "serial-unplug", seed=1, params={"duration_s": 12.0},
                              fault_params={"start_s": 4.0, "duration_s": 2.0})
    result = mwor_run.run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.fault == "serial-unplug"
    assert result.passed, result.failures()
    assert 0.45 <= figures["wheels_stopped_after_last_command"].value <= spec.stop_limit_s
    assert figures["link_recovery"].value <= spec.recovery_limit_s
    faults = json.loads((tmp_path / spec.name / "faults.json").read_text())
    assert faults[0]["kind"] == "unplug"
    assert faults[0]["end_s"] - faults[0]["start_s"] == pytest.approx(2.0, abs=0.1)


def test_sphere_motor_error_cell_stops_both_axes(tmp_path: Path) -> None:
    spec = sphere_run.cell_spec("line-centre-motion", "motor-error", params={"length_m": 2.0},
                                fault_params={"start_s": 2.0})
    result = sphere_run.run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.passed, result.failures()
    assert figures["other_axis_idle_after_motor_error"].value <= spec.motor_error_limit_s
    assert figures["daemon_went_safe"].value == 1.0
    assert (tmp_path / spec.name / "faults.json").exists()


@pytest.mark.slow
def test_sphere_can_loss_cell_disarms_within_the_watchdog(tmp_path: Path) -> None:
    spec = sphere_run.cell_spec("line-centre-motion", "can-loss", params={"length_m": 2.0},
                                fault_params={"start_s": 2.0})
    result = sphere_run.run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.passed, result.failures()
    for node in (0, 1):
        assert 0.495 <= figures[f"watchdog_disarm_node{node}"].value <= 0.55
    for window in json.loads((tmp_path / spec.name / "faults.json").read_text()):
        assert window["end_s"] >= window["start_s"]


@pytest.mark.slow
def test_mwor_bit_error_cell_applies_no_corrupted_command(tmp_path: Path) -> None:
    spec = mwor_run.cell_spec("figure-eight", "serial-bit-errors", seed=3, params={"duration_s": 12.0})
    result = mwor_run.run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.passed, result.failures()
    assert figures["corrupted_commands_applied"].value == 0
    assert figures["bytes_corrupted"].value >= 1


def test_tracking_bound_leaves_out_declared_link_losses() -> None:
    t = np.arange(0.0, 20.0, 1.0)
    keep = mwor_run.outside_link_losses(t, lost_t=[5.0], restored_t=[7.0], settle_s=4.0)
    assert list(t[~keep]) == [5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
    never_back = mwor_run.outside_link_losses(t, lost_t=[15.0], restored_t=[7.0], settle_s=4.0)
    assert list(t[~never_back]) == [15.0, 16.0, 17.0, 18.0, 19.0]
    assert mwor_run.outside_link_losses(t, [], [], 4.0).all()
