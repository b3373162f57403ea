"""The `jetbridge` command's help on every level, and the house rules of the layout."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hil.engine import jetbridge_command
from onboard.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("argv", [[], ["daemon"], ["daemon", "mwor"], ["sim"], ["sim", "mwor"], ["hil"],
                                  ["hil", "run"]])
def test_help_on_every_level(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: jetbridge") and len(out) > 200


def test_a_plugin_that_fails_to_register_leaves_the_other_commands(monkeypatch: pytest.MonkeyPatch) -> None:
    import onboard.cli as cli

    class BrokenEntryPoint:
        name = "broken"

        def load(self) -> Callable[[object], None]:
            def register(_subparsers: object) -> None:
                raise RuntimeError("no such device")

            return register

    real = cli.entry_points
    monkeypatch.setattr(cli, "entry_points", lambda group: [*real(group=group), BrokenEntryPoint()])
    parser = cli.build_parser()
    assert "broken: failed to register (RuntimeError: no such device)" in (parser.epilog or "")
    assert parser.parse_args(["daemon", "mwor", "--config", "x.toml"]).command == "daemon"


def test_without_the_sim_extra_sim_and_hil_are_named_unavailable_not_offered() -> None:
    """A robot's base install lacks pybullet: `jetbridge --help` must not offer commands that cannot run."""
    probe = ("import importlib.util, sys\n"
             "real = importlib.util.find_spec\n"
             "importlib.util.find_spec = lambda name, *a: None if name == 'pybullet' else real(name, *a)\n"
             "from onboard.cli import build_parser\n"
             "parser = build_parser()\n"
             "commands = parser._subparsers._group_actions[0].choices\n"
             "print(sorted(commands)); print(parser.epilog)\n")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    commands, epilog = run.stdout.splitlines()[:2]
    assert "'hil'" not in commands and "'sim'" not in commands and "'daemon'" in commands
    assert "hil: the HIL harness needs the 'sim' extra" in epilog and "sim: the simulators need" in epilog


def test_missing_subcommand_is_an_error_with_usage(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["daemon"])
    assert exc.value.code == 2 and "NAME" in capsys.readouterr().err


def test_installed_console_script_runs() -> None:
    run = subprocess.run([*jetbridge_command(), "--help"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "hil" in run.stdout and "sim" in run.stdout


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", ["onboard", "drivers"])
def test_onboard_and_drivers_never_import_sim_hil_or_torch(package: str) -> None:
    forbidden = {"sim_backends", "hil", "torch", "pybullet"}
    offenders = {str(p.relative_to(ROOT)): sorted(_imports(p) & forbidden)
                 for p in (ROOT / package).rglob("*.py") if _imports(p) & forbidden}
    assert offenders == {}


#: DESIGN.md "Layering": package → the project packages it may import.
_LAYERS = {
    "core": set(),
    "faults": set(),
    "drivers": {"core"},
    "onboard": {"core", "drivers"},
    "sim_backends": {"core", "faults", "drivers", "onboard"},
    "hil": {"core", "faults", "drivers", "onboard", "sim_backends"},
}


@pytest.mark.parametrize("package", sorted(_LAYERS))
def test_layering_nothing_below_imports_anything_above(package: str) -> None:
    project = set(_LAYERS) | {"models_onnx"}
    allowed = _LAYERS[package] | {package}
    offenders = {str(p.relative_to(ROOT)): sorted((_imports(p) & project) - allowed)
                 for p in (ROOT / package).rglob("*.py") if (_imports(p) & project) - allowed}
    assert offenders == {}
