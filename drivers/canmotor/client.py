"""Host driver of the spherical robot's CAN motor controllers (ODrive CANSimple, firmware 0.6 layout).

Every frame is encoded and decoded by :mod:`drivers.canmotor.protocol` (the project's DBC).

API
===

``open_bus(CanBusConfig) -> can.BusABC`` opens a python-can bus (CanMotorError subclass
:class:`BusOpenError` when the interface or channel cannot be opened).

:class:`CanMotorClient` owns one bus and drives the axes (nodes) configured by
:class:`~drivers.canmotor.config.AxisConfig`:

* The driver contract (:mod:`drivers.base`): ``CanMotorClient(CanBusConfig(...), axes)`` is a
  client not yet open; ``open()`` opens the bus, starts the threads and returns the client
  (:class:`BusOpenError`, a ``LinkLostError``, when the bus cannot be opened; a no-op when open),
  ``close()`` (idempotent), ``is_open``, and the context manager (``with client:`` opens and always
  closes). ``CanMotorClient(bus, axes)`` on a python-can bus already open is open at once;
  ``CanMotorClient.from_endpoint({"can": {...}, "nodes": [0, 1]}, axis=AxisConfig(...))`` returns a
  client already open. An operation on a client that is not open raises :class:`ClientClosedError`.
* Errors (:mod:`drivers.canmotor.errors`): every one a :class:`CanMotorError`, itself a
  ``drivers.base.DriverError``; the bus lost (it cannot be opened, a send fails:
  :class:`BusLostError`) and an axis silent past its heartbeat timeout (:class:`AxisLostError`,
  from ``LinkHealth.check()``) are ``drivers.base.LinkLostError``.
* Receiving: one listener decodes every frame. Heartbeat, Get_Encoder_Estimates, Get_Error and
  every other Get_* answer of a configured node are cached with their receive time (the
  client's clock, s). Frames of other nodes, host commands seen on the bus, RTR requests (all
  well formed) are counted as *unexpected*; frames the codec refuses (unknown command ids,
  wrong lengths, extended ids, non-finite estimates) as *rejected*; error frames and failed
  sends or receives as *bus errors*. None of them is acted on; each kind is logged at most
  once per ``log_interval_s``.
* ``bring_up(nodes=None)``: per axis, wait for a heartbeat (:class:`NodeNotFoundError`,
  "node N not on the bus"), Clear_Errors when errors are set (reported in the returned
  :class:`BringUpReport` and logged), Set_Limits, Set_Controller_Mode (velocity control,
  the configured input mode), then CLOSED_LOOP_CONTROL requested while zero velocity is
  streamed, confirmed by a later heartbeat, at most ``closed_loop_attempts`` times
  (:class:`BringUpError` names the state and errors seen); finally fresh encoder estimates
  (asked for when the cyclic ones have not come yet).
* ``set_velocity(node, rev_s, torque_ff=0.0)`` stores the setpoint (rev/s, Nm); non-finite or
  out-of-limit values raise ValueError and change nothing. The setpoints go out as
  Set_Input_Vel, which also feeds each controller's watchdog:

  - ``background=True`` (default): a stream thread sends every brought-up axis each
    ``stream_period_s`` (10 ms by default), and a python-can ``Notifier`` receives. Use a
    wall clock.
  - ``background=False`` (lock step, e.g. against a ``SimClock``): no threads. The control
    loop calls ``service(now)`` every cycle (receive what is waiting, send the setpoints that
    are due) or ``poll()`` and ``send_velocities(now)`` (every axis at once) itself. Blocking
    calls (bring-up, requests, idle, close) run ``service`` and sleep on the clock while they
    wait, so a simulation following that clock advances with them.

  ``stop_stream()`` / ``start_stream()`` pause and resume the stream (``bring_up`` resumes it).
* ``request(node, "Get_…")`` (an RTR frame, waits for the answer), ``get_error(node)``,
  ``estop(node=None)`` (every axis when None), ``idle(node=None)`` (Set_Axis_State IDLE,
  confirmed by a later heartbeat), ``close()`` (every axis to IDLE, best effort within
  ``close_timeout_s``; then the stream, the notifier and the bus stop).
* Health: ``status(node)`` (:class:`AxisStatus`: heartbeat and encoder with ages, Get_Error,
  whether it is armed, lost, dropped out and why), ``health()`` (:class:`LinkHealth`:
  ``safe`` and the problems; ``check()`` raises them), ``is_safe_to_stream()``. An axis whose
  heartbeat is older than ``heartbeat_lost_periods`` periods is lost; an axis that leaves
  CLOSED_LOOP_CONTROL by itself (watchdog, fault) is reported with its decoded errors, is no
  longer streamed and its setpoint is reset to 0 (bring it up again to resume).
* ``counters()``: frames sent and received per message name, rejected, unexpected, bus errors.

Units: rev, rev/s, A, Nm, s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Self

import can

from core.clock import Clock, WallClock
from drivers.base import DriverClient
from drivers.canmotor import protocol
from drivers.canmotor.config import AxisConfig, CanBusConfig, CanEndpoint, axes_for
from drivers.canmotor.errors import (
    AxisLostError,
    BringUpError,
    BusLostError,
    BusOpenError,
    BusSendError,
    CanMotorError,
    ClientClosedError,
    NodeNotFoundError,
    ProtocolError,
    RequestTimeoutError,
    StateNotConfirmedError,
)
from drivers.canmotor.protocol import (
    AxisState,
    ControlMode,
    DecodedFrame,
    ProcedureResult,
    describe_axis_error,
)

_log = logging.getLogger(__name__)

#: Frames due within this much (s) of now are sent now (timer jitter of the stream thread).
_DUE_EPSILON_S = 5e-4
#: Longest single wait (s) of a blocking call in background mode before re-checking.
_WAIT_SLICE_S = 0.05
#: Pause (s) after a receive error, so that a dead bus does not spin the notifier thread.
_ERROR_BACKOFF_S = 0.01
_PHASE_OFF, _PHASE_ARMING, _PHASE_ARMED, _PHASE_DROPPED = "off", "arming", "armed", "dropped"


def open_bus(config: CanBusConfig) -> can.BusABC:
    """Open the python-can bus ``config`` names; BusOpenError (with the cause) when it cannot.
    ``slcan`` opens :class:`drivers.canmotor.slcan_reader.SlcanBus` (python-can's, read in whole reads)."""
    try:
        kwargs = config.bus_kwargs()
        if kwargs.get("interface") == "slcan":  # python-can's slcan with a reader that takes whole reads
            from drivers.canmotor.slcan_reader import SlcanBus

            kwargs.pop("interface")
            return SlcanBus(**kwargs)
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        raise BusOpenError(f"cannot open CAN bus {config.describe()}: {type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------------- snapshots
def _enum_or_int(enum_type: type[AxisState] | type[ProcedureResult], value: int) -> Any:
    try:
        return enum_type(value)
    except ValueError:
        return value


def _state_name(state: AxisState | int | None) -> str:
    if state is None:
        return "unknown"
    return state.name if isinstance(state, AxisState) else f"state {state}"


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The latest Heartbeat of an axis: Axis_Error bits, Axis_State, Procedure_Result (enums where
    0.6 defines the value, else the raw int), Trajectory_Done_Flag, and ``received_at`` (s)."""

    axis_error: int
    axis_state: AxisState | int
    procedure_result: ProcedureResult | int
    trajectory_done: bool
    received_at: float

    @property
    def errors(self) -> str:
        """Axis_Error as names ("no error" for 0)."""
        return describe_axis_error(self.axis_error)

    @property
    def in_closed_loop(self) -> bool:
        return self.axis_state == AxisState.CLOSED_LOOP_CONTROL

    def describe(self) -> str:
        result = self.procedure_result
        result_name = result.name if isinstance(result, ProcedureResult) else str(result)
        return f"state {_state_name(self.axis_state)}, procedure result {result_name}, errors: {self.errors}"


@dataclass(frozen=True, slots=True)
class EncoderEstimate:
    """Get_Encoder_Estimates: ``position`` (rev), ``velocity`` (rev/s), ``received_at`` (s)."""

    position: float
    velocity: float
    received_at: float


@dataclass(frozen=True, slots=True)
class ErrorStatus:
    """Get_Error: ``active_errors`` and ``disarm_reason`` (ODrive.Error bits), ``received_at`` (s)."""

    active_errors: int
    disarm_reason: int
    received_at: float

    @property
    def active(self) -> str:
        return describe_axis_error(self.active_errors)

    @property
    def disarm(self) -> str:
        return describe_axis_error(self.disarm_reason)


@dataclass(frozen=True, slots=True)
class AxisStatus:
    """What the client knows of one axis at ``now`` (s).

    ``phase``: "off" (not brought up, or idled/estopped by this client), "arming" (closed loop
    requested), "armed" (closed loop confirmed), "dropped" (left closed loop by itself;
    ``dropout`` says how). Ages (s) are inf when nothing was received. ``problems``: why the axis
    is not fit to be driven (empty when it is).
    """

    node_id: int
    now: float
    phase: str
    heartbeat: Heartbeat | None
    heartbeat_age_s: float
    lost: bool
    encoder: EncoderEstimate | None
    encoder_age_s: float
    error: ErrorStatus | None
    streaming: bool
    setpoint: float
    torque_ff: float
    feed_age_s: float
    dropout: str
    problems: tuple[str, ...]

    @property
    def armed(self) -> bool:
        return self.phase == _PHASE_ARMED

    @property
    def dropped_out(self) -> bool:
        return self.phase == _PHASE_DROPPED

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """``safe``: every axis asked about is armed, heard from recently, without errors, and fed;
    ``problems``: one line per reason it is not; ``axes``: the status of each."""

    safe: bool
    problems: tuple[str, ...]
    axes: Mapping[int, AxisStatus]

    def check(self) -> None:
        """Raise when not safe: :class:`AxisLostError` (a ``LinkLostError``) when an axis is silent
        (no heartbeat yet, or none within its timeout), else CanMotorError; the message names every
        problem."""
        if self.safe:
            return
        message = "; ".join(self.problems)
        if any(s.lost for s in self.axes.values()):
            raise AxisLostError(message)
        raise CanMotorError(message)


@dataclass(frozen=True, slots=True)
class BringUpReport:
    """One axis brought up: errors found and cleared first (bits, 0 when none), the disarm reason
    Get_Error reported then (None when not asked or not answered), how many closed-loop requests
    it took, and how long it took (s)."""

    node_id: int
    cleared_errors: int
    disarm_reason: int | None
    attempts: int
    duration_s: float

    @property
    def cleared(self) -> str:
        return describe_axis_error(self.cleared_errors)


@dataclass(frozen=True, slots=True)
class CanMotorCounters:
    """Frame counts since the client started: ``sent`` / ``received`` per message name (frames of
    configured nodes that were used), ``rejected`` (refused by the codec) and ``unexpected``
    (well formed, not for this host) with a count per reason, ``bus_errors`` (error frames,
    failed sends and receives), and the last rejection's text."""

    sent: Mapping[str, int]
    received: Mapping[str, int]
    rejected: int
    rejections: Mapping[str, int]
    unexpected: int
    unexpected_reasons: Mapping[str, int]
    bus_errors: int
    last_rejection: str


# ------------------------------------------------------------------------------ internals
class _Axis:
    """Mutable per-axis state (guarded by the client's lock)."""

    def __init__(self, config: AxisConfig) -> None:
        self.config = config
        self.heartbeat: Heartbeat | None = None
        self.encoder: EncoderEstimate | None = None
        self.error: ErrorStatus | None = None
        #: Latest decoded frame per message name, and the receive sequence number it came with.
        self.latest: dict[str, tuple[DecodedFrame, float]] = {}
        self.seq: dict[str, int] = {}
        self.phase = _PHASE_OFF
        self.arming_seq = 0
        self.setpoint = 0.0
        self.torque_ff = 0.0
        self.streaming = False
        self.next_feed: float | None = None
        self.last_feed: float | None = None
        self.dropout = ""
        self.lost_reported = False


class _RateLimitedLog:
    """At most one record per key every ``interval_s`` (wall seconds), with the count since."""

    def __init__(self, interval_s: float) -> None:
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._pending: Counter[str] = Counter()
        self._lock = threading.Lock()

    def __call__(self, level: int, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            self._pending[key] += 1
            if now - self._last.get(key, -math.inf) < self._interval_s:
                return
            count = self._pending.pop(key)
            self._last[key] = now
        suffix = f" ({count} since the last report)" if count > 1 else ""
        _log.log(level, message + suffix, *args)


class _FrameListener(can.Listener):
    """The Notifier's listener: hands every frame (and receive error) to the client."""

    def __init__(self, client: CanMotorClient) -> None:
        self._client = client

    def on_message_received(self, msg: can.Message) -> None:
        self._client._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._client._on_receive_error(exc)
        time.sleep(_ERROR_BACKOFF_S)


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------- client
class CanMotorClient(DriverClient):
    """Host side of the CAN motor controllers on one bus (see the module docstring).

    ``bus``: the bus to open (a :class:`CanBusConfig`: the client is open after ``open()``, and owns
    the bus it opens), or a python-can bus already open (the client is open at once; ``owns_bus``:
    ``close()`` shuts it down); ``axes``: one AxisConfig per node; ``clock``: time source (s) of
    receive stamps, ages, stream periods and timeouts (default WallClock); ``background``: stream
    thread and Notifier (True) or lock step (False); ``close_timeout_s``: how long ``close()`` waits
    for the axes to confirm IDLE; ``log_interval_s``: least time (s) between two log records of the
    same kind of bad frame. Thread-safe.
    """

    def __init__(
        self,
        bus: can.BusABC | CanBusConfig,
        axes: Sequence[AxisConfig],
        *,
        clock: Clock | None = None,
        background: bool = True,
        owns_bus: bool = True,
        close_timeout_s: float = 1.0,
        log_interval_s: float = 1.0,
        description: str = "",
    ) -> None:
        nodes = [a.node_id for a in axes]
        if not nodes or len(set(nodes)) != len(nodes):
            raise ValueError(f"need at least one axis and distinct node ids, got {nodes}")
        if not (math.isfinite(close_timeout_s) and close_timeout_s >= 0):
            raise ValueError(f"close_timeout_s must be finite and >= 0, got {close_timeout_s!r}")
        self._bus_config = bus if isinstance(bus, CanBusConfig) else None
        self._bus: can.BusABC | None = None if isinstance(bus, CanBusConfig) else bus
        if description:
            self.description = description
        elif isinstance(bus, CanBusConfig):
            self.description = bus.describe()
        else:
            self.description = str(getattr(bus, "channel_info", "CAN bus"))
        self._clock: Clock = clock if clock is not None else WallClock()
        self._background = background
        self._owns_bus = owns_bus or self._bus_config is not None
        self._close_timeout_s = close_timeout_s
        self._axis_configs = tuple(axes)
        self._axes: dict[int, _Axis] = {a.node_id: _Axis(a) for a in axes}
        self._tick_s = min(a.stream_period_s for a in axes)
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._open_lock = threading.Lock()
        self._rx_seq = 0
        self._sent: Counter[str] = Counter()
        self._received: Counter[str] = Counter()
        self._rejections: Counter[str] = Counter()
        self._unexpected: Counter[str] = Counter()
        self._bus_errors = 0
        self._last_rejection = ""
        self._ratelog = _RateLimitedLog(log_interval_s)
        self._stream_enabled = True
        self._closed = True
        self._listener = _FrameListener(self)
        self._notifier: can.Notifier | None = None
        self._stream_stop = threading.Event()
        self._stream_thread: threading.Thread | None = None
        if self._bus is not None:
            self._start(self._bus)

    # ------------------------------------------------------------------------- the contract
    def open(self) -> Self:
        """Open the configured bus and start receiving (and streaming, in background mode); a no-op
        when open. BusOpenError (a LinkLostError) when the bus cannot be opened; ClientClosedError
        for a client made on a bus that ``close()`` shut down (make a new one)."""
        with self._open_lock:
            if not self._closed:
                return self
            if self._bus_config is None:
                raise ClientClosedError(f"client on {self.description} is closed; it was made on an open bus, "
                                        "which cannot be opened again: make a new client")
            bus = open_bus(self._bus_config)
            try:
                with self._lock:
                    self._axes = {a.node_id: _Axis(a) for a in self._axis_configs}  # a new link: nothing known
                    self._stream_enabled = True
                self._start(bus)
            except BaseException:
                with contextlib.suppress(can.CanError, OSError):
                    bus.shutdown()
                raise
        return self

    def _start(self, bus: can.BusABC) -> None:
        """Take ``bus`` as the open link; background mode: start the Notifier and the stream thread."""
        self._bus = bus
        self._stream_stop = threading.Event()
        if self._background:
            self._notifier = can.Notifier(bus, [self._listener], timeout=0.05)
            self._stream_thread = threading.Thread(target=self._stream_loop, name="canmotor-stream", daemon=True)
            self._stream_thread.start()
        self._closed = False

    @property
    def is_open(self) -> bool:
        """True between opening (``open()``, or made on an open bus) and ``close()``."""
        return not self._closed

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus (ClientClosedError before the client was first opened)."""
        if self._bus is None:
            raise ClientClosedError(f"client on {self.description} is not open")
        return self._bus

    # ------------------------------------------------------------------------- construction
    @classmethod
    def from_endpoint(
        cls,
        endpoint: CanEndpoint | Mapping[str, Any] | str,
        axis: AxisConfig | Mapping[int, AxisConfig] | None = None,
        *,
        sleep_after_open: float | None = None,
        **kwargs: Any,
    ) -> CanMotorClient:
        """From an endpoint ``{"can": {"interface", "channel", "bitrate"}, "nodes": [...]}`` (dict,
        JSON text or CanEndpoint), open. ``axis``: settings for every node (its node id replaced),
        or one AxisConfig per node id; defaults when None. ``sleep_after_open`` (slcan, s) overrides
        the endpoint's; other keyword arguments go to the constructor."""
        if not isinstance(endpoint, CanEndpoint):
            overrides = {} if sleep_after_open is None else {"sleep_after_open": sleep_after_open}
            endpoint = CanEndpoint.from_dict(endpoint, **overrides)
        elif sleep_after_open is not None:
            endpoint = CanEndpoint(dataclasses.replace(endpoint.bus, sleep_after_open=sleep_after_open), endpoint.nodes)
        return cls(endpoint.bus, axes_for(endpoint.nodes, axis), **kwargs).open()

    # ------------------------------------------------------------------------- accessors
    @property
    def nodes(self) -> tuple[int, ...]:
        """The configured node ids."""
        return tuple(self._axes)

    @property
    def clock(self) -> Clock:
        return self._clock

    @property
    def background(self) -> bool:
        return self._background

    @property
    def closed(self) -> bool:
        """True while not open (before ``open()`` and after ``close()``): ``not is_open``."""
        return self._closed

    @property
    def stream_enabled(self) -> bool:
        return self._stream_enabled

    def config(self, node: int) -> AxisConfig:
        return self._axis(node).config

    def axis(self, node: int) -> MotorAxis:
        """A handle on one axis."""
        self._axis(node)
        return MotorAxis(self, node)

    def heartbeat(self, node: int) -> Heartbeat | None:
        """The latest heartbeat of ``node`` (None before the first)."""
        with self._lock:
            return self._axis(node).heartbeat

    def estimates(self, node: int) -> EncoderEstimate | None:
        """The latest encoder estimates of ``node`` (None before the first)."""
        with self._lock:
            return self._axis(node).encoder

    def latest(self, node: int, name: str) -> tuple[DecodedFrame, float] | None:
        """The latest ``name`` frame received from ``node`` and its receive time (s), or None."""
        with self._lock:
            return self._axis(node).latest.get(name)

    def counters(self) -> CanMotorCounters:
        with self._lock:
            return CanMotorCounters(
                sent=MappingProxyType(dict(self._sent)),
                received=MappingProxyType(dict(self._received)),
                rejected=sum(self._rejections.values()),
                rejections=MappingProxyType(dict(self._rejections)),
                unexpected=sum(self._unexpected.values()),
                unexpected_reasons=MappingProxyType(dict(self._unexpected)),
                bus_errors=self._bus_errors,
                last_rejection=self._last_rejection,
            )

    # ------------------------------------------------------------------------- setpoints
    def set_velocity(self, node: int, rev_s: float, torque_ff: float = 0.0) -> bool:
        """Store the velocity setpoint (rev/s) and torque feed-forward (Nm) of ``node``; the stream
        sends it. ValueError (and nothing changes) for an unknown node, a non-finite value or one
        beyond the axis's ``vel_limit`` / ``torque_ff_limit``. Returns whether the axis is being
        streamed (False: stored only; bring-up starts again from 0)."""
        axis = self._axis(node, error=ValueError)
        cfg = axis.config
        velocity = _finite("velocity", rev_s)
        torque = _finite("torque_ff", torque_ff)
        if abs(velocity) > cfg.vel_limit:
            raise ValueError(f"node {node}: velocity {velocity:g} rev/s is beyond the limit ±{cfg.vel_limit:g} rev/s")
        if abs(torque) > cfg.torque_ff_limit:
            raise ValueError(f"node {node}: torque_ff {torque:g} Nm is beyond the limit ±{cfg.torque_ff_limit:g} Nm")
        with self._lock:
            axis.setpoint, axis.torque_ff = velocity, torque
            return axis.streaming

    def send_velocities(self, now: float | None = None, hold_off_s: float = 0.0) -> int:
        """Send Set_Input_Vel to every streamed axis now (s, the clock's by default) and restart
        their periods from ``now``; returns the frames sent. BusSendError after trying all when a
        send failed. Works in both modes; nothing is sent while the stream is stopped.
        ``hold_off_s`` (s, ≥ 0) delays the stream's next own frame by that much beyond one period:
        a control loop that sends every period itself keeps the stream as a fallback that steps in
        only when the loop is late by more than ``hold_off_s``."""
        now = self._clock.now() if now is None else now
        if not hold_off_s >= 0.0:
            raise ValueError(f"hold_off_s must be >= 0, got {hold_off_s!r}")
        return self._send_feeds(now, only_due=False, raise_errors=True, hold_off_s=hold_off_s)

    def service(self, now: float | None = None) -> int:
        """Lock step: receive every waiting frame, send the setpoints that are due at ``now`` (s),
        log axes lost or found again. Returns the Set_Input_Vel frames sent. In background mode it
        only does the latter two (the threads do the rest)."""
        if not self._background:
            self.poll()
        now = self._clock.now() if now is None else now
        sent = self._send_feeds(now, only_due=True, raise_errors=False)
        self._watch(now)
        return sent

    def poll(self) -> int:
        """Lock step: decode every frame waiting on the bus; returns how many. Background mode has
        its Notifier for that (CanMotorError)."""
        if self._background:
            raise CanMotorError("poll() is for background=False; the Notifier receives in background mode")
        count = 0
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._on_receive_error(exc)
                return count
            if msg is None:
                return count
            self._on_frame(msg)
            count += 1

    def stop_stream(self) -> None:
        """Pause the Set_Input_Vel stream (the controllers' watchdogs then disarm the axes)."""
        with self._lock:
            self._stream_enabled = False

    def start_stream(self) -> None:
        """Resume the Set_Input_Vel stream."""
        with self._lock:
            self._stream_enabled = True

    # ------------------------------------------------------------------------- bring-up
    def bring_up(self, nodes: int | Iterable[int] | None = None) -> dict[int, BringUpReport]:
        """Bring ``nodes`` (default all) to CLOSED_LOOP_CONTROL, one after the other (see the module
        docstring); resumes the stream. NodeNotFoundError / BringUpError / BusSendError on failure
        (the axes brought up before stay up)."""
        self._check_open()
        self.start_stream()
        return {node: self._bring_up_axis(node) for node in self._node_list(nodes)}

    def _bring_up_axis(self, node: int) -> BringUpReport:
        try:
            return self._bring_up_steps(node)
        except BaseException:
            self._release([node])  # never left streaming or armed by a failed bring-up
            with contextlib.suppress(CanMotorError):
                self._command(node, "Set_Axis_State", Axis_Requested_State=int(AxisState.IDLE))
            raise

    def _bring_up_steps(self, node: int) -> BringUpReport:
        axis = self._axis(node)
        cfg = axis.config
        started = self._clock.now()
        with self._lock:
            axis.streaming = False
            axis.phase = _PHASE_OFF
            axis.setpoint = axis.torque_ff = 0.0
        self._send(protocol.rtr_request(node, "Heartbeat"), "Heartbeat (RTR)")
        if not self._wait_for(lambda: self._fresh_heartbeat(axis), cfg.heartbeat_wait_s):
            raise NodeNotFoundError(
                f"node {node} not on the bus: no heartbeat within {cfg.heartbeat_wait_s:g} s on {self.description}"
            )
        hb = axis.heartbeat
        assert hb is not None
        cleared, disarm_reason = hb.axis_error, None
        if hb.axis_error:
            with contextlib.suppress(RequestTimeoutError):
                disarm_reason = self.get_error(node).disarm_reason
            _log.warning(
                "node %d: errors set before bring-up, clearing: %s (disarm reason: %s)",
                node,
                describe_axis_error(hb.axis_error),
                "unknown" if disarm_reason is None else describe_axis_error(disarm_reason),
            )
            self._clear_errors(axis)
        self._command(node, "Set_Limits", Velocity_Limit=cfg.vel_limit, Current_Limit=cfg.current_limit)
        self._command(
            node, "Set_Controller_Mode", Control_Mode=int(ControlMode.VELOCITY_CONTROL), Input_Mode=int(cfg.input_mode)
        )
        for attempt in range(1, cfg.closed_loop_attempts + 1):
            now = self._clock.now()
            with self._lock:
                axis.setpoint = axis.torque_ff = 0.0
                axis.streaming = True
                axis.next_feed = None
                axis.phase = _PHASE_ARMING
                axis.dropout = ""
            self._send_feeds(now, only_due=False, raise_errors=True, nodes=(node,))
            with self._lock:
                axis.arming_seq = self._rx_seq
            self._command(node, "Set_Axis_State", Axis_Requested_State=int(AxisState.CLOSED_LOOP_CONTROL))
            self._send(protocol.rtr_request(node, "Heartbeat"), "Heartbeat (RTR)")

            def settled() -> bool:
                beat = axis.heartbeat
                refused = beat is not None and axis.seq.get("Heartbeat", 0) > axis.arming_seq and beat.axis_error
                return axis.phase == _PHASE_ARMED or bool(refused)

            self._wait_for(settled, cfg.state_timeout_s)
            with self._lock:
                armed = axis.phase == _PHASE_ARMED
                enc = axis.encoder
            if armed and (enc is None or self._clock.now() - enc.received_at > cfg.heartbeat_timeout_s):
                try:
                    self.request(node, "Get_Encoder_Estimates")
                except RequestTimeoutError as exc:
                    raise BringUpError(f"node {node}: in CLOSED_LOOP_CONTROL but no encoder estimates: {exc}") from exc
            with self._lock:
                if axis.phase == _PHASE_ARMED:
                    report = BringUpReport(node, cleared, disarm_reason, attempt, self._clock.now() - started)
                    _log.info(
                        "node %d: CLOSED_LOOP_CONTROL after %d request(s), %.3f s", node, attempt, report.duration_s
                    )
                    return report
                last = axis.heartbeat
            _log.warning(
                "node %d: CLOSED_LOOP_CONTROL not confirmed (attempt %d/%d): %s",
                node,
                attempt,
                cfg.closed_loop_attempts,
                last.describe() if last else "no heartbeat",
            )
            if last is not None and last.axis_error and attempt < cfg.closed_loop_attempts:
                with contextlib.suppress(BringUpError):
                    self._clear_errors(axis)
        with self._lock:
            last = axis.heartbeat
        raise BringUpError(
            f"node {node}: CLOSED_LOOP_CONTROL not confirmed after {cfg.closed_loop_attempts} request(s) of "
            f"{cfg.state_timeout_s:g} s; last heartbeat: {last.describe() if last else 'none'}"
        )

    def _fresh_heartbeat(self, axis: _Axis) -> bool:
        beat = axis.heartbeat
        return beat is not None and self._clock.now() - beat.received_at <= axis.config.heartbeat_timeout_s

    def _clear_errors(self, axis: _Axis) -> None:
        node = axis.config.node_id
        seq = self._command(node, "Clear_Errors")
        self._send(protocol.rtr_request(node, "Heartbeat"), "Heartbeat (RTR)")

        def cleared() -> bool:
            return axis.seq.get("Heartbeat", 0) > seq and axis.heartbeat is not None and not axis.heartbeat.axis_error

        if not self._wait_for(cleared, axis.config.state_timeout_s):
            beat = axis.heartbeat
            raise BringUpError(
                f"node {node}: errors still set {axis.config.state_timeout_s:g} s after Clear_Errors: "
                f"{beat.errors if beat else 'no heartbeat'}"
            )

    # ------------------------------------------------------------------------- requests, states
    def request(self, node: int, name: str, timeout_s: float | None = None) -> DecodedFrame:
        """Ask ``node`` for message ``name`` (any Get_* or Heartbeat) with an RTR frame and wait
        (``timeout_s``, default the axis's ``request_timeout_s``) for a later one; ProtocolError
        for a message the controller does not send, RequestTimeoutError without an answer."""
        axis = self._axis(node)
        self._check_open()
        msg = protocol.rtr_request(node, name)
        timeout = axis.config.request_timeout_s if timeout_s is None else timeout_s
        with self._lock:
            seq = self._rx_seq
        self._send(msg, f"{name} (RTR)")
        if not self._wait_for(lambda: axis.seq.get(name, 0) > seq, timeout):
            raise RequestTimeoutError(f"node {node}: no {name} answer within {timeout:g} s")
        with self._lock:
            return axis.latest[name][0]

    def get_error(self, node: int, timeout_s: float | None = None) -> ErrorStatus:
        """Get_Error of ``node`` (active errors and disarm reason), asked for now."""
        self.request(node, "Get_Error", timeout_s)
        with self._lock:
            status = self._axis(node).error
        assert status is not None
        return status

    def estop(self, node: int | None = None, confirm_timeout_s: float = 0.0) -> bool:
        """Send Estop to ``node`` (every axis when None) at once and stop streaming it. With
        ``confirm_timeout_s`` > 0 waits that long (s) for a later heartbeat of each to show it out
        of closed loop; returns True when confirmed (False when not, or not waited for). Every
        axis is tried; BusSendError afterwards when a send failed."""
        nodes = self._node_list(node)
        seqs = self._release(nodes)
        failures = []
        for n in nodes:
            try:
                self._command(n, "Estop")
            except CanMotorError as exc:  # try every axis before reporting
                failures.append(str(exc))
        if failures:
            raise BusSendError("estop: " + "; ".join(failures))
        _log.warning("estop sent to node(s) %s", ", ".join(map(str, nodes)))
        if confirm_timeout_s <= 0:
            return False
        for n in nodes:
            self._send_quietly(protocol.rtr_request(n, "Heartbeat"), "Heartbeat (RTR)")
        return self._wait_for(
            lambda: all(self._left_closed_loop(self._axes[n], seqs[n]) for n in nodes), confirm_timeout_s
        )

    def idle(self, node: int | None = None, timeout_s: float | None = None) -> None:
        """Stop streaming ``node`` (every axis when None), request IDLE and wait (``timeout_s``,
        default each axis's ``state_timeout_s``; sent twice at most) for a later heartbeat to show
        IDLE. StateNotConfirmedError naming the state and errors when one does not."""
        self._check_open()
        nodes = self._node_list(node)
        timeout = max(self._axes[n].config.state_timeout_s for n in nodes) if timeout_s is None else timeout_s
        pending = list(nodes)
        for _attempt in range(2):
            seqs = self._release(pending)
            for n in pending:
                self._command(n, "Set_Axis_State", Axis_Requested_State=int(AxisState.IDLE))
                self._send_quietly(protocol.rtr_request(n, "Heartbeat"), "Heartbeat (RTR)")
            self._wait_for(lambda: all(self._is_idle(self._axes[n], seqs[n]) for n in pending), timeout)  # noqa: B023
            with self._lock:
                pending = [n for n in pending if not self._is_idle(self._axes[n], seqs[n])]
            if not pending:
                return
        with self._lock:
            seen = "; ".join(
                f"node {n}: {b.describe() if (b := self._axes[n].heartbeat) else 'no heartbeat'}" for n in pending
            )
        raise StateNotConfirmedError(f"IDLE not confirmed within {timeout:g} s (sent twice): {seen}")

    def _release(self, nodes: Sequence[int]) -> dict[int, int]:
        """Stop streaming ``nodes`` and mark them off; returns the receive sequence number now."""
        with self._lock:
            for n in nodes:
                axis = self._axes[n]
                axis.streaming = False
                axis.phase = _PHASE_OFF
                axis.setpoint = axis.torque_ff = 0.0
            return dict.fromkeys(nodes, self._rx_seq)

    @staticmethod
    def _is_idle(axis: _Axis, seq: int) -> bool:
        beat = axis.heartbeat
        return beat is not None and axis.seq.get("Heartbeat", 0) > seq and beat.axis_state == AxisState.IDLE

    @staticmethod
    def _left_closed_loop(axis: _Axis, seq: int) -> bool:
        beat = axis.heartbeat
        return beat is not None and axis.seq.get("Heartbeat", 0) > seq and not beat.in_closed_loop

    def close(self) -> None:
        """Bring every axis to IDLE (best effort, at most ``close_timeout_s``), then stop the stream,
        the Notifier and (when owned) the bus. Idempotent; never raises for a bus already gone."""
        with self._open_lock:
            if self._closed:
                return
            try:
                with self._lock:
                    targets = [
                        n
                        for n, a in self._axes.items()
                        if a.phase != _PHASE_OFF or (a.heartbeat is not None and not self._lost(a))
                    ]
                if targets and self._close_timeout_s > 0:
                    try:
                        self.idle(targets, timeout_s=self._close_timeout_s / 2)
                    except CanMotorError as exc:
                        _log.warning("close: %s", exc)
                else:
                    self._release(list(self._axes))
            finally:
                self._closed = True
                self._stream_stop.set()
                if self._stream_thread is not None:
                    self._stream_thread.join(2.0)
                    self._stream_thread = None
                if self._notifier is not None:
                    self._notifier.stop(timeout=2.0)
                    self._notifier = None
                if self._owns_bus and self._bus is not None:
                    try:
                        self._bus.shutdown()
                    except (can.CanError, OSError) as exc:
                        _log.warning("close: bus shutdown failed: %s", exc)

    # ------------------------------------------------------------------------- health
    def status(self, node: int, now: float | None = None) -> AxisStatus:
        """What is known of ``node`` at ``now`` (s, the clock's by default)."""
        now = self._clock.now() if now is None else now
        with self._lock:
            return self._status(self._axis(node), now)

    def health(self, nodes: int | Iterable[int] | None = None, now: float | None = None) -> LinkHealth:
        """Status of ``nodes`` (default all) and whether it is safe to keep streaming to them."""
        now = self._clock.now() if now is None else now
        with self._lock:
            axes = {n: self._status(self._axes[n], now) for n in self._node_list(nodes)}
        problems = tuple(f"node {n}: {p}" for n, s in axes.items() for p in s.problems)
        return LinkHealth(safe=not problems, problems=problems, axes=MappingProxyType(axes))

    def is_safe_to_stream(self, nodes: int | Iterable[int] | None = None, now: float | None = None) -> bool:
        """True when every axis of ``nodes`` (default all) is armed, heard from recently, without
        errors and fed (see :meth:`health` for the reasons when it is not)."""
        return self.health(nodes, now).safe

    def _lost(self, axis: _Axis, now: float | None = None) -> bool:
        beat = axis.heartbeat
        now = self._clock.now() if now is None else now
        return beat is None or now - beat.received_at > axis.config.heartbeat_timeout_s

    def _status(self, axis: _Axis, now: float) -> AxisStatus:
        cfg = axis.config
        beat, enc = axis.heartbeat, axis.encoder
        hb_age = now - beat.received_at if beat else math.inf
        enc_age = now - enc.received_at if enc else math.inf
        feed_age = now - axis.last_feed if axis.last_feed is not None else math.inf
        lost = hb_age > cfg.heartbeat_timeout_s
        problems: list[str] = []
        if beat is None:
            problems.append("no heartbeat received")
        elif lost:
            problems.append(f"lost: last heartbeat {hb_age:.3f} s ago (limit {cfg.heartbeat_timeout_s:g} s)")
        if axis.phase == _PHASE_DROPPED:
            problems.append(axis.dropout)
        elif axis.phase != _PHASE_ARMED:
            problems.append(f"not in closed loop ({axis.phase})")
        elif beat is not None and beat.axis_error:
            problems.append(f"errors: {beat.errors}")
        if axis.phase == _PHASE_ARMED:
            if feed_age > cfg.watchdog_timeout_s:
                problems.append(
                    f"stream stalled: last Set_Input_Vel {feed_age:.3f} s ago (watchdog {cfg.watchdog_timeout_s:g} s)"
                )
            if enc_age > cfg.heartbeat_timeout_s:
                problems.append(f"encoder estimates {enc_age:.3f} s old")
        return AxisStatus(
            node_id=cfg.node_id,
            now=now,
            phase=axis.phase,
            heartbeat=beat,
            heartbeat_age_s=hb_age,
            lost=lost,
            encoder=enc,
            encoder_age_s=enc_age,
            error=axis.error,
            streaming=axis.streaming and self._stream_enabled,
            setpoint=axis.setpoint,
            torque_ff=axis.torque_ff,
            feed_age_s=feed_age,
            dropout=axis.dropout,
            problems=tuple(problems),
        )

    def _watch(self, now: float) -> None:
        """Log an axis heard from before that is lost, and found again (once per change)."""
        with self._lock:
            for node, axis in self._axes.items():
                if axis.heartbeat is None:
                    continue
                lost = self._lost(axis, now)
                if lost and not axis.lost_reported:
                    axis.lost_reported = True
                    _log.warning("node %d: lost: no heartbeat for %.3f s", node, now - axis.heartbeat.received_at)
                elif not lost and axis.lost_reported:
                    axis.lost_reported = False
                    _log.info("node %d: heartbeat back", node)

    # ------------------------------------------------------------------------- receiving
    def _on_frame(self, msg: can.Message) -> None:
        """Decode one received frame and update the caches (listener and poll())."""
        now = self._clock.now()
        if msg.is_error_frame:
            with self._lock:
                self._bus_errors += 1
            self._ratelog(logging.WARNING, "error-frame", "CAN error frame received (0x%X)", msg.arbitration_id)
            return
        if msg.is_extended_id or msg.is_fd or not 0 <= msg.arbitration_id <= protocol.STANDARD_ID_MAX:
            self._reject(
                "not CANSimple",
                f"frame 0x{msg.arbitration_id:X} (extended={msg.is_extended_id}, "
                f"fd={msg.is_fd}): CANSimple uses classic 11-bit frames",
            )
            return
        node = msg.arbitration_id >> protocol.CMD_ID_BITS
        axis = self._axes.get(node)
        if axis is None:
            self._unexpected_frame("other node", f"frame 0x{msg.arbitration_id:03X} for node {node}, not configured")
            return
        try:
            frame = protocol.from_message(msg)
        except ProtocolError as exc:
            reason = "unknown command" if "unknown command" in str(exc) else "malformed"
            self._reject(reason, str(exc))
            return
        if frame.is_request:
            self._unexpected_frame("request", f"request for {frame.name} of node {node} from another host")
            return
        if not protocol.is_requestable(frame.name):
            self._unexpected_frame("host command", f"{frame.name} to node {node} from another host")
            return
        values = frame.signals
        if not all(math.isfinite(v) for v in values.values()):
            self._reject("non-finite", f"{frame.name} of node {node} with a non-finite value: {dict(values)}")
            return
        with self._cond:
            self._rx_seq += 1
            seq = self._rx_seq
            self._received[frame.name] += 1
            axis.latest[frame.name] = (frame, now)
            axis.seq[frame.name] = seq
            if frame.name == "Heartbeat":
                self._on_heartbeat(axis, values, now, seq)
            elif frame.name == "Get_Encoder_Estimates":
                axis.encoder = EncoderEstimate(float(values["Pos_Estimate"]), float(values["Vel_Estimate"]), now)
            elif frame.name == "Get_Error":
                axis.error = ErrorStatus(int(values["Active_Errors"]), int(values["Disarm_Reason"]), now)
            self._cond.notify_all()

    def _on_heartbeat(self, axis: _Axis, values: Mapping[str, float | int], now: float, seq: int) -> None:
        beat = Heartbeat(
            axis_error=int(values["Axis_Error"]),
            axis_state=_enum_or_int(AxisState, int(values["Axis_State"])),
            procedure_result=_enum_or_int(ProcedureResult, int(values["Procedure_Result"])),
            trajectory_done=bool(values["Trajectory_Done_Flag"]),
            received_at=now,
        )
        axis.heartbeat = beat
        node = axis.config.node_id
        if axis.phase == _PHASE_ARMING and beat.in_closed_loop and seq > axis.arming_seq:
            axis.phase = _PHASE_ARMED
        elif axis.phase == _PHASE_ARMED and not beat.in_closed_loop:
            axis.phase = _PHASE_DROPPED
            axis.streaming = False
            axis.setpoint = axis.torque_ff = 0.0
            axis.dropout = f"left CLOSED_LOOP_CONTROL: {beat.describe()}"
            _log.warning("node %d: %s", node, axis.dropout)

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self._rejections[reason] += 1
            self._last_rejection = detail
        self._ratelog(logging.WARNING, f"rejected:{reason}", "ignored CAN frame (%s): %s", reason, detail)

    def _unexpected_frame(self, reason: str, detail: str) -> None:
        with self._lock:
            self._unexpected[reason] += 1
        self._ratelog(logging.INFO, f"unexpected:{reason}", "ignored CAN frame (%s): %s", reason, detail)

    def _on_receive_error(self, exc: BaseException) -> None:
        with self._lock:
            self._bus_errors += 1
        self._ratelog(logging.WARNING, "receive-error", "CAN receive failed on %s: %s", self.description, exc)

    # ------------------------------------------------------------------------- sending
    def _send(self, msg: can.Message, name: str) -> None:
        """Send one frame (serialised with every other send); BusSendError when it fails."""
        try:
            with self._send_lock:
                self.bus.send(msg)
        except (can.CanError, OSError, ValueError) as exc:
            with self._lock:
                self._bus_errors += 1
            raise BusSendError(f"cannot send {name} (0x{msg.arbitration_id:03X}) on {self.description}: {exc}") from exc
        with self._lock:
            self._sent[name] += 1

    def _send_batch(self, msgs: list[can.Message], name: str) -> tuple[int, list[BusSendError]]:
        """Send ``msgs`` (all frames ``name``), in one write where the bus can (``send_many``: the
        slcan adapter), else one by one; the frames sent and the errors."""
        send_many = getattr(self.bus, "send_many", None)
        if len(msgs) < 2 or send_many is None:
            failures = [exc for msg in msgs if (exc := self._try_send(msg)) is not None]
            return len(msgs) - len(failures), failures
        try:
            with self._send_lock:
                send_many(msgs)
        except (can.CanError, OSError, ValueError) as exc:
            with self._lock:
                self._bus_errors += 1
            ids = ", ".join(f"0x{m.arbitration_id:03X}" for m in msgs)
            return 0, [BusSendError(f"cannot send {name} ({ids}) on {self.description}: {exc}")]
        with self._lock:
            self._sent[name] += len(msgs)
        return len(msgs), []

    def _send_quietly(self, msg: can.Message, name: str) -> bool:
        try:
            self._send(msg, name)
        except BusSendError as exc:
            self._ratelog(logging.WARNING, "send-error", "%s", exc)
            return False
        return True

    def _command(self, node: int, name: str, **signals: float | int) -> int:
        """Send command ``name`` to ``node``; returns the receive sequence number just before."""
        self._check_open()
        msg = protocol.to_message(node, name, **signals)
        with self._lock:
            seq = self._rx_seq
        self._send(msg, name)
        return seq

    def _send_feeds(self, now: float, *, only_due: bool, raise_errors: bool, nodes: Sequence[int] | None = None,
                    hold_off_s: float = 0.0) -> int:
        """Set_Input_Vel to the streamed axes (all of ``nodes``, or those due at ``now``)."""
        batch: list[can.Message] = []
        with self._lock:
            if not self._stream_enabled or self._closed:
                return 0
            for node in nodes if nodes is not None else self._axes:
                axis = self._axes[node]
                if not axis.streaming:
                    continue
                period = axis.config.stream_period_s
                if only_due and axis.next_feed is not None and now < axis.next_feed - _DUE_EPSILON_S:
                    continue
                due = axis.next_feed if only_due and axis.next_feed is not None else now
                due += period
                axis.next_feed = (due if due > now else now + period) + hold_off_s  # a late stream restarts its grid
                axis.last_feed = now
                batch.append(
                    protocol.to_message(node, "Set_Input_Vel", Input_Vel=axis.setpoint, Input_Torque_FF=axis.torque_ff)
                )
        sent, failures = self._send_batch(batch, "Set_Input_Vel")
        if failures and raise_errors:
            raise BusSendError("; ".join(map(str, failures)))
        for exc in failures:
            self._ratelog(logging.WARNING, "stream-send", "%s", exc)
        return sent

    def _try_send(self, msg: can.Message) -> BusSendError | None:
        try:
            self._send(msg, "Set_Input_Vel")
        except BusSendError as exc:
            return exc
        return None

    def _stream_loop(self) -> None:
        while not self._stream_stop.is_set():
            now = self._clock.now()
            try:
                self._send_feeds(now, only_due=True, raise_errors=False)
                self._watch(now)
            except Exception:  # the stream must outlive any single failure
                _log.exception("stream tick failed")
            with self._lock:
                dues = [
                    a.next_feed
                    for a in self._axes.values()
                    if self._stream_enabled and a.streaming and a.next_feed is not None
                ]
            wait = min(dues) - self._clock.now() if dues else self._tick_s
            self._stream_stop.wait(min(max(wait, 0.0), self._tick_s))

    # ------------------------------------------------------------------------- waiting
    def _wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (clock s) for ``predicate`` (evaluated under the lock). Lock
        step: run ``service`` and sleep on the clock one stream period at a time."""
        deadline = self._clock.now() + timeout_s
        if self._background:
            with self._cond:
                while not predicate():
                    remaining = deadline - self._clock.now()
                    if remaining <= 0:
                        return False
                    self._cond.wait(min(remaining, _WAIT_SLICE_S))
                return True
        while True:
            self.service()
            with self._lock:
                if predicate():
                    return True
            now = self._clock.now()
            if now >= deadline:
                return False
            self._clock.sleep(min(self._tick_s, deadline - now))

    # ------------------------------------------------------------------------- lookups
    def _axis(self, node: int, error: type[Exception] = CanMotorError) -> _Axis:
        axis = self._axes.get(node) if isinstance(node, int) and not isinstance(node, bool) else None
        if axis is None:
            raise error(f"node {node!r} is not configured (nodes: {list(self._axes)})")
        return axis

    def _node_list(self, nodes: int | Iterable[int] | None) -> list[int]:
        if nodes is None:
            return list(self._axes)
        selected = [nodes] if isinstance(nodes, int) else list(nodes)
        for n in selected:
            self._axis(n)
        return selected

    def _check_open(self) -> None:
        if self._closed:
            if self._bus is None:
                raise ClientClosedError(f"client on {self.description} is not open yet: call open()")
            raise ClientClosedError(f"client on {self.description} is closed")


class MotorAxis:
    """One axis of a :class:`CanMotorClient` (``client.axis(node)``): the client's per-node calls
    without the node argument."""

    def __init__(self, client: CanMotorClient, node_id: int) -> None:
        self.client = client
        self.node_id = node_id

    @property
    def config(self) -> AxisConfig:
        return self.client.config(self.node_id)

    def bring_up(self) -> BringUpReport:
        return self.client.bring_up(self.node_id)[self.node_id]

    def set_velocity(self, rev_s: float, torque_ff: float = 0.0) -> bool:
        return self.client.set_velocity(self.node_id, rev_s, torque_ff)

    def status(self, now: float | None = None) -> AxisStatus:
        return self.client.status(self.node_id, now)

    def estimates(self) -> EncoderEstimate | None:
        return self.client.estimates(self.node_id)

    def heartbeat(self) -> Heartbeat | None:
        return self.client.heartbeat(self.node_id)

    def request(self, name: str, timeout_s: float | None = None) -> DecodedFrame:
        return self.client.request(self.node_id, name, timeout_s)

    def get_error(self, timeout_s: float | None = None) -> ErrorStatus:
        return self.client.get_error(self.node_id, timeout_s)

    def idle(self, timeout_s: float | None = None) -> None:
        self.client.idle(self.node_id, timeout_s)

    def estop(self, confirm_timeout_s: float = 0.0) -> bool:
        return self.client.estop(self.node_id, confirm_timeout_s)


__all__ = [
    "AxisLostError",
    "AxisStatus",
    "BringUpError",
    "BringUpReport",
    "BusLostError",
    "BusOpenError",
    "BusSendError",
    "CanMotorClient",
    "CanMotorCounters",
    "ClientClosedError",
    "EncoderEstimate",
    "ErrorStatus",
    "Heartbeat",
    "LinkHealth",
    "MotorAxis",
    "NodeNotFoundError",
    "RequestTimeoutError",
    "StateNotConfirmedError",
    "open_bus",
]
