"""PI kinematic tracking law of the MWOR (paper system 2, eq. 6), with anti-windup and
wheel-speed saturation.

    ω = (1/r)·J⁺(θ)·(−K_p·e − K_I·∫e dt + ẋ_d),    e = [x − x_d, y − y_d, wrap(θ − θ_d)]

In the unsaturated case the closed loop is ė = −K_p·e − K_I·∫e (eq. 7), asymptotically stable
for positive diagonal gains: each axis has the characteristic polynomial s² + k_p·s + k_i.
When the wheel speeds exceed the motors' limit, all four are scaled by one factor (the
direction of motion is kept) and the integrator is frozen for that step (conditional
integration), so it does not wind up while the robot cannot follow; it is also clamped to
``integral_limit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from onboard.control.mecanum import (
    MecanumGeometry,
    saturate_wheel_speeds,
    wheel_to_body_velocity,
    world_to_wheel_speeds,
)
from onboard.control.trajectories import Reference

Vector = NDArray[np.float64]


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [−π, π) (rad)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class PITrackingConfig:
    """Gains per axis (x, y, θ): K_p (1/s), K_I (1/s²); integral clamp (m·s, m·s, rad·s)."""

    kp: tuple[float, float, float] = (3.0, 3.0, 3.0)
    ki: tuple[float, float, float] = (1.5, 1.5, 1.5)
    integral_limit: tuple[float, float, float] = (0.1, 0.1, 0.2)
    wheel_speed_limit: float | None = field(default=None)

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "integral_limit"):
            values = getattr(self, name)
            if len(values) != 3 or any(not (v >= 0.0 and math.isfinite(v)) for v in values):
                raise ValueError(f"PITrackingConfig.{name} must be three finite values >= 0, got {values!r}")
        if self.wheel_speed_limit is not None and not self.wheel_speed_limit > 0.0:
            raise ValueError("PITrackingConfig.wheel_speed_limit must be > 0 rad/s")


@dataclass(frozen=True)
class TrackingCommand:
    """One step of the law: wheel speeds (rad/s), the body velocity they make (m/s, m/s, rad/s),
    the world velocity asked for before saturation, the error e and whether it saturated."""

    wheel_speeds: Vector
    body_velocity: Vector
    world_velocity: Vector
    error: Vector
    integral: Vector
    saturation_scale: float

    @property
    def saturated(self) -> bool:
        return self.saturation_scale < 1.0


class PITrackingController:
    """Stateful PI tracking law; call ``update`` once per control tick."""

    def __init__(self, config: PITrackingConfig, geometry: MecanumGeometry) -> None:
        self.config = config
        self.geometry = geometry
        self._kp = np.asarray(config.kp, dtype=np.float64)
        self._ki = np.asarray(config.ki, dtype=np.float64)
        self._limit = np.asarray(config.integral_limit, dtype=np.float64)
        self._wheel_limit = config.wheel_speed_limit or geometry.max_wheel_speed
        self._integral = np.zeros(3)

    def reset(self) -> None:
        """Zero the integrator (e.g. when tracking restarts)."""
        self._integral = np.zeros(3)

    @property
    def integral(self) -> Vector:
        return self._integral.copy()

    def error(self, pose: Vector, reference: Reference) -> Vector:
        """Tracking error e = pose − pose_d, heading wrapped (m, m, rad)."""
        e = np.asarray(pose, dtype=np.float64) - reference.pose
        e[2] = wrap_angle(float(e[2]))
        return e

    def update(self, pose: Vector, reference: Reference, dt: float) -> TrackingCommand:
        """Wheel speeds for the measured ``pose`` [x, y, θ] against ``reference``; ``dt`` (s) is the
        time since the previous update (integration step)."""
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be three finite values, got {pose!r}")
        e = self.error(pose, reference)
        candidate = np.clip(self._integral + e * dt, -self._limit, self._limit)
        world = -self._kp * e - self._ki * candidate + reference.velocity
        wheels = world_to_wheel_speeds(world, float(pose[2]), self.geometry)
        wheels, scale = saturate_wheel_speeds(wheels, self._wheel_limit)
        if scale >= 1.0:
            self._integral = candidate
        body = wheel_to_body_velocity(wheels, self.geometry)
        return TrackingCommand(wheels, body, world, e, self._integral.copy(), scale)
