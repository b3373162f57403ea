"""A pybullet world with the spherical robot (paper system 5): the physics behind its two CAN motors.

The robot: a hollow shell (40 cm diameter, 0.8 cm wall, 0.5 kg, inertia (2/3)·m·R² about every
axis) with a two-wheeled car inside (body 22.5×20×32.1 cm, 1 kg; a 4 kg weight 2.5 cm high under
it; wheels 20 cm in diameter, 2.5 cm thick, 0.2 kg, 20 cm apart) and, optionally, the 0.5 kg fan
(18×18×7.62 cm) on top of the shell, held by magnets to the car.

Model (the pendulum drive; see ``docs/sphere_sim.md``). Wheels rolling on the inside of a sphere
are not simulated as contacts. The car is the pybullet base; the shell hangs on it at the shell's
centre through two revolute joints, a yaw joint ψ about the car's z axis and then a pitch joint β
about the car's y axis. With both wheels rolling without slip on the inside of the shell, the
shell's angular velocity relative to the car, in the car frame, is Ω = (0, β̇, ψ̇) with

    r_w·ω_L = h·β̇ + (s/2)·ψ̇,    r_w·ω_R = h·β̇ − (s/2)·ψ̇,    h = √(R_i² − (s/2)²),

r_w the wheel radius, s the wheel separation, R_i the shell's inner radius and h the distance of
a wheel's contact point from the car's lateral axis through the centre. Ω has no x component
(the wheels do not let the shell roll about the car's forward axis); the chain keeps that exactly
only while ψ = 0, so after every physics step ψ is reset to 0, its rate kept (a rotation of the
shell about the car's vertical axis through its centre, which changes nothing physical: the shell
is a uniform sphere, isotropic in inertia and shape). The wheel motors' torques τ_L, τ_R act on
the joints as τ_β = (h/r_w)·(τ_L + τ_R) and τ_ψ = (s/(2·r_w))·(τ_L − τ_R) (the same power), and
on the car as the reaction. So driving the wheels swings the car's low centre of gravity forward
and the ball rolls; a difference of the wheel speeds turns the car inside the shell about the
vertical, and the ball, driven about the car's new lateral axis, turns with it (the floor's
spinning friction holds the shell's spin).

Steady rolling with the car level (no car rotation): the ball's centre moves at
v = R·β̇ = (R/h)·r_w·(ω_L + ω_R)/2, i.e. the wheels' mean rim speed times R/h (≈ 1.22 with the
paper's dimensions). The car's yaw rate relative to the shell is −ψ̇ = r_w·(ω_R − ω_L)/s, eq. 2's
ω; relative to the floor it is that minus the shell's spin.

Motors: with both motors armed the wheels run an ideal velocity servo (pybullet's velocity
motors on the two joints, solved implicitly with the contacts): the wheel speeds follow their
setpoints through a first-order lag, the joint torque limits keep each wheel's torque within
±τ_max. With one motor disarmed the other runs a proportional loop and the disarmed wheel is free
(no torque); a setpoint of None disarms. The wheels' masses are part of the car; their spin
inertia is not modelled (the servo covers the motor side). Encoders read the wheel angle and
speed that the joints' motion implies.

Fan: a link on the car on a passive pitch hinge at the top of the shell, held upright relative
to the car by a torsion spring and damper (the magnets' hold); its tilt φ is the angle of its
vertical axis from the world vertical in the car's heading plane, **positive when it leans
backward** (toward −x), as the balance controller takes it. No collision shapes inside: the shell
is the only body that touches the floor.

Floor: a plane; the contact has Coulomb friction μ (pybullet's friction pyramid), and the model
adds on the shell a rolling resistance torque C_rr·N·R against its rolling and a spinning
friction torque up to c_s·N that holds its spin about the contact normal (N the contact's normal
force). Both are applied here rather than through pybullet's rolling and spinning friction, which
act per world axis (a heading-dependent drift) and, on a multibody, only with cone friction (which
lets the ball slip where it should not).

Frames and units: world x, y on the floor, z up; car frame x forward, y left, z up (REP 103), yaw
counter-clockwise positive. SI units (m, kg, s, rad, N·m) except wheel speeds and encoder
positions at the motor interface, which are rev/s and rev (as the CAN motor controller uses
them). Fixed physics step (1/240 s by default); one DIRECT client per world; no GUI.
"""

from __future__ import annotations

import contextlib
import enum
import math
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np
import pybullet as p
from numpy.typing import NDArray

from sim_backends.canmotor.controller import MotorMeasurement
from sim_backends.plant import ImuSample, Pose2D

__all__ = [
    "BallState",
    "FanConfig",
    "SphereWheelPlant",
    "SphereWorld",
    "SphereWorldConfig",
    "WheelMotorConfig",
    "WheelSide",
    "WheelState",
]

Vector = NDArray[np.float64]
_TWO_PI = 2.0 * math.pi


def _box_inertia(mass: float, size: tuple[float, float, float]) -> Vector:
    """Principal inertia (kg·m²) of a uniform box of ``size`` (x, y, z in m) about its centre."""
    a, b, c = size
    return mass / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


def _check_positive(owner: str, obj: object, names: tuple[str, ...], allow_zero: bool = False) -> None:
    for name in names:
        value = getattr(obj, name)
        ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
        if not ok:
            bound = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{owner}.{name} must be finite and {bound}, got {value!r}")


def _check_size(owner: str, name: str, size: tuple[float, ...]) -> None:
    if len(size) != 3 or not all(math.isfinite(v) and v > 0.0 for v in size):
        raise ValueError(f"{owner}.{name} needs three finite lengths > 0 (m), got {size!r}")


@dataclass(frozen=True)
class FanConfig:
    """The fan on top of the shell (paper Table V): ``mass`` (kg), box ``size`` (x, y, z in m);
    its hinge (pitch, about the car's y axis) sits on the car's vertical axis at the shell's outer
    surface, with torsion ``hinge_stiffness`` (N·m/rad) and ``hinge_damping`` (N·m·s/rad) holding
    it upright relative to the car (the magnets)."""

    mass: float = 0.5
    size: tuple[float, float, float] = (0.18, 0.18, 0.0762)
    hinge_stiffness: float = 20.0
    hinge_damping: float = 0.2

    def __post_init__(self) -> None:
        _check_positive("FanConfig", self, ("mass", "hinge_stiffness"))
        _check_positive("FanConfig", self, ("hinge_damping",), allow_zero=True)
        _check_size("FanConfig", "size", self.size)
        if self.hinge_stiffness <= self.mass * 9.81 * self.size[2] / 2.0:
            raise ValueError(
                f"FanConfig.hinge_stiffness {self.hinge_stiffness} N·m/rad cannot hold the fan upright "
                f"(needs > m·g·h/2 = {self.mass * 9.81 * self.size[2] / 2.0:.3f})"
            )

    @property
    def hinge_inertia(self) -> float:
        """Fan inertia about its hinge axis (kg·m²)."""
        return float(_box_inertia(self.mass, self.size)[1] + self.mass * (self.size[2] / 2.0) ** 2)


@dataclass(frozen=True)
class WheelMotorConfig:
    """The wheel motors' velocity loops (the same for both wheels).

    With both motors armed the loop is an ideal velocity servo: the wheel speed follows the
    setpoint through a first-order lag of ``speed_time_constant`` (s; 0: none) as long as the
    motor torque stays within ±``torque_limit`` (N·m, at the wheel; a placeholder for the motors'
    rating). Setpoints are clamped to ±``max_speed`` (rev/s). Under saturation the torque budget
    is shared between the wheels' common (forward) and differential (turning) motion after their
    recent demand, each getting at least ``min_torque_share`` of it. With one motor disarmed the
    other runs a proportional loop of ``single_wheel_gain`` (N·m per rad/s).
    """

    torque_limit: float = 1.0
    max_speed: float = 10.0
    speed_time_constant: float = 0.05
    min_torque_share: float = 0.05
    single_wheel_gain: float = 0.25

    def __post_init__(self) -> None:
        _check_positive("WheelMotorConfig", self, ("torque_limit", "max_speed", "single_wheel_gain"))
        _check_positive("WheelMotorConfig", self, ("speed_time_constant",), allow_zero=True)
        if not 0.0 < self.min_torque_share <= 0.5:
            raise ValueError(f"WheelMotorConfig.min_torque_share must be in (0, 0.5], got {self.min_torque_share!r}")


@dataclass(frozen=True)
class SphereWorldConfig:
    """Physical and numerical parameters of a :class:`SphereWorld` (SI units; see the module docstring).

    Defaults are the paper's robot (Tables I–III, V). The car's parts are mass elements (no
    collision): the weight's centre lies ``weight_depth`` below the shell's centre, the body stands
    on the weight, the wheel axles sit where 20 cm wheels 20 cm apart touch the inner surface.
    ``rolling_resistance`` is C_rr (force C_rr·N, torque C_rr·N·R); ``spinning_friction`` is the
    lever c_s (m) of the spin-resisting torque c_s·N.
    """

    shell_radius: float = 0.20
    shell_thickness: float = 0.008
    shell_mass: float = 0.5
    body_size: tuple[float, float, float] = (0.225, 0.20, 0.321)
    body_mass: float = 1.0
    weight_size: tuple[float, float, float] = (0.225, 0.20, 0.025)
    weight_mass: float = 4.0
    weight_depth: float = 0.155
    wheel_radius: float = 0.10
    wheel_width: float = 0.025
    wheel_mass: float = 0.2
    wheel_separation: float = 0.20
    fan: FanConfig | None = None
    motor: WheelMotorConfig = field(default_factory=WheelMotorConfig)
    physics_dt: float = 1.0 / 240.0
    gravity: float = 9.81
    friction_coefficient: float = 0.8
    rolling_resistance: float = 0.01
    spinning_friction: float = 0.005
    imu_gyro_noise_std: float = 0.0
    imu_accel_noise_std: float = 0.0
    seed: int = 0
    start_pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        owner = "SphereWorldConfig"
        _check_positive(owner, self, (
            "shell_radius", "shell_thickness", "shell_mass", "body_mass", "weight_mass", "weight_depth",
            "wheel_radius", "wheel_width", "wheel_mass", "wheel_separation", "physics_dt", "gravity",
        ))  # fmt: skip
        _check_positive(owner, self, (
            "friction_coefficient", "rolling_resistance", "spinning_friction", "imu_gyro_noise_std",
            "imu_accel_noise_std",
        ), allow_zero=True)  # fmt: skip
        _check_size(owner, "body_size", self.body_size)
        _check_size(owner, "weight_size", self.weight_size)
        if self.fan is not None and not isinstance(self.fan, FanConfig):
            raise ValueError(f"{owner}.fan must be a FanConfig or None, got {self.fan!r}")
        if not isinstance(self.motor, WheelMotorConfig):
            raise ValueError(f"{owner}.motor must be a WheelMotorConfig, got {self.motor!r}")
        if self.shell_thickness >= self.shell_radius:
            raise ValueError(f"{owner}.shell_thickness must be < shell_radius")
        ri = self.inner_radius
        if self.wheel_separation / 2.0 >= ri or self.contact_lever <= self.wheel_radius:
            raise ValueError(
                f"{owner}: wheels of radius {self.wheel_radius} m, {self.wheel_separation} m apart do not "
                f"fit a shell of inner radius {ri:.3f} m"
            )
        if self.weight_depth + self.weight_size[2] / 2.0 >= ri:
            raise ValueError(f"{owner}: the weight (depth {self.weight_depth} m) reaches through the shell")
        if self.body_depth - self.body_size[2] / 2.0 <= -ri:
            raise ValueError(
                f"{owner}: the car body (top {-self.body_depth + self.body_size[2] / 2:.3f} m "
                f"above the centre) reaches through the shell"
            )
        if self.fan is not None:
            rate = max(math.sqrt(self.fan.hinge_stiffness / self.fan.hinge_inertia),
                       self.fan.hinge_damping / self.fan.hinge_inertia)  # fmt: skip
            if rate * self.physics_dt >= 1.0:
                raise ValueError(f"{owner}: the fan hinge is too stiff for physics_dt {self.physics_dt} s")
        if self.stiffest_rate() * self.physics_dt >= 1.0:
            raise ValueError(
                f"{owner}: single_wheel_gain {self.motor.single_wheel_gain} is too stiff for physics_dt "
                f"{self.physics_dt} s (dt·rate = {self.stiffest_rate() * self.physics_dt:.2f} ≥ 1)"
            )

    # -- derived geometry ---------------------------------------------------------------------------
    @property
    def inner_radius(self) -> float:
        """R_i (m): the shell's inner radius, on which the wheels roll."""
        return self.shell_radius - self.shell_thickness

    @property
    def contact_lever(self) -> float:
        """h = √(R_i² − (s/2)²) (m): a wheel contact's distance from the car's lateral axis."""
        return math.sqrt(self.inner_radius**2 - (self.wheel_separation / 2.0) ** 2)

    @property
    def axle_depth(self) -> float:
        """Depth (m) of the wheel axles below the shell's centre: h − r_w."""
        return self.contact_lever - self.wheel_radius

    @property
    def body_depth(self) -> float:
        """Depth (m) of the car body's centre below the shell's centre (negative: above)."""
        return self.weight_depth - self.weight_size[2] / 2.0 - self.body_size[2] / 2.0

    @property
    def speed_ratio(self) -> float:
        """R/h: steady ball speed over the wheels' mean rim speed (dimensionless)."""
        return self.shell_radius / self.contact_lever

    @property
    def shell_inertia(self) -> float:
        """(2/3)·m·R² (kg·m²), about every axis through the centre."""
        return 2.0 / 3.0 * self.shell_mass * self.shell_radius**2

    def car_parts(self) -> list[tuple[str, float, Vector, Vector]]:
        """(name, mass kg, centre in the car frame relative to the shell's centre m, inertia diagonal kg·m²)."""
        r, w, m = self.wheel_radius, self.wheel_width, self.wheel_mass
        wheel_inertia = np.array([m * (3 * r * r + w * w) / 12.0, m * r * r / 2.0, m * (3 * r * r + w * w) / 12.0])
        half = self.wheel_separation / 2.0
        body = _box_inertia(self.body_mass, self.body_size)
        weight = _box_inertia(self.weight_mass, self.weight_size)
        return [
            ("body", self.body_mass, np.array([0.0, 0.0, -self.body_depth]), body),
            ("weight", self.weight_mass, np.array([0.0, 0.0, -self.weight_depth]), weight),
            ("left_wheel", m, np.array([0.0, half, -self.axle_depth]), wheel_inertia),
            ("right_wheel", m, np.array([0.0, -half, -self.axle_depth]), wheel_inertia),
        ]

    @property
    def car_mass(self) -> float:
        """Body, weight and both wheels (kg)."""
        return self.body_mass + self.weight_mass + 2.0 * self.wheel_mass

    @property
    def car_com_depth(self) -> float:
        """Depth (m) of the car's centre of mass below the shell's centre."""
        return -sum(m * c[2] for _, m, c, _ in self.car_parts()) / self.car_mass

    @property
    def car_inertia(self) -> Vector:
        """Car inertia diagonal about its centre of mass, car axes (kg·m²); the parts are symmetric,
        so the products of inertia vanish."""
        com = np.array([0.0, 0.0, -self.car_com_depth])
        total = np.zeros(3)
        for _, m, c, inertia in self.car_parts():
            d = c - com
            total += inertia + m * np.array([d[1] ** 2 + d[2] ** 2, d[0] ** 2 + d[2] ** 2, d[0] ** 2 + d[1] ** 2])
        return total

    @property
    def total_mass(self) -> float:
        """Shell, car and (if fitted) fan (kg)."""
        return self.shell_mass + self.car_mass + (self.fan.mass if self.fan is not None else 0.0)

    def stiffest_rate(self) -> float:
        """Fastest mode (1/s) of the explicit single-wheel loop (one motor disarmed), with the shell
        free of the floor (the smallest inertias); ``physics_dt`` times it must stay below 1."""
        i_s = self.shell_inertia
        i_c = self.car_inertia
        mu_pitch = i_s * i_c[1] / (i_s + i_c[1])
        mu_yaw = i_s * i_c[2] / (i_s + i_c[2])
        pitch = (self.contact_lever / self.wheel_radius) ** 2 / mu_pitch
        yaw = (self.wheel_separation / (2.0 * self.wheel_radius)) ** 2 / mu_yaw
        return self.motor.single_wheel_gain * (pitch + yaw)


class WheelSide(enum.StrEnum):
    """Which wheel: left (+y) or right (−y) of the car."""

    LEFT = "left"
    RIGHT = "right"


@dataclass(frozen=True)
class WheelState:
    """One wheel's encoder: angle (rev, unwrapped), speed (rev/s, + rolls the car forward), the
    motor torque applied over the last physics step (N·m) and the setpoint (rev/s, None: disarmed)."""

    position: float
    velocity: float
    torque: float
    setpoint: float | None


@dataclass(frozen=True)
class BallState:
    """Ground truth of the ball: centre position (m) and velocity (m/s) in the world, shell angular
    velocity (rad/s, world), the car's heading θ (rad, (−π, π]) and pitch (rad, REP 103: + top forward)."""

    position: Vector
    velocity: Vector
    shell_angular_velocity: Vector
    heading: float
    car_pitch: float


class _WheelMotor:
    """One wheel motor: setpoint, the lagged target the servo tracks (rad/s) and its last torque (N·m)."""

    def __init__(self, config: WheelMotorConfig) -> None:
        self.config = config
        self.setpoint: float | None = None  # rad/s
        self.target: float | None = None  # rad/s
        self.torque = 0.0  # N·m

    def advance(self, speed: float, dt: float) -> float | None:
        """Move the target toward the setpoint over ``dt`` s (it starts at the measured ``speed``,
        rad/s, when the motor is armed); returns it (None: disarmed)."""
        if self.setpoint is None:
            self.target = None
            return None
        if self.target is None:
            self.target = speed
        tau = self.config.speed_time_constant
        alpha = 1.0 if tau == 0.0 else -math.expm1(-dt / tau)
        self.target += (self.setpoint - self.target) * alpha
        return self.target


def _rotation(quat_xyzw: tuple[float, ...]) -> Vector:
    """Rotation matrix (body → world) of a pybullet (x, y, z, w) quaternion."""
    return np.array(p.getMatrixFromQuaternion(quat_xyzw), dtype=np.float64).reshape(3, 3)


def _heading_of(rot: Vector) -> float:
    """Yaw (rad, (−π, π]) of the body's x axis projected on the floor."""
    theta = math.atan2(rot[1, 0], rot[0, 0])
    return math.pi if theta <= -math.pi else theta


def _lean_forward(axis: Vector, heading: float) -> float:
    """Angle (rad) of ``axis`` (world) from the vertical in the heading plane, + leaning toward the heading."""
    return math.atan2(axis[0] * math.cos(heading) + axis[1] * math.sin(heading), axis[2])


class SphereWorld:
    """The spherical robot on a floor, on its own pybullet DIRECT client; see the module docstring."""

    _YAW, _PITCH, _SHELL, _FAN = 0, 1, 1, 2  # joint / link indices (the shell is link 1)

    def __init__(self, config: SphereWorldConfig | None = None) -> None:
        self.config = cfg = config if config is not None else SphereWorldConfig()
        self._h = cfg.physics_dt
        self._lever = cfg.contact_lever
        self._half_s = cfg.wheel_separation / 2.0
        self._rw = cfg.wheel_radius
        self._d = cfg.car_com_depth
        self._rng = np.random.default_rng(cfg.seed)
        self._motors = {side: _WheelMotor(cfg.motor) for side in WheelSide}

        self._cid: int = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("pybullet could not open a DIRECT physics client")
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -cfg.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self._h, numSubSteps=0, numSolverIterations=10,
            deterministicOverlappingPairs=1, enableConeFriction=0, physicsClientId=cid,
        )  # fmt: skip
        plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        self._plane = p.createMultiBody(0.0, plane_shape, physicsClientId=cid)
        shell_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=cfg.shell_radius, physicsClientId=cid)

        # Base = the car, its frame at its centre of mass; the shell's centre is d above it.
        masses = [1e-4, cfg.shell_mass]
        shapes = [-1, shell_shape]
        positions = [(0.0, 0.0, self._d), (0.0, 0.0, 0.0)]
        inertial = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
        parents = [0, 1]
        axes = [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)]
        fan = cfg.fan
        if fan is not None:
            masses.append(fan.mass)
            shapes.append(-1)
            positions.append((0.0, 0.0, self._d + cfg.shell_radius))
            inertial.append((0.0, 0.0, fan.size[2] / 2.0))
            parents.append(0)
            axes.append((0.0, 1.0, 0.0))
        n = len(masses)
        self._body = p.createMultiBody(
            baseMass=cfg.car_mass, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            basePosition=(0.0, 0.0, cfg.shell_radius - self._d),
            linkMasses=masses, linkCollisionShapeIndices=shapes, linkVisualShapeIndices=[-1] * n,
            linkPositions=positions, linkOrientations=[(0.0, 0.0, 0.0, 1.0)] * n,
            linkInertialFramePositions=inertial, linkInertialFrameOrientations=[(0.0, 0.0, 0.0, 1.0)] * n,
            linkParentIndices=parents, linkJointTypes=[p.JOINT_REVOLUTE] * n, linkJointAxis=axes,
            physicsClientId=cid,
        )  # fmt: skip
        body = self._body
        p.changeDynamics(body, -1, localInertiaDiagonal=tuple(cfg.car_inertia), physicsClientId=cid)
        p.changeDynamics(body, 0, localInertiaDiagonal=(1e-7, 1e-7, 1e-7), physicsClientId=cid)
        p.changeDynamics(body, self._SHELL, localInertiaDiagonal=(cfg.shell_inertia,) * 3, physicsClientId=cid)
        if fan is not None:
            fi = _box_inertia(fan.mass, fan.size)
            p.changeDynamics(body, self._FAN, localInertiaDiagonal=tuple(fi), physicsClientId=cid)
        for link in range(-1, n):
            p.changeDynamics(
                body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, restitution=0.0,
                physicsClientId=cid,
            )  # fmt: skip
        # The shell-floor contact: combined friction μ·1 (friction pyramid: pybullet's cone friction on
        # a multibody lets a ball slip that should not); rolling and spinning resistance are applied in
        # _apply_floor_torque (pybullet's rolling friction acts per world axis, not isotropically, and
        # its spinning friction on a multibody needs the cone).
        p.changeDynamics(
            body, self._SHELL, lateralFriction=cfg.friction_coefficient, rollingFriction=0.0,
            spinningFriction=0.0, physicsClientId=cid,
        )  # fmt: skip
        p.changeDynamics(
            self._plane, -1, lateralFriction=1.0, rollingFriction=0.0, spinningFriction=0.0, restitution=0.0,
            physicsClientId=cid,
        )  # fmt: skip
        self._joints = list(range(n))
        p.setJointMotorControlArray(body, self._joints, p.VELOCITY_CONTROL, forces=[0.0] * n, physicsClientId=cid)
        self._servo = False  # whether the joints' velocity motors are on (both wheels armed)

        self._steps = 0
        self._target_time = 0.0
        self._psi_total = 0.0  # rad, yaw of the shell relative to the car accumulated over the resets
        self._beta_total = 0.0  # rad, pitch of the shell relative to the car accumulated over set_pose
        self._wheel_pos = [0.0, 0.0]  # rad
        self._wheel_vel = [0.0, 0.0]  # rad/s
        self._imu = self._rest_imu()
        self._hold: int | None = None  # the constraint holding the shell in place (body_stuck)
        start = cfg.start_pose
        self.set_pose(start.x, start.y, start.theta)

    # -- lifetime ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self._cid >= 0:
            p.disconnect(physicsClientId=self._cid)
            self._cid = -1

    def __enter__(self) -> SphereWorld:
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
        """pybullet body id of the robot (base = car, link 0 yaw ring, link 1 shell, link 2 fan)."""
        return self._body

    @property
    def shell_link(self) -> int:
        """Link index of the shell in :attr:`body_id`."""
        return self._SHELL

    @property
    def fan_link(self) -> int | None:
        """Link index of the fan, None without one."""
        return self._FAN if self.config.fan is not None else None

    @property
    def time(self) -> float:
        """Simulated time (s) since the world was created."""
        return self._steps * self._h

    # -- inputs -----------------------------------------------------------------------------------
    def set_wheel_setpoint(self, side: WheelSide | str, velocity: float | None) -> None:
        """Velocity setpoint of one wheel motor (rev/s, + rolls the car forward), clamped to
        ±max_speed; None disarms it (no torque, the wheel coasts)."""
        motor = self._motors[WheelSide(side)]
        if velocity is None:
            motor.setpoint = None
            return
        if not math.isfinite(velocity):
            raise ValueError(f"wheel setpoint must be finite or None, got {velocity!r}")
        limit = self.config.motor.max_speed
        motor.setpoint = min(max(float(velocity), -limit), limit) * _TWO_PI

    def set_wheel_speeds(self, left: float | None, right: float | None) -> None:
        """Both wheel setpoints (rev/s; None disarms that motor)."""
        self.set_wheel_setpoint(WheelSide.LEFT, left)
        self.set_wheel_setpoint(WheelSide.RIGHT, right)

    def wheel_plant(self, side: WheelSide | str) -> SphereWheelPlant:
        """A :class:`~sim_backends.canmotor.controller.MotorPlant` for one wheel of this world."""
        return SphereWheelPlant(self, WheelSide(side))

    # -- time -------------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance by ``dt`` s in fixed substeps of ``physics_dt``; a remainder carries over."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        self._check_open()
        self._target_time += dt
        n = math.floor(self._target_time / self._h + 1e-6) - self._steps
        if n <= 0:
            return
        v0 = self._pivot_velocity()
        for _ in range(n):
            self._substep()
        self._steps += n
        self._read_wheels()
        self._update_imu(v0, n * self._h)

    # -- outputs ----------------------------------------------------------------------------------
    def wheel_state(self, side: WheelSide | str) -> WheelState:
        """Encoder and motor of one wheel (rev, rev/s, N·m) after the last step."""
        side = WheelSide(side)
        i = 0 if side is WheelSide.LEFT else 1
        motor = self._motors[side]
        setpoint = None if motor.setpoint is None else motor.setpoint / _TWO_PI
        return WheelState(self._wheel_pos[i] / _TWO_PI, self._wheel_vel[i] / _TWO_PI, motor.torque, setpoint)

    def imu(self) -> ImuSample:
        """The car's IMU (at the shell's centre, car axes) after the last step: body rates (rad/s),
        specific force (m/s², mean over the last step, +g on z at rest) and attitude (w, x, y, z)."""
        return self._imu

    def ball_state(self) -> BallState:
        """Ground truth from the physics (see :class:`BallState`)."""
        self._check_open()
        cid = self._cid
        link = p.getLinkState(self._body, self._SHELL, computeLinkVelocity=1, computeForwardKinematics=1,
                              physicsClientId=cid)  # fmt: skip
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        rot = _rotation(orn)
        heading = _heading_of(rot)
        return BallState(
            position=np.array(link[0], dtype=np.float64),
            velocity=np.array(link[6], dtype=np.float64),
            shell_angular_velocity=np.array(link[7], dtype=np.float64),
            heading=heading,
            car_pitch=_lean_forward(rot[:, 2], heading),
        )

    def pose(self) -> Pose2D:
        """Ground-truth planar pose: the ball centre's x, y (m) and the car's heading θ (rad)."""
        s = self.ball_state()
        return Pose2D(float(s.position[0]), float(s.position[1]), s.heading)

    def heading(self) -> float:
        """The car's heading θ_b (rad, (−π, π], counter-clockwise from world x), ground truth."""
        self._check_open()
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        return _heading_of(_rotation(orn))

    def fan_tilt(self) -> float | None:
        """The fan's tilt φ_b (rad): its axis from the vertical in the car's heading plane,
        + leaning backward; None without a fan."""
        if self.config.fan is None:
            return None
        self._check_open()
        cid = self._cid
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        heading = _heading_of(_rotation(orn))
        fan = p.getLinkState(self._body, self._FAN, computeForwardKinematics=1, physicsClientId=cid)
        return -_lean_forward(_rotation(fan[1])[:, 2], heading)

    @property
    def shell_held(self) -> bool:
        return self._hold is not None

    def hold_shell(self, hold: bool) -> None:
        """Hold the shell's centre where it is now (a point-to-point constraint to the world: the
        shell may still turn, against the floor's friction, but cannot roll away), or let it go.
        The car and the wheels inside keep moving; idempotent."""
        self._check_open()
        if hold and self._hold is None:
            centre = p.getLinkState(self._body, self._SHELL, computeForwardKinematics=1, physicsClientId=self._cid)[0]
            self._hold = p.createConstraint(self._body, self._SHELL, -1, -1, p.JOINT_POINT2POINT, (0.0, 0.0, 0.0),
                                            (0.0, 0.0, 0.0), tuple(centre), physicsClientId=self._cid)
            p.changeConstraint(self._hold, maxForce=1e4, physicsClientId=self._cid)
        elif not hold and self._hold is not None:
            p.removeConstraint(self._hold, physicsClientId=self._cid)
            self._hold = None

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Place the robot at rest with the ball's centre above (x, y) m, the car upright, heading θ
        rad; wheel angles and setpoints stay, the motors restart from rest (their lagged targets)."""
        self._check_open()
        if not all(math.isfinite(v) for v in (x, y, theta)):
            raise ValueError(f"pose must be finite, got {(x, y, theta)!r}")
        cid, body = self._cid, self._body
        quat = p.getQuaternionFromEuler((0.0, 0.0, theta))
        centre_z = self.config.shell_radius
        p.resetBasePositionAndOrientation(body, (x, y, centre_z - self._d), quat, physicsClientId=cid)
        p.resetBaseVelocity(body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=cid)
        states = p.getJointStates(body, [self._YAW, self._PITCH], physicsClientId=cid)
        self._psi_total += states[0][0]
        self._beta_total += states[1][0]
        for j in self._joints:
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
        for motor in self._motors.values():
            motor.target = None
            motor.torque = 0.0
        self._wheel_vel = [0.0, 0.0]
        self._imu = self._rest_imu(quat)

    # -- internals --------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._cid < 0:
            raise RuntimeError("SphereWorld is closed")

    def _rest_imu(self, quat_xyzw: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)) -> ImuSample:
        x, y, z, w = quat_xyzw
        return ImuSample(np.zeros(3), np.array([0.0, 0.0, self.config.gravity]), np.array([w, x, y, z]))

    def _pivot_velocity(self) -> Vector:
        link = p.getLinkState(self._body, self._SHELL, computeLinkVelocity=1, computeForwardKinematics=1,
                              physicsClientId=self._cid)  # fmt: skip
        return np.array(link[6], dtype=np.float64)

    def _wheel_speeds(self, beta_dot: float, psi_dot: float) -> tuple[float, float]:
        """Wheel speeds (rad/s) from the joint rates: r_w·ω_{L,R} = h·β̇ ± (s/2)·ψ̇."""
        a, b = self._lever * beta_dot, self._half_s * psi_dot
        return (a + b) / self._rw, (a - b) / self._rw

    def _substep(self) -> None:
        """One physics step: reset ψ (keeping ψ̇), the wheel motors onto the joints, the fan hinge,
        the floor's rolling and spinning resistance on the shell, then ``stepSimulation``."""
        cid, body, h = self._cid, self._body, self._h
        states = p.getJointStates(body, self._joints, physicsClientId=cid)
        psi, psi_dot = states[self._YAW][0], states[self._YAW][1]
        beta_dot = states[self._PITCH][1]
        if psi != 0.0:
            self._psi_total += psi
            p.resetJointState(body, self._YAW, 0.0, psi_dot, physicsClientId=cid)
        if self._servo:  # the torques the velocity motors applied over the last step
            self._set_wheel_torques(states[self._YAW][3], states[self._PITCH][3])
        speeds = self._wheel_speeds(beta_dot, psi_dot)
        left, right = self._motors[WheelSide.LEFT], self._motors[WheelSide.RIGHT]
        t_left, t_right = left.advance(speeds[0], h), right.advance(speeds[1], h)
        if t_left is not None and t_right is not None:
            tau_psi, tau_beta = self._drive_servo(t_left, t_right, speeds)
        else:
            tau_psi, tau_beta = self._drive_single(t_left, t_right, speeds)
        fan = self.config.fan
        if fan is not None:
            q, qd = states[self._FAN][0], states[self._FAN][1]
            p.setJointMotorControl2(body, self._FAN, p.TORQUE_CONTROL,
                                    force=-fan.hinge_stiffness * q - fan.hinge_damping * qd,
                                    physicsClientId=cid)  # fmt: skip
        self._apply_floor_torque(tau_psi, tau_beta)
        p.stepSimulation(physicsClientId=cid)

    def _set_wheel_torques(self, tau_psi: float, tau_beta: float) -> None:
        """Wheel torques (N·m) from the joint torques: τ_{L,R} = (r_w/2)·(τ_β/h ± 2·τ_ψ/s)."""
        a = tau_beta / self._lever
        b = tau_psi / self._half_s
        self._motors[WheelSide.LEFT].torque = 0.5 * self._rw * (a + b)
        self._motors[WheelSide.RIGHT].torque = 0.5 * self._rw * (a - b)

    def _drive_servo(self, t_left: float, t_right: float, speeds: tuple[float, float]) -> tuple[float, float]:
        """Both motors armed: the joints' velocity motors track the targets (rad/s) within torque
        limits that keep both wheels within ±τ_max; returns the drive torques (τ_ψ, τ_β) of the last
        step (N·m), the estimate the floor's spinning resistance uses."""
        cfg = self.config.motor
        cid, body = self._cid, self._body
        left, right = self._motors[WheelSide.LEFT], self._motors[WheelSide.RIGHT]
        if not self._servo:
            self._servo = True
            left.torque = right.torque = 0.0
        # |τ_L|, |τ_R| ≤ τ_max  ⇔  |S| + |D| ≤ 2·τ_max with S = τ_L + τ_R, D = τ_L − τ_R: share 2·τ_max
        # between S and D after their demand (last torque plus the gain times the speed error).
        k = cfg.single_wheel_gain
        demand_s = abs(left.torque + right.torque) + k * abs(t_left + t_right - speeds[0] - speeds[1])
        demand_d = abs(left.torque - right.torque) + k * abs(t_left - t_right - speeds[0] + speeds[1])
        total = demand_s + demand_d
        share = 0.5 if total == 0.0 else demand_s / total
        share = min(max(share, cfg.min_torque_share), 1.0 - cfg.min_torque_share)
        budget = 2.0 * cfg.torque_limit
        rw, lever, half = self._rw, self._lever, self._half_s
        p.setJointMotorControlArray(
            body, [self._YAW, self._PITCH], p.VELOCITY_CONTROL,
            targetVelocities=[rw * (t_left - t_right) / (2.0 * half), rw * (t_left + t_right) / (2.0 * lever)],
            forces=[half / rw * budget * (1.0 - share), lever / rw * budget * share],
            physicsClientId=cid,
        )  # fmt: skip
        return (half / rw * (left.torque - right.torque), lever / rw * (left.torque + right.torque))

    def _drive_single(
        self, t_left: float | None, t_right: float | None, speeds: tuple[float, float]
    ) -> tuple[float, float]:
        """One or no motor armed: an armed wheel runs a proportional loop, a disarmed one is free;
        returns the joint torques (τ_ψ, τ_β) applied (N·m)."""
        cfg = self.config.motor
        cid, body = self._cid, self._body
        if self._servo:
            self._servo = False
            p.setJointMotorControlArray(body, [self._YAW, self._PITCH], p.VELOCITY_CONTROL, forces=[0.0, 0.0],
                                        physicsClientId=cid)  # fmt: skip
        torques = []
        for side, target, speed in ((WheelSide.LEFT, t_left, speeds[0]), (WheelSide.RIGHT, t_right, speeds[1])):
            tau = 0.0
            if target is not None:
                lim = cfg.torque_limit
                tau = min(max(cfg.single_wheel_gain * (target - speed), -lim), lim)
            self._motors[side].torque = tau
            torques.append(tau)
        tau_psi = self._half_s / self._rw * (torques[0] - torques[1])
        tau_beta = self._lever / self._rw * (torques[0] + torques[1])
        p.setJointMotorControlArray(body, [self._YAW, self._PITCH], p.TORQUE_CONTROL, forces=[tau_psi, tau_beta],
                                    physicsClientId=cid)  # fmt: skip
        return tau_psi, tau_beta

    def _apply_floor_torque(self, tau_psi: float, tau_beta: float) -> None:
        """The floor's resisting torques on the shell (world frame), N being the contact's normal
        force of the last step and n its normal:

        * rolling: −C_rr·N·R along the rolling rate ω_r = ω − (ω·n)·n, capped at I_s·|ω_r|/dt so
          that one step cannot reverse the roll;
        * spinning: the torque about n that stops the shell's spin within this step, given the
          drive torques τ_ψ (about the car's z) and τ_β (about its y) that reach the shell, i.e.
          −(I_s·ω_n/dt + τ_ψ·(ẑ·n) + τ_β·(ŷ·n)), clipped to ±c_s·N (static friction, then slip;
          the shell is isotropic, so I_s·ω̇ is the total torque on it).
        """
        cfg = self.config
        cid, body = self._cid, self._body
        contacts = p.getContactPoints(body, self._plane, self._SHELL, -1, physicsClientId=cid)
        normal_force = sum(c[9] for c in contacts)
        if normal_force <= 0.0:
            return
        n = contacts[0][7]  # contact normal on the floor, toward the shell
        omega = p.getLinkState(body, self._SHELL, computeLinkVelocity=1, computeForwardKinematics=1,
                               physicsClientId=cid)[7]  # fmt: skip
        i_s, h = cfg.shell_inertia, self._h
        spin = omega[0] * n[0] + omega[1] * n[1] + omega[2] * n[2]
        roll = [omega[i] - spin * n[i] for i in range(3)]
        rate = math.sqrt(roll[0] ** 2 + roll[1] ** 2 + roll[2] ** 2)
        torque = [0.0, 0.0, 0.0]
        if rate > 0.0 and cfg.rolling_resistance > 0.0:
            resist = min(cfg.rolling_resistance * normal_force * cfg.shell_radius, i_s * rate / h)
            torque = [-resist * r / rate for r in roll]
        if cfg.spinning_friction > 0.0:
            _, (x, y, z, w) = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            y_axis = (2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x))  # car y, world
            z_axis = (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))  # car z, world
            drive = sum((tau_psi * z_axis[i] + tau_beta * y_axis[i]) * n[i] for i in range(3))
            limit = cfg.spinning_friction * normal_force
            hold = min(max(-(i_s * spin / h + drive), -limit), limit)
            torque = [torque[i] + hold * n[i] for i in range(3)]
        if torque != [0.0, 0.0, 0.0]:
            p.applyExternalTorque(body, self._SHELL, torque, p.WORLD_FRAME, physicsClientId=cid)

    def _read_wheels(self) -> None:
        states = p.getJointStates(self._body, [self._YAW, self._PITCH], physicsClientId=self._cid)
        psi, psi_dot = states[0][0], states[0][1]
        beta, beta_dot = states[1][0], states[1][1]
        self._wheel_pos = list(self._wheel_speeds(self._beta_total + beta, self._psi_total + psi))  # same map
        self._wheel_vel = list(self._wheel_speeds(beta_dot, psi_dot))
        if self._servo:
            self._set_wheel_torques(states[0][3], states[1][3])

    def _update_imu(self, v0: Vector, span: float) -> None:
        """IMU from the physics: mean specific force at the shell's centre over ``span`` s, body rates, attitude."""
        cfg = self.config
        cid = self._cid
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        _, ang = p.getBaseVelocity(self._body, physicsClientId=cid)
        rot = _rotation(orn)
        v1 = self._pivot_velocity()
        accel_world = (v1 - v0) / span + np.array([0.0, 0.0, cfg.gravity])
        gyro = rot.T @ np.array(ang, dtype=np.float64)
        accel = rot.T @ accel_world
        if cfg.imu_gyro_noise_std > 0.0:
            gyro = gyro + self._rng.normal(0.0, cfg.imu_gyro_noise_std, 3)
        if cfg.imu_accel_noise_std > 0.0:
            accel = accel + self._rng.normal(0.0, cfg.imu_accel_noise_std, 3)
        x, y, z, w = orn
        self._imu = ImuSample(gyro, accel, np.array([w, x, y, z], dtype=np.float64))


class SphereWheelPlant:
    """One wheel of a :class:`SphereWorld` behind the :class:`~sim_backends.canmotor.controller.MotorPlant`
    protocol: setpoints in rev/s (None disarms), measurement in rev, rev/s, N·m. The world integrates
    the physics (``SphereWorld.step``), so :meth:`advance` does nothing."""

    def __init__(self, world: SphereWorld, side: WheelSide) -> None:
        self.world = world
        self.side = side

    def set_velocity_setpoint(self, velocity: float | None) -> None:
        """Velocity setpoint (rev/s) of this wheel's loop; None: disarmed, no torque (coasting)."""
        self.world.set_wheel_setpoint(self.side, velocity)

    def advance(self, dt: float) -> None:
        """Nothing: the world's ``step`` integrates the physics."""

    def measure(self) -> MotorMeasurement:
        """Encoder position (rev), speed (rev/s) and motor torque (N·m) after the world's last step."""
        s = self.world.wheel_state(self.side)
        return MotorMeasurement(s.position, s.velocity, s.torque)
