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
from pathlib import Path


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
