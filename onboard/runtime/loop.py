"""Fixed-rate loop at absolute deadlines, with timing statistics.

Tick ``k`` is due at ``t0 + k·T`` (s, clock ``now()`` terms, T = 1/rate_hz), so errors never
accumulate into drift. When a body overruns (finishes after the next deadline) the overrun is
counted and the loop resumes at the next deadline still in the future, counting the deadlines it
skipped as missed ticks, instead of bursting through them; ``max_catch_up`` > 0 lets up to that
many of the most recent overdue deadlines run late, back to back, before skipping.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.clock import Clock


@dataclass(frozen=True, slots=True)
class LoopTick:
    """One executed tick. Times in s (clock ``now()`` terms).

    ``index`` is the deadline number k (``deadline = t0 + k·T``; it jumps over missed ticks),
    ``start`` when the body was called, ``dt`` the time since the previous tick's start (the
    nominal period T on the first tick), ``missed`` the deadlines skipped just before this one.
    """

    index: int
    deadline: float
    start: float
    dt: float
    missed: int = 0

    @property
    def late(self) -> float:
        """Start lateness ``start − deadline`` (s)."""
        return self.start - self.deadline


class _Ring:
    """Bounded ring buffer of float samples."""

    __slots__ = ("_buf", "_i", "_n")

    def __init__(self, capacity: int) -> None:
        self._buf = np.zeros(capacity)
        self._i = 0
        self._n = 0

    def add(self, x: float) -> None:
        self._buf[self._i] = x
        self._i = (self._i + 1) % self._buf.size
        self._n = min(self._n + 1, self._buf.size)

    def values(self) -> np.ndarray:
        return self._buf[: self._n].copy()


_PCTS = (50.0, 95.0, 99.0)


class LoopStats:
    """Timing statistics of a loop over the last ``capacity`` ticks (bounded memory).

    Three series (s): ``late`` = start − deadline, ``period_err`` = |actual period − nominal|
    (nominal = T times the number of deadlines between the two ticks, so skipped ticks count as
    missed, not as jitter), ``exec`` = body execution time. Counters cover the whole run.
    """

    def __init__(self, period: float, capacity: int = 10_000) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.period = period
        self.ticks = 0
        self.overruns = 0
        self.missed = 0
        self._late = _Ring(capacity)
        self._period_err = _Ring(capacity)
        self._exec = _Ring(capacity)
        self._lock = threading.Lock()

    def record(self, tick: LoopTick, gap: int, exec_time: float) -> None:
        """Add one tick; ``gap`` = deadlines since the previous tick (0 on the first)."""
        with self._lock:
            self.ticks += 1
            self._late.add(tick.late)
            if gap > 0:
                self._period_err.add(abs(tick.dt - gap * self.period))
            self._exec.add(exec_time)

    def percentiles(self, series: str) -> dict[str, float]:
        """p50/p95/p99/max (s) of ``series`` in {"late", "period_err", "exec"}; NaN if empty."""
        ring: _Ring = {"late": self._late, "period_err": self._period_err, "exec": self._exec}[series]
        with self._lock:
            v = ring.values()
        if v.size == 0:
            return {"p50": math.nan, "p95": math.nan, "p99": math.nan, "max": math.nan}
        p50, p95, p99 = np.percentile(v, _PCTS)
        return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v.max())}

    def summary(self) -> dict[str, Any]:
        """Flat dict for logs and health files: counters, and percentiles in ms."""
        out: dict[str, Any] = {
            "rate_hz": 1.0 / self.period,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "missed": self.missed,
        }
        for series in ("late", "period_err", "exec"):
            for k, v in self.percentiles(series).items():
                out[f"{series}_{k}_ms"] = round(v * 1e3, 4) if math.isfinite(v) else None
        return out


class FixedRateLoop:
    """Call ``body(tick)`` at ``rate_hz`` on ``clock`` until stopped.

    The body may return ``False`` to stop the loop (any other return value continues).
    ``stop()`` only sets a flag, so it is thread-safe and safe to call from a signal handler; the
    loop notices it before the next tick (latency at most one period).
    """

    def __init__(
        self,
        rate_hz: float,
        clock: Clock,
        body: Callable[[LoopTick], bool | None],
        *,
        name: str = "loop",
        max_catch_up: int = 0,
        stats_capacity: int = 10_000,
    ) -> None:
        if not (rate_hz > 0.0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz}")
        if max_catch_up < 0:
            raise ValueError(f"max_catch_up must be >= 0, got {max_catch_up}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.clock = clock
        self.body = body
        self.name = name
        self.max_catch_up = max_catch_up
        self.stats = LoopStats(self.period, stats_capacity)
        self._stop_requested = False
        self._running = False

    @property
    def running(self) -> bool:
        """True while ``run`` is executing."""
        return self._running

    def stop(self) -> None:
        """Ask the loop to stop before its next tick (thread- and signal-safe)."""
        self._stop_requested = True

    def run(self, duration: float | None = None) -> LoopStats:
        """Run ticks at t0, t0+T, ... (t0 = now) while ``deadline < t0 + duration`` (s; None =
        forever), until ``stop()`` or the body returns False. Returns the stats (cumulative over
        runs). A ``stop()`` issued before ``run`` makes it return without a tick."""
        if self._running:
            raise RuntimeError(f"{self.name}: run() is already executing")
        self._running = True
        clock, period, body, stats = self.clock, self.period, self.body, self.stats
        try:
            t0 = clock.now()
            n_end = math.inf if duration is None else math.ceil(duration * self.rate_hz - 1e-9)
            k = 0
            prev_k = -1
            prev_start = math.nan
            missed = 0
            while not self._stop_requested and k < n_end:
                deadline = t0 + k * period
                clock.sleep_until(deadline)
                if self._stop_requested:
                    break
                start = clock.now()
                tick = LoopTick(
                    index=k,
                    deadline=deadline,
                    start=start,
                    dt=period if prev_k < 0 else start - prev_start,
                    missed=missed,
                )
                keep_going = body(tick)
                end = clock.now()
                stats.record(tick, k - prev_k if prev_k >= 0 else 0, end - start)
                prev_k, prev_start = k, start
                # Next deadline: k+1 if still ahead; else run up to max_catch_up overdue ones.
                # Deadlines j > k strictly before `end` (tolerance 1e-6 T against rounding).
                overdue = math.ceil((end - t0) / period - 1e-6) - 1 - k
                if overdue >= 1:
                    stats.overruns += 1
                    missed = max(0, min(overdue - self.max_catch_up, n_end - k - 1))
                    stats.missed += missed
                else:
                    missed = 0
                k += 1 + missed
                if keep_going is False:
                    break
        finally:
            self._running = False
            self._stop_requested = False
        return stats
