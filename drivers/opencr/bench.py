"""Bench the OpenCR client's 50 Hz control cycle against a device on a serial path.

``python -m drivers.opencr.bench --port PATH --seconds 10`` runs read_state +
set_body_velocity every cycle and the heartbeat every 100 ms, then prints the round trip per
cycle (p50/p95/p99, ms), the process CPU use (%) and per-transaction statistics.

``python -m drivers.opencr.bench --silent-wait 1`` instead measures the CPU a waiting
transaction costs: reads to a pty nobody answers, with dynamixel-sdk's own ``PortHandler``
(which busy-polls) and with ``BlockingPortHandler``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tty
from dataclasses import dataclass

from dynamixel_sdk import PortHandler

from drivers.opencr import control_table as ct
from drivers.opencr.client import OpenCRClient, TransactionStats, percentile
from drivers.opencr.errors import CommError, DeviceError
from drivers.opencr.port import BlockingPortHandler, StuffingPacketHandler


@dataclass(frozen=True)
class BenchResult:
    """Cycle count, failed cycles, cycle round trips (s) and process CPU use (% of one core)."""

    cycles: int
    errors: int
    p50_s: float
    p95_s: float
    p99_s: float
    max_s: float
    cpu_percent: float
    wall_s: float
    transactions: dict[str, TransactionStats]


def run_bench(
    port: str,
    seconds: float,
    *,
    rate_hz: float = 50.0,
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    response_timeout_s: float = 0.02,
) -> BenchResult:
    """Run the control cycle on ``port`` for ``seconds`` (s) at ``rate_hz`` (Hz); commands ``velocity``."""
    period = 1.0 / rate_hz
    round_trips: list[float] = []
    errors = 0
    with OpenCRClient(port, response_timeout_s=response_timeout_s) as client:
        client.identify()
        wall0, cpu0 = time.monotonic(), time.process_time()
        end = wall0 + seconds
        next_cycle = wall0
        while (now := time.monotonic()) < end:
            start = time.perf_counter()
            try:
                client.read_state()
                client.set_body_velocity(*velocity)
                client.service(now)
            except (CommError, DeviceError):
                errors += 1
            round_trips.append(time.perf_counter() - start)
            next_cycle += period
            delay = next_cycle - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:  # overran by more than a cycle: do not try to catch up
                next_cycle = time.monotonic()
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        client.stop()
        stats = client.stats()
    ordered = sorted(round_trips)
    return BenchResult(
        cycles=len(round_trips),
        errors=errors,
        p50_s=percentile(ordered, 0.50),
        p95_s=percentile(ordered, 0.95),
        p99_s=percentile(ordered, 0.99),
        max_s=ordered[-1] if ordered else float("nan"),
        cpu_percent=100.0 * cpu / wall if wall > 0 else float("nan"),
        wall_s=wall,
        transactions=stats,
    )


def silent_wait_cpu(port_class: type, seconds: float) -> float:
    """Process CPU (% of one core) while READs to a silent pty time out for ``seconds`` (s)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        port: PortHandler = port_class(os.ttyname(slave))
        port.openPort()
        packets = StuffingPacketHandler()
        wall0, cpu0 = time.monotonic(), time.process_time()
        while time.monotonic() - wall0 < seconds:
            packets.readTxRx(port, ct.DEVICE_ID, ct.MWOR_BLOCK_ADDRESS, ct.MWOR_BLOCK_LENGTH)
            os.read(master, 4096)  # drop the request, answer nothing
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        port.closePort()
    finally:
        os.close(master)
        os.close(slave)
    return 100.0 * cpu / wall


def format_result(result: BenchResult) -> str:
    """Human-readable report of a bench run (times in ms)."""
    ms = 1000.0
    lines = [
        f"cycles {result.cycles} in {result.wall_s:.1f} s, failed cycles {result.errors}",
        f"round trip per cycle: p50 {result.p50_s * ms:.3f} ms  p95 {result.p95_s * ms:.3f} ms  "
        f"p99 {result.p99_s * ms:.3f} ms  max {result.max_s * ms:.3f} ms",
        f"process CPU: {result.cpu_percent:.1f} %",
    ]
    for kind, s in sorted(result.transactions.items()):
        lines.append(
            f"  {kind:<11} n={s.count:<6} failed={s.failures:<4} p50 {s.p50_s * ms:.3f} ms  "
            f"p99 {s.p99_s * ms:.3f} ms  max {s.max_s * ms:.3f} ms"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", help="serial device path, e.g. /dev/ttyACM0")
    parser.add_argument("--silent-wait", type=float, metavar="S",
                        help="instead: CPU use of S seconds of reads timing out on a silent pty, SDK vs ours")
    parser.add_argument("--seconds", type=float, default=10.0, help="duration (s)")
    parser.add_argument("--rate", type=float, default=50.0, help="control rate (Hz)")
    parser.add_argument("--vx", type=float, default=0.0, help="commanded vx (m/s)")
    parser.add_argument("--vy", type=float, default=0.0, help="commanded vy (m/s)")
    parser.add_argument("--wz", type=float, default=0.0, help="commanded wz (rad/s)")
    parser.add_argument("--timeout", type=float, default=0.02, help="response timeout (s)")
    args = parser.parse_args(argv)
    if args.silent_wait:
        for port_class in (PortHandler, BlockingPortHandler):
            cpu = silent_wait_cpu(port_class, args.silent_wait)
            print(f"{port_class.__name__:20s} waiting on a silent device: {cpu:5.1f} % of one core")
        return 0
    if not args.port:
        parser.error("--port is required (or --silent-wait)")
    result = run_bench(
        args.port,
        args.seconds,
        rate_hz=args.rate,
        velocity=(args.vx, args.vy, args.wz),
        response_timeout_s=args.timeout,
    )
    print(format_result(result))
    return 0 if result.errors == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
