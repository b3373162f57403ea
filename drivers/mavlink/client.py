"""A companion computer's MAVLink 2 link to a PX4-style flight controller (pymavlink).

One receive thread parses every message and keeps the telemetry cache and the command
acknowledgements; one send thread keeps the 1 Hz heartbeat and, while enabled, the offboard
setpoint stream (SET_POSITION_TARGET_LOCAL_NED at ``setpoint_hz``). Commands are
COMMAND_LONG with retries until their COMMAND_ACK; unused parameters are NaN, as PX4 expects.

The connection is a pymavlink string: a serial device on the robot (``/dev/ttyTHS2,921600``),
``udpin:127.0.0.1:14540`` against a simulator (PX4's simulators send to that port).

A ``udpin`` link is bound to one peer: the configured ``peer`` ("HOST:PORT"), or else the source
address of the first datagram that carries the autopilot's HEARTBEAT. Datagrams from any other
address are refused (not parsed, counted in ``LinkStats.datagrams_refused``) and everything this
side sends goes to the bound peer only, so one spoofed packet can neither inject messages nor
redirect the setpoint stream. Until the peer is bound nothing is sent.

The client follows the driver contract (``drivers.base``): ``open()`` returns the client (a
:class:`~drivers.mavlink.errors.ConnectionLostError` when the endpoint cannot be opened),
``close()`` is idempotent, ``is_open``, context manager; every error is a
:class:`~drivers.mavlink.errors.MavlinkError`. A lost link is a ``LinkLostError``
(``require_link``): the autopilot silent past ``link_timeout_s``, or, as a ``ConnectionLostError``,
the socket or serial port failing under the receive thread (``connection_error``).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

from pymavlink import mavutil

import drivers.mavlink  # noqa: F401  (selects MAVLink 2 before pymavlink is imported)
from core.logging import get_logger
from drivers.base import DriverClient
from drivers.mavlink.errors import (
    AutopilotNotFoundError,
    CommandDeniedError,
    CommandError,
    CommandTimeoutError,
    CommandUnsupportedError,
    ConnectionLostError,
    LinkLostError,
    MavlinkError,
    NotOpenError,
    ParameterError,
)
from drivers.mavlink.px4 import Px4Mode, mode_from_custom
from drivers.mavlink.signing import load_signing_key
from drivers.mavlink.telemetry import Attitude, Battery, Distance, PositionVelocityNed
from drivers.mavlink.tlog import TlogWriter

log = get_logger(__name__)
mavlink = mavutil.mavlink
NAN = float("nan")

#: SET_POSITION_TARGET_LOCAL_NED type masks (a set bit means "ignore this field").
TYPE_MASK_POSITION_YAW = 2552  # x, y, z, yaw
TYPE_MASK_VELOCITY_YAW = 2503  # vx, vy, vz, yaw
TYPE_MASK_POSITION_VELOCITY_YAW = 2496  # x, y, z, vx, vy, vz (feed-forward), yaw
_RESULT_NAMES = {v: k.removeprefix("MAV_RESULT_") for k, v in vars(mavlink).items() if k.startswith("MAV_RESULT_")}
_COMMAND_NAMES = {v: k.removeprefix("MAV_CMD_") for k, v in vars(mavlink).items() if k.startswith("MAV_CMD_")}


_INT_PARAM_TYPES = {mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT16,
                    mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32}


def param_from_wire(value: float, param_type: int) -> float:
    """A PARAM_VALUE's number: PX4 sends integer parameters bytewise in the float32 field."""
    if param_type in _INT_PARAM_TYPES:
        signed = param_type in (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32)
        return float(int.from_bytes(struct.pack("<f", value), "little", signed=signed))
    return float(value)


def param_to_wire(value: float, param_type: int) -> float:
    """The float32 field carrying ``value`` (integer types bytewise, as PX4 expects)."""
    if param_type in _INT_PARAM_TYPES:
        if not float(value).is_integer():
            raise ValueError(f"an integer parameter cannot take {value}")
        signed = param_type in (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32)
        return struct.unpack("<f", int(value).to_bytes(4, "little", signed=signed))[0]
    return float(value)


@dataclass(frozen=True)
class MavlinkConfig:
    """connection: pymavlink connection string; system_id/component_id: this computer (PX4's
    convention: the vehicle's system id, component 191 = onboard computer); heartbeat_hz,
    setpoint_hz: stream rates (Hz; PX4 needs setpoints above 2 Hz, 20 Hz or more is asked);
    command_timeout_s: wait for each COMMAND_ACK (s); command_retries: sends before giving up;
    link_timeout_s: silence of the autopilot (no message of any kind, heartbeat or telemetry)
    that counts as a lost link (s); signing_key_file:
    a 32-byte key (file mode 0600) to sign with and to require on what arrives; tlog_path: a
    telemetry log of every message received, in pymavlink's tlog format."""

    connection: str
    system_id: int = 1
    component_id: int = 191
    autopilot_system: int = 1
    autopilot_component: int = 1
    heartbeat_hz: float = 1.0
    setpoint_hz: float = 30.0
    command_timeout_s: float = 0.5
    command_retries: int = 4
    link_timeout_s: float = 3.0
    signing_key_file: str | None = None
    signing_link_id: int = 0
    tlog_path: str | None = None
    peer: str | None = None

    def __post_init__(self) -> None:
        if not self.connection:
            raise ValueError("connection must be a pymavlink connection string, e.g. udpin:127.0.0.1:14540")
        for name in ("system_id", "component_id", "autopilot_system", "autopilot_component"):
            if not 1 <= getattr(self, name) <= 255:
                raise ValueError(f"{name} must be 1..255, got {getattr(self, name)}")
        if not 20.0 <= self.setpoint_hz <= 200.0:
            raise ValueError(f"setpoint_hz must be 20..200 Hz, got {self.setpoint_hz}")
        if not 0.2 <= self.heartbeat_hz <= 10.0:
            raise ValueError(f"heartbeat_hz must be 0.2..10 Hz, got {self.heartbeat_hz}")
        if self.command_timeout_s <= 0 or self.command_retries < 1 or self.link_timeout_s <= 0:
            raise ValueError("command_timeout_s and link_timeout_s must be positive, command_retries >= 1")
        if not 0 <= self.signing_link_id <= 255:
            raise ValueError("signing_link_id must be 0..255")
        if self.peer is not None:
            parse_peer(self.peer)


def parse_peer(text: str) -> tuple[str, int]:
    """("HOST", PORT) of a "HOST:PORT" peer address (an IPv4 address); ValueError otherwise."""
    host, sep, port = text.rpartition(":")
    try:
        number = int(port)
        socket.inet_aton(host)
    except (ValueError, OSError):
        number = -1
    if not sep or not host or not 1 <= number <= 65535:
        raise ValueError(f"peer must be HOST:PORT with an IPv4 host, got {text!r}")
    return host, number


class UdpPeerFilter:
    """Binds a pymavlink ``udpin`` connection to one peer (see the module docstring): replaces the
    connection's ``recv`` so that datagrams from other addresses are refused, and keeps its list of
    destinations at the bound peer alone. ``bind(address)`` binds it (the first call counts)."""

    def __init__(self, conn: Any, peer: tuple[str, int] | None = None) -> None:
        self._conn = conn
        self.peer: tuple[str, int] | None = None
        self.refused = 0
        self.last_source: tuple[str, int] | None = None
        conn.clients = set()
        conn.recv = self.recv
        if peer is not None:
            self.bind(peer)

    def bind(self, address: tuple[str, int]) -> None:
        if self.peer is None:
            self.peer = (str(address[0]), int(address[1]))
            self._conn.clients = {self.peer}
            self._conn.clients_last_alive = {self.peer: time.time()}

    def recv(self, n: int | None = None) -> bytes | str:
        try:
            data, source = self._conn.port.recvfrom(65535)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return ""
            raise
        if self.peer is not None and source != self.peer:
            self.refused += 1
            return ""
        self.last_source = source
        if self.peer is not None:
            self._conn.clients_last_alive[self.peer] = time.time()
        return data


@dataclass(frozen=True)
class Setpoint:
    """An offboard setpoint in local NED: position (m), velocity (m/s), yaw (rad); ``type_mask``
    says which are used (position+yaw, velocity+yaw, or position+velocity feed-forward+yaw)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    type_mask: int = TYPE_MASK_POSITION_YAW

    def __post_init__(self) -> None:
        values = (*self.position, *self.velocity, self.yaw)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"setpoint values must be finite, got {values}")
        if self.type_mask not in (TYPE_MASK_POSITION_YAW, TYPE_MASK_VELOCITY_YAW, TYPE_MASK_POSITION_VELOCITY_YAW):
            raise ValueError(f"unsupported type_mask {self.type_mask}")


@dataclass(frozen=True)
class Stamped:
    """A telemetry value and when it arrived (monotonic s)."""

    value: Any
    received: float

    def age(self, now: float | None = None) -> float:
        return (time.monotonic() if now is None else now) - self.received


@dataclass
class LinkStats:
    """Counts and timings of the link (times in s)."""

    messages_received: int = 0
    setpoints_sent: int = 0
    #: datagrams from an address other than the bound peer (udpin links), refused unparsed
    datagrams_refused: int = 0
    heartbeats_sent: int = 0
    commands_sent: int = 0
    command_retries: int = 0
    #: Commands taken as accepted from the autopilot's reported state, their ACK lost.
    commands_confirmed_by_state: int = 0
    #: COMMAND_LONG → COMMAND_ACK round trips of the last commands.
    command_round_trips: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    #: Send times of the last setpoints (monotonic s), for rate and jitter.
    setpoint_times: deque[float] = field(default_factory=lambda: deque(maxlen=5000))


class MavlinkClient(DriverClient):
    """The companion side of the link. ``open()`` starts the threads; ``close()`` stops them."""

    def __init__(self, config: MavlinkConfig, connect: Callable[..., Any] = mavutil.mavlink_connection) -> None:
        self.config = config
        self._connect = connect
        self._conn: Any = None
        self._tlog: TlogWriter | None = None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Condition()
        self._telemetry: dict[str, Stamped] = {}
        self._last_from_autopilot = -math.inf
        #: (start, end) monotonic s of the recent silences of the autopilot longer than 0.1 s.
        self._gaps: collections.deque[tuple[float, float]] = collections.deque(maxlen=64)
        self._acks: dict[int, tuple[Any, float]] = {}
        self._params: dict[str, tuple[float, float]] = {}
        self._setpoint: Setpoint | None = None
        self._streaming = False
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.stats = LinkStats()
        self._peer_filter: UdpPeerFilter | None = None
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=100)
        self._connection_error: str | None = None
        #: Called about every 50 ms while a call blocks waiting for the autopilot (heartbeats,
        #: positions, modes, parameters, each COMMAND_ACK): a service watchdog's ping, so a
        #: bounded wait is not taken for a stalled caller.
        self.on_wait: Callable[[], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> Self:
        """Open the connection, start the receive and send threads (no-op when open) and return the
        client. ``ConnectionLostError`` when the endpoint cannot be opened, ``SigningKeyError`` for
        a refused key file; an OSError of the tlog file is raised as it is."""
        if self._conn is not None:
            return self
        try:
            conn = self._connect(self.config.connection, source_system=self.config.system_id,
                                 source_component=self.config.component_id, dialect="common")
        except OSError as exc:  # a socket that cannot bind, a serial device absent (SerialException)
            raise ConnectionLostError(f"cannot open the MAVLink connection {self.config.connection}: "
                                      f"{exc}") from exc
        try:
            self._peer_filter = None
            if self.config.connection.startswith("udpin:") and hasattr(conn, "port"):
                peer = parse_peer(self.config.peer) if self.config.peer else None
                self._peer_filter = UdpPeerFilter(conn, peer)
            if self.config.signing_key_file:
                key = load_signing_key(self.config.signing_key_file)
                conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None,
                                   link_id=self.config.signing_link_id)
            if self.config.tlog_path:
                self._tlog = TlogWriter(self.config.tlog_path)
                conn.mav.set_send_callback(self._tlog.write)
        except BaseException:
            with contextlib.suppress(Exception):
                conn.close()
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None
            self._peer_filter = None
            raise
        self._conn = conn
        self._connection_error = None
        self._stop.clear()
        self._threads = [threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True),
                         threading.Thread(target=self._send_loop, name="mavlink-tx", daemon=True)]
        for thread in self._threads:
            thread.start()
        return self

    def close(self) -> None:
        """Stop the threads (each joined up to 2 s) and close the connection and the tlog; a no-op
        when closed, and silent about a connection already gone."""
        self._stop.set()
        for thread in self._threads:
            thread.join(2.0)
        self._threads = []
        conn, self._conn = self._conn, None
        try:
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()
        finally:
            if self._tlog is not None:
                tlog, self._tlog = self._tlog, None
                tlog.close()

    @property
    def is_open(self) -> bool:
        """True between ``open()`` and ``close()``."""
        return self._conn is not None

    @property
    def connection_error(self) -> str | None:
        """The receive thread's last connection failure (None: the connection works)."""
        return self._connection_error

    # -- threads -----------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            try:
                message = conn.recv_match(blocking=True, timeout=0.05)
            except Exception as exc:  # pymavlink raises OSError and its own errors on a broken port
                text = f"{type(exc).__name__}: {exc}"
                if text != self._connection_error:  # logged once, not at every retry
                    log.exception("MAVLink receive failed", extra={"error": text})
                self._connection_error = text
                self._stop.wait(0.1)
                continue
            if message is None:
                continue
            if self._connection_error is not None:
                log.info("MAVLink connection receiving again", extra={"error": self._connection_error})
                self._connection_error = None
            self._on_message(message)

    def _on_message(self, message: Any) -> None:
        kind = message.get_type()
        if kind == "BAD_DATA":
            return
        if self._tlog is not None:
            self._tlog.write(message)
        now = time.monotonic()
        self.stats.messages_received += 1
        source = (message.get_srcSystem(), message.get_srcComponent())
        from_autopilot = source == (self.config.autopilot_system, self.config.autopilot_component)
        peer_filter = self._peer_filter
        if peer_filter is not None:
            self.stats.datagrams_refused = peer_filter.refused
            if peer_filter.peer is None:
                if not (from_autopilot and kind == "HEARTBEAT") or peer_filter.last_source is None:
                    return  # nothing counts before the autopilot's first heartbeat names the peer
                peer_filter.bind(peer_filter.last_source)
                log.info("MAVLink peer bound", extra={"peer": f"{peer_filter.peer[0]}:{peer_filter.peer[1]}"})
        with self._state_lock:
            if from_autopilot:
                if now - self._last_from_autopilot > 0.1 and math.isfinite(self._last_from_autopilot):
                    self._gaps.append((self._last_from_autopilot, now))
                self._last_from_autopilot = now
            if kind == "COMMAND_ACK":
                if message.target_system in (0, self.config.system_id) and \
                        message.target_component in (0, self.config.component_id):
                    self._acks[message.command] = (message, now)
                    self._state_lock.notify_all()
            elif kind == "PARAM_VALUE":
                self._params[message.param_id] = (param_from_wire(message.param_value, message.param_type), now)
                self._state_lock.notify_all()
            elif kind == "STATUSTEXT":
                self.statustexts.append((now, message.severity, message.text))
            elif from_autopilot:
                self._telemetry[kind] = Stamped(message, now)
                if kind == "HEARTBEAT":
                    self._state_lock.notify_all()

    def _send_loop(self) -> None:
        period = 1.0 / self.config.setpoint_hz
        heartbeat_period = 1.0 / self.config.heartbeat_hz
        next_tick = time.monotonic()
        next_heartbeat = next_tick
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._send(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                          mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                          mavlink.MAV_STATE_ACTIVE))
                self.stats.heartbeats_sent += 1
                next_heartbeat += heartbeat_period
                if next_heartbeat < now:
                    next_heartbeat = now + heartbeat_period
            with self._state_lock:
                setpoint = self._setpoint if self._streaming else None
            if setpoint is not None:
                self._send_setpoint(setpoint)
            next_tick += period
            if next_tick < time.monotonic():  # fell behind (a stall): restart the grid, no burst
                next_tick = time.monotonic() + period
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def _send(self, build: Callable[[Any], None]) -> None:
        conn = self._conn
        if conn is None:
            raise NotOpenError(f"the MAVLink link {self.config.connection} is not open; call open()")
        with self._send_lock:
            build(conn.mav)

    def _send_setpoint(self, setpoint: Setpoint) -> None:
        boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        x, y, z = setpoint.position
        vx, vy, vz = setpoint.velocity
        self._send(lambda mav: mav.set_position_target_local_ned_send(
            boot_ms, self.config.autopilot_system, self.config.autopilot_component, mavlink.MAV_FRAME_LOCAL_NED,
            setpoint.type_mask, x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, setpoint.yaw, 0.0))
        self.stats.setpoints_sent += 1
        self.stats.setpoint_times.append(time.monotonic())

    # -- telemetry ---------------------------------------------------------------------------
    def telemetry(self, kind: str) -> Stamped | None:
        """The latest message of ``kind`` (e.g. "ATTITUDE", "LOCAL_POSITION_NED") from the autopilot."""
        with self._state_lock:
            return self._telemetry.get(kind)

    def _typed(self, kind: str, build: Callable[[Any, float], Any]) -> Any:
        stamped = self.telemetry(kind)
        return None if stamped is None else build(stamped.value, stamped.received)

    def position_velocity_ned(self) -> PositionVelocityNed | None:
        """The latest local position and velocity (None before the first)."""
        return self._typed("LOCAL_POSITION_NED", PositionVelocityNed.from_message)

    def attitude(self) -> Attitude | None:
        """The latest attitude (None before the first)."""
        return self._typed("ATTITUDE", Attitude.from_message)

    def battery(self) -> Battery | None:
        """The latest battery state (None before the first SYS_STATUS)."""
        return self._typed("SYS_STATUS", Battery.from_message)

    def distance(self) -> Distance | None:
        """The latest range finder reading (None before the first)."""
        return self._typed("DISTANCE_SENSOR", Distance.from_message)

    def heartbeat_age(self) -> float:
        beat = self.telemetry("HEARTBEAT")
        return math.inf if beat is None else beat.age()

    def silence_s(self) -> float:
        """Seconds since the last message of any kind from the autopilot (inf: none yet)."""
        with self._state_lock:
            return time.monotonic() - self._last_from_autopilot

    def longest_silence_since(self, since: float) -> float:
        """The longest time (s) the autopilot was silent after monotonic time ``since``, the silence
        going on now included (a link that was down and came back meanwhile shows here)."""
        with self._state_lock:
            now = time.monotonic()
            longest = now - max(self._last_from_autopilot, since)
            for start, end in self._gaps:
                if end > since:
                    longest = max(longest, end - max(start, since))
            return longest

    @property
    def peer(self) -> tuple[str, int] | None:
        """The bound peer of a udpin link (None: not bound yet, or not a udpin link)."""
        return None if self._peer_filter is None else self._peer_filter.peer

    def datagrams_refused(self) -> int:
        """Datagrams refused because they came from another address than the bound peer."""
        return 0 if self._peer_filter is None else self._peer_filter.refused

    def link_alive(self) -> bool:
        """The autopilot was heard within ``link_timeout_s``: heartbeats at 1 Hz alone would make a
        lossy link look dead after two lost in a row, so every message counts."""
        return self.silence_s() < self.config.link_timeout_s

    def armed(self) -> bool:
        beat = self.telemetry("HEARTBEAT")
        return beat is not None and bool(beat.value.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> Px4Mode | None:
        beat = self.telemetry("HEARTBEAT")
        if beat is None or not beat.value.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return mode_from_custom(beat.value.custom_mode)

    def landed_state(self) -> int | None:
        """MAV_LANDED_STATE from EXTENDED_SYS_STATE (1 on ground, 2 in air, 3 taking off, 4 landing)."""
        state = self.telemetry("EXTENDED_SYS_STATE")
        return None if state is None else int(state.value.landed_state)

    def snapshot(self) -> dict[str, Any]:
        """Everything cached, in SI units, with the age of each value (s)."""
        now = time.monotonic()
        out: dict[str, Any] = {"link_alive": self.link_alive(), "armed": self.armed()}
        mode = self.mode()
        out["mode"] = mode.name if mode else None
        if (a := self.telemetry("ATTITUDE")) is not None:
            out["attitude"] = {"roll": a.value.roll, "pitch": a.value.pitch, "yaw": a.value.yaw, "age_s": a.age(now)}
        if (p := self.telemetry("LOCAL_POSITION_NED")) is not None:
            v = p.value
            out["local_position"] = {"x": v.x, "y": v.y, "z": v.z, "vx": v.vx, "vy": v.vy, "vz": v.vz,
                                     "age_s": p.age(now)}
        if (d := self.telemetry("DISTANCE_SENSOR")) is not None:
            out["range_m"] = {"distance": d.value.current_distance / 100.0, "age_s": d.age(now)}
        if (s := self.telemetry("SYS_STATUS")) is not None:
            out["battery"] = {"voltage": s.value.voltage_battery / 1000.0, "remaining": s.value.battery_remaining,
                              "age_s": s.age(now)}
        if (e := self.telemetry("EXTENDED_SYS_STATE")) is not None:
            out["landed_state"] = {"value": e.value.landed_state, "age_s": e.age(now)}
        return out

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        """Block until ``predicate()`` holds (re-checked on every autopilot message); else ``MavlinkError``."""
        deadline = time.monotonic() + timeout
        with self._state_lock:
            while not predicate():
                if self.on_wait is not None:
                    self.on_wait()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise MavlinkError(f"timed out after {timeout:.1f} s waiting for {what}")
                self._state_lock.wait(min(left, 0.05))

    def wait_for_autopilot(self, timeout: float = 10.0) -> None:
        """Wait for the autopilot's heartbeat (its system and component, a real autopilot type)."""
        def seen() -> bool:
            beat = self._telemetry.get("HEARTBEAT")
            return beat is not None and beat.value.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        try:
            self.wait_for(seen, timeout, "the autopilot's heartbeat")
        except MavlinkError:
            raise AutopilotNotFoundError(f"no heartbeat from autopilot {self.config.autopilot_system}/"
                                    f"{self.config.autopilot_component} on {self.config.connection} within "
                                    f"{timeout:.1f} s") from None

    def wait_for_position(self, timeout: float = 10.0, max_age: float = 0.5) -> None:
        """Wait until LOCAL_POSITION_NED is fresh (younger than ``max_age`` s)."""
        def fresh() -> bool:
            p = self._telemetry.get("LOCAL_POSITION_NED")
            return p is not None and p.age() < max_age
        self.wait_for(fresh, timeout, "a local position estimate")

    def require_link(self) -> None:
        """Raise ``LinkLostError`` when the autopilot is silent past ``link_timeout_s`` (a
        ``ConnectionLostError`` when the connection itself failed meanwhile)."""
        if not self.link_alive():
            error = self._connection_error
            if error is not None:
                raise ConnectionLostError(f"the MAVLink connection failed ({error}); nothing from the "
                                          f"autopilot for {self.silence_s():.1f} s")
            raise LinkLostError(f"nothing from the autopilot for {self.silence_s():.1f} s")

    # -- commands ----------------------------------------------------------------------------
    def command_long(self, command: int, params: tuple[float, ...] = (), timeout: float | None = None,
                     retries: int | None = None, in_progress_timeout: float = 10.0,
                     confirmed_by: Callable[[], bool] | None = None) -> float:
        """Send COMMAND_LONG until its COMMAND_ACK; returns the round trip (s) of the answered send.

        ``confirmed_by``: the command's effect as the autopilot reports it (armed in the heartbeat,
        the mode it switches to); once it holds, the command counts as accepted without its ACK
        (on a lossy link the ACK is lost as often as the command). Raises ``CommandDeniedError``
        (DENIED / TEMPORARILY_REJECTED / FAILED), ``CommandUnsupportedError`` or
        ``CommandTimeoutError`` (no ACK and no effect after every retry). IN_PROGRESS extends the wait.
        """
        timeout = self.config.command_timeout_s if timeout is None else timeout
        retries = self.config.command_retries if retries is None else retries
        values = [*params, *([NAN] * (7 - len(params)))]
        if len(values) != 7:
            raise ValueError("COMMAND_LONG has seven parameters")
        name = _COMMAND_NAMES.get(command, str(command))
        with self._state_lock:
            self._acks.pop(command, None)
        first_sent = time.monotonic()
        for attempt in range(retries):
            sent = time.monotonic()
            self._send(lambda mav, n=attempt: mav.command_long_send(
                self.config.autopilot_system, self.config.autopilot_component, command, n, *values))
            self.stats.commands_sent += 1
            if attempt:
                self.stats.command_retries += 1
            deadline = sent + timeout
            with self._state_lock:
                while True:
                    ack = self._acks.pop(command, None)
                    if ack is not None:
                        message, received = ack
                        if message.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = max(deadline, received + in_progress_timeout)
                            continue
                        round_trip = received - sent
                        self.stats.command_round_trips.append(round_trip)
                        self._raise_for_result(name, command, int(message.result))
                        return round_trip
                    if confirmed_by is not None and confirmed_by():
                        self.stats.commands_confirmed_by_state += 1
                        log.info("%s: no COMMAND_ACK yet, but the autopilot reports its effect; accepted", name,
                                 extra={"command": name, "attempt": attempt + 1})
                        return time.monotonic() - first_sent
                    if self.on_wait is not None:
                        self.on_wait()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._state_lock.wait(min(left, 0.05))
            log.warning("no COMMAND_ACK for %s (attempt %d of %d)", name, attempt + 1, retries,
                        extra={"command": name})
        raise CommandTimeoutError(f"{name}: no COMMAND_ACK after {retries} sends of {timeout:.2f} s", command, None)

    @staticmethod
    def _raise_for_result(name: str, command: int, result: int) -> None:
        if result == mavlink.MAV_RESULT_ACCEPTED:
            return
        label = _RESULT_NAMES.get(result, str(result))
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            raise CommandUnsupportedError(f"{name}: the autopilot does not support it ({label})", command, result)
        if result in (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED):
            raise CommandDeniedError(f"{name}: refused by the autopilot ({label})", command, result)
        raise CommandError(f"{name}: unexpected result {label}", command, result)

    def arm(self, force: bool = False) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 21196.0 if force else NAN),
                          confirmed_by=self.armed)

    def disarm(self, force: bool = False) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else NAN),
                          confirmed_by=lambda: not self.armed())

    def takeoff(self) -> None:
        """AUTO.TAKEOFF to the autopilot's MIS_TAKEOFF_ALT (every parameter NaN, as PX4 expects)."""
        self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, confirmed_by=lambda: self.mode() is Px4Mode.AUTO_TAKEOFF
                          or self.landed_state() in (mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_IN_AIR))

    def land(self) -> None:
        self.command_long(mavlink.MAV_CMD_NAV_LAND, confirmed_by=lambda: self.mode() is Px4Mode.AUTO_LAND
                          or self.landed_state() == mavlink.MAV_LANDED_STATE_LANDING)

    def set_mode(self, mode: Px4Mode) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed() else 0)
        self.command_long(mavlink.MAV_CMD_DO_SET_MODE, (float(base), float(mode.main), float(mode.sub)),
                          confirmed_by=lambda: self.mode() is mode)

    def wait_for_mode(self, mode: Px4Mode, timeout: float = 3.0) -> None:
        self.wait_for(lambda: self.mode() is mode, timeout, f"mode {mode.name} in the heartbeat")

    def set_message_interval(self, message_id: int, interval_s: float | None) -> None:
        """Ask for a message every ``interval_s`` s (None: stop it)."""
        interval_us = -1.0 if interval_s is None else interval_s * 1e6
        self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval_us))

    # -- parameters --------------------------------------------------------------------------
    def get_param(self, name: str, timeout: float = 1.0) -> float:
        with self._state_lock:
            self._params.pop(name, None)
        for _ in range(self.config.command_retries):
            self._send(lambda mav: mav.param_request_read_send(self.config.autopilot_system,
                                                               self.config.autopilot_component,
                                                               name.encode(), -1))
            try:
                self.wait_for(lambda: name in self._params, timeout / self.config.command_retries, f"PARAM {name}")
            except MavlinkError:
                continue
            with self._state_lock:
                return self._params[name][0]
        raise ParameterError(f"parameter {name}: no PARAM_VALUE within {timeout:.1f} s")

    def set_param(self, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32,
                  timeout: float = 1.0) -> None:
        """PARAM_SET, confirmed by the PARAM_VALUE echo carrying the new value."""
        with self._state_lock:
            self._params.pop(name, None)
        for _ in range(self.config.command_retries):
            wire = param_to_wire(value, param_type)
            self._send(lambda mav, w=wire: mav.param_set_send(self.config.autopilot_system,
                                                              self.config.autopilot_component, name.encode(), w,
                                                              param_type))
            try:
                self.wait_for(lambda: name in self._params, timeout / self.config.command_retries, f"PARAM {name}")
            except MavlinkError:
                continue
            with self._state_lock:
                echoed = self._params[name][0]
            if not math.isclose(echoed, value, rel_tol=1e-6, abs_tol=1e-6):
                raise ParameterError(f"parameter {name}: set {value}, the autopilot kept {echoed}")
            return
        raise ParameterError(f"parameter {name}: no PARAM_VALUE echo within {timeout:.1f} s")

    # -- offboard ----------------------------------------------------------------------------
    def set_setpoint(self, setpoint: Setpoint) -> None:
        """The setpoint the stream sends from now on."""
        with self._state_lock:
            self._setpoint = setpoint

    def start_setpoint_stream(self) -> None:
        with self._state_lock:
            if self._setpoint is None:
                raise MavlinkError("set a setpoint before starting the stream")
            self._streaming = True

    def stop_setpoint_stream(self) -> None:
        with self._state_lock:
            self._streaming = False

    @property
    def streaming(self) -> bool:
        return self._streaming

    def start_offboard(self, setpoint: Setpoint, lead_s: float = 0.3) -> None:
        """Stream ``setpoint`` for ``lead_s`` s, then switch to OFFBOARD and wait for the heartbeat to show it."""
        self.set_setpoint(setpoint)
        self.start_setpoint_stream()
        time.sleep(lead_s)
        self.set_mode(Px4Mode.OFFBOARD)
        self.wait_for_mode(Px4Mode.OFFBOARD)

    def setpoint_rate_stats(self) -> dict[str, float]:
        """Rate (Hz) and interval jitter (ms: p50/p99/max of |interval − period|) of the stream so far."""
        times = list(self.stats.setpoint_times)
        if len(times) < 3:
            return {}
        import numpy as np

        intervals = np.diff(np.asarray(times))
        period = 1.0 / self.config.setpoint_hz
        error_ms = np.abs(intervals - period) * 1e3
        return {"rate_hz": float(1.0 / intervals.mean()), "jitter_p50_ms": float(np.percentile(error_ms, 50)),
                "jitter_p99_ms": float(np.percentile(error_ms, 99)), "jitter_max_ms": float(error_ms.max()),
                "samples": float(len(times))}
