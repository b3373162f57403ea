"""Known-answer tests of the Mecanum kinematics (paper eqs. 1–3)."""

import math

import numpy as np
import pytest

from onboard.control.mecanum import (
    MecanumGeometry,
    body_to_wheel_speeds,
    jacobian,
    jacobian_pinv,
    saturate_wheel_speeds,
    wheel_to_body_velocity,
    wheel_to_world_velocity,
    world_to_wheel_speeds,
)

GEOM = MecanumGeometry(wheel_radius=0.05, half_length=0.2, half_width=0.15, max_wheel_speed=10.0)
THETAS = [0.0, 0.3, math.pi / 4, 1.0, -2.5, math.pi]


@pytest.mark.parametrize("theta", THETAS)
def test_j_times_jplus_is_identity(theta: float) -> None:
    assert np.allclose(jacobian(theta, GEOM) @ jacobian_pinv(theta, GEOM), np.eye(3), atol=1e-12)


@pytest.mark.parametrize("theta", THETAS)
def test_printed_jplus_is_the_moore_penrose_pseudo_inverse(theta: float) -> None:
    # The printed J⁺ of eq. 3 equals Jᵀ(JJᵀ)⁻¹ for rim speeds; only the 1/r of eq. 6 is separate.
    assert np.allclose(jacobian_pinv(theta, GEOM), np.linalg.pinv(jacobian(theta, GEOM)), atol=1e-12)


def test_angular_wheel_speeds_need_one_over_r() -> None:
    # Without 1/r the printed J⁺ gives rim speeds (m/s), not rad/s: 0.5 m/s forward at r = 0.05 m
    # is 10 rad/s per wheel.
    rim = jacobian_pinv(0.0, GEOM) @ np.array([0.5, 0.0, 0.0])
    assert np.allclose(rim, [0.5] * 4)
    assert np.allclose(world_to_wheel_speeds(np.array([0.5, 0.0, 0.0]), 0.0, GEOM), [10.0] * 4)


def test_hand_worked_cases_at_zero_heading() -> None:
    r, lever = GEOM.wheel_radius, GEOM.lever
    # Forward 1 m/s: all wheels 1/r.
    assert np.allclose(body_to_wheel_speeds(1.0, 0.0, 0.0, GEOM), np.full(4, 1.0 / r))
    # Left 1 m/s: FL −, FR +, RL +, RR − (X rollers).
    assert np.allclose(body_to_wheel_speeds(0.0, 1.0, 0.0, GEOM), np.array([-1, 1, 1, -1]) / r)
    # Counter-clockwise 1 rad/s: left wheels back, right wheels forward by (L+l)/r.
    assert np.allclose(body_to_wheel_speeds(0.0, 0.0, 1.0, GEOM), np.array([-1, 1, -1, 1]) * lever / r)


def test_world_frame_rotates_with_heading() -> None:
    # At θ = 90° a world +x velocity is the body's −y (to the right).
    wheels = world_to_wheel_speeds(np.array([0.3, 0.0, 0.0]), math.pi / 2, GEOM)
    assert np.allclose(wheel_to_body_velocity(wheels, GEOM), [0.0, -0.3, 0.0], atol=1e-12)
    assert np.allclose(wheel_to_world_velocity(wheels, math.pi / 2, GEOM), [0.3, 0.0, 0.0], atol=1e-12)


def test_forward_inverse_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        v = rng.normal(size=3)
        theta = float(rng.uniform(-math.pi, math.pi))
        assert np.allclose(wheel_to_world_velocity(world_to_wheel_speeds(v, theta, GEOM), theta, GEOM), v)


def test_saturation_scales_all_wheels_by_one_factor() -> None:
    speeds, scale = saturate_wheel_speeds(np.array([20.0, -5.0, 10.0, 0.0]), 10.0)
    assert scale == pytest.approx(0.5)
    assert np.allclose(speeds, [10.0, -2.5, 5.0, 0.0])
    same, one = saturate_wheel_speeds(np.array([1.0, 2.0, 3.0, 4.0]), 10.0)
    assert one == 1.0 and np.allclose(same, [1, 2, 3, 4])


def test_geometry_rejects_non_positive_values() -> None:
    with pytest.raises(ValueError, match="wheel_radius"):
        MecanumGeometry(wheel_radius=0.0)
