"""The one fault catalogue: its plans, its parameter checks, and the table docs/hil.md carries."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from faults.catalogue import CATALOGUE, fault_plan, markdown_table, robot_faults
from faults.plans import DEVICE_FAULTS, FAULT_KINDS, HOST_FAULTS, LINK_FAULTS

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = sorted({f.robot for f in CATALOGUE})


def test_docs_fault_table_is_the_generated_one() -> None:
    text = (ROOT / "docs" / "hil.md").read_text()
    begin = text.index("<!-- fault table:")
    begin = text.index("\n", begin) + 1
    end = text.index("<!-- end of the fault table -->")
    assert text[begin:end] == markdown_table(), "regenerate it: jetbridge hil faults --markdown"


def test_every_catalogue_fault_is_well_formed() -> None:
    names = [(f.robot, f.name) for f in CATALOGUE]
    assert len(names) == len(set(names)), "a robot's fault names must be unique"
    for f in CATALOGUE:
        assert f.description and f.kinds, f.name
        assert {k for k, _ in f.kinds} <= FAULT_KINDS, f.name
        plan = f.plan(seed=3)
        assert plan.name == f.name and plan.seed == 3 and len(plan.windows) == len(f.kinds)


@pytest.mark.parametrize("robot", ROBOTS)
def test_every_robot_has_a_stuck_and_a_cpu_load_fault(robot: str) -> None:
    faults = robot_faults(robot)
    assert faults["stuck"].played_by == "simulator"
    assert {k for k, _ in faults["stuck"].kinds} == {"body_stuck"} <= DEVICE_FAULTS
    assert faults["cpu-load"].played_by == "harness (host)"
    assert {k for k, _ in faults["cpu-load"].kinds} <= HOST_FAULTS


def test_overrides_apply_to_every_window_and_bad_values_are_refused() -> None:
    plan = fault_plan("mwor", "serial-byte-loss", 1, {"rate": 5e-4, "start_s": 1.0, "duration_s": 3.0})
    assert [(w.kind, w.start_s, w.duration_s, w.params["rate"]) for w in plan.windows] == [
        ("drop_bytes", 1.0, 3.0, 5e-4), ("insert_bytes", 1.0, 3.0, 5e-4)]
    assert math.isinf(fault_plan("quad", "udp-delay").windows[0].duration_s)
    assert fault_plan("quad", "udp-partition", 0, {"duration_s": None}).windows[0].duration_s == math.inf
    for bad, message in (({"rate": math.inf}, "finite"), ({"rate": math.nan}, "finite"), ({"rate": True}, "finite"),
                         ({"warp": 1.0}, "unknown parameter")):
        with pytest.raises(ValueError, match=message):
            fault_plan("mwor", "serial-bit-errors", 0, bad)
    with pytest.raises(ValueError, match="unknown fault 'nope'"):
        fault_plan("sphere", "nope")
    with pytest.raises(ValueError, match="fault_params given for fault 'none'"):
        fault_plan("sphere", "none", 0, {"start_s": 1.0})
    assert fault_plan("sphere", "none").windows == ()


def test_link_faults_are_played_by_relays() -> None:
    for f in CATALOGUE:
        kinds = {k for k, _ in f.kinds}
        if kinds <= LINK_FAULTS:
            assert f.played_by == "link relay"


def test_the_hil_faults_command_prints_the_catalogue() -> None:
    out = subprocess.run([sys.executable, "-m", "hil.cli", "faults", "--markdown"], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out == markdown_table()
    listed = subprocess.run([sys.executable, "-m", "hil.cli", "faults", "--robot", "quad"], capture_output=True,
                            text=True, cwd=ROOT, check=True).stdout.splitlines()
    assert len(listed) == len(robot_faults("quad")) and all(line.startswith("quad") for line in listed)
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "faults", "--robot", "tank"], capture_output=True,
                         text=True, cwd=ROOT)
    assert bad.returncode == 2 and "unknown robot 'tank'" in bad.stderr
