"""Wall-clock jitter benchmark of ``FixedRateLoop``.

    python -m onboard.runtime.bench_loop --rate 100 --seconds 10 [--work-ms 1] [--margin-ms 1]

Prints start lateness and period error percentiles (ms), overruns, missed ticks and the process
CPU use (% of one core) over the run. ``--margin-ms 0`` compares against one plain sleep.
"""

from __future__ import annotations

import argparse
import time

from core.clock import WallClock
from onboard.runtime.loop import FixedRateLoop, LoopTick


def run_bench(rate: float, seconds: float, work_ms: float = 0.0, margin_ms: float = 1.0) -> dict[str, float]:
    """Run an (optionally busy) body at ``rate`` Hz for ``seconds`` s; return summary + cpu_pct."""
    work = work_ms * 1e-3

    def body(tick: LoopTick) -> None:
        if work > 0.0:  # simulated compute: spin for work_ms
            t_end = time.perf_counter() + work
            while time.perf_counter() < t_end:
                pass

    loop = FixedRateLoop(rate, WallClock(margin=margin_ms * 1e-3), body, name="bench")
    cpu0, wall0 = time.process_time(), time.monotonic()
    stats = loop.run(duration=seconds)
    cpu_pct = 100.0 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
    return {**stats.summary(), "cpu_pct": round(cpu_pct, 2)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0, help="loop rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0, help="run time, s")
    ap.add_argument("--work-ms", type=float, default=0.0, help="busy work per tick, ms")
    ap.add_argument("--margin-ms", type=float, default=1.0, help="WallClock coarse-sleep margin, ms")
    a = ap.parse_args(argv)
    r = run_bench(a.rate, a.seconds, a.work_ms, a.margin_ms)
    print(f"rate {a.rate:g} Hz, {a.seconds:g} s, work {a.work_ms:g} ms, margin {a.margin_ms:g} ms: "
          f"{r['ticks']} ticks, {r['overruns']} overruns, {r['missed']} missed")
    for series, label in (("late", "start lateness"), ("period_err", "|period - T|  "),
                          ("exec", "body time     ")):
        print(f"  {label} ms: p50 {r[f'{series}_p50_ms']:.3f}  p95 {r[f'{series}_p95_ms']:.3f}  "
              f"p99 {r[f'{series}_p99_ms']:.3f}  max {r[f'{series}_max_ms']:.3f}")
    print(f"  process CPU: {r['cpu_pct']:.2f} % of one core")


if __name__ == "__main__":
    main()
