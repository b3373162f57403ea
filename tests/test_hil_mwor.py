"""The MWOR simulator and daemon as separate processes, exactly as deployed."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from xml.etree import ElementTree as ET

import psutil
import pytest

from hil.engine import jetbridge_command
from hil.process import ManagedProcess, read_json, wait_for_endpoints, wait_for_health_state
from onboard.daemons.mwor import MworConfig, OpenCRLinkConfig, OutputConfig, TrajectoryConfig
from onboard.runtime.config import dump_config
from onboard.runtime.telemetry import read_telemetry

pytestmark = pytest.mark.hil


def _start_sim(tmp_path: Path, record: bool = False) -> tuple[ManagedProcess, dict]:
    argv = [*jetbridge_command(), "sim", "mwor", "--endpoints", str(tmp_path / "endpoints.json")]
    if record:
        argv += ["--record", str(tmp_path / "sim.mcap")]
    sim = ManagedProcess("simulator", argv, tmp_path / "sim.log")
    return sim, wait_for_endpoints(tmp_path / "endpoints.json", sim, 60.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_sim_contract_endpoints_and_clean_exit(tmp_path: Path, sig: signal.Signals) -> None:
    sim, endpoints = _start_sim(tmp_path)
    path = endpoints["opencr"]
    assert stat.S_ISCHR(os.stat(path).st_mode)
    os.kill(sim.pid, sig)
    assert sim.wait(10.0) == 0, sim.log_tail()
    # Nothing of the simulator's process group is left (pty numbers are reused, so the pty path
    # itself may already belong to someone else).
    left = [p for p in psutil.process_iter(["pid"]) if _pgid(p.info["pid"]) == sim.pid]
    assert left == []


def _pgid(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except (ProcessLookupError, PermissionError):
        return None


def _start_daemon(tmp_path: Path, port: str, trajectory: TrajectoryConfig) -> ManagedProcess:
    config = replace(MworConfig(), opencr=replace(OpenCRLinkConfig(), port=port), trajectory=trajectory,
                     output=OutputConfig(telemetry=tmp_path / "daemon.mcap", health=tmp_path / "health.json"))
    config_path = tmp_path / "mwor.toml"
    config_path.write_text(dump_config(config))
    return ManagedProcess("daemon", [*jetbridge_command(), "daemon", "mwor", "--config", str(config_path)],
                          tmp_path / "daemon.log")


@contextlib.contextmanager
def _driving(tmp_path: Path) -> Iterator[tuple[ManagedProcess, ManagedProcess]]:
    """Simulator (recording) and a daemon driving a line at 0.2 m/s, both processes; the
    simulator is stopped (and must exit 0) afterwards, so its record is complete."""
    sim, endpoints = _start_sim(tmp_path, record=True)
    daemon = _start_daemon(tmp_path, endpoints["opencr"],
                           TrajectoryConfig(kind="line", duration=20.0, start_delay_s=0.0, speed=0.2))
    try:
        wait_for_health_state(tmp_path / "health.json", "active", (sim, daemon), 30.0)
        yield sim, daemon
    finally:
        daemon.terminate()
        assert sim.terminate(10.0) == 0


def test_killed_daemon_wheels_stop_within_heartbeat_timeout(tmp_path: Path) -> None:
    with _driving(tmp_path) as (_sim, daemon):
        time.sleep(1.5)
        os.kill(daemon.pid, signal.SIGKILL)  # no chance to stop the wheels itself
        daemon.wait(5.0)
        time.sleep(1.0)
    records = list(read_telemetry(tmp_path / "sim.mcap"))
    beats = [r.t for r in records if r.topic == "/sim/opencr/command" and "heartbeat" in r.payload["values"]]
    goals = [r for r in records if r.topic == "/sim/opencr/goal"]
    last_beat = beats[-1]
    moving_before = [g for g in goals if g.t < last_beat and any(abs(w) > 0.1 for w in g.payload["wheel_goals"])]
    assert moving_before, "the robot never moved"
    stop = next(g for g in goals if g.t > last_beat and g.payload["reason"] == "heartbeat_stale")
    delay = stop.t - last_beat
    print(f"wheels stopped {delay * 1e3:.1f} ms after the last heartbeat")
    # 500 ms rule + one 20 ms firmware tick, + 30 ms for the simulator thread's scheduling on a
    # loaded 2-core machine (typically the stop comes 500–520 ms after the last beat).
    assert delay <= 0.5 + 0.02 + 0.03
    assert all(all(w == 0.0 for w in g.payload["wheel_goals"]) for g in goals if g.t >= stop.t)


def test_sigterm_stops_the_wheels_and_exits_zero(tmp_path: Path) -> None:
    with _driving(tmp_path) as (_sim, daemon):
        time.sleep(1.0)
        assert daemon.terminate(10.0) == 0, daemon.log_tail()
    commands = [r.payload["values"] for r in read_telemetry(tmp_path / "sim.mcap")
                if r.topic == "/sim/opencr/command" and "cmd_velocity_linear_x" in r.payload["values"]]
    assert any(c["cmd_velocity_linear_x"] > 0 for c in commands)
    assert commands[-1]["cmd_velocity_linear_x"] == 0 and commands[-1]["cmd_velocity_linear_y"] == 0
    assert read_json(tmp_path / "health.json")["state"] == "finalized"


def test_short_hil_run_passes_and_writes_its_reports(tmp_path: Path) -> None:
    # A relative --out, as the README's command gives it.
    out = tmp_path / "hil"
    run = subprocess.run([*jetbridge_command(), "hil", "run", "--duration", "8", "--out", "hil"],
                         capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["passed"] is True
    figures = results["cells"][0]["figures"]
    assert figures["rms_position_error"]["value"] <= 0.02
    assert figures["tracked_time"]["value"] >= 7.0
    suite = ET.parse(out / "junit.xml").getroot()
    assert suite.get("tests") == "1" and suite.get("failures") == "0" and suite.get("errors") == "0"
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    assert (out / "mwor-figure-eight" / "path.png").stat().st_size > 10_000
    assert not [p for p in psutil.Process().children(recursive=True) if p.is_running()
                and p.status() != psutil.STATUS_ZOMBIE]


@pytest.mark.slow
def test_full_figure_eight_at_100_hz_meets_the_bar(tmp_path: Path) -> None:
    """The 30 s run of docs/benchmarks.md: RMS ≤ 2 cm at 0.3 m/s mean speed, 100 Hz control
    (its timing figures are reported in results.json, not judged here)."""
    run = subprocess.run([*jetbridge_command(), "hil", "run", "--duration", "30", "--rate", "100",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    figures = json.loads((tmp_path / "results.json").read_text())["cells"][0]["figures"]
    assert figures["rms_position_error"]["value"] <= 0.02
    assert figures["tracked_time"]["value"] >= 29.0
