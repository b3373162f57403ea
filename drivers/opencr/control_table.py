"""The MWOR OpenCR control table (DYNAMIXEL Protocol 2.0, device ID 200).

Every TurtleBot3 address is kept as the stock firmware has it, so a stock TurtleBot3 host
works unchanged; the MWOR acts on ``cmd_velocity_linear_y`` and adds the four wheels'
current, velocity and position at free addresses from 184 (above the TurtleBot3 block that
ends at 181). The layout is identified by ``model_information`` and ``firmware_version``;
docs/opencr_control_table.md is the human-readable copy of this module.

Both the driver (drivers.opencr) and the simulated device (sim_backends.opencr) take their
addresses from here, so the two cannot disagree.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Literal

DEVICE_ID = 200
BAUDRATE = 1_000_000
PROTOCOL_VERSION = 2.0
MODEL_NUMBER = 0x5000
#: Identifies this table's layout ("MW" + layout 1). A host refuses other layouts.
MODEL_INFORMATION = 0x4D57_0001
FIRMWARE_VERSION = 1

#: TurtleBot3 units: present_velocity counts 0.229 rpm, present_position 4096 ticks per rev.
VELOCITY_UNIT_RPM = 0.229
TICKS_PER_REV = 4096
#: cmd_velocity_* are int32 of the SI value times 100 (cm/s, crad/s).
CMD_VELOCITY_SCALE = 100.0
#: battery_voltage is int32 of volts times 100.
BATTERY_VOLTAGE_SCALE = 100.0

Kind = Literal["u8", "u16", "u32", "i32", "f32"]
Access = Literal["R", "RW"]

_STRUCT: dict[str, str] = {"u8": "<B", "u16": "<H", "u32": "<I", "i32": "<i", "f32": "<f"}
_SIZE: dict[str, int] = {"u8": 1, "u16": 2, "u32": 4, "i32": 4, "f32": 4}


@dataclass(frozen=True)
class Item:
    """One control-table entry: name, address, encoding, access and unit."""

    name: str
    address: int
    kind: Kind
    access: Access
    unit: str = ""

    @property
    def size(self) -> int:
        return _SIZE[self.kind]

    def encode(self, value: float | int) -> bytes:
        """Little-endian bytes of ``value`` in this item's encoding."""
        if self.kind == "f32":
            return struct.pack("<f", float(value))
        return struct.pack(_STRUCT[self.kind], int(value))

    def decode(self, data: bytes | bytearray | memoryview, offset: int = 0) -> float | int:
        """Value of this item from ``data``, where ``data[offset]`` sits at ``self.address``."""
        return struct.unpack_from(_STRUCT[self.kind], data, offset)[0]


WHEELS = ("front_left", "front_right", "rear_left", "rear_right")

_ITEMS: list[Item] = [
    Item("model_number", 0, "u16", "R"),
    Item("model_information", 2, "u32", "R"),
    Item("firmware_version", 6, "u8", "R"),
    Item("id", 7, "u8", "R"),
    Item("baud_rate", 8, "u8", "R"),
    Item("millis", 10, "u32", "R", "ms"),
    Item("micros", 14, "u32", "R", "us"),
    Item("device_status", 18, "u8", "R"),
    Item("heartbeat", 19, "u8", "RW"),
    Item("user_led_1", 20, "u8", "RW"),
    Item("user_led_2", 21, "u8", "RW"),
    Item("user_led_3", 22, "u8", "RW"),
    Item("user_led_4", 23, "u8", "RW"),
    Item("button_1", 26, "u8", "R"),
    Item("button_2", 27, "u8", "R"),
    Item("bumper_1", 28, "u8", "R"),
    Item("bumper_2", 29, "u8", "R"),
    Item("illumination", 30, "u32", "R"),
    Item("ir", 34, "u32", "R"),
    Item("sonar", 38, "u32", "R"),
    Item("battery_voltage", 42, "u32", "R", "V x100"),
    Item("battery_percentage", 46, "u32", "R", "% x100"),
    Item("sound", 50, "u8", "RW"),
    Item("imu_re_calibration", 59, "u8", "RW"),
    Item("imu_angular_velocity_x", 60, "f32", "R", "rad/s"),
    Item("imu_angular_velocity_y", 64, "f32", "R", "rad/s"),
    Item("imu_angular_velocity_z", 68, "f32", "R", "rad/s"),
    Item("imu_linear_acceleration_x", 72, "f32", "R", "m/s^2"),
    Item("imu_linear_acceleration_y", 76, "f32", "R", "m/s^2"),
    Item("imu_linear_acceleration_z", 80, "f32", "R", "m/s^2"),
    Item("imu_magnetic_x", 84, "f32", "R", "uT"),
    Item("imu_magnetic_y", 88, "f32", "R", "uT"),
    Item("imu_magnetic_z", 92, "f32", "R", "uT"),
    Item("imu_orientation_w", 96, "f32", "R"),
    Item("imu_orientation_x", 100, "f32", "R"),
    Item("imu_orientation_y", 104, "f32", "R"),
    Item("imu_orientation_z", 108, "f32", "R"),
    Item("present_current_left", 120, "i32", "R", "mA"),
    Item("present_current_right", 124, "i32", "R", "mA"),
    Item("present_velocity_left", 128, "i32", "R", "0.229 rpm"),
    Item("present_velocity_right", 132, "i32", "R", "0.229 rpm"),
    Item("present_position_left", 136, "i32", "R", "ticks"),
    Item("present_position_right", 140, "i32", "R", "ticks"),
    Item("motor_connect", 148, "u8", "R"),
    Item("motor_torque_enable", 149, "u8", "RW"),
    Item("cmd_velocity_linear_x", 150, "i32", "RW", "m/s x100"),
    Item("cmd_velocity_linear_y", 154, "i32", "RW", "m/s x100"),
    Item("cmd_velocity_linear_z", 158, "i32", "RW", "m/s x100"),
    Item("cmd_velocity_angular_x", 162, "i32", "RW", "rad/s x100"),
    Item("cmd_velocity_angular_y", 166, "i32", "RW", "rad/s x100"),
    Item("cmd_velocity_angular_z", 170, "i32", "RW", "rad/s x100"),
    Item("profile_acceleration_left", 174, "u32", "RW"),
    Item("profile_acceleration_right", 178, "u32", "RW"),
]
# MWOR extension: the four wheels, in the order of WHEELS (the kinematics' wheel order 1..4).
for _i, _wheel in enumerate(WHEELS):
    _ITEMS.append(Item(f"{_wheel}_present_current", 184 + 4 * _i, "i32", "R", "mA"))
    _ITEMS.append(Item(f"{_wheel}_present_velocity", 200 + 4 * _i, "i32", "R", "0.229 rpm"))
    _ITEMS.append(Item(f"{_wheel}_present_position", 216 + 4 * _i, "i32", "R", "ticks"))

ITEMS: tuple[Item, ...] = tuple(sorted(_ITEMS, key=lambda item: item.address))
BY_NAME: dict[str, Item] = {item.name: item for item in ITEMS}

#: Size of the device's memory image (addresses 0 .. TABLE_SIZE-1; unregistered bytes read 0).
TABLE_SIZE = 232
#: The TurtleBot3 host's periodic read: one READ of 172 bytes from address 10.
TB3_BLOCK_ADDRESS = 10
TB3_BLOCK_LENGTH = 172
#: The MWOR host's periodic read: one READ from address 10 through the wheel extension.
MWOR_BLOCK_ADDRESS = 10
MWOR_BLOCK_LENGTH = TABLE_SIZE - MWOR_BLOCK_ADDRESS


def item(name: str) -> Item:
    """The item called ``name``; KeyError names it when there is none."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"no control-table item {name!r}") from None


def decode_block(data: bytes | bytearray, start: int) -> dict[str, float | int]:
    """Every item wholly inside ``data`` (which begins at address ``start``), by name."""
    end = start + len(data)
    return {
        it.name: it.decode(data, it.address - start)
        for it in ITEMS
        if it.address >= start and it.address + it.size <= end
    }


def markdown_table() -> str:
    """The control table as the markdown of docs/opencr_control_table.md (a test keeps them equal)."""
    lines = [
        "# MWOR OpenCR control table",
        "",
        "DYNAMIXEL Protocol 2.0, device ID 200, 1,000,000 baud. Layout identified by",
        f"`model_number` = 0x{MODEL_NUMBER:04X}, `model_information` = 0x{MODEL_INFORMATION:08X} and",
        f"`firmware_version` = {FIRMWARE_VERSION}. A host that finds other values refuses the board.",
        "",
        "Every TurtleBot3 address below 182 is kept as the stock firmware has it, so a stock",
        "TurtleBot3 host (READ 10/172 every 50 ms, heartbeat at 19 every 100 ms) works unchanged.",
        "The MWOR acts on `cmd_velocity_linear_y` (154) and adds the four wheels at 184..231;",
        "`present_*_left/right` (120..143) mirror the front-left and front-right wheels.",
        f"The MWOR host reads addresses {MWOR_BLOCK_ADDRESS}..{TABLE_SIZE - 1} in one READ "
        f"(length {MWOR_BLOCK_LENGTH}). Unregistered bytes read 0; writes to them are ignored.",
        "A WRITE that touches a read-only byte is refused whole with the access error (7).",
        "",
        "Firmware rules: every 20 ms tick the body velocity (x, y, ωz) becomes four wheel goals",
        "through the inverse kinematics, scaled together to the wheel-speed limit; when the",
        "heartbeat byte has not changed for 500 ms the velocity command is zeroed and held at zero",
        "on every tick until the heartbeat changes again.",
        "",
        "Generated by `python -m drivers.opencr` from drivers/opencr/control_table.py.",
        "",
        "| address | size | name | type | access | unit |",
        "|---:|---:|---|---|---|---|",
    ]
    for it in ITEMS:
        lines.append(f"| {it.address} | {it.size} | `{it.name}` | {it.kind} | {it.access} | {it.unit} |")
    return "\n".join(lines) + "\n"
