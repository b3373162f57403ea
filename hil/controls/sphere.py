"""The spherical robot's negative controls (``python -m hil.controls sphere.NAME --config FILE``).

``zero-commands`` reads the daemon's own configuration (``sphere.toml``: the CAN endpoint, the
path, the outputs), opens the link through the real :mod:`drivers.canmotor` client, brings both
axes up and streams zero velocity to them at 100 Hz, while it writes what a working daemon
writes: health "active" with a "following" phase, ``/sphere/state`` with a position that runs
along the reference path at the reference speed, ``/sphere/cmd`` and, at the path's end, a
"path done" event. On SIGTERM it idles the axes and exits 0. The robot never moves, so a judge
that reads the simulator's record must fail it.

(``wrong-path`` is the real daemon with another path: :meth:`hil.robots.sphere.SphereHarness.control_argv`.)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hil.controls import StopFlag, write_health

CONTROLS = ("zero-commands",)


def zero_commands(argv: list[str]) -> int:
    from core.clock import WallClock
    from onboard.daemons.sphere import SphereConfig, open_client
    from onboard.runtime.config import load_config
    from onboard.runtime.telemetry import TelemetryWriter

    parser = argparse.ArgumentParser(prog="python -m hil.controls sphere.zero-commands")
    parser.add_argument("--config", type=Path, required=True, help="the sphere daemon's TOML configuration")
    args = parser.parse_args(argv)
    config = load_config(args.config, SphereConfig)
    stop = StopFlag()
    health_path = config.output.health
    telemetry = TelemetryWriter(config.output.telemetry) if config.output.telemetry else None
    client, _imu = open_client(config, WallClock())
    try:
        client.bring_up()
        path = config.trajectory.build()
        speed = config.trajectory.speed
        t0 = time.monotonic()
        next_health = 0.0
        done = False
        period = 1.0 / config.control.rate_hz
        deadline = time.monotonic()
        while not stop:
            now = time.monotonic()
            for node in config.can.nodes:
                client.set_velocity(node, 0.0)
            client.service()
            s = min(path.length, speed * (now - t0))
            x, y = path.point_at(s)
            if telemetry is not None:
                telemetry.log("/sphere/state", {"t_path": now - t0, "position": [x, y], "s": s, "cross_track": 0.0})
                telemetry.log("/sphere/cmd", {"t_path": now - t0, "v_ref": speed, "motor_speed": [0.0, 0.0]})
                if s >= path.length and not done:
                    telemetry.log("/sphere/event", {"event": "path done", "s": s, "cross_track_m": 0.0})
            if s >= path.length:
                done = True
            if health_path is not None and now >= next_health:
                phase = "done, holding" if done else f"following the {path.kind} {s:.2f}/{path.length:.2f} m"
                write_health(health_path, "active", phase=phase, path_progress_m=round(s, 3), cross_track_m=0.0,
                             control="zero-commands")
                next_health = now + 0.5
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))
    finally:
        client.close()
        if telemetry is not None:
            telemetry.log("/sphere/event", {"event": "stopped"})
            telemetry.close()
        if health_path is not None:
            write_health(health_path, "finalized", control="zero-commands")
    return 0


def main(name: str, argv: list[str]) -> int:
    """Run control ``name`` with ``argv``; 2 for an unknown one."""
    if name == "zero-commands":
        return zero_commands(argv)
    print(f"unknown sphere control {name!r}; known: {', '.join(CONTROLS)}")
    return 2
