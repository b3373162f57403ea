"""Tests of the pybullet spherical-robot world (sim_backends.sphere_world)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from core.clock import SimClock
from drivers.canmotor import protocol
from onboard.control.sphere_fuzzy import BalanceFuzzyConfig, SphereFuzzyController
from onboard.control.two_wheel import TwoWheelGeometry, body_to_wheel_rev_s
from sim_backends.canmotor import ControllerConfig, MotorPlant, SimulatedMotorController
from sim_backends.plant import Pose2D
from sim_backends.sphere_world import (
    FanConfig,
    SphereWorld,
    SphereWorldConfig,
    WheelMotorConfig,
    WheelSide,
)

DT = 0.01  # s, the control period of the onboard loop (100 Hz)
CFG = SphereWorldConfig()
GEOM = TwoWheelGeometry(wheel_separation=CFG.wheel_separation, wheel_radius=CFG.wheel_radius)


def expected_speed(mean_rev_s: float, cfg: SphereWorldConfig = CFG) -> float:
    """Steady ball speed (m/s) of the pendulum model: wheels' mean rim speed × R/h."""
    return cfg.speed_ratio * cfg.wheel_radius * 2.0 * math.pi * mean_rev_s


@pytest.fixture
def world() -> Iterator[SphereWorld]:
    with SphereWorld() as w:
        yield w


@pytest.fixture
def fan_world() -> Iterator[SphereWorld]:
    with SphereWorld(SphereWorldConfig(fan=FanConfig())) as w:
        yield w


def run(w: SphereWorld, duration: float) -> None:
    for _ in range(round(duration / DT)):
        w.step(DT)


# --------------------------------------------------------------------------- model as specified
def test_masses_inertia_dimensions(world: SphereWorld) -> None:
    cfg = world.config
    assert (cfg.shell_radius, cfg.shell_mass, cfg.shell_thickness) == (0.20, 0.5, 0.008)
    assert cfg.body_size == (0.225, 0.20, 0.321) and cfg.body_mass == 1.0
    assert cfg.weight_mass == 4.0 and cfg.weight_size[2] == 0.025
    assert (cfg.wheel_radius, cfg.wheel_width, cfg.wheel_mass, cfg.wheel_separation) == (0.10, 0.025, 0.2, 0.20)
    assert cfg.car_mass == pytest.approx(5.4)
    assert cfg.total_mass == pytest.approx(5.9)
    assert SphereWorldConfig(fan=FanConfig()).total_mass == pytest.approx(6.4)
    assert cfg.shell_inertia == pytest.approx(2.0 / 3.0 * 0.5 * 0.2**2)
    # The geometry of the drive: contact lever h, axle depth, speed ratio R/h.
    h = math.sqrt(0.192**2 - 0.1**2)
    assert cfg.contact_lever == pytest.approx(h)
    assert cfg.axle_depth == pytest.approx(h - 0.1)
    assert cfg.speed_ratio == pytest.approx(0.2 / h)
    assert 0.10 < cfg.car_com_depth < 0.13  # the 4 kg weight keeps the centre of gravity low
    # What pybullet holds.
    cid, body = world.client_id, world.body_id
    base = p.getDynamicsInfo(body, -1, physicsClientId=cid)
    shell = p.getDynamicsInfo(body, world.shell_link, physicsClientId=cid)
    assert base[0] == pytest.approx(5.4)
    np.testing.assert_allclose(base[2], cfg.car_inertia, rtol=1e-9)
    assert shell[0] == pytest.approx(0.5)
    np.testing.assert_allclose(shell[2], [cfg.shell_inertia] * 3, rtol=1e-9)
    shape = p.getCollisionShapeData(body, world.shell_link, physicsClientId=cid)
    assert len(shape) == 1 and shape[0][2] == p.GEOM_SPHERE and shape[0][3][0] == pytest.approx(0.2)
    assert p.getCollisionShapeData(body, -1, physicsClientId=cid) == ()  # nothing inside collides
    pos = world.ball_state().position
    np.testing.assert_allclose(pos, [0.0, 0.0, 0.2], atol=1e-4)
    assert world.fan_tilt() is None and world.fan_link is None


def test_car_inertia_by_parallel_axes() -> None:
    parts = CFG.car_parts()
    assert [name for name, *_ in parts] == ["body", "weight", "left_wheel", "right_wheel"]
    com = sum(m * c for _, m, c, _ in parts) / CFG.car_mass
    np.testing.assert_allclose(com, [0.0, 0.0, -CFG.car_com_depth], atol=1e-12)
    iyy = sum(i[1] + m * ((c - com)[0] ** 2 + (c - com)[2] ** 2) for _, m, c, i in parts)
    assert CFG.car_inertia[1] == pytest.approx(iyy)
    wheel = dict((n, i) for n, _, _, i in parts)["left_wheel"]
    assert wheel[1] == pytest.approx(0.5 * 0.2 * 0.1**2)


def test_fan_model(fan_world: SphereWorld) -> None:
    cid, body, link = fan_world.client_id, fan_world.body_id, fan_world.fan_link
    assert link is not None
    info = p.getDynamicsInfo(body, link, physicsClientId=cid)
    assert info[0] == pytest.approx(0.5)
    np.testing.assert_allclose(info[3], [0.0, 0.0, 0.0762 / 2.0], atol=1e-9)  # centre above the hinge
    state = p.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=cid)
    assert state[4][2] == pytest.approx(0.2 + 0.2, abs=1e-4)  # hinge on top of the shell
    assert fan_world.fan_tilt() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "change",
    [
        {"shell_mass": 0.0},
        {"shell_radius": -0.2},
        {"shell_thickness": 0.3},
        {"wheel_separation": 0.5},
        {"wheel_radius": 0.17},
        {"weight_depth": 0.19},
        {"body_size": (0.2, 0.2)},
        {"rolling_resistance": -0.01},
        {"friction_coefficient": math.nan},
        {"motor": WheelMotorConfig(single_wheel_gain=5.0)},
        {"motor": "fast"},
        {"fan": 0.5},
    ],
)
def test_config_is_validated(change: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(CFG, **change)


def test_sub_configs_are_validated() -> None:
    with pytest.raises(ValueError):
        FanConfig(hinge_stiffness=0.1)  # cannot hold 0.5 kg upright
    with pytest.raises(ValueError):
        FanConfig(size=(0.18, 0.18, 0.0))
    with pytest.raises(ValueError):
        WheelMotorConfig(torque_limit=0.0)
    with pytest.raises(ValueError):
        WheelMotorConfig(speed_time_constant=-1.0)
    with pytest.raises(ValueError):
        WheelMotorConfig(min_torque_share=0.6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        CFG.shell_mass = 1.0  # type: ignore[misc]


# --------------------------------------------------------------------------- motion
@pytest.mark.parametrize("armed", [True, False])
def test_rest_stays_put(world: SphereWorld, armed: bool) -> None:
    if armed:
        world.set_wheel_speeds(0.0, 0.0)
    start = world.ball_state().position
    run(world, 2.0)
    end = world.ball_state()
    assert np.linalg.norm(end.position[:2] - start[:2]) < 1e-3
    assert abs(end.position[2] - start[2]) < 1e-3
    assert abs(end.heading) < 1e-6 and abs(end.car_pitch) < 1e-4


def test_rest_with_fan_stays_put(fan_world: SphereWorld) -> None:
    fan_world.set_wheel_speeds(0.0, 0.0)
    run(fan_world, 2.0)
    assert np.linalg.norm(fan_world.ball_state().position[:2]) < 1e-3
    assert abs(fan_world.fan_tilt() or 0.0) < 1e-4


def ramp(w: SphereWorld, left: float, right: float, duration: float = 2.0) -> None:
    """Ramp both wheel setpoints linearly from 0 to (left, right) rev/s over ``duration`` s."""
    steps = round(duration / DT)
    for k in range(1, steps + 1):
        w.set_wheel_speeds(left * k / steps, right * k / steps)
        w.step(DT)


def test_forward_speed_follows_the_wheels(world: SphereWorld) -> None:
    n = 0.6  # rev/s, both wheels
    ramp(world, n, n)
    run(world, 2.0)
    start, turns0 = world.ball_state(), world.wheel_state("left").position
    distance = 0.0
    for _ in range(500):
        before = world.ball_state().position
        world.step(DT)
        distance += float(np.linalg.norm(world.ball_state().position[:2] - before[:2]))
    end, turns1 = world.ball_state(), world.wheel_state("left").position
    # Rolling without slip: Δx = R·(Δβ + Δpitch), Δβ = (r_w/h)·2π·Δturns (the car swings, the sum holds).
    beta = CFG.wheel_radius / CFG.contact_lever * 2.0 * math.pi * (turns1 - turns0)
    dx = end.position[0] - start.position[0]
    assert dx == pytest.approx(CFG.shell_radius * (beta + end.car_pitch - start.car_pitch), abs=2e-3)
    # Mean speed ≈ (R/h)·r_w·ω̄; along the car's heading.
    assert distance / 5.0 == pytest.approx(expected_speed(n), rel=0.03)
    assert abs(end.position[1]) < 0.01 and abs(end.heading) < 0.01
    assert world.wheel_state("right").velocity == pytest.approx(n, rel=0.02)


def test_forward_along_any_heading() -> None:
    theta = 2.0
    with SphereWorld(dataclasses.replace(CFG, start_pose=Pose2D(1.0, -1.0, theta))) as w:
        w.set_wheel_speeds(0.5, 0.5)
        run(w, 3.0)
        pos = w.ball_state().position
        direction = math.atan2(pos[1] + 1.0, pos[0] - 1.0)
        assert math.hypot(pos[0] - 1.0, pos[1] + 1.0) > 1.0
        assert abs(direction - theta) < 0.005
        assert abs(w.heading() - theta) < 0.005


def test_reverse_rolls_back(world: SphereWorld) -> None:
    world.set_wheel_speeds(-0.5, -0.5)
    run(world, 4.0)
    state = world.ball_state()
    assert state.position[0] < -1.0
    assert abs(state.position[1]) < 0.01
    assert world.wheel_state(WheelSide.RIGHT).velocity == pytest.approx(-0.5, rel=0.05)


def test_spin_in_place_turns_at_eq2_rate(world: SphereWorld) -> None:
    omega = 1.0  # rad/s, counter-clockwise
    left, right = body_to_wheel_rev_s(0.0, omega, GEOM)
    world.set_wheel_speeds(left, right)
    run(world, 1.0)
    h0 = world.heading()
    run(world, 1.0)
    rate = math.remainder(world.heading() - h0, 2.0 * math.pi) / 1.0
    assert rate == pytest.approx(omega, rel=0.01)  # the floor's spinning friction holds the shell
    assert abs(world.ball_state().shell_angular_velocity[2]) < 1e-3
    assert np.linalg.norm(world.ball_state().position[:2]) < 2e-3
    # Without spinning friction the shell spins back and the car turns by the inertia ratio only.
    with SphereWorld(dataclasses.replace(CFG, spinning_friction=0.0)) as slippery:
        slippery.set_wheel_speeds(left, right)
        run(slippery, 2.0)
        assert abs(slippery.heading()) < 0.6 * omega * 2.0


def test_differential_speeds_steer_the_ball() -> None:
    headings = {}
    for name, (left, right) in {"left": (0.4, 0.6), "right": (0.6, 0.4)}.items():
        with SphereWorld() as w:
            w.set_wheel_speeds(left, right)
            run(w, 3.0)
            headings[name] = w.heading()
            pos = w.ball_state().position
            assert math.copysign(1.0, pos[1]) == (1.0 if name == "left" else -1.0)  # the path bends that way
    assert headings["left"] > 0.5
    assert headings["left"] == pytest.approx(-headings["right"], abs=1e-3)  # mirror images


def _fan_run(balance: BalanceFuzzyConfig | None, duration: float = 16.0) -> tuple[np.ndarray, np.ndarray]:
    """Ramp the reference speed to 0.3 m/s over 2 s and hold it, heading 0, through the onboard
    fuzzy controller (balance loop on the fan tilt when ``balance`` is given); fan tilts and car
    pitches (deg) every control period."""
    ctl = SphereFuzzyController(geometry=GEOM, balance=balance)
    tilts, pitches = [], []
    with SphereWorld(SphereWorldConfig(fan=FanConfig())) as w:
        for k in range(round(duration / DT)):
            phi = w.fan_tilt()
            assert phi is not None
            cmd = ctl.command(0.0, w.heading(), 0.3 * min(k * DT / 2.0, 1.0), fan_tilt=phi if balance else None)
            w.set_wheel_speeds(*(float(x) for x in cmd.wheel_speeds_rev_s))
            w.step(DT)
            tilts.append(w.fan_tilt())
            pitches.append(w.ball_state().car_pitch)
    return np.degrees(tilts), np.degrees(pitches)


def test_fan_tilts_backward_when_accelerating_and_settles() -> None:
    # Steady lean: the pendulum's moment about the centre holds the rolling resistance C_rr·N·R.
    moment = CFG.car_mass * CFG.car_com_depth - 0.5 * (CFG.shell_radius + 0.0762 / 2.0)  # kg·m, fan above
    steady = math.degrees(math.asin(CFG.rolling_resistance * 6.4 * CFG.shell_radius / moment))
    tilt, pitch = _fan_run(None)
    np.testing.assert_allclose(tilt, -pitch, atol=0.5)  # the magnets keep it on the car's axis
    assert tilt[:100].max() > 3.0  # accelerating forward: the fan leans backward (φ > 0)
    swings = [np.ptp(tilt[i : i + 200]) for i in range(200, 1600, 200)]
    assert all(b < a for a, b in itertools.pairwise(swings))  # open loop: the swing dies out, slowly
    assert np.mean(tilt[-400:]) == pytest.approx(steady, abs=0.5)
    # The balance controller (docs' sign: φ > 0 → Δv_x < 0) damps the swing within seconds.
    tilt, _ = _fan_run(BalanceFuzzyConfig())
    assert tilt[:100].max() > 1.0
    assert np.ptp(tilt[600:]) < 0.3 and np.mean(tilt[-200:]) == pytest.approx(steady, abs=0.3)
    # The inverted response feeds the swing.
    tilt, _ = _fan_run(BalanceFuzzyConfig(singletons=(1.0, 0.0, -1.0)), duration=6.0)
    assert np.ptp(tilt[200:]) > 2.0 * swings[0]


def test_braking_tilts_the_fan_forward(fan_world: SphereWorld) -> None:
    ramp(fan_world, 0.5, 0.5)
    fan_world.set_wheel_speeds(0.0, 0.0)
    fan_world.step(0.2)
    assert math.degrees(fan_world.fan_tilt() or 0.0) < -3.0


def test_disarmed_wheels_coast(world: SphereWorld) -> None:
    world.set_wheel_speeds(0.6, 0.6)
    run(world, 4.0)
    v0 = world.ball_state().velocity[0]
    world.set_wheel_speeds(None, None)
    run(world, 2.0)
    v1 = world.ball_state().velocity[0]
    assert world.wheel_state("left").torque == 0.0 and world.wheel_state("left").setpoint is None
    assert 0.0 < v1 < v0  # rolling resistance slows it
    assert world.ball_state().position[0] > 2.0


# --------------------------------------------------------------------------- sensors
def test_imu_consistent_with_ground_truth(world: SphereWorld) -> None:
    imu = world.imu()
    np.testing.assert_allclose(imu.linear_acceleration, [0.0, 0.0, 9.81], atol=1e-9)
    np.testing.assert_allclose(imu.orientation_wxyz, [1.0, 0.0, 0.0, 0.0], atol=1e-9)
    world.set_wheel_speeds(0.3, 0.7)
    g = np.array([0.0, 0.0, world.config.gravity])
    for k in range(150):
        before, t0 = world.ball_state(), world.time
        world.step(DT)
        after = world.ball_state()
        imu = world.imu()
        w, x, y, z = imu.orientation_wxyz
        rot = np.array(p.getMatrixFromQuaternion((x, y, z, w))).reshape(3, 3)
        accel_truth = (after.velocity - before.velocity) / (world.time - t0)
        np.testing.assert_allclose(rot @ imu.linear_acceleration - g, accel_truth, atol=1e-6)
        _, ang = p.getBaseVelocity(world.body_id, physicsClientId=world.client_id)
        np.testing.assert_allclose(rot @ imu.angular_velocity, ang, atol=1e-9)
        assert math.atan2(rot[1, 0], rot[0, 0]) == pytest.approx(after.heading, abs=1e-9)
        assert after.heading == world.heading() == world.pose().theta
        if k > 50:
            assert imu.angular_velocity[2] > 0.3  # a left turn: counter-clockwise yaw rate
    assert world.pose().x == after.position[0]


def test_imu_noise_is_seeded() -> None:
    cfg = dataclasses.replace(CFG, imu_gyro_noise_std=0.01, imu_accel_noise_std=0.1, seed=7)
    samples = []
    for _ in range(2):
        with SphereWorld(cfg) as w:
            w.step(DT)
            samples.append(w.imu())
    np.testing.assert_array_equal(samples[0].angular_velocity, samples[1].angular_velocity)
    assert np.any(samples[0].angular_velocity != 0.0)


# --------------------------------------------------------------------------- motor interface
def test_wheel_plants_follow_a_velocity_setpoint(world: SphereWorld) -> None:
    left, right = world.wheel_plant("left"), world.wheel_plant(WheelSide.RIGHT)
    assert isinstance(left, MotorPlant) and isinstance(right, MotorPlant)
    left.set_velocity_setpoint(0.5)
    right.set_velocity_setpoint(0.5)
    before = left.measure()
    left.advance(1.0)  # the world integrates, not the plant
    assert left.measure() == before
    run(world, 3.0)
    m0 = left.measure()
    vel = []
    for _ in range(100):
        world.step(DT)
        vel.append((left.measure().velocity, right.measure().velocity))
    m1 = left.measure()
    np.testing.assert_allclose(np.mean(vel, axis=0), [0.5, 0.5], rtol=0.01)
    assert m1.position - m0.position == pytest.approx(0.5, rel=0.02)  # rev in 1 s
    assert abs(m1.torque) < world.config.motor.torque_limit
    # Clamped to the motor's speed limit; None disarms (no torque).
    left.set_velocity_setpoint(99.0)
    assert world.wheel_state("left").setpoint == world.config.motor.max_speed
    left.set_velocity_setpoint(None)
    world.step(DT)
    assert left.measure().torque == 0.0
    with pytest.raises(ValueError):
        left.set_velocity_setpoint(math.nan)
    with pytest.raises(ValueError):
        world.wheel_plant("middle")


def test_torque_limit_holds(world: SphereWorld) -> None:
    motor = world.config.motor
    world.set_wheel_speeds(3.0, 3.0)  # a step: the servo saturates
    for _ in range(20):
        world.step(DT)
        for side in WheelSide:
            assert abs(world.wheel_state(side).torque) <= motor.torque_limit + 1e-9
    assert world.wheel_state("left").torque >= (1.0 - motor.min_torque_share) * motor.torque_limit - 1e-9
    world.set_wheel_speeds(3.0, -3.0)  # turning hard: the budget moves to the difference
    for _ in range(20):
        world.step(DT)
        for side in WheelSide:
            assert abs(world.wheel_state(side).torque) <= motor.torque_limit + 1e-9
    left, right = world.wheel_state("left"), world.wheel_state("right")
    assert right.torque == pytest.approx(-motor.torque_limit) and left.velocity > right.velocity


def test_one_motor_disarmed(world: SphereWorld) -> None:
    ramp(world, 0.5, 0.5)
    world.set_wheel_setpoint(WheelSide.LEFT, None)  # e.g. its watchdog expired
    run(world, 1.0)
    left, right = world.wheel_state("left"), world.wheel_state("right")
    assert left.torque == 0.0 and left.setpoint is None
    assert right.velocity == pytest.approx(0.5, abs=0.1)  # the other keeps its loop
    world.set_wheel_setpoint("left", 0.5)  # re-armed: the servo takes over again
    run(world, 3.0)
    assert world.wheel_state("left").velocity == pytest.approx(0.5, abs=0.02)


def test_driven_by_simulated_can_motor_controllers(world: SphereWorld) -> None:
    """Two CANSimple nodes (0 left, 1 right) in lock step with the world, driven by real frames."""
    clock = SimClock()
    nodes = {
        node: SimulatedMotorController(ControllerConfig(node_id=node), plant=world.wheel_plant(side), clock=clock)
        for node, side in ((0, "left"), (1, "right"))
    }
    for node, ctl in nodes.items():
        ctl.handle_frame(protocol.to_message(node, "Set_Axis_State", Axis_Requested_State=8), clock.now())
    encoder: dict[int, tuple[float, float]] = {}
    for k in range(300):
        if k % 10 == 0:  # 10 Hz velocity stream feeds the watchdogs
            for node, ctl in nodes.items():
                ctl.handle_frame(
                    protocol.to_message(node, "Set_Input_Vel", Input_Vel=0.5, Input_Torque_FF=0.0), clock.now()
                )
        world.step(DT)
        clock.advance(DT)
        for node, ctl in nodes.items():
            for msg in ctl.update(clock.now()):
                frame = protocol.from_message(msg)
                if frame.name == "Get_Encoder_Estimates":
                    encoder[node] = (float(frame.signals["Pos_Estimate"]), float(frame.signals["Vel_Estimate"]))
    assert all(ctl.axis_state == protocol.AxisState.CLOSED_LOOP_CONTROL for ctl in nodes.values())
    for node in nodes:
        assert encoder[node][1] == pytest.approx(0.5, rel=0.05)
        assert encoder[node][0] > 1.0
    assert world.ball_state().position[0] > 0.8


# --------------------------------------------------------------------------- time, pose, determinism
def test_fixed_step_and_remainder(world: SphereWorld) -> None:
    h = world.config.physics_dt
    world.step(0.6 * h)
    assert world.time == 0.0
    world.step(0.6 * h)
    assert world.time == pytest.approx(h)
    world.step(1.0)
    assert world.time == pytest.approx(h + 1.0, abs=h)
    with pytest.raises(ValueError):
        world.step(-1.0)


def test_set_pose(world: SphereWorld) -> None:
    world.set_wheel_speeds(0.5, 0.6)
    run(world, 1.0)
    wheel = world.wheel_state("left").position
    world.set_pose(1.0, 2.0, -1.0)
    state = world.ball_state()
    np.testing.assert_allclose(state.position, [1.0, 2.0, 0.2], atol=1e-9)
    np.testing.assert_allclose(state.velocity, 0.0, atol=1e-9)
    assert state.heading == pytest.approx(-1.0)
    world.step(DT)
    assert world.wheel_state("left").position == pytest.approx(wheel, abs=0.01)  # the encoder does not jump


def _trajectory(cfg: SphereWorldConfig) -> np.ndarray:
    rows = []
    with SphereWorld(cfg) as w:
        for k in range(300):
            t = k * DT
            w.set_wheel_speeds(0.8 * math.sin(t), 0.8 * math.sin(t) + 0.3 * math.cos(2.0 * t))
            w.step(DT)
            s = w.ball_state()
            rows.append(
                [
                    *s.position,
                    *s.velocity,
                    s.heading,
                    w.fan_tilt() or 0.0,
                    w.wheel_state("left").position,
                    *w.imu().linear_acceleration,
                ]
            )
    return np.array(rows)


def test_deterministic() -> None:
    cfg = SphereWorldConfig(fan=FanConfig())
    a, b = _trajectory(cfg), _trajectory(cfg)
    np.testing.assert_array_equal(a, b)
    assert np.ptp(a[:, 0]) > 0.2


def test_closed_world_refuses() -> None:
    w = SphereWorld()
    w.close()
    w.close()
    assert w.client_id == -1
    with pytest.raises(RuntimeError):
        w.step(DT)
    with pytest.raises(RuntimeError):
        w.ball_state()
