"""Spherical-robot HIL cells through the one engine (``hil.engine.run_cell`` with
``hil.robots.sphere.SphereHarness``): simulator and daemon as two processes over the simulated
USB-CAN adapter (python-can slcan on a pty), judged from the simulator's record only."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.engine import load_harness, run_cell
from hil.report import CellResult, Figure

pytestmark = pytest.mark.hil

HARNESS = load_harness("sphere")


def run(tmp_path: Path, scenario: str, fault: str = "none", **kwargs: object) -> CellResult:
    spec = HARNESS.cell_spec(scenario, fault, **kwargs)  # type: ignore[arg-type]
    return run_cell(tmp_path / spec.name, spec, progress=lambda _m: None, harness=HARNESS)


def check(cell: CellResult) -> dict[str, Figure]:
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    assert cell.passed, cell.failures()
    assert all(p.exists() for p in cell.plots) and len(cell.plots) >= 2
    figures = {f.name: f for f in cell.figures}
    assert all(f.source == "judge" for f in cell.judged_figures)  # the daemon's word never decides
    return figures


def test_straight_line_with_the_motion_controller(tmp_path: Path) -> None:
    """The CI cell: 2 m of the centre line, started 5° off its direction: progress, error, loop timing
    (judged here against one period, the rate holding; the matrices judge the 2 ms bar, which the
    pty of the simulated adapter can miss on a machine loaded beside the cell)."""
    figures = check(run(tmp_path, "line-centre-motion", params={"length_m": 2.0, "period_error_p99_limit_ms": 10.0}))
    assert figures["path_progress"].value >= 1.85 and figures["path_completed"].value == 1.0
    assert figures["axes_idle_at_end"].value == 1.0 and figures["safety_trips"].value == 0.0
    assert figures["bus_frames_per_s"].value is not None and figures["bus_frames_per_s"].value > 500
    assert figures["command_period_error_p99"].judged


def test_stream_loss_disarms_by_the_watchdog(tmp_path: Path) -> None:
    figures = check(run(tmp_path, "watchdog"))
    for node in (0, 1):
        assert 0.495 <= figures[f"watchdog_disarm_node{node}"].value <= 0.55
    assert figures["path_progress"].passed


def test_a_ball_held_in_place_fails_on_progress(tmp_path: Path) -> None:
    """The stuck fault: the shell held from 2 s on; the cell fails on its judged progress, not by crashing."""
    cell = run(tmp_path, "line-centre-motion", "stuck", params={"length_m": 1.5}, expect="fail",
               expect_failed=["path_progress", "path_completed"])
    assert cell.error is None, cell.error
    assert cell.passed, cell.failures()
    figures = {f.name: f for f in cell.figures}
    assert figures["path_progress"].value < 0.5
    assert figures["device_faults_applied"].passed


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["line-centre", "line-centre-motion", "line-above", "line-above-motion",
                                      "curve-fan", "curve-fan-nobalance"])
def test_paper_scenarios(tmp_path: Path, scenario: str) -> None:
    figures = check(run(tmp_path, scenario))
    if scenario in ("line-centre", "line-above"):
        assert figures["error_growth"].value > 0.2


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["line-centre", "line-centre-motion", "line-above", "line-above-motion",
                                      "curve-fan", "curve-fan-nobalance"])
def test_every_tracking_scenario_held_in_place_fails(tmp_path: Path, scenario: str) -> None:
    cell = run(tmp_path, scenario, "stuck", expect="fail", expect_failed=["path_progress"])
    assert cell.error is None and cell.passed, cell.failures()
