"""Health file of a daemon: a small JSON document replaced atomically, read by supervisors.

Content: ``state`` (the daemon's lifecycle state, one vocabulary for every daemon: "configuring",
"inactive", "active", "safe", "deactivating", "finalized", "fault"; see :data:`HEALTH_STATES`), ``time`` (UNIX s),
``uptime_s`` (s since the reporter was made), ``pid``, ``seq`` (publication count) and the fields
given to ``update``. Written at most every ``period`` s, except that a change of state is
published at the next ``maybe_publish`` call at once, so a fault is never delayed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

from core.clock import Clock, WallClock
from core.jsonutil import to_jsonable

HealthState = Literal["configuring", "inactive", "active", "safe", "deactivating", "finalized", "fault"]
#: The lifecycle states a health file may carry, with their meaning. A supervisor (systemd, the HIL
#: harness) waits for "active" for every daemon.
HEALTH_STATES: dict[str, str] = {
    "configuring": "reading the configuration, opening the links",
    "inactive": "configured, links open, not yet driving",
    "active": "the control loop runs and commands the robot",
    "safe": "stopped driving on purpose (a lost link, a stale sensor, a device error); the robot held safe",
    "deactivating": "stopping: the robot is being brought to rest",
    "finalized": "stopped cleanly",
    "fault": "stopped on an error",
}
_STATES = frozenset(HEALTH_STATES)


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return "{" + " ".join(f"{k}={_short(x)}" for k, x in v.items()) + "}"
    return str(v)


class HealthReporter:
    """Publishes ``state`` + fields to ``path`` (None: no file, summaries only), at most every
    ``period`` s on ``clock`` (default WallClock)."""

    def __init__(self, path: Path | str | None, *, period: float = 1.0, clock: Clock | None = None) -> None:
        if not period >= 0.0:
            raise ValueError(f"period must be >= 0 s, got {period}")
        self.path = None if path is None else Path(path)
        self.period = period
        self.clock: Clock = clock if clock is not None else WallClock()
        self.state: HealthState = "configuring"
        self.fields: dict[str, Any] = {}
        self.seq = 0
        self._t_start = self.clock.now()
        self._last_publish: float | None = None
        self._state_changed = True

    def set_state(self, state: HealthState) -> None:
        """Change the state; published at the next ``maybe_publish`` regardless of period."""
        if state not in _STATES:
            raise ValueError(f"unknown health state {state!r}; one of {sorted(_STATES)}")
        if state != self.state:
            self.state = state
            self._state_changed = True

    def update(self, state: HealthState | None = None, **fields: Any) -> None:
        """Merge ``fields`` into the report (a field set to None is removed); optionally set state."""
        if state is not None:
            self.set_state(state)
        for k, v in fields.items():
            if v is None:
                self.fields.pop(k, None)
            else:
                self.fields[k] = v

    def snapshot(self) -> dict[str, Any]:
        """The document that would be published now (JSON types)."""
        return to_jsonable({
            "state": self.state,
            "time": round(self.clock.wall(), 3),
            "uptime_s": round(self.clock.now() - self._t_start, 3),
            "pid": os.getpid(),
            "seq": self.seq,
            **self.fields,
        })

    def summary(self) -> str:
        """One human line: ``state uptime=...s key=value ...``."""
        parts = [self.state, f"uptime={self.clock.now() - self._t_start:.1f}s"]
        parts += [f"{k}={_short(v)}" for k, v in self.fields.items()]
        return " ".join(parts)

    def due(self) -> bool:
        """True when the next ``maybe_publish`` would write (period elapsed or state changed)."""
        return (self._state_changed or self._last_publish is None
                or self.clock.now() - self._last_publish >= self.period)

    def maybe_publish(self, *, force: bool = False) -> str | None:
        """Write the health file if ``period`` s have passed since the last write, the state
        changed, or ``force``; return the summary line when written, else None."""
        now = self.clock.now()
        due = self._last_publish is None or now - self._last_publish >= self.period
        if not (due or self._state_changed or force):
            return None
        self.seq += 1
        if self.path is not None:
            self._write(self.snapshot())
        self._last_publish = now
        self._state_changed = False
        return self.summary()

    def _write(self, doc: dict[str, Any]) -> None:
        assert self.path is not None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
        os.replace(tmp, self.path)
