"""A rigid-body quadrotor in pybullet behind the :class:`~sim_backends.quad.point_mass.VehiclePlant`
protocol: a drop-in replacement of :class:`~sim_backends.quad.point_mass.PointMassVehicle` for
:class:`~sim_backends.quad.autopilot.SimulatedAutopilot`, flown by the paper's flight controller
(:mod:`sim_backends.quad.flight_control`).

Frames: :meth:`PybulletQuadrotor.state` is local NED (x north, y east, z down) with FRD body
rates, like the point mass; the floor is z = 0 and the reported position is the point of the
vehicle that touches the floor (the bottom of its collision box, under the centre of mass), so a
vehicle resting level on the floor is at z = 0 and ``height_above_floor`` is −z over a flat floor.
pybullet's world is ENU (X east, Y north, Z up) and the body's pybullet axes are FLU (forward,
left, up); :mod:`sim_backends.quad.worlds` has the conversions.

Force model (every fixed physics step ``physics_dt``, applied at the centre of mass in the world
frame, then ``stepSimulation``): rotor i gives thrust T_i along body up and the reaction torque
s_i·k_d·T_i about body z; the rotors follow their commands with a first-order lag
(``motor_time_constant``) within [0, T_max]; body-frame linear drag −c ⊙ v_body and a small
rotational drag −c_ω·ω. Gravity and contacts are pybullet's. The flight controller runs at
``control_rate_hz`` (a whole number of physics steps) and holds its rotor commands in between.

Sensors: a downward range finder (the paper's ultrasonic) casts a ray from the centre of mass
along the body's down axis to ``range_max`` m; it reports the range from the bottom of the
vehicle and the tilt-compensated height above whatever is below (floor, crate, table), optionally
with Gaussian noise. ``height_above_floor`` in the state is that height. With
``altitude_source="range"`` the altitude loop flies constant height above what is below (the
paper's ultrasonic height hold); the default ``"position"`` flies the NED z of the setpoint.

Ground and collisions (the point mass's semantics, so the autopilot works unchanged): armed and
on the ground (height below ``contact_height``), the motors idle unless the command climbs;
``landed`` = on the ground, motors idle or off, and at rest. Contact with any body other than the
floor while flying (armed, or moving), or a floor impact faster than ``crash_speed`` sets
``collision`` (sticky until :meth:`PybulletQuadrotor.reset`).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import NamedTuple

import numpy as np
import pybullet as p
import pybullet_data
from numpy.typing import NDArray

from sim_backends.quad.flight_control import (
    ControlOutput,
    FlightControlGains,
    FlightController,
    QuadrotorParams,
    allocation_matrix,
)
from sim_backends.quad.point_mass import Setpoint, Vec3, VehicleState, wrap_pi
from sim_backends.quad.worlds import CameraConfig, Pose, World, render_camera

__all__ = ["PybulletQuadConfig", "PybulletQuadrotor", "RangeReading"]

_ALTITUDE_SOURCES = ("position", "range")


@dataclass(frozen=True, slots=True)
class PybulletQuadConfig:
    """Parameters of :class:`PybulletQuadrotor` (SI units: kg, m, s, rad, N).

    ``params`` / ``gains``: the rigid body and the flight controller. ``body_size``: the collision
    box, rotors included (length, width, height, m); the linear drag is ``params.linear_drag``.
    ``angular_drag``: N·m·s/rad. ``physics_dt``: the fixed physics step (s); ``control_rate_hz``:
    the flight controller's rate, a whole number of physics steps. ``altitude_source``:
    ``"position"`` (NED z) or ``"range"`` (constant height above what is below). Range finder:
    ``range_max`` (m), ``range_noise_std`` (m), ``seed`` of its noise. ``crash_speed``: floor impact
    (m/s) that counts as a collision; ``contact_height``: below this height the vehicle is on the
    ground; ``rest_speed``: below this speed (m/s) it is at rest. ``camera_offset``: the camera
    ahead of the centre (m; None: just ahead of the collision box). ``initial_*``: the pose when
    no world gives one (NED m, rad).
    """

    params: QuadrotorParams = field(default_factory=QuadrotorParams)
    gains: FlightControlGains = field(default_factory=FlightControlGains)
    body_size: Vec3 = (0.32, 0.32, 0.08)
    angular_drag: float = 5.0e-4
    motor_time_constant: float = 0.02
    physics_dt: float = 1.0 / 500.0
    control_rate_hz: float = 250.0
    altitude_source: str = "position"
    range_max: float = 4.0
    range_noise_std: float = 0.0
    seed: int = 0
    crash_speed: float = 2.0
    contact_height: float = 0.02
    rest_speed: float = 0.05
    camera_offset: float | None = None
    initial_position: Vec3 = (0.0, 0.0, 0.0)
    initial_yaw: float = 0.0

    def __post_init__(self) -> None:
        for name in ("physics_dt", "control_rate_hz", "range_max", "crash_speed", "rest_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PybulletQuadConfig.{name} must be a finite value > 0, got {value!r}")
        for name in ("angular_drag", "motor_time_constant", "range_noise_std", "contact_height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"PybulletQuadConfig.{name} must be finite and >= 0, got {value!r}")
        if len(self.body_size) != 3 or not all(math.isfinite(s) and s > 0.0 for s in self.body_size):
            raise ValueError(f"body_size needs three lengths > 0 m, got {self.body_size!r}")
        if self.physics_dt > 0.01:
            raise ValueError(f"physics_dt must be at most 0.01 s, got {self.physics_dt}")
        ratio = 1.0 / (self.control_rate_hz * self.physics_dt)
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f"the control period 1/{self.control_rate_hz} s must be a whole number of physics steps "
                f"of {self.physics_dt} s"
            )
        if self.altitude_source not in _ALTITUDE_SOURCES:
            raise ValueError(f"altitude_source must be one of {_ALTITUDE_SOURCES}, got {self.altitude_source!r}")
        if self.camera_offset is not None and not math.isfinite(self.camera_offset):
            raise ValueError(f"camera_offset must be finite or None, got {self.camera_offset!r}")
        pos = tuple(float(v) for v in self.initial_position)
        if len(pos) != 3 or not all(math.isfinite(v) for v in pos) or pos[2] > 0.0:
            raise ValueError(f"initial_position must be finite with z <= 0 (above the floor), got {pos}")
        if not math.isfinite(self.initial_yaw):
            raise ValueError(f"initial_yaw must be finite, got {self.initial_yaw}")

    @property
    def control_decimation(self) -> int:
        """Physics steps per flight-controller update."""
        return round(1.0 / (self.control_rate_hz * self.physics_dt))


class RangeReading(NamedTuple):
    """One range-finder sample: ``range`` m from the bottom of the vehicle along its down axis,
    ``height`` m above what is below (tilt-compensated), the pybullet ``body`` hit (−1: nothing
    within range; range and height then read ``range_max``)."""

    range: float
    height: float
    body: int


class PybulletQuadrotor:
    """A :class:`~sim_backends.quad.point_mass.VehiclePlant` on pybullet (see the module docstring).

    Without ``world`` the vehicle opens its own DIRECT client with a floor plane and starts at the
    configured pose; with one it flies in ``world.client`` (the world's floor is the floor, every
    other collision body an obstacle) and starts at the world's start pose. Not thread-safe.
    """

    def __init__(self, config: PybulletQuadConfig | None = None, world: World | None = None) -> None:
        self.config = cfg = config if config is not None else PybulletQuadConfig()
        self.world = world
        self.controller = FlightController(cfg.params, cfg.gains)
        self._h = cfg.physics_dt
        self._decimation = cfg.control_decimation
        self._rng = np.random.default_rng(cfg.seed)
        self._alloc = allocation_matrix(cfg.params)
        length, width, height = cfg.body_size
        self._rest_height = height / 2.0  # centre of mass above the floor when resting level
        self._camera_offset = length / 2.0 + 0.01 if cfg.camera_offset is None else cfg.camera_offset

        if world is None:
            self._cid = p.connect(p.DIRECT)
            if self._cid < 0:
                raise RuntimeError("pybullet could not open a DIRECT physics client")
            self._own_client = True
            self._floor = p.loadURDF(
                f"{pybullet_data.getDataPath()}/plane.urdf", useFixedBase=True, physicsClientId=self._cid
            )
        else:
            self._cid = world.client
            self._own_client = False
            self._floor = world.floor
        cid = self._cid
        p.setGravity(0.0, 0.0, -cfg.params.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self._h, numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=cid
        )
        half = (length / 2.0, width / 2.0, height / 2.0)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=(0.15, 0.15, 0.18, 1.0), physicsClientId=cid
        )
        self._body = p.createMultiBody(cfg.params.mass, shape, visual, physicsClientId=cid)
        p.changeDynamics(
            self._body, -1, linearDamping=0.0, angularDamping=0.0, lateralFriction=0.6, restitution=0.0,
            localInertiaDiagonal=cfg.params.inertia, physicsClientId=cid,
        )  # fmt: skip
        self.reset()

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Disconnect the client when the vehicle opened it, else remove the body (idempotent)."""
        if self._cid < 0:
            return
        with contextlib.suppress(Exception):
            if self._own_client:
                p.disconnect(physicsClientId=self._cid)
            else:
                p.removeBody(self._body, physicsClientId=self._cid)
        self._cid = -1

    def __enter__(self) -> PybulletQuadrotor:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: pybullet may already be gone
            if getattr(self, "_own_client", False):
                self.close()

    @property
    def client_id(self) -> int:
        """The pybullet client (−1 once closed)."""
        return self._cid

    @property
    def body_id(self) -> int:
        """The vehicle's pybullet body id."""
        return self._body

    @property
    def floor_id(self) -> int:
        """The floor's pybullet body id."""
        return self._floor

    def reset(self, position: Vec3 | None = None, yaw: float | None = None) -> None:
        """Put the vehicle level and at rest at ``position`` (m, NED; default: the world's start or
        the configured one) with heading ``yaw`` (rad), disarmed, collisions cleared."""
        cfg = self.config
        self._tether: tuple[float, float, float] | None = None
        if position is None:
            position = self.world.start if self.world is not None else cfg.initial_position
        if yaw is None:
            yaw = self.world.start_yaw if self.world is not None else cfg.initial_yaw
        pos = tuple(float(v) for v in position)
        if len(pos) != 3 or not all(math.isfinite(v) for v in pos) or pos[2] > 0.0:
            raise ValueError(f"position must be finite with z <= 0, got {pos}")
        if not math.isfinite(yaw):
            raise ValueError(f"yaw must be finite, got {yaw}")
        self._check_open()
        com = (pos[1], pos[0], self._rest_height - pos[2])
        quat = p.getQuaternionFromEuler((0.0, 0.0, math.pi / 2.0 - yaw))
        p.resetBasePositionAndOrientation(self._body, com, quat, physicsClientId=self._cid)
        p.resetBaseVelocity(self._body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self._cid)
        self._steps = 0
        self._target_time = 0.0
        self._armed = False
        self._collision = False
        self.collisions = 0
        #: (time s, pybullet body id) of every collision: a new contact, or a hard floor impact.
        self.collision_log: list[tuple[float, int]] = []
        self._touching: set[int] = set()
        self._thrust = [0.0] * 4
        self._thrust_cmd = [0.0] * 4
        self._resting = True
        self._range_noise = 0.0
        self._mode = "setpoint"
        self._max_up: float | None = None
        self._max_down: float | None = None
        self._setpoint = Setpoint.hold(pos, wrap_pi(yaw))
        self.last_control: ControlOutput | None = None
        self._resting = self.range_reading().height < cfg.contact_height

    # ------------------------------------------------------------------ VehiclePlant
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def time(self) -> float:
        """Simulated time (s) since the last reset."""
        return self._steps * self._h

    @property
    def collision(self) -> bool:
        return self._collision

    @property
    def mode(self) -> str:
        """What the vehicle flies: ``"setpoint"``, ``"takeoff"`` or ``"land"``."""
        return self._mode

    @property
    def rotor_thrusts(self) -> tuple[float, float, float, float]:
        """The rotors' present thrusts T_1..T_4 (N)."""
        t = self._thrust
        return (t[0], t[1], t[2], t[3])

    def set_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Track ``setpoint``; with neither yaw nor yaw rate the present heading is held."""
        if math.isnan(setpoint.yaw) and math.isnan(setpoint.yaw_rate):
            setpoint = replace(setpoint, yaw=self._yaw())
        self._mode = "setpoint"
        self._setpoint = setpoint
        self._max_up = self._max_down = None

    def takeoff(self, height: float, climb_speed: float) -> None:
        if not (math.isfinite(height) and height > 0.0 and math.isfinite(climb_speed) and climb_speed > 0.0):
            raise ValueError(f"takeoff needs height > 0 m and climb_speed > 0 m/s, got {height}, {climb_speed}")
        x, y, _ = self._ned_position()
        self._mode = "takeoff"
        self._setpoint = Setpoint((x, y, -float(height)), (0.0, 0.0, 0.0), yaw=self._yaw())
        self._max_up = min(self.config.gains.max_speed_up, float(climb_speed))
        self._max_down = None

    def land(self, descent_speed: float) -> None:
        if not (math.isfinite(descent_speed) and descent_speed > 0.0):
            raise ValueError(f"land needs descent_speed > 0 m/s, got {descent_speed}")
        x, y, _ = self._ned_position()
        self._mode = "land"
        self._setpoint = Setpoint((x, y, math.nan), (0.0, 0.0, float(descent_speed)), yaw=self._yaw())
        self._max_up = None
        self._max_down = max(self.config.gains.max_speed_down, float(descent_speed))

    def step(self, dt: float) -> None:
        """Advance by ``dt`` s in fixed physics steps; a remainder carries over to the next call."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0 s, got {dt}")
        self._check_open()
        self._target_time += dt
        n = math.floor(self._target_time / self._h + 1e-6) - self._steps
        for _ in range(max(n, 0)):
            self._physics_step()
            if self._tether is not None:
                _pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
                p.resetBasePositionAndOrientation(self._body, self._tether, orn, physicsClientId=self._cid)
                p.resetBaseVelocity(self._body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self._cid)

    def hold_in_place(self, anchor: Vec3 | None) -> None:
        """A tether of zero length at ``anchor`` (m, NED; None: released): the rotors and the flight
        controller keep working, the body's position is reset to the anchor after every physics step
        and its velocity to zero (the ``body_stuck`` fault)."""
        if anchor is None:
            self._tether = None
            return
        x, y, z = anchor
        self._tether = (float(y), float(x), self._rest_height - float(z))

    def state(self) -> VehicleState:
        self._check_open()
        pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        lin, ang = p.getBaseVelocity(self._body, physicsClientId=self._cid)
        m = p.getMatrixFromQuaternion(orn)
        reading = self._range(pos, m, self._range_noise)
        truth = reading if self._range_noise == 0.0 else self._range(pos, m, 0.0)
        speed = math.sqrt(lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2)
        on_ground = truth.height < self.config.contact_height
        landed = on_ground and (self._resting or not self._armed) and speed < self.config.rest_speed
        return VehicleState(
            time=self.time,
            position=self._to_ned(pos),
            velocity=(lin[1], lin[0], -lin[2]),
            attitude=_attitude(m),
            angular_velocity=_body_rates(m, ang),
            height_above_floor=reading.height,
            landed=bool(landed),
            collision=self._collision,
        )

    # ------------------------------------------------------------------ sensors
    def range_reading(self) -> RangeReading:
        """The downward range finder now (with noise when configured)."""
        self._check_open()
        pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        return self._range(pos, p.getMatrixFromQuaternion(orn), self._range_noise)

    def camera_pose(self) -> Pose:
        """The forward camera's pose: position (m, NED) ``camera_offset`` ahead of the centre along
        the body x axis, and the body attitude (rad)."""
        self._check_open()
        pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        m = p.getMatrixFromQuaternion(orn)
        d = self._camera_offset
        eye = (pos[0] + d * m[0], pos[1] + d * m[3], pos[2] + d * m[6])
        return (eye[1], eye[0], -eye[2]), _attitude(m)

    def render(self, camera: CameraConfig | None = None) -> NDArray[np.uint8]:
        """The forward camera's image (default: the DQN's 84 × 84 grayscale frame)."""
        cam = camera if camera is not None else CameraConfig()
        return render_camera(
            self._cid, self.camera_pose(), cam.width, cam.height, cam.fov_deg, cam.grayscale, cam.near, cam.far
        )

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._cid < 0:
            raise RuntimeError("PybulletQuadrotor is closed")

    def _to_ned(self, pos: tuple[float, ...]) -> Vec3:
        return (float(pos[1]), float(pos[0]), self._rest_height - float(pos[2]))

    def _ned_position(self) -> Vec3:
        pos, _ = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        return self._to_ned(pos)

    def _yaw(self) -> float:
        _, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=self._cid)
        return _attitude(p.getMatrixFromQuaternion(orn))[2]

    def _range(self, pos: tuple[float, ...], m: tuple[float, ...], noise: float) -> RangeReading:
        """The range finder at body position ``pos`` and rotation ``m`` with ``noise`` m added."""
        cfg = self.config
        reach = cfg.range_max + self._rest_height
        down = (-m[2], -m[5], -m[8])  # −z_body in the world
        end = (pos[0] + reach * down[0], pos[1] + reach * down[1], pos[2] + reach * down[2])
        hit = p.rayTest(pos, end, physicsClientId=self._cid)[0]
        body = hit[0]
        if body < 0 or body == self._body:
            return RangeReading(cfg.range_max, cfg.range_max, -1)
        d = hit[2] * reach + noise
        rng = min(max(d - self._rest_height, 0.0), cfg.range_max)
        height = min(max(d * m[8] - self._rest_height, 0.0), cfg.range_max)
        return RangeReading(rng, height, body)

    def _control(self) -> None:
        """One flight-controller update: state in NED, controller, ground logic, rotor commands."""
        cfg = self.config
        cid, body = self._cid, self._body
        if cfg.range_noise_std > 0.0:
            self._range_noise = float(self._rng.normal(0.0, cfg.range_noise_std))
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        m = p.getMatrixFromQuaternion(orn)
        reading = self._range(pos, m, self._range_noise)
        truth = reading if self._range_noise == 0.0 else self._range(pos, m, 0.0)
        on_ground = truth.height < cfg.contact_height  # touching down is physics, not the sensor
        if not self._armed:
            self._resting = on_ground
            self._thrust_cmd = [0.0] * 4
            return
        position = self._to_ned(pos)
        if cfg.altitude_source == "range" and reading.body >= 0:
            position = (position[0], position[1], -reading.height)
        out = self.controller.update(
            self._setpoint, position, (lin[1], lin[0], -lin[2]), _attitude(m), _body_rates(m, ang),
            self._max_up, self._max_down,
        )  # fmt: skip
        self.last_control = out
        self._resting = on_ground and out.velocity_cmd[2] > -0.05
        self._thrust_cmd = [0.0] * 4 if self._resting else list(out.rotor_thrusts)

    def _physics_step(self) -> None:
        cfg = self.config
        cid, body = self._cid, self._body
        if self._steps % self._decimation == 0:
            self._control()
        tau = cfg.motor_time_constant
        alpha = 1.0 if tau == 0.0 else 1.0 - math.exp(-self._h / tau)
        thrust = self._thrust
        for i in range(4):
            thrust[i] += alpha * (self._thrust_cmd[i] - thrust[i])
        wrench = self._alloc @ np.array(thrust)  # T, τ_x, τ_y, τ_z (FRD)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        m = p.getMatrixFromQuaternion(orn)
        # Body (FLU) velocity and rates.
        vb = [m[0] * lin[0] + m[3] * lin[1] + m[6] * lin[2], m[1] * lin[0] + m[4] * lin[1] + m[7] * lin[2],
              m[2] * lin[0] + m[5] * lin[1] + m[8] * lin[2]]  # fmt: skip
        wb = [m[0] * ang[0] + m[3] * ang[1] + m[6] * ang[2], m[1] * ang[0] + m[4] * ang[1] + m[7] * ang[2],
              m[2] * ang[0] + m[5] * ang[1] + m[8] * ang[2]]  # fmt: skip
        c = cfg.params.linear_drag
        f = (-c[0] * vb[0], -c[1] * vb[1], float(wrench[0]) - c[2] * vb[2])
        cw = cfg.angular_drag
        t = (float(wrench[1]) - cw * wb[0], -float(wrench[2]) - cw * wb[1], -float(wrench[3]) - cw * wb[2])
        fw = (m[0] * f[0] + m[1] * f[1] + m[2] * f[2], m[3] * f[0] + m[4] * f[1] + m[5] * f[2],
              m[6] * f[0] + m[7] * f[1] + m[8] * f[2])  # fmt: skip
        tw = (m[0] * t[0] + m[1] * t[1] + m[2] * t[2], m[3] * t[0] + m[4] * t[1] + m[5] * t[2],
              m[6] * t[0] + m[7] * t[1] + m[8] * t[2])  # fmt: skip
        p.applyExternalForce(body, -1, fw, pos, p.WORLD_FRAME, physicsClientId=cid)
        p.applyExternalTorque(body, -1, tw, p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        self._steps += 1
        self._check_contacts(lin)

    def _check_contacts(self, lin_before: tuple[float, ...]) -> None:
        cfg = self.config
        contacts = p.getContactPoints(bodyA=self._body, physicsClientId=self._cid)
        touching = {c[2] for c in contacts}
        if not touching:
            self._touching = touching
            return
        lin, _ = p.getBaseVelocity(self._body, physicsClientId=self._cid)
        moving = max(math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) for v in (lin, lin_before)) > cfg.rest_speed
        flying = self._armed or moving
        for other in sorted(touching):
            new = other not in self._touching
            if other == self._floor:
                hit = new and -lin_before[2] > cfg.crash_speed
            else:  # a new contact in flight, or one made at rest once the vehicle flies
                hit = flying and (new or not self._collision)
            if hit:
                self._collision = True
                self.collisions += 1
                self.collision_log.append((self.time, other))
        self._touching = touching


def _attitude(m: tuple[float, ...]) -> Vec3:
    """Roll, pitch, yaw (rad, NED Z-Y-X) of a pybullet rotation (row-major R_enu←flu)."""
    # R_ned←frd = T·R·B: [[m10, −m11, −m12], [m00, −m01, −m02], [−m20, m21, m22]]
    roll = math.atan2(m[7], m[8])
    pitch = math.asin(min(max(m[6], -1.0), 1.0))
    yaw = math.atan2(m[0], m[3])
    return (roll, pitch, wrap_pi(yaw))


def _body_rates(m: tuple[float, ...], ang: tuple[float, ...]) -> Vec3:
    """FRD body rates p, q, r (rad/s) from a pybullet world angular velocity (ENU, rad/s)."""
    wx = m[0] * ang[0] + m[3] * ang[1] + m[6] * ang[2]
    wy = m[1] * ang[0] + m[4] * ang[1] + m[7] * ang[2]
    wz = m[2] * ang[0] + m[5] * ang[1] + m[8] * ang[2]
    return (wx, -wy, -wz)
