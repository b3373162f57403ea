"""The mwor daemon mapping in process, in real time, against the simulated OpenCR and the simulated
RPLIDAR of the room world (both on ptys): SLAM results, the map files, and a LiDAR unplugged mid-run."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from onboard.daemons.mwor import (
    LidarConfig,
    MworConfig,
    MworDaemon,
    OpenCRLinkConfig,
    OutputConfig,
    SafetyConfig,
    TrajectoryConfig,
)
from onboard.runtime.realtime import RealtimeConfig
from onboard.runtime.telemetry import read_telemetry
from sim_backends.mwor_sim import MworSimConfig, MworSimulator, default_lidar_config


def _topics(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for rec in read_telemetry(path):
        out.setdefault(rec.topic, []).append(rec)
    return out


def test_daemon_maps_the_room_and_survives_a_lidar_unplug(tmp_path: Path) -> None:
    sim = MworSimulator(MworSimConfig(indoor_world="room", lidar=default_lidar_config()),
                        link=tmp_path / "opencr", lidar_link=tmp_path / "lidar")
    sim.start()
    physics = threading.Thread(target=sim.run, name="physics", daemon=True)
    physics.start()
    base = MworConfig()
    config = replace(
        base,
        opencr=OpenCRLinkConfig(port=str(tmp_path / "opencr")),
        control=replace(base.control, rate_hz=100.0),
        trajectory=TrajectoryConfig(kind="route", waypoints=((0.0, 0.0), (0.6, 0.0), (0.6, 0.3)),
                                    start_delay_s=1.0),
        safety=SafetyConfig(when_done="exit"),
        output=OutputConfig(telemetry=tmp_path / "daemon.mcap", health=tmp_path / "health.json"),
        realtime=RealtimeConfig(policy="other", lock_memory=False),
        lidar=LidarConfig(port=str(tmp_path / "lidar"), reconnect_min_s=0.2, reconnect_max_s=0.4),
        slam=replace(base.slam, map_dir=tmp_path / "map", filter=replace(base.slam.filter, particles=10)),
    )
    daemon = MworDaemon(config)
    window: dict[str, float] = {}

    def unplug_for_a_second() -> None:
        while daemon.state != "active":
            time.sleep(0.05)
        time.sleep(2.0)
        assert sim.lidar is not None
        window["start"] = time.time()
        sim.lidar.unplug()
        time.sleep(1.0)
        sim.lidar.replug()
        window["end"] = time.time()

    fault = threading.Thread(target=unplug_for_a_second, daemon=True)
    fault.start()
    try:
        code = daemon.run()
    finally:
        sim.stop()
        physics.join(5.0)
        sim.close()
    assert code == 0
    health = json.loads((tmp_path / "health.json").read_text())
    assert health["lidar_losses"] >= 1 and health["lidar"] == "up", health  # lost, reopened under its name
    slam = health["slam"]
    assert slam["results"] >= 12 and slam["accepted"] >= 6, slam  # 5.5 Hz, 1 s of it unplugged
    assert (tmp_path / "map" / "map.pgm").stat().st_size > 100
    assert "resolution: 0.05" in (tmp_path / "map" / "map.yaml").read_text()
    assert len((tmp_path / "map" / "trajectory.tum").read_text().splitlines()) == slam["results"]
    topics = _topics(tmp_path / "daemon.mcap")
    poses = topics["/mwor/slam_pose"]
    assert all(np.isfinite(r.payload["pose"]).all() for r in poses)
    assert topics.get("/mwor/map"), "the map is published at a low rate"
    # the control loop kept commanding through the LiDAR's outage (odometry alone)
    assert "start" in window and "end" in window
    cmd_t = np.array([r.t for r in topics["/mwor/cmd"]])
    during = cmd_t[(cmd_t >= window["start"]) & (cmd_t <= window["end"])]
    assert len(during) >= 50 and np.max(np.diff(during)) < 0.1
    # the SLAM pose stays near the odometry (a 1 m drive: no divergence)
    last = poses[-1].payload
    assert np.hypot(*(np.array(last["pose"][:2]) - np.array(last["odometry"][:2]))) < 0.1
