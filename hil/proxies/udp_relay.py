"""A UDP relay on loopback that injects datagram faults between two processes, scripted in time.

Topology: the *source* (e.g. the simulator) sends to the relay's ``listen`` port; the relay
forwards every datagram to ``target`` (e.g. the daemon's port) from a second socket of its own,
and sends what comes back on that socket to the source's last address (as a UDP server
answers). Directions: ``forward`` (source → target) and ``back`` (target → source).

Fault windows (kinds of :data:`UDP_FAULTS`, times in s from the scenario start, see
:meth:`UdpRelay.start_scenario`); every window has the parameters ``forward`` and ``back``
(1 = applies to that direction, default 1 for both):

- ``loss``: each datagram is dropped with probability ``rate`` (default 0.1).
- ``delay``: each datagram is held ``delay_ms`` (default 50) ± uniform ``jitter_ms`` (default 0,
  never below 0); ``keep_order`` (default 1) keeps the order of a direction (a datagram never
  leaves before an earlier one), 0 lets the jitter reorder them.
- ``duplicate``: with probability ``rate`` (default 0.1) a datagram is sent ``copies`` (default 1)
  extra times, right after the original.
- ``reorder``: with probability ``rate`` (default 0.1), when no datagram of that direction is held,
  a datagram is held and released right after the next ``after`` (default 1) datagrams of its
  direction have been sent, or after ``max_hold_ms`` (default 500) if the stream stops first.
- ``partition``: nothing passes (either way unless the direction flags say otherwise), also no
  datagram that was delayed or held into the window.

Order of the stages: partition, loss and duplicate are decided when a datagram arrives, delay
schedules it, reorder holds it when it is due, and partition is checked again when it leaves.
Random choices come from one generator per (direction, kind) seeded by the plan's seed, so a
given stream meets the same faults on every run. Datagrams of any size (0..65507 bytes) pass
unchanged; the relay never parses them. One thread runs a ``select()`` loop over both sockets
and a wake-up socket; ``stop()`` ends it and closes the sockets.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import random
import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from faults.clock import PlanClock
from faults.plans import FaultPlan, FaultWindow

UDP_FAULTS = frozenset({"loss", "delay", "duplicate", "reorder", "partition"})
DIRECTIONS = ("forward", "back")
MAX_DATAGRAM = 65507
_RECV_SIZE = 65535
_SOCKET_BUFFER = 4 * 1024 * 1024
_IDLE_WAIT_S = 0.05


@dataclass
class WindowRecord:
    """What the relay did during one fault window: plan times (s from the scenario start), the
    actual start and end (``time.time()`` s; None until reached) and counts per direction."""

    kind: str
    start_s: float
    end_s: float
    started_wall: float | None = None
    ended_wall: float | None = None
    counts: Counter[str] = field(default_factory=Counter)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "start_s": self.start_s,
                "end_s": None if math.isinf(self.end_s) else self.end_s,
                "started_wall": self.started_wall, "ended_wall": self.ended_wall, **dict(sorted(self.counts.items()))}


@dataclass(order=True)
class _Pending:
    due: float
    order: int
    direction: str = field(compare=False)
    data: bytes = field(compare=False)
    copy: bool = field(compare=False, default=False)


@dataclass
class _Held:
    item: _Pending
    left: int
    release_by: float


class UdpRelay:
    """A fault-injecting UDP relay on 127.0.0.1 (see the module docstring).

    ``plan``: the fault windows (kinds other than :data:`UDP_FAULTS` are ignored); ``target``:
    the port the relay forwards to; ``listen_port``: where the source sends (0 = a free port,
    see :attr:`listen_address`); ``scenario_started``: start the plan's clock at :meth:`start`
    (else at :meth:`start_scenario`; no fault acts before). ``clock``: monotonic seconds.
    """

    def __init__(self, plan: FaultPlan, target_port: int, listen_port: int = 0, *,
                 scenario_started: bool = False, clock: Callable[[], float] = time.monotonic) -> None:
        if not 0 < int(target_port) < 65536:
            raise ValueError(f"target_port must be in 1..65535, got {target_port!r}")
        if not 0 <= int(listen_port) < 65536:
            raise ValueError(f"listen_port must be in 0..65535, got {listen_port!r}")
        self.plan = plan.only(UDP_FAULTS)
        for window in self.plan.windows:
            _check_window(window)
        self.target = ("127.0.0.1", int(target_port))
        self._clock = clock
        self._scenario_on_start = scenario_started
        self._plan_clock = PlanClock()  # the plan's t = 0 on ``clock``
        self._t0_wall: float | None = None
        self._source: tuple[str, int] | None = None
        self.stats: dict[str, Counter[str]] = {d: Counter() for d in DIRECTIONS}
        self.records = [WindowRecord(w.kind, w.start_s, w.end_s) for w in self.plan.windows]
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._rngs = {(d, k): random.Random(f"{plan.seed}/{d}/{k}") for d in DIRECTIONS for k in UDP_FAULTS}
        self._queue: list[_Pending] = []
        self._held: dict[str, _Held | None] = {d: None for d in DIRECTIONS}
        self._last_due = {d: -math.inf for d in DIRECTIONS}
        self._order = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._source_sock = _udp_socket(("127.0.0.1", int(listen_port)))
        self._target_sock = _udp_socket(("127.0.0.1", 0))
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def listen_address(self) -> tuple[str, int]:
        """Where the source sends (host, port)."""
        host, port = self._source_sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def listen_port(self) -> int:
        return self.listen_address[1]

    def start(self) -> UdpRelay:
        if self._thread is not None:
            return self
        if self._scenario_on_start:
            self.start_scenario()
        self._thread = threading.Thread(target=self._loop, name="udp-relay", daemon=True)
        self._thread.start()
        return self

    def start_scenario(self, at: float | None = None) -> None:
        """Start the plan's clock: t = 0 now (or at monotonic time ``at``)."""
        with self._lock:
            now = self._clock()
            t0 = now if at is None else float(at)
            self._plan_clock.start_at(t0)
            self._t0_wall = time.time() - (now - t0)
        self._wake()

    @property
    def scenario_start_wall(self) -> float | None:
        """``time.time()`` of the scenario start, None before :meth:`start_scenario`."""
        return self._t0_wall

    def stop(self) -> None:
        """Stop the thread, drop what is still queued or held (counted), close the sockets."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        with self._lock:
            for item in self._queue:
                self.stats[item.direction]["discarded_at_stop"] += 1
            self._queue.clear()
            for direction, held in self._held.items():
                if held is not None:
                    self.stats[direction]["discarded_at_stop"] += 1
                self._held[direction] = None
            self._close_records(time.time())
        for sock in (self._source_sock, self._target_sock, self._wake_r, self._wake_w):
            sock.close()

    def __enter__(self) -> UdpRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def plan_time(self, now: float | None = None) -> float | None:
        """Seconds since the scenario start (None before it)."""
        return self._plan_clock.plan_time(self._clock() if now is None else now)

    def window_records(self) -> list[dict[str, Any]]:
        """Each fault window with its actual wall-clock start/end and what it did (counts)."""
        with self._lock:
            return [r.to_dict() for r in self.records]

    def counters(self) -> dict[str, dict[str, int]]:
        """A copy of :attr:`stats` (per direction: received, sent, lost, partitioned, ...)."""
        with self._lock:
            return {d: dict(c) for d, c in self.stats.items()}

    # -- the loop ----------------------------------------------------------------------------
    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def _loop(self) -> None:
        sockets = [self._source_sock, self._target_sock, self._wake_r]
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select(sockets, [], [], self._wait_s())
            except (OSError, ValueError):  # closed under us by stop()
                break
            now = self._clock()
            for sock in readable:
                if sock is self._wake_r:
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                    continue
                direction = "forward" if sock is self._source_sock else "back"
                self._drain(sock, direction, now)
            self._release_due(self._clock())

    def _wait_s(self) -> float:
        with self._lock:
            now = self._clock()
            waits = [_IDLE_WAIT_S]
            if self._queue:
                waits.append(self._queue[0].due - now)
            waits += [h.release_by - now for h in self._held.values() if h is not None]
            t = self.plan_time(now)
            if t is not None:
                waits += [w.start_s - t for w in self.plan.windows if w.start_s > t]
                waits += [w.end_s - t for w in self.plan.windows if w.start_s <= t < w.end_s]
        return max(0.0, min(waits))

    def _drain(self, sock: socket.socket, direction: str, now: float) -> None:
        for _ in range(1000):  # bounded: the loop must also release what is due
            try:
                data, address = sock.recvfrom(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED reported from an earlier send
                with self._lock:
                    self.stats[direction]["receive_errors"] += 1
                    self.errors.append(f"receive ({direction}): {exc!r}")
                return
            with self._lock:
                if direction == "forward":
                    self._source = (address[0], int(address[1]))
                self._ingress(direction, bytes(data), now)

    # -- the fault stages (called with the lock held) -------------------------------------------
    def _active(self, direction: str, now: float) -> list[tuple[int, FaultWindow]]:
        t = self.plan_time(now)
        if t is None:
            return []
        out = []
        for index, window in enumerate(self.plan.windows):
            record = self.records[index]
            if window.active(t):
                if record.started_wall is None and self._t0_wall is not None:
                    record.started_wall = self._t0_wall + window.start_s
                if window.param(direction, 1.0):
                    out.append((index, window))
            elif t >= window.end_s and record.started_wall is not None and record.ended_wall is None:
                record.ended_wall = None if self._t0_wall is None else self._t0_wall + window.end_s
        return out

    def _ingress(self, direction: str, data: bytes, now: float) -> None:
        stats = self.stats[direction]
        stats["received"] += 1
        stats["bytes_received"] += len(data)
        active = self._active(direction, now)
        for index, _ in active:
            self.records[index].counts[f"{direction}_seen"] += 1
        by_kind = {w.kind: (i, w) for i, w in active}
        if "partition" in by_kind:
            index, _ = by_kind["partition"]
            stats["partitioned"] += 1
            self.records[index].counts[f"{direction}_blocked"] += 1
            return
        if "loss" in by_kind:
            index, window = by_kind["loss"]
            if self._rngs[(direction, "loss")].random() < window.param("rate", 0.1):
                stats["lost"] += 1
                self.records[index].counts[f"{direction}_lost"] += 1
                return
        copies = 1
        if "duplicate" in by_kind:
            index, window = by_kind["duplicate"]
            if self._rngs[(direction, "duplicate")].random() < window.param("rate", 0.1):
                extra = max(0, int(window.param("copies", 1)))
                copies += extra
                stats["duplicated"] += extra
                self.records[index].counts[f"{direction}_duplicated"] += extra
        due = now
        if "delay" in by_kind:
            index, window = by_kind["delay"]
            jitter = window.param("jitter_ms", 0.0)
            delay_ms = window.param("delay_ms", 50.0)
            if jitter > 0:
                delay_ms += self._rngs[(direction, "delay")].uniform(-jitter, jitter)
            due = now + max(0.0, delay_ms) / 1e3
            if window.param("keep_order", 1.0):
                due = max(due, self._last_due[direction])
            stats["delayed"] += 1
            self.records[index].counts[f"{direction}_delayed"] += 1
        self._last_due[direction] = max(self._last_due[direction], due)
        for copy in range(copies):
            heapq.heappush(self._queue, _Pending(due, next(self._order), direction, data, copy > 0))

    def _release_due(self, now: float) -> None:
        with self._lock:
            for direction, held in self._held.items():
                if held is not None and now >= held.release_by:
                    self._held[direction] = None
                    self.stats[direction]["hold_timeouts"] += 1
                    self._egress(held.item, now)
            while self._queue and self._queue[0].due <= now:
                item = heapq.heappop(self._queue)
                if self._held[item.direction] is None and not item.copy and self._hold(item, now):
                    continue
                sent = self._egress(item, now)
                held = self._held[item.direction]
                if sent and held is not None:
                    held.left -= 1
                    if held.left <= 0:
                        self._held[item.direction] = None
                        self._egress(held.item, now)
            t = self.plan_time(now)
            if t is not None:
                self._active("forward", now)  # records the windows that began or ended while idle

    def _hold(self, item: _Pending, now: float) -> bool:
        """Hold ``item`` when a reorder window of its direction draws it; True when held."""
        direction = item.direction
        for index, window in self._active(direction, now):
            if window.kind != "reorder":
                continue
            if self._rngs[(direction, "reorder")].random() >= window.param("rate", 0.1):
                return False
            after = max(1, int(window.param("after", 1)))
            self._held[direction] = _Held(item, after, now + window.param("max_hold_ms", 500.0) / 1e3)
            self.stats[direction]["reordered"] += 1
            self.records[index].counts[f"{direction}_reordered"] += 1
            return True
        return False

    def _egress(self, item: _Pending, now: float) -> bool:
        """Send one datagram unless a partition blocks it; True when it went out."""
        direction = item.direction
        stats = self.stats[direction]
        blocking = [i for i, w in self._active(direction, now) if w.kind == "partition"]
        if blocking:
            stats["partitioned"] += 1
            self.records[blocking[0]].counts[f"{direction}_blocked"] += 1
            return False
        if direction == "forward":
            sock, address = self._target_sock, self.target
        else:
            sock, address = self._source_sock, self._source
        if address is None:
            stats["no_destination"] += 1
            return False
        try:
            sock.sendto(item.data, address)
        except OSError as exc:  # e.g. nobody listening yet, or a full buffer
            stats["send_errors"] += 1
            if len(self.errors) < 100:
                self.errors.append(f"send ({direction}): {exc!r}")
            return False
        stats["sent"] += 1
        stats["bytes_sent"] += len(item.data)
        return True

    def _close_records(self, wall: float) -> None:
        for record in self.records:
            if record.started_wall is not None and record.ended_wall is None:
                record.ended_wall = wall


def _udp_socket(address: tuple[str, int]) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, _SOCKET_BUFFER)
    sock.bind(address)
    sock.setblocking(False)
    return sock


_KNOWN_PARAMS = {
    "loss": {"rate"},
    "delay": {"delay_ms", "jitter_ms", "keep_order"},
    "duplicate": {"rate", "copies"},
    "reorder": {"rate", "after", "max_hold_ms"},
    "partition": set(),
}


def _check_window(window: FaultWindow) -> None:
    known = _KNOWN_PARAMS[window.kind] | {"forward", "back"}
    unknown = set(window.params) - known
    if unknown:
        raise ValueError(f"UDP fault {window.kind}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(sorted(known))}")
    for key in ("rate",):
        if key in window.params and not 0.0 <= window.param(key, 0.0) <= 1.0:
            raise ValueError(f"UDP fault {window.kind}: {key} must be in 0..1, got {window.params[key]}")
    for key in ("delay_ms", "jitter_ms", "max_hold_ms", "copies", "after"):
        if key in window.params and window.param(key, 0.0) < 0:
            raise ValueError(f"UDP fault {window.kind}: {key} must be >= 0, got {window.params[key]}")


def windows_on_axis(records: Iterable[dict[str, Any]], axis_zero_wall: float, source: str) -> list[dict[str, Any]]:
    """Window records as ``faults.json`` entries: start_s/end_s on an axis whose zero is
    ``axis_zero_wall`` (``time.time()`` s); windows never reached are left out."""
    out = []
    for record in records:
        if record.get("started_wall") is None:
            continue
        counts = {k: v for k, v in record.items() if k not in ("kind", "start_s", "end_s", "started_wall",
                                                                 "ended_wall")}
        end = record.get("ended_wall")
        out.append({"kind": record["kind"], "start_s": round(record["started_wall"] - axis_zero_wall, 3),
                    "end_s": None if end is None else round(end - axis_zero_wall, 3), "source": source,
                    "planned_start_s": record["start_s"], "planned_end_s": record["end_s"], **counts})
    return out
