"""What a simulated device firmware needs from the physics behind it.

Frames: world x forward, y left, z up; yaw θ counter-clockwise from x (rad). The body frame
coincides with the world frame at θ = 0. Wheel order is front-left, front-right, rear-left,
rear-right (drivers.opencr.control_table.WHEELS), the kinematics' order 1..4.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class WheelStates:
    """Four wheels: angle (rad, unwrapped), angular speed (rad/s), motor current (A)."""

    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    current: NDArray[np.float64]


@dataclass(frozen=True)
class ImuSample:
    """Body-frame angular velocity (rad/s), specific force (m/s², +9.81 on z at rest),
    orientation quaternion (w, x, y, z) of body in world."""

    angular_velocity: NDArray[np.float64]
    linear_acceleration: NDArray[np.float64]
    orientation_wxyz: NDArray[np.float64]


@dataclass(frozen=True)
class Pose2D:
    """Ground-truth planar pose: x, y (m), yaw θ (rad, wrapped to (−π, π])."""

    x: float
    y: float
    theta: float


class MecanumPlant(Protocol):
    """A Mecanum base whose four motors track angular-speed goals."""

    @property
    def time(self) -> float:
        """Simulated time (s) since the world was created."""
        ...

    def set_wheel_goals(self, wheel_speeds: NDArray[np.float64]) -> None:
        """Goal angular speed of each wheel motor (rad/s), four values."""
        ...

    def set_torque_enabled(self, enabled: bool) -> None:
        """Torque off: the motors exert nothing and the wheels roll freely."""
        ...

    def step(self, dt: float) -> None:
        """Advance the physics by ``dt`` seconds (internally in fixed substeps)."""
        ...

    def wheel_states(self) -> WheelStates: ...

    def imu(self) -> ImuSample: ...

    def pose(self) -> Pose2D:
        """Ground truth, from the physics."""
        ...
