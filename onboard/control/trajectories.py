"""C¹ reference trajectories for the kinematic tracking law, with their time derivatives.

Each trajectory gives, at time t (s), the desired pose [x_d, y_d, θ_d] (m, m, rad) and its
derivative [ẋ_d, ẏ_d, θ̇_d] (m/s, m/s, rad/s) in the world frame. Paths start at the origin
at t = 0 so the robot can start there. The heading either stays fixed (the Mecanum base is
omnidirectional) or follows the path tangent; a tangent-heading path is turned so that it
starts along the start heading θ₀.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

Vector = NDArray[np.float64]
HeadingMode = Literal["fixed", "tangent"]


@dataclass(frozen=True)
class Reference:
    """Desired pose (m, m, rad) and its time derivative (m/s, m/s, rad/s) at one time."""

    pose: Vector
    velocity: Vector


class Trajectory(Protocol):
    duration: float

    def at(self, t: float) -> Reference: ...


def _with_heading(
    pos: tuple[float, float], vel: tuple[float, float], acc: tuple[float, float], heading: HeadingMode,
    theta0: float, start_direction: tuple[float, float],
) -> Reference:
    """Attach the heading. ``fixed``: θ_d = theta0. ``tangent``: θ_d follows the velocity, and the
    path is rotated about the origin so that its initial tangent (``start_direction``, the path's
    derivative at s = 0) points along theta0: the robot starts facing along the path, with no
    heading step at t = 0."""
    if heading == "fixed":
        return Reference(np.array([pos[0], pos[1], theta0]), np.array([vel[0], vel[1], 0.0]))
    rot = theta0 - math.atan2(start_direction[1], start_direction[0])
    c, s = math.cos(rot), math.sin(rot)
    pos = (c * pos[0] - s * pos[1], s * pos[0] + c * pos[1])
    vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1])
    acc = (c * acc[0] - s * acc[1], s * acc[0] + c * acc[1])
    speed_sq = vel[0] ** 2 + vel[1] ** 2
    if speed_sq > 1e-300:
        theta = math.atan2(vel[1], vel[0])
        omega = (vel[0] * acc[1] - vel[1] * acc[0]) / speed_sq
    else:
        theta, omega = theta0, 0.0
    return Reference(np.array([pos[0], pos[1], theta]), np.array([vel[0], vel[1], omega]))


def _smooth_start(t: float, ramp: float) -> tuple[float, float, float]:
    """Time warp s(t) with s(0)=0, ṡ(0)=0, ṡ=1 after ``ramp`` s: returns (s, ṡ, s̈).

    A quintic blend makes the reference start from rest, so the robot at rest on the start
    point sees no velocity step (C¹ in the pose, continuous velocity).
    """
    if ramp <= 0.0 or t >= ramp:
        return t - ramp / 2.0 if ramp > 0.0 else t, 1.0, 0.0
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    u = t / ramp
    # ṡ = 10u³ − 15u⁴ + 6u⁵ (smoothstep of order 5), s = ∫ṡ dt
    sdot = 10 * u**3 - 15 * u**4 + 6 * u**5
    s = ramp * (2.5 * u**4 - 3 * u**5 + u**6)
    sddot = (30 * u**2 - 60 * u**3 + 30 * u**4) / ramp
    return s, sdot, sddot


@dataclass(frozen=True)
class Line:
    """Straight line from the origin at ``speed`` (m/s) along ``direction`` (rad)."""

    speed: float = 0.3
    direction: float = 0.0
    duration: float = 10.0
    ramp: float = 1.0
    heading: HeadingMode = "fixed"
    theta0: float = 0.0

    def at(self, t: float) -> Reference:
        s, sd, sdd = _smooth_start(t, self.ramp)
        c, si = math.cos(self.direction), math.sin(self.direction)
        v = self.speed
        return _with_heading((v * s * c, v * s * si), (v * sd * c, v * sd * si),
                             (v * sdd * c, v * sdd * si), self.heading, self.theta0, (c, si))


@dataclass(frozen=True)
class Circle:
    """Circle of ``radius`` (m) through the origin, centre on +y, at ``speed`` (m/s), CCW."""

    radius: float = 1.0
    speed: float = 0.3
    duration: float = 30.0
    ramp: float = 1.0
    heading: HeadingMode = "fixed"
    theta0: float = 0.0

    def at(self, t: float) -> Reference:
        s, sd, sdd = _smooth_start(t, self.ramp)
        w = self.speed / self.radius
        a = w * s
        r = self.radius
        pos = (r * math.sin(a), r * (1.0 - math.cos(a)))
        dp_da = (r * math.cos(a), r * math.sin(a))
        d2p_da2 = (-r * math.sin(a), r * math.cos(a))
        adot, addot = w * sd, w * sdd
        vel = (dp_da[0] * adot, dp_da[1] * adot)
        acc = (d2p_da2[0] * adot**2 + dp_da[0] * addot, d2p_da2[1] * adot**2 + dp_da[1] * addot)
        return _with_heading(pos, vel, acc, self.heading, self.theta0, (1.0, 0.0))


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono through the origin: x = a·sin φ, y = (b/2)·sin 2φ, φ = 2π·s/period.

    With a = 1.0 m, b = 0.8 m and an 18.4 s period the mean speed is 0.300 m/s and the peak
    0.44 m/s (``mean_speed()`` gives it exactly).
    """

    half_length: float = 1.0
    half_width: float = 0.8
    period: float = 18.4
    duration: float = 30.0
    ramp: float = 1.0
    heading: HeadingMode = "fixed"
    theta0: float = 0.0

    def at(self, t: float) -> Reference:
        s, sd, sdd = _smooth_start(t, self.ramp)
        k = 2.0 * math.pi / self.period
        phi, phid, phidd = k * s, k * sd, k * sdd
        a, b = self.half_length, self.half_width
        pos = (a * math.sin(phi), 0.5 * b * math.sin(2 * phi))
        d1 = (a * math.cos(phi), b * math.cos(2 * phi))
        d2 = (-a * math.sin(phi), -2.0 * b * math.sin(2 * phi))
        vel = (d1[0] * phid, d1[1] * phid)
        acc = (d2[0] * phid**2 + d1[0] * phidd, d2[1] * phid**2 + d1[1] * phidd)
        return _with_heading(pos, vel, acc, self.heading, self.theta0, (a, b))

    def mean_speed(self, samples: int = 4000) -> float:
        """Mean speed over one period after the start ramp (m/s)."""
        phi = np.linspace(0.0, 2 * math.pi, samples, endpoint=False)
        k = 2.0 * math.pi / self.period
        vx = self.half_length * np.cos(phi) * k
        vy = self.half_width * np.cos(2 * phi) * k
        return float(np.mean(np.hypot(vx, vy)))


@dataclass(frozen=True)
class RoundedSquare:
    """Square of ``side`` (m) with corners rounded to ``corner_radius`` (m), driven at ``speed``
    (m/s) CCW from the origin (the middle of the bottom edge). Straight and arc pieces join
    with matching tangents, so the path is C¹ and the speed constant after the start ramp."""

    side: float = 1.5
    corner_radius: float = 0.3
    speed: float = 0.3
    duration: float = 30.0
    ramp: float = 1.0
    heading: HeadingMode = "fixed"
    theta0: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 < self.corner_radius <= self.side / 2.0:
            raise ValueError("RoundedSquare.corner_radius must be in (0, side/2]")

    @property
    def perimeter(self) -> float:
        straight = self.side - 2.0 * self.corner_radius
        return 4.0 * straight + 2.0 * math.pi * self.corner_radius

    def _point(self, d: float) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """Position, unit tangent and curvature vector at arc length d (m) from the start."""
        rc = self.corner_radius
        straight = self.side - 2.0 * rc
        arc = 0.5 * math.pi * rc
        d = d % self.perimeter
        half = straight / 2.0
        # Walk: half bottom edge, then (corner, edge) × 3, corner, half bottom edge.
        x, y, heading = 0.0, 0.0, 0.0
        pieces = [("line", half)] + [("arc", arc), ("line", straight)] * 3 + [("arc", arc), ("line", half)]
        for index, (kind, length) in enumerate(pieces):
            if d <= length or index == len(pieces) - 1:
                if kind == "line":
                    c, s = math.cos(heading), math.sin(heading)
                    return (x + c * d, y + s * d), (c, s), (0.0, 0.0)
                ang = heading + d / rc
                cx, cy = x - rc * math.sin(heading), y + rc * math.cos(heading)
                pos = (cx + rc * math.sin(ang), cy - rc * math.cos(ang))
                tan = (math.cos(ang), math.sin(ang))
                curv = (-math.sin(ang) / rc, math.cos(ang) / rc)
                return pos, tan, curv
            if kind == "line":
                x += math.cos(heading) * length
                y += math.sin(heading) * length
            else:
                cx, cy = x - rc * math.sin(heading), y + rc * math.cos(heading)
                heading += math.pi / 2.0
                x, y = cx + rc * math.sin(heading), cy - rc * math.cos(heading)
            d -= length
        return (x, y), (math.cos(heading), math.sin(heading)), (0.0, 0.0)

    def at(self, t: float) -> Reference:
        s, sd, sdd = _smooth_start(t, self.ramp)
        v = self.speed
        pos, tan, curv = self._point(v * s)
        ddot, dddot = v * sd, v * sdd
        vel = (tan[0] * ddot, tan[1] * ddot)
        acc = (curv[0] * ddot**2 + tan[0] * dddot, curv[1] * ddot**2 + tan[1] * dddot)
        return _with_heading(pos, vel, acc, self.heading, self.theta0, (1.0, 0.0))


TRAJECTORIES: dict[str, type] = {
    "line": Line,
    "circle": Circle,
    "figure_eight": FigureEight,
    "rounded_square": RoundedSquare,
}


def make_trajectory(kind: str, **params: float | str) -> Trajectory:
    """Build a trajectory by name ('line', 'circle', 'figure_eight', 'rounded_square')."""
    try:
        cls = TRAJECTORIES[kind]
    except KeyError:
        raise ValueError(f"unknown trajectory {kind!r}; choose one of {sorted(TRAJECTORIES)}") from None
    return cls(**params)
