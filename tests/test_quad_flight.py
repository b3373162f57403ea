"""The quadrotor's flight controller (sim_backends.quad.flight_control: known answers) and the
pybullet vehicle behind the VehiclePlant protocol (sim_backends.quad.pybullet_quad), alone and
flown by SimulatedAutopilot in lock-step SimClock time."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pybullet as p
import pytest
from pymavlink import mavutil

import sim_backends.quad  # noqa: F401  (sets MAVLINK20=1 before pymavlink is imported)
from core.clock import SimClock
from sim_backends.quad.autopilot import MODE_HOLD, MODE_LAND, MODE_OFFBOARD, AutopilotConfig, SimulatedAutopilot
from sim_backends.quad.flight_control import (
    ROTOR_SPIN,
    FlightControlGains,
    FlightController,
    QuadrotorParams,
    acceleration_command,
    allocation_matrix,
    body_rates_from_euler_rates,
    euler_rate_matrix,
    euler_rates_from_body_rates,
    mix,
    velocity_command,
)
from sim_backends.quad.point_mass import Setpoint, VehiclePlant
from sim_backends.quad.pybullet_quad import PybulletQuadConfig, PybulletQuadrotor
from sim_backends.quad.worlds import World, load_world

PARAMS = QuadrotorParams()
GAINS = FlightControlGains()
NAN = math.nan
ZERO = (0.0, 0.0, 0.0)
DT = 0.01  # s, one lock-step / sample


# ----------------------------------------------------------------------------- eq. 1
def test_eq1_matrix_is_identity_at_zero_attitude() -> None:
    assert np.allclose(euler_rate_matrix(0.0, 0.0), np.eye(3), atol=1e-15)
    assert body_rates_from_euler_rates(0.0, 0.0, (0.1, -0.2, 0.3)) == pytest.approx((0.1, -0.2, 0.3))


def test_eq1_hand_worked_case_at_roll_30_pitch_45() -> None:
    roll, pitch = math.radians(30.0), math.radians(45.0)
    # sφ = ½, cφ = √3/2, tθ = 1, cθ = √2/2
    s3, s2 = math.sqrt(3.0) / 2.0, math.sqrt(2.0)
    expected = np.array([[1.0, 0.5, s3], [0.0, s3, -0.5], [0.0, 0.5 * s2, s3 * s2]])
    w = euler_rate_matrix(roll, pitch)
    assert np.allclose(w, expected, atol=1e-12)
    # body rates (0.1, 0.2, 0.3) rad/s → φ̇ = 0.1 + 0.1 + 0.3·√3/2, θ̇ = 0.2·√3/2 − 0.15, ψ̇ = 0.2·√2/2 + 0.3·√6/2
    rates = (0.1, 0.2, 0.3)
    by_hand = (0.2 + 0.3 * s3, 0.2 * s3 - 0.15, 0.1 * s2 + 0.3 * s3 * s2)
    assert euler_rates_from_body_rates(roll, pitch, rates) == pytest.approx(by_hand, abs=1e-12)
    assert tuple(w @ np.array(rates)) == pytest.approx(by_hand, abs=1e-12)
    # the inverse used for the body-rate commands
    assert body_rates_from_euler_rates(roll, pitch, by_hand) == pytest.approx(rates, abs=1e-12)
    inv = np.array([body_rates_from_euler_rates(roll, pitch, tuple(col)) for col in np.eye(3)]).T
    assert np.allclose(inv @ w, np.eye(3), atol=1e-12)


# ----------------------------------------------------------------------------- controller known answers
def test_zero_error_gives_hover_thrust_on_every_rotor() -> None:
    out = FlightController().update(Setpoint.hold((1.0, 2.0, -1.0), 0.3), (1.0, 2.0, -1.0), ZERO, (0.0, 0.0, 0.3), ZERO)
    hover = PARAMS.mass * PARAMS.gravity / 4.0
    assert hover == pytest.approx(1.22625) and PARAMS.hover_thrust == pytest.approx(hover)
    assert out.rotor_thrusts == pytest.approx((hover,) * 4, abs=1e-12)
    assert out.torque == pytest.approx(ZERO, abs=1e-15) and out.attitude_sp == pytest.approx((0.0, 0.0, 0.3))


def test_pure_yaw_error_gives_the_drag_torque_pattern() -> None:
    err = 0.2  # rad, yaw right wanted
    out = FlightController().update(Setpoint.hold((0.0, 0.0, -1.0), err), (0.0, 0.0, -1.0), ZERO, ZERO, ZERO)
    t1, t2, t3, t4 = out.rotor_thrusts
    hover = PARAMS.hover_thrust
    # the yaw controller: ψ̇ = 3·0.2 = 0.6 rad/s = r at level; τ_z = I_z·12·0.6; ΔT = τ_z/(4·k_d)
    tau_z = PARAMS.inertia[2] * GAINS.rate[2] * GAINS.attitude[2] * err
    delta = tau_z / (4.0 * PARAMS.drag_torque_coefficient)
    assert out.rate_cmd == pytest.approx((0.0, 0.0, 0.6))
    assert out.torque == pytest.approx((0.0, 0.0, tau_z), abs=1e-15)
    # the counter-clockwise rotors (1, 2: positive reaction torque) speed up, the others slow down
    assert ROTOR_SPIN == (1, 1, -1, -1)
    assert (t1, t2) == pytest.approx((hover + delta,) * 2) and (t3, t4) == pytest.approx((hover - delta,) * 2)
    assert t1 + t2 + t3 + t4 == pytest.approx(PARAMS.mass * PARAMS.gravity)
    wrench = allocation_matrix(PARAMS) @ np.array(out.rotor_thrusts)
    assert wrench == pytest.approx([PARAMS.mass * PARAMS.gravity, 0.0, 0.0, tau_z], abs=1e-12)


def test_position_error_maps_to_roll_and_pitch_through_the_heading() -> None:
    ctl = FlightController()
    # 1 m east of the vehicle, facing north: roll right; the left rotors (2, 3) push harder
    out = ctl.update(Setpoint.hold((0.0, 1.0, -1.0), 0.0), (0.0, 0.0, -1.0), ZERO, ZERO, ZERO)
    roll_sp, pitch_sp, _ = out.attitude_sp
    assert roll_sp > 0.1 and pitch_sp == pytest.approx(0.0, abs=1e-12)
    t1, t2, t3, t4 = out.rotor_thrusts
    assert t2 == pytest.approx(t3) and t1 == pytest.approx(t4) and t2 > t1
    # facing east, the same error lies ahead: pitch nose down, front rotors (1, 3) slow down
    out = ctl.update(
        Setpoint.hold((0.0, 1.0, -1.0), math.pi / 2), (0.0, 0.0, -1.0), ZERO, (0.0, 0.0, math.pi / 2), ZERO
    )
    roll_sp, pitch_sp, _ = out.attitude_sp
    assert pitch_sp < -0.1 and roll_sp == pytest.approx(0.0, abs=1e-12)
    t1, t2, t3, t4 = out.rotor_thrusts
    assert t1 == pytest.approx(t3) and t2 == pytest.approx(t4) and t1 < t2
    # the tilt formula: a_fwd = g·tan(−θ); the controller's acceleration command is K_vel·K_pos·1 m, limited
    a = acceleration_command(velocity_command(Setpoint.hold((1.0, 0.0, 0.0)), ZERO, GAINS), ZERO, GAINS)
    assert a[0] == pytest.approx(min(GAINS.velocity_xy * GAINS.position_xy, GAINS.max_accel_xy))
    out = ctl.update(Setpoint.hold((1.0, 0.0, 0.0), 0.0), ZERO, ZERO, ZERO, ZERO)
    assert out.attitude_sp[1] == pytest.approx(-math.atan(a[0] / PARAMS.gravity))


def test_hand_worked_thrust_at_a_tilt() -> None:
    # holding altitude at roll 10°, pitch −20°: T = m·g/(cφ·cθ)
    att = (math.radians(10.0), math.radians(-20.0), 0.0)
    out = FlightController().update(
        Setpoint(position=(NAN, NAN, -1.0), velocity=(0.0, 0.0, 0.0)), (0, 0, -1.0), ZERO, att, ZERO
    )
    assert out.thrust == pytest.approx(PARAMS.mass * PARAMS.gravity / (math.cos(att[0]) * math.cos(att[1])))
    # level again wanted: the roll/pitch errors −10°, +20° become Euler rates 7·e, then W⁻¹
    assert out.euler_error == pytest.approx((-att[0], -att[1], 0.0))
    expected = body_rates_from_euler_rates(att[0], att[1], (-7.0 * att[0], -7.0 * att[1], 0.0))
    assert out.rate_cmd == pytest.approx(expected)


def test_velocity_command_per_axis_semantics_and_limits() -> None:
    sp = Setpoint(position=(1.0, NAN, NAN), velocity=(0.2, 0.5, -0.3))
    assert velocity_command(sp, ZERO, GAINS) == pytest.approx((GAINS.position_xy + 0.2, 0.5, -0.3))
    far = velocity_command(Setpoint.hold((30.0, 40.0, -50.0)), ZERO, GAINS)
    assert math.hypot(far[0], far[1]) == pytest.approx(GAINS.max_speed_xy) and far[0] / far[1] == pytest.approx(0.75)
    assert far[2] == pytest.approx(-GAINS.max_speed_up)
    assert velocity_command(Setpoint.hold((0.0, 0.0, -50.0)), ZERO, GAINS, max_speed_up=1.5)[2] == -1.5
    assert velocity_command(Setpoint.hold((0.0, 0.0, 9.0)), ZERO, GAINS)[2] == GAINS.max_speed_down


def test_mixer_inverts_the_allocation_and_sheds_yaw_first() -> None:
    a = allocation_matrix(PARAMS)
    rng = np.random.default_rng(1)
    for _ in range(20):
        wrench = (rng.uniform(4.0, 6.0), *rng.uniform(-0.02, 0.02, 2), rng.uniform(-0.005, 0.005))
        thrusts = mix(wrench[0], tuple(wrench[1:]), PARAMS)
        assert a @ np.array(thrusts) == pytest.approx(wrench, abs=1e-12)
    # a yaw torque far beyond reach: roll and pitch are kept, every rotor within [0, T_max]
    thrusts = mix(4.9, (0.01, -0.01, 1.0), PARAMS)
    assert all(0.0 <= t <= PARAMS.max_rotor_thrust for t in thrusts)
    wrench = a @ np.array(thrusts)
    assert wrench[:3] == pytest.approx([4.9, 0.01, -0.01], abs=1e-12) and 0.0 < wrench[3] < 1.0


def test_configuration_is_frozen_and_validated() -> None:
    with pytest.raises(AttributeError):
        GAINS.position_xy = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="mass"):
        QuadrotorParams(mass=0.0)
    with pytest.raises(ValueError, match="margin"):
        QuadrotorParams(max_rotor_thrust=1.4)
    with pytest.raises(ValueError, match="twice"):
        FlightControlGains(attitude=(7.0, 7.0, 3.0), rate=(10.0, 30.0, 12.0))
    with pytest.raises(ValueError, match="max_tilt"):
        FlightControlGains(max_tilt=math.radians(70.0))
    with pytest.raises(ValueError, match="whole number"):
        PybulletQuadConfig(physics_dt=1.0 / 240.0, control_rate_hz=250.0)
    with pytest.raises(ValueError, match="altitude_source"):
        PybulletQuadConfig(altitude_source="baro")
    with pytest.raises(ValueError, match="initial_position"):
        PybulletQuadConfig(initial_position=(0.0, 0.0, 0.5))
    assert PybulletQuadConfig().control_decimation == 2


# ----------------------------------------------------------------------------- the vehicle
@pytest.fixture
def quad() -> Iterator[PybulletQuadrotor]:
    with PybulletQuadrotor() as q:
        yield q


@pytest.fixture
def room() -> Iterator[World]:
    cid = p.connect(p.DIRECT)
    try:
        yield load_world(cid, "room")
    finally:
        p.disconnect(cid)


def record(q: PybulletQuadrotor, seconds: float, what: Callable[[PybulletQuadrotor], float]) -> np.ndarray:
    """Step ``seconds`` in DT steps; ``what(q)`` after each step."""
    out = []
    for _ in range(round(seconds / DT)):
        q.step(DT)
        out.append(what(q))
    return np.array(out)


def hover(q: PybulletQuadrotor, height: float = 1.0) -> None:
    q.set_armed(True)
    q.takeoff(height, 1.5)
    q.step(5.0)


def step_figures(error: np.ndarray, band: float) -> tuple[float, float]:
    """(settling time s: the last sample outside ±band, overshoot: the largest excursion past the
    target in the step's direction, m) of an error signal that starts at −1 and goes to 0."""
    outside = np.nonzero(np.abs(error) > band)[0]
    settle = (outside[-1] + 1) * DT if outside.size else 0.0
    return float(settle), float(max(error.max(), 0.0))


def test_is_a_vehicle_plant_starting_landed(quad: PybulletQuadrotor) -> None:
    assert isinstance(quad, VehiclePlant)
    st = quad.state()
    assert st.landed and not st.collision and st.position == pytest.approx(ZERO, abs=1e-9)
    assert st.height_above_floor == pytest.approx(0.0, abs=1e-9) and st.time == 0.0
    quad.step(1.0)  # disarmed: stays put
    assert quad.state().landed and quad.state().position == pytest.approx(ZERO, abs=1e-3)


def test_hovers_at_one_metre_for_five_seconds_after_takeoff(quad: PybulletQuadrotor) -> None:
    hover(quad)
    heights = record(quad, 5.0, lambda q: q.state().height_above_floor)
    drift = record(quad, 0.01, lambda q: math.hypot(*q.state().position[:2]))
    assert np.all(np.abs(heights - 1.0) <= 0.05), (heights.min(), heights.max())
    assert drift[-1] < 0.01
    st = quad.state()
    assert st.position[2] == pytest.approx(-1.0, abs=0.01) and not st.landed and not st.collision
    assert sum(quad.rotor_thrusts) == pytest.approx(PARAMS.mass * PARAMS.gravity, rel=0.01)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_one_metre_position_step_settles_within_three_seconds(quad: PybulletQuadrotor, axis: int) -> None:
    hover(quad)
    target = [0.0, 0.0, -1.0]
    target[axis] += -1.0 if axis == 2 else 1.0  # z: one metre up
    sign = -1.0 if axis == 2 else 1.0
    quad.set_setpoint(Setpoint.hold((target[0], target[1], target[2]), 0.0))
    pos = record(quad, 5.0, lambda q: q.state().position[axis])
    error = sign * (pos - target[axis])
    settle, overshoot = step_figures(error, 0.05)
    # measured: x, y 1.13 s / 0.0 %, z 1.28 s / 0.3 % (docs/quad_sim.md)
    assert settle <= 3.0 and overshoot <= 0.10, (settle, overshoot)
    assert abs(error[-1]) < 0.01 and not quad.state().collision


def test_yaw_step_of_ninety_degrees(quad: PybulletQuadrotor) -> None:
    hover(quad)
    quad.set_setpoint(Setpoint.hold((0.0, 0.0, -1.0), math.pi / 2))
    yaw = record(quad, 4.0, lambda q: q.state().attitude[2])
    error = yaw - math.pi / 2
    settle, overshoot = step_figures(error, math.radians(2.0))
    assert settle <= 3.0 and overshoot <= math.radians(5.0), (settle, overshoot)
    st = quad.state()
    assert math.dist(st.position, (0.0, 0.0, -1.0)) < 0.02
    # facing east: the body x axis points along pybullet's +X (ENU east)
    _, orn = p.getBasePositionAndOrientation(quad.body_id, physicsClientId=quad.client_id)
    m = p.getMatrixFromQuaternion(orn)
    assert (m[0], m[3], m[6]) == pytest.approx((1.0, 0.0, 0.0), abs=0.01)


def test_frames_velocity_setpoints_and_attitude_signs(quad: PybulletQuadrotor) -> None:
    hover(quad)
    quad.set_setpoint(Setpoint(position=(NAN, NAN, -1.0), velocity=(0.0, 1.0, 0.0), yaw=0.0))  # east
    rolls = record(quad, 0.3, lambda q: q.state().attitude[0])
    assert rolls.max() > 0.1  # roll right to go east facing north
    quad.step(2.5)
    st = quad.state()
    assert st.velocity == pytest.approx((0.0, 1.0, 0.0), abs=0.03) and st.position[1] > 2.0
    pos, _ = p.getBasePositionAndOrientation(quad.body_id, physicsClientId=quad.client_id)
    assert pos[0] == pytest.approx(st.position[1]) and pos[1] == pytest.approx(st.position[0])  # ENU X = east
    quad.set_setpoint(Setpoint(position=(NAN, NAN, -1.0), velocity=(1.0, 0.0, 0.0), yaw=0.0))  # north
    pitches = record(quad, 0.3, lambda q: q.state().attitude[1])
    assert pitches.min() < -0.1  # nose down to accelerate forward
    # yaw rate: 0.5 rad/s flown, then the heading is held where it is
    quad.set_setpoint(Setpoint(position=(NAN, NAN, -1.0), velocity=ZERO, yaw_rate=0.5))
    quad.step(2.0)
    assert quad.state().angular_velocity[2] == pytest.approx(0.5, abs=0.05)
    quad.set_setpoint(Setpoint(position=(NAN, NAN, -1.0), velocity=ZERO))
    yaw0 = quad.state().attitude[2]
    quad.step(2.0)
    assert quad.state().attitude[2] == pytest.approx(yaw0, abs=0.03)


def test_landing_ends_landed_and_disarmable(quad: PybulletQuadrotor) -> None:
    hover(quad)
    quad.land(0.7)
    landed_at = None
    for i in range(400):
        quad.step(DT)
        if quad.state().landed:
            landed_at = (i + 1) * DT
            break
    assert landed_at is not None and 1.2 < landed_at < 2.5  # 1 m at 0.7 m/s
    quad.set_armed(False)
    quad.step(1.0)
    st = quad.state()
    assert st.landed and not st.collision and st.position[2] == pytest.approx(0.0, abs=0.005)
    assert quad.rotor_thrusts == pytest.approx((0.0,) * 4, abs=1e-9)


def test_disarmed_in_the_air_falls_and_crashes(quad: PybulletQuadrotor) -> None:
    hover(quad, 1.5)
    quad.set_armed(False)
    quad.step(1.5)
    st = quad.state()
    assert st.collision and st.landed and quad.collision_log[0][1] == quad.floor_id
    quad.reset()
    assert not quad.state().collision and quad.collisions == 0


def test_flying_into_a_wall_of_the_room_is_a_collision(room: World) -> None:
    q = PybulletQuadrotor(world=room)
    assert q.state().position == pytest.approx(room.start, abs=1e-9)
    hover(q)
    assert not q.state().collision
    q.set_setpoint(Setpoint(position=(NAN, -2.0, -1.0), velocity=(0.0, 0.0, 0.0), yaw=0.0))  # clear of the pillar
    q.step(2.0)
    q.set_setpoint(Setpoint(position=(NAN, -2.0, -1.0), velocity=(1.0, 0.0, 0.0), yaw=0.0))  # north wall at x = 3 m
    hit_at = None
    for i in range(800):
        q.step(DT)
        if q.state().collision:
            hit_at = i
            break
    assert hit_at is not None
    _, body = q.collision_log[0]
    assert body in room.obstacles and body != room.floor
    assert q.state().position[0] == pytest.approx(3.0 - 0.16, abs=0.05)


def test_range_sensor_reads_height_above_floor_and_crate(room: World) -> None:
    q = PybulletQuadrotor(world=room)
    hover(q, 1.2)
    r = q.range_reading()
    assert r.body == room.floor and r.height == pytest.approx(1.2, abs=0.01) and r.range == pytest.approx(1.2, abs=0.01)
    # over the 0.5 m crate centred at (1.2, −1.8): the reading drops by its height
    q.set_setpoint(Setpoint.hold((-2.2, -1.8, -1.2), 0.0))
    q.step(3.0)
    q.set_setpoint(Setpoint.hold((1.2, -1.8, -1.2), 0.0))
    q.step(4.0)
    r = q.range_reading()
    assert r.body in room.obstacles and r.height == pytest.approx(0.7, abs=0.01)
    assert q.state().height_above_floor == pytest.approx(0.7, abs=0.01) and not q.state().collision
    q.close()
    # constant height above what is below (the ultrasonic hold): the vehicle climbs over the crate
    q = PybulletQuadrotor(PybulletQuadConfig(altitude_source="range", range_noise_std=0.005, seed=3), world=room)
    hover(q, 1.2)
    q.set_setpoint(Setpoint.hold((-2.2, -1.8, -1.2), 0.0))
    q.step(3.0)
    q.set_setpoint(Setpoint.hold((1.2, -1.8, -1.2), 0.0))
    q.step(4.0)
    st = q.state()
    assert st.position[2] == pytest.approx(-1.7, abs=0.03) and st.height_above_floor == pytest.approx(1.2, abs=0.03)
    assert not st.collision
    q.close()


# ----------------------------------------------------------------------------- with the autopilot
class Rig:
    """SimulatedAutopilot (``udpout``) flying a PybulletQuadrotor and a ground-station side
    (``udpin`` on a free port) on loopback, in lock-step SimClock time (the test_sim_autopilot
    pattern)."""

    def __init__(self) -> None:
        self.clock = SimClock()
        self.plant = PybulletQuadrotor()
        self.clock.add_listener(lambda t0, t1: self.plant.step(t1 - t0))
        self.gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        port = self.gcs.port.getsockname()[1]
        self.ap = SimulatedAutopilot(self.plant, f"udpout:127.0.0.1:{port}", AutopilotConfig(), clock=self.clock)
        self.inbox: list[tuple[float, Any]] = []
        self.tick()

    def close(self) -> None:
        self.ap.close()
        self.gcs.close()
        self.plant.close()

    @property
    def now(self) -> float:
        return self.clock.now()

    def tick(self) -> None:
        self.ap.step()
        while (msg := self.gcs.recv_msg()) is not None:
            if msg.get_type() != "BAD_DATA":
                self.inbox.append((self.now, msg))

    def run(self, seconds: float, each: Callable[[Rig], None] | None = None) -> None:
        for _ in range(round(seconds / DT)):
            self.clock.advance(DT)
            if each is not None:
                each(self)
            self.tick()

    def of(self, kind: str) -> list[Any]:
        return [m for _, m in self.inbox if m.get_type() == kind]

    def last(self, kind: str) -> Any:
        found = self.of(kind)
        assert found, f"no {kind} received"
        return found[-1]

    def command(self, command: int, *params: float) -> Any:
        p7 = [*params, *([NAN] * (7 - len(params)))]
        mark = len(self.inbox)
        self.gcs.mav.command_long_send(1, 1, command, 0, *p7)
        self.tick()
        acks = [m for _, m in self.inbox[mark:] if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        return acks[0]

    def send_setpoint(self, position: tuple[float, float, float], yaw: float = 0.0) -> None:
        self.gcs.mav.set_position_target_local_ned_send(
            int(self.now * 1e3), 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 2552, *position, *ZERO, *ZERO, yaw, 0.0
        )


def test_autopilot_flies_the_pybullet_vehicle_unchanged() -> None:
    m: Any = mavutil.mavlink
    rig = Rig()
    try:
        rig.run(AutopilotConfig().estimator_warmup_s + 0.1)
        assert rig.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
        assert rig.command(m.MAV_CMD_NAV_TAKEOFF).result == m.MAV_RESULT_ACCEPTED  # all NaN: MIS_TAKEOFF_ALT
        rig.run(5.0)
        alt = rig.ap.params["MIS_TAKEOFF_ALT"]
        assert rig.ap.mode == MODE_HOLD and rig.ap.mode_log[-1].reason == "takeoff complete"
        heights: list[float] = []
        rig.run(3.0, lambda r: heights.append(r.plant.state().height_above_floor))
        assert max(abs(h - alt) for h in heights) <= 0.05
        assert rig.last("LOCAL_POSITION_NED").z == pytest.approx(-alt, abs=0.05)
        assert rig.last("DISTANCE_SENSOR").current_distance == pytest.approx(100 * alt, abs=5)
        assert rig.last("EXTENDED_SYS_STATE").landed_state == m.MAV_LANDED_STATE_IN_AIR
        assert max(-msg.z for msg in rig.of("LOCAL_POSITION_NED")) < alt + 0.1
        # offboard position setpoints at 20 Hz
        target = (1.0, 0.5, -1.2)

        def stream(r: Rig) -> None:
            if round(r.now / DT) % 5 == 0:
                r.send_setpoint(target, 0.5)

        rig.send_setpoint(target, 0.5)
        rig.tick()
        assert rig.command(m.MAV_CMD_DO_SET_MODE, 129, MODE_OFFBOARD.main, MODE_OFFBOARD.sub).result == 0
        rig.run(4.0, stream)
        lp = rig.last("LOCAL_POSITION_NED")
        assert (lp.x, lp.y, lp.z) == pytest.approx(target, abs=0.05)
        assert rig.last("ATTITUDE").yaw == pytest.approx(0.5, abs=0.03)
        # land, then auto-disarm COM_DISARM_LAND after touchdown
        assert rig.command(m.MAV_CMD_NAV_LAND).result == m.MAV_RESULT_ACCEPTED and rig.ap.mode == MODE_LAND
        rig.run(6.0)
        assert not rig.ap.armed and rig.ap.arm_log[-1].reason == "auto-disarm: landed"
        assert rig.last("EXTENDED_SYS_STATE").landed_state == m.MAV_LANDED_STATE_ON_GROUND
        assert not rig.plant.state().collision
    finally:
        rig.close()
