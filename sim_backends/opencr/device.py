"""The simulated OpenCR: a DYNAMIXEL Protocol 2.0 device (ID 200) driving a MecanumPlant.

Memory: a ``bytearray`` of ``TABLE_SIZE`` laid out by :mod:`drivers.opencr.control_table`;
unregistered bytes read 0.

Protocol rules (the device's answers; broadcast ID 0xFE gets an answer only to PING):

* PING → model_number (u16 LE) + firmware_version (u8).
* READ ``addr u16, len u16``: params not 4 bytes, ``len`` 0 or past TABLE_SIZE → 0x05.
* WRITE ``addr u16, data…``: no data or past TABLE_SIZE → 0x05; any byte of a read-only item
  in the range → 0x07; a value out of range (e.g. motor_torque_enable not 0/1) → 0x04. A
  refused WRITE changes nothing. Bytes of unregistered addresses are accepted and discarded
  (they keep reading 0). A WRITE may cover only part of a multi-byte RW item (as on a
  DYNAMIXEL): those bytes land in memory at once and the firmware uses the item, as memory
  then holds it, at its next tick; ranges are checked on the value memory would then hold.
* Every well-formed READ request is kept in ``read_log`` (time, address, length) and every accepted
  WRITE in ``command_log``: the device's record of when the host's packets arrived.
* CRC mismatch → 0x03 (only when the packet's ID field is ours); any other instruction → 0x02;
  status packets (0x55) received are ignored; packets for other IDs are ignored silently.

Firmware tick (:meth:`SimulatedOpenCR.tick`, every 20 ms, called by the simulation): millis and
micros, the heartbeat rule (heartbeat byte at 19 unchanged for 500 ms → cmd_velocity is
zeroed in memory and the wheel goals held at zero on every tick while it stays stale), the
Mecanum inverse kinematics of cmd_velocity linear x/y and angular z, torque enable, and the
refresh of wheel and IMU items from the plant. The firmware never steps the plant.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from drivers.opencr import control_table as ct
from onboard.control.mecanum import MecanumGeometry, body_to_wheel_speeds, saturate_wheel_speeds
from sim_backends.opencr import protocol2 as p2
from sim_backends.plant import MecanumPlant

#: The heartbeat must change at least this often (s) or the velocity command is zeroed.
HEARTBEAT_TIMEOUT_S = 0.5
#: The firmware's control period (s); the caller paces :meth:`SimulatedOpenCR.tick`.
TICK_PERIOD_S = 0.02
#: baud_rate item code for 1 Mbaud (DYNAMIXEL convention: 0=9600, 1=57600, 2=115200, 3=1M).
BAUD_RATE_CODE_1M = 3
#: Default length of the command and goal records (entries).
HISTORY_LENGTH = 100_000

_CMD_ITEMS = tuple(
    ct.item(f"cmd_velocity_{axis}")
    for axis in ("linear_x", "linear_y", "linear_z", "angular_x", "angular_y", "angular_z")
)
_HEARTBEAT = ct.item("heartbeat")
_TORQUE = ct.item("motor_torque_enable")
#: Allowed values of RW items that have a range; a WRITE leaving another value gets 0x04.
_VALID_VALUES: dict[str, frozenset[int]] = {
    "motor_torque_enable": frozenset({0, 1}),
    "imu_re_calibration": frozenset({0, 1}),
    "user_led_1": frozenset({0, 1}),
    "user_led_2": frozenset({0, 1}),
    "user_led_3": frozenset({0, 1}),
    "user_led_4": frozenset({0, 1}),
}
_INT_LIMITS: dict[str, tuple[int, int]] = {
    "u8": (0, 0xFF),
    "u16": (0, 0xFFFF),
    "u32": (0, 0xFFFF_FFFF),
    "i32": (-(2**31), 2**31 - 1),
}
_F32_MAX = 3.4028234663852886e38
_RAD_PER_S_TO_VEL_UNITS = 60.0 / (2.0 * math.pi) / ct.VELOCITY_UNIT_RPM
_RAD_TO_TICKS = ct.TICKS_PER_REV / (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """An accepted WRITE at ``time`` (s): every item it touched → its value in memory after."""

    time: float
    values: Mapping[str, float | int]


@dataclass(frozen=True, slots=True)
class ReadRecord:
    """A READ request received at ``time`` (s): start ``address`` and ``length`` (bytes)."""

    time: float
    address: int
    length: int


@dataclass(frozen=True, slots=True)
class GoalRecord:
    """Wheel goals (rad/s, WHEELS order) applied at tick ``time`` (s), and why:
    ``command``, ``saturated`` (scaled to max_wheel_speed), ``heartbeat_stale`` or ``torque_off``."""

    time: float
    wheel_goals: tuple[float, float, float, float]
    reason: str


def _wrap_i32(value: int) -> int:
    return ((value + 2**31) % 2**32) - 2**31


def _clamp_i32(value: float) -> int:
    if not math.isfinite(value):
        return 0
    return int(min(max(round(value), -(2**31)), 2**31 - 1))


class SimulatedOpenCR:
    """OpenCR firmware model: Protocol 2.0 memory image plus the 20 ms control tick.

    Not thread-safe: the caller serialises :meth:`handle_bytes` and :meth:`tick` (e.g. with
    :attr:`PtySerialEndpoint.lock <sim_backends.transport.pty.PtySerialEndpoint.lock>`).
    """

    def __init__(
        self,
        plant: MecanumPlant,
        geometry: MecanumGeometry | None = None,
        *,
        battery_voltage: float = 12.0,
        battery_percentage: float = 100.0,
        torque_enabled: bool = True,
        heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S,
        history: int = HISTORY_LENGTH,
        parser_timeout: float = p2.DEFAULT_INTERBYTE_TIMEOUT_S,
    ) -> None:
        """``battery_voltage`` in V, ``battery_percentage`` in %, ``heartbeat_timeout`` and
        ``parser_timeout`` (inter-byte) in s, ``history`` = length of each record."""
        self.plant = plant
        self.geometry = geometry if geometry is not None else MecanumGeometry()
        self.heartbeat_timeout = float(heartbeat_timeout)
        #: False: the device is hung; it reads nothing and answers nothing (fault injection).
        self.responsive = True
        self.memory = bytearray(ct.TABLE_SIZE)
        self._owner: list[ct.Item | None] = [None] * ct.TABLE_SIZE
        for it in ct.ITEMS:
            for a in range(it.address, it.address + it.size):
                self._owner[a] = it
        #: 1 where the byte belongs to a read-only item (host writes there are refused).
        self.read_only_mask = bytes(1 if (o is not None and o.access == "R") else 0 for o in self._owner)
        self._parser = p2.PacketParser(timeout=parser_timeout)
        self.command_log: deque[CommandRecord] = deque(maxlen=history)
        self.goal_log: deque[GoalRecord] = deque(maxlen=history)
        self.read_log: deque[ReadRecord] = deque(maxlen=history)
        self.packets_ok = 0
        self.crc_errors = 0
        self.instruction_errors = 0
        self.access_errors = 0
        self.range_errors = 0
        self.length_errors = 0
        self.ignored_bytes = 0
        self._boot: float | None = None
        self._heartbeat_changed_at: float | None = None
        self._applied_torque: bool | None = None
        self._goals = np.zeros(4)

        self._put("model_number", ct.MODEL_NUMBER)
        self._put("model_information", ct.MODEL_INFORMATION)
        self._put("firmware_version", ct.FIRMWARE_VERSION)
        self._put("id", ct.DEVICE_ID)
        self._put("baud_rate", BAUD_RATE_CODE_1M)
        self._put("motor_connect", 1)
        self._put("motor_torque_enable", 1 if torque_enabled else 0)
        self._put("battery_voltage", round(battery_voltage * ct.BATTERY_VOLTAGE_SCALE))
        self._put("battery_percentage", round(battery_percentage * 100.0))
        self._put("imu_orientation_w", 1.0)
        self._refresh_from_plant()

    # ----------------------------------------------------------------- memory access
    def read_item(self, name: str) -> float | int:
        """Current value of control-table item ``name`` (raw table units)."""
        it = ct.item(name)
        return it.decode(self.memory, it.address)

    def _put(self, name: str, value: float | int) -> None:
        it = ct.item(name)
        if it.kind == "f32":
            value = float(value)
            if math.isfinite(value):
                value = min(max(value, -_F32_MAX), _F32_MAX)
        else:
            lo, hi = _INT_LIMITS[it.kind]
            value = min(max(int(value), lo), hi)
        self.memory[it.address : it.address + it.size] = it.encode(value)

    @property
    def garbage_bytes(self) -> int:
        """Received bytes that were not part of a valid packet."""
        return self._parser.garbage_bytes

    @property
    def wheel_goals(self) -> np.ndarray:
        """The wheel goals (rad/s) applied at the last tick."""
        return self._goals.copy()

    def heartbeat_stale(self, now: float) -> bool:
        """True when the heartbeat byte has not changed for more than the timeout at ``now`` (s)."""
        self._note_time(now)
        assert self._heartbeat_changed_at is not None
        return now - self._heartbeat_changed_at > self.heartbeat_timeout

    def _note_time(self, now: float) -> None:
        if self._boot is None:
            self._boot = now
            self._heartbeat_changed_at = now

    # ----------------------------------------------------------------- protocol side
    def handle_bytes(self, data: bytes, now: float) -> bytes:
        """Feed bytes received from the host at ``now`` (s); returns the status packets to send."""
        self._note_time(now)
        if not self.responsive:
            self.ignored_bytes += len(data)
            return b""
        out = bytearray()
        for event in self._parser.feed(data, now):
            out += self._handle_packet(event, now)
        return bytes(out)

    def _handle_packet(self, ev: p2.ParseEvent, now: float) -> bytes:
        if not ev.crc_ok:
            self.crc_errors += 1
            return self._status(p2.ERR_CRC) if ev.device_id == ct.DEVICE_ID else b""
        if ev.device_id not in (ct.DEVICE_ID, p2.BROADCAST_ID) or ev.instruction == p2.INST_STATUS:
            return b""
        self.packets_ok += 1
        broadcast = ev.device_id == p2.BROADCAST_ID
        if ev.instruction == p2.INST_PING:
            return self._status(p2.ERR_NONE, bytes(self.memory[0:2]) + bytes(self.memory[6:7]))
        if ev.instruction == p2.INST_READ:
            if broadcast:
                return b""
            if len(ev.params) == 4:
                address, length = ev.params[0] | (ev.params[1] << 8), ev.params[2] | (ev.params[3] << 8)
                self.read_log.append(ReadRecord(now, address, length))
            return self._read(ev.params)
        if ev.instruction == p2.INST_WRITE:
            error = self._write(ev.params, now)
            return b"" if broadcast else self._status(error)
        self.instruction_errors += 1
        return b"" if broadcast else self._status(p2.ERR_INSTRUCTION)

    def _status(self, error: int, params: bytes = b"") -> bytes:
        return p2.build_status(ct.DEVICE_ID, error, params)

    def _read(self, params: bytes) -> bytes:
        if len(params) != 4:
            self.length_errors += 1
            return self._status(p2.ERR_DATA_LENGTH)
        address = params[0] | (params[1] << 8)
        length = params[2] | (params[3] << 8)
        if length == 0 or address + length > ct.TABLE_SIZE:
            self.length_errors += 1
            return self._status(p2.ERR_DATA_LENGTH)
        return self._status(p2.ERR_NONE, bytes(self.memory[address : address + length]))

    def _write(self, params: bytes, now: float) -> int:
        """Apply a WRITE; returns the status error byte (0 = applied)."""
        if len(params) < 3:
            self.length_errors += 1
            return p2.ERR_DATA_LENGTH
        address = params[0] | (params[1] << 8)
        data = params[2:]
        end = address + len(data)
        if end > ct.TABLE_SIZE:
            self.length_errors += 1
            return p2.ERR_DATA_LENGTH
        if any(self.read_only_mask[address:end]):
            self.access_errors += 1
            return p2.ERR_ACCESS
        merged = bytearray(self.memory)
        touched: dict[str, ct.Item] = {}
        for offset, byte in enumerate(data):
            owner = self._owner[address + offset]
            if owner is not None:
                merged[address + offset] = byte
                touched[owner.name] = owner
        values = {name: it.decode(merged, it.address) for name, it in touched.items()}
        for name, value in values.items():
            allowed = _VALID_VALUES.get(name)
            if allowed is not None and value not in allowed:
                self.range_errors += 1
                return p2.ERR_DATA_RANGE
        if _HEARTBEAT.name in values and values[_HEARTBEAT.name] != self.memory[_HEARTBEAT.address]:
            self._heartbeat_changed_at = now
        self.memory[address:end] = merged[address:end]
        self.command_log.append(CommandRecord(now, values))
        return p2.ERR_NONE

    # ----------------------------------------------------------------- firmware tick
    def tick(self, now: float) -> None:
        """One 20 ms firmware cycle at ``now`` (s): heartbeat rule, wheel goals, state refresh."""
        self._note_time(now)
        assert self._boot is not None
        elapsed = max(0.0, now - self._boot)
        self._put("millis", int(elapsed * 1e3) & 0xFFFF_FFFF)
        self._put("micros", int(elapsed * 1e6) & 0xFFFF_FFFF)

        torque = self.memory[_TORQUE.address] != 0
        if torque != self._applied_torque:
            self.plant.set_torque_enabled(torque)
            self._applied_torque = torque

        if self.heartbeat_stale(now):
            for it in _CMD_ITEMS:
                self.memory[it.address : it.address + it.size] = bytes(it.size)
            goals, reason = np.zeros(4), "heartbeat_stale"
        elif not torque:
            goals, reason = np.zeros(4), "torque_off"
        else:
            vx = self.read_item("cmd_velocity_linear_x") / ct.CMD_VELOCITY_SCALE
            vy = self.read_item("cmd_velocity_linear_y") / ct.CMD_VELOCITY_SCALE
            wz = self.read_item("cmd_velocity_angular_z") / ct.CMD_VELOCITY_SCALE
            raw = body_to_wheel_speeds(vx, vy, wz, self.geometry)
            goals, scale = saturate_wheel_speeds(raw, self.geometry.max_wheel_speed)
            reason = "command" if scale == 1.0 else "saturated"
        self._goals = np.asarray(goals, dtype=np.float64)
        self.plant.set_wheel_goals(self._goals.copy())
        g = self._goals
        self.goal_log.append(GoalRecord(now, (float(g[0]), float(g[1]), float(g[2]), float(g[3])), reason))
        self._refresh_from_plant()

    def _refresh_from_plant(self) -> None:
        wheels = self.plant.wheel_states()
        for i, name in enumerate(ct.WHEELS):
            current = _clamp_i32(float(wheels.current[i]) * 1e3)
            velocity = _clamp_i32(float(wheels.velocity[i]) * _RAD_PER_S_TO_VEL_UNITS)
            pos = float(wheels.position[i]) * _RAD_TO_TICKS
            position = _wrap_i32(round(pos)) if math.isfinite(pos) else 0
            self._put(f"{name}_present_current", current)
            self._put(f"{name}_present_velocity", velocity)
            self._put(f"{name}_present_position", position)
            if i < 2:  # the TurtleBot3 left/right items mirror the front wheels
                side = "left" if i == 0 else "right"
                self._put(f"present_current_{side}", current)
                self._put(f"present_velocity_{side}", velocity)
                self._put(f"present_position_{side}", position)
        imu = self.plant.imu()
        for axis, value in zip("xyz", imu.angular_velocity, strict=True):
            self._put(f"imu_angular_velocity_{axis}", float(value))
        for axis, value in zip("xyz", imu.linear_acceleration, strict=True):
            self._put(f"imu_linear_acceleration_{axis}", float(value))
        for axis, value in zip("wxyz", imu.orientation_wxyz, strict=True):
            self._put(f"imu_orientation_{axis}", float(value))
