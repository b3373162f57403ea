"""Bench the RPLIDAR client: the CPU it costs to read, decode and assemble scans.

``python -m drivers.lidar.bench --port PATH --seconds 30`` opens the LiDAR on ``PATH``, starts scanning
and takes every revolution as a daemon would (``get_scan``), then prints one JSON object: revolutions,
rate (Hz), nodes/s, the process CPU use over the window (% of one core: the reader thread and the
consumer together, ``time.process_time``) and the stream's counters. Run the device in another process
(``python -m sim_backends.lidar``, or the real LiDAR) so that only the driver is measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict

import numpy as np

from drivers.lidar.client import RplidarClient


def run_bench(port: str, seconds: float, *, baudrate: int = 115200, warmup_s: float = 1.0) -> dict[str, object]:
    """Scan for ``warmup_s`` + ``seconds`` (s) and measure the second part; returns the figures."""
    with RplidarClient(port, baudrate=baudrate) as lidar:
        info = lidar.get_info()
        lidar.start_scan()
        t_end_warmup = time.monotonic() + warmup_s
        while time.monotonic() < t_end_warmup:
            lidar.get_scan()
        wall0, cpu0 = time.monotonic(), time.process_time()
        nodes = 0
        rates: list[float] = []
        scans = 0
        while time.monotonic() - wall0 < seconds:
            scan = lidar.get_scan()
            scans += 1
            nodes += len(scan)
            rates.append(scan.rate_hz)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        stats = lidar.stats()
    return {
        "device": {"model": info.model, "firmware": info.firmware, "hardware": info.hardware},
        "seconds": round(wall, 2),
        "revolutions": scans,
        "rate_hz_median": round(float(np.median(rates)), 3) if rates else None,
        "nodes_per_s": round(nodes / wall, 1),
        "cpu_percent": round(100.0 * cpu / wall, 2),
        "cpu_ms_per_revolution": round(1000.0 * cpu / scans, 3) if scans else None,
        "stats": asdict(stats),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.lidar.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--port", required=True, help="serial path of the LiDAR (a pty of the simulated one)")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured window (s)")
    parser.add_argument("--baudrate", type=int, default=115200)
    args = parser.parse_args(argv)
    print(json.dumps(run_bench(args.port, args.seconds, baudrate=args.baudrate), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
