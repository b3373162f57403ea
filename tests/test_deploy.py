"""``jetbridge deploy``: the files install writes for every robot (units that ``systemd-analyze verify``
accepts, a configuration that loads with the daemon's type and agrees with its unit), dry runs, the
manifest (uninstall leaves nothing behind), and the errors."""

from __future__ import annotations

import argparse
import configparser
import io
import os
import shutil
import stat
import subprocess
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.commands import deploy
from onboard.runtime.config import load_config

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = sorted(deploy.ROBOTS)
SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or ("/usr/bin/systemd-analyze"
                                                      if os.path.exists("/usr/bin/systemd-analyze") else None)


@pytest.fixture(scope="module")
def jetbridge_exe(tmp_path_factory: pytest.TempPathFactory) -> str:
    """An ExecStart that exists: this install's jetbridge command, or a stand-in script."""
    try:
        return deploy.resolve_jetbridge()
    except deploy.DeployError:
        stub = tmp_path_factory.mktemp("bin") / "jetbridge"
        stub.write_text("#!/bin/sh\nexit 0\n")
        stub.chmod(0o755)
        return str(stub)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory, jetbridge_exe: str) -> Iterator[Path]:
    """Every robot installed into one staging root."""
    root = tmp_path_factory.mktemp("root")
    for robot in ROBOTS:
        assert deploy.install(robot, root, jetbridge=jetbridge_exe)
    yield root


def _unit(root: Path, robot: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment, method-assign]
    parser.read(root / f"etc/systemd/system/jetbridge-{robot}.service")
    return parser


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jetbridge")
    deploy.register(parser.add_subparsers(dest="command", required=True))
    return parser


def _cli(*argv: str) -> int:
    args = _parser().parse_args(["deploy", *argv])
    return int(args.func(args))


def test_the_examples_shipped_in_the_package_are_the_documented_ones() -> None:
    for robot in ROBOTS:
        assert deploy.example_text(robot) == (ROOT / "docs/examples" / f"{robot}.toml").read_text(), \
            f"onboard/deploy/examples/{robot}.toml differs from docs/examples/{robot}.toml: copy it over"


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (Debian's systemd package)")
def test_every_unit_passes_systemd_analyze_verify(installed: Path) -> None:
    units = sorted(str(p) for p in (installed / "etc/systemd/system").glob("jetbridge-*.service"))
    assert len(units) == len(ROBOTS)
    assert SYSTEMD_ANALYZE is not None
    proc = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", *units], capture_output=True, text=True,
                          timeout=60)
    # verify exits 0 on unknown keys too, with a warning: any output at all is a problem
    assert proc.returncode == 0 and not proc.stdout.strip() and not proc.stderr.strip(), proc.stdout + proc.stderr


@pytest.mark.parametrize("robot", ROBOTS)
def test_unit_and_configuration_agree(installed: Path, robot: str, jetbridge_exe: str) -> None:
    cfg = load_config(installed / f"etc/jetbridge/{robot}.toml", deploy.config_type(robot))
    unit = _unit(installed, robot)
    svc, head = unit["Service"], unit["Unit"]
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main" and svc["Restart"] == "on-failure"
    assert svc["ExecStart"].split() == [jetbridge_exe, "daemon", robot, "--config", f"/etc/jetbridge/{robot}.toml",
                                        "--log-format", "json"]
    assert float(svc["WatchdogSec"].rstrip("s")) > 0 and head["StartLimitBurst"] and head["StartLimitIntervalSec"]
    for key, value in {"ProtectSystem": "strict", "ProtectHome": "yes", "NoNewPrivileges": "yes",
                       "PrivateTmp": "yes", "User": "jetbridge"}.items():
        assert svc[key] == value, key
    # serial ports for the control daemons, the camera for perception: nothing more
    assert svc["SupplementaryGroups"].split() == (["dialout"] if deploy.ROBOTS[robot].control else ["video"])
    # the daemon writes only into the folders the unit leaves writable
    writable = [Path(p.lstrip("-")) for p in svc["ReadWritePaths"].split()]
    assert writable == [Path(f"/var/log/jetbridge/{robot}"), Path(f"/run/jetbridge/{robot}")]
    assert svc["LogsDirectory"] == f"jetbridge/{robot}" and svc["RuntimeDirectory"] == f"jetbridge/{robot}"
    outputs = [getattr(cfg.output, f) for f in ("telemetry", "health", "tlog", "jsonl", "overlay_video")
               if getattr(cfg.output, f, None) is not None]
    assert cfg.output.health == Path(f"/run/jetbridge/{robot}/health.json")
    assert outputs and all(any(p.is_relative_to(w) for w in writable) for p in outputs), outputs
    if deploy.ROBOTS[robot].control:  # SCHED_FIFO in the unit at the [realtime] priority, rights to match
        assert cfg.realtime.policy == "fifo"
        assert svc["CPUSchedulingPolicy"] == "fifo"
        assert int(svc["CPUSchedulingPriority"]) == cfg.realtime.priority == int(svc["LimitRTPRIO"])
        assert svc["LimitMEMLOCK"] == "infinity"
        assert "CPUWeight" not in svc
    else:
        assert "CPUSchedulingPolicy" not in svc and "LimitRTPRIO" not in svc
        assert int(svc["Nice"]) >= 0 and int(svc["CPUWeight"]) <= 100 and svc["RestrictRealtime"] == "yes"


def test_endpoints_rules_and_can_network(installed: Path) -> None:
    mwor = load_config(installed / "etc/jetbridge/mwor.toml", deploy.config_type("mwor"))
    assert mwor.opencr.port == "/dev/opencr"
    quad = load_config(installed / "etc/jetbridge/quad.toml", deploy.config_type("quad"))
    assert quad.link.connection == "/dev/flightcontroller,921600"
    sphere = load_config(installed / "etc/jetbridge/sphere.toml", deploy.config_type("sphere"))
    assert (sphere.can.interface, sphere.can.channel) == ("socketcan", "can0")
    assert "AF_CAN" in _unit(installed, "sphere")["Service"]["RestrictAddressFamilies"].split()

    rules = (installed / "etc/udev/rules.d/70-jetbridge-mwor.rules").read_text()
    lines = [ln for ln in rules.splitlines() if ln and not ln.startswith("#")]
    assert any('ATTRS{idVendor}=="0483"' in ln and 'ATTRS{idProduct}=="5740"' in ln and 'SYMLINK+="opencr"' in ln
               for ln in lines)
    assert any('ATTRS{idVendor}=="10c4"' in ln and 'ATTRS{idProduct}=="ea60"' in ln and 'SYMLINK+="rplidar"' in ln
               for ln in lines)
    assert 'SYMLINK+="flightcontroller"' in (installed / "etc/udev/rules.d/70-jetbridge-quad.rules").read_text()

    net = configparser.ConfigParser(strict=False, interpolation=None)
    net.optionxform = str  # type: ignore[assignment, method-assign]
    net.read(installed / "etc/systemd/network/80-jetbridge-can0.network")
    assert net["Match"]["Name"] == "can0" and net["CAN"]["BitRate"] == "1M"
    users = (installed / "etc/sysusers.d/jetbridge-jetbridge.conf").read_text()
    assert "u jetbridge " in users and "m jetbridge dialout" in users


def test_dry_run_prints_every_file_and_writes_nothing(tmp_path: Path, jetbridge_exe: str) -> None:
    out = io.StringIO()
    deploy.install("sphere", tmp_path, jetbridge=jetbridge_exe, dry_run=True, out=out)
    text = out.getvalue()
    for rel in deploy.plan("sphere", jetbridge=jetbridge_exe).files:
        assert f"# ===== {tmp_path / rel}" in text
    assert "[CAN]" in text and "Type=notify" in text
    assert list(tmp_path.iterdir()) == []


def test_uninstall_removes_exactly_what_install_wrote(tmp_path: Path, jetbridge_exe: str) -> None:
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc/hostname").write_text("robot\n")  # something that was there before
    for robot in ROBOTS:
        assert _cli("install", "--robot", robot, "--root", str(tmp_path), "--jetbridge", jetbridge_exe,
                    "--no-select") == 0
    assert _cli("uninstall", "--robot", "sphere", "--root", str(tmp_path)) == 0
    assert not (tmp_path / "etc/systemd/network").exists()
    assert (tmp_path / "etc/sysusers.d/jetbridge-jetbridge.conf").exists()  # still the other robots'
    assert _cli("uninstall", "--root", str(tmp_path)) == 0
    left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert left == ["etc", "etc/hostname"]


def test_an_edited_file_is_kept_and_not_overwritten(tmp_path: Path, jetbridge_exe: str) -> None:
    deploy.install("mwor", tmp_path, jetbridge=jetbridge_exe)
    cfg = tmp_path / "etc/jetbridge/mwor.toml"
    cfg.write_text(cfg.read_text().replace('kind = "figure_eight"', 'kind = "circle"'))
    with pytest.raises(deploy.DeployError, match="edited since"):
        deploy.install("mwor", tmp_path, jetbridge=jetbridge_exe)
    deploy.install("quad", tmp_path, jetbridge=jetbridge_exe)  # another robot is fine
    removed, kept = deploy.uninstall(tmp_path, ["mwor"])
    assert kept == ["etc/jetbridge/mwor.toml"] and cfg.exists()
    assert "etc/systemd/system/jetbridge-mwor.service" in removed
    deploy.install("mwor", tmp_path, jetbridge=jetbridge_exe, force=True)
    assert tomllib.loads(cfg.read_text())["trajectory"]["kind"] == "figure_eight"


def test_errors(tmp_path: Path, jetbridge_exe: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _parser().parse_args(["deploy", "install", "--robot", "tank"])
    with pytest.raises(deploy.DeployError, match="unknown robot 'tank'"):
        deploy.plan("tank", jetbridge=jetbridge_exe)
    with pytest.raises(deploy.DeployError, match="not a valid user name"):
        deploy.plan("mwor", user="Root Robot", jetbridge=jetbridge_exe)

    a_file = tmp_path / "file"
    a_file.write_text("")
    assert _cli("install", "--robot", "mwor", "--root", str(a_file), "--jetbridge", jetbridge_exe) == 2
    assert "not a folder" in capsys.readouterr().err
    assert _cli("install", "--robot", "mwor", "--root", str(tmp_path / "absent"), "--jetbridge", jetbridge_exe) == 2
    assert "no such folder" in capsys.readouterr().err
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        if not os.access(locked, os.W_OK):  # root writes anywhere: only checked as another user
            assert _cli("install", "--robot", "mwor", "--root", str(locked), "--jetbridge", jetbridge_exe) == 2
            assert "not writable" in capsys.readouterr().err
    finally:
        locked.chmod(0o755)

    root = tmp_path / "root"
    (root / "etc/jetbridge").mkdir(parents=True)
    (root / "etc/jetbridge/lanes.toml").write_text("# someone's own\n")
    assert _cli("install", "--robot", "lanes", "--root", str(root), "--jetbridge", jetbridge_exe) == 2
    assert "was not written by jetbridge deploy" in capsys.readouterr().err
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == ["etc", "etc/jetbridge",
                                                                         "etc/jetbridge/lanes.toml"]
    with pytest.raises(deploy.DeployError, match="not installed"):
        deploy.uninstall(root, ["lanes"])


def test_set_toml_value() -> None:
    text = "[a]\nx = 1  # one\n\n[b]\ny = 'q'\n"
    out = deploy.set_toml_value(text, "a", "x", 2)
    out = deploy.set_toml_value(out, "a", "z", "/dev/opencr")
    out = deploy.set_toml_value(out, "c", "w", True)
    assert tomllib.loads(out) == {"a": {"x": 2, "z": "/dev/opencr"}, "b": {"y": "q"}, "c": {"w": True}}
