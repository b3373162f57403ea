"""RplidarClient against the simulated RPLIDAR A1 over a pty: requests, scans, geometry, faults."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from drivers.base import DriverClient, LinkLostError
from drivers.lidar import (
    DeviceHealth,
    HealthStatus,
    LidarError,
    LidarHealthError,
    LidarPortLostError,
    LidarTimeoutError,
    RplidarClient,
    RplidarConfig,
)
from sim_backends.lidar import NOISELESS, RplidarDeviceConfig, SimLidarConfig, SimulatedRplidar

#: Inner faces of the square room's walls (m): |x| = |y| = 1.95.
FACE = 1.95


@pytest.fixture(scope="module")
def room() -> Iterator[int]:
    """A pybullet client holding a 4 m square room (walls 0.1 m thick, inner faces at ±1.95 m)."""
    cid = p.connect(p.DIRECT)
    for cx, cy, hx, hy in [(2, 0, 0.05, 2.05), (-2, 0, 0.05, 2.05), (0, 2, 2.05, 0.05), (0, -2, 2.05, 0.05)]:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, 0.5], physicsClientId=cid)
        p.createMultiBody(0.0, shape, basePosition=[cx, cy, 0.5], physicsClientId=cid)
    yield cid
    p.disconnect(cid)


def _expected_range(x: float, y: float, heading: np.ndarray) -> np.ndarray:
    """Distance from (x, y) along world headings to the square's inner faces."""
    c, s = np.cos(heading), np.sin(heading)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (FACE - x) / c, np.where(c < 0, (-FACE - x) / c, np.inf))
        ty = np.where(s > 0, (FACE - y) / s, np.where(s < 0, (-FACE - y) / s, np.inf))
    return np.minimum(tx, ty)


def _sim(room: int, pose: tuple[float, float, float] = (0.0, 0.0, 0.0), **device: object) -> SimulatedRplidar:
    cfg = SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=10.0, **device), noise=NOISELESS)  # type: ignore[arg-type]
    return SimulatedRplidar(lambda: pose, room, cfg).start()


def _client(sim: SimulatedRplidar, **kw: object) -> RplidarClient:
    opts: dict[str, object] = {"timeout_s": 0.5, "reset_settle_s": 0.05, "scan_timeout_s": 1.0}
    opts.update(kw)
    return RplidarClient(sim.serial_path, **opts)  # type: ignore[arg-type]


def _wait_for(condition, timeout_s: float = 1.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def test_contract_and_identity(room: int) -> None:
    with _sim(room) as sim, _client(sim) as lidar:
        assert isinstance(lidar, DriverClient) and lidar.is_open
        assert lidar.open() is lidar
        info = lidar.get_info()
        assert info.model == 0x18 and info.firmware == "1.29" and info.hardware == 7
        assert lidar.get_health() == DeviceHealth(HealthStatus.GOOD, 0)
    assert not lidar.is_open
    lidar.close()  # idempotent


def test_scans_match_the_geometry(room: int) -> None:
    pose = (0.5, 0.0, math.pi / 2)  # facing +y, right side towards the near wall at x = 1.95
    with _sim(room, pose) as sim, _client(sim) as lidar:
        scans = list(lidar.iter_scans(3))
        stats = lidar.stats()
        assert [c.name for c in sim.device.command_log][:5] == ["STOP", "GET_HEALTH", "GET_SAMPLERATE",
                                                                "SET_MOTOR_PWM", "SCAN"]
        assert not lidar.dtr_supported  # a pty has no DTR: tolerated, the motor started by SET_MOTOR_PWM
        assert sim.device.motor_pwm == 660
    assert stats.bad_nodes == 0 and stats.skipped_bytes == 0
    for scan in scans:
        assert 190 <= len(scan) <= 210  # 2000 samples/s at 10 Hz
        assert scan.rate_hz == pytest.approx(10.0, rel=0.02)
        assert 0.08 < scan.t_last - scan.t_first < 0.11
        assert np.all(np.diff(scan.times) >= 0)
        assert scan.valid.all()
        expected = _expected_range(pose[0], pose[1], pose[2] + scan.bearings)
        assert np.abs(scan.ranges - expected).max() < 0.002
        right = np.argmin(np.abs(scan.bearings + math.pi / 2))  # the sensor's right: world +x
        assert scan.ranges[right] == pytest.approx(FACE - pose[0], abs=0.01)
    assert [s.index for s in scans] == [0, 1, 2]


def test_garbage_mid_stream_is_dropped_and_scans_recover(room: int) -> None:
    with _sim(room) as sim, _client(sim) as lidar:
        lidar.start_scan()
        lidar.get_scan()
        for _ in range(3):
            sim.send_garbage(bytes([0xA5, 0x5A, 0x13, 0x00, 0xFF, 0x7E, 0x01]))
            time.sleep(0.03)
        scans = [lidar.get_scan() for _ in range(4)]
        stats = lidar.stats()
    assert stats.bad_nodes + stats.skipped_bytes > 0 and stats.resyncs >= 1
    last = scans[-1]
    expected = _expected_range(0.0, 0.0, last.bearings)
    assert np.abs(last.ranges - expected).max() < 0.002


def test_stop_reset_and_requests_again(room: int) -> None:
    with _sim(room) as sim, _client(sim) as lidar:
        lidar.start_scan()
        lidar.get_scan()
        with pytest.raises(LidarError, match="while scanning"):
            lidar.get_info()
        lidar.stop()
        assert not lidar.scanning
        _wait_for(lambda: not sim.device.scanning)  # the pty's thread hands STOP over
        assert lidar.get_health().status == HealthStatus.GOOD
        lidar.start_scan()
        lidar.get_scan()
        lidar.reset()  # stops the reader; the device reboots and prints its banner, which is flushed
        assert lidar.get_info().model == 0x18
        assert sim.device.resets == 1


def test_health_error_refuses_to_scan(room: int) -> None:
    with _sim(room) as sim, _client(sim) as lidar:
        sim.device.health = DeviceHealth(HealthStatus.ERROR, 0x0042)
        with pytest.raises(LidarHealthError, match="0x0042"):
            lidar.start_scan()


def test_silent_device_times_out(room: int) -> None:
    with _sim(room) as sim, _client(sim, timeout_s=0.2, scan_timeout_s=0.4) as lidar:
        lidar.start_scan()
        lidar.get_scan()
        sim.device.responsive = False
        t0 = time.monotonic()
        with pytest.raises(LidarTimeoutError):
            while True:
                lidar.get_scan(timeout_s=1.0)
        assert time.monotonic() - t0 < 1.5
        lidar.stop()
        with pytest.raises(LidarTimeoutError, match="GET_INFO"):
            lidar.get_info()


def test_unplugged_port_is_a_lost_link(room: int) -> None:
    with _sim(room) as sim, _client(sim) as lidar:
        lidar.start_scan()
        lidar.get_scan()
        sim.unplug()
        with pytest.raises(LinkLostError) as exc:
            while True:
                lidar.get_scan(timeout_s=1.0)
        assert isinstance(exc.value, LidarPortLostError)
        lidar.close()  # never raises for a port already gone
    with pytest.raises(LidarPortLostError, match="cannot open"):
        RplidarClient("/nonexistent/ttyUSB9").open()


def test_slow_consumer_gets_the_newest_scans(room: int) -> None:
    with _sim(room) as sim, _client(sim, queue_size=2) as lidar:
        assert lidar.poll_scan() is None and lidar.latest_scan() is None  # not scanning yet: no block
        lidar.start_scan()
        _wait_for(lambda: lidar.stats().scans >= 5, 3.0)
        newest = lidar.latest_scan()
        stats = lidar.stats()
        assert newest is not None and lidar.poll_scan() is None
    assert stats.scans_dropped >= 2 and newest.index >= 4


def test_operations_need_an_open_port() -> None:
    lidar = RplidarClient("/dev/null")
    with pytest.raises(LidarError, match="not open"):
        lidar.get_info()
    with pytest.raises(ValueError, match="motor"):
        RplidarConfig(port="/dev/ttyUSB0", motor="spin")  # type: ignore[arg-type]
    cfg = RplidarConfig(port="/dev/ttyUSB0", motor="pwm", queue_size=3)
    assert RplidarClient.from_config(cfg).config == cfg


def test_stream_clock_sees_through_late_reads() -> None:
    """Reads that return late (a busy reader thread) do not make the nodes late: the least-delayed read of
    the window fixes the stream's start; without the sample time the byte rate is measured."""
    from drivers.lidar.client import _StreamClock

    rng = np.random.default_rng(3)
    period = 0.0005 / 5  # 2000 samples/s of 5 bytes
    ends = np.arange(1, 301) * 100  # a read every 100 bytes (10 ms)
    true = 10.0 + ends * period
    delay = rng.exponential(0.004, ends.size)
    delay[rng.random(ends.size) < 0.1] = 0.0002  # now and then a prompt read
    delay[150:160] += 0.12  # a 120 ms stall
    for known in (True, False):
        clock = _StreamClock(period if known else 10.0 / 115200, measure_rate=not known)
        err = []
        for k in range(ends.size):
            clock.add(true[k:k + 1] + delay[k:k + 1], ends[k:k + 1])
            if k > 60:
                err.append(clock.times(ends[k:k + 1])[0] - true[k])
        assert np.max(np.abs(err)) < 0.003, known


def test_a_device_without_get_samplerate_still_gives_timed_scans(room: int) -> None:
    with _sim(room, answers_samplerate=False) as sim, _client(sim, timeout_s=0.2) as lidar:
        scans = list(lidar.iter_scans(8))
    assert "GET_SAMPLERATE" not in [c.name for c in sim.device.command_log]
    assert all(len(s) > 150 for s in scans)
    assert np.median([s.rate_hz for s in scans[-3:]]) == pytest.approx(10.0, rel=0.05)


def test_bench_reports_rate_and_cpu(room: int) -> None:
    from drivers.lidar.bench import run_bench

    with _sim(room) as sim:
        figures = run_bench(sim.serial_path, 0.5, warmup_s=0.2)
    assert figures["revolutions"] >= 3 and figures["rate_hz_median"] == pytest.approx(10.0, rel=0.05)
    assert 0.0 < figures["cpu_percent"] < 100.0


def test_replugged_device_reopens_under_its_stable_name(room: int, tmp_path) -> None:
    cfg = SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=10.0), noise=NOISELESS)
    with SimulatedRplidar(lambda: (0.0, 0.0, 0.0), room, cfg, link=tmp_path / "rplidar") as sim:
        lidar = _client(sim)
        with lidar:
            lidar.start_scan()
            lidar.get_scan()
            sim.unplug()
            with pytest.raises(LidarPortLostError):
                while True:
                    lidar.get_scan(timeout_s=1.0)
        with pytest.raises(LidarPortLostError):
            lidar.open()  # the cable is out: the name is gone
        sim.replug()
        with lidar:
            assert lidar.get_health().status == HealthStatus.GOOD
            assert len(next(lidar.iter_scans(1))) > 150
        # a reopened port starts the motor again (an A2 powers up with it off)
        assert [c.payload for c in sim.device.command_log].count(bytes.fromhex("94 02")) == 2


def test_a_device_left_scanning_is_stopped_on_open(room: int) -> None:
    with _sim(room) as sim:
        with _client(sim) as first:
            first.start_scan()
            first.get_scan()
            first._serial.close()  # the host dies without a STOP: the device streams on
            first._serial = None
        _wait_for(lambda: sim.device.scanning)
        with _client(sim) as second:
            assert second.get_info().model == 0x18
