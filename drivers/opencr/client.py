"""OpenCR (MWOR base) client: DYNAMIXEL Protocol 2.0 over dynamixel-sdk, ID 200, 1 Mbaud.

One lock serialises transactions; every wait is bounded (the port's packet deadline, the
lock's timeout, the write timeout, reopen's retries). Values are SI: m, rad, s, A, V.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import struct
import termios
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Self, TypeVar

import numpy as np
from dynamixel_sdk import COMM_PORT_BUSY, COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS
from numpy.typing import NDArray

from drivers.base import DriverClient
from drivers.opencr import control_table as ct
from drivers.opencr.errors import (
    HARDWARE_ALERT_BIT,
    CommError,
    DeviceError,
    IdentityError,
    OpenCRError,
    PortLostError,
)
from drivers.opencr.port import BlockingPortHandler, StuffingPacketHandler

_log = logging.getLogger(__name__)
T = TypeVar("T")

#: Exceptions that mean the port itself is gone (pyserial's SerialException is an OSError;
#: tcflush on a hung-up tty raises termios.error).
_PORT_LOST = (OSError, termios.error)
#: Exceptions the SDK's parser raises on malformed status packets (e.g. a short PING answer).
_MALFORMED = (IndexError, ValueError, TypeError, struct.error)

RAD_PER_TICK = 2.0 * math.pi / ct.TICKS_PER_REV
RADPS_PER_VELOCITY_UNIT = ct.VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1

_HEARTBEAT = ct.item("heartbeat")
_TORQUE = ct.item("motor_torque_enable")
_CMD_NAMES = tuple(f"cmd_velocity_{k}_{a}" for k in ("linear", "angular") for a in "xyz")
_CMD_ADDRESS = ct.item(_CMD_NAMES[0]).address
_CMD_LENGTH = ct.item(_CMD_NAMES[-1]).address + 4 - _CMD_ADDRESS
_IDENTITY_LENGTH = ct.item("id").address + 1  # one READ of addresses 0..7


@dataclass(frozen=True)
class DeviceIdentity:
    """What the device reports: PING model number, model_information (layout), firmware version."""

    model_number: int
    model_information: int
    firmware_version: int


@dataclass(frozen=True)
class WheelState:
    """One wheel: position (rad, motor's multi-turn count), velocity (rad/s), current (A)."""

    position: float
    velocity: float
    current: float


@dataclass(frozen=True)
class ImuState:
    """Angular velocity (3,) rad/s, linear acceleration (3,) m/s², orientation (w, x, y, z).

    The arrays are read-only.
    """

    angular_velocity: NDArray[np.float64]
    linear_acceleration: NDArray[np.float64]
    orientation_wxyz: NDArray[np.float64]


@dataclass(frozen=True)
class BatteryState:
    """Battery voltage (V) and charge (%)."""

    voltage: float
    percentage: float


@dataclass(frozen=True)
class OpenCRState:
    """One decoded read of the MWOR block (addresses 10..231).

    ``wheels`` follow ``control_table.WHEELS``; ``cmd_velocity`` is the device's current
    velocity goal read back (vx m/s, vy m/s, wz rad/s); ``received_at`` is the host's clock
    (s) when the status packet was in; ``millis`` the device's clock (ms).
    """

    received_at: float
    millis: int
    heartbeat: int
    torque_enabled: bool
    device_status: int
    hardware_alert: bool
    wheels: tuple[WheelState, ...]
    imu: ImuState
    battery: BatteryState
    cmd_velocity: tuple[float, float, float]


@dataclass(frozen=True)
class TransactionStats:
    """Counts (all time) and round-trip times (s) over the most recent window of one transaction type."""

    count: int
    failures: int
    p50_s: float
    p95_s: float
    p99_s: float
    max_s: float


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank ``q``-quantile (0..1) of an ascending list; NaN when empty."""
    if not sorted_values:
        return math.nan
    rank = min(len(sorted_values) - 1, max(0, math.ceil(q * len(sorted_values)) - 1))
    return sorted_values[rank]


def _vector(values: dict[str, float | int], names: list[str]) -> NDArray[np.float64]:
    array = np.array([float(values[n]) for n in names], dtype=np.float64)
    array.setflags(write=False)
    return array


def decode_state(data: bytes, received_at: float, hardware_alert: bool = False) -> OpenCRState:
    """Decode the MWOR block (``MWOR_BLOCK_LENGTH`` bytes from ``MWOR_BLOCK_ADDRESS``) into SI values."""
    if len(data) != ct.MWOR_BLOCK_LENGTH:
        raise ValueError(f"MWOR block is {ct.MWOR_BLOCK_LENGTH} bytes, got {len(data)}")
    v = ct.decode_block(data, ct.MWOR_BLOCK_ADDRESS)
    wheels = tuple(
        WheelState(
            position=int(v[f"{w}_present_position"]) * RAD_PER_TICK,
            velocity=int(v[f"{w}_present_velocity"]) * RADPS_PER_VELOCITY_UNIT,
            current=int(v[f"{w}_present_current"]) / 1000.0,
        )
        for w in ct.WHEELS
    )
    imu = ImuState(
        angular_velocity=_vector(v, [f"imu_angular_velocity_{a}" for a in "xyz"]),
        linear_acceleration=_vector(v, [f"imu_linear_acceleration_{a}" for a in "xyz"]),
        orientation_wxyz=_vector(v, [f"imu_orientation_{a}" for a in "wxyz"]),
    )
    battery = BatteryState(
        voltage=int(v["battery_voltage"]) / ct.BATTERY_VOLTAGE_SCALE,
        percentage=int(v["battery_percentage"]) / 100.0,
    )
    scale = ct.CMD_VELOCITY_SCALE
    return OpenCRState(
        received_at=received_at,
        millis=int(v["millis"]),
        heartbeat=int(v["heartbeat"]),
        torque_enabled=bool(v["motor_torque_enable"]),
        device_status=int(v["device_status"]),
        hardware_alert=hardware_alert,
        wheels=wheels,
        imu=imu,
        battery=battery,
        cmd_velocity=(
            int(v["cmd_velocity_linear_x"]) / scale,
            int(v["cmd_velocity_linear_y"]) / scale,
            int(v["cmd_velocity_angular_z"]) / scale,
        ),
    )


class _StatsBook:
    """Per-type transaction counters and a ring buffer of round-trip times (s)."""

    def __init__(self, window: int) -> None:
        self._window = window
        self._times: dict[str, deque[float]] = {}
        self._counts: dict[str, list[int]] = {}
        self._lock = threading.Lock()

    def record(self, kind: str, seconds: float, ok: bool) -> None:
        with self._lock:
            counts = self._counts.setdefault(kind, [0, 0])
            counts[0] += 1
            if ok:
                self._times.setdefault(kind, deque(maxlen=self._window)).append(seconds)
            else:
                counts[1] += 1

    def snapshot(self) -> dict[str, TransactionStats]:
        with self._lock:
            out = {}
            for kind, (count, failures) in self._counts.items():
                times = sorted(self._times.get(kind, ()))
                out[kind] = TransactionStats(
                    count=count,
                    failures=failures,
                    p50_s=percentile(times, 0.50),
                    p95_s=percentile(times, 0.95),
                    p99_s=percentile(times, 0.99),
                    max_s=times[-1] if times else math.nan,
                )
            return out


class OpenCRClient(DriverClient):
    """Host side of the MWOR OpenCR.

    ``response_timeout_s`` is how long a transaction waits for the status packet beyond the
    bytes' transmit time; ``max_linear_mps``/``max_angular_radps`` clamp velocity commands;
    ``lock_timeout_s`` bounds the wait for another thread's transaction; ``clock`` (s) stamps
    ``OpenCRState.received_at`` and drives ``service``. Call ``identify()`` after ``open()``.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = ct.BAUDRATE,
        device_id: int = ct.DEVICE_ID,
        response_timeout_s: float = 0.02,
        max_linear_mps: float = 1.0,
        max_angular_radps: float = 3.0,
        heartbeat_period_s: float = 0.1,
        lock_timeout_s: float = 1.0,
        stats_window: int = 1000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value in (
            ("response_timeout_s", response_timeout_s),
            ("max_linear_mps", max_linear_mps),
            ("max_angular_radps", max_angular_radps),
            ("heartbeat_period_s", heartbeat_period_s),
            ("lock_timeout_s", lock_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        self._path = port
        self._baudrate = baudrate
        self._id = device_id
        self._response_timeout_s = response_timeout_s
        self._max_linear = max_linear_mps
        self._max_angular = max_angular_radps
        self._heartbeat_period_s = heartbeat_period_s
        self._lock_timeout_s = lock_timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._packets = StuffingPacketHandler()
        self._port: BlockingPortHandler | None = None
        self._lost = False
        self._identity: DeviceIdentity | None = None
        self._heartbeat = 0
        self._heartbeat_due_at: float | None = None
        self._hardware_alert = False
        self._stats = _StatsBook(stats_window)
        self._clip_count = 0
        self._last_clip_log = -math.inf

    # --- lifecycle ---------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The serial device path."""
        return self._path

    @property
    def is_open(self) -> bool:
        """True between ``open()`` and ``close()``; False once the port is lost (until ``reopen``)."""
        return self._port is not None

    @property
    def identity(self) -> DeviceIdentity | None:
        """The last successful ``identify()`` result."""
        return self._identity

    @property
    def heartbeat_value(self) -> int:
        """The last heartbeat byte sent (0..255)."""
        return self._heartbeat

    def open(self) -> Self:
        """Open the serial port (no-op when open) and return the client; PortLostError when it
        cannot be opened."""
        if not self._lock.acquire(timeout=self._lock_timeout_s):
            raise CommError(COMM_PORT_BUSY, f"open: lock not free within {self._lock_timeout_s} s")
        try:
            if self._port is not None:
                return self
            port = BlockingPortHandler(self._path, response_timeout_s=self._response_timeout_s)
            try:
                ok = port.setBaudRate(self._baudrate)
            except _PORT_LOST as exc:
                raise PortLostError(f"cannot open {self._path}: {exc}") from exc
            if not ok:
                raise ValueError(f"baud rate {self._baudrate} not supported by dynamixel-sdk")
            self._port = port
            self._lost = False
        finally:
            self._lock.release()
        return self

    def close(self) -> None:
        """Close the port (waits at most ``lock_timeout_s`` for a running transaction)."""
        acquired = self._lock.acquire(timeout=self._lock_timeout_s)
        try:
            self._drop_port()
        finally:
            if acquired:
                self._lock.release()

    def reopen(
        self,
        new_path: str | None = None,
        *,
        attempts: int = 5,
        backoff_s: float = 0.05,
        max_backoff_s: float = 1.0,
    ) -> DeviceIdentity:
        """Close, reopen (``new_path`` or the same path) and re-identify, with bounded retries.

        Backoff doubles from ``backoff_s`` up to ``max_backoff_s``. Raises PortLostError after
        ``attempts`` failures; IdentityError at once when the wrong device answers.
        """
        if new_path is not None:
            self._path = new_path
        delay = backoff_s
        last: OpenCRError | None = None
        for attempt in range(attempts):
            self.close()
            try:
                self.open()
                return self.identify()
            except (PortLostError, CommError) as exc:
                last = exc
                _log.warning("reopen %s: attempt %d/%d failed: %s", self._path, attempt + 1, attempts, exc)
            if attempt + 1 < attempts:
                time.sleep(delay)
                delay = min(2.0 * delay, max_backoff_s)
        self.close()
        raise PortLostError(f"reopen {self._path} failed after {attempts} attempts: {last}") from last

    # --- transactions ------------------------------------------------------------------
    def identify(self) -> DeviceIdentity:
        """PING plus one READ of addresses 0..7; IdentityError unless it is an MWOR table."""
        model = self._transact("ping", lambda p: self._checked("ping", *self._packets.ping(p, self._id)))
        data = self._read("identify", 0, _IDENTITY_LENGTH)
        values = ct.decode_block(data, 0)
        identity = DeviceIdentity(
            model_number=int(values["model_number"]),
            model_information=int(values["model_information"]),
            firmware_version=int(values["firmware_version"]),
        )
        problems = []
        if model != ct.MODEL_NUMBER or identity.model_number != ct.MODEL_NUMBER:
            problems.append(
                f"model number ping 0x{model:04X} / table 0x{identity.model_number:04X}, "
                f"expected 0x{ct.MODEL_NUMBER:04X}"
            )
        if identity.model_information != ct.MODEL_INFORMATION:
            problems.append(
                f"model_information 0x{identity.model_information:08X}, expected 0x{ct.MODEL_INFORMATION:08X}"
            )
        if identity.firmware_version != ct.FIRMWARE_VERSION:
            problems.append(f"firmware {identity.firmware_version}, expected {ct.FIRMWARE_VERSION}")
        if int(values["id"]) != self._id:
            problems.append(f"id {values['id']}, expected {self._id}")
        if problems:
            raise IdentityError(f"{self._path}: not an MWOR OpenCR table: " + "; ".join(problems))
        self._identity = identity
        return identity

    def read_state(self) -> OpenCRState:
        """ONE READ of the MWOR block (address 10, ``MWOR_BLOCK_LENGTH`` bytes), decoded to SI."""
        data = self._read("read_state", ct.MWOR_BLOCK_ADDRESS, ct.MWOR_BLOCK_LENGTH)
        return decode_state(data, self._clock(), self._hardware_alert)

    def send_heartbeat(self, now: float | None = None) -> int:
        """Write the next heartbeat byte (wraps 255 → 0) to address 19; returns it.

        ``now`` (s, the client's clock by default) is remembered for ``heartbeat_due``.
        """

        def send(port: BlockingPortHandler) -> None:
            self._heartbeat = (self._heartbeat + 1) & 0xFF
            result, error = self._packets.writeTxRx(port, self._id, _HEARTBEAT.address, 1, [self._heartbeat])
            self._checked("heartbeat", None, result, error)

        self._transact("heartbeat", send)
        now = self._clock() if now is None else now
        due = self._heartbeat_due_at
        if due is None or not 0.0 <= now - due < self._heartbeat_period_s:
            due = now  # first beat, early (direct call) or a period late: restart the grid
        self._heartbeat_due_at = due + self._heartbeat_period_s
        return self._heartbeat

    def heartbeat_due(self, now: float | None = None) -> bool:
        """True when the next heartbeat is due (s, on a fixed ``heartbeat_period_s`` grid, so a
        jittery caller still averages one beat per period) or none was sent yet."""
        now = self._clock() if now is None else now
        due = self._heartbeat_due_at
        period = self._heartbeat_period_s
        return due is None or now >= due - 1e-6 or now < due - 2.0 * period

    def service(self, now: float | None = None) -> bool:
        """Send the heartbeat when it is due; True when one was sent. Call it every cycle."""
        now = self._clock() if now is None else now
        if not self.heartbeat_due(now):
            return False
        self.send_heartbeat(now)
        return True

    def set_torque(self, enabled: bool) -> None:
        """Enable or disable the wheel motors' torque (address 149)."""
        self._write("torque", _TORQUE.address, _TORQUE.encode(1 if enabled else 0))

    def set_body_velocity(self, vx: float, vy: float, wz: float) -> tuple[float, float, float]:
        """Command body velocity: vx, vy (m/s), wz (rad/s), as ONE WRITE of addresses 150..173.

        Non-finite values raise ValueError and nothing is sent. Values beyond the configured
        limits are clamped (logged warning). Returns what was sent, in SI (after the ×100
        integer rounding).
        """
        for name, value in (("vx", vx), ("vy", vy), ("wz", wz)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        clamped = (
            _clamp(vx, self._max_linear),
            _clamp(vy, self._max_linear),
            _clamp(wz, self._max_angular),
        )
        if clamped != (vx, vy, wz):
            self._log_clip((vx, vy, wz), clamped)
        scale = ct.CMD_VELOCITY_SCALE
        lx, ly, az = (min(_INT32_MAX, max(_INT32_MIN, round(v * scale))) for v in clamped)
        goals = dict.fromkeys(_CMD_NAMES, 0)
        goals.update(cmd_velocity_linear_x=lx, cmd_velocity_linear_y=ly, cmd_velocity_angular_z=az)
        payload = bytearray(_CMD_LENGTH)
        for name, value in goals.items():
            it = ct.item(name)
            payload[it.address - _CMD_ADDRESS : it.address - _CMD_ADDRESS + it.size] = it.encode(value)
        self._write("velocity", _CMD_ADDRESS, bytes(payload))
        return lx / scale, ly / scale, az / scale

    def stop(self) -> None:
        """Command zero body velocity."""
        self.set_body_velocity(0.0, 0.0, 0.0)

    def stats(self) -> dict[str, TransactionStats]:
        """Per transaction type: counts and round-trip p50/p95/p99/max (s) of successful ones."""
        return self._stats.snapshot()

    # --- internals ---------------------------------------------------------------------
    def _read(self, kind: str, address: int, length: int) -> bytes:
        def read(port: BlockingPortHandler) -> bytes:
            data = self._checked(kind, *self._packets.readTxRx(port, self._id, address, length))
            if len(data) != length:
                raise CommError(COMM_RX_CORRUPT, f"{kind}: {len(data)} of {length} bytes")
            return bytes(data)

        return self._transact(kind, read)

    def _write(self, kind: str, address: int, data: bytes) -> None:
        def write(port: BlockingPortHandler) -> None:
            result, error = self._packets.writeTxRx(port, self._id, address, len(data), list(data))
            self._checked(kind, None, result, error)

        self._transact(kind, write)

    def _transact(self, kind: str, operation: Callable[[BlockingPortHandler], T]) -> T:
        """Run one SDK transaction under the lock, timed; map a lost port and malformed packets."""
        if not self._lock.acquire(timeout=self._lock_timeout_s):
            self._stats.record(kind, 0.0, False)
            raise CommError(COMM_PORT_BUSY, f"{kind}: lock not free within {self._lock_timeout_s} s")
        try:
            port = self._port
            if port is None:
                if self._lost:
                    raise PortLostError(f"{self._path}: port lost; call reopen()")
                raise OpenCRError(f"{self._path}: client not open; call open()")
            start = time.perf_counter()
            ok = False
            try:
                value = operation(port)
                ok = True
                return value
            except _PORT_LOST as exc:
                self._drop_port(lost=True)
                raise PortLostError(f"{self._path}: {kind}: {exc}") from exc
            except _MALFORMED as exc:
                raise CommError(COMM_RX_CORRUPT, f"{kind}: malformed status packet ({exc!r})") from exc
            finally:
                port.is_using = False
                self._stats.record(kind, time.perf_counter() - start, ok)
        finally:
            self._lock.release()

    def _checked(self, kind: str, value: T, result: int, error: int) -> T:
        """``value`` when the SDK reports success; else CommError / DeviceError / PortLostError."""
        if result != COMM_SUCCESS:
            if result == COMM_RX_TIMEOUT and not os.path.exists(self._path):
                self._drop_port(lost=True)
                raise PortLostError(f"{self._path}: device vanished during {kind}")
            raise CommError(result, f"{kind} (id {self._id})")
        if error & ~HARDWARE_ALERT_BIT:
            raise DeviceError(error, kind)
        alert = bool(error & HARDWARE_ALERT_BIT)
        if alert and not self._hardware_alert:
            _log.warning("%s: device reports a hardware alert (see device_status)", self._path)
        self._hardware_alert = alert
        return value

    def _drop_port(self, lost: bool = False) -> None:
        port, self._port = self._port, None
        if lost:
            self._lost = True
        if port is not None and port.ser is not None:
            with contextlib.suppress(*_PORT_LOST):
                port.ser.close()

    def _log_clip(self, asked: tuple[float, float, float], sent: tuple[float, float, float]) -> None:
        self._clip_count += 1
        now = time.monotonic()
        if now - self._last_clip_log >= 1.0:
            _log.warning(
                "velocity command %s clamped to %s (limits %.3f m/s, %.3f rad/s; %d clamped so far)",
                asked,
                sent,
                self._max_linear,
                self._max_angular,
                self._clip_count,
            )
            self._last_clip_log = now


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, float(value)))
