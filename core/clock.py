"""Clocks: the one source of time of every onboard loop.

All times are seconds (float). ``now()`` is a monotonic clock with an arbitrary origin, used for
deadlines and periods; ``wall()`` is UNIX time, used for timestamps in logs and telemetry.
``WallClock`` is the real clock; ``SimClock`` is simulated time for deterministic in-process
tests, where sleeping advances the time instantly and lets a simulated plant step in lockstep.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

Listener = Callable[[float, float], None]
"""Called as ``fn(t_old, t_new)`` (s, ``now()`` terms) each time a ``SimClock`` advances."""


@runtime_checkable
class Clock(Protocol):
    """Time source: ``now()`` monotonic s, ``wall()`` UNIX s, sleeps in ``now()`` terms."""

    def now(self) -> float:
        """Monotonic time (s)."""
        ...

    def wall(self) -> float:
        """UNIX time (s)."""
        ...

    def sleep_until(self, deadline: float) -> None:
        """Block until ``now() >= deadline`` (s); returns at once if already past."""
        ...

    def sleep(self, dt: float) -> None:
        """Block for ``dt`` s (no-op for dt <= 0)."""
        ...


class WallClock:
    """Real time: ``time.monotonic`` / ``time.time``.

    ``sleep_until`` sleeps coarsely until ``margin`` s (default 1 ms) before the deadline, then
    sleeps the small remainder: the kernel's high-resolution timers wake it within ~0.1 ms of the
    deadline without busy-waiting a core. ``margin=0`` gives one plain ``time.sleep``.
    """

    __slots__ = ("margin",)

    def __init__(self, margin: float = 1e-3) -> None:
        if margin < 0.0:
            raise ValueError(f"margin must be >= 0 s, got {margin}")
        self.margin = margin

    def now(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep_until(self, deadline: float) -> None:
        margin = self.margin
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            # Coarse sleep first; the last iteration sleeps only the (sub-margin) remainder.
            time.sleep(remaining - margin if remaining > 2.0 * margin else remaining)

    def sleep(self, dt: float) -> None:
        if dt > 0.0:
            self.sleep_until(time.monotonic() + dt)


class SimClock:
    """Simulated time: sleeping advances ``now()`` instantly to the deadline.

    ``start`` is the initial ``now()`` (s); ``wall() = now() + wall_offset`` (UNIX s; the default
    offset is a fixed date so that tests are deterministic). Every advance calls the registered
    listeners ``fn(t_old, t_new)`` in registration order, so that a simulated plant integrates
    exactly the elapsed interval. Thread-safe; listeners run in the advancing thread.
    """

    DEFAULT_WALL_OFFSET = 1_700_000_000.0  # 2023-11-14T22:13:20Z

    def __init__(self, start: float = 0.0, wall_offset: float = DEFAULT_WALL_OFFSET) -> None:
        self._t = float(start)
        self.wall_offset = float(wall_offset)
        self._listeners: list[Listener] = []
        self._lock = threading.RLock()

    def now(self) -> float:
        return self._t

    def wall(self) -> float:
        return self._t + self.wall_offset

    def add_listener(self, fn: Listener) -> None:
        """Register ``fn(t_old, t_new)`` (s), called on every advance."""
        with self._lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Listener) -> None:
        """Unregister a listener added with ``add_listener``."""
        with self._lock:
            self._listeners.remove(fn)

    def sleep_until(self, deadline: float) -> None:
        with self._lock:
            if deadline <= self._t:
                return
            t_old, self._t = self._t, float(deadline)
            for fn in tuple(self._listeners):
                fn(t_old, self._t)

    def sleep(self, dt: float) -> None:
        if dt > 0.0:
            self.sleep_until(self._t + dt)

    def advance(self, dt: float) -> None:
        """Advance the time by ``dt`` >= 0 s (e.g. to model a body's execution time)."""
        if dt < 0.0:
            raise ValueError(f"cannot advance a SimClock backwards (dt={dt} s)")
        self.sleep(dt)
