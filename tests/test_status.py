"""``jetbridge status`` over a staging root written by ``jetbridge deploy install``: a daemon with a
fresh health file and a metrics server shows its state and figures (JSON and table), nothing running
shows as such, and the exit status says which."""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from onboard.commands import deploy, status
from onboard.runtime.loop import LoopTick
from onboard.runtime.metrics import DaemonMetrics, LoopMetrics, MetricsSample


@pytest.fixture
def jetbridge_exe(tmp_path: Path) -> str:
    stub = tmp_path / "bin" / "jetbridge"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    return str(stub)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _install(root: Path, robot: str, exe: str, port: int, runtime_choice: str | None = None) -> None:
    """Install ``robot`` and point its ``[metrics]`` at ``port`` (the edit a user makes on the robot)."""
    deploy.install(robot, root, jetbridge=exe)
    config = root / "etc/jetbridge" / f"{robot}.toml"
    text = deploy.set_toml_value(config.read_text(), "metrics", "port", port, "test port")
    if runtime_choice is not None:
        text = deploy.set_toml_value(text, "metrics", "runtime_choice", runtime_choice, "test")
    config.write_text(text)


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="jetbridge")
    status.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["status", *argv])
    code = args.func(args)
    out, err = capsys.readouterr()
    return code, out, err


def _write_health(root: Path, robot: str, age_s: float, **fields: Any) -> None:
    path = root / "run/jetbridge" / robot / "health.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"time": round(time.time() - age_s, 3), "uptime_s": 12.0, "pid": 4242, "seq": 9,
                                **fields}))


def _mwor_metrics() -> DaemonMetrics:
    """A metrics server with known figures: 100 periods, 98 on time and 2 of them 1.5 ms long."""
    def sample(s: MetricsSample) -> None:
        s.link("opencr", True, 0)
        s.commands_sent(1234, "body_velocity")

    metrics = DaemonMetrics("mwor", sample=sample)
    metrics.set_state("active")
    metrics.error("opencr_transaction")
    metrics.error("implausible_state")
    loop = metrics.loop = LoopMetrics(0.01)
    for i in range(101):
        loop.observe(LoopTick(index=i, deadline=0.0, start=0.0, dt=0.0115 if i in (40, 80) else 0.01))
    return metrics


def test_histogram_quantile_known_answers() -> None:
    inf = float("inf")
    # 98 in the first bucket, 2 in (1 ms, 2 ms]: the 99th of 100 lies halfway through that bucket
    assert status.histogram_quantile(0.99, [(25e-6, 98), (1e-3, 98), (2e-3, 100), (inf, 100)]) == \
        pytest.approx((1.5e-3, False))
    assert status.histogram_quantile(0.5, [(1.0, 0), (2.0, 10), (inf, 10)]) == pytest.approx((1.5, False))
    assert status.histogram_quantile(0.99, [(1.0, 5), (2.0, 5), (inf, 10)]) == (2.0, True)  # beyond the last bound
    assert status.histogram_quantile(0.99, [(1.0, 0), (inf, 0)]) == (None, False)


def test_the_unit_names_the_robot_and_its_configuration(tmp_path: Path, jetbridge_exe: str) -> None:
    deploy.install("sphere", tmp_path, jetbridge=jetbridge_exe)
    text = (tmp_path / "etc/systemd/system/jetbridge-sphere.service").read_text()
    assert status.parse_unit(text) == ("sphere", "/etc/jetbridge/sphere.toml")
    assert status.parse_unit("[Service]\nType=notify\n") == (None, None)


def test_a_running_daemon_shows_its_state_and_figures(tmp_path: Path, jetbridge_exe: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    port = _free_port()
    _install(tmp_path, "mwor", jetbridge_exe, port, runtime_choice="/var/lib/jetbridge/runtime/mwor.json")
    choice = tmp_path / "var/lib/jetbridge/runtime/mwor.json"
    choice.parent.mkdir(parents=True)
    choice.write_text(json.dumps({"summary": "segnet_camvid int8 cpu x2", "p50_ms": 106.0}))
    _write_health(tmp_path, "mwor", 0.5, state="active", phase="tracking line 3.0/30 s", link="up")
    metrics = _mwor_metrics()
    metrics.start(port)
    try:
        code, out, err = _run(capsys, "--root", str(tmp_path), "--json")
        table_code, table, _ = _run(capsys, "--root", str(tmp_path))
    finally:
        metrics.stop()
    assert code == table_code == status.EXIT_OK, err
    doc = json.loads(out)
    assert doc["exit_status"] == 0 and [d["robot"] for d in doc["daemons"]] == ["mwor"]
    d = doc["daemons"][0]
    assert d["running"] is True and d["ok"] is True and d["systemd"] is None  # a staging root: no systemd
    assert d["config"] == str(tmp_path / "etc/jetbridge/mwor.toml")
    h = d["health"]
    assert h["status"] == "ok" and h["state"] == "active" and h["phase"] == "tracking line 3.0/30 s"
    assert 0.4 < h["age_s"] < 5.0 and h["path"] == str(tmp_path / "run/jetbridge/mwor/health.json")
    m = d["metrics"]
    assert m["status"] == "ok" and m["port"] == port and m["lifecycle_state"] == "active"
    assert m["period_error_p99_ms"] == pytest.approx(1.5) and m["period_error_p99_beyond_last_bucket"] is False
    assert m["loop_periods"] == 100 and m["links"] == {"opencr": "up"}
    assert m["commands_sent"] == 1234 and m["errors"] == 2
    assert d["runtime"]["choice"]["summary"] == "segnet_camvid int8 cpu x2"
    header, row = table.splitlines()
    assert header.split()[:3] == ["DAEMON", "RUNNING", "SYSTEMD"] and "RUNTIME" in header
    for cell in ("mwor", "running", "unknown", "active", "tracking line 3.0/30 s", f"ok :{port}", "1.5 ms", "up",
                 "1234", "segnet_camvid int8 cpu x2"):
        assert cell in row, (cell, row)


def test_nothing_running_shows_as_such(tmp_path: Path, jetbridge_exe: str, capsys: pytest.CaptureFixture[str]) -> None:
    robots = sorted(deploy.ROBOTS)
    for robot in robots:
        _install(tmp_path, robot, jetbridge_exe, _free_port())  # nothing listens there
    _write_health(tmp_path, "sphere", 120.0, state="finalized", phase="done, holding")
    code, out, _ = _run(capsys, "--root", str(tmp_path), "--json")
    assert code == status.EXIT_NOT_OK
    daemons = {d["robot"]: d for d in json.loads(out)["daemons"]}
    assert sorted(daemons) == robots
    for robot, d in daemons.items():
        assert d["running"] is False and d["ok"] is False and d["systemd"] is None
        assert d["metrics"]["status"] == "refused" and d["runtime"] is None
        assert d["health"]["status"] == ("stale" if robot == "sphere" else "missing")
    assert daemons["sphere"]["health"]["state"] == "finalized" and daemons["sphere"]["health"]["age_s"] > 100
    code, table, _ = _run(capsys, "--root", str(tmp_path))
    assert code == status.EXIT_NOT_OK
    rows = {line.split()[0]: line for line in table.splitlines()[1:]}
    assert sorted(rows) == robots
    for line in rows.values():
        assert "not running" in line and "unknown" in line and "refused" in line and line.rstrip().endswith("—")
    assert "stale (finalized)" in rows["sphere"] and "missing" in rows["mwor"]


def test_no_daemon_installed_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "--root", str(tmp_path))
    assert code == status.EXIT_USAGE and "no unit folder" in err
    (tmp_path / "units").mkdir()
    code, _, err = _run(capsys, "--root", str(tmp_path), "--unit-dir", str(tmp_path / "units"))
    assert code == status.EXIT_USAGE and "no jetbridge daemon installed" in err


def test_systemd_state_from_systemctl_show(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    systemctl = bin_dir / "systemctl"
    systemctl.write_text("#!/bin/sh\necho LoadState=loaded\necho ActiveState=active\necho SubState=running\n"
                         "echo NRestarts=2\n")
    systemctl.chmod(0o755)
    monkeypatch.setenv("PATH", str(bin_dir))
    assert status.systemd_state("jetbridge-mwor.service", Path("/")) == {
        "load_state": "loaded", "active_state": "active", "sub_state": "running", "restarts": 2}
    assert status.systemd_state("jetbridge-mwor.service", tmp_path) is None  # a staging root: not asked
    systemctl.write_text("#!/bin/sh\necho 'System has not been booted with systemd as init system' >&2\nexit 1\n")
    assert status.systemd_state("jetbridge-mwor.service", Path("/")) is None
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))
    assert status.systemd_state("jetbridge-mwor.service", Path("/")) is None
