"""Fault cells of the MWOR robot: the cell contract, the judging functions on synthetic records, and
fault cells end to end through the real processes (simulator, relay, daemon)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.engine import CellSpecError, load_harness, run_cell
from hil.matrix import load_matrix
from hil.robots.mwor import (
    MworHarness,
    corrupted_commands,
    first_at_or_after,
    quantized_commands,
    wheel_stop_reaction,
)


@pytest.fixture(scope="module")
def harness() -> MworHarness:
    h = load_harness("mwor")
    assert isinstance(h, MworHarness)
    return h


# ------------------------------------------------------------------------------ the contract
def test_every_scenario_and_fault_builds_a_spec(harness: MworHarness) -> None:
    assert harness.fault_names() == ("none", "serial-unplug", "serial-bit-errors", "serial-byte-loss",
                                     "serial-delay", "device-silent", "stuck", "cpu-load", "lidar-unplug",
                                     "lidar-garbage")
    for scenario in harness.scenarios:
        for fault in harness.fault_names():
            why = harness.not_applicable(scenario, fault)
            lidar = fault.startswith("lidar-")
            mapping = scenario.startswith("mapping-")
            # the LiDAR faults pair with the room's mapping drive only; a mapping drive with nothing else
            assert (why is None) == (fault == "none" or (lidar and scenario == "mapping-room")
                                     or (not lidar and not mapping)), (scenario, fault, why)
            if why is not None:
                continue
            spec = harness.cell_spec(scenario, fault, seed=2)
            assert spec.seed == 2 and spec.plan.name == fault
            assert spec.name.endswith(("" if fault == "none" else f"-{fault}") + "-s2")


def test_spec_name_and_overrides(harness: MworHarness) -> None:
    spec = harness.cell_spec("figure-eight", "serial-unplug", seed=1, params={"duration_s": 12.0},
                             fault_params={"start_s": 4.0, "duration_s": 1.5})
    assert spec.name == "mwor-figure-eight-serial-unplug-s1"
    assert spec.params.duration_s == 12.0
    (window,) = spec.plan.windows
    assert (window.kind, window.start_s, window.duration_s) == ("unplug", 4.0, 1.5)
    rate = harness.cell_spec("line", "serial-bit-errors", fault_params={"rate": 1e-3}).plan.windows[0]
    assert rate.params["rate"] == 1e-3
    assert harness.cell_spec("circle").name == "mwor-circle"
    (stuck,) = harness.cell_spec("circle", "stuck").device_plan.windows
    assert (stuck.kind, stuck.start_s) == ("body_stuck", 2.0)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"scenario": "zigzag"}, "unknown scenario 'zigzag'"),
    ({"fault": "meteor"}, "unknown fault 'meteor'"),
    ({"params": {"speed": 1}}, "unknown parameter"),
    ({"params": {"rms_limit_m": "x"}}, "rms_limit_m"),
    ({"params": {"rms_limit_m": math.inf}}, "finite"),
    ({"params": {"heading": "sideways"}}, "heading"),
    ({"fault": "serial-unplug", "fault_params": {"rate": 0.1}}, "rate"),
    ({"fault": "serial-bit-errors", "fault_params": {"rate": math.nan}}, "finite"),
    ({"control": "sleepy"}, "unknown control"),
])
def test_cell_spec_errors_name_the_bad_item(harness: MworHarness, kwargs: dict, message: str) -> None:
    args = {"scenario": "line", **kwargs}
    with pytest.raises(CellSpecError, match=message):
        harness.cell_spec(**args)


def test_the_shipped_matrices_hold_every_scenario_and_fault() -> None:
    quick = {c.name: c for c in load_matrix("quick").cells if c.robot == "mwor"}
    assert quick["mwor-figure-eight-stuck"].expect == "fail"
    assert set(quick["mwor-figure-eight-stuck"].expect_failed) >= {"rms_position_error", "path_progress"}
    assert quick["mwor-figure-eight-cpu-load"].params["rate_hz"] == 100.0
    full = [c for c in load_matrix("full").cells if c.robot == "mwor"]
    pairs = {(c.scenario, c.fault) for c in full if c.control == "none"}
    h = load_harness("mwor")
    assert pairs == {(s, f) for s in h.scenarios for f in h.fault_names() if h.not_applicable(s, f) is None}
    assert all(c.expect == "fail" for c in full if c.fault == "stuck" or c.control != "none")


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


# ------------------------------------------------------------------------------ end to end
def _figures(result) -> dict:
    assert result.error is None, result.error
    return {f.name: f for f in result.figures}


@pytest.mark.hil
def test_serial_unplug_cell_stops_the_wheels_and_recovers(harness: MworHarness, tmp_path: Path) -> None:
    spec = harness.cell_spec("figure-eight", "serial-unplug", seed=1, params={"duration_s": 12.0},
                             fault_params={"start_s": 4.0, "duration_s": 2.0})
    result = run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.fault == "serial-unplug"
    assert result.passed, result.failures()
    # the firmware's 500 ms rule stopped them: from the last heartbeat 0.5 s and at most a firmware tick
    # (20 ms) more; the last command may follow that heartbeat by up to a heartbeat period (0.1 s)
    assert 0.49 <= figures["wheels_stopped_after_last_heartbeat"].value <= 0.56
    assert 0.39 <= figures["wheels_stopped_after_last_command"].value <= spec.params.stop_limit_s
    assert figures["link_recovery"].value <= spec.params.recovery_limit_s
    assert figures["wheels_driven_during_outage"].value == 0
    assert figures["link_loss_detected_after"].source == "daemon" and not figures["link_loss_detected_after"].judged
    faults = json.loads((tmp_path / spec.name / "faults.json").read_text())
    assert faults[0]["kind"] == "unplug"
    assert faults[0]["end_s"] - faults[0]["start_s"] == pytest.approx(2.0, abs=0.1)


@pytest.mark.hil
def test_stuck_cell_fails_on_tracking_and_progress_not_by_crashing(harness: MworHarness, tmp_path: Path) -> None:
    spec = harness.cell_spec("figure-eight", "stuck", params={"duration_s": 8.0}, expect="fail",
                             expect_failed=["rms_position_error", "path_progress"])
    result = run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert not result.verdict_without_expectation
    assert result.passed, result.failures()  # failed for the stated reasons
    assert figures["path_progress"].value < 0.6
    assert figures["fault_windows_applied"].passed
    assert figures["daemon_exit_code"].value == 0 and figures["simulator_exit_code"].value == 0


@pytest.mark.hil
@pytest.mark.slow
def test_bit_error_cell_applies_no_corrupted_command(harness: MworHarness, tmp_path: Path) -> None:
    spec = harness.cell_spec("figure-eight", "serial-bit-errors", seed=3, params={"duration_s": 12.0})
    result = run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)
    figures = _figures(result)
    assert result.passed, result.failures()
    assert figures["corrupted_commands_applied"].value == 0
    assert figures["bytes_corrupted"].value >= 1
