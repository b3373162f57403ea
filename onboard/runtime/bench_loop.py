"""Wall-clock jitter benchmark of ``FixedRateLoop``.

    python -m onboard.runtime.bench_loop --rate 100 --seconds 10 [--work-ms 1] [--margin-ms 1]
        [--realtime fifo|other] [--priority 50] [--no-mlock] [--json]

Prints start lateness and period error percentiles (ms), overruns, missed ticks, the process
CPU use (% of one core) over the run and the scheduling achieved (``--realtime fifo``: SCHED_FIFO
and mlockall through ``onboard.runtime.realtime``, falling back to SCHED_OTHER when refused).
``--margin-ms 0`` compares against one plain sleep; ``--json`` prints the figures as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from core.clock import WallClock
from onboard.runtime.loop import FixedRateLoop, LoopTick
from onboard.runtime.realtime import RealtimeConfig, apply_realtime


def run_bench(rate: float, seconds: float, work_ms: float = 0.0, margin_ms: float = 1.0,
              realtime: RealtimeConfig | None = None) -> dict[str, Any]:
    """Run an (optionally busy) body at ``rate`` Hz for ``seconds`` s, under ``realtime`` (None:
    scheduling left as it is); return the loop summary + ``cpu_pct`` (+ ``realtime``, the status)."""
    work = work_ms * 1e-3
    status = apply_realtime(realtime) if realtime is not None else None

    def body(tick: LoopTick) -> None:
        if work > 0.0:  # simulated compute: spin for work_ms
            t_end = time.perf_counter() + work
            while time.perf_counter() < t_end:
                pass

    loop = FixedRateLoop(rate, WallClock(margin=margin_ms * 1e-3), body, name="bench")
    cpu0, wall0 = time.process_time(), time.monotonic()
    stats = loop.run(duration=seconds)
    cpu_pct = 100.0 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
    out: dict[str, Any] = {**stats.summary(), "cpu_pct": round(cpu_pct, 2)}
    if status is not None:
        out["realtime"] = status.as_dict()
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0, help="loop rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0, help="run time, s")
    ap.add_argument("--work-ms", type=float, default=0.0, help="busy work per tick, ms")
    ap.add_argument("--margin-ms", type=float, default=1.0, help="WallClock coarse-sleep margin, ms")
    ap.add_argument("--realtime", choices=("fifo", "other"), default=None,
                    help="apply this scheduling first (default: leave it as it is)")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority with --realtime fifo (1..99)")
    ap.add_argument("--no-mlock", action="store_true", help="with --realtime: do not lock memory")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    a = ap.parse_args(argv)
    try:
        realtime = (RealtimeConfig(policy=a.realtime, priority=a.priority, lock_memory=not a.no_mlock)
                    if a.realtime is not None else None)
    except ValueError as exc:
        ap.error(str(exc))
    r = run_bench(a.rate, a.seconds, a.work_ms, a.margin_ms, realtime)
    if a.json:
        print(json.dumps(r))
        return
    print(f"rate {a.rate:g} Hz, {a.seconds:g} s, work {a.work_ms:g} ms, margin {a.margin_ms:g} ms: "
          f"{r['ticks']} ticks, {r['overruns']} overruns, {r['missed']} missed")
    for series, label in (("late", "start lateness"), ("period_err", "|period - T|  "),
                          ("exec", "body time     ")):
        print(f"  {label} ms: p50 {r[f'{series}_p50_ms']:.3f}  p95 {r[f'{series}_p95_ms']:.3f}  "
              f"p99 {r[f'{series}_p99_ms']:.3f}  max {r[f'{series}_max_ms']:.3f}")
    print(f"  process CPU: {r['cpu_pct']:.2f} % of one core")
    if "realtime" in r:
        rt = r["realtime"]
        sched = f"fifo/{rt['priority']}" if rt["policy"] == "fifo" else f"other nice={rt['nice']}"
        print(f"  scheduling: {sched}, memory locked: {rt['memory_locked']}"
              + (f" (fallback: {rt['fallback_reason']})" if rt["fallback_reason"] else ""))


if __name__ == "__main__":
    main()
