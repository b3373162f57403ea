"""``jetbridge sim mwor --world room``: the indoor world, the simulated RPLIDAR on its own pty (read here
through the real driver), the endpoints file and the record a judge needs."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from drivers.lidar import RplidarClient
from onboard.runtime.telemetry import read_telemetry
from sim_backends.mwor_sim import MworSimConfig, grid_from_record


def test_sim_config_is_checked() -> None:
    from sim_backends.mwor_sim import default_lidar_config

    with pytest.raises(ValueError, match="indoor world"):
        MworSimConfig(lidar=default_lidar_config())
    with pytest.raises(ValueError, match="start_index"):
        MworSimConfig(indoor_world="room", start_index=5)
    with pytest.raises((KeyError, ValueError)):
        MworSimConfig(indoor_world="cellar")


def test_room_world_serves_the_lidar_and_records_the_ground_truth(tmp_path: Path) -> None:
    ep = tmp_path / "ep.json"
    record = tmp_path / "sim.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "sim_backends.cli", "mwor", "--world", "room", "--endpoints",
                             str(ep), "--record", str(record), "--lidar-link", str(tmp_path / "lidar"),
                             "--duration", "20"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while not ep.exists():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "no endpoints file"
            time.sleep(0.05)
        endpoints = json.loads(ep.read_text())
        assert endpoints["lidar"] == str(tmp_path / "lidar") and endpoints["world"] == "room"
        assert endpoints["start_pose"] == [2.0, 1.5, 0.0] and Path(endpoints["opencr"]).exists()
        with RplidarClient(endpoints["lidar"]) as lidar:
            scans = list(lidar.iter_scans(3))
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    assert proc.returncode == 0
    assert all(5.0 < s.rate_hz < 6.0 and len(s.ranges) > 330 for s in scans[1:])  # the A1's 5.5 Hz
    topics: dict[str, list] = {}
    for rec in read_telemetry(record):
        topics.setdefault(rec.topic, []).append(rec)
    world = topics["/sim/world"][0].payload
    occupied, visible = grid_from_record(world, "occupied"), grid_from_record(world, "visible")
    assert occupied.shape == (140, 180) and visible.sum() > 500 and not (visible & ~occupied).any()
    assert topics["/sim/lidar"][-1].payload["revolutions"] >= 3
    # the returns land on the ground truth's occupied cells (within one cell): the robot stands at the start
    x0, y0, th0 = world["start_pose"]
    res, (ox, oy) = world["resolution"], world["origin"]
    near = np.zeros_like(occupied)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(occupied, dy, axis=0), dx, axis=1)
    pts = scans[-1].points()
    c, s = math.cos(th0), math.sin(th0)
    wx, wy = x0 + c * pts[:, 0] - s * pts[:, 1], y0 + s * pts[:, 0] + c * pts[:, 1]
    iy, ix = np.floor((wy - oy) / res).astype(int), np.floor((wx - ox) / res).astype(int)
    assert np.mean(near[iy, ix]) > 0.95
