"""The simulated RPLIDAR's serial state machine byte by byte, its measurement model, its ray caster."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.lidar.protocol import (
    Command,
    DeviceHealth,
    HealthStatus,
    NodeStreamDecoder,
    build_request,
    decode_descriptor,
    decode_health,
    decode_info,
    motor_pwm_payload,
)
from drivers.lidar.scan import ScanAssembler
from sim_backends.lidar.device import RplidarDevice, RplidarDeviceConfig
from sim_backends.lidar.noise import NOISELESS, LidarNoiseConfig, miss_probability, noisy_ranges
from sim_backends.lidar.raycast import PybulletRayCaster
from sim_backends.lidar.simulated import SimLidarConfig, SimulatedRplidar

SCAN_DESCRIPTOR = bytes.fromhex("A5 5A 05 00 00 40 81")


def _flat(distance_m: float = 2.0):
    def ranges(angles: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(angles.size, distance_m), np.full(angles.size, 30, np.uint8)
    return ranges


def _device(**kw: object) -> RplidarDevice:
    return RplidarDevice(_flat(), RplidarDeviceConfig(**kw))  # type: ignore[arg-type]


def test_info_and_health_answers() -> None:
    dev = _device()
    out = dev.handle_bytes(build_request(Command.GET_INFO), 0.0)
    assert out[:7] == bytes.fromhex("A5 5A 14 00 00 00 04") and len(out) == 27
    info = decode_info(out[7:])
    assert info.model == 0x18 and info.firmware == "1.29" and info.serial_number == b"JETBRIDGE-SIM-A1"
    out = dev.handle_bytes(build_request(Command.GET_HEALTH), 0.0)
    assert out == bytes.fromhex("A5 5A 03 00 00 00 06 00 00 00")
    dev.health = DeviceHealth(HealthStatus.ERROR, 0x8001)
    assert decode_health(dev.handle_bytes(build_request(Command.GET_HEALTH), 0.0)[7:]).error_code == 0x8001


def test_samplerate_answer() -> None:
    out = _device(sample_rate_hz=2000.0).handle_bytes(build_request(Command.GET_SAMPLERATE), 0.0)
    # 1/2000 s = 500 µs = 0x01F4 → F4 01, twice (standard, express).
    assert out == bytes.fromhex("A5 5A 04 00 00 00 15 F4 01 F4 01")


def test_scan_stream_rate_flags_and_stop() -> None:
    dev = _device(scan_rate_hz=10.0, sample_rate_hz=2000.0)
    assert not dev.motor_on
    assert dev.handle_bytes(build_request(Command.SCAN), 1.0) == SCAN_DESCRIPTOR
    assert dev.motor_on and dev.scanning  # the motor starts with SCAN (no DTR on a pty)
    data = b"".join(dev.tick(1.0 + 0.01 * k) for k in range(1, 101))  # 1 s of nodes
    assert len(data) == 5 * 2001  # nodes k = 0..2000 at 2000 Hz
    nodes = NodeStreamDecoder().feed(data)
    assert len(nodes) == 2001
    assert int(nodes.start.sum()) in (9, 10, 11)  # ten turns a second
    scans = ScanAssembler().add(nodes, 1.0 + np.arange(len(nodes)) / 2000.0)
    assert all(s.rate_hz == pytest.approx(10.0, rel=0.01) for s in scans)
    assert all(np.allclose(s.ranges, 2.0) for s in scans)
    dev.handle_bytes(build_request(Command.STOP), 2.0)
    assert not dev.scanning and dev.motor_on  # STOP leaves the motor alone
    assert dev.tick(3.0) == b""


def test_motor_pwm_and_reset() -> None:
    dev = _device()
    dev.handle_bytes(build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(660)), 0.0)
    assert dev.motor_on and dev.motor_pwm == 660
    dev.handle_bytes(build_request(Command.SCAN), 0.0)
    dev.handle_bytes(build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(0)), 0.1)
    assert not dev.motor_on
    assert dev.tick(0.5) == b""  # the head stands still: no nodes
    banner = dev.handle_bytes(build_request(Command.RESET), 0.6)
    assert banner.startswith(b"RP LIDAR System") and not dev.scanning and dev.resets == 1
    assert [c.name for c in dev.command_log] == ["SET_MOTOR_PWM", "SCAN", "SET_MOTOR_PWM", "RESET"]


def test_garbage_and_false_starts_are_skipped() -> None:
    dev = _device()
    # garbage, a doubled A5, a SET_MOTOR_PWM with a wrong length, one with a bad checksum, then GET_HEALTH
    junk = bytes.fromhex("00 FF 5A A5 A5 F0 07 A5 F0 02 94 02 C2") + build_request(Command.GET_HEALTH)
    out = dev.handle_bytes(junk, 0.0)
    assert out[:7] == bytes.fromhex("A5 5A 03 00 00 00 06")
    assert dev.requests_ok == 1 and dev.checksum_errors == 1 and dev.motor_pwm == 0
    assert dev.garbage_bytes > 0


def test_requests_split_byte_by_byte() -> None:
    dev = _device()
    req = build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(500)) + build_request(Command.GET_INFO)
    out = b"".join(dev.handle_bytes(req[i:i + 1], 0.0) for i in range(len(req)))
    assert dev.motor_pwm == 500 and len(out) == 27


def test_a_partial_request_expires() -> None:
    dev = _device(request_timeout_s=0.1)
    # An unknown payload command claiming 200 bytes would swallow the GET_HEALTH behind it…
    dev.handle_bytes(bytes.fromhex("A5 9F C8 01 02"), 0.0)
    assert dev.handle_bytes(build_request(Command.GET_HEALTH), 0.01) == b""
    # …until it expires; then the parser looks again behind the false start and answers.
    out = dev.tick(0.2)
    assert out[:7] == bytes.fromhex("A5 5A 03 00 00 00 06")


def test_a_request_while_scanning_ends_the_scan() -> None:
    dev = _device()
    dev.handle_bytes(build_request(Command.SCAN), 0.0)
    assert len(dev.tick(0.05)) > 0
    out = dev.handle_bytes(build_request(Command.GET_HEALTH), 0.05)
    assert out[:7] == bytes.fromhex("A5 5A 03 00 00 00 06") and not dev.scanning
    assert dev.tick(0.2) == b""
    assert dev.handle_bytes(build_request(Command.EXPRESS_SCAN, bytes(5)), 0.3) == b""  # not played
    assert dev.ignored_requests == 1 and not dev.scanning


def test_an_overloaded_device_skips_rather_than_bursts() -> None:
    dev = _device(max_lag_s=0.25)
    dev.handle_bytes(build_request(Command.SCAN), 0.0)
    data = dev.tick(2.0)
    assert len(data) // 5 <= 0.25 * 2000 + 2 and dev.nodes_skipped > 3000


def test_silent_device_answers_nothing() -> None:
    dev = _device()
    dev.responsive = False
    assert dev.handle_bytes(build_request(Command.GET_INFO), 0.0) == b""


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_device_never_raises_on_garbage_and_answers_after_it(junk: bytes) -> None:
    dev = _device(request_timeout_s=0.05)
    dev.handle_bytes(junk, 0.0)
    dev.tick(1.0)  # any partial request in the garbage has expired
    dev.handle_bytes(build_request(Command.STOP), 1.0)
    out = dev.handle_bytes(build_request(Command.GET_HEALTH), 1.0)
    assert decode_descriptor(out[-10:-3]).data_type == 0x06


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="sample_rate_hz"):
        RplidarDeviceConfig(sample_rate_hz=3000.0)  # 15 kB/s does not fit 115200 baud
    with pytest.raises(ValueError, match="scan_rate_hz"):
        RplidarDeviceConfig(scan_rate_hz=0.5)
    with pytest.raises(ValueError, match="range_min_m"):
        LidarNoiseConfig(range_min_m=13.0)


# --- the measurement model -------------------------------------------------------------------------------
def test_noise_statistics() -> None:
    cfg = LidarNoiseConfig()
    rng = np.random.default_rng(1)
    n = 200_000
    true = np.full(n, 4.0)
    measured, quality = noisy_ranges(true, np.full(n, 0.8), rng, cfg)
    ok = np.isfinite(measured)
    assert 1 - ok.mean() == pytest.approx(cfg.dropout_probability, abs=0.001)
    sigma = cfg.sigma_m + cfg.sigma_fraction * 4.0  # 0.025 m
    assert np.mean(measured[ok]) == pytest.approx(4.0, abs=0.001)
    assert np.std(measured[ok]) == pytest.approx(sigma, rel=0.02)
    assert np.all(quality[ok] >= 1) and np.all(quality[~ok] == 0)


@pytest.mark.parametrize(("rho", "expected"), [(0.0, 0.08), (0.15, 0.05), (0.29999, 0.02), (0.3, 0.0), (0.9, 0.0)])
def test_dark_surfaces_miss_two_to_eight_percent(rho: float, expected: float) -> None:
    cfg = LidarNoiseConfig(dropout_probability=0.0)
    assert float(miss_probability(np.array([rho]), cfg)[0]) == pytest.approx(expected, abs=1e-4)
    measured, _ = noisy_ranges(np.full(100_000, 3.0), np.full(100_000, rho), np.random.default_rng(2), cfg)
    assert float(np.mean(~np.isfinite(measured))) == pytest.approx(expected, abs=0.004)


def test_range_limits() -> None:
    true = np.array([0.1, 0.15, 5.0, 12.0, 12.3, np.nan])
    measured, quality = noisy_ranges(true, np.full(6, 0.8), np.random.default_rng(0), NOISELESS)
    assert np.array_equal(np.isfinite(measured), [False, True, True, True, False, False])
    assert measured[2] == 5.0 and np.array_equal(quality == 0, ~np.isfinite(measured))


# --- the ray caster ----------------------------------------------------------------------------------------
def test_ray_caster_distances_and_reflectivity() -> None:
    cid = p.connect(p.DIRECT)
    try:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.1, 1.0, 0.5], physicsClientId=cid)
        wall = p.createMultiBody(0.0, shape, basePosition=[3.1, 0.0, 0.5], physicsClientId=cid)  # face at x = 3
        caster = PybulletRayCaster(cid, reflectivity={wall: 0.1})
        d, rho, bodies = caster.cast((0.0, 0.0, 0.18), np.array([0.0, math.atan2(0.5, 3.0), math.pi]))
        assert d[0] == pytest.approx(3.0, abs=1e-4)
        assert d[1] == pytest.approx(math.hypot(3.0, 0.5), abs=1e-4)
        assert math.isnan(d[2]) and bodies[2] == -1
        assert rho[0] == 0.1 and bodies[0] == wall
    finally:
        p.disconnect(cid)


def test_a_moving_lidar_measures_from_the_pose_at_each_node() -> None:
    """Driving at 1 m/s towards a wall, each node's range follows the pose at the node's own time
    (interpolated between ticks 20 ms apart), not the pose of its tick."""
    cid = p.connect(p.DIRECT)
    try:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.1, 20.0, 0.5], physicsClientId=cid)
        p.createMultiBody(0.0, shape, basePosition=[5.1, 0.0, 0.5], physicsClientId=cid)  # face at x = 5
        clock = {"t": 0.0}
        sim = SimulatedRplidar(lambda: (clock["t"] * 1.0, 0.0, 0.0), cid,
                               SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=10.0), noise=NOISELESS),
                               clock=lambda: clock["t"])
        try:
            sim.device.handle_bytes(build_request(Command.SCAN), 0.0)
            data = b""
            for k in range(1, 51):  # 1 s in ticks of 20 ms
                clock["t"] = 0.02 * k
                with sim.lock:
                    data += sim.device.tick(clock["t"])
        finally:
            sim.close()
        nodes = NodeStreamDecoder().feed(data)
        t = np.arange(len(nodes)) / 2000.0
        deg = nodes.angle_q6 / 64.0
        ahead = (deg < 20.0) | (deg > 340.0)
        r = nodes.distance_q2[ahead] / 4000.0
        expected = (5.0 - t[ahead]) / np.cos(np.deg2rad(deg[ahead]))
        assert np.abs(r - expected).max() < 0.002
    finally:
        p.disconnect(cid)
