"""The ``jetbridge`` command.

This module owns the dispatcher and the onboard subcommands. Other parts of the project add
their subcommands (``sim``, ``hil``) through the ``jetbridge.commands`` entry-point group
declared in pyproject.toml; onboard never imports them, so a base install on the robot shows
only the commands it can run.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points

ENTRY_POINT_GROUP = "jetbridge.commands"
Register = Callable[[argparse._SubParsersAction], None]

#: The deployed daemons: name → "module:main" taking (config_path) and returning an exit code.
DAEMONS: dict[str, tuple[str, str]] = {
    "mwor": ("onboard.daemons.mwor", "Mecanum base: OpenCR link, odometry + IMU pose, PI trajectory tracking"),
    "quad": ("onboard.daemons.quad", "quadrotor: MAVLink link to the flight controller, takeoff, the command "
             "script in offboard, landing"),
    "sphere": ("onboard.daemons.sphere", "spherical robot: CAN motor controllers and CAN IMU, fuzzy motion and "
               "balance control on a reference path"),
    "lanes": ("onboard.daemons.lanes", "lane detection: camera or video → lane geometry, offset, curvature and "
              "departure warnings per frame"),
    "track": ("onboard.daemons.track", "object tracking: camera or video → the target's box per frame (the reptile "
              "meta-tracker or an OpenCV tracker)"),
}


def _run_daemon(args: argparse.Namespace) -> int:
    module = importlib.import_module(DAEMONS[args.daemon_name][0])
    return int(module.main(args.config, log_format=args.log_format, log_level=args.log_level))


def register_daemon(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge daemon NAME --config FILE``: run one deployed onboard process."""
    parser = subparsers.add_parser(
        "daemon",
        help="run an onboard daemon (as its systemd service does)",
        description="Run one onboard daemon in the foreground until SIGINT/SIGTERM. "
        "The config file (TOML) names every endpoint: a serial path, a MAVLink connection "
        "string or a CAN channel; the same daemon drives hardware or a simulator.",
    )
    names = parser.add_subparsers(dest="daemon_name", metavar="NAME", required=True)
    for name, (_module, summary) in DAEMONS.items():
        sub = names.add_parser(name, help=summary, description=summary)
        sub.add_argument("--config", required=True, metavar="FILE", help="daemon configuration (TOML)")
        sub.add_argument("--log-format", choices=("json", "text"), default="json",
                         help="log line format on stderr (default: json)")
        sub.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING or ERROR (default: INFO)")
        sub.set_defaults(func=_run_daemon)


def _load_plugins(subparsers: argparse._SubParsersAction) -> list[str]:
    """Register every installed subcommand; returns those that failed to load (with why)."""
    problems: list[str] = []
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        try:
            register: Register = ep.load()
        except ImportError as exc:  # an optional part (e.g. sim) is not installed
            problems.append(f"{ep.name}: {exc}")
            continue
        except Exception as exc:  # a broken plugin must not take down every other command
            problems.append(f"{ep.name}: failed to load ({type(exc).__name__}: {exc})")
            continue
        try:
            register(subparsers)
        except Exception as exc:  # nor one whose registration raises
            problems.append(f"{ep.name}: failed to register ({type(exc).__name__}: {exc})")
    return problems


def build_parser() -> argparse.ArgumentParser:
    """The dispatcher with every installed subcommand; unavailable ones are named in the epilog."""
    parser = argparse.ArgumentParser(
        prog="jetbridge",
        description="Onboard software of the jetbridge robots (Mecanum base, quadrotor, spherical "
        "robot) and the hardware-in-the-loop harness that tests it against simulated devices.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    problems = _load_plugins(subparsers)
    if "daemon" not in subparsers.choices:  # running from a source tree without an install
        register_daemon(subparsers)
    if problems:
        parser.epilog = "unavailable in this install: " + "; ".join(problems)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into a reader that stopped early (e.g. `| head`)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so the interpreter's final flush does not fail again
        return 0


if __name__ == "__main__":
    sys.exit(main())
