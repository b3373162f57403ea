"""Device faults of the simulated flight controller, scripted by a fault plan (``--fault-plan``).

The scenario's t = 0 is the moment the simulator is told the scenario starts (:meth:`QuadDeviceFaults.start_at`:
SIGUSR1 from the HIL harness once the companion's daemon is up, before it arms); no fault acts
before it. Window times are seconds from there; the simulator records the moment (``/sim/scenario``).

Kinds (parameters in brackets, defaults after ``=``):

- ``device_silent``: the autopilot's MAVLink link goes dead both ways for the window: nothing is
  sent, everything received is discarded (counted). The vehicle keeps flying its current mode,
  and the autopilot's own failsafes act (a companion's setpoints no longer reach it, so OFFBOARD
  is lost after COM_OF_LOSS_T).
- ``sensor_stuck`` [``sensor`` = 0 range finder (DISTANCE_SENSOR) | 1 local position
  (LOCAL_POSITION_NED); ``value_m``: the stuck range reading, default the reading when the
  window starts]: the reported value freezes.
- ``sensor_noisy`` [``sensor`` as above; ``sigma_m`` = 0.05]: zero-mean Gaussian noise of
  ``sigma_m`` (m; m/s on velocities) is added to every reported value.
- ``body_stuck``: the vehicle on a tether of zero length where it is when the window starts
  (``hold_in_place`` of the vehicle): it arms, spins up and its flight controller commands, but
  its body cannot leave the spot; released when the window ends.

The sensor faults change what the companion receives, not the state the simulated autopilot
flies on (its estimate stays the ground truth): they test the companion's use of telemetry.
Random draws come from a generator seeded by the plan's seed.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from faults.plans import FaultPlan, FaultWindow

SUPPORTED_DEVICE_FAULTS = frozenset({"device_silent", "sensor_stuck", "sensor_noisy", "body_stuck"})
SENSOR_RANGE = 0
SENSOR_LOCAL_POSITION = 1
_SENSOR_TOPICS = {SENSOR_RANGE: "DISTANCE_SENSOR", SENSOR_LOCAL_POSITION: "LOCAL_POSITION_NED"}
_PARAMS = {"device_silent": set(), "sensor_stuck": {"sensor", "value_m"}, "sensor_noisy": {"sensor", "sigma_m"},
           "body_stuck": set()}
_SIMULATOR_FAULTS = frozenset({"device_silent", "body_stuck"})


@dataclass
class DeviceFaultRecord:
    """One window as it happened: wall-clock start and end (``time.time()`` s) and what it did."""

    index: int
    kind: str
    start_s: float
    end_s: float
    started_wall: float | None = None
    ended_wall: float | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "kind": self.kind, "start_s": self.start_s,
                "end_s": None if math.isinf(self.end_s) else self.end_s, "started_wall": self.started_wall,
                "ended_wall": self.ended_wall, **self.counts}


class QuadDeviceFaults:
    """Applies a plan's device faults to a :class:`~sim_backends.quad.autopilot.SimulatedAutopilot`.

    Call it as ``before_step`` of the autopilot's run loop (the autopilot's own thread).
    ``wall_offset``: ``time.time() - time.monotonic()`` (s), to stamp records on the wall clock.
    """

    def __init__(self, plan: FaultPlan, wall_offset: float) -> None:
        for window in plan.windows:
            if window.kind not in SUPPORTED_DEVICE_FAULTS:
                raise ValueError(f"the quadrotor simulator cannot inject {window.kind!r}; it supports "
                                 f"{', '.join(sorted(SUPPORTED_DEVICE_FAULTS))}")
            unknown = set(window.params) - _PARAMS[window.kind]
            if unknown:
                raise ValueError(f"fault {window.kind}: unknown parameter(s) {', '.join(sorted(unknown))}")
            if window.kind not in _SIMULATOR_FAULTS and int(window.param("sensor", 0)) not in _SENSOR_TOPICS:
                raise ValueError(f"fault {window.kind}: sensor must be 0 (range finder) or 1 (local position)")
            if window.param("sigma_m", 0.05) < 0:
                raise ValueError(f"fault {window.kind}: sigma_m must be >= 0")
        self.plan = plan
        self.wall_offset = wall_offset
        self.records = [DeviceFaultRecord(i, w.kind, w.start_s, w.end_s) for i, w in enumerate(plan.windows)]
        self.scenario_start: float | None = None  # monotonic s
        self._rng = random.Random(f"{plan.seed}/quad-device")
        self._active: set[int] = set()
        self._stuck: dict[int, Any] = {}
        self._baseline_dropped = 0
        self._baseline_suppressed = 0
        self._holding = False

    @property
    def scenario_start_wall(self) -> float | None:
        return None if self.scenario_start is None else self.scenario_start + self.wall_offset

    def start_at(self, monotonic_s: float) -> None:
        """The scenario's t = 0 (``time.monotonic()`` s); only the first call counts."""
        if self.scenario_start is None:
            self.scenario_start = monotonic_s

    def __call__(self, now: float, autopilot: Any) -> None:
        if self.scenario_start is None:
            return
        t = now - self.scenario_start
        active = {i for i, w in enumerate(self.plan.windows) if w.active(t)}
        if active == self._active:
            return
        for i in active - self._active:
            self.records[i].started_wall = self.scenario_start + self.plan.windows[i].start_s + self.wall_offset
            if self.plan.windows[i].kind == "device_silent":
                self._baseline_dropped = autopilot.dropped_unresponsive
                self._baseline_suppressed = autopilot.suppressed_sends
        for i in self._active - active:
            record = self.records[i]
            record.ended_wall = self.scenario_start + self.plan.windows[i].end_s + self.wall_offset
            if self.plan.windows[i].kind == "device_silent":
                record.counts["received_discarded"] = autopilot.dropped_unresponsive - self._baseline_dropped
                record.counts["sends_suppressed"] = autopilot.suppressed_sends - self._baseline_suppressed
        self._active = active
        self._apply(autopilot)

    def _apply(self, autopilot: Any) -> None:
        windows = [(i, self.plan.windows[i]) for i in sorted(self._active)]
        autopilot.responsive = not any(w.kind == "device_silent" for _, w in windows)
        stuck = any(w.kind == "body_stuck" for _, w in windows)
        holder = getattr(autopilot.plant, "hold_in_place", None)
        if holder is not None and stuck != self._holding:
            holder(autopilot.plant.state().position if stuck else None)
            self._holding = stuck
        faults: dict[str, Callable[[Any], Any]] = {}
        for i, window in windows:
            if window.kind in _SIMULATOR_FAULTS:
                continue
            topic = _SENSOR_TOPICS[int(window.param("sensor", 0))]
            faults[topic] = self._transform(i, window)
        autopilot.telemetry_faults = faults

    def _transform(self, index: int, window: FaultWindow) -> Callable[[Any], Any]:
        counts = self.records[index].counts
        counts.setdefault("messages_changed", 0)
        if window.kind == "sensor_stuck":
            if "value_m" in window.params and int(window.param("sensor", 0)) == SENSOR_RANGE:
                self._stuck[index] = window.param("value_m", 0.0)

            def stuck(value: Any) -> Any:
                counts["messages_changed"] += 1
                return self._stuck.setdefault(index, value)

            return stuck
        sigma = window.param("sigma_m", 0.05)
        rng = self._rng

        def noisy(value: Any) -> Any:
            counts["messages_changed"] += 1
            if isinstance(value, tuple):
                return tuple(v + rng.gauss(0.0, sigma) for v in value)
            return max(0.0, value + rng.gauss(0.0, sigma))

        return noisy

    def close(self, now_wall: float) -> None:
        """Mark windows still running as ended at ``now_wall`` (``time.time()`` s)."""
        for i in self._active:
            if self.records[i].ended_wall is None:
                self.records[i].ended_wall = now_wall

    def window_records(self) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.records]
