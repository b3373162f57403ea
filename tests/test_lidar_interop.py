"""A third-party RPLIDAR host (the PyPI package rplidar-roboticia) against the simulated device on a pty.

Its requests must parse on our device and our descriptors, info, health and nodes must parse in it,
byte for byte as Slamtec documents them. Two things of that host are worked around, not changed: a pty
has no DTR line, so its ``setDTR`` (the A1's motor switch) is made a no-op, as on an adapter without
modem lines; and it reads GET_HEALTH's error code big-endian (the protocol's u16 is little-endian), so
the health checked here has code 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from sim_backends.lidar import NOISELESS, RplidarDeviceConfig, SimLidarConfig, SimulatedRplidar

rplidar = pytest.importorskip("rplidar", reason="rplidar-roboticia is not installed")

FACE = 1.95


@pytest.fixture(scope="module")
def room() -> Iterator[int]:
    cid = p.connect(p.DIRECT)
    for cx, cy, hx, hy in [(2, 0, 0.05, 2.05), (-2, 0, 0.05, 2.05), (0, 2, 2.05, 0.05), (0, -2, 2.05, 0.05)]:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, 0.5], physicsClientId=cid)
        p.createMultiBody(0.0, shape, basePosition=[cx, cy, 0.5], physicsClientId=cid)
    yield cid
    p.disconnect(cid)


def test_third_party_host_reads_the_simulated_device(room: int) -> None:
    pose = (0.5, -0.25, 0.3)
    cfg = SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=10.0), noise=NOISELESS)
    with SimulatedRplidar(lambda: pose, room, cfg) as sim:
        lidar = rplidar.RPLidar(sim.serial_path, timeout=1)
        lidar._serial.setDTR = lambda *_a, **_k: None  # no modem lines on a pty
        try:
            info = lidar.get_info()
            assert info["model"] == 0x18 and info["firmware"] == (1, 29) and info["hardware"] == 7
            assert bytes.fromhex(info["serialnumber"]) == b"JETBRIDGE-SIM-A1"
            assert lidar.get_health() == ("Good", 0)
            scans = []
            for scan in lidar.iter_scans(max_buf_meas=6000):
                scans.append(scan)
                if len(scans) == 3:
                    break
            lidar.stop()
            lidar.stop_motor()
        finally:
            lidar.disconnect()
        deadline = time.monotonic() + 1.0  # the pty's thread may still be reading the last request
        while time.monotonic() < deadline and sim.device.command_log[-1].payload != b"\x00\x00":
            time.sleep(0.01)
        names = [(c.name, c.payload) for c in sim.device.command_log]
    # Its SET_MOTOR_PWM 660 (94 02) and 0 parsed on our device; so did GET_INFO, GET_HEALTH, SCAN, STOP.
    assert ("SET_MOTOR_PWM", bytes.fromhex("94 02")) in names and ("SET_MOTOR_PWM", b"\x00\x00") in names
    assert {"GET_INFO", "GET_HEALTH", "SCAN", "STOP"} <= {n for n, _ in names}
    x, y, yaw = pose
    for scan in scans[1:]:  # the first may be a partial revolution in this host
        quality, angle_deg, dist_mm = (np.array(v, dtype=float) for v in zip(*scan, strict=True))
        assert 180 <= len(scan) <= 210 and np.all(quality > 0)
        heading = yaw - np.deg2rad(angle_deg)  # the device's angle is clockwise
        c, s = np.cos(heading), np.sin(heading)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (FACE - x) / c, np.where(c < 0, (-FACE - x) / c, np.inf))
            ty = np.where(s > 0, (FACE - y) / s, np.where(s < 0, (-FACE - y) / s, np.inf))
        assert np.abs(dist_mm / 1000.0 - np.minimum(tx, ty)).max() < 0.002
        assert math.isclose(float(np.max(np.diff(angle_deg))), 360.0 / 200, rel_tol=0.1)
