"""One plan clock: the time origin of a fault plan (the scenario's start) on a monotonic clock.

Every party that applies faults (a simulator, a relay, the harness) keeps one :class:`PlanClock`:
until it is started no window is active; it starts at a monotonic time (the simulators on SIGUSR1,
sent by the harness when the scenario starts; a relay when the harness calls ``set_t0``) or at a
wall-clock time (UNIX s). :class:`DeviceFaultSchedule` adds the edges of a plan's windows.
"""

from __future__ import annotations

import time

from faults.plans import FaultPlan, FaultWindow


class PlanClock:
    """The plan's t = 0 on ``time.monotonic``; ``plan_time(now)`` is None until started."""

    def __init__(self, t0_monotonic: float | None = None) -> None:
        self.t0: float | None = None if t0_monotonic is None else float(t0_monotonic)

    @property
    def started(self) -> bool:
        return self.t0 is not None

    def start_at(self, t0_monotonic: float) -> None:
        self.t0 = float(t0_monotonic)

    def start_at_epoch(self, epoch_s: float) -> None:
        self.t0 = float(epoch_s) - (time.time() - time.monotonic())

    def plan_time(self, now: float) -> float | None:
        """Seconds since the plan's t = 0 at monotonic ``now``; None before the start is known."""
        return None if self.t0 is None else now - self.t0


class DeviceFaultSchedule(PlanClock):
    """The device faults of a plan on the simulator's monotonic clock.

    The plan's t = 0 is the scenario's start, which the simulator learns from the harness:
    :meth:`start_at` with a monotonic time (the CLI calls it on SIGUSR1, sent by the harness at the
    moment the daemon starts its mission) or :meth:`start_at_epoch` with a wall-clock time (UNIX s,
    ``--fault-epoch``). Until then no fault is active. :meth:`edges` returns each window's start
    and end once, as the time passes them.
    """

    def __init__(self, plan: FaultPlan, kinds: frozenset[str] | set[str]) -> None:
        super().__init__()
        self.plan = plan.only(kinds)
        self._started: set[int] = set()
        self._ended: set[int] = set()
        #: (kind, "start"/"end", plan time s, monotonic s) of every edge passed.
        self.log: list[tuple[str, str, float, float]] = []

    def active(self, now: float, kind: str | None = None) -> list[FaultWindow]:
        t = self.plan_time(now)
        if t is None:
            return []
        return self.plan.active(t, None if kind is None else (kind,))

    def edges(self, now: float) -> list[tuple[FaultWindow, bool]]:
        """(window, starting) for every window edge passed since the last call."""
        t = self.plan_time(now)
        if t is None:
            return []
        out = []
        for i, w in enumerate(self.plan.windows):
            if i not in self._started and t >= w.start_s:
                self._started.add(i)
                out.append((w, True))
                self.log.append((w.kind, "start", t, now))
            if i in self._started and i not in self._ended and t >= w.end_s:
                self._ended.add(i)
                out.append((w, False))
                self.log.append((w.kind, "end", t, now))
        return out
