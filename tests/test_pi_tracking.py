"""The PI kinematic tracking law (eq. 6): known answers and convergence in simulated time."""

import math

import numpy as np
import pytest

from onboard.control.mecanum import MecanumGeometry, wheel_to_world_velocity
from onboard.control.pi_tracking import PITrackingConfig, PITrackingController, wrap_angle
from onboard.control.trajectories import Circle, FigureEight, Reference

GEOM = MecanumGeometry(wheel_radius=0.04, half_length=0.1, half_width=0.12, max_wheel_speed=20.0)


def test_one_step_known_answer() -> None:
    # e = (0.1, 0, 0), no integral yet (dt = 0), ẋ_d = (0.2, 0, 0), K_p = 2:
    # u = −2·0.1 + 0.2 = 0 in x → all wheels zero.
    ctl = PITrackingController(PITrackingConfig(kp=(2, 2, 2), ki=(0, 0, 0)), GEOM)
    ref = Reference(np.zeros(3), np.array([0.2, 0.0, 0.0]))
    cmd = ctl.update(np.array([0.1, 0.0, 0.0]), ref, 0.0)
    assert np.allclose(cmd.wheel_speeds, 0.0)
    # e = (0, −0.05, 0) at θ = 90°: u = (0, 0.1, 0) world = body −x... body x points +y, so +x body.
    cmd = ctl.update(np.array([0.0, -0.05, math.pi / 2]), Reference(np.array([0, 0, math.pi / 2]), np.zeros(3)), 0.0)
    assert np.allclose(cmd.body_velocity, [0.1, 0.0, 0.0], atol=1e-12)
    assert np.allclose(cmd.wheel_speeds, 0.1 / GEOM.wheel_radius)


def test_heading_error_is_wrapped() -> None:
    ctl = PITrackingController(PITrackingConfig(), GEOM)
    e = ctl.error(np.array([0, 0, math.pi - 0.1]), Reference(np.array([0, 0, -math.pi + 0.1]), np.zeros(3)))
    assert e[2] == pytest.approx(-0.2)
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


def test_integral_accumulates_and_is_clamped() -> None:
    ctl = PITrackingController(PITrackingConfig(kp=(0, 0, 0), ki=(1, 1, 1), integral_limit=(0.05, 1, 1)), GEOM)
    ref = Reference(np.zeros(3), np.zeros(3))
    for _ in range(10):
        cmd = ctl.update(np.array([0.01, 0.01, 0.0]), ref, 0.1)
    assert cmd.integral[0] == pytest.approx(0.01)
    for _ in range(100):
        cmd = ctl.update(np.array([0.01, 0.01, 0.0]), ref, 0.1)
    assert cmd.integral[0] == pytest.approx(0.05) and cmd.integral[1] == pytest.approx(0.11)


def test_saturation_freezes_the_integrator_and_caps_wheels() -> None:
    ctl = PITrackingController(PITrackingConfig(kp=(5, 5, 5), ki=(1, 1, 1)), GEOM)
    ref = Reference(np.zeros(3), np.zeros(3))
    cmd = ctl.update(np.array([-3.0, 0.0, 0.0]), ref, 0.02)
    assert cmd.saturated and np.max(np.abs(cmd.wheel_speeds)) == pytest.approx(GEOM.max_wheel_speed)
    assert np.allclose(cmd.integral, 0.0)


def test_rejects_non_finite_pose() -> None:
    ctl = PITrackingController(PITrackingConfig(), GEOM)
    with pytest.raises(ValueError):
        ctl.update(np.array([math.nan, 0, 0]), Reference(np.zeros(3), np.zeros(3)), 0.02)
    with pytest.raises(ValueError):
        PITrackingConfig(kp=(1, -1, 1))


def _simulate(traj, start: np.ndarray, seconds: float, rate: float = 50.0, lag: float = 0.04) -> np.ndarray:
    """Track ``traj`` with a kinematic plant whose wheels follow their goals with a first-order lag."""
    ctl = PITrackingController(PITrackingConfig(), GEOM)
    pose, wheels = start.astype(float).copy(), np.zeros(4)
    dt, sub = 1.0 / rate, 10
    errors = []
    for k in range(int(seconds * rate)):
        t = k * dt
        ref = traj.at(t)
        cmd = ctl.update(pose, ref, dt if k else 0.0)
        errors.append(np.hypot(*(pose[:2] - ref.pose[:2])))
        for _ in range(sub):
            wheels += (cmd.wheel_speeds - wheels) * (dt / sub) / lag
            pose += wheel_to_world_velocity(wheels, pose[2], GEOM) * dt / sub
    return np.array(errors)


def test_converges_from_an_offset_start() -> None:
    # Closed loop ė = −K_p e − K_I ∫e: from 0.3 m off, the error decays below 5 mm.
    errors = _simulate(Circle(radius=0.8, speed=0.3), np.array([0.3, -0.2, 0.3]), 20.0)
    assert errors[0] > 0.3
    assert np.max(errors[-200:]) < 0.005


def test_figure_eight_tracking_error_small_with_motor_lag() -> None:
    errors = _simulate(FigureEight(), np.zeros(3), 30.0)
    assert math.sqrt(np.mean(errors**2)) < 0.01
