"""``python -m sim_backends.lidar``: a simulated RPLIDAR A1 on a pty, standing (or turning) in an indoor world.

Prints the pty path, writes ``{"lidar": PATH}`` to ``--endpoints`` if given, and runs until SIGINT/SIGTERM
or ``--duration``; then prints the device's counters as JSON. For trying a host against the device
and for measuring a driver's CPU in a process of its own.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path

import pybullet as p

from core.signals import stop_on_signals
from sim_backends.indoor_worlds import WORLDS, build_world
from sim_backends.lidar.device import RplidarDeviceConfig
from sim_backends.lidar.simulated import SimLidarConfig, SimulatedRplidar


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_backends.lidar", description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=sorted(WORLDS), default="office")
    parser.add_argument("--start", type=int, default=0, help="index of the world's start pose")
    parser.add_argument("--rate", type=float, default=10.0, help="revolutions per second (Hz)")
    parser.add_argument("--spin", type=float, default=0.0, help="turn the robot in place at this rate (rad/s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--endpoints", type=Path, help="write {\"lidar\": PATH} here")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    args = parser.parse_args(argv)

    cid = p.connect(p.DIRECT)
    built = build_world(args.world, cid)
    x, y, yaw0 = built.start_poses[args.start]
    t0 = time.monotonic()

    def pose() -> tuple[float, float, float]:
        yaw = yaw0 + args.spin * (time.monotonic() - t0)
        return x, y, math.remainder(yaw, 2 * math.pi)

    cfg = SimLidarConfig(device=RplidarDeviceConfig(scan_rate_hz=args.rate, seed=args.seed), seed=args.seed)
    stop = threading.Event()
    stop_on_signals(stop.set)  # the event is set from a thread, never inside the signal handler
    with SimulatedRplidar(pose, cid, cfg, reflectivity=built.reflectivity) as sim:
        if args.endpoints is not None:
            args.endpoints.write_text(json.dumps({"lidar": sim.serial_path}) + "\n")
        print(sim.serial_path, flush=True)
        stop.wait(args.duration)
        dev = sim.device
        figures = {"nodes_sent": dev.nodes_sent, "revolutions": dev.revolutions, "requests_ok": dev.requests_ok,
                   "garbage_bytes": dev.garbage_bytes, "nodes_skipped": dev.nodes_skipped,
                   "device_cpu_s": round(sim.busy_s, 3), "wall_s": round(time.monotonic() - t0, 3)}
    p.disconnect(cid)
    print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
