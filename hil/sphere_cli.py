"""``jetbridge hil sphere``: the spherical robot's HIL scenarios, each cell through the one engine
(:func:`hil.engine.run_cell` with :class:`hil.robots.sphere.SphereHarness`).

Also runnable as ``python -m hil.sphere_cli --scenario …``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from faults.catalogue import robot_faults
from hil.robots.sphere import SCENARIOS

#: Every scenario, in the order ``all`` runs them.
ALL = tuple(SCENARIOS)
FAULTS = ("none", *robot_faults("sphere"))


def _run_sphere(args: argparse.Namespace) -> int:
    from hil.cli_common import results_folder, run_cells, stop_processes_on_signals
    from hil.engine import load_harness, run_cell

    out = results_folder(args.out, "sphere-")
    stop_processes_on_signals()
    harness = load_harness("sphere")
    scenarios = list(ALL) if "all" in args.scenario else args.scenario
    params = {"speed_mps": args.speed, "heading_offset_deg": args.heading_offset}
    if args.length is not None:
        params["length_m"] = args.length
    specs = [harness.cell_spec(scenario, args.fault, args.seed, params, control=args.control)
             for scenario in scenarios]
    return run_cells(out, specs, lambda folder, spec: run_cell(folder, spec, harness=harness),
                     "jetbridge HIL: spherical robot")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``jetbridge hil sphere``."""
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="results folder (default hil-results/sphere-<timestamp>)")
    parser.add_argument("--scenario", nargs="+", default=["line-centre-motion"], choices=(*ALL, "all"),
                        help="scenarios to run, in order ('all': every one)")
    parser.add_argument("--length", type=float, metavar="M",
                        help="path length along x (m; default each scenario's: 6 m lines, 7 m sine)")
    parser.add_argument("--speed", type=float, default=0.3, metavar="M/S", help="the ball's reference speed")
    parser.add_argument("--heading-offset", type=float, default=5.0, metavar="DEG",
                        help="the car's heading at start relative to the path (deg, default 5)")
    parser.add_argument("--fault", default="none", choices=FAULTS, help="a catalogue fault (faults/catalogue.py)")
    parser.add_argument("--seed", type=int, default=0, help="the fault's random seed")
    parser.add_argument("--control", default="none", choices=("none", "idle", "zero-commands", "wrong-path"),
                        help="a negative control in place of the daemon (it must fail the cell)")
    parser.set_defaults(func=_run_sphere)


def register_sphere(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sphere`` to the ``jetbridge hil`` commands."""
    parser = subparsers.add_parser(
        "sphere", help="spherical robot scenarios: straight lines with and without the motion controller, the fan "
        "on a curve with balance control, the stream-loss watchdog",
        description="Start `jetbridge sim sphere` and the sphere daemon as two processes per scenario (CAN through "
        "a simulated USB-CAN adapter on a pty) and judge each from the simulator's record only: progress along "
        "the path (arc length the ball's true centre reached), trajectory error (RMS, max; it must grow without "
        "the motion controller and stay bounded with it), fan tilt, bus load, the period error of the velocity "
        "frames as the controllers received them, and the time from stream loss to the watchdog's disarm. "
        "Writes report.html, report.md, results.json and junit.xml; exits 1 on a failure.")
    add_arguments(parser)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.sphere_cli [options]``: the same as ``jetbridge hil sphere``."""
    parser = argparse.ArgumentParser(prog="jetbridge hil sphere", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
