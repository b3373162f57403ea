"""Planar pose from Mecanum wheel encoders and IMU yaw.

The wheels give the body-frame displacement through the forward kinematics (eq. 1 at θ = 0);
the IMU's orientation gives the heading, which wheel odometry of a Mecanum base estimates
poorly because the rollers slip in yaw. The displacement is rotated into the world frame at
the mid-point heading of each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from onboard.control.mecanum import MecanumGeometry, jacobian

Vector = NDArray[np.float64]


def yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Yaw (rad, about +z) of the orientation quaternion (w, x, y, z)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class OdometryConfig:
    """``max_wheel_step`` (rad): a larger jump between two readings of one wheel is taken as an
    encoder reset (a rebooted board), not as motion, and is skipped."""

    max_wheel_step: float = 2.0


class WheelImuOdometry:
    """Integrates [x, y, θ] (m, m, rad) from successive wheel angles and IMU yaw readings."""

    def __init__(self, geometry: MecanumGeometry, config: OdometryConfig | None = None,
                 start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.geometry = geometry
        self.config = config or OdometryConfig()
        self._forward = jacobian(0.0, geometry) * geometry.wheel_radius
        self._pose = np.array(start, dtype=np.float64)
        self._last_wheels: Vector | None = None
        self._yaw_offset: float | None = None
        self._bridge_step: float | None = None
        self.skipped_steps = 0

    @property
    def pose(self) -> Vector:
        return self._pose.copy()

    def reset(self, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Start again at ``start``; the next reading only sets the reference."""
        self._pose = np.array(start, dtype=np.float64)
        self._last_wheels = None
        self._yaw_offset = None

    def resync(self, max_bridge_step: float | None = None) -> None:
        """After a link loss: keep the pose and heading reference.

        Without ``max_bridge_step`` the last wheel reading is forgotten and the next one only
        re-anchors the encoders (the motion during the outage is lost). With it (rad), the next
        reading is integrated against the last one from before the outage when no wheel moved
        more than ``max_bridge_step``, so motion while the link was down is counted; a larger
        jump is taken as an encoder reset (a rebooted board) and skipped.
        """
        if max_bridge_step is None:
            self._last_wheels = None
        else:
            if not (math.isfinite(max_bridge_step) and max_bridge_step >= 0.0):
                raise ValueError(f"max_bridge_step must be finite and >= 0 rad, got {max_bridge_step!r}")
            self._bridge_step = float(max_bridge_step)

    def update(self, wheel_positions: Vector, imu_yaw: float) -> Vector:
        """Add one reading: the four wheel angles (rad, unwrapped) and the IMU yaw (rad)."""
        wheels = np.asarray(wheel_positions, dtype=np.float64)
        if wheels.shape != (4,) or not np.all(np.isfinite(wheels)) or not math.isfinite(imu_yaw):
            raise ValueError("odometry needs four finite wheel angles and a finite yaw")
        if self._yaw_offset is None:
            self._yaw_offset = _wrap(self._pose[2] - imu_yaw)
        theta_new = _wrap(imu_yaw + self._yaw_offset)
        if self._last_wheels is not None:
            step = wheels - self._last_wheels
            limit = self.config.max_wheel_step if self._bridge_step is None else self._bridge_step
            self._bridge_step = None
            if np.max(np.abs(step)) > limit:
                self.skipped_steps += 1
            else:
                dx_body, dy_body, _ = self._forward @ step
                theta_mid = self._pose[2] + 0.5 * _wrap(theta_new - self._pose[2])
                c, s = math.cos(theta_mid), math.sin(theta_mid)
                self._pose[0] += c * dx_body - s * dy_body
                self._pose[1] += s * dx_body + c * dy_body
        self._pose[2] = theta_new
        self._last_wheels = wheels
        return self.pose
