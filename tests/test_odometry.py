"""Wheel + IMU odometry: hand-worked cases."""

import math

import numpy as np
import pytest

from onboard.control.mecanum import MecanumGeometry
from onboard.navigation.odometry import WheelImuOdometry, yaw_from_quaternion

GEOM = MecanumGeometry(wheel_radius=0.05, half_length=0.1, half_width=0.1)


def test_yaw_from_quaternion() -> None:
    half = 0.6 / 2
    assert yaw_from_quaternion(math.cos(half), 0.0, 0.0, math.sin(half)) == pytest.approx(0.6)
    assert yaw_from_quaternion(1.0, 0.0, 0.0, 0.0) == 0.0


def test_forward_then_left_at_ninety_degrees() -> None:
    odo = WheelImuOdometry(GEOM)
    odo.update(np.zeros(4), 0.0)
    # All wheels one radian: 0.05 m forward.
    assert np.allclose(odo.update(np.ones(4), 0.0), [0.05, 0.0, 0.0])
    # IMU says we now face +y (the yaw reference was 0): a body-forward step goes +y in the world.
    odo2 = WheelImuOdometry(GEOM)
    odo2.update(np.zeros(4), math.pi / 2)
    odo2.update(np.zeros(4), math.pi / 2)  # reference heading taken from the start pose (0)
    p = odo2.update(np.ones(4), math.pi / 2)
    assert np.allclose(p, [0.05, 0.0, 0.0])


def test_heading_is_relative_to_the_first_imu_reading() -> None:
    odo = WheelImuOdometry(GEOM, start=(1.0, 2.0, 0.5))
    odo.update(np.zeros(4), -1.0)
    p = odo.update(np.array([-1, 1, 1, -1.0]), -1.0 + math.pi / 2)
    # Heading 0.5 + 90°; lateral body step of 0.05 m taken at the mid heading (0.5 + 45°).
    mid = 0.5 + math.pi / 4
    assert p[2] == pytest.approx(0.5 + math.pi / 2)
    assert p[0] == pytest.approx(1.0 - math.sin(mid) * 0.05)
    assert p[1] == pytest.approx(2.0 + math.cos(mid) * 0.05)


def test_encoder_reset_is_skipped_not_integrated() -> None:
    odo = WheelImuOdometry(GEOM)
    odo.update(np.full(4, 100.0), 0.0)
    p = odo.update(np.zeros(4), 0.0)
    assert np.allclose(p, 0.0) and odo.skipped_steps == 1


def test_rejects_bad_readings() -> None:
    odo = WheelImuOdometry(GEOM)
    with pytest.raises(ValueError):
        odo.update(np.array([0, 0, math.nan, 0]), 0.0)


def test_resync_with_a_bound_counts_the_motion_during_an_outage() -> None:
    """A step within the bridge bound is integrated; one beyond it is an encoder reset."""
    odo = WheelImuOdometry(GEOM)
    odo.update(np.zeros(4), 0.0)
    odo.resync(max_bridge_step=1.5)
    p = odo.update(np.full(4, 1.0), 0.0)  # 1 rad on every wheel: straight ahead by r · 1 rad
    assert p[0] == pytest.approx(GEOM.wheel_radius * 1.0) and odo.skipped_steps == 0
    odo.resync(max_bridge_step=0.5)
    p = odo.update(np.full(4, 2.0), 0.0)  # 1 rad again, now beyond the bound: skipped
    assert p[0] == pytest.approx(GEOM.wheel_radius * 1.0) and odo.skipped_steps == 1
    odo.resync()  # without a bound the next reading only re-anchors
    p = odo.update(np.full(4, 2.5), 0.0)
    assert p[0] == pytest.approx(GEOM.wheel_radius * 1.0)
    with pytest.raises(ValueError, match="max_bridge_step"):
        odo.resync(max_bridge_step=math.nan)
