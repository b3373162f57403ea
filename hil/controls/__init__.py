"""Negative controls: stand-ins for a daemon that a correct judge must fail.

``python -m hil.controls idle --health FILE`` is the generic one: it reports itself "active" in the
health file (as a working daemon would) and does nothing else until SIGTERM, exit 0. A robot's own
controls live in ``hil.controls.<robot>`` and run as ``python -m hil.controls <robot>.<name> ARGS``
(each module has ``main(name, argv) -> int``); the harness's ``control_argv`` builds the command.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.runtime.config import load_config
from onboard.runtime.telemetry import TelemetryWriter


def write_health(path: Path, state: str = "active", **fields: object) -> None:
    """A health document like a daemon's (tmp + rename)."""
    doc = {"state": state, "time": round(time.time(), 3), "pid": os.getpid(), **fields}
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)


class StopFlag:
    """Set by SIGTERM/SIGINT; ``while not stop: ...``."""

    def __init__(self) -> None:
        self.stopped = False
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGINT, self._stop)

    def _stop(self, *_: object) -> None:
        self.stopped = True

    def __bool__(self) -> bool:
        return self.stopped


@dataclass
class ControlSetup:
    """What every robot control starts from: the daemon's own configuration, the stop flag, its
    health file and telemetry log (the paths of the configuration's ``output`` table)."""

    config: Any
    stop: StopFlag
    health_path: Path
    telemetry: TelemetryWriter | None

    def close(self, **final_health: object) -> None:
        """Close the telemetry log and write the final health ("finalized")."""
        if self.telemetry is not None:
            self.telemetry.close()
        write_health(self.health_path, "finalized", **final_health)


def start_control(robot: str, name: str, description: str, config_type: type[Any],
                  argv: list[str]) -> ControlSetup:
    """Parse ``--config FILE`` (the robot daemon's TOML), load it as ``config_type`` and open the
    outputs it names; the health file defaults to ``health.json`` beside the configuration."""
    parser = argparse.ArgumentParser(prog=f"python -m hil.controls {robot}.{name}", description=description)
    parser.add_argument("--config", type=Path, required=True, help=f"the {robot} daemon's TOML configuration")
    args = parser.parse_args(argv)
    config = load_config(args.config, config_type)
    stop = StopFlag()
    health_path = config.output.health or args.config.with_name("health.json")
    telemetry = TelemetryWriter(config.output.telemetry) if config.output.telemetry else None
    return ControlSetup(config, stop, health_path, telemetry)


def dispatch(robot: str, controls: Mapping[str, Callable[[list[str]], int]], name: str, argv: list[str]) -> int:
    """Run ``controls[name](argv)``; 2 (with the known names) for an unknown one."""
    control = controls.get(name)
    if control is None:
        print(f"unknown {robot} control {name!r}; known: {', '.join(controls)}", file=sys.stderr)
        return 2
    return int(control(argv))


def idle(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.controls idle",
                                     description="report 'active' and do nothing until SIGTERM")
    parser.add_argument("--health", type=Path, required=True)
    args = parser.parse_args(argv)
    stop = StopFlag()
    while not stop:
        write_health(args.health, "active", control="idle")
        time.sleep(0.5)
    write_health(args.health, "finalized", control="idle")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: python -m hil.controls idle|ROBOT.NAME ARGS", file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    if name == "idle":
        return idle(rest)
    robot, _, control = name.partition(".")
    module = importlib.import_module(f"hil.controls.{robot}")
    return int(module.main(control, rest))
