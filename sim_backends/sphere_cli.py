"""``jetbridge sim sphere``: the spherical robot's simulator process (``sim_backends.sphere_sim``).

Contract: ``jetbridge sim sphere --endpoints PATH [--fan]`` starts the simulator and, once a
heartbeat of every motor controller has come through its USB-CAN adapter (python-can's ``slcan``
interface on the adapter's pty, as a host sees it), writes exactly
``{"can": {"interface": "slcan", "channel": "<pty path>", "bitrate": 1000000}, "nodes": [0, 1]}``
to PATH; it runs until SIGINT/SIGTERM (or ``--duration``) and then exits 0, leaving nothing
running. The IMU node sends at its fixed ids (``drivers/canmotor/sphere_imu.dbc``, 0x700..0x702):
the endpoint names only what ``CanEndpoint.from_dict`` takes.

Also runnable as ``python -m sim_backends.sphere_cli --endpoints PATH …``.
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from core.signals import stop_on_signals


def _start(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--start takes X,Y in metres, got {text!r}") from None
    return x, y


def _run_sphere(args: argparse.Namespace) -> int:
    from core.jsonutil import write_json_atomic
    from core.logging import setup_logging
    from sim_backends.cli import arm_fault_start, load_fault_plan
    from sim_backends.sphere_sim import SphereSimConfig, SphereSimulator

    setup_logging(args.log_level, fmt=args.log_format)
    log = logging.getLogger("jetbridge.sim.sphere")
    # The adapter's pty thread stamps each frame as it comes in: let it take the interpreter within
    # 0.5 ms of waking (the default switch interval, 5 ms, would blur the record of arrival times).
    sys.setswitchinterval(0.0005)
    if args.realtime_priority > 0:
        # The simulated devices are the rig's hardware: their record of when frames arrived must
        # not depend on the load beside the daemon, so the whole process (one interpreter: every
        # thread shares its lock) runs under SCHED_FIFO.
        from onboard.runtime.realtime import RealtimeConfig, apply_realtime

        status = apply_realtime(RealtimeConfig(priority=args.realtime_priority, lock_memory=False, fallback_nice=0))
        log.info("real-time scheduling", extra={"realtime": status.as_dict()})
    try:
        config = SphereSimConfig.for_run(fan=args.fan, start=args.start, heading_deg=args.heading)
        sim = SphereSimulator(config, record=args.record, fault_plan=load_fault_plan(args.fault_plan))
    except (ValueError, OSError) as exc:
        log.error(str(exc))
        return 2

    stop_signals = stop_on_signals(sim.stop)  # SIGTERM/SIGINT: stop() from a thread, never inside the handler
    arm_fault_start(sim.faults, args.fault_epoch)
    try:
        sim.start()
        states = sim.check_answers()
        gc.collect()  # the world, codecs and databases built so far: out of the full collections' way
        gc.freeze()
        endpoints = sim.endpoints()
        if args.endpoints is not None:
            write_json_atomic(args.endpoints, endpoints)
        log.info("simulated spherical robot ready", extra={**endpoints, "axis_states": states, "fan": args.fan,
                                                           "start": list(args.start), "heading_deg": args.heading})
        sim.run(args.duration)
    except RuntimeError as exc:
        log.error(str(exc))
        return 3
    finally:
        figures = sim.figures()
        sim.close()
        stop_signals.restore()
    log.info("simulator stopped", extra=figures)
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``jetbridge sim sphere``."""
    parser.add_argument("--endpoints", type=Path, metavar="PATH",
                        help='write {"can": {"interface": "slcan", "channel": "<pty>", "bitrate": 1000000}, '
                        '"nodes": [0, 1]} here once the bus answers')
    parser.add_argument("--fan", action="store_true", help="fit the 0.5 kg fan on top (Fan_Tilt frames too)")
    parser.add_argument("--record", type=Path, metavar="FILE.mcap",
                        help="record ground truth, the controllers' commands, axis states and bus statistics")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    parser.add_argument("--start", type=_start, default=(0.0, 0.0), metavar="X,Y",
                        help="the ball's start position on the floor (m, default 0,0)")
    parser.add_argument("--heading", type=float, default=0.0, metavar="DEG",
                        help="the car's heading at start (deg, counter-clockwise from x; default 0)")
    parser.add_argument("--realtime-priority", type=int, default=0, choices=range(0, 100), metavar="0..99",
                        help="SCHED_FIFO priority of the simulator (0, the default: the default scheduler; the HIL "
                        "harness gives 60, above the daemon's 50: the simulated devices stand in for hardware); "
                        "refused without the right, it falls back and says so in its log")
    parser.add_argument("--log-format", choices=("json", "text"), default="json")
    parser.add_argument("--log-level", default="INFO")
    from sim_backends.cli import add_fault_arguments

    add_fault_arguments(parser)
    parser.set_defaults(func=_run_sphere)


def register_sphere(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sphere`` to the ``jetbridge sim`` robots."""
    parser = subparsers.add_parser(
        "sphere", help="spherical robot: pybullet sphere, two CANSimple motor controllers and a CAN IMU behind "
        "a simulated USB-CAN (slcan) adapter on a pty",
        description="Simulated spherical robot (paper system 5): two ODrive CANSimple 0.6 motor controllers "
        "(nodes 0 left, 1 right) and the IMU node on one CAN bus, reached through a simulated USB-CAN adapter "
        "(python-can's slcan interface) on a pty, backed by a pybullet pendulum-drive sphere. Runs in real "
        "time until SIGINT/SIGTERM, then exits 0.")
    add_arguments(parser)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_backends.sphere_cli [options]``: the same as ``jetbridge sim sphere``."""
    parser = argparse.ArgumentParser(prog="jetbridge sim sphere", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
