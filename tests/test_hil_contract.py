"""The HIL cell contract, over every registered robot harness (no processes started).

Adding a robot is one harness module plus matrix entries; this test is what the module must pass.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from faults.catalogue import robot_faults
from hil.engine import HARNESSES, CellRun, CellSpecError, RobotHarness, load_harness
from hil.matrix import load_matrix
from hil.process import ProcessFailedError
from hil.report import CellResult

ROBOTS = sorted(HARNESSES)
NEGATIVE_CONTROLS = ("idle", "zero-commands", "wrong-path")
_HOOKS = ("simulator_argv", "daemon_config", "run_scenario", "judge")


@pytest.fixture(params=ROBOTS)
def harness(request: pytest.FixtureRequest) -> RobotHarness:
    return load_harness(request.param)


def test_the_harness_fills_the_hooks_and_describes_its_scenarios(harness: RobotHarness) -> None:
    for hook in _HOOKS:
        assert getattr(type(harness), hook) is not getattr(RobotHarness, hook), f"{harness.robot}: {hook} missing"
    assert harness.scenarios and all(isinstance(d, str) and d for d in harness.scenarios.values())
    assert dataclasses.is_dataclass(harness.Params)
    assert harness.Params.__dataclass_params__.frozen  # type: ignore[attr-defined]


def test_every_catalogue_fault_and_every_pair_is_accepted_or_refused_with_a_reason(harness: RobotHarness) -> None:
    assert harness.fault_names() == ("none", *robot_faults(harness.robot))
    for scenario in harness.scenarios:
        for fault in harness.fault_names():
            why = harness.not_applicable(scenario, fault)
            if why is None:
                spec = harness.cell_spec(scenario, fault)
                assert spec.robot == harness.robot and spec.scenario == scenario and spec.fault == fault
                assert spec.plan.name == fault
            else:
                assert isinstance(why, str) and why
                with pytest.raises(CellSpecError, match="cannot apply"):
                    harness.cell_spec(scenario, fault)


def test_every_robot_offers_the_three_negative_controls(harness: RobotHarness) -> None:
    assert set(NEGATIVE_CONTROLS) <= set(harness.control_names())
    scenario = next(iter(harness.scenarios))
    for control in NEGATIVE_CONTROLS:
        assert harness.cell_spec(scenario, control=control).control == control
    with pytest.raises(CellSpecError, match="unknown control"):
        harness.cell_spec(scenario, control="sabotage")


def test_an_unknown_robot_control_is_refused_with_the_known_names(harness: RobotHarness,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from hil.controls import main as controls_main

    assert controls_main([f"{harness.robot}.sabotage"]) == 2
    assert "zero-commands" in capsys.readouterr().err


def test_parameters_are_checked_the_same_way_for_every_robot(harness: RobotHarness) -> None:
    scenario = next(iter(harness.scenarios))
    numeric = [f.name for f in dataclasses.fields(harness.Params)
               if isinstance(f.default, float) and not isinstance(f.default, bool)]
    assert numeric, "a harness's parameters include its numeric limits"
    key = numeric[0]
    for bad in (math.inf, -math.inf, math.nan, "1.0", True):
        with pytest.raises(CellSpecError, match=key):
            harness.cell_spec(scenario, params={key: bad})
    with pytest.raises(CellSpecError, match=r"unknown parameter.*warp"):
        harness.cell_spec(scenario, params={"warp": 1.0})
    with pytest.raises(CellSpecError, match="seed"):
        harness.cell_spec(scenario, seed=-1)
    with pytest.raises(CellSpecError, match="unknown scenario"):
        harness.cell_spec("moonwalk")


def test_a_cell_with_an_empty_simulator_record_does_not_pass(harness: RobotHarness, tmp_path: Path) -> None:
    """The judge of a run whose simulator recorded nothing must fail the cell (or raise)."""
    scenario = next(iter(harness.scenarios))
    spec = harness.cell_spec(scenario)
    run = CellRun(tmp_path, spec, harness, progress=lambda _m: None)
    run.exit_codes = {"daemon": 0, "simulator": 0}
    try:
        figures = harness.judge(run)
    except (ProcessFailedError, ValueError, KeyError, IndexError, OSError):
        return
    result = CellResult(spec.name, spec.robot, spec.scenario, figures=figures)
    assert not result.passed, [f for f in figures if f.judged]


@pytest.mark.parametrize("matrix", ["quick", "full"])
def test_shipped_matrices_give_every_robot_its_negative_and_load_cells(matrix: str) -> None:
    cells = load_matrix(matrix).cells
    for robot in ROBOTS:
        mine = [c for c in cells if c.robot == robot]
        assert any(c.fault == "cpu-load" and c.expect == "pass" for c in mine), f"{matrix}: {robot} cpu-load cell"
        assert any(c.fault == "stuck" and c.expect == "fail" for c in mine), f"{matrix}: {robot} stuck cell"


def test_the_full_matrix_pairs_every_fault_with_every_scenario() -> None:
    cells = load_matrix("full").cells
    for robot in ROBOTS:
        harness = load_harness(robot)
        present = {(c.scenario, c.fault) for c in cells if c.robot == robot}
        wanted = {(s, f) for s in harness.scenarios for f in harness.fault_names()
                  if harness.not_applicable(s, f) is None}
        assert wanted - present == set(), f"{robot}: pairs missing from the full matrix"
