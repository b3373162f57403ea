"""Quadrotor negative controls: a daemon that does nothing, one that streams zero-velocity setpoints
while reporting a plausible flight, and the real daemon flying another script must each fail the
cells they are put in, on the judged figures that name the reason (point-mass vehicle, short cells)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.engine import load_harness, run_cell

pytestmark = pytest.mark.hil
HARNESS = load_harness("quad")

#: control → figures that must be judged and fail in a flying cell (takeoff-land)
FLYING_REASONS = {
    "idle": ("height_reached", "plan_origin_offset", "commands_reached"),
    "zero-commands": ("height_reached", "plan_origin_offset", "commands_reached"),
    "wrong-path": ("landing_position_error",),
}
#: control → figures that must fail in a fault cell (takeoff-land with the link partitioned in flight)
FAULT_REASONS = {
    "idle": ("height_reached", "plan_origin_offset", "daemon_exit_code"),
    "zero-commands": ("height_reached", "plan_origin_offset", "daemon_exit_code"),
}


def _run(tmp_path: Path, scenario: str, fault: str, control: str, fault_params: dict | None = None, **params):
    # a control never ends the mission itself: the harness stops it 8 s after the mission's planned length
    spec = HARNESS.cell_spec(scenario, fault, 0, {"vehicle": "point-mass", "mission_margin_s": 8.0, **params},
                             fault_params, control=control)
    cell = run_cell(tmp_path / spec.name, spec, progress=lambda _m: None)
    assert cell.error is None, cell.error + "\n" + "\n".join(cell.logs.values())
    return cell


def _assert_fails_on(cell, reasons: tuple[str, ...]) -> None:
    assert not cell.passed
    by_name = {f.name: f for f in cell.figures}
    for name in reasons:
        assert name in by_name and by_name[name].judged and not by_name[name].passed, (name, cell.failures())
    assert not [f for f in cell.figures if f.source == "daemon" and f.judged]


@pytest.mark.parametrize("control", [c if c != "idle" else pytest.param(c, marks=pytest.mark.slow)
                                     for c in sorted(FLYING_REASONS)])
def test_control_fails_a_flying_cell(tmp_path: Path, control: str) -> None:
    _assert_fails_on(_run(tmp_path, "takeoff-land", "none", control), FLYING_REASONS[control])


# the fault cell with the most deceptive control in the default run; the others with the slow tests
@pytest.mark.parametrize("control", [c if c == "zero-commands" else pytest.param(c, marks=pytest.mark.slow)
                                     for c in sorted(FAULT_REASONS)])
def test_control_fails_a_fault_cell(tmp_path: Path, control: str) -> None:
    cell = _run(tmp_path, "takeoff-land", "udp-partition", control, {"start_s": 6.0})
    _assert_fails_on(cell, FAULT_REASONS[control])


@pytest.mark.slow
def test_wrong_path_fails_a_square_with_a_lost_link(tmp_path: Path) -> None:
    cell = _run(tmp_path, "square", "udp-partition", "wrong-path", {"start_s": 14.0})
    _assert_fails_on(cell, ("commands_reached",))


@pytest.mark.slow
@pytest.mark.parametrize("control", ["idle", "zero-commands", "wrong-path"])
@pytest.mark.parametrize(("scenario", "fault", "fault_params"), [
    ("square", "none", None), ("failsafe", "none", None), ("unsigned", "none", None),
    ("square", "udp-loss", None), ("square", "udp-delay", None), ("square", "udp-duplicate-reorder", None),
    ("square", "range-stuck", None), ("square", "position-noisy", None), ("square", "cpu-load", None),
    ("square", "udp-partition", {"start_s": 14.0}), ("square", "autopilot-silent", {"start_s": 14.0}),
])
def test_every_control_fails_every_cell(tmp_path: Path, control: str, scenario: str, fault: str,
                                        fault_params: dict | None) -> None:
    cell = _run(tmp_path, scenario, fault, control, fault_params)
    assert not cell.passed, cell.failures()
    assert cell.failures()
