"""What the simulated flight controller commands and reads (:class:`VehiclePlant`), and a simple
stand-in vehicle (:class:`PointMassVehicle`) so that the autopilot runs without a physics engine.

Frames: local NED (x north/forward, y east/right, z down; m), the floor is the plane z = 0, so a
vehicle in the air has z < 0 and height above the floor ``-z``. Yaw is the heading from north,
clockwise seen from above (rad, wrapped to (-π, π]); roll right and pitch nose-up are positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

Vec3 = tuple[float, float, float]
_NAN3: Vec3 = (math.nan, math.nan, math.nan)


def wrap_pi(angle: float) -> float:
    """``angle`` (rad) wrapped to (-π, π]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def _vec3(value: Vec3, what: str) -> Vec3:
    if len(value) != 3:
        raise ValueError(f"{what} needs 3 components (NED), got {len(value)}")
    out = (float(value[0]), float(value[1]), float(value[2]))
    if any(math.isinf(v) for v in out):
        raise ValueError(f"{what} must be finite or NaN (unused), got {out}")
    return out


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A trajectory setpoint in local NED (PX4's trajectory_setpoint semantics).

    Per axis: a finite ``position`` component (m) is tracked, with the ``velocity`` component as
    feed-forward when finite; a NaN position component makes that axis track ``velocity`` (m/s).
    Every axis needs one of the two. Heading: a finite ``yaw`` (rad) is tracked; otherwise a
    finite ``yaw_rate`` (rad/s); with both NaN the current heading is kept.
    """

    position: Vec3 = _NAN3
    velocity: Vec3 = _NAN3
    yaw: float = math.nan
    yaw_rate: float = math.nan

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "velocity"))
        for axis, (p, v) in enumerate(zip(self.position, self.velocity, strict=True)):
            if math.isnan(p) and math.isnan(v):
                raise ValueError(f"axis {'xyz'[axis]}: needs a position or a velocity")
        for name in ("yaw", "yaw_rate"):
            value = float(getattr(self, name))
            if math.isinf(value):
                raise ValueError(f"{name} must be finite or NaN, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def hold(cls, position: Vec3, yaw: float = math.nan) -> Setpoint:
        """Hold ``position`` (m, NED) at heading ``yaw`` (rad; NaN keeps the current one)."""
        return cls(position=position, velocity=(0.0, 0.0, 0.0), yaw=yaw)


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The vehicle as its flight controller estimates it (the simulation: ground truth).

    ``position`` m and ``velocity`` m/s in local NED; ``attitude`` roll, pitch, yaw (rad);
    ``angular_velocity`` body rates p, q, r (rad/s); ``height_above_floor`` m (what a downward
    range finder measures); ``landed``: resting on the floor (motors idle or off); ``collision``:
    the vehicle hit something (sticky until the plant is reset); ``time`` the plant's s.
    """

    time: float
    position: Vec3
    velocity: Vec3
    attitude: Vec3
    angular_velocity: Vec3
    height_above_floor: float
    landed: bool
    collision: bool

    @property
    def in_air(self) -> bool:
        return not self.landed


@runtime_checkable
class VehiclePlant(Protocol):
    """A multicopter with its low-level flight controller, as the autopilot commands it.

    The autopilot decides modes, takeoff, landing and failsafes; the plant flies whatever it was
    last told (each call replaces the previous target) and never steps itself: the simulation
    calls :meth:`step` (or a clock listener does).
    """

    def set_armed(self, armed: bool) -> None:
        """Motors on (armed) or off; a vehicle disarmed in the air falls."""
        ...

    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Track a position / velocity / heading setpoint (offboard and position hold)."""
        ...

    def takeoff(self, height: float, climb_speed: float) -> None:
        """Climb vertically above the current x, y to ``height`` m above the floor, at most
        ``climb_speed`` m/s, then hold there."""
        ...

    def land(self, descent_speed: float) -> None:
        """Descend vertically above the current x, y at ``descent_speed`` m/s until on the floor."""
        ...

    def step(self, dt: float) -> None:
        """Advance the vehicle by ``dt`` s."""
        ...

    def state(self) -> VehicleState:
        """The current state."""
        ...


@dataclass(frozen=True, slots=True)
class PointMassConfig:
    """Limits and gains of :class:`PointMassVehicle` (SI units: m, s, rad).

    ``velocity_time_constant`` is the first-order lag of the velocity behind its command;
    ``position_gain`` (1/s) turns a position error into a velocity command; ``crash_speed`` is
    the floor impact speed above which ``collision`` is set; ``contact_height`` the height below
    which the vehicle touches the floor; ``substep`` the longest integration step.
    """

    max_speed_xy: float = 3.0
    max_speed_up: float = 3.0
    max_speed_down: float = 2.0
    max_accel: float = 4.0
    velocity_time_constant: float = 0.15
    position_gain: float = 1.2
    yaw_gain: float = 2.5
    max_yaw_rate: float = 2.0
    max_tilt: float = math.radians(35.0)
    crash_speed: float = 2.0
    contact_height: float = 0.02
    gravity: float = 9.81
    substep: float = 0.005
    initial_position: Vec3 = (0.0, 0.0, 0.0)
    initial_yaw: float = 0.0

    def __post_init__(self) -> None:
        positive = (
            "max_speed_xy", "max_speed_up", "max_speed_down", "max_accel", "velocity_time_constant",
            "position_gain", "yaw_gain", "max_yaw_rate", "max_tilt", "crash_speed", "gravity", "substep",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite value > 0, got {value}")
        if not (math.isfinite(self.contact_height) and self.contact_height >= 0.0):
            raise ValueError(f"contact_height must be >= 0 m, got {self.contact_height}")
        pos = _vec3(self.initial_position, "initial_position")
        if any(math.isnan(v) for v in pos) or pos[2] > 0.0:
            raise ValueError(f"initial_position must be finite with z <= 0 (above the floor), got {pos}")
        if not math.isfinite(self.initial_yaw):
            raise ValueError(f"initial_yaw must be finite, got {self.initial_yaw}")


class PointMassVehicle:
    """First-order kinematic point mass that tracks setpoints within speed and acceleration limits.

    The velocity follows its command with a first-order lag (time constant, acceleration limit);
    the command comes from the setpoint (position error × gain + feed-forward, or the velocity
    itself), clipped to the speed limits. Roll and pitch are the tilt that the horizontal
    acceleration would need; the floor z = 0 stops the vehicle (faster than ``crash_speed`` is a
    collision). Disarmed in the air it falls freely. Not thread-safe.
    """

    def __init__(self, config: PointMassConfig | None = None) -> None:
        self.config = config if config is not None else PointMassConfig()
        self.reset()

    def reset(self, position: Vec3 | None = None, yaw: float | None = None) -> None:
        """Put the vehicle at rest at ``position`` (default: the configured one), disarmed."""
        cfg = self.config
        p = _vec3(position if position is not None else cfg.initial_position, "position")
        if any(math.isnan(v) for v in p) or p[2] > 0.0:
            raise ValueError(f"position must be finite with z <= 0, got {p}")
        self._time = 0.0
        self._p = np.array(p, dtype=np.float64)
        self._v = np.zeros(3)
        self._yaw = wrap_pi(float(cfg.initial_yaw if yaw is None else yaw))
        self._rates = np.zeros(3)
        self._roll = 0.0
        self._pitch = 0.0
        self._armed = False
        self._collision = False
        self.collisions = 0
        self._mode = "setpoint"
        self._setpoint = Setpoint.hold(p)
        self._target = self._p.copy()
        self._climb_speed = cfg.max_speed_up
        self._descent_speed = cfg.max_speed_down
        self._resting = self._on_floor()
        self._tether: np.ndarray | None = None

    def hold_in_place(self, anchor: Vec3 | None) -> None:
        """A tether of zero length at ``anchor`` (m, NED; None: released): the vehicle keeps arming,
        spinning up and commanding, but its body stays where it is (the ``body_stuck`` fault)."""
        self._tether = None if anchor is None else np.array(_vec3(anchor, "anchor"), dtype=np.float64)

    # ------------------------------------------------------------------ commands
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def time(self) -> float:
        """Simulated time (s) since the last reset."""
        return self._time

    def set_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def set_setpoint(self, setpoint: Setpoint) -> None:
        self._mode = "setpoint"
        self._setpoint = setpoint

    def takeoff(self, height: float, climb_speed: float) -> None:
        if not (math.isfinite(height) and height > 0.0 and math.isfinite(climb_speed) and climb_speed > 0.0):
            raise ValueError(f"takeoff needs height > 0 m and climb_speed > 0 m/s, got {height}, {climb_speed}")
        self._mode = "takeoff"
        self._target = np.array([self._p[0], self._p[1], -float(height)])
        self._climb_speed = float(climb_speed)

    def land(self, descent_speed: float) -> None:
        if not (math.isfinite(descent_speed) and descent_speed > 0.0):
            raise ValueError(f"land needs descent_speed > 0 m/s, got {descent_speed}")
        self._mode = "land"
        self._target = self._p.copy()
        self._descent_speed = float(descent_speed)

    # ------------------------------------------------------------------ physics
    def _on_floor(self) -> bool:
        return bool(self._p[2] >= -self.config.contact_height)

    def _velocity_command(self) -> tuple[np.ndarray, float]:
        """Velocity command (m/s, NED) and yaw-rate command (rad/s) for the current target."""
        cfg = self.config
        kp = cfg.position_gain
        up, down = cfg.max_speed_up, cfg.max_speed_down
        yaw_target, yaw_rate = math.nan, 0.0
        if self._mode == "setpoint":
            sp = self._setpoint
            cmd = np.zeros(3)
            for i in range(3):
                p, v = sp.position[i], sp.velocity[i]
                if math.isnan(p):
                    cmd[i] = v
                else:
                    cmd[i] = kp * (p - self._p[i]) + (0.0 if math.isnan(v) else v)
            yaw_target = sp.yaw
            if math.isnan(yaw_target) and not math.isnan(sp.yaw_rate):
                yaw_rate = sp.yaw_rate
        else:
            cmd = kp * (self._target - self._p)
            if self._mode == "takeoff":
                up = min(up, self._climb_speed)
            else:  # land: hold x, y and sink at the descent speed
                cmd[2] = self._descent_speed
                down = max(down, self._descent_speed)
        horizontal = math.hypot(cmd[0], cmd[1])
        if horizontal > cfg.max_speed_xy:
            cmd[:2] *= cfg.max_speed_xy / horizontal
        cmd[2] = min(max(cmd[2], -up), down)
        if not math.isnan(yaw_target):
            yaw_rate = cfg.yaw_gain * wrap_pi(yaw_target - self._yaw)
        yaw_rate = min(max(yaw_rate, -cfg.max_yaw_rate), cfg.max_yaw_rate)
        return cmd, yaw_rate

    def step(self, dt: float) -> None:
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f"dt must be finite and >= 0 s, got {dt}")
        remaining = float(dt)
        while remaining > 1e-12:
            h = min(self.config.substep, remaining)
            self._substep(h)
            if self._tether is not None:
                self._p[:] = self._tether
                self._v[:] = 0.0
            remaining -= h
        self._time += dt

    def _substep(self, h: float) -> None:
        cfg = self.config
        roll0, pitch0, yaw0 = self._roll, self._pitch, self._yaw
        accel = np.zeros(3)
        yaw_rate = 0.0
        if self._armed:
            cmd, yaw_rate = self._velocity_command()
            # Resting on the floor: the motors idle until the command lifts the vehicle.
            self._resting = self._on_floor() and cmd[2] > -0.05
            if self._resting:
                self._v[:] = 0.0
                yaw_rate = 0.0
            else:
                accel = (cmd - self._v) / cfg.velocity_time_constant
                norm = float(np.linalg.norm(accel))
                if norm > cfg.max_accel:
                    accel *= cfg.max_accel / norm
        else:
            self._resting = self._on_floor() and self._v[2] >= 0.0 and self._p[2] >= 0.0
            if self._resting:
                self._v[:] = 0.0
            else:
                accel = np.array([0.0, 0.0, cfg.gravity])
        self._v += accel * h
        self._p += self._v * h
        self._yaw = wrap_pi(self._yaw + yaw_rate * h)
        if self._p[2] > 0.0:  # the floor
            impact = float(self._v[2])
            if impact > cfg.crash_speed:
                self._collision = True
                self.collisions += 1
            self._p[2] = 0.0
            self._v[2] = min(self._v[2], 0.0)
            if not self._armed or self._mode != "setpoint" or impact > cfg.crash_speed:
                self._v[:2] = 0.0
        if self._resting or (not self._armed and self._on_floor()):
            self._roll = self._pitch = 0.0
        else:
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            forward = c * accel[0] + s * accel[1]
            right = -s * accel[0] + c * accel[1]
            tilt = cfg.max_tilt
            self._pitch = min(max(-math.atan2(forward, cfg.gravity), -tilt), tilt) if self._armed else self._pitch
            self._roll = min(max(math.atan2(right, cfg.gravity), -tilt), tilt) if self._armed else self._roll
        self._rates = np.array([(self._roll - roll0) / h, (self._pitch - pitch0) / h, wrap_pi(self._yaw - yaw0) / h])

    def state(self) -> VehicleState:
        p, v, r = self._p, self._v, self._rates
        landed = self._on_floor() and (self._resting or not self._armed) and abs(float(v[2])) < 1e-9
        return VehicleState(
            time=self._time,
            position=(float(p[0]), float(p[1]), float(p[2])),
            velocity=(float(v[0]), float(v[1]), float(v[2])),
            attitude=(self._roll, self._pitch, self._yaw),
            angular_velocity=(float(r[0]), float(r[1]), float(r[2])),
            height_above_floor=max(0.0, -float(p[2])),
            landed=bool(landed),
            collision=self._collision,
        )
