"""HealthReporter: rate-limited atomic JSON health file (SimClock, deterministic)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from core.clock import SimClock
from onboard.runtime.health import HealthReporter


def test_publishes_at_most_every_period_and_on_state_change(tmp_path: Path) -> None:
    clk = SimClock(start=0.0, wall_offset=1000.0)
    path = tmp_path / "run" / "health.json"
    hr = HealthReporter(path, period=1.0, clock=clk)
    line = hr.maybe_publish()
    assert line is not None and line.startswith("configuring uptime=0.0s")
    assert json.loads(path.read_text())["state"] == "configuring"

    hr.update(state="active", rate_hz=100.0, overruns=np.int64(0))
    clk.advance(0.25)
    assert hr.maybe_publish() is not None  # state change: at once
    doc = json.loads(path.read_text())
    assert doc["state"] == "active" and doc["rate_hz"] == 100.0 and doc["overruns"] == 0
    assert doc["time"] == 1000.25 and doc["uptime_s"] == 0.25
    assert doc["pid"] == os.getpid() and doc["seq"] == 2

    written = []
    for _ in range(12):  # 3 s of calls at 4 Hz -> 3 writes
        clk.advance(0.25)
        hr.update(loop={"late_p99_ms": 0.12345, "ticks": 10})
        if hr.maybe_publish() is not None:
            written.append(round(clk.now(), 6))
    assert written == [1.25, 2.25, 3.25]
    assert hr.maybe_publish(force=True) is not None
    assert "loop={late_p99_ms=0.1235 ticks=10}" in hr.summary()

    hr.update(overruns=None)  # None removes a field
    hr.set_state("fault")
    hr.maybe_publish()
    doc = json.loads(path.read_text())
    assert doc["state"] == "fault" and "overruns" not in doc
    assert sorted(p.name for p in path.parent.iterdir()) == ["health.json"]  # no temp file left


def test_no_path_gives_summary_only_and_bad_state() -> None:
    hr = HealthReporter(None, clock=SimClock())
    hr.update(state="active", temp_c=41.25)
    assert hr.maybe_publish() == "active uptime=0.0s temp_c=41.25"
    with pytest.raises(ValueError):
        hr.set_state("happy")  # type: ignore[arg-type]
