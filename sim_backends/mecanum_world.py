"""A pybullet world with one Mecanum robot: the physics behind a simulated OpenCR board.

The chassis is a pybullet box (mass, size from :class:`MecanumWorldConfig`; uniform-box inertia)
resting on a plane through four wheel-sized contact spheres at the wheel positions, with *zero*
friction between them: the contacts carry only the normal load (spheres slide on a plane without
the contact chatter of a sliding box face; the box clears the floor by ``ground_clearance``).
Traction comes from a force model instead of roller geometry. Each wheel i touches the ground at
p_i = (±L, ±l, 0) in the body frame and can only push along its force direction û_i
(perpendicular to the free-spinning bottom roller, 45° to the wheel axis). The X arrangement of
``onboard.control.mecanum`` follows from the rolling constraint

    (v_c,i − r·ω_i·x̂)·û_i = 0,   v_c,i = v_body + ω_z ẑ × p_i,

with û_FL = û_RR = (1, −1)/√2 and û_FR = û_RL = (1, 1)/√2 (body frame); solving it for ω_i gives
exactly r·ω = J⁺·[vx, vy, ωz]. The slip s_i = (v_c,i − r·ω_i·x̂)·û_i (m/s) produces the traction
force on the chassis

    F_i = −F_max · tanh(k·s_i / F_max) · û_i,   F_max = μ·(floor scale)·N_i,   N_i = m·g/4,

linear (stiffness k, N·s/m) for small slip and saturating at the friction cone, so hard
accelerations or a slippery floor give real slip. Every contact also gets an isotropic rolling
resistance C_rr·N_i against its contact velocity (viscous below ``rolling_speed_epsilon``), so a
coasting robot stops.

Motors: with torque on, each speed loop asks for ω̇ = clip((goal − ω)/τ, ±a_max) and supplies the
torque J·ω̇ + r·(F_i·x̂) it needs (inertia plus traction load), clipped to the torque limit; the
wheel then integrates ω̇ = (τ_m − r·F_i·x̂)/J and the current is τ_m / k_t. With torque off the
motors exert nothing and the wheels roll freely: ω_i follows the rolling constraint (zero slip,
no traction force), only rolling resistance acts.

``hold_in_place(True)`` pins the chassis where it stands, as an immovable obstacle would (a fixed
pybullet constraint to the world): the motors, the wheels and the traction model keep running, so the
wheels spin against the saturated traction force while the body does not move.

The planar model uses the yaw of the chassis only (it stays flat on the plane). Forces are
applied in ``WORLD_FRAME`` at the contact points every fixed physics substep, then
``stepSimulation``. Each world owns its own DIRECT client, so several worlds coexist in one
process; no GUI is ever opened.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np
import pybullet as p
from numpy.typing import NDArray

from onboard.control.mecanum import MecanumGeometry
from sim_backends.plant import ImuSample, Pose2D, WheelStates

__all__ = ["ROLLER_DIRECTIONS", "MecanumWorld", "MecanumWorldConfig"]

_S = math.sqrt(0.5)
#: Traction force directions û_i in the body frame (x, y), wheel order FL, FR, RL, RR.
ROLLER_DIRECTIONS: tuple[tuple[float, float], ...] = ((_S, -_S), (_S, _S), (_S, _S), (_S, -_S))


@dataclass(frozen=True)
class MecanumWorldConfig:
    """Physical and numerical parameters of a :class:`MecanumWorld`.

    Units: kg, m, s, rad, N, N·m, A. ``traction_stiffness`` is the slope of the traction force
    versus slip speed (N per m/s); ``rolling_resistance`` is a dimensionless coefficient C_rr.
    """

    geometry: MecanumGeometry = field(default_factory=MecanumGeometry)
    chassis_mass: float = 6.0  # kg, wheels included
    chassis_size: tuple[float, float, float] = (0.30, 0.26, 0.10)  # box length, width, height (m)
    ground_clearance: float = 0.01  # box underside above the floor (m)
    physics_dt: float = 1.0 / 500.0  # fixed physics substep (s)
    gravity: float = 9.81  # m/s²
    # Motor / drivetrain, per wheel (output side of the gearbox).
    wheel_inertia: float = 2.0e-3  # kg·m², wheel plus reflected rotor inertia
    speed_time_constant: float = 0.04  # s, first-order speed loop
    max_wheel_acceleration: float = 100.0  # rad/s², speed-loop acceleration limit
    motor_torque_limit: float = 1.5  # N·m
    torque_constant: float = 1.2  # N·m/A, output torque per motor current
    # Traction.
    traction_stiffness: float = 400.0  # N·s/m, force per slip speed at small slip
    friction_coefficient: float = 0.8  # μ, traction limit μ·N_i
    floor_friction_scale: float = 1.0  # multiplies μ (< 1: slippery floor)
    rolling_resistance: float = 0.03  # C_rr (dimensionless)
    rolling_speed_epsilon: float = 0.01  # m/s, viscous below this contact speed
    # IMU noise (standard deviations; 0 = noiseless) and the seed of its generator.
    imu_gyro_noise_std: float = 0.0  # rad/s
    imu_accel_noise_std: float = 0.0  # m/s²
    seed: int = 0
    start_pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        positive = (
            "chassis_mass", "physics_dt", "gravity", "wheel_inertia", "speed_time_constant",
            "max_wheel_acceleration", "motor_torque_limit", "torque_constant", "traction_stiffness",
            "rolling_speed_epsilon",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"MecanumWorldConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("ground_clearance", "friction_coefficient", "floor_friction_scale",
                     "rolling_resistance", "imu_gyro_noise_std", "imu_accel_noise_std"):  # fmt: skip
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"MecanumWorldConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if len(self.chassis_size) != 3 or not all(s > 0.0 for s in self.chassis_size):
            raise ValueError(f"MecanumWorldConfig.chassis_size needs three lengths > 0: {self.chassis_size}")
        rate = self.stiffest_rate()
        if self.physics_dt * rate >= 1.8:
            raise ValueError(
                f"traction_stiffness {self.traction_stiffness} N·s/m is too stiff for physics_dt "
                f"{self.physics_dt} s (dt·rate = {self.physics_dt * rate:.2f} ≥ 1.8)"
            )

    @property
    def yaw_inertia(self) -> float:
        """Chassis inertia about z of the uniform box (kg·m²)."""
        a, b, _ = self.chassis_size
        return self.chassis_mass * (a * a + b * b) / 12.0

    def stiffest_rate(self) -> float:
        """Fastest linear traction mode (1/s): translation 2k/m, yaw 2k(L+l)²/I_z, wheel r²k/(2J).

        The explicit force application is stable while ``physics_dt`` times this stays below 2.
        """
        g = self.geometry
        k = self.traction_stiffness
        return max(
            2.0 * k / self.chassis_mass,
            2.0 * k * g.lever**2 / self.yaw_inertia,
            g.wheel_radius**2 * k / (2.0 * self.wheel_inertia),
        )


def _yaw_of(quat_xyzw: tuple[float, ...]) -> float:
    """Yaw (rad, in [−π, π]) of a pybullet (x, y, z, w) quaternion."""
    x, y, z, w = quat_xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class MecanumWorld:
    """A :class:`~sim_backends.plant.MecanumPlant` on its own pybullet DIRECT client."""

    def __init__(self, config: MecanumWorldConfig | None = None) -> None:
        self.config = cfg = config if config is not None else MecanumWorldConfig()
        g = cfg.geometry
        self._h = cfg.physics_dt
        self._r = g.wheel_radius
        self._wheel_xy = (
            (g.half_length, g.half_width),
            (g.half_length, -g.half_width),
            (-g.half_length, g.half_width),
            (-g.half_length, -g.half_width),
        )
        self._normal = cfg.chassis_mass * cfg.gravity / 4.0
        self._rng = np.random.default_rng(cfg.seed)

        self._cid: int = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("pybullet could not open a DIRECT physics client")
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -cfg.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self._h, numSubSteps=0, numSolverIterations=10,
            deterministicOverlappingPairs=1, physicsClientId=cid,
        )  # fmt: skip
        plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        self._plane = p.createMultiBody(0.0, plane_shape, physicsClientId=cid)
        a, b, hz = (s / 2.0 for s in cfg.chassis_size)
        r = g.wheel_radius
        # Box centre (= centre of mass) height above the floor (m): wheel contacts below it.
        self._ride_height = cfg.ground_clearance + hz
        sphere_z = r - self._ride_height
        chassis_shape = p.createCollisionShapeArray(
            [p.GEOM_BOX] + [p.GEOM_SPHERE] * 4,
            radii=[0.0] + [r] * 4,
            halfExtents=[(a, b, hz)] + [(0.0, 0.0, 0.0)] * 4,
            collisionFramePositions=[(0.0, 0.0, 0.0)] + [(x, y, sphere_z) for x, y in self._wheel_xy],
            physicsClientId=cid,
        )
        self._body = p.createMultiBody(cfg.chassis_mass, chassis_shape, physicsClientId=cid)
        for body in (self._plane, self._body):
            p.changeDynamics(
                body, -1, lateralFriction=0.0, rollingFriction=0.0, spinningFriction=0.0,
                restitution=0.0, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid,
            )  # fmt: skip
        m = cfg.chassis_mass
        inertia = (m * (b * b + hz * hz) / 3.0, m * (a * a + hz * hz) / 3.0, cfg.yaw_inertia)
        p.changeDynamics(self._body, -1, localInertiaDiagonal=inertia, physicsClientId=cid)

        self._goal = [0.0] * 4
        self._omega = [0.0] * 4
        self._angle = [0.0] * 4
        self._current = [0.0] * 4
        self._torque_enabled = True
        self._friction_scale = cfg.floor_friction_scale
        self._steps = 0
        self._target_time = 0.0
        self._hold: int | None = None  # pybullet constraint id while the chassis is held
        self._imu = ImuSample(np.zeros(3), np.array([0.0, 0.0, cfg.gravity]), np.array([1.0, 0.0, 0.0, 0.0]))
        start = cfg.start_pose
        self.set_pose(start.x, start.y, start.theta)

    # -- lifetime ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self._cid >= 0:
            p.disconnect(physicsClientId=self._cid)
            self._cid = -1

    def __enter__(self) -> MecanumWorld:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: pybullet may already be gone
            self.close()

    @property
    def client_id(self) -> int:
        """This world's pybullet physics client id (−1 once closed)."""
        return self._cid

    @property
    def body_id(self) -> int:
        """pybullet body id of the chassis."""
        return self._body

    # -- MecanumPlant -----------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulated time (s) since the world was created."""
        return self._steps * self._h

    @property
    def torque_enabled(self) -> bool:
        """Whether the motors currently exert torque."""
        return self._torque_enabled

    def set_wheel_goals(self, wheel_speeds: NDArray[np.float64]) -> None:
        """Goal angular speed of each wheel (rad/s, FL, FR, RL, RR), clipped to ±max_wheel_speed."""
        goals = np.asarray(wheel_speeds, dtype=np.float64).reshape(-1)
        if goals.shape != (4,) or not np.all(np.isfinite(goals)):
            raise ValueError(f"need four finite wheel speeds, got {wheel_speeds!r}")
        limit = self.config.geometry.max_wheel_speed
        self._goal = [float(v) for v in np.clip(goals, -limit, limit)]

    def set_torque_enabled(self, enabled: bool) -> None:
        """Torque off: the motors exert nothing and the wheels roll freely."""
        self._torque_enabled = bool(enabled)

    def set_friction_scale(self, scale: float) -> None:
        """Scale the floor's traction limit μ (dimensionless, ≥ 0) from now on, e.g. a slippery patch."""
        if not scale >= 0.0:
            raise ValueError(f"friction scale must be >= 0, got {scale!r}")
        self._friction_scale = float(scale)

    @property
    def held(self) -> bool:
        """Whether the chassis is pinned in place (:meth:`hold_in_place`)."""
        return self._hold is not None

    def hold_in_place(self, held: bool) -> None:
        """Pin the chassis at its current pose (True) with a fixed constraint to the world, or free it
        (False). Wheels, motors and traction forces keep running; only the body cannot move."""
        self._check_open()
        cid = self._cid
        if held and self._hold is None:
            pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
            p.resetBaseVelocity(self._body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=cid)
            self._hold = p.createConstraint(
                self._body, -1, -1, -1, p.JOINT_FIXED, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), pos,
                childFrameOrientation=orn, physicsClientId=cid,
            )  # fmt: skip
            p.changeConstraint(self._hold, maxForce=1.0e5, physicsClientId=cid)
        elif not held and self._hold is not None:
            p.removeConstraint(self._hold, physicsClientId=cid)
            self._hold = None

    def step(self, dt: float) -> None:
        """Advance by ``dt`` s in fixed substeps of ``physics_dt``; a remainder carries over."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        self._check_open()
        self._target_time += dt
        n = math.floor(self._target_time / self._h + 1e-6) - self._steps
        if n <= 0:
            return
        lin0, _ = p.getBaseVelocity(self._body, physicsClientId=self._cid)
        for _ in range(n):
            self._substep()
        self._steps += n
        self._update_imu(lin0, n * self._h)

    def wheel_states(self) -> WheelStates:
        """Wheel angles (rad, unwrapped), speeds (rad/s) and motor currents (A), FL, FR, RL, RR."""
        return WheelStates(
            position=np.array(self._angle, dtype=np.float64),
            velocity=np.array(self._omega, dtype=np.float64),
            current=np.array(self._current, dtype=np.float64),
        )

    def imu(self) -> ImuSample:
        """The IMU sample of the last step: body rates (rad/s), specific force (m/s²), attitude."""
        return self._imu

    def pose(self) -> Pose2D:
        """Ground-truth planar pose of the chassis from the physics (m, m, rad in (−π, π])."""
        self._check_open()
        pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        theta = _yaw_of(orn)
        if theta <= -math.pi:
            theta = math.pi
        return Pose2D(float(pos[0]), float(pos[1]), theta)

    def body_velocity(self) -> tuple[float, float, float]:
        """Ground-truth body-frame velocity (vx, vy in m/s, ωz in rad/s)."""
        self._check_open()
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        lin, ang = p.getBaseVelocity(self._body, physicsClientId=self._cid)
        yaw = _yaw_of(orn)
        c, s = math.cos(yaw), math.sin(yaw)
        return (c * lin[0] + s * lin[1], -s * lin[0] + c * lin[1], float(ang[2]))

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Place the robot at rest at (x, y) m, yaw θ rad; wheels stop, goals and torque state stay."""
        self._check_open()
        quat = p.getQuaternionFromEuler((0.0, 0.0, theta))
        cid = self._cid
        p.resetBasePositionAndOrientation(self._body, (x, y, self._ride_height), quat, physicsClientId=cid)
        p.resetBaseVelocity(self._body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self._cid)
        self._omega = [0.0] * 4
        self._current = [0.0] * 4
        wxyz = np.array([quat[3], quat[0], quat[1], quat[2]], dtype=np.float64)
        self._imu = ImuSample(np.zeros(3), np.array([0.0, 0.0, self.config.gravity]), wxyz)

    # -- internals --------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._cid < 0:
            raise RuntimeError("MecanumWorld is closed")

    def _substep(self) -> None:
        """One physics substep: wheel/motor model, traction forces, ``stepSimulation``."""
        cfg = self.config
        cid, body, h, r = self._cid, self._body, self._h, self._r
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        yaw = _yaw_of(orn)
        c, s = math.cos(yaw), math.sin(yaw)
        vbx = c * lin[0] + s * lin[1]
        vby = -s * lin[0] + c * lin[1]
        wz = ang[2]
        f_max = cfg.friction_coefficient * self._friction_scale * self._normal
        k = cfg.traction_stiffness
        j = cfg.wheel_inertia
        tau_lim = cfg.motor_torque_limit
        a_lim = cfg.max_wheel_acceleration
        inv_tc = 1.0 / cfg.speed_time_constant
        rr = cfg.rolling_resistance * self._normal
        eps = cfg.rolling_speed_epsilon
        torque_on = self._torque_enabled
        omega, angle, current, goal = self._omega, self._angle, self._current, self._goal
        for i in range(4):
            px, py = self._wheel_xy[i]
            ux, uy = ROLLER_DIRECTIONS[i]
            vcx = vbx - wz * py
            vcy = vby + wz * px
            v_u = vcx * ux + vcy * uy
            w0 = omega[i]
            if torque_on:
                slip = v_u - r * w0 * ux
                f = -f_max * math.tanh(k * slip / f_max) if f_max > 0.0 else 0.0
                load = r * f * ux  # traction torque on the wheel (N·m), F_i·x̂ times r
                a_des = min(max((goal[i] - w0) * inv_tc, -a_lim), a_lim)
                tau_m = min(max(j * a_des + load, -tau_lim), tau_lim)
                w1 = w0 + h * (tau_m - load) / j
                current[i] = tau_m / cfg.torque_constant
            else:
                f = 0.0
                w1 = v_u / (r * ux)  # free wheel: zero slip along û
                current[i] = 0.0
            omega[i] = w1
            angle[i] += 0.5 * h * (w0 + w1)
            damp = rr / max(math.hypot(vcx, vcy), eps)
            fbx = f * ux - damp * vcx
            fby = f * uy - damp * vcy
            p.applyExternalForce(
                body, -1,
                (c * fbx - s * fby, s * fbx + c * fby, 0.0),
                (pos[0] + c * px - s * py, pos[1] + s * px + c * py, 0.0),
                p.WORLD_FRAME, physicsClientId=cid,
            )  # fmt: skip
        p.stepSimulation(physicsClientId=cid)

    def _update_imu(self, lin0: tuple[float, ...], span: float) -> None:
        """IMU from the physics: mean specific force over the last ``span`` s, body rates, attitude."""
        cfg = self.config
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        lin1, ang1 = p.getBaseVelocity(self._body, physicsClientId=self._cid)
        rot = np.array(p.getMatrixFromQuaternion(orn), dtype=np.float64).reshape(3, 3)  # body → world
        accel_world = (np.array(lin1) - np.array(lin0)) / span + np.array([0.0, 0.0, cfg.gravity])
        gyro = rot.T @ np.array(ang1, dtype=np.float64)
        accel = rot.T @ accel_world
        if cfg.imu_gyro_noise_std > 0.0:
            gyro = gyro + self._rng.normal(0.0, cfg.imu_gyro_noise_std, 3)
        if cfg.imu_accel_noise_std > 0.0:
            accel = accel + self._rng.normal(0.0, cfg.imu_accel_noise_std, 3)
        x, y, z, w = orn
        self._imu = ImuSample(gyro, accel, np.array([w, x, y, z], dtype=np.float64))
