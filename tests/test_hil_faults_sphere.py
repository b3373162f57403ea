"""Fault cells of the spherical robot: the cell contract through the harness, and fault cells end
to end through the real processes, judged from the simulator's record."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.engine import CellSpecError, load_harness, run_cell
from hil.report import CellResult, Figure
from hil.robots.sphere import corrupted_input_vel, float32

HARNESS = load_harness("sphere")


# ------------------------------------------------------------------------------ the contract
def test_every_scenario_and_fault_builds_a_spec() -> None:
    assert HARNESS.fault_names()[0] == "none"
    assert set(HARNESS.fault_names()) == {"none", "can-loss", "can-bus-off", "can-error-frames", "motor-error",
                                          "imu-stuck", "imu-noisy", "stuck", "cpu-load"}
    for scenario in HARNESS.scenarios:
        for fault in HARNESS.fault_names():
            if HARNESS.not_applicable(scenario, fault):
                continue
            spec = HARNESS.cell_spec(scenario, fault, seed=2)
            assert spec.seed == 2 and spec.fault == fault
            assert spec.name.endswith(("" if fault == "none" else f"-{fault}") + "-s2")


@pytest.mark.parametrize(("call", "message"), [
    (lambda: HARNESS.cell_spec("zigzag"), "unknown scenario 'zigzag'"),
    (lambda: HARNESS.cell_spec("line-centre", "meteor"), "unknown fault 'meteor'"),
    (lambda: HARNESS.cell_spec("line-centre", "can-loss", fault_params={"bogus": 1}), "bogus"),
    (lambda: HARNESS.cell_spec("line-centre", seed=-1), "seed"),
    (lambda: HARNESS.cell_spec("line-centre", "none", fault_params={"start_s": 1}), "none"),
    (lambda: HARNESS.cell_spec("line-centre", params={"speed_mps": math.inf}), "finite"),
    (lambda: HARNESS.cell_spec("line-centre", params={"length_m": math.nan}), "finite"),
    (lambda: HARNESS.cell_spec("line-centre", params={"length_m": -1.0}), "length_m"),
    (lambda: HARNESS.cell_spec("line-centre", control="dance"), "unknown control"),
    (lambda: HARNESS.cell_spec("line-centre", expect="fail"), "expect_failed"),
])
def test_cell_spec_errors_name_the_bad_item(call, message: str) -> None:
    with pytest.raises(CellSpecError, match=message):
        call()


def test_corrupted_input_vel_compares_in_float32() -> None:
    commanded = {0: {float32(1.1), float32(-0.3)}, 1: {float32(2.5)}}
    applied = [(0, float32(1.1)), (0, 0.0), (1, 2.5), (1, 1.1), (0, float32(-0.3) + 1e-3)]
    assert corrupted_input_vel(applied, commanded) == 2


# ------------------------------------------------------------------------------ end to end
def run(tmp_path: Path, fault: str, **fault_params: float) -> tuple[CellResult, dict[str, Figure]]:
    spec = HARNESS.cell_spec("line-centre-motion", fault, params={"length_m": 2.0}, fault_params=fault_params)
    result = run_cell(tmp_path / spec.name, spec, progress=lambda _line: None, harness=HARNESS)
    assert result.error is None, result.error + "\n" + "\n".join(result.logs.values())
    return result, {f.name: f for f in result.figures}


@pytest.mark.hil
def test_motor_error_stops_both_axes(tmp_path: Path) -> None:
    result, figures = run(tmp_path, "motor-error", start_s=2.0)
    assert result.passed, result.failures()
    assert figures["other_axis_idle_after_motor_error"].value <= HARNESS.make_params("x", {}).motor_error_limit_s
    assert figures["daemon_exit_code"].value == 3.0


@pytest.mark.hil
def test_a_frozen_imu_takes_the_robot_to_safe(tmp_path: Path) -> None:
    """imu-stuck: fresh frames with frozen values; the daemon detects it and both axes go IDLE."""
    result, figures = run(tmp_path, "imu-stuck", start_s=2.0)
    assert result.passed, result.failures()
    assert figures["axes_idle_after_fault"].value <= 0.3 + 0.2
    assert "IMU frozen" in figures["daemon_fault_event_after"].description


@pytest.mark.hil
@pytest.mark.slow
def test_can_loss_goes_safe(tmp_path: Path) -> None:
    result, figures = run(tmp_path, "can-loss", start_s=2.0)
    assert result.passed, result.failures()
    assert figures["stopped_driving_after"].passed and figures["daemon_exit_code"].value == 3.0


@pytest.mark.hil
@pytest.mark.slow
def test_error_frames_never_execute_a_corrupted_command(tmp_path: Path) -> None:
    result, figures = run(tmp_path, "can-error-frames")
    assert result.passed, result.failures()
    assert figures["frames_destroyed"].value >= 1 and figures["commands_out_of_range"].value == 0
