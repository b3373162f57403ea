"""The simulated RPLIDAR A1's serial side: a byte-level state machine of the device.

Requests (``handle_bytes``, the bytes a host wrote): the parser looks for ``A5``; bytes before it are
garbage (counted, ignored). ``A5 CMD`` is a whole request for a command below 0x80; a command with
bit 7 set reads ``LEN payload CHK`` and is taken only when CHK (XOR of ``A5 CMD LEN payload``) matches
and, for a command it knows, LEN is that command's payload length; otherwise the ``A5`` is dropped and
the parser looks for the next ``A5`` inside the bytes it had taken (so a request hidden behind a false
start is still found). ``A5 A5`` restarts at the second ``A5``. A request whose payload has not come
whole within ``request_timeout_s`` is dropped the same way.

Answers, as Slamtec documents them: GET_INFO → descriptor ``A5 5A 14 00 00 00 04`` + 20 bytes;
GET_HEALTH → ``A5 5A 03 00 00 00 06`` + status, u16 LE code; GET_SAMPLERATE → ``A5 5A 04 00 00 00 15``
+ u16 LE µs per standard sample and per express sample; SCAN/FORCE_SCAN → ``A5 5A 05 00 00 40 81``,
then 5-byte nodes until STOP, RESET or another request (the protocol's state machine: a request takes
the device out of scanning, into request processing, and on to the state the request names; GET_INFO,
GET_HEALTH and GET_SAMPLERATE are answered and leave it idle). RESET returns the device to idle with
the motor off; it has no response packet (hosts wait at least 2 ms), but the simulated device prints a
short plain-text boot banner (``banner``; empty to drop it) that a host must treat as noise.
SET_MOTOR_PWM sets the motor duty (0 stops it). The motor also starts on SCAN/FORCE_SCAN (an A1's host
switches it by DTR, which a pty does not carry). EXPRESS_SCAN and unknown commands are ignored
(counted).

Scan stream (``tick(now)``): the head turns at ``scan_rate_hz`` from a random start angle; nodes come
at ``sample_rate_hz``; node k at time t_k has angle 360°·f·(t_k − t0) + θ0 (mod 360°, plus a Gaussian
jitter of ``angle_jitter_deg``), with S = 1 on the first node after the angle wraps. The distances come
from the range source (a ray cast), called once per tick with every node's angle and time. With the
motor stopped no node is sent. A device more than ``max_lag_s`` behind (an overloaded simulator) skips
the nodes it missed (counted in ``nodes_skipped``) instead of sending a burst.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.lidar.protocol import (
    MAX_ANGLE_Q6,
    NODE_LEN,
    SYNC,
    Command,
    DataType,
    DeviceHealth,
    DeviceInfo,
    HealthStatus,
    encode_descriptor,
    encode_health,
    encode_info,
    encode_nodes,
)

__all__ = ["DeviceCommand", "RangeSource", "RplidarDevice", "RplidarDeviceConfig"]

#: Range source: node angles (rad, clockwise as the device measures) and times (s) →
#: (distances in m with NaN for no return, qualities 0..63).
RangeSource = Callable[[NDArray[np.float64], NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.uint8]]]

#: Payload lengths of the payload commands the device knows.
_PAYLOAD_LEN = {int(Command.SET_MOTOR_PWM): 2, int(Command.EXPRESS_SCAN): 5}
_KNOWN = {int(c) for c in Command}
_BANNER = b"RP LIDAR System.\r\nFirmware Ver 1.29 - rtm, HW Ver 7\r\nModel: 18\r\n"


@dataclass(frozen=True)
class RplidarDeviceConfig:
    """Identity and timing of the simulated device (units: Hz, s, baud, degrees).

    ``sample_rate_hz`` × 5 bytes must fit the line: at most ``baudrate`` / 50 nodes/s (2304 at 115200).
    ``answers_samplerate=False`` plays a firmware older than GET_SAMPLERATE (it ignores the request).
    """

    info: DeviceInfo = field(default_factory=lambda: DeviceInfo(
        model=0x18, firmware_major=1, firmware_minor=29, hardware=7,
        serial_number=b"JETBRIDGE-SIM-A1"))
    scan_rate_hz: float = 5.5
    sample_rate_hz: float = 2000.0
    baudrate: int = 115200
    angle_jitter_deg: float = 0.0
    max_lag_s: float = 0.25
    request_timeout_s: float = 0.1
    banner: bytes = _BANNER
    answers_samplerate: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1.0 <= self.scan_rate_hz <= 20.0:
            raise ValueError(f"RplidarDeviceConfig.scan_rate_hz must be in 1..20 Hz, got {self.scan_rate_hz!r}")
        if not 0.0 < self.sample_rate_hz <= self.baudrate / (10.0 * NODE_LEN):
            raise ValueError(f"RplidarDeviceConfig.sample_rate_hz must be in (0, {self.baudrate / 50:.0f}] "
                             f"(5-byte nodes at {self.baudrate} baud), got {self.sample_rate_hz!r}")
        if self.sample_rate_hz / self.scan_rate_hz < 20.0:
            raise ValueError("RplidarDeviceConfig: fewer than 20 nodes per revolution "
                             f"({self.sample_rate_hz} Hz / {self.scan_rate_hz} Hz)")
        for name in ("angle_jitter_deg", "max_lag_s", "request_timeout_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"RplidarDeviceConfig.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class DeviceCommand:
    """A request the device took: receive time (s), command byte, payload."""

    time: float
    command: int
    payload: bytes

    @property
    def name(self) -> str:
        """The command's name (e.g. ``SCAN``) or its hex byte."""
        try:
            return Command(self.command).name
        except ValueError:
            return f"0x{self.command:02X}"


class RplidarDevice:
    """The device's serial behaviour; ``handle_bytes`` answers requests, ``tick`` emits the scan stream.

    Not thread-safe by itself: call both under one lock (the pty endpoint's).
    """

    def __init__(self, ranges: RangeSource, config: RplidarDeviceConfig | None = None) -> None:
        self.config = cfg = config or RplidarDeviceConfig()
        self._ranges = ranges
        self._rng = np.random.default_rng(cfg.seed)
        self._rx = bytearray()
        self._rx_since: float | None = None  # receive time of the partial request in _rx
        #: Health reported by GET_HEALTH (settable, e.g. to play a protection stop).
        self.health = DeviceHealth(HealthStatus.GOOD, 0)
        #: False: the device reads and answers nothing and sends no node (a hung device).
        self.responsive = True
        self.scanning = False
        self.motor_pwm = 0
        self.motor_on = False
        self._t0 = 0.0
        self._theta0 = 0.0
        self._next_k = 0
        self._last_angle_q6 = MAX_ANGLE_Q6
        #: Requests taken, in order (bounded).
        self.command_log: deque[DeviceCommand] = deque(maxlen=1000)
        # Counters.
        self.requests_ok = 0
        self.garbage_bytes = 0
        self.checksum_errors = 0
        self.ignored_requests = 0
        self.nodes_sent = 0
        self.nodes_skipped = 0
        self.revolutions = 0
        self.resets = 0

    # --- host → device ----------------------------------------------------------------------------
    def handle_bytes(self, data: bytes, now: float) -> bytes:
        """Take the bytes a host wrote at ``now`` (s); returns the answer bytes (descriptors, payloads)."""
        if not self.responsive:
            return b""
        if not self._rx:
            self._rx_since = now
        self._rx += data
        return self._parse(now)

    def _parse(self, now: float, *, expire: bool = False) -> bytes:
        out = bytearray()
        buf = self._rx
        while buf:
            start = buf.find(SYNC)
            if start < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < 2:
                break
            cmd = buf[1]
            if cmd == SYNC:  # A5 A5: the first one was noise
                self.garbage_bytes += 1
                del buf[0]
                continue
            if cmd < 0x80:
                del buf[:2]
                out += self._execute(cmd, b"", now)
                continue
            need = _PAYLOAD_LEN.get(cmd)
            if len(buf) < 3:
                break
            size = buf[2]
            if need is not None and size != need:  # a known command with a wrong length: a false start
                self._drop_false_start()
                continue
            if len(buf) < 4 + size:
                break
            frame = bytes(buf[:3 + size])
            chk = 0
            for b in frame:
                chk ^= b
            if chk != buf[3 + size]:
                self.checksum_errors += 1
                self._drop_false_start()
                continue
            del buf[:4 + size]
            out += self._execute(cmd, frame[3:], now)
        if expire and buf:  # a partial request that never completed
            self._drop_false_start()
            out += self._parse(now)
        self._rx_since = now if buf else None
        return bytes(out)

    def _drop_false_start(self) -> None:
        self.garbage_bytes += 1
        del self._rx[0]

    def _execute(self, cmd: int, payload: bytes, now: float) -> bytes:
        if cmd not in _KNOWN:
            self.ignored_requests += 1
            return b""
        command = Command(cmd)
        if command == Command.EXPRESS_SCAN or (command == Command.GET_SAMPLERATE
                                               and not self.config.answers_samplerate):
            self.ignored_requests += 1
            return b""
        if command in (Command.GET_INFO, Command.GET_HEALTH, Command.GET_SAMPLERATE):
            self.scanning = False  # a request ends the scan; the device answers from idle
        self.requests_ok += 1
        self.command_log.append(DeviceCommand(now, cmd, bytes(payload)))
        if command == Command.GET_INFO:
            return encode_descriptor(20, False, DataType.INFO) + encode_info(self.config.info)
        if command == Command.GET_HEALTH:
            return encode_descriptor(3, False, DataType.HEALTH) + encode_health(self.health)
        if command == Command.GET_SAMPLERATE:
            t_us = round(1e6 / self.config.sample_rate_hz)
            return encode_descriptor(4, False, DataType.SAMPLERATE) + t_us.to_bytes(2, "little") * 2
        if command == Command.STOP:
            self.scanning = False
            return b""
        if command == Command.RESET:
            self.reset_state()
            return self.config.banner
        if command == Command.SET_MOTOR_PWM:
            self.motor_pwm = int.from_bytes(payload, "little")
            self.motor_on = self.motor_pwm > 0
            return b""
        # SCAN / FORCE_SCAN: (re)start the stream; the motor starts with it.
        self.motor_on = True
        self.scanning = True
        self._t0 = now
        self._theta0 = float(self._rng.uniform(0.0, 360.0))
        self._next_k = 0
        self._last_angle_q6 = MAX_ANGLE_Q6  # the first node's S stays 0 unless the angle wraps after it
        return encode_descriptor(NODE_LEN, True, DataType.SCAN)

    def reset_state(self) -> None:
        """Power-up state: idle, motor off, no partial request (RESET, or a replugged cable)."""
        self.scanning = False
        self.motor_on = False
        self.motor_pwm = 0
        self._rx.clear()
        self._rx_since = None
        self.resets += 1

    # --- device → host ----------------------------------------------------------------------------
    def tick(self, now: float) -> bytes:
        """The scan bytes due by ``now`` (s); also expires a partial request older than its timeout."""
        if not self.responsive:
            return b""
        out = b""
        if self._rx and self._rx_since is not None and now - self._rx_since > self.config.request_timeout_s:
            out = self._parse(now, expire=True)
        if not (self.scanning and self.motor_on):
            if self.scanning:  # motor stopped while scanning: the head stands still, time runs on
                self._next_k = max(self._next_k, math.floor((now - self._t0) * self.config.sample_rate_hz) + 1)
            return out
        cfg = self.config
        dt = 1.0 / cfg.sample_rate_hz
        k_last = math.floor((now - self._t0) * cfg.sample_rate_hz)
        if k_last < self._next_k:
            return out
        k_first = self._next_k
        if (k_last - k_first) * dt > cfg.max_lag_s:
            first_kept = k_last - int(cfg.max_lag_s * cfg.sample_rate_hz)
            self.nodes_skipped += first_kept - k_first
            k_first = first_kept
        k = np.arange(k_first, k_last + 1, dtype=np.int64)
        self._next_k = k_last + 1
        t = self._t0 + k * dt
        deg = (self._theta0 + 360.0 * cfg.scan_rate_hz * (t - self._t0)) % 360.0
        if cfg.angle_jitter_deg > 0.0:
            deg = (deg + self._rng.normal(0.0, cfg.angle_jitter_deg, deg.size)) % 360.0
        angle_q6 = np.minimum(np.rint(deg * 64.0).astype(np.int64), MAX_ANGLE_Q6 - 1) % MAX_ANGLE_Q6
        prev = np.concatenate(([self._last_angle_q6], angle_q6[:-1]))
        start = angle_q6 < prev
        if self._last_angle_q6 == MAX_ANGLE_Q6:
            start[0] = False
        self._last_angle_q6 = int(angle_q6[-1])
        dist_m, quality = self._ranges(np.deg2rad(angle_q6 / 64.0), t)
        dist_m = np.asarray(dist_m, dtype=np.float64)
        ok = np.isfinite(dist_m) & (dist_m > 0.0)
        dist_q2 = np.where(ok, np.clip(np.rint(np.where(ok, dist_m, 0.0) * 4000.0), 1, 0xFFFF), 0).astype(np.int64)
        quality = np.where(ok, np.clip(np.asarray(quality, dtype=np.int64), 0, 63), 0)
        self.nodes_sent += int(k.size)
        self.revolutions += int(np.count_nonzero(start))
        return out + encode_nodes(start, quality, angle_q6, dist_q2)
