"""RPLIDAR A1/A2 client on pyserial (115200 baud, 8N1): info, health, reset, motor, scans.

Requests are written whole; every answer is awaited with a deadline (``timeout_s``): a descriptor
that does not come raises :class:`~drivers.lidar.errors.LidarTimeoutError`, one of the wrong type or
length a :class:`~drivers.lidar.errors.LidarProtocolError`, a port that fails (unplugged, hung up)
a :class:`~drivers.lidar.errors.LidarPortLostError` (a ``LinkLostError``).

Scanning: :meth:`RplidarClient.start_scan` sends SCAN (or FORCE_SCAN), checks the descriptor, and
starts a reader thread that blocks on the port, decodes the node stream
(:class:`~drivers.lidar.protocol.NodeStreamDecoder`: bad nodes dropped and counted, resync on the next
valid nodes) and assembles revolutions (:class:`~drivers.lidar.scan.ScanAssembler`) into a bounded
queue (the oldest scan is dropped when the consumer falls behind, and counted). Consumers take scans
with :meth:`get_scan` (blocking, bounded), :meth:`poll_scan` / :meth:`latest_scan` (never block) or
:meth:`iter_scans`; a reader that lost the port or saw no scan for ``scan_timeout_s`` hands its error
to the consumer.

Node times: the reader stamps every read when it returns (``clock``, monotonic s) and dates each node
back from the end of its read by the stream's byte period (the sample time from GET_SAMPLERATE / 5
bytes; the line's byte time, 10 bits at ``baudrate``, where the device does not answer it), never
earlier than the node before. The revolution rate follows from the first nodes' times.

Motor: the A1's motor runs while DTR is low (``dtr = False``); an A2/A3 takes SET_MOTOR_PWM (u16 LE
duty). ``motor="auto"`` does both (as common hosts do), ``"dtr"`` or ``"pwm"`` one, ``"none"`` leaves
the motor alone. A pty has no modem lines: setting DTR fails there (ENOTTY), which is logged once and
tolerated.
"""

from __future__ import annotations

import contextlib
import logging
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal, Self

import numpy as np
import serial

from drivers.base import DriverClient
from drivers.lidar.errors import (
    LidarError,
    LidarHealthError,
    LidarPortLostError,
    LidarProtocolError,
    LidarTimeoutError,
)
from drivers.lidar.protocol import (
    DEFAULT_MOTOR_PWM,
    DESCRIPTOR_LEN,
    HEALTH_LEN,
    INFO_LEN,
    MAX_MOTOR_PWM,
    NODE_LEN,
    SYNC,
    SYNC2,
    Command,
    DataType,
    DeviceHealth,
    DeviceInfo,
    HealthStatus,
    NodeStreamDecoder,
    ResponseDescriptor,
    build_request,
    decode_descriptor,
    decode_health,
    decode_info,
    motor_pwm_payload,
)
from drivers.lidar.scan import LidarScan, ScanAssembler

__all__ = ["LidarStats", "MotorMode", "RplidarClient", "RplidarConfig"]

_log = logging.getLogger(__name__)

MotorMode = Literal["auto", "dtr", "pwm", "none"]
_MOTOR_MODES = ("auto", "dtr", "pwm", "none")


@dataclass(frozen=True)
class RplidarConfig:
    """Settings of an :class:`RplidarClient` (units: s, baud, nodes, scans).

    ``timeout_s``: wait for a descriptor or a payload; ``scan_timeout_s``: longest wait for the next
    revolution while scanning; ``reset_settle_s``: wait after RESET (the device reboots and prints a
    banner) before the input is flushed; ``stop_settle_s``: wait after STOP for bytes in flight;
    ``read_batch_s``: after the first byte of a chunk, the reader waits this long so that it reads
    the bytes that follow in one go (fewer wake-ups); ``queue_size``: scans kept for the consumer;
    ``min_nodes``: shortest revolution kept; ``resync_confirm``: consecutive valid nodes that confirm
    an alignment after sync was lost; ``motor_pwm``: SET_MOTOR_PWM duty to start the motor (0..1023);
    ``sample_period_s``: time of one sample (s), for dating nodes; None asks the device (GET_SAMPLERATE,
    once) and falls back to the line's byte time where it does not answer; ``stop_on_open``: send STOP
    when the port opens (a device left scanning by an earlier host would answer no request).
    """

    port: str
    baudrate: int = 115200
    timeout_s: float = 1.0
    scan_timeout_s: float = 3.0
    reset_settle_s: float = 0.5
    stop_settle_s: float = 0.02
    read_batch_s: float = 0.02
    queue_size: int = 8
    min_nodes: int = 10
    resync_confirm: int = 3
    motor: MotorMode = "auto"
    motor_pwm: int = DEFAULT_MOTOR_PWM
    write_timeout_s: float = 0.5
    sample_period_s: float | None = None
    stop_on_open: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ValueError(f"RplidarConfig.port must be a device path, got {self.port!r}")
        if self.baudrate <= 0:
            raise ValueError(f"RplidarConfig.baudrate must be > 0, got {self.baudrate!r}")
        for name in ("timeout_s", "scan_timeout_s", "write_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"RplidarConfig.{name} must be > 0 s, got {getattr(self, name)!r}")
        for name in ("reset_settle_s", "stop_settle_s", "read_batch_s"):
            if not 0.0 <= getattr(self, name) <= 10.0:
                raise ValueError(f"RplidarConfig.{name} must be in 0..10 s, got {getattr(self, name)!r}")
        for name in ("queue_size", "min_nodes", "resync_confirm"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"RplidarConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.motor not in _MOTOR_MODES:
            raise ValueError(f"RplidarConfig.motor must be one of {', '.join(_MOTOR_MODES)}, got {self.motor!r}")
        if not 0 <= self.motor_pwm <= MAX_MOTOR_PWM:
            raise ValueError(f"RplidarConfig.motor_pwm must be in 0..{MAX_MOTOR_PWM}, got {self.motor_pwm!r}")
        if self.sample_period_s is not None and not 0.0 < self.sample_period_s < 0.1:
            raise ValueError(f"RplidarConfig.sample_period_s must be in (0, 0.1) s, got {self.sample_period_s!r}")


@dataclass(frozen=True)
class LidarStats:
    """Counters of the scan stream: bytes read, nodes decoded and dropped, bytes skipped resyncing,
    resyncs, revolutions assembled / dropped by a full queue / too short, start flags rejected, and
    bytes skipped while looking for a descriptor."""

    bytes_in: int
    nodes_ok: int
    bad_nodes: int
    skipped_bytes: int
    resyncs: int
    scans: int
    scans_dropped: int
    short_revolutions: int
    false_starts: int
    descriptor_garbage: int


class RplidarClient(DriverClient):
    """An RPLIDAR on a serial port: ``with RplidarClient("/dev/ttyUSB0") as lidar: …``.

    Keyword arguments are the fields of :class:`RplidarConfig`; ``clock`` gives the node times
    (monotonic s).
    """

    def __init__(self, port: str, *, baudrate: int = 115200, clock: Callable[[], float] = time.monotonic,
                 **options: object) -> None:
        self.config = RplidarConfig(port=port, baudrate=baudrate, **options)  # type: ignore[arg-type]
        self._clock = clock
        self._serial: serial.Serial | None = None
        self._io_lock = threading.RLock()
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._reader_error: LidarError | None = None
        self._scans: deque[LidarScan] = deque(maxlen=self.config.queue_size)
        self._cond = threading.Condition()
        self._decoder = NodeStreamDecoder(synced=True, confirm=self.config.resync_confirm)
        self._assembler = ScanAssembler(min_nodes=self.config.min_nodes)
        self._scans_total = 0
        self._scans_dropped = 0
        self._descriptor_garbage = 0
        self._dtr_failed = False
        self._last_scan_time = 0.0
        self._last_node_time = -np.inf
        self._sample_period_s: float | None = None  # s per sample; 0: unknown (line byte time)
        self._stream_byte_s = 10.0 / float(baudrate)
        self._clock_fit = _StreamClock(self._stream_byte_s, measure_rate=True)
        #: Whether the motor was last started (True) or stopped (False) by this client; None: not touched.
        self.motor_running: bool | None = None
        #: The byte time of the line (s): 10 bits a byte (8N1).
        self.byte_time_s = 10.0 / float(baudrate)

    @classmethod
    def from_config(cls, config: RplidarConfig, *, clock: Callable[[], float] = time.monotonic) -> RplidarClient:
        """A client with the settings of ``config``."""
        fields = {k: getattr(config, k) for k in RplidarConfig.__dataclass_fields__ if k not in ("port", "baudrate")}
        return cls(config.port, baudrate=config.baudrate, clock=clock, **fields)

    # --- lifecycle --------------------------------------------------------------------------------
    def open(self) -> Self:
        """Open the serial port (no-op when open); raises LidarPortLostError when it cannot be opened."""
        if self._serial is not None:
            return self
        cfg = self.config
        try:
            self._serial = serial.Serial(cfg.port, cfg.baudrate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                         stopbits=serial.STOPBITS_ONE, timeout=cfg.timeout_s,
                                         write_timeout=cfg.write_timeout_s)
        except (serial.SerialException, OSError) as exc:
            raise LidarPortLostError(f"cannot open the LiDAR port {cfg.port}: {exc}") from exc
        self._reader_error = None
        self.motor_running = None  # a device that was unplugged comes back with its motor off
        if cfg.stop_on_open:
            try:  # a device left scanning by an earlier host streams nodes: quiet it first
                self._write(build_request(Command.STOP))
                time.sleep(cfg.stop_settle_s)
                self._flush_input()
            except LidarError:
                with contextlib.suppress(Exception):
                    self._serial.close()
                self._serial = None
                raise
        return self

    def close(self) -> None:
        """Stop scanning and the motor (best effort) and close the port; idempotent, never raises for a
        port already gone."""
        if self._serial is None:
            return
        with contextlib.suppress(LidarError):
            self.stop()
        with contextlib.suppress(LidarError):
            if self.motor_running:
                self.stop_motor()
        self._join_reader()
        with contextlib.suppress(Exception):
            self._serial.close()
        self._serial = None

    @property
    def is_open(self) -> bool:
        """True while the port is open."""
        return self._serial is not None

    @property
    def scanning(self) -> bool:
        """True while the reader thread runs."""
        return self._reader is not None and self._reader.is_alive()

    @property
    def dtr_supported(self) -> bool:
        """False once setting DTR failed (a pty, or an adapter without modem lines)."""
        return not self._dtr_failed

    def stats(self) -> LidarStats:
        """The stream's counters so far (all since the client was made)."""
        d, a = self._decoder, self._assembler
        return LidarStats(bytes_in=d.bytes_in, nodes_ok=d.nodes_ok, bad_nodes=d.bad_nodes,
                          skipped_bytes=d.skipped_bytes, resyncs=d.resyncs, scans=self._scans_total,
                          scans_dropped=self._scans_dropped, short_revolutions=a.short_revolutions,
                          false_starts=a.false_starts, descriptor_garbage=self._descriptor_garbage)

    # --- requests -----------------------------------------------------------------------------------
    def get_info(self) -> DeviceInfo:
        """GET_INFO: model, firmware, hardware, serial number."""
        desc = self._request(Command.GET_INFO)
        self._expect(desc, "GET_INFO", DataType.INFO, INFO_LEN, multiple=False)
        return decode_info(self._read_exact(INFO_LEN, "GET_INFO payload"))

    def get_health(self) -> DeviceHealth:
        """GET_HEALTH: status and error code."""
        desc = self._request(Command.GET_HEALTH)
        self._expect(desc, "GET_HEALTH", DataType.HEALTH, HEALTH_LEN, multiple=False)
        return decode_health(self._read_exact(HEALTH_LEN, "GET_HEALTH payload"))

    def get_samplerate(self) -> tuple[float, float]:
        """GET_SAMPLERATE: the time of one sample (s) in the standard and in the express scan."""
        desc = self._request(Command.GET_SAMPLERATE)
        self._expect(desc, "GET_SAMPLERATE", DataType.SAMPLERATE, 4, multiple=False)
        raw = self._read_exact(4, "GET_SAMPLERATE payload")
        standard_us, express_us = int.from_bytes(raw[:2], "little"), int.from_bytes(raw[2:], "little")
        if standard_us == 0:
            raise LidarProtocolError("GET_SAMPLERATE: a standard sample time of 0 µs")
        return standard_us * 1e-6, express_us * 1e-6

    def reset(self) -> None:
        """RESET: the device reboots (stops scanning); waits ``reset_settle_s``, then drops its banner."""
        self._stop_reader_for_command()
        self._write(build_request(Command.RESET))
        self.motor_running = None  # the device rebooted: an A2's motor is off, an A1's follows DTR
        time.sleep(self.config.reset_settle_s)
        self._flush_input()

    def stop(self) -> None:
        """STOP: the device leaves scanning (idle, laser off); the reader stops and the input is flushed.

        The motor keeps its state (see :meth:`stop_motor`).
        """
        port = self._port()
        self._reader_stop.set()
        self._write(build_request(Command.STOP))
        self._join_reader()
        time.sleep(self.config.stop_settle_s)
        with contextlib.suppress(serial.SerialException, OSError):
            port.reset_input_buffer()

    def start_motor(self, pwm: int | None = None) -> None:
        """Start the motor: DTR low (A1) and/or SET_MOTOR_PWM ``pwm`` (A2; default ``motor_pwm``)."""
        duty = self.config.motor_pwm if pwm is None else int(pwm)
        if not 0 < duty <= MAX_MOTOR_PWM:
            raise ValueError(f"motor PWM to start must be in 1..{MAX_MOTOR_PWM}, got {duty}")
        self._set_motor(running=True, pwm=duty)

    def stop_motor(self) -> None:
        """Stop the motor: SET_MOTOR_PWM 0 (A2) and/or DTR high (A1)."""
        self._set_motor(running=False, pwm=0)

    def set_motor_pwm(self, pwm: int) -> None:
        """SET_MOTOR_PWM with duty ``pwm`` (0..1023), whatever the motor mode (A2/A3)."""
        self._write(build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(pwm)))

    def _set_motor(self, *, running: bool, pwm: int) -> None:
        mode = self.config.motor
        if mode == "none":
            return
        port = self._port()
        if mode in ("auto", "pwm"):
            self.set_motor_pwm(pwm)
        if mode in ("auto", "dtr") and not self._dtr_failed:
            try:
                port.dtr = not running  # DTR low runs an A1's motor
            except OSError as exc:  # a pty (ENOTTY) or an adapter without modem lines
                self._dtr_failed = True
                _log.info("LiDAR port %s has no DTR line (%s): motor switched by SET_MOTOR_PWM only",
                          self.config.port, exc)
        self.motor_running = running

    # --- scanning -------------------------------------------------------------------------------------
    def start_scan(self, *, force: bool = False, check_health: bool = True) -> None:
        """Start the motor, send SCAN (FORCE_SCAN with ``force``), check the descriptor, start the reader.

        With ``check_health`` a device in ERROR raises LidarHealthError first (``reset()`` may clear it).
        """
        if self.scanning:
            return
        self._reader_error = None
        if check_health:
            health = self.get_health()
            if health.status == HealthStatus.ERROR:
                raise LidarHealthError(health.error_code, "cannot start scanning")
            if health.status == HealthStatus.WARNING:
                _log.warning("LiDAR health warning, error code 0x%04X", health.error_code)
        self._stream_byte_s = self._byte_period()
        if self.config.motor != "none" and not self.motor_running:
            self.start_motor()
        command = Command.FORCE_SCAN if force else Command.SCAN
        desc = self._request(command)
        self._expect(desc, command.name, DataType.SCAN, NODE_LEN, multiple=True)
        self._decoder.reset(synced=True)
        self._assembler.reset()
        with self._cond:
            self._scans.clear()
        self._reader_error = None
        self._reader_stop.clear()
        self._last_scan_time = self._clock()
        self._last_node_time = -np.inf
        self._clock_fit = _StreamClock(self._stream_byte_s, measure_rate=self._sample_period_s == 0.0)
        self._reader = threading.Thread(target=self._read_loop, name="rplidar-reader", daemon=True)
        self._reader.start()

    def _byte_period(self) -> float:
        """Seconds per byte of the node stream: the sample time (config, else GET_SAMPLERATE, asked once) / 5,
        or the line's byte time where the device does not answer GET_SAMPLERATE."""
        if self.config.sample_period_s is not None:
            self._sample_period_s = self.config.sample_period_s
        elif self._sample_period_s is None:
            try:
                self._sample_period_s = self.get_samplerate()[0]
            except (LidarTimeoutError, LidarProtocolError) as exc:
                _log.info("LiDAR does not answer GET_SAMPLERATE (%s): node times at the line's byte time", exc)
                self._sample_period_s = 0.0
        if self._sample_period_s > 0.0:
            return max(self._sample_period_s / NODE_LEN, self.byte_time_s)
        return self.byte_time_s

    def get_scan(self, timeout_s: float | None = None) -> LidarScan:
        """The next revolution, waiting up to ``timeout_s`` (default ``scan_timeout_s``).

        Raises LidarTimeoutError when none comes, the reader's error (e.g. LidarPortLostError) when it
        stopped, LidarError when not scanning.
        """
        wait = self.config.scan_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait
        with self._cond:
            while not self._scans:
                self._raise_reader_error()
                if not self.scanning:
                    raise LidarError("the LiDAR is not scanning: call start_scan() first")
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise LidarTimeoutError(f"no LiDAR revolution within {wait:.2f} s")
                self._cond.wait(min(left, 0.1))
            return self._scans.popleft()

    def poll_scan(self) -> LidarScan | None:
        """The oldest queued revolution, or None; never blocks. Raises the reader's error once it stopped."""
        with self._cond:
            if self._scans:
                return self._scans.popleft()
        self._raise_reader_error()
        return None

    def latest_scan(self) -> LidarScan | None:
        """The newest queued revolution (older ones are discarded), or None; never blocks."""
        with self._cond:
            if self._scans:
                scan = self._scans.pop()
                self._scans.clear()
                return scan
        self._raise_reader_error()
        return None

    def iter_scans(self, max_scans: int | None = None, *, force: bool = False) -> Iterator[LidarScan]:
        """Revolutions as they come (starts scanning if needed); stops after ``max_scans`` if given."""
        if not self.scanning:
            self.start_scan(force=force)
        count = 0
        while max_scans is None or count < max_scans:
            yield self.get_scan()
            count += 1

    # --- internals ------------------------------------------------------------------------------------
    def _port(self) -> serial.Serial:
        if self._serial is None:
            raise LidarError("the LiDAR port is not open: call open() first")
        return self._serial

    def _raise_reader_error(self) -> None:
        if self._reader_error is not None:
            raise self._reader_error

    def _stop_reader_for_command(self) -> None:
        if self.scanning:
            self._reader_stop.set()
            self._join_reader()

    def _join_reader(self) -> None:
        reader = self._reader
        if reader is not None and reader is not threading.current_thread():
            self._reader_stop.set()
            reader.join(timeout=max(2.0, 2 * self.config.timeout_s))
            if reader.is_alive():
                _log.warning("LiDAR reader thread did not stop")
        self._reader = None

    def _write(self, data: bytes) -> None:
        port = self._port()
        with self._io_lock:
            try:
                port.write(data)
                port.flush()
            except serial.SerialTimeoutException as exc:
                raise LidarTimeoutError(f"writing to the LiDAR port timed out after {self.config.write_timeout_s} s") \
                    from exc
            except (serial.SerialException, OSError) as exc:
                raise LidarPortLostError(f"LiDAR port {self.config.port} failed on write: {exc}") from exc

    def _flush_input(self) -> None:
        try:
            self._port().reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise LidarPortLostError(f"LiDAR port {self.config.port} failed: {exc}") from exc

    def _request(self, command: Command) -> ResponseDescriptor:
        """Send a request that answers with a descriptor (not while scanning) and read the descriptor."""
        if self.scanning:
            raise LidarError(f"{command.name} while scanning: call stop() first")
        self._flush_input()
        self._write(build_request(command))
        return self._read_descriptor(command.name)

    def _read_descriptor(self, what: str) -> ResponseDescriptor:
        """Skip bytes up to ``A5 5A`` (a banner, stale nodes), then read the descriptor, within timeout_s."""
        deadline = time.monotonic() + self.config.timeout_s
        head = bytearray()
        while True:
            need = 2 - len(head)
            head += self._read_until(need, deadline, f"{what} descriptor")
            while len(head) >= 2 and not (head[0] == SYNC and head[1] == SYNC2):
                del head[0]
                self._descriptor_garbage += 1
            if len(head) == 2:
                break
        rest = self._read_until(DESCRIPTOR_LEN - 2, deadline, f"{what} descriptor")
        return decode_descriptor(bytes(head) + rest)

    def _read_exact(self, n: int, what: str) -> bytes:
        return self._read_until(n, time.monotonic() + self.config.timeout_s, what)

    def _read_until(self, n: int, deadline: float, what: str) -> bytes:
        port = self._port()
        out = bytearray()
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise LidarTimeoutError(f"no {what} from the LiDAR within {self.config.timeout_s:.2f} s "
                                        f"(got {len(out)} of {n} bytes)")
            try:
                out += self._read_available(port, n - len(out), left)
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                raise LidarPortLostError(f"LiDAR port {self.config.port} failed on read: {exc}") from exc
        return bytes(out)

    @staticmethod
    def _read_available(port: serial.Serial, limit: int, wait_s: float) -> bytes:
        """Up to ``limit`` bytes that are there, after waiting up to ``wait_s`` for the first one; b"" when
        none came. Raises SerialException/OSError when the port is gone (readable, but nothing to read)."""
        ready, _, _ = select.select([port.fileno()], [], [], max(0.0, wait_s))
        if not ready:
            return b""
        waiting = port.in_waiting
        # Readable with nothing waiting is a hang-up: pyserial's read raises SerialException then.
        return bytes(port.read(min(limit, waiting) if waiting else 1))

    @staticmethod
    def _expect(desc: ResponseDescriptor, what: str, data_type: int, length: int, *, multiple: bool) -> None:
        if desc.data_type != data_type or desc.length != length or desc.multiple != multiple:
            mode = "multiple" if multiple else "single"
            got = "multiple" if desc.multiple else "single"
            raise LidarProtocolError(
                f"{what}: expected a {mode} response of type 0x{data_type:02X} and {length} bytes, got a {got} "
                f"response of type 0x{desc.data_type:02X} and {desc.length} bytes")

    def _read_loop(self) -> None:
        """Reader thread: wait for bytes (bounded), decode, assemble, queue; hand errors to the consumer.

        After the first bytes of a batch it keeps reading what arrives for ``read_batch_s``, stamping every
        read, then decodes the batch at once; a node's time is the stamp of the read that brought its last
        byte, dated back by the bytes that followed it in that read at the stream's byte period.
        """
        port = self._serial
        assert port is not None
        cfg = self.config
        while not self._reader_stop.is_set():
            pieces: list[bytes] = []
            stamps: list[float] = []
            try:
                data = self._read_available(port, 1 << 16, 0.1)
                if data:
                    pieces.append(data)
                    stamps.append(self._clock())
                    batch_end = time.monotonic() + cfg.read_batch_s
                    while not self._reader_stop.is_set():
                        left = batch_end - time.monotonic()
                        if left <= 0.0:
                            break
                        more = self._read_available(port, 1 << 16, left)
                        if more:
                            pieces.append(more)
                            stamps.append(self._clock())
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                if self._reader_stop.is_set():
                    return
                self._fail(LidarPortLostError(f"LiDAR port {cfg.port} failed while scanning: {exc}"))
                return
            now = self._clock()
            if pieces:
                self._decode_batch(pieces, stamps, now)
            if now - self._last_scan_time > cfg.scan_timeout_s:
                d = self._decoder
                self._fail(LidarTimeoutError(f"no LiDAR revolution for {cfg.scan_timeout_s:.2f} s while scanning "
                                             f"({d.bytes_in} bytes, {d.nodes_ok} nodes so far)"))
                return

    def _decode_batch(self, pieces: list[bytes], stamps: list[float], now: float) -> None:
        start = self._decoder.bytes_in
        nodes = self._decoder.feed(b"".join(pieces))
        piece_end = start + np.cumsum([len(piece) for piece in pieces])
        self._clock_fit.add(np.asarray(stamps), piece_end)
        if not len(nodes):
            return
        times = self._clock_fit.times(nodes.end_offset)
        # Never earlier than the node before (the fit moved back a little when a read came early).
        times = np.maximum.accumulate(np.maximum(times, self._last_node_time))
        self._last_node_time = float(times[-1])
        scans = self._assembler.add(nodes, times)
        if scans:
            self._queue(scans, now)

    def _queue(self, scans: list[LidarScan], now: float) -> None:
        with self._cond:
            for scan in scans:
                if len(self._scans) == self._scans.maxlen:
                    self._scans_dropped += 1
                self._scans.append(scan)
                self._scans_total += 1
            self._last_scan_time = now
            self._cond.notify_all()

    def _fail(self, error: LidarError) -> None:
        _log.warning("%s", error)
        with self._cond:
            self._reader_error = error
            self._cond.notify_all()


class _StreamClock:
    """When each byte of a steady stream was sent, from the times its reads returned.

    A read that returns at time A with the stream's bytes up to offset E says the byte E − 1 was sent at
    A − (delay ≥ 0); with the stream's byte period τ, byte o was sent at e₀ + o·τ for a start e₀ ≤ A − E·τ.
    The estimate of e₀ is the least A − E·τ over the reads of the last ``window_s`` (the read that waited
    least); a pause of the stream leaves the window after ``window_s``. With ``measure_rate`` (the device
    did not say its sample time) τ is measured over the window once it spans ``min_span_s``: the slope
    between the least-delayed reads of its two halves.
    """

    def __init__(self, byte_period_s: float, *, measure_rate: bool, window_s: float = 1.0,
                 min_span_s: float = 0.5) -> None:
        self.byte_period_s = byte_period_s
        self.measure_rate = measure_rate
        self.window_s = window_s
        self.min_span_s = min_span_s
        self._stamps: deque[float] = deque()
        self._ends: deque[int] = deque()

    def add(self, stamps: np.ndarray, ends: np.ndarray) -> None:
        """Reads that returned at ``stamps`` (s) with the stream's bytes up to ``ends`` (offsets)."""
        self._stamps.extend(float(t) for t in stamps)
        self._ends.extend(int(e) for e in ends)
        horizon = self._stamps[-1] - self.window_s
        while len(self._stamps) > 1 and self._stamps[0] < horizon:
            self._stamps.popleft()
            self._ends.popleft()
        if self.measure_rate and self._stamps[-1] - self._stamps[0] >= self.min_span_s:
            self._measure_period()

    def _measure_period(self) -> None:
        """The byte period as the slope between the least-delayed read of each half of the window (twice,
        since which read is least delayed depends on the slope)."""
        stamps = np.fromiter(self._stamps, dtype=np.float64, count=len(self._stamps))
        ends = np.fromiter(self._ends, dtype=np.float64, count=len(self._ends))
        mid = stamps[0] + (stamps[-1] - stamps[0]) / 2
        first, second = stamps < mid, stamps >= mid
        if not first.any() or not second.any():
            return
        for _ in range(2):
            lead = stamps - ends * self.byte_period_s
            i = int(np.flatnonzero(first)[np.argmin(lead[first])])
            j = int(np.flatnonzero(second)[np.argmin(lead[second])])
            if ends[j] <= ends[i] or stamps[j] <= stamps[i]:
                return
            self.byte_period_s = (stamps[j] - stamps[i]) / (ends[j] - ends[i])

    def times(self, offsets: np.ndarray) -> np.ndarray:
        """Send times (s) of the bytes just before ``offsets`` (a node's end offset → its last byte)."""
        stamps = np.fromiter(self._stamps, dtype=np.float64, count=len(self._stamps))
        ends = np.fromiter(self._ends, dtype=np.float64, count=len(self._ends))
        e0 = float(np.min(stamps - ends * self.byte_period_s))
        return e0 + offsets.astype(np.float64) * self.byte_period_s
