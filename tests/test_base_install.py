"""The robot's base install: `pip install jetbridge` without extras runs every onboard command.

Fast: every module of core/, drivers/ and onboard/ imports in a fresh interpreter in which every
package the base install lacks (the extras' packages and what they pull in: torch, pybullet,
matplotlib, Dask, ...) and the PC-side packages (sim_backends, hil, faults) raise ImportError.

Slow (`-m slow`, about 1.5–3 minutes, most of it pip installing the base dependencies): the wheel
is built from a copy of the source tree and installed into a fresh virtual environment; there
each onboard command answers --help, `jetbridge models verify` passes on the packaged models,
the extras' packages are absent, and the MWOR daemon of that install drives the simulated base
(`jetbridge sim mwor` from the full environment), judged from the simulator's record. Prints the
wheel's size (bytes) and the install time (s).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from importlib.metadata import PackageNotFoundError, distribution, packages_distributions
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: What the robot's base install must never hold.
PC_ONLY = ("torch", "pybullet", "matplotlib", "dask")
#: The project's packages the robot's layers (core, drivers, onboard) must not need.
PC_PACKAGES = ("sim_backends", "hil", "faults")
#: Onboard commands every base install has (`status` and the rest: whatever else onboard registers).
ONBOARD_COMMANDS = ("daemon", "models", "segment", "bench", "lanes", "deploy", "log")
#: Distributions a fresh Python 3.11 virtual environment has before anything is installed.
_VENV_SEED = {"pip", "setuptools", "wheel"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(requirement: str) -> str:
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    assert match, f"unparsable requirement {requirement!r}"
    return _norm(match.group(1))


def base_closure() -> set[str]:
    """The distributions a base install brings: pyproject's dependencies and, as installed here,
    everything they require (requirements behind an ``extra ==`` marker left out)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [_requirement_name(r) for r in project["dependencies"]]
    closure: set[str] = set()
    while todo:
        name = todo.pop()
        if name in closure:
            continue
        closure.add(name)
        try:
            requires = distribution(name).requires or []
        except PackageNotFoundError:
            continue
        todo.extend(_requirement_name(r) for r in requires if "extra ==" not in r.partition(";")[2])
    return closure


def blocked_imports() -> list[str]:
    """Top-level import names installed here that a base install does not have."""
    allowed = base_closure() | _VENV_SEED | {"jetbridge"}
    blocked = {top for top, dists in packages_distributions().items()
               if not any(_norm(d) in allowed for d in dists)}
    return sorted((blocked - {"core", "drivers", "onboard", "models_onnx"}) | set(PC_PACKAGES))


_IMPORT_ALL = r"""
import importlib, json, pkgutil, sys
BLOCKED = frozenset(json.loads(sys.argv[1]))

class BaseInstallOnly:
    "A meta-path finder that makes every package the robot's base install lacks unimportable."
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ImportError(f"{name} is not in the robot's base install")
        return None

sys.meta_path.insert(0, BaseInstallOnly())
sys.path.insert(0, sys.argv[2])
failed, imported = {}, []
for package in ("core", "drivers", "onboard"):
    root = importlib.import_module(package)
    for info in pkgutil.walk_packages(root.__path__, package + "."):
        if info.name.endswith(".__main__"):  # a program, not a module to import
            continue
        try:
            importlib.import_module(info.name)
            imported.append(info.name)
        except (Exception, SystemExit) as exc:
            failed[info.name] = f"{type(exc).__name__}: {exc}"
leaked = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
print(json.dumps({"imported": imported, "failed": failed, "leaked": leaked}))
"""


def test_robot_layers_import_without_the_pc_packages() -> None:
    blocked = blocked_imports()
    assert set(PC_ONLY) <= set(blocked), "a PC-only package became a base dependency"
    run = subprocess.run([sys.executable, "-c", _IMPORT_ALL, json.dumps(blocked), str(ROOT)], capture_output=True,
                         text=True, timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": ""})
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.splitlines()[-1])
    assert result["failed"] == {}
    assert result["leaked"] == []
    assert {"onboard.cli", "onboard.commands.log", "onboard.daemons.mwor", "drivers.opencr"} <= set(result["imported"])
    assert len(result["imported"]) >= 50  # the walk reached every subpackage


def _make_plan(target: str, venv: Path) -> list[str]:
    """The commands ``make TARGET`` would run (``make -n``) with its virtual environment at ``venv``."""
    run = subprocess.run(["make", "-n", "-C", str(ROOT), target, f"VENV={venv}"], capture_output=True, text=True,
                         timeout=30)
    assert run.returncode == 0, run.stderr
    return [line for line in run.stdout.splitlines() if not line.startswith("make")]


def _installs(plan: list[str]) -> list[str]:
    return [line.split("install --quiet -e ")[1] for line in plan if "pip install --quiet -e" in line]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_hil_installs_only_the_sim_extra_and_make_test_the_full_set(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    assert _installs(_make_plan("hil", venv)) == ["'.[sim]'"]  # a fresh machine
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").touch()
    future = time.time() + 3600  # stamps newer than pyproject.toml
    (venv / ".installed-hil-stamp").touch()
    os.utime(venv / ".installed-hil-stamp", (future, future))
    plan = _make_plan("test", venv)  # after `make hil`
    assert _installs(plan) == ["'.[sim,train,test,cluster]'"] and not any(" -m venv " in line for line in plan)
    (venv / ".installed-stamp").touch()
    os.utime(venv / ".installed-stamp", (future, future))
    assert _installs(_make_plan("hil", venv)) == []  # after `make test`: the full set has the sim extra
    assert _installs(_make_plan("test", venv)) == []


# -- the slow install test ------------------------------------------------------------------------

_IGNORED = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", "hil-results", "__pycache__",
                                  ".pytest_cache", ".ruff_cache", ".hypothesis", "runs", "checkpoints", "*.mcap",
                                  "slam-eval")


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "VIRTUAL_ENV", "JETBRIDGE_MODELS"}}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _run(argv: list[str], cwd: Path, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    run = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=_clean_env())
    assert run.returncode == 0, f"{' '.join(argv)} exited {run.returncode}\n{run.stdout}\n{run.stderr}"
    return run


def _drive_base_from(jetbridge: Path, work: Path) -> list[dict]:
    """The MWOR daemon of ``jetbridge`` (the base install) against the simulator of the full
    environment for about 3 s; returns the simulator's ground truth."""
    from dataclasses import replace

    from hil.engine import jetbridge_command
    from hil.process import ManagedProcess, wait_for_endpoints, wait_for_health_state
    from onboard.daemons.mwor import MworConfig, OpenCRLinkConfig, OutputConfig, TrajectoryConfig
    from onboard.runtime.config import dump_config
    from onboard.runtime.telemetry import read_telemetry

    sim = ManagedProcess("simulator", [*jetbridge_command(), "sim", "mwor", "--endpoints", str(work / "endpoints.json"),
                                       "--record", str(work / "sim.mcap")], work / "sim.log", cwd=work)
    daemon = None
    try:
        endpoints = wait_for_endpoints(work / "endpoints.json", sim, 60.0)
        config = replace(MworConfig(), opencr=replace(OpenCRLinkConfig(), port=endpoints["opencr"]),
                         trajectory=TrajectoryConfig(kind="line", duration=20.0, start_delay_s=0.0, speed=0.2),
                         output=OutputConfig(telemetry=work / "daemon.mcap", health=work / "health.json"))
        (work / "mwor.toml").write_text(dump_config(config))
        daemon = ManagedProcess("daemon", [str(jetbridge), "daemon", "mwor", "--config", str(work / "mwor.toml")],
                                work / "daemon.log", env={"PYTHONPATH": ""}, cwd=work)
        wait_for_health_state(work / "health.json", "active", (sim, daemon), 30.0)
        time.sleep(3.0)
        assert daemon.terminate(10.0) == 0, daemon.log_tail()
    finally:
        if daemon is not None:
            daemon.terminate()
        assert sim.terminate(10.0) == 0, sim.log_tail()
    return [r.payload for r in read_telemetry(work / "sim.mcap") if r.topic == "/sim/ground_truth"]


@pytest.mark.slow
@pytest.mark.hil
@pytest.mark.timeout(1500)
def test_base_wheel_installs_and_runs_the_robot(tmp_path: Path) -> None:
    source, wheels, venv, work = (tmp_path / n for n in ("source", "wheels", "base-venv", "work"))
    shutil.copytree(ROOT, source, ignore=_IGNORED)
    work.mkdir()

    started = time.monotonic()
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", str(source), "-w", str(wheels)], work, 600)
    build_s = time.monotonic() - started
    (wheel,) = wheels.glob("jetbridge-*.whl")
    wheel_bytes = wheel.stat().st_size
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    manifest = json.loads((ROOT / "models_onnx" / "manifest.json").read_text())
    shipped = {f"models_onnx/{entry['file']}" for entry in manifest["models"].values()}
    assert shipped and "models_onnx/manifest.json" in names and shipped <= names, sorted(shipped - names)

    _run([sys.executable, "-m", "venv", str(venv)], work)
    python, jetbridge = venv / "bin" / "python", venv / "bin" / "jetbridge"
    started = time.monotonic()
    _run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(wheel)], work, 1200)
    install_s = time.monotonic() - started
    print(f"\nbase wheel: {wheel_bytes} bytes ({wheel_bytes / 1e6:.1f} MB), built in {build_s:.1f} s; "
          f"base install: {install_s:.1f} s")

    probe = _run([str(python), "-c", "import importlib.util, json, sys, onboard; print(json.dumps({"
                  "'python': list(sys.version_info[:2]), 'onboard': onboard.__file__, 'found': [m for m in "
                  f"{list(PC_ONLY)!r} if importlib.util.find_spec(m) is not None], 'commands': "
                  "{e.name: e.value for e in __import__('importlib.metadata').metadata.entry_points("
                  "group='jetbridge.commands')}}))"], work)
    facts = json.loads(probe.stdout)
    assert facts["python"] == [3, 11]
    assert Path(facts["onboard"]).is_relative_to(venv), "the base venv imports the source tree, not its install"
    assert facts["found"] == [], f"the base install has {facts['found']}"
    onboard_commands = sorted(n for n, v in facts["commands"].items() if v.startswith("onboard."))
    assert set(ONBOARD_COMMANDS) <= set(onboard_commands)

    top_help = _run([str(jetbridge), "--help"], work).stdout
    listed = top_help.split("unavailable in this install:")
    assert len(listed) == 2, "the base install's --help does not name the PC-only commands it lacks"
    for pc_command in ("sim", "hil"):  # offered only where they can run: named as unavailable, not listed
        assert f"{pc_command}: " in " ".join(listed[1].split()) and f"    {pc_command} " not in listed[0], top_help
    from onboard.cli import DAEMONS

    for argv in [[name] for name in onboard_commands] + [["daemon", name] for name in DAEMONS] + \
            [["log", "export"], ["models", "verify"]]:
        out = _run([str(jetbridge), *argv, "--help"], work).stdout
        assert out.startswith(f"usage: jetbridge {' '.join(argv)}"), out[:200]

    verify = _run([str(jetbridge), "models", "verify"], work).stdout
    ok_lines = [line for line in verify.splitlines() if line.startswith("OK ")]
    assert ok_lines and not any(line.startswith("FAIL") for line in verify.splitlines()), verify
    assert f"{len(ok_lines)} of {len(ok_lines)} model(s) verified" in verify

    truth = _drive_base_from(jetbridge, work)
    assert len(truth) > 100, "the simulator recorded no ground truth"
    moved = math.hypot(truth[-1]["x"] - truth[0]["x"], truth[-1]["y"] - truth[0]["y"])
    print(f"the base install's MWOR daemon drove the simulated base {moved:.2f} m")
    assert moved > 0.25  # a line at 0.2 m/s for about 3 s, judged from the simulator's physics

    # Every control daemon of the base install through the HIL engine: the quick matrix's tracking
    # cell of each robot with the daemons taken from the base install (--daemon-command), judged
    # from the simulators' ground truth by this environment's harness.
    cells = ("mwor-figure-eight", "quad-takeoff-land", "sphere-line-centre-motion")
    hil = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--matrix", "quick", "--daemon-command",
                          str(jetbridge), "--out", str(work / "hil"), *(f"--only={c}" for c in cells)],
                         capture_output=True, text=True, timeout=900, cwd=work, env=_clean_env())
    assert hil.returncode == 0, f"{hil.stdout[-3000:]}\n{hil.stderr[-3000:]}"
    assert f"daemons from {jetbridge.resolve()}" in hil.stdout
    results = json.loads((work / "hil" / "results.json").read_text())
    verdicts = {c["name"]: c["passed"] for c in results["cells"]}
    assert verdicts == dict.fromkeys(cells, True), verdicts
    for cell in cells:
        log = (work / "hil" / cell / "daemon.log").read_text()
        assert log and "Traceback" not in log
    print(f"the base install's daemons passed {', '.join(cells)} under HIL")

    # The daemon's own log exports on the robot as CSV; a plot asks for the sim extra.
    _run([str(jetbridge), "log", "export", str(work / "daemon.mcap"), "--csv", str(work / "csv")], work)
    assert (work / "csv" / "mwor.cmd.csv").stat().st_size > 0
    plot = subprocess.run([str(jetbridge), "log", "export", str(work / "daemon.mcap"), "--plot", str(work / "png")],
                          capture_output=True, text=True, timeout=60, cwd=work, env=_clean_env())
    assert plot.returncode == 2 and "sim extra" in plot.stderr and "--csv" in plot.stderr, plot.stderr
