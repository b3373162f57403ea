"""Typed telemetry values of the flight controller (the MAVSDK shape: one value type per stream,
SI units, never a raw message looked up by name).

Each ``from_message`` takes the pymavlink message of its stream and the time it arrived
(``time.monotonic()`` s); :class:`~drivers.mavlink.client.MavlinkClient` builds them
(``position_velocity_ned()``, ``attitude()``, ``battery()``, ``distance()``, ``landed_state()``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    UNKNOWN = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKING_OFF = 3
    LANDING = 4


@dataclass(frozen=True)
class PositionVelocityNed:
    """Local position (m) and velocity (m/s), NED, from LOCAL_POSITION_NED; ``received`` monotonic s."""

    north_m: float
    east_m: float
    down_m: float
    north_mps: float
    east_mps: float
    down_mps: float
    received: float

    @classmethod
    def from_message(cls, msg: Any, received: float) -> PositionVelocityNed:
        return cls(float(msg.x), float(msg.y), float(msg.z), float(msg.vx), float(msg.vy), float(msg.vz), received)


@dataclass(frozen=True)
class Attitude:
    """Roll, pitch, yaw (rad; yaw from north, clockwise) and body rates (rad/s), from ATTITUDE."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_radps: float
    pitchspeed_radps: float
    yawspeed_radps: float
    received: float

    @classmethod
    def from_message(cls, msg: Any, received: float) -> Attitude:
        return cls(float(msg.roll), float(msg.pitch), float(msg.yaw), float(msg.rollspeed), float(msg.pitchspeed),
                   float(msg.yawspeed), received)


@dataclass(frozen=True)
class Battery:
    """Battery voltage (V; NaN unknown) and remaining charge (0..1; NaN unknown), from SYS_STATUS."""

    voltage_v: float
    remaining: float
    received: float

    @classmethod
    def from_message(cls, msg: Any, received: float) -> Battery:
        voltage = math.nan if msg.voltage_battery == 0xFFFF else msg.voltage_battery / 1000.0
        remaining = math.nan if msg.battery_remaining < 0 else msg.battery_remaining / 100.0
        return cls(voltage, remaining, received)


@dataclass(frozen=True)
class Distance:
    """The range finder's distance and its limits (m), from DISTANCE_SENSOR."""

    distance_m: float
    min_m: float
    max_m: float
    received: float

    @classmethod
    def from_message(cls, msg: Any, received: float) -> Distance:
        return cls(msg.current_distance / 100.0, msg.min_distance / 100.0, msg.max_distance / 100.0, received)


__all__ = ["Attitude", "Battery", "Distance", "LandedState", "PositionVelocityNed"]
