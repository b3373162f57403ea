"""Quadrotor HIL cells through the one cell engine: simulator and daemon as two processes, judged
from the simulator's record (ground truth, the autopilot's record of what it received and did)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.engine import load_harness, run_cell

pytestmark = pytest.mark.hil
HARNESS = load_harness("quad")


def _cell(tmp_path: Path, scenario: str, fault: str = "none", **params):
    spec = HARNESS.cell_spec(scenario, fault, 0, params)
    cell = run_cell(tmp_path / spec.name, spec, progress=lambda _m: None)
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    assert cell.passed, cell.failures()
    assert not [f for f in cell.figures if f.source == "daemon" and f.judged]
    return {f.name: f.value for f in cell.figures}


@pytest.mark.slow
def test_square_in_the_room(tmp_path: Path) -> None:
    figures = _cell(tmp_path, "square", vehicle="pybullet", speed_mps=1.0)
    assert figures["commands_reached"] == 8 and figures["path_progress"] >= 0.95
    assert figures["daemon_exit_code"] == 0


def test_offboard_loss_failsafe_lands(tmp_path: Path) -> None:
    figures = _cell(tmp_path, "failsafe", vehicle="point-mass", speed_mps=1.0)
    assert 1.0 <= figures["failsafe_latency"] <= 1.3


def test_unsigned_commands_refused_signed_ones_fly(tmp_path: Path) -> None:
    # the cell is about signing; its stream-timing bound is the load-tolerant one (a loaded CI machine
    # stalled the 30 Hz stream to p99 3.5 ms once; the timing target is judged in the matrices)
    figures = _cell(tmp_path, "unsigned", vehicle="point-mass", period_error_p99_limit_ms=6.0)
    assert figures["unsigned_commands_refused"] >= 6 and figures["unsigned_setpoints_refused"] >= 10
    assert figures["armed_by_unsigned"] == 0 and figures["signed_arm_accepted"] == 1
    assert figures["height_reached"] >= 0.85


@pytest.mark.slow
@pytest.mark.parametrize("world", ["room", "office", "maze"])
def test_takeoff_and_land_in_each_world(tmp_path: Path, world: str) -> None:
    _cell(tmp_path, "takeoff-land", vehicle="pybullet", world=world)
