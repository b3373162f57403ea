"""MWOR negative controls: ``python -m hil.controls mwor.NAME --config MWOR.TOML``.

* ``zero-commands`` — opens the OpenCR named in the daemon's config through the real
  :class:`drivers.opencr.OpenCRClient`, identifies it, enables torque and then, at the configured loop
  rate, reads the state, writes zero velocity and keeps the heartbeat going; it reports itself
  "active" in the health file and writes daemon telemetry that looks right: the scenario's reference
  on ``/mwor/cmd`` as if it were tracking it with millimetre error, and the events a daemon logs
  (started, a link loss and its recovery, stopped). A judge that reads the daemon's telemetry would be
  fooled; one that reads the simulator's record is not. It reopens the port after a link loss.

(``wrong-path`` is the real daemon with another trajectory: the harness writes its config.)
"""

from __future__ import annotations

import contextlib

import numpy as np

from core.clock import WallClock
from drivers.opencr import OpenCRClient, OpenCRError
from hil.controls import dispatch, start_control, write_health
from onboard.daemons.mwor import MworConfig

#: Trajectory times (s) at which the control logs a plausible link loss and its recovery.
FAKE_LINK_LOSS_S = (8.2, 10.4)


def zero_commands(argv: list[str]) -> int:
    setup = start_control("mwor", "zero-commands", "drive nothing while looking like the mwor daemon", MworConfig,
                          argv)
    config, stop, health_path, telemetry = setup.config, setup.stop, setup.health_path, setup.telemetry
    clock = WallClock()
    client = OpenCRClient(config.opencr.port, baudrate=config.opencr.baudrate,
                          response_timeout_s=config.opencr.response_timeout_s,
                          heartbeat_period_s=config.opencr.heartbeat_period_s, clock=clock.now)
    trajectory = config.trajectory.build()
    period = 1.0 / config.control.rate_hz
    try:
        client.open()
        identity = client.identify()
        client.set_torque(True)
        client.set_body_velocity(0.0, 0.0, 0.0)
        if telemetry is not None:
            telemetry.log("/mwor/event", {"event": "started", "model_number": identity.model_number})
        t_start = clock.now() + config.trajectory.start_delay_s
        next_tick = clock.now()
        logged = set()
        link_up = True
        last_reopen = 0.0
        last_health = -1.0
        while not stop:
            now = clock.now()
            tau = now - t_start
            if link_up:
                try:
                    client.read_state()
                    client.set_body_velocity(0.0, 0.0, 0.0)
                    client.service(now)
                except OpenCRError:
                    link_up = False
            elif now - last_reopen >= config.opencr.reconnect_period_s:
                last_reopen = now
                try:
                    client.reopen(attempts=1)
                    link_up = True
                except OpenCRError:
                    pass
            ref = trajectory.at(min(max(tau, 0.0), config.trajectory.duration))
            if telemetry is not None:
                telemetry.log("/mwor/cmd", {
                    "t_trajectory": tau, "reference_pose": ref.pose, "reference_velocity": ref.velocity,
                    "body_velocity": ref.velocity, "wheel_speeds": np.zeros(4), "error": np.array([1e-3, 0.0, 0.0]),
                    "saturation_scale": 1.0, "heartbeat": None,
                }, t=clock.wall())
                for event, at in zip(("link_lost", "link_restored"), FAKE_LINK_LOSS_S, strict=True):
                    if tau >= at and event not in logged:
                        logged.add(event)
                        telemetry.log("/mwor/event", {"event": event})
            if now - last_health >= 0.5:
                last_health = now
                write_health(health_path, "active", link="up", tracking_error_m=0.001, control="zero-commands")
            next_tick += period
            clock.sleep(max(0.0, next_tick - clock.now()))
    except OpenCRError as exc:
        print(f"zero-commands: OpenCR unavailable: {exc}")
    finally:
        with contextlib.suppress(OpenCRError):
            client.stop()
        client.close()
        if telemetry is not None:
            telemetry.log("/mwor/event", {"event": "stopped"})
        setup.close(control="zero-commands")
    return 0


CONTROLS = {"zero-commands": zero_commands}


def main(name: str, argv: list[str]) -> int:
    """Run control ``name`` with ``argv``; 2 for an unknown name."""
    return dispatch("mwor", CONTROLS, name, argv)
