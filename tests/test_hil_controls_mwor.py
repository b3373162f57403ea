"""MWOR negative controls: a daemon that does nothing (idle), one that streams zero commands while
logging the right reference and plausible events (zero-commands), and the real daemon driving
another path (wrong-path) must each fail a tracking cell and a fault cell, for the stated reasons and
without an error."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.engine import load_harness, run_cell
from hil.report import CellResult

pytestmark = pytest.mark.hil

CONTROLS = ("idle", "zero-commands", "wrong-path")
#: Figures each control must fail in the tracking cell (and, with a link fault, in the fault cell).
MUST_FAIL = {
    ("idle", "none"): {"rms_position_error", "path_progress", "motion_start_offset", "heartbeat_timeouts"},
    ("zero-commands", "none"): {"rms_position_error", "path_progress", "motion_start_offset"},
    ("wrong-path", "none"): {"rms_position_error", "max_position_error", "path_progress"},
    ("idle", "serial-unplug"): {"path_progress", "wheels_stopped_after_last_command", "link_recovery"},
    ("zero-commands", "serial-unplug"): {"path_progress", "max_position_error_after_recovery"},
    ("wrong-path", "serial-unplug"): {"path_progress", "max_position_error_before_fault"},
}


def _run(tmp_path: Path, scenario: str, fault: str, control: str, duration_s: float = 8.0) -> CellResult:
    harness = load_harness("mwor")
    fault_params = {"start_s": 2.0, "duration_s": 1.0} if fault == "serial-unplug" else None
    params = {"duration_s": duration_s, **({"settle_s": 3.0} if fault == "serial-unplug" else {})}
    spec = harness.cell_spec(scenario, fault, params=params, fault_params=fault_params, control=control)
    return run_cell(tmp_path / spec.name, spec, progress=lambda _line: None)


def _failed(result: CellResult) -> set[str]:
    return {f.name for f in result.figures if f.judged and not f.passed}


# the deceptive controls on the tracking cell and the most deceptive on the fault cell in the default run;
# the idle daemon (it fails everything) with the slow tests
@pytest.mark.parametrize(("control", "fault"), [
    *((c, "none") if c != "idle" else pytest.param(c, "none", marks=pytest.mark.slow) for c in CONTROLS),
    *((c, "serial-unplug") if c == "zero-commands" else pytest.param(c, "serial-unplug", marks=pytest.mark.slow)
      for c in CONTROLS)])
def test_every_control_fails_a_tracking_and_a_fault_cell(tmp_path: Path, control: str, fault: str) -> None:
    result = _run(tmp_path, "figure-eight", fault, control)
    assert result.error is None, result.error
    assert result.control == control
    assert not result.verdict_without_expectation
    assert MUST_FAIL[(control, fault)] <= _failed(result), result.failures()
    # it failed on the judge's figures, not on a crash: both processes stopped cleanly
    figures = {f.name: f for f in result.figures}
    assert figures["simulator_exit_code"].value == 0 and figures["daemon_exit_code"].value == 0


@pytest.mark.slow
@pytest.mark.timeout(3600)  # every scenario × fault in one test: about 50 cells
@pytest.mark.parametrize("control", CONTROLS)
def test_every_control_fails_every_scenario_and_fault(tmp_path: Path, control: str) -> None:
    """The exhaustive sweep: every scenario × fault that can apply (the harness says why a pair cannot)
    with each control fails (none with an error)."""
    harness = load_harness("mwor")
    cells = 0
    for scenario in harness.scenarios:
        for fault in harness.fault_names():
            if harness.not_applicable(scenario, fault) is not None:
                continue
            cells += 1
            result = _run(tmp_path, scenario, fault, control)
            assert result.error is None, (scenario, fault, result.error)
            assert not result.verdict_without_expectation, (scenario, fault)
            assert _failed(result) & {"rms_position_error", "path_progress"}, (scenario, fault, result.failures())
    assert cells >= len(harness.scenarios) * 2  # the LiDAR faults skip the tracking scenarios, not everything
