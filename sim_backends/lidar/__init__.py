"""The simulated Slamtec RPLIDAR A1: the device side of its serial protocol on a pty, with ranges
ray-cast in a pybullet world through a documented measurement model."""

from sim_backends.lidar.device import DeviceCommand, RplidarDevice, RplidarDeviceConfig
from sim_backends.lidar.noise import NOISELESS, LidarNoiseConfig, miss_probability, noisy_ranges
from sim_backends.lidar.raycast import PybulletRayCaster
from sim_backends.lidar.simulated import SimLidarConfig, SimulatedRplidar

__all__ = [
    "NOISELESS",
    "DeviceCommand",
    "LidarNoiseConfig",
    "PybulletRayCaster",
    "RplidarDevice",
    "RplidarDeviceConfig",
    "SimLidarConfig",
    "SimulatedRplidar",
    "miss_probability",
    "noisy_ranges",
]
