"""Clock and FixedRateLoop: deterministic in SimClock, plus smoke checks in wall time."""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from core.clock import Clock, SimClock, WallClock
from onboard.runtime.loop import FixedRateLoop, LoopStats, LoopTick


def test_clocks_satisfy_protocol() -> None:
    assert isinstance(WallClock(), Clock)
    assert isinstance(SimClock(), Clock)


def test_simclock_sleep_advances_and_calls_listeners() -> None:
    clk = SimClock(start=5.0, wall_offset=1000.0)
    steps: list[tuple[float, float]] = []
    clk.add_listener(lambda a, b: steps.append((a, b)))
    clk.sleep_until(5.5)
    clk.sleep_until(5.2)  # in the past: no-op
    clk.sleep(0.25)
    clk.advance(0.0)
    assert clk.now() == 5.75
    assert clk.wall() == 1005.75
    assert steps == [(5.0, 5.5), (5.5, 5.75)]
    with pytest.raises(ValueError):
        clk.advance(-1.0)


def test_wallclock_sleep_until_reaches_deadline() -> None:
    clk = WallClock()
    for dt in (0.0, 0.0005, 0.003):
        deadline = clk.now() + dt
        clk.sleep_until(deadline)
        assert clk.now() >= deadline


def test_loop_runs_at_absolute_deadlines_in_lockstep() -> None:
    clk = SimClock(start=10.0)
    plant_steps: list[float] = []
    clk.add_listener(lambda a, b: plant_steps.append(b - a))
    ticks: list[LoopTick] = []
    loop = FixedRateLoop(100.0, clk, ticks.append, name="t")
    stats = loop.run(duration=1.0)
    assert len(ticks) == 100 == stats.ticks
    assert [t.index for t in ticks] == list(range(100))
    for t in ticks:
        assert t.deadline == pytest.approx(10.0 + t.index * 0.01, abs=1e-12)
        assert t.start == t.deadline and t.late == 0.0
        assert t.dt == pytest.approx(0.01)
    assert len(plant_steps) == 99 and all(s == pytest.approx(0.01) for s in plant_steps)
    s = stats.summary()
    assert s["overruns"] == 0 and s["missed"] == 0 and s["late_max_ms"] == 0.0
    assert s["period_err_p99_ms"] == pytest.approx(0.0, abs=1e-9)


def test_overrun_skips_to_next_future_deadline() -> None:
    clk = SimClock()
    ticks: list[LoopTick] = []

    def body(tick: LoopTick) -> None:
        ticks.append(tick)
        if tick.index == 3:
            clk.advance(0.025)  # 2.5 periods: deadlines 4 and 5 pass
        elif tick.index == 10:
            clk.advance(0.010)  # exactly one period: not an overrun

    stats = FixedRateLoop(100.0, clk, body).run(duration=0.2)
    idx = [t.index for t in ticks]
    assert idx[:5] == [0, 1, 2, 3, 6] and 4 not in idx and 5 not in idx
    assert ticks[4].missed == 2 and ticks[4].dt == pytest.approx(0.03)
    assert stats.overruns == 1 and stats.missed == 2 and stats.ticks == 18
    assert max(t.start - t.deadline for t in ticks) == 0.0  # resumed on a deadline, not late
    assert stats.percentiles("exec")["max"] == pytest.approx(0.025)


def test_max_catch_up_runs_overdue_ticks_late() -> None:
    clk = SimClock()
    ticks: list[LoopTick] = []

    def body(tick: LoopTick) -> None:
        ticks.append(tick)
        if tick.index == 3:
            clk.advance(0.025)

    stats = FixedRateLoop(100.0, clk, body, max_catch_up=1).run(duration=0.1)
    assert [t.index for t in ticks][:6] == [0, 1, 2, 3, 5, 6]
    assert ticks[4].late == pytest.approx(0.005)  # deadline 5 run 5 ms late, then back on time
    assert ticks[5].late == pytest.approx(0.0, abs=1e-12)
    assert stats.missed == 1 and stats.overruns == 1
    assert stats.percentiles("late")["max"] == pytest.approx(0.005)


def test_body_false_and_stop_end_the_loop() -> None:
    clk = SimClock()
    n = FixedRateLoop(50.0, clk, lambda t: t.index < 4).run().ticks
    assert n == 5
    loop = FixedRateLoop(50.0, clk, lambda t: loop.stop() if t.index == 2 else None)
    assert loop.run().ticks == 3
    assert not loop.running
    loop2 = FixedRateLoop(50.0, clk, lambda t: None)
    loop2.stop()  # before run: returns without a tick (a signal that came early)
    assert loop2.run(duration=1.0).ticks == 0
    assert loop2.run(duration=0.1).ticks == 5  # the flag does not stick


def test_stop_from_other_thread_and_signal_handler_wall_time() -> None:
    loop = FixedRateLoop(200.0, WallClock(), lambda t: None)
    threading.Timer(0.05, loop.stop).start()
    t0 = time.monotonic()
    loop.run(duration=5.0)
    assert time.monotonic() - t0 < 2.0

    if not hasattr(signal, "setitimer"):
        return
    old = signal.signal(signal.SIGALRM, lambda *_: loop.stop())
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.05)
        t0 = time.monotonic()
        stats = loop.run(duration=5.0)
        assert time.monotonic() - t0 < 2.0 and stats.ticks > 0
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def test_loop_in_wall_time_keeps_count() -> None:
    stats = FixedRateLoop(200.0, WallClock(), lambda t: None).run(duration=0.2)
    assert stats.ticks + stats.missed == 40  # timing figures: see bench_loop (not asserted)


def test_stats_ring_is_bounded_and_summary_has_percentiles() -> None:
    st = LoopStats(period=0.01, capacity=8)
    for k in range(100):
        st.record(LoopTick(k, k * 0.01, k * 0.01 + 0.001 * (k % 4), 0.01, 0), 1 if k else 0, 0.002)
    assert st.ticks == 100 and st.percentiles("late")["max"] == pytest.approx(0.003)
    assert len(st._late.values()) == 8
    s = st.summary()
    for key in ("late_p50_ms", "late_p95_ms", "late_p99_ms", "late_max_ms", "exec_p99_ms",
                "period_err_max_ms"):
        assert math.isfinite(s[key])
    assert math.isnan(LoopStats(0.01).percentiles("exec")["p50"])


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, SimClock(), lambda t: None)
    with pytest.raises(ValueError):
        FixedRateLoop(10.0, SimClock(), lambda t: None, max_catch_up=-1)
