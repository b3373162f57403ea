"""``jetbridge slam``: a real Radish log replayed end to end (a prefix), the output files, the
noise option and the errors."""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from onboard.commands.slam import SlamCommandError, default_data_dir, meets_bar, parse_noise, register
from onboard.navigation.slam.noise import OdometryNoiseConfig

ROOT = Path(__file__).resolve().parents[1]
DATA = default_data_dir()
LOG = DATA / "seattle-corrected.log.gz"
needs_data = pytest.mark.skipif(not LOG.is_file(), reason=f"the Radish logs are not in {DATA}")


def jetbridge_slam(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="jetbridge")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["slam", *argv])
    return int(args.func(args))


def test_the_command_is_registered_as_a_plugin() -> None:
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["jetbridge.commands"]
    assert table["slam"] == "onboard.commands.slam:register"
    with pytest.raises(SystemExit) as exc:
        jetbridge_slam(["replay", "--help"])
    assert exc.value.code == 0


@needs_data
def test_replay_a_radish_prefix_end_to_end(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert jetbridge_slam(["replay", str(LOG), "--out", str(out), "--limit", "70", "--particles", "30"]) == 0
    assert "ATE SLAM" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == 70 and summary["particles"] == 30
    assert summary["matched_scans"] >= 60 and summary["update_ms"]["p50"] > 0
    slam, odo = summary["slam"], summary["odometry"]
    assert slam["ate_rms_m"] < 0.5 * odo["ate_rms_m"] and slam["ate_rms_m"] < 0.3
    assert slam["rel10_trans_mean_m"] < odo["rel10_trans_mean_m"]
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (70, 8) and np.allclose(np.hypot(tum[:, 6], tum[:, 7]), 1.0)
    assert tum[0, 0] == pytest.approx(1244.18)  # the first scan's ipc timestamp
    yaml = (out / "map.yaml").read_text()
    assert "image: map.pgm" in yaml and "occupied_thresh: 0.65" in yaml
    assert (out / "map.pgm").read_bytes().startswith(b"P5") and (out / "map.png").stat().st_size > 1000


def test_noise_option() -> None:
    assert parse_noise("default", 3) == OdometryNoiseConfig(seed=3)
    assert parse_noise("none", 0) is None
    cfg = parse_noise("trans=10%,rot=0.02,scale=-2%,drift=1.5,seed=9", 0)
    assert (cfg.trans_noise, cfg.rot_noise, cfg.scale, cfg.drift_deg_per_m, cfg.seed) == (0.1, 0.02, -0.02, 1.5, 9)
    for bad in ("trans", "speed=1", "trans=abc", "trans=-5%"):
        with pytest.raises(SlamCommandError):
            parse_noise(bad, 0)


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path, capsys) -> None:
    assert jetbridge_slam(["replay", str(tmp_path / "absent.log"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.log"
    bad.write_text("FLASER 3 1 2\n")
    assert jetbridge_slam(["replay", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.log:1" in capsys.readouterr().err
    assert jetbridge_slam(["replay", str(bad), "--out", str(tmp_path / "o"), "--particles", "0"]) == 2
    assert jetbridge_slam(["eval", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "e")]) == 2


def test_the_bar() -> None:
    assert meets_bar(0.3, 10.0, 0.08) and not meets_bar(0.6, 10.0, 0.08)
    assert not meets_bar(0.3, 1.0, 0.08) and not meets_bar(0.3, 10.0, 0.11)


class _Stream:
    def __init__(self, tty: bool) -> None:
        self.tty, self.text = tty, ""

    def isatty(self) -> bool:
        return self.tty

    def write(self, s: str) -> None:
        self.text += s

    def flush(self) -> None:
        pass


def test_progress_bar_only_on_a_terminal() -> None:
    from onboard.commands.slam import Progress

    tty, pipe = _Stream(True), _Stream(False)
    for stream in (tty, pipe):
        bar = Progress("slam x", stream)
        for k in range(1, 6):
            bar(k, 5)
    assert pipe.text == ""
    assert tty.text.startswith("\rslam x [") and "5/5 scans" in tty.text and tty.text.endswith("\n")
