"""Fault plans: which faults a HIL cell injects, when, and with which parameters.

A plan is a list of time windows measured from the start of the scenario (s). Link faults are
applied by the proxies in ``hil.proxies``; device faults by the simulators, which receive the
plan as a JSON file; host faults (``cpu_load``) by the harness on the machine that runs the
daemon. Every random choice a fault makes comes from a generator seeded by the
plan's seed, so a cell repeats exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

LINK_FAULTS = frozenset({
    # serial relay (bytes)
    "bit_errors", "drop_bytes", "insert_bytes", "delay", "unplug",
    # UDP relay (datagrams)
    "loss", "duplicate", "reorder", "partition",
    # CAN relay (frames)
    "frame_loss", "error_frames", "bus_off",
})
DEVICE_FAULTS = frozenset({"device_silent", "motor_error", "sensor_stuck", "sensor_noisy",
                           # the robot's body held in place while everything else runs
                           "body_stuck",
                           # the MWOR's LiDAR: its USB cable out, line noise in its stream
                           "lidar_unplug", "lidar_garbage"})
HOST_FAULTS = frozenset({"cpu_load"})
FAULT_KINDS = LINK_FAULTS | DEVICE_FAULTS | HOST_FAULTS


@dataclass(frozen=True)
class FaultWindow:
    """One fault active from start_s for duration_s (s; inf = to the end), with its parameters
    (e.g. ``rate`` per byte/packet/frame, ``delay_ms``, ``value``)."""

    kind: str
    start_s: float
    duration_s: float = math.inf
    params: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(sorted(FAULT_KINDS))}")
        if not (self.start_s >= 0 and math.isfinite(self.start_s)):
            raise ValueError(f"fault {self.kind}: start_s must be a finite number >= 0, got {self.start_s!r}")
        if not self.duration_s > 0:
            raise ValueError(f"fault {self.kind}: duration_s must be > 0, got {self.duration_s!r}")
        for key, value in self.params.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"fault {self.kind}: parameter {key!r} must be a finite number, got {value!r}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def param(self, key: str, default: float) -> float:
        return float(self.params.get(key, default))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "start_s": self.start_s,
                "duration_s": None if math.isinf(self.duration_s) else self.duration_s, "params": dict(self.params)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FaultWindow:
        unknown = set(data) - {"kind", "start_s", "duration_s", "params"}
        if unknown:
            raise ValueError(f"fault window: unknown key(s) {', '.join(sorted(unknown))}")
        if "kind" not in data or "start_s" not in data:
            raise ValueError("fault window: 'kind' and 'start_s' are required")
        duration = data.get("duration_s")
        return cls(kind=str(data["kind"]), start_s=float(data["start_s"]),
                   duration_s=math.inf if duration is None else float(duration), params=dict(data.get("params", {})))


@dataclass(frozen=True)
class FaultPlan:
    """A named set of fault windows and the seed of their random choices."""

    name: str = "none"
    windows: tuple[FaultWindow, ...] = ()
    seed: int = 0

    def active(self, t_s: float, kinds: Iterable[str] | None = None) -> list[FaultWindow]:
        """The windows active at t_s (s), optionally only those of the given kinds."""
        wanted = None if kinds is None else set(kinds)
        return [w for w in self.windows if w.active(t_s) and (wanted is None or w.kind in wanted)]

    def only(self, kinds: Iterable[str]) -> FaultPlan:
        """The same plan restricted to the given kinds (e.g. the device faults for a simulator)."""
        wanted = set(kinds)
        return FaultPlan(self.name, tuple(w for w in self.windows if w.kind in wanted), self.seed)

    @property
    def kinds(self) -> frozenset[str]:
        return frozenset(w.kind for w in self.windows)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "seed": self.seed, "windows": [w.to_dict() for w in self.windows]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FaultPlan:
        return cls(name=str(data.get("name", "none")), seed=int(data.get("seed", 0)),
                   windows=tuple(FaultWindow.from_dict(w) for w in data.get("windows", ())))

    def save(self, path: Path) -> Path:
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: Path) -> FaultPlan:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read the fault plan ({exc})") from exc


NO_FAULT = FaultPlan()
