"""Shared pty plumbing of the serial and CAN (slcan) fault proxies.

A relay sits where the USB cable would be. It opens the simulator's pty (the device's port) as a
host would, and offers the daemon a pty of its own under a stable path: a symlink, like udev's
``/dev/serial/by-id/…`` names, pointing at the current pty. The daemon's configuration names that
path instead of the simulator's. One thread moves the bytes both ways, blocking in ``select()``
(no busy waiting) until bytes arrive, a delayed chunk falls due, a fault window begins or ends, or
:meth:`PtyRelay.stop` is called. Both sides are in raw mode (8-bit clean, no echo).

Unplug (``unplug``): the daemon-side pty is closed (its master and the relay's own descriptor of
the slave) and the symlink removed, so the daemon's reads fail (EIO / hang-up) exactly as when a
USB serial device disappears, and opening the path fails while it is out. Replug creates a fresh
pty and points the same symlink at it, so a driver that reopens its configured path finds the
device again. While unplugged nothing passes; bytes the device sends are discarded and counted.

Fault windows are on the plan's time axis: seconds from the scenario's start ``t0`` (the relay's
clock, ``time.monotonic`` by default; set at construction or later with :meth:`PtyRelay.set_t0`).
Before ``t0`` is known no fault is active. Each window's parameter ``direction`` selects the bytes
it acts on: 0 both (default), 1 daemon → device (:data:`TO_DEVICE`), 2 device → daemon
(:data:`TO_HOST`). Every random choice comes from a generator seeded by the plan's seed and the
direction, so a run repeats.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import select
import shutil
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from faults.clock import PlanClock
from faults.plans import FaultPlan, FaultWindow

#: Bytes from the daemon towards the simulated device.
TO_DEVICE = 1
#: Bytes from the simulated device towards the daemon.
TO_HOST = 2
DIRECTION_NAMES = {TO_DEVICE: "to_device", TO_HOST: "to_host"}
#: Longest select() wait (s) when nothing is due, so the thread notices a vanished peer.
MAX_WAIT_S = 0.5
#: Latencies kept per direction (chunks) for the delay statistics.
LATENCY_HISTORY = 50_000


def window_direction(window: FaultWindow) -> int:
    """The ``direction`` parameter of a window (0 both, 1 to device, 2 to host); ValueError otherwise."""
    value = window.param("direction", 0.0)
    if value not in (0.0, 1.0, 2.0):
        raise ValueError(f"fault {window.kind}: direction must be 0 (both), 1 (to device) or 2 (to host), "
                         f"got {value!r}")
    return int(value)


def applies(window: FaultWindow, direction: int) -> bool:
    """Whether ``window`` acts on bytes going in ``direction``."""
    return window_direction(window) in (0, direction)


def check_rate(window: FaultWindow, key: str = "rate") -> float:
    """The probability parameter ``key`` of a window, checked to lie in [0, 1]."""
    rate = window.param(key, 0.0)
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"fault {window.kind}: {key} must be a probability in [0, 1], got {rate!r}")
    return rate


def delay_of(window: FaultWindow, rng: np.random.Generator) -> float:
    """One delay draw (s) of a ``delay`` window: ``delay_ms`` + uniform [0, ``jitter_ms``)."""
    base, jitter = window.param("delay_ms", 0.0), window.param("jitter_ms", 0.0)
    if base < 0 or jitter < 0:
        raise ValueError(f"fault delay: delay_ms and jitter_ms must be >= 0, got {base!r}, {jitter!r}")
    return (base + (rng.uniform(0.0, jitter) if jitter > 0 else 0.0)) / 1e3


def open_raw(path: str) -> int:
    """Open a serial device (or pty slave) read/write, non-blocking, raw; returns the descriptor."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
    except OSError:
        os.close(fd)
        raise
    return fd


class DaemonSidePty:
    """The pty the daemon opens, reachable under the stable path ``link`` (a symlink).

    ``plug()`` creates a pty (raw, master non-blocking, the relay keeping a descriptor of the slave
    so the master never reads EIO when the daemon closes and reopens it) and points ``link`` at it;
    ``unplug()`` closes both descriptors and removes the link.
    """

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None
        self._slave: int | None = None
        self.pts_path: str | None = None
        self.plug()

    @property
    def plugged(self) -> bool:
        return self.master is not None

    @property
    def path(self) -> str:
        """What the daemon opens: the stable link."""
        return str(self.link)

    def plug(self) -> None:
        if self.plugged:
            return
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        self.pts_path = os.ttyname(slave)
        tmp = self.link.with_name(f".{self.link.name}.tmp{os.getpid()}")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.pts_path)
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        self.link.unlink(missing_ok=True)
        for fd in (self.master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self._slave = None


@dataclass
class DirectionStats:
    """What one direction saw: chunks and bytes in/out, and bytes lost on the way (see the relay)."""

    bytes_in: int = 0
    bytes_out: int = 0
    discarded_unplugged: int = 0
    write_dropped: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    latencies_s: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_HISTORY))

    def count(self, name: str, n: int = 1) -> None:
        if n:
            self.counts[name] = self.counts.get(name, 0) + n

    def summary(self) -> dict[str, Any]:
        lat = np.array(self.latencies_s) * 1e3
        out: dict[str, Any] = {"bytes_in": self.bytes_in, "bytes_out": self.bytes_out,
                               "discarded_unplugged": self.discarded_unplugged, "write_dropped": self.write_dropped,
                               **self.counts}
        if len(lat):
            p50, p95, p99 = np.percentile(lat, [50, 95, 99])
            out.update(latency_ms_p50=round(float(p50), 3), latency_ms_p95=round(float(p95), 3),
                       latency_ms_p99=round(float(p99), 3), latency_ms_max=round(float(lat.max()), 3))
        return out


@dataclass
class AppliedWindow:
    """A plan window as the relay actually applied it: start and end (s on the plan's axis) and counts."""

    kind: str
    start_s: float | None = None
    end_s: float | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "start_s": self.start_s, "end_s": self.end_s, **self.counts}


class PtyRelay:
    """Base of the relays: the thread, both ptys, the delay queues, the window bookkeeping.

    Subclasses implement :meth:`_process` (bytes read from one side → :meth:`_emit` calls) and may
    react to window edges in :meth:`_on_window_edge`. ``log``: where events go (a ``logging.Logger``).
    """

    link_faults: frozenset[str] = frozenset()

    def __init__(self, upstream_path: str, plan: FaultPlan, t0: float | None = None,
                 log: logging.Logger | None = None, *, link: Path | None = None,
                 clock: Callable[[], float] = time.monotonic, name: str = "relay",
                 realtime_priority: int | None = None) -> None:
        """``realtime_priority``: run the relay's thread under SCHED_FIFO at this priority where the
        machine allows it (a wire tap that stamps arrivals must not wait behind the load), else as it is."""
        unknown = plan.kinds - self.link_faults
        self.plan = plan.only(self.link_faults)
        if unknown and log is not None:
            log.debug("%s: ignores fault kinds %s (not its link's)", name, sorted(unknown))
        for window in self.plan.windows:
            window_direction(window)  # fails early on a bad parameter
        self.upstream_path = upstream_path
        #: The plan's t = 0 on the relay's clock (the one plan clock of ``faults``).
        self.plan_clock = PlanClock(t0)
        self.log = log or logging.getLogger(f"jetbridge.hil.{name}")
        self.name = name
        self._clock = clock
        self._tmpdir: str | None = None
        if link is None:
            self._tmpdir = tempfile.mkdtemp(prefix=f"jetbridge-{name}-")
            link = Path(self._tmpdir) / "tty"
        self._daemon = DaemonSidePty(link)
        self._upstream: int | None = open_raw(upstream_path)
        self._stop_r, self._stop_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._queues: dict[int, deque[tuple[float, float, bytes]]] = {TO_DEVICE: deque(), TO_HOST: deque()}
        self._last_release = {TO_DEVICE: -math.inf, TO_HOST: -math.inf}
        self.rngs = {d: np.random.default_rng([plan.seed, d]) for d in (TO_DEVICE, TO_HOST)}
        self.directions = {d: DirectionStats() for d in (TO_DEVICE, TO_HOST)}
        self.applied = [AppliedWindow(w.kind) for w in self.plan.windows]
        self.events: list[dict[str, Any]] = []
        self.upstream_lost = False
        self._closed = False
        self.realtime_priority = realtime_priority
        #: What the thread's scheduling became: "fifo N", "other (...)" when refused, None before it runs.
        self.scheduling: str | None = None

    # --- public --------------------------------------------------------------------------
    @property
    def endpoint(self) -> str:
        """The path the daemon opens (stable across unplug/replug)."""
        return self._daemon.path

    @property
    def plugged(self) -> bool:
        return self._daemon.plugged

    @property
    def t0(self) -> float | None:
        """The scenario's start (s, the relay's clock), None before it is known."""
        return self.plan_clock.t0

    def set_t0(self, t0: float) -> None:
        """The scenario starts at ``t0`` (s, the relay's clock): fault windows count from here."""
        with self._lock:
            self.plan_clock.start_at(t0)
        os.write(self._stop_w, b"t")  # wake the thread: the next window edge has moved

    def plan_time(self, now: float | None = None) -> float | None:
        """Seconds since the scenario's start, or None before it is known."""
        return self.plan_clock.plan_time(self._clock() if now is None else now)

    def start(self) -> PtyRelay:
        if self._closed:
            raise RuntimeError(f"{self.name} is stopped")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and close everything (the daemon's port looks unplugged); idempotent."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            os.write(self._stop_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout)
        now = self._clock()
        pt = self.plan_time(now)
        for applied in self.applied:
            if applied.start_s is not None and applied.end_s is None and pt is not None:
                applied.end_s = pt
        self._daemon.unplug()
        for fd in (self._upstream, self._stop_r, self._stop_w):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._upstream = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> PtyRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stats(self) -> dict[str, Any]:
        """Per direction: bytes in/out, what each fault did, measured latencies (ms); and the windows."""
        return {"to_device": self.directions[TO_DEVICE].summary(), "to_host": self.directions[TO_HOST].summary(),
                "windows": self.windows_applied(), "upstream_lost": self.upstream_lost}

    def windows_applied(self) -> list[dict[str, Any]]:
        """The windows as applied: kind, start_s, end_s (plan axis; None = never reached) and counts."""
        return [a.to_dict() for a in self.applied]

    # --- for subclasses --------------------------------------------------------------------
    def active(self, now: float, direction: int | None = None) -> list[tuple[int, FaultWindow]]:
        """(index, window) of the windows active at ``now`` (and acting on ``direction``)."""
        pt = self.plan_time(now)
        if pt is None:
            return []
        return [(i, w) for i, w in enumerate(self.plan.windows)
                if w.active(pt) and (direction is None or applies(w, direction))]

    def _emit(self, direction: int, data: bytes, received: float, delay_s: float = 0.0) -> None:
        """Queue ``data`` for ``direction``, released ``delay_s`` after ``received`` (order kept)."""
        if not data:
            return
        release = max(received + delay_s, self._last_release[direction])
        self._last_release[direction] = release
        self._queues[direction].append((release, received, data))

    def _count(self, index: int, name: str, n: int = 1) -> None:
        if n:
            counts = self.applied[index].counts
            counts[name] = counts.get(name, 0) + n

    def _process(self, direction: int, data: bytes, now: float) -> None:
        """Bytes read from one side at ``now``: apply the faults, then :meth:`_emit`."""
        self._emit(direction, data, now)

    def _on_window_edge(self, index: int, window: FaultWindow, starting: bool, now: float) -> None:
        """A window begins (``starting``) or ends at ``now``."""

    def unplug(self, now: float) -> None:
        """The daemon side goes away (its pending bytes are lost)."""
        if not self._daemon.plugged:
            return
        self._daemon.unplug()
        for queue in self._queues.values():
            queue.clear()
        self._event("unplugged", now)

    def replug(self, now: float) -> None:
        if self._daemon.plugged:
            return
        self._daemon.plug()
        self._event("replugged", now, pts=self._daemon.pts_path)

    def _event(self, what: str, now: float, **extra: Any) -> None:
        record = {"event": what, "t": now, "plan_t": self.plan_time(now), **extra}
        self.events.append(record)
        self.log.info("%s: %s", self.name, what, extra={k: v for k, v in record.items() if k != "event"})

    # --- the thread --------------------------------------------------------------------------
    def _next_edge(self, now: float) -> float:
        t0 = self.t0
        if t0 is None:
            return math.inf
        times = [t0 + t for w in self.plan.windows for t in (w.start_s, w.end_s) if t0 + t > now]
        return min(times, default=math.inf)

    def _note_windows(self, now: float) -> None:
        pt = self.plan_time(now)
        if pt is None:
            return
        for i, (window, applied) in enumerate(zip(self.plan.windows, self.applied, strict=True)):
            if applied.start_s is None and window.active(pt):
                applied.start_s = pt
                self._on_window_edge(i, window, True, now)
            elif applied.start_s is not None and applied.end_s is None and pt >= window.end_s:
                applied.end_s = pt
                self._on_window_edge(i, window, False, now)

    def _flush(self, now: float) -> None:
        targets = {TO_DEVICE: self._upstream, TO_HOST: self._daemon.master}
        for direction, queue in self._queues.items():
            stats = self.directions[direction]
            while queue and queue[0][0] <= now:
                _, received, data = queue.popleft()
                fd = targets[direction]
                if fd is None:
                    stats.write_dropped += len(data)
                    continue
                try:
                    written = os.write(fd, data)
                except BlockingIOError:
                    written = 0
                except OSError:
                    written = 0
                stats.bytes_out += written
                stats.write_dropped += len(data) - written
                stats.latencies_s.append(self._clock() - received)

    def _apply_scheduling(self) -> None:
        if self.realtime_priority is None:
            self.scheduling = "other"
            return
        try:  # on Linux, pid 0 is the calling thread: only the relay's thread changes policy
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            self.scheduling = f"fifo {self.realtime_priority}"
        except (OSError, AttributeError) as exc:
            self.scheduling = f"other (SCHED_FIFO refused: {exc})"

    def _run(self) -> None:
        self._apply_scheduling()
        while True:
            now = self._clock()
            with self._lock:
                self._note_windows(now)
                self._flush(now)
                due = min([q[0][0] for q in self._queues.values() if q] + [self._next_edge(now)])
            wait = min(MAX_WAIT_S, max(0.0, due - self._clock()))
            fds = [self._stop_r]
            if self._upstream is not None and not self.upstream_lost:
                fds.append(self._upstream)
            master = self._daemon.master
            if master is not None:
                fds.append(master)
            try:
                ready, _, _ = select.select(fds, [], [], wait)
            except (OSError, ValueError):  # a descriptor closed under us (stop)
                return
            if self._stop_r in ready:
                token = os.read(self._stop_r, 64)
                if b"x" in token:
                    return
            now = self._clock()
            with self._lock:
                if self._upstream is not None and self._upstream in ready:
                    data = self._read(self._upstream, upstream=True)
                    if data:
                        stats = self.directions[TO_HOST]
                        stats.bytes_in += len(data)
                        if self._daemon.plugged:
                            self._process(TO_HOST, data, now)
                        else:
                            stats.discarded_unplugged += len(data)
                if master is not None and master in ready and self._daemon.master == master:
                    data = self._read(master, upstream=False)
                    if data:
                        self.directions[TO_DEVICE].bytes_in += len(data)
                        self._process(TO_DEVICE, data, now)

    def _read(self, fd: int, *, upstream: bool) -> bytes:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if upstream:
                # The simulator closed its pty (it exited): nothing more will come from it.
                self.upstream_lost = True
                self.log.warning("%s: the device side is gone: %s", self.name, exc)
            elif exc.errno != errno.EIO:
                self.log.warning("%s: daemon side read failed: %s", self.name, exc)
            return b""
        if not data and upstream:  # readable but end of file: the same as a vanished device
            self.upstream_lost = True
            self.log.warning("%s: the device side is gone (end of file)", self.name)
        return data


def latency_percentiles(stats: dict[str, Any], direction: str) -> tuple[float | None, float | None]:
    """(p50, p99) latency (ms) of one direction of a relay's ``stats``, None where unmeasured."""
    d = stats.get(direction, {})
    return d.get("latency_ms_p50"), d.get("latency_ms_p99")
