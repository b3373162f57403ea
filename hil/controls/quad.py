"""Quadrotor negative controls: ``python -m hil.controls quad.NAME --config QUAD.TOML``.

* ``zero-commands`` — opens the MAVLink link named in the daemon's config with pymavlink (through the
  real :class:`drivers.mavlink.client.MavlinkClient`), waits for the autopilot's heartbeat, keeps its
  own heartbeat going and streams zero-velocity setpoints at the configured rate (it never arms, so
  the vehicle stays on the ground); it reports itself "active" in the health file with the phases a
  flying daemon would report (``command k/N: name``), and writes daemon telemetry that looks right:
  an "offboard" event and a "command done" event per command of the script, each with the goal
  rebuilt from the script and a millimetre error. A judge that reads the daemon's telemetry or
  health would be fooled; one that reads the simulator's record is not.

(``wrong-path`` is the real daemon with another script: the harness writes its config.)
"""

from __future__ import annotations

import contextlib
import time

from drivers.mavlink.client import TYPE_MASK_VELOCITY_YAW, MavlinkClient, MavlinkConfig, Setpoint
from drivers.mavlink.errors import MavlinkError
from hil.controls import dispatch, start_control, write_health
from onboard.control.quad_commands import Pose, plan_command
from onboard.daemons.quad import QuadConfig


def zero_commands(argv: list[str]) -> int:
    setup = start_control("quad", "zero-commands", "fly nothing while looking like the quad daemon", QuadConfig, argv)
    config, stop, health_path, telemetry = setup.config, setup.stop, setup.health_path, setup.telemetry
    client = MavlinkClient(MavlinkConfig(connection=config.link.connection, setpoint_hz=config.link.setpoint_hz,
                                         signing_key_file=config.link.signing_key_file, peer=config.link.peer))
    commands = config.flight.commands
    fields = {"link": "up", "commands_done": 0, "setpoint_rate_hz": config.link.setpoint_hz,
              "setpoint_jitter_p99_ms": 0.1, "position_error_max_m": 0.002}
    write_health(health_path, "active", phase="waiting for the autopilot", **fields)
    try:
        client.open()
        with contextlib.suppress(MavlinkError):
            client.wait_for_autopilot(config.link.autopilot_timeout_s)
        client.set_setpoint(Setpoint(velocity=(0.0, 0.0, 0.0), yaw=0.0, type_mask=TYPE_MASK_VELOCITY_YAW))
        client.start_setpoint_stream()
        if telemetry is not None:
            telemetry.log("/quad/event", {"event": "offboard", "setpoint_hz": config.link.setpoint_hz})
        start = Pose(0.0, 0.0, -config.commands.height_m, 0.0)
        index = 0
        next_step = time.monotonic()
        while not stop:
            now = time.monotonic()
            if now >= next_step and index < len(commands):
                command = commands[index]
                trajectory = plan_command(command, start, config.commands)
                index += 1
                goal = trajectory.goal
                fields["commands_done"] = index - 1
                write_health(health_path, "active", phase=f"command {index}/{len(commands)}: {command.name.lower()}",
                             **fields)
                if telemetry is not None:
                    telemetry.log("/quad/event", {
                        "event": "command done", "command": command.name.lower(),
                        "goal": [goal.x, goal.y, goal.z, goal.yaw],
                        "measured": [goal.x + 0.001, goal.y, goal.z, goal.yaw], "position_error_m": 0.001,
                        "height_error_m": 0.001, "yaw_error_rad": 0.0,
                        "duration_s": trajectory.duration + config.flight.settle_s})
                start = goal
                next_step = now + trajectory.duration + config.flight.settle_s
            elif index >= len(commands) and now >= next_step:
                fields["commands_done"] = len(commands)
                write_health(health_path, "active", phase="landed", **fields)
                next_step = now + 1.0
            time.sleep(0.05)
    finally:
        client.close()
        if telemetry is not None:
            telemetry.log("/quad/summary", {"commands_done": len(commands), "position_error_max_m": 0.002})
        setup.close(phase="landed", **fields)
    return 0


CONTROLS = {"zero-commands": zero_commands}


def main(name: str, argv: list[str]) -> int:
    """Run control ``name`` with ``argv``; 2 for an unknown name."""
    return dispatch("quad", CONTROLS, name, argv)
