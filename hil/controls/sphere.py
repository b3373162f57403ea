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

import time

from hil.controls import dispatch, start_control, write_health


def zero_commands(argv: list[str]) -> int:
    from core.clock import WallClock
    from onboard.daemons.sphere import SphereConfig, open_client

    setup = start_control("sphere", "zero-commands", "drive nothing while looking like the sphere daemon",
                          SphereConfig, argv)
    config, stop, health_path, telemetry = setup.config, setup.stop, setup.health_path, setup.telemetry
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
        setup.close(control="zero-commands")
    return 0


CONTROLS = {"zero-commands": zero_commands}


def main(name: str, argv: list[str]) -> int:
    """Run control ``name`` with ``argv``; 2 for an unknown one."""
    return dispatch("sphere", CONTROLS, name, argv)
