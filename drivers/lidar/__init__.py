"""2-D LiDAR driver: the Slamtec RPLIDAR A1/A2 serial protocol (115200 baud) and its client."""

from drivers.lidar.client import LidarStats, RplidarClient, RplidarConfig
from drivers.lidar.errors import (
    LidarError,
    LidarHealthError,
    LidarPortLostError,
    LidarProtocolError,
    LidarTimeoutError,
)
from drivers.lidar.protocol import (
    Command,
    DataType,
    DeviceHealth,
    DeviceInfo,
    HealthStatus,
    NodeStreamDecoder,
    ScanNode,
)
from drivers.lidar.scan import LidarScan, ScanAssembler

__all__ = [
    "Command",
    "DataType",
    "DeviceHealth",
    "DeviceInfo",
    "HealthStatus",
    "LidarError",
    "LidarHealthError",
    "LidarPortLostError",
    "LidarProtocolError",
    "LidarScan",
    "LidarStats",
    "LidarTimeoutError",
    "NodeStreamDecoder",
    "RplidarClient",
    "RplidarConfig",
    "ScanAssembler",
    "ScanNode",
]
