"""``jetbridge hil``: the hardware-in-the-loop harness.

Also runnable as ``python -m hil.cli COMMAND …``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.matrix import Matrix

if importlib.util.find_spec("pybullet") is None:  # every cell starts a simulator: the `sim` extra
    raise ImportError("the HIL harness needs the 'sim' extra (pip install 'jetbridge[sim]')")

EXIT_USAGE = 2


class RunInterrupted(KeyboardInterrupt):
    """The runner received SIGINT or SIGTERM."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt_on_signals() -> None:
    """SIGINT/SIGTERM raise RunInterrupted in the main thread, once; later signals are ignored so the
    teardown that follows (bounded: a grace period, then SIGKILL) is not cut short."""

    def _handler(signum: int, _frame: FrameType | None) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        raise RunInterrupted(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)


def _list(matrix: Matrix) -> None:
    print(f"matrix {matrix.name}: {len(matrix.cells)} cells ({matrix.source})")
    if matrix.description:
        print(f"  {matrix.description}")
    for cell in matrix.cells:
        criteria = ", ".join(f"{c.figure} {c.op} {c.limit:g}" for c in cell.criteria)
        params = ", ".join(f"{k}={v}" for k, v in cell.params.items())
        print(f"  {cell.name:44s} {cell.robot:7s} {cell.scenario:22s} {cell.fault:22s} seed {cell.seed:<3d} "
              f"timeout {cell.timeout_s:g} s" + (f"  [{params}]" if params else "")
              + (f"  criteria: {criteria}" if criteria else ""))


def _run_mwor(args: argparse.Namespace) -> int:
    from hil.cli_common import results_folder, run_cells, stop_processes_on_signals
    from hil.engine import CellSpecError, load_harness, run_cell

    out = results_folder(args.out, "mwor-")
    stop_processes_on_signals()
    try:
        spec = load_harness("mwor").cell_spec(args.trajectory.replace("_", "-"), params={
            "duration_s": args.duration, "rate_hz": args.rate, "heading": args.heading})
    except CellSpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return run_cells(out, [spec], run_cell, "jetbridge HIL run")


_MWOR_DEFAULTS = {"duration": 30.0, "rate": 50.0, "trajectory": "figure_eight", "heading": "tangent"}


def _run(args: argparse.Namespace) -> int:
    if any(getattr(args, key) is not None for key in _MWOR_DEFAULTS):
        # the single MWOR cell's options, kept on `hil run` for existing scripts: `hil mwor`
        for key, default in _MWOR_DEFAULTS.items():
            if getattr(args, key) is None:
                setattr(args, key, default)
        return _run_mwor(args)
    from hil.executors import DaskExecutor, LocalExecutor, become_subreaper, kill_descendants
    from hil.matrix import MatrixError, load_matrix
    from hil.runner import run_matrix

    try:
        matrix = load_matrix(args.matrix)
    except MatrixError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    selected = matrix.select(args.only or [])
    if not selected.cells:
        print(f"error: no cell of matrix {matrix.name!r} matches {', '.join(args.only)} "
              f"(see `jetbridge hil run --matrix {args.matrix} --list`)", file=sys.stderr)
        return EXIT_USAGE
    if args.list:
        _list(selected)
        return 0
    if args.jobs is not None and args.jobs < 1:
        print(f"error: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return EXIT_USAGE
    if args.resume is not None and not args.resume.is_dir():
        print(f"error: --resume {args.resume}: no such run folder", file=sys.stderr)
        return EXIT_USAGE
    if args.daemon_command is not None:
        from hil.engine import DAEMON_COMMAND_ENV

        command = args.daemon_command.expanduser().resolve()
        if args.cluster:
            print("error: --daemon-command names an executable of this machine; it cannot go with --cluster",
                  file=sys.stderr)
            return EXIT_USAGE
        if not (command.is_file() and os.access(command, os.X_OK)):
            print(f"error: --daemon-command {args.daemon_command}: not an executable file", file=sys.stderr)
            return EXIT_USAGE
        os.environ[DAEMON_COMMAND_ENV] = str(command)  # the cells' worker processes inherit it
        print(f"daemons from {command}", flush=True)
    cores = len(os.sched_getaffinity(0))
    if not args.cluster and (args.jobs or 1) * 2 > cores:
        print(f"warning: --jobs {args.jobs} on {cores} cores: each cell keeps a simulator and a daemon busy, so "
              "their loops may be descheduled and timing figures (tracking error, reaction times) suffer; "
              f"--jobs {max(1, cores // 2)} keeps them honest", file=sys.stderr)
    out = args.out or args.resume or Path("hil-results") / time.strftime("%Y%m%d-%H%M%S")
    become_subreaper()
    _interrupt_on_signals()
    try:
        executor = DaskExecutor(args.cluster, jobs=args.jobs) if args.cluster else LocalExecutor(args.jobs or 1)
    except (RuntimeError, OSError, TimeoutError) as exc:
        print(f"error: --cluster {args.cluster}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"HIL matrix {matrix.name}: {len(selected.cells)} cells → {out} ({executor.description})", flush=True)
    try:
        run = run_matrix(matrix, out, only=args.only or (), resume_dir=args.resume, executor=executor)
    except RunInterrupted as exc:
        kill_descendants()
        print(f"interrupted ({exc}): running cells stopped; finished cells and reports in {out}; "
              f"continue with --resume {out}", file=sys.stderr)
        return 128 + exc.signum
    finally:
        executor.shutdown()
    kill_descendants()
    passed = sum(r.result.passed for r in run.records)
    print(f"{'PASSED' if run.passed else 'FAILED'}: {passed}/{len(run.records)} cells passed in "
          f"{run.meta['wall_s']:.0f} s; report {run.reports['html']}, JUnit {run.reports['junit']}")
    for record in run.records:
        if not record.result.passed:
            print(f"  FAIL {record.cell.name}: {'; '.join(record.result.failures())[:400]}")
    return run.exit_code


def _compare(args: argparse.Namespace) -> int:
    from hil.matrix_report import compare_runs, format_comparison, load_results

    try:
        a, b = load_results(args.a), load_results(args.b)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    comparison = compare_runs(a, b)
    print(format_comparison(comparison, str(args.a), str(args.b), all_figures=args.all_figures))
    return 1 if comparison.regressions else 0


def _run_quad(args: argparse.Namespace) -> int:
    from hil.cli_common import results_folder, run_cells, stop_processes_on_signals
    from hil.engine import CellSpecError, load_harness, run_cell

    harness = load_harness("quad")
    try:
        specs = [harness.cell_spec(scenario, args.fault, params={
            "vehicle": args.vehicle, "world": args.world, "speed_mps": args.speed}, control=args.control)
            for scenario in args.scenario]
    except CellSpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out = results_folder(args.out, "quad-")
    stop_processes_on_signals()
    return run_cells(out, specs, run_cell, "jetbridge HIL: quadrotor")


RUN_DESCRIPTION = """\
Run a HIL matrix: every cell (robot × scenario × fault × seed) starts the simulator and the daemon
as two processes exactly as deployed, in its own worker process, and is judged from the
simulator's ground truth against the cell's criteria. Writes into --out: one folder per cell (logs,
telemetry, plots, cell.json), results.json (every figure), junit.xml, report.html (self-contained)
and report.md. A progress bar on stderr shows cells done, passed, failed and the time left.

A cell that runs past its timeout_s is killed with its whole process tree and fails; SIGINT or
SIGTERM stops every running cell the same way and keeps the finished ones, so --resume can
continue the run. Exit code: 0 all cells passed, 1 a cell failed, 2 a bad matrix or usage,
128+N on signal N."""

RUN_EPILOG = """\
matrices: quick (CI-sized: all three robots, a few minutes) and full (every robot × scenario ×
fault, several seeds) ship with the project; FILE is your own TOML matrix (format: hil/matrix.py).

examples:
  jetbridge hil run                                  quick matrix → hil-results/<timestamp>/
  jetbridge hil run --matrix full --jobs 2 --out hil-results/full
  jetbridge hil run --matrix full --only 'sphere-*' --only '*-s0'
  jetbridge hil run --resume hil-results/full        finish an interrupted run
  jetbridge hil run --matrix full --cluster tcp://scheduler:8786   cells on a Dask cluster
  jetbridge hil compare hil-results/a hil-results/b  what changed between two runs"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "hil", help="hardware-in-the-loop runs against simulated devices",
        description="Hardware-in-the-loop harness: starts simulator and daemon processes exactly as "
        "deployed, judges them from the simulator's ground truth and writes reports.")
    sub = parser.add_subparsers(dest="hil_command", metavar="COMMAND", required=True)
    run = sub.add_parser("run", help="run a HIL matrix (default: quick) and write its reports",
                         description=RUN_DESCRIPTION, epilog=RUN_EPILOG,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("--matrix", default="quick", metavar="quick|full|FILE",
                     help="the matrix: a shipped one by name or a TOML file (default: quick)")
    run.add_argument("--jobs", "-j", type=int, metavar="N",
                     help="cells run at the same time (default 1; with --cluster: the cluster's worker threads). "
                     "Each cell is two busy processes: more jobs than cores / 2 slows the simulators")
    run.add_argument("--only", action="append", metavar="PATTERN",
                     help="run only cells whose name matches this shell pattern (e.g. 'quad-*'); repeatable")
    run.add_argument("--resume", type=Path, metavar="DIR",
                     help="an earlier run's folder: reuse its finished cells, run the rest (into DIR unless "
                     "--out names another folder)")
    run.add_argument("--out", type=Path, metavar="DIR", help="results folder (default hil-results/<timestamp>)")
    run.add_argument("--cluster", metavar="ADDRESS",
                     help="run the cells on the Dask distributed scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786); "
                     "each cell's folder is copied back here. Needs the 'cluster' extra")
    run.add_argument("--daemon-command", type=Path, metavar="JETBRIDGE",
                     help="run the daemons with this jetbridge executable instead of this install's (e.g. the "
                     "robot's base install, /opt/robot-venv/bin/jetbridge); the simulators and judges stay here")
    run.add_argument("--list", action="store_true", help="list the matrix's (selected) cells and exit")
    legacy = run.add_argument_group("single MWOR cell (as `jetbridge hil mwor`; any of these runs that instead of "
                                    "a matrix)")
    _mwor_arguments(legacy, defaults=False)
    run.set_defaults(func=_run)

    mwor = sub.add_parser(
        "mwor", help="one MWOR tracking cell: a trajectory, judged against the simulator's ground truth",
        description="Start `jetbridge sim mwor` and `jetbridge daemon mwor` as two processes, track a "
        "reference trajectory, judge it from the simulator's ground truth (RMS and max error) and "
        "write report.html, report.md, results.json and junit.xml. Exits 1 when a criterion fails.")
    mwor.add_argument("--out", type=Path, metavar="DIR", help="results folder (default hil-results/mwor-<timestamp>)")
    _mwor_arguments(mwor, defaults=True)
    mwor.set_defaults(func=_run_mwor)

    compare = sub.add_parser(
        "compare", help="compare two HIL runs: pass/fail changes and figure deltas",
        description="Compare two runs (their results.json files or run folders): per cell its verdict in A and "
        "B and the change, then its judged figures with their values in A and B and the difference. Exit code "
        "1 when a cell that passed in A fails in B, 2 when a file cannot be read, else 0.")
    compare.add_argument("a", type=Path, metavar="A", help="the reference run: results.json or its folder")
    compare.add_argument("b", type=Path, metavar="B", help="the run to check against A")
    compare.add_argument("--all-figures", action="store_true", help="also list figures without a criterion")
    compare.set_defaults(func=_compare)

    quad = sub.add_parser(
        "quad", help="quadrotor scenarios: square, offboard-loss failsafe, unsigned commands, takeoff/land",
        description="Start `jetbridge sim quad` and `jetbridge daemon quad` as two processes per scenario (the "
        "one cell engine) and judge each from the simulator's record: square (each command's rebuilt goal reached, "
        "progress along the path, the setpoint stream at the autopilot), failsafe (daemon killed in flight: the "
        "autopilot must leave OFFBOARD within COM_OF_LOSS_T + 0.3 s and land), unsigned (unsigned arm, takeoff, "
        "mode change and setpoints refused by the signed autopilot, the same signed fly), takeoff-land. Writes "
        "report.html, report.md, results.json and junit.xml; exits 1 on a failure.")
    quad.add_argument("--out", type=Path, metavar="DIR", help="results folder (default hil-results/quad-<timestamp>)")
    quad.add_argument("--scenario", nargs="+", default=["square"],
                      choices=("square", "failsafe", "unsigned", "takeoff-land"), help="scenarios to run, in order")
    quad.add_argument("--vehicle", choices=("pybullet", "point-mass"), default="pybullet")
    quad.add_argument("--world", default="room", help="room, office or maze (default room)")
    quad.add_argument("--speed", type=float, default=0.5, metavar="M/S", help="cruise speed of the 1 m commands")
    quad.add_argument("--fault", default="none", help="a quad fault of the catalogue (`jetbridge hil faults --robot "
                      "quad`), default none")
    quad.add_argument("--control", default="none",
                      help="a negative control in place of the daemon: idle, zero-commands or wrong-path (must fail)")
    quad.set_defaults(func=_run_quad)

    faults = sub.add_parser(
        "faults", help="the fault catalogue: every robot's named faults, who plays them, when, what they do",
        description="Print the fault catalogue (faults/catalogue.py) that matrix cells name with `fault = ...`. "
        "--markdown prints the table docs/hil.md carries (a test keeps the two equal).")
    faults.add_argument("--robot", help="only this robot's faults")
    faults.add_argument("--markdown", action="store_true", help="the Markdown table of docs/hil.md")
    faults.set_defaults(func=_faults)

    from hil.sphere_cli import register_sphere

    register_sphere(sub)


def _faults(args: argparse.Namespace) -> int:
    from faults.catalogue import CATALOGUE, markdown_table

    if args.markdown:
        print(markdown_table(), end="")
        return 0
    chosen = [f for f in CATALOGUE if args.robot in (None, f.robot)]
    if not chosen:
        robots = sorted({f.robot for f in CATALOGUE})
        print(f"jetbridge hil faults: unknown robot {args.robot!r}; known: {', '.join(robots)}", file=sys.stderr)
        return EXIT_USAGE
    for f in chosen:
        params = ", ".join(f"{k}={v:g}" for _, ps in f.kinds for k, v in ps.items())
        print(f"{f.robot:7s} {f.name:24s} {f.played_by:16s} {f.timing():14s} {f.description}"
              + (f"  [{params}]" if params else ""))
    return 0


def _mwor_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, defaults: bool) -> None:
    def default(key: str) -> object:
        return _MWOR_DEFAULTS[key] if defaults else None

    parser.add_argument("--duration", type=float, default=default("duration"), metavar="S",
                        help="tracking time (default 30 s)")
    parser.add_argument("--rate", type=float, default=default("rate"), metavar="HZ",
                        help="daemon control rate (default 50)")
    parser.add_argument("--trajectory", default=default("trajectory"),
                        choices=("figure_eight", "circle", "line", "rounded_square"),
                        help="reference trajectory (default figure_eight)")
    parser.add_argument("--heading", default=default("heading"), choices=("tangent", "fixed"),
                        help="reference heading: along the path (default) or held at 0")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.cli COMMAND …``: the same as ``jetbridge hil COMMAND …``."""
    parser = argparse.ArgumentParser(prog="jetbridge")
    register(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(["hil", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
