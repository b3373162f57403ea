"""Tests of the pybullet Mecanum world (sim_backends.mecanum_world)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from onboard.control.mecanum import (
    MecanumGeometry,
    body_to_wheel_speeds,
    wheel_to_world_velocity,
)
from sim_backends.mecanum_world import ROLLER_DIRECTIONS, MecanumWorld, MecanumWorldConfig
from sim_backends.plant import MecanumPlant, Pose2D

GEOM = MecanumGeometry()
DT = 0.01  # s, the control period used by the tests


@pytest.fixture
def world() -> Iterator[MecanumWorld]:
    with MecanumWorld() as w:
        yield w


def drive(w: MecanumWorld, vx: float, vy: float, wz: float, duration: float) -> np.ndarray:
    """Hold a body-velocity command for ``duration`` s; return the world pose integrated from the
    measured wheel speeds through the kinematics (x, y, θ), starting from the current pose."""
    w.set_wheel_goals(body_to_wheel_speeds(vx, vy, wz, GEOM))
    p0 = w.pose()
    kin = np.array([p0.x, p0.y, p0.theta])
    for _ in range(round(duration / DT)):
        before = w.wheel_states().velocity
        w.step(DT)
        mean = 0.5 * (before + w.wheel_states().velocity)
        kin += DT * wheel_to_world_velocity(mean, kin[2], GEOM)
    return kin


def test_is_a_mecanum_plant(world: MecanumWorld) -> None:
    plant: MecanumPlant = world
    assert plant.time == 0.0
    assert world.wheel_states().position.shape == (4,)


def test_roller_directions_reproduce_inverse_kinematics() -> None:
    rng = np.random.default_rng(1)
    L, l, r = GEOM.half_length, GEOM.half_width, GEOM.wheel_radius
    for vx, vy, wz in rng.uniform(-1.0, 1.0, (20, 3)):
        omega = []
        for (px, py), (ux, uy) in zip(((L, l), (L, -l), (-L, l), (-L, -l)), ROLLER_DIRECTIONS, strict=True):
            v_u = (vx - wz * py) * ux + (vy + wz * px) * uy
            omega.append(v_u / (r * ux))  # zero slip along û
        np.testing.assert_allclose(omega, body_to_wheel_speeds(vx, vy, wz, GEOM), atol=1e-12)


def test_forward(world: MecanumWorld) -> None:
    drive(world, 0.3, 0.0, 0.0, 2.0)
    pose = world.pose()
    assert world.time == pytest.approx(2.0)
    assert pose.x == pytest.approx(0.6, abs=0.03)
    assert abs(pose.y) < 1e-3 and abs(pose.theta) < 1e-3


def test_lateral_moves_left(world: MecanumWorld) -> None:
    drive(world, 0.0, 0.2, 0.0, 2.0)
    pose = world.pose()
    assert pose.y == pytest.approx(0.4, abs=0.03)
    assert abs(pose.x) < 1e-3 and abs(pose.theta) < 1e-3


def test_pure_yaw_turns_in_place(world: MecanumWorld) -> None:
    drive(world, 0.0, 0.0, 1.0, 2.0)
    pose = world.pose()
    assert pose.theta == pytest.approx(2.0, abs=0.1)
    assert math.hypot(pose.x, pose.y) < 1e-3


def test_combined_motion_matches_kinematics(world: MecanumWorld) -> None:
    kin = drive(world, 0.2, 0.1, 0.5, 3.0)
    pose = world.pose()
    travelled = math.hypot(kin[0], kin[1])
    assert math.hypot(pose.x - kin[0], pose.y - kin[1]) < 0.03 * travelled
    assert pose.theta == pytest.approx(kin[2], rel=0.03)
    # Steady body velocity tracks the command within the traction creep (< 2 %).
    vx, vy, wz = world.body_velocity()
    np.testing.assert_allclose([vx, vy, wz], [0.2, 0.1, 0.5], rtol=0.02)


def test_hard_acceleration_on_low_friction_slips() -> None:
    cfg = MecanumWorldConfig(friction_coefficient=0.1)
    with MecanumWorld(cfg) as w:
        wmax = GEOM.max_wheel_speed
        w.set_wheel_goals(np.full(4, wmax))
        kin = drive_raw(w, 1.0)
        assert w.pose().x < 0.8 * kin
        # The wheels spin up anyway (the speed loop is not torque limited), the chassis lags.
        assert np.allclose(w.wheel_states().velocity, wmax, rtol=1e-3)
        assert w.body_velocity()[0] < 0.9 * wmax * GEOM.wheel_radius
    with MecanumWorld() as w:  # the same step on the default floor barely slips
        w.set_wheel_goals(np.full(4, GEOM.max_wheel_speed))
        kin = drive_raw(w, 1.0)
        assert w.pose().x > 0.97 * kin


def drive_raw(w: MecanumWorld, duration: float) -> float:
    """Step ``duration`` s with the goals already set; return the kinematic forward travel (m)."""
    travel = 0.0
    for _ in range(round(duration / DT)):
        before = w.wheel_states().velocity
        w.step(DT)
        travel += DT * GEOM.wheel_radius * float(np.mean(0.5 * (before + w.wheel_states().velocity)))
    return travel


def test_friction_scale_at_runtime(world: MecanumWorld) -> None:
    world.set_friction_scale(0.1)
    world.set_wheel_goals(np.full(4, GEOM.max_wheel_speed))
    kin = drive_raw(world, 1.0)
    assert world.pose().x < 0.8 * kin
    with pytest.raises(ValueError):
        world.set_friction_scale(-1.0)


def test_torque_off_coasts_to_a_stop(world: MecanumWorld) -> None:
    drive(world, 0.3, 0.0, 0.0, 1.0)
    x_off = world.pose().x
    world.set_torque_enabled(False)
    world.step(0.2)
    states = world.wheel_states()
    assert np.all(states.current == 0.0)
    # Free wheels follow the rolling constraint (as of the last substep's start: one 2 ms lag).
    vx, vy, wz = world.body_velocity()
    np.testing.assert_allclose(states.velocity, body_to_wheel_speeds(vx, vy, wz, GEOM), atol=0.02)
    assert 0.1 < vx < 0.3
    world.step(2.0)
    x_stop = world.pose().x
    assert abs(world.body_velocity()[0]) < 1e-4
    # Rolling resistance C_rr·g decelerates: coast distance ≈ v²/(2·C_rr·g) ≈ 0.15 m.
    assert x_stop - x_off == pytest.approx(0.3**2 / (2 * 0.03 * 9.81), rel=0.1)
    world.step(1.0)
    assert world.pose().x == pytest.approx(x_stop, abs=1e-6)
    # Torque back on with zero goals: the robot holds still.
    world.set_wheel_goals(np.zeros(4))
    world.set_torque_enabled(True)
    world.step(0.5)
    assert world.pose().x == pytest.approx(x_stop, abs=1e-4)


def test_imu_at_rest(world: MecanumWorld) -> None:
    world.step(0.5)
    imu = world.imu()
    np.testing.assert_allclose(imu.linear_acceleration, [0.0, 0.0, 9.81], atol=1e-3)
    np.testing.assert_allclose(imu.angular_velocity, 0.0, atol=1e-6)
    np.testing.assert_allclose(imu.orientation_wxyz, [1.0, 0.0, 0.0, 0.0], atol=1e-5)


def test_imu_rates_and_acceleration_while_moving(world: MecanumWorld) -> None:
    world.set_wheel_goals(body_to_wheel_speeds(0.2, 0.0, 0.8, GEOM))
    world.step(0.05)
    assert world.imu().linear_acceleration[0] > 1.0  # speeding up forwards
    world.step(1.0)
    thetas, rates = [], []
    for _ in range(50):
        world.step(DT)
        thetas.append(world.pose().theta)
        rates.append(world.imu().angular_velocity[2])
    dtheta = np.diff(np.unwrap(thetas)) / DT
    np.testing.assert_allclose(rates[1:], dtheta, rtol=0.01)
    assert np.mean(rates) == pytest.approx(0.8, rel=0.02)
    # Steady turn: centripetal v·ω to the left in the body frame, gravity on z.
    acc = world.imu().linear_acceleration
    assert acc[1] == pytest.approx(0.2 * 0.8, rel=0.05)
    assert acc[2] == pytest.approx(9.81, abs=1e-3)
    w, x, y, z = world.imu().orientation_wxyz
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(world.pose().theta)


def test_imu_noise_is_seeded() -> None:
    cfg = MecanumWorldConfig(imu_gyro_noise_std=0.01, imu_accel_noise_std=0.05, seed=7)
    samples = []
    for _ in range(2):
        with MecanumWorld(cfg) as w:
            w.step(0.1)
            samples.append(w.imu().linear_acceleration.copy())
    np.testing.assert_array_equal(samples[0], samples[1])
    assert not np.allclose(samples[0], [0.0, 0.0, 9.81], atol=1e-4)


def test_two_worlds_are_independent() -> None:
    with MecanumWorld() as solo:
        drive(solo, 0.3, 0.1, 0.2, 1.0)
        ref = solo.pose()
    with MecanumWorld() as a, MecanumWorld() as b:
        assert a.client_id != b.client_id
        a.set_wheel_goals(body_to_wheel_speeds(0.3, 0.1, 0.2, GEOM))
        for _ in range(100):
            a.step(DT)
            b.step(DT)
        assert a.pose() == ref
        pose_b = b.pose()
        assert (pose_b.x, pose_b.y, pose_b.theta) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_deterministic() -> None:
    results = []
    for _ in range(2):
        with MecanumWorld() as w:
            drive(w, 0.2, -0.1, 0.6, 1.0)
            w.set_wheel_goals(np.array([15.0, -15.0, 3.0, 0.0]))
            w.step(0.5)
            states = w.wheel_states()
            results.append((w.pose(), states.position.tolist(), states.current.tolist()))
    assert results[0] == results[1]


def test_set_pose_and_start_pose() -> None:
    with MecanumWorld(MecanumWorldConfig(start_pose=Pose2D(1.0, -2.0, 0.5))) as w:
        start = w.pose()
        assert (start.x, start.y, start.theta) == pytest.approx((1.0, -2.0, 0.5), abs=1e-9)
        drive(w, 0.3, 0.0, 0.0, 1.0)  # forward along the heading θ = 0.5
        pose = w.pose()
        assert math.atan2(pose.y + 2.0, pose.x - 1.0) == pytest.approx(0.5, abs=1e-3)
        w.set_pose(0.0, 0.0, math.pi)
        assert w.pose().theta == pytest.approx(math.pi)
        assert np.all(w.wheel_states().velocity == 0.0)
        assert w.body_velocity() == pytest.approx((0.0, 0.0, 0.0))


def test_step_carries_remainder(world: MecanumWorld) -> None:
    for _ in range(10):
        world.step(0.0005)  # a quarter substep each
    assert world.time == pytest.approx(0.004)
    world.step(0.0)
    with pytest.raises(ValueError):
        world.step(-0.1)


def test_goals_are_validated_and_clipped(world: MecanumWorld) -> None:
    with pytest.raises(ValueError):
        world.set_wheel_goals(np.zeros(3))
    world.set_wheel_goals(np.full(4, 100.0))
    world.step(1.0)
    np.testing.assert_allclose(world.wheel_states().velocity, GEOM.max_wheel_speed, rtol=1e-3)


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        MecanumWorldConfig(chassis_mass=0.0)
    with pytest.raises(ValueError):
        MecanumWorldConfig(friction_coefficient=-0.1)
    with pytest.raises(ValueError, match="too stiff"):
        MecanumWorldConfig(traction_stiffness=5000.0)


def test_close_is_idempotent() -> None:
    w = MecanumWorld()
    w.close()
    w.close()
    assert w.client_id == -1
    with pytest.raises(RuntimeError):
        w.step(0.01)


def test_torque_limit_caps_current_and_acceleration() -> None:
    cfg = MecanumWorldConfig(motor_torque_limit=0.1)
    with MecanumWorld(cfg) as w:
        w.set_wheel_goals(np.full(4, GEOM.max_wheel_speed))
        w.step(0.05)
        states = w.wheel_states()
        np.testing.assert_allclose(states.current, 0.1 / cfg.torque_constant, rtol=1e-9)
        # (τ_max − load)/J < a_max: slower spin-up than the 100 rad/s² acceleration limit.
        assert np.all(states.velocity < 0.8 * cfg.max_wheel_acceleration * 0.05)
    default = MecanumWorldConfig()
    with MecanumWorld(default) as w:  # a gentle step stays below the limit, current > 0
        w.set_wheel_goals(np.full(4, 5.0))
        w.step(0.05)
        current = w.wheel_states().current
        assert np.all(current > 0.0)
        assert np.all(current < 0.5 * default.motor_torque_limit / default.torque_constant)
