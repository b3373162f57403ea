"""Benchmark: how late a pty hands a real-time writer's bytes to a real-time reader, with a simulator-like
SCHED_FIFO process busy beside them and the perception-like load, with the kernel's pty workers as
they are and raised above the load (``hil.cpu_layout``).

    python -m hil.bench_pty [--seconds 8] [--burst-ms 3] [--gap-ms 1]

A writer under SCHED_FIFO 50 (the daemon) writes its monotonic clock into a raw pty every 10 ms; a
reader under SCHED_FIFO 45 (the wire tap) reads the other side and prints the latency (read time −
written time) p50/p95/p99/max in ms. Beside them run two SCHED_BATCH nice-10 processes that never
sleep (the perception load) and one SCHED_FIFO 40 process busy ``--burst-ms`` then asleep
``--gap-ms`` (the simulator's physics steps). Layouts: ``ordinary-workers`` (the kernel's unbound
workers under their own policy) and ``workers-fifo-1`` (raised for the run, as a HIL cell does;
needs root, skipped otherwise).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pty
import select
import struct
import sys
import time
import tty
from collections.abc import Iterator

from hil.cpu_layout import KERNEL_WORKER_PRIORITY, claim_kernel_workers

PERIOD_S = 0.01


def _spin(policy: int, priority: int, nice: int, burst_s: float, gap_s: float) -> None:
    os.sched_setscheduler(0, policy, os.sched_param(priority))
    if nice:
        os.nice(nice)
    while True:
        t0 = time.monotonic()
        while time.monotonic() - t0 < burst_s:
            pass
        if gap_s > 0:
            time.sleep(gap_s)


def _fork(target: object, *args: object) -> int:
    pid = os.fork()
    if pid == 0:
        try:
            target(*args)  # type: ignore[operator]
        finally:
            os._exit(0)
    return pid


@contextlib.contextmanager
def _workers_raised() -> Iterator[None]:
    held = claim_kernel_workers()
    try:
        if not held.raised:
            raise OSError(held.note)
        yield
    finally:
        held.release()


def _writer(slave: int, seconds: float) -> None:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    t_next = time.monotonic() + PERIOD_S
    end = t_next + seconds
    while t_next < end:
        time.sleep(max(0.0, t_next - time.monotonic()))
        os.write(slave, struct.pack("<q", time.monotonic_ns()))
        t_next += PERIOD_S


def measure(seconds: float, burst_s: float, gap_s: float) -> list[float]:
    """Latencies (ms) of one run."""
    children = [_fork(_spin, os.SCHED_BATCH, 0, 10, 1.0, 0.0) for _ in range(2)]
    children.append(_fork(_spin, os.SCHED_FIFO, 40, 0, burst_s, gap_s))
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    latencies: list[float] = []
    try:
        writer = _fork(_writer, slave, seconds)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(45))
        buffer = b""
        end = time.monotonic() + seconds + 0.5
        while time.monotonic() < end:
            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                now = time.monotonic_ns()
                buffer += os.read(master, 4096)
                while len(buffer) >= 8:
                    (sent,) = struct.unpack("<q", buffer[:8])
                    buffer = buffer[8:]
                    latencies.append((now - sent) / 1e6)
        os.waitpid(writer, 0)
    finally:
        os.sched_setscheduler(0, before[0], before[1])
        for pid in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        os.close(master)
        os.close(slave)
    return latencies


def _quantile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.bench_pty", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each layout's run (default 8 s)")
    parser.add_argument("--burst-ms", type=float, default=3.0, help="the busy process's run time (default 3 ms)")
    parser.add_argument("--gap-ms", type=float, default=1.0, help="its sleep between bursts (default 1 ms)")
    args = parser.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(45))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        print(f"SCHED_FIFO refused ({exc}): this benchmark needs it", file=sys.stderr)
        return 2
    burst, gap = args.burst_ms / 1e3, args.gap_ms / 1e3
    print(f"pty latency, writer every {PERIOD_S * 1e3:.0f} ms for {args.seconds:g} s, SCHED_FIFO process busy "
          f"{args.burst_ms:g} ms / asleep {args.gap_ms:g} ms, 2 SCHED_BATCH burners, {len(cpus)} CPUs")
    for name, raised in (("ordinary-workers", False), (f"workers-fifo-{KERNEL_WORKER_PRIORITY}", True)):
        try:
            with _workers_raised() if raised else contextlib.nullcontext():
                values = sorted(measure(args.seconds, burst, gap))
        except OSError as exc:
            print(f"  {name:20s} skipped: {exc}")
            continue
        if not values:
            print(f"  {name:20s} no bytes arrived")
            continue
        print(f"  {name:20s} n={len(values):4d}  p50 {_quantile(values, 0.5):6.3f}  p95 {_quantile(values, 0.95):6.3f}"
              f"  p99 {_quantile(values, 0.99):6.3f}  max {values[-1]:6.3f} ms", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
