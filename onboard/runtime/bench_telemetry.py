"""``python -m onboard.runtime.bench_telemetry``: cost and loss bound of the MCAP telemetry log.

Prints the time to write and to read one small state record (µs), the bytes per record, and
what a writer killed with SIGKILL loses: a child process logs at ``--rate`` Hz and is killed
after ``--kill-after`` s; the records it had logged but the file lacks are the loss (s).
``--child PATH`` is that writer (it prints "index wall_time" for every record it logged).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from core.clock import WallClock
from onboard.runtime.loop import FixedRateLoop, LoopTick
from onboard.runtime.telemetry import TelemetryRecord, TelemetryWriter, read_telemetry

STATE = {"wheel_position": [0.1, 0.2, 0.3, 0.4], "wheel_velocity": [1.0, 1.1, 1.2, 1.3],
         "pose": [0.5, -0.2, 0.7], "battery_voltage": 12.0}


def child(path: str, rate_hz: float) -> None:
    """Log a record at ``rate_hz`` until killed; print each record's index and wall time."""
    writer = TelemetryWriter(path, flush_interval=0.5)
    out = sys.stdout

    def body(tick: LoopTick) -> None:
        t = time.time()
        writer.log("/mwor/state", {"k": tick.index, "pose": [0.0, 1.0, 2.0]}, t=t)
        out.write(f"{tick.index} {t!r}\n")
        out.flush()

    FixedRateLoop(rate_hz, WallClock(), body).run()


def kill_loss(path: Path, rate_hz: float = 200.0, kill_after: float = 1.6,
              ) -> tuple[dict[int, float], list[TelemetryRecord], float]:
    """Run the child writer, SIGKILL it after ``kill_after`` s; returns (logged index → wall time,
    the records found in the file, the kill's wall time)."""
    proc = subprocess.Popen([sys.executable, "-m", "onboard.runtime.bench_telemetry", "--child", str(path),
                             "--rate", str(rate_hz)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the child is logging
        time.sleep(kill_after)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        rest = proc.stdout.read()
    finally:
        proc.kill()
        proc.wait(timeout=10)
    logged = {int(k): float(t) for k, t in (line.split() for line in (first + rest).splitlines())}
    return logged, list(read_telemetry(path)), t_kill


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=20_000, help="records for the write/read timing")
    parser.add_argument("--rate", type=float, default=200.0, help="the killed writer's rate (Hz)")
    parser.add_argument("--kill-after", type=float, default=1.6, help="seconds before the SIGKILL")
    parser.add_argument("--child", metavar="PATH", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.rate)
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with TelemetryWriter(path) as writer:
            t0 = time.perf_counter()
            for k in range(args.records):
                writer.log("/mwor/state", {"k": k, **STATE})
            write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        n = sum(1 for _ in read_telemetry(path))
        read_s = time.perf_counter() - t0
        size = os.path.getsize(path)
        logged, records, t_kill = kill_loss(Path(tmp) / "killed.mcap", args.rate, args.kill_after)
    found = [r.payload["k"] for r in records]
    last_found = max(found) if found else -1
    lost_s = t_kill - logged[last_found] if found else float("nan")
    print(f"write {1e6 * write_s / args.records:.1f} µs/record, read {1e6 * read_s / n:.1f} µs/record, "
          f"{size / n:.0f} bytes/record ({n} records)")
    print(f"SIGKILL at {args.rate:g} Hz after {args.kill_after:g} s: {len(logged)} logged, {len(found)} in the file, "
          f"the last {lost_s:.3f} s lost (bound 1 s)")


if __name__ == "__main__":
    main()
