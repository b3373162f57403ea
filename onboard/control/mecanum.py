"""Mecanum kinematics of the MWOR (paper system 2, eqs. 1–3).

Wheel order 1..4 = front-left, front-right, rear-left, rear-right; rollers in the "X"
arrangement seen from above. ``J(θ)`` maps the four wheels' rim speeds v_i = r·ω_i (m/s) to the
world-frame velocity [ẋ, ẏ, θ̇] (m/s, m/s, rad/s):

    J(θ) = 1/4 · [[√2 sin θ₁,  √2 cos θ₁,  √2 cos θ₁,  √2 sin θ₁],
                  [−√2 cos θ₁, √2 sin θ₁,  √2 sin θ₁, −√2 cos θ₁],
                  [−1/(L+l),   1/(L+l),   −1/(L+l),    1/(L+l)]],   θ₁ = θ + π/4,

with L and l the half wheelbase and half track (m). Its Moore–Penrose pseudo-inverse
J⁺ = Jᵀ(JJᵀ)⁻¹ is exactly the printed J⁺ of eq. 3 (rows [√2 sin θ₁, −√2 cos θ₁, ∓(L+l)] …),
so J·J⁺ = I₃ holds for rim speeds; angular wheel speeds need the 1/r of eq. 6
(ω = J⁺·ẋ / r), which the printed J⁺ leaves out. ``tests/test_mecanum_kinematics.py``
checks both statements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vector = NDArray[np.float64]


@dataclass(frozen=True)
class MecanumGeometry:
    """Wheel radius, half wheelbase L and half track l (m), and the wheel-speed limit (rad/s)."""

    wheel_radius: float = 0.04
    half_length: float = 0.10
    half_width: float = 0.12
    max_wheel_speed: float = 20.0

    def __post_init__(self) -> None:
        for name in ("wheel_radius", "half_length", "half_width", "max_wheel_speed"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"MecanumGeometry.{name} must be > 0, got {getattr(self, name)!r}")

    @property
    def lever(self) -> float:
        """L + l (m): the yaw lever arm of each wheel in the kinematics."""
        return self.half_length + self.half_width


def jacobian(theta: float, geometry: MecanumGeometry) -> Vector:
    """J(θ), 3×4: wheel rim speeds (m/s) → world velocity [ẋ, ẏ, θ̇]."""
    t1 = theta + math.pi / 4.0
    s = math.sqrt(2.0) * math.sin(t1)
    c = math.sqrt(2.0) * math.cos(t1)
    k = 1.0 / geometry.lever
    return 0.25 * np.array([[s, c, c, s], [-c, s, s, -c], [-k, k, -k, k]], dtype=np.float64)


def jacobian_pinv(theta: float, geometry: MecanumGeometry) -> Vector:
    """J⁺(θ), 4×3: world velocity [ẋ, ẏ, θ̇] → wheel rim speeds (m/s); J·J⁺ = I₃."""
    t1 = theta + math.pi / 4.0
    s = math.sqrt(2.0) * math.sin(t1)
    c = math.sqrt(2.0) * math.cos(t1)
    a = geometry.lever
    return np.array([[s, -c, -a], [c, s, a], [c, s, -a], [s, -c, a]], dtype=np.float64)


def body_to_wheel_speeds(vx: float, vy: float, wz: float, geometry: MecanumGeometry) -> Vector:
    """Body velocity (m/s, m/s, rad/s) → the four wheels' angular speeds (rad/s)."""
    return jacobian_pinv(0.0, geometry) @ np.array([vx, vy, wz]) / geometry.wheel_radius


def wheel_to_body_velocity(wheel_speeds: Vector, geometry: MecanumGeometry) -> Vector:
    """Four wheels' angular speeds (rad/s) → body velocity [vx, vy, ωz] (m/s, m/s, rad/s)."""
    return jacobian(0.0, geometry) @ (np.asarray(wheel_speeds, dtype=np.float64) * geometry.wheel_radius)


def world_to_wheel_speeds(world_velocity: Vector, theta: float, geometry: MecanumGeometry) -> Vector:
    """World velocity [ẋ, ẏ, θ̇] at heading θ (rad) → wheel angular speeds (rad/s), eq. 6's (1/r)·J⁺."""
    return jacobian_pinv(theta, geometry) @ np.asarray(world_velocity, dtype=np.float64) / geometry.wheel_radius


def wheel_to_world_velocity(wheel_speeds: Vector, theta: float, geometry: MecanumGeometry) -> Vector:
    """Wheel angular speeds (rad/s) at heading θ (rad) → world velocity [ẋ, ẏ, θ̇], eq. 1."""
    return jacobian(theta, geometry) @ (np.asarray(wheel_speeds, dtype=np.float64) * geometry.wheel_radius)


def saturate_wheel_speeds(wheel_speeds: Vector, limit: float) -> tuple[Vector, float]:
    """Scale all four speeds by one factor so none exceeds ``limit`` (rad/s); keeps the direction.

    Returns the scaled speeds and the factor applied (1.0 when nothing saturated).
    """
    speeds = np.asarray(wheel_speeds, dtype=np.float64)
    peak = float(np.max(np.abs(speeds))) if speeds.size else 0.0
    if peak <= limit or peak == 0.0:
        return speeds.copy(), 1.0
    scale = limit / peak
    return speeds * scale, scale
