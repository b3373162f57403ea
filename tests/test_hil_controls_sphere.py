"""Negative controls of the spherical robot: a daemon that does nothing (``idle``), one that streams
zero velocity while logging a plausible run and a "path done" event (``zero-commands``), and the
real daemon driving another path (``wrong-path``) must each fail every cell, for the stated reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.engine import load_harness, run_cell
from hil.report import CellResult

pytestmark = pytest.mark.hil

HARNESS = load_harness("sphere")
CONTROLS = ("idle", "zero-commands", "wrong-path")
#: control → figures that must fail in a tracking cell and in a go-safe fault cell
TRACKING_REASONS = {"idle": {"path_progress", "path_completed"}, "zero-commands": {"path_progress", "path_completed"},
                    "wrong-path": {"path_progress", "max_trajectory_error"}}
FAULT_REASONS = {"idle": {"path_progress", "daemon_exit_code"}, "zero-commands": {"path_progress", "daemon_exit_code"},
                 "wrong-path": {"path_progress", "max_trajectory_error"}}


def run(tmp_path: Path, scenario: str, fault: str, control: str, params: dict | None = None) -> CellResult:
    spec = HARNESS.cell_spec(scenario, fault, params=params, control=control)
    return run_cell(tmp_path / spec.name, spec, progress=lambda _m: None, harness=HARNESS)


def failed(cell: CellResult) -> set[str]:
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    assert not cell.passed, f"control {cell.control} passed {cell.name}"
    return {f.name for f in cell.judged_figures if not f.passed}


# wrong-path on the tracking cell in the default run (zero-commands: the test below); the others slow
@pytest.mark.parametrize("control", [c if c == "wrong-path" else pytest.param(c, marks=pytest.mark.slow)
                                     for c in CONTROLS])
def test_control_fails_a_tracking_cell(tmp_path: Path, control: str) -> None:
    cell = run(tmp_path, "line-centre-motion", "none", control, {"length_m": 1.5})
    assert TRACKING_REASONS[control] <= failed(cell), cell.failures()


# the fault cell with the most deceptive control in the default run; the others with the slow tests
@pytest.mark.parametrize("control", [c if c == "zero-commands" else pytest.param(c, marks=pytest.mark.slow)
                                     for c in CONTROLS])
def test_control_fails_a_fault_cell(tmp_path: Path, control: str) -> None:
    cell = run(tmp_path, "line-centre-motion", "can-bus-off", control, {"length_m": 1.5})
    assert FAULT_REASONS[control] <= failed(cell), cell.failures()


def test_zero_commands_reaches_the_controllers_and_logs_a_completed_path(tmp_path: Path) -> None:
    """The control really streams over CAN and claims success: only the simulator's record fails it."""
    cell = run(tmp_path, "line-centre-motion", "none", "zero-commands", {"length_m": 0.5})
    figures = {f.name: f for f in cell.figures}
    assert figures["commands_received"].value > 500
    assert figures["daemon_path_done"].value == 1.0 and not figures["daemon_path_done"].judged
    assert not figures["path_progress"].passed


@pytest.mark.slow
@pytest.mark.parametrize("control", CONTROLS)
@pytest.mark.parametrize("scenario", sorted(HARNESS.scenarios))
@pytest.mark.parametrize("fault", HARNESS.fault_names())
def test_every_control_fails_every_cell(tmp_path: Path, control: str, scenario: str, fault: str) -> None:
    if HARNESS.not_applicable(scenario, fault):
        pytest.skip(HARNESS.not_applicable(scenario, fault))
    cell = run(tmp_path, scenario, fault, control, {"length_m": 1.5})
    assert "path_progress" in failed(cell), cell.failures()
