"""``jetbridge sim ROBOT``: simulator processes that hand out real endpoints.

Contract (other tools rely on it): ``jetbridge sim mwor --endpoints PATH`` starts the
simulator and, once its device answers a PING on its serial port, writes JSON to PATH with at
least ``{"opencr": "<serial device path>"}``; it runs until SIGINT/SIGTERM and then exits 0,
leaving nothing running.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from core.signals import stop_on_signals

if TYPE_CHECKING:
    from faults.clock import DeviceFaultSchedule
    from faults.plans import FaultPlan

if importlib.util.find_spec("pybullet") is None:  # the `sim` extra is not installed
    raise ImportError("the simulators need the 'sim' extra (pip install 'jetbridge[sim]')")


def _run_mwor(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from core.jsonutil import write_json_atomic
    from core.logging import setup_logging
    from sim_backends.mwor_sim import MworSimConfig, MworSimulator, default_lidar_config

    setup_logging(args.log_level, fmt=args.log_format)
    log = logging.getLogger("jetbridge.sim.mwor")
    try:
        plan = load_fault_plan(args.fault_plan)
        config = MworSimConfig()
        if args.world != "floor":
            lidar = None
            if not args.no_lidar:
                lidar = default_lidar_config()
                lidar = replace(lidar, device=replace(lidar.device, scan_rate_hz=args.lidar_rate))
            config = MworSimConfig(indoor_world=args.world, start_index=args.start_index, lidar=lidar)
    except ValueError as exc:
        log.error(str(exc))
        return 2
    sim = MworSimulator(config, record=args.record, link=args.link, fault_plan=plan, lidar_link=args.lidar_link)

    stop_signals = stop_on_signals(sim.stop)  # SIGTERM/SIGINT: stop() from a thread, never inside the handler
    arm_fault_start(sim.faults, args.fault_epoch)
    try:
        sim.start()
        sim.check_answers()
        endpoints = {"opencr": sim.serial_path, "robot": "mwor", "protocol": "dynamixel-2.0",
                     "device_id": 200, "baudrate": 1_000_000}
        if sim.built is not None:
            endpoints["world"] = sim.built.world.name
            endpoints["start_pose"] = list(sim.built.start_poses[args.start_index])
        if sim.lidar_path is not None:
            endpoints["lidar"] = sim.lidar_path
        if args.endpoints is not None:
            write_json_atomic(args.endpoints, endpoints)
        log.info("simulated OpenCR ready", extra=endpoints)
        sim.run(args.duration)
    finally:
        figures = sim.figures()
        sim.close()
        stop_signals.restore()
    log.info("simulator stopped", extra=figures)
    return 0


def load_fault_plan(path: Path | None) -> FaultPlan:
    """The plan in ``path`` (``faults.plans`` JSON), or the empty plan; ValueError naming the file."""
    from faults.plans import NO_FAULT, FaultPlan

    return NO_FAULT if path is None else FaultPlan.load(path)


def arm_fault_start(schedule: DeviceFaultSchedule, epoch: float | None) -> None:
    """The plan's t = 0: ``--fault-epoch`` (UNIX s) when given, else the moment SIGUSR1 arrives."""
    import time

    if epoch is not None:
        schedule.start_at_epoch(epoch)

    def _scenario_starts(signum: int, _frame: FrameType | None) -> None:
        schedule.start_at(time.monotonic())

    signal.signal(signal.SIGUSR1, _scenario_starts)


def add_fault_arguments(parser: argparse.ArgumentParser) -> None:
    """``--fault-plan FILE`` and ``--fault-epoch S`` (device faults; the plan's time origin)."""
    parser.add_argument("--fault-plan", type=Path, metavar="FILE",
                        help="device faults to inject (faults.plans FaultPlan JSON); times count from the scenario's "
                        "start: SIGUSR1 (sent by the HIL harness when the daemon starts its mission) or --fault-epoch")
    parser.add_argument("--fault-epoch", type=float, metavar="UNIX_S",
                        help="the scenario's start as wall-clock time (s since the epoch) instead of SIGUSR1")


def _run_quad(args: argparse.Namespace) -> int:
    from core.jsonutil import write_json_atomic
    from core.logging import setup_logging
    from drivers.mavlink.errors import SigningKeyError
    from drivers.mavlink.signing import load_signing_key
    from sim_backends.quad_sim import QuadSimulator

    setup_logging(args.log_level, fmt=args.log_format)
    log = logging.getLogger("jetbridge.sim.quad")
    try:
        key = load_signing_key(args.signing_key) if args.signing_key else None
        params = {}
        for item in args.param:
            name, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--param takes NAME=VALUE, got {item!r}")
            params[name.strip()] = float(value)
        plan = None
        if args.fault_plan is not None:
            from faults.plans import DEVICE_FAULTS, FaultPlan

            plan = FaultPlan.load(args.fault_plan).only(DEVICE_FAULTS)
        sim = QuadSimulator(mavlink=args.mavlink, vehicle=args.vehicle, world=args.world, signing_key=key,
                            record=args.record, params=params, fault_plan=plan)
    except (ValueError, OSError, SigningKeyError) as exc:
        log.error(str(exc))
        return 2

    stop_signals = stop_on_signals(sim.stop)  # SIGTERM/SIGINT: stop() from a thread, never inside the handler
    signal.signal(signal.SIGUSR1, lambda _signum, _frame: sim.start_scenario())  # the scenario's t = 0
    try:
        sim.start()
        endpoints = sim.endpoints()
        if args.endpoints is not None:
            write_json_atomic(args.endpoints, endpoints)
        log.info("simulated flight controller ready", extra=endpoints)
        sim.run(args.duration)
    finally:
        figures = sim.figures()
        sim.close()
        stop_signals.restore()
    log.info("simulator stopped", extra=figures)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sim", help="run a simulated robot whose devices speak the real wire protocols",
        description="Run a simulator process. It serves the robot's devices on loopback transports "
        "(a pty for serial devices) and writes the endpoints a daemon's config needs.")
    robots = parser.add_subparsers(dest="robot", metavar="ROBOT", required=True)
    mwor = robots.add_parser(
        "mwor", help="Mecanum base: pybullet world + simulated OpenCR (DYNAMIXEL 2.0) on a pty",
        description="Simulated OpenCR board (DYNAMIXEL Protocol 2.0, ID 200) on a pty, backed by a "
        "pybullet Mecanum base. Runs in real time until SIGINT/SIGTERM, then exits 0.")
    mwor.add_argument("--endpoints", type=Path, metavar="PATH",
                      help='write {"opencr": "<serial path>", ...} here once the device answers')
    mwor.add_argument("--record", type=Path, metavar="FILE.mcap",
                      help="record ground truth and the device's received commands and applied goals")
    mwor.add_argument("--link", type=Path, metavar="PATH",
                      help="also make PATH a symlink to the pty (a stable name, like /dev/serial/by-id/…); "
                      "the endpoints file then names PATH")
    mwor.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until signalled)")
    mwor.add_argument("--world", choices=("floor", "office", "corridor", "room"), default="floor",
                      help="floor: the empty floor (default); office, corridor, room: an indoor world with its "
                      "ground-truth grid and a simulated RPLIDAR A1 on its own pty (endpoints key \"lidar\")")
    mwor.add_argument("--start-index", type=int, default=0, metavar="I",
                      help="start at the indoor world's I-th start pose (default 0)")
    mwor.add_argument("--lidar-rate", type=float, default=5.5, metavar="HZ",
                      help="the simulated LiDAR's revolutions per second, 1..20 (default 5.5, the A1's: 364 "
                      "samples a revolution at 2000 samples/s)")
    mwor.add_argument("--lidar-link", type=Path, metavar="PATH",
                      help="also make PATH a symlink to the LiDAR's pty (kept across an unplug); the endpoints "
                      "file then names PATH")
    mwor.add_argument("--no-lidar", action="store_true", help="an indoor world without the LiDAR")
    add_fault_arguments(mwor)
    mwor.add_argument("--log-format", choices=("json", "text"), default="json")
    mwor.add_argument("--log-level", default="INFO")
    mwor.set_defaults(func=_run_mwor)

    quad = robots.add_parser(
        "quad", help="quadrotor: PX4-compatible flight controller over MAVLink 2 (UDP), pybullet vehicle",
        description="Simulated flight controller (PX4 behaviour towards companions and ground stations: "
        "modes, arming checks, parameters, offboard with its loss failsafe, signing) flying a vehicle. "
        "Like PX4's simulators it sends MAVLink to udpout:127.0.0.1:14540. Runs until SIGINT/SIGTERM.")
    quad.add_argument("--endpoints", type=Path, metavar="PATH",
                      help='write {"mavlink": "udpin:127.0.0.1:14540", ...} here once the autopilot is up')
    quad.add_argument("--mavlink", default="udpout:127.0.0.1:14540", metavar="udpout:HOST:PORT",
                      help="where MAVLink goes (default udpout:127.0.0.1:14540)")
    quad.add_argument("--vehicle", choices=("pybullet", "point-mass"), default="pybullet",
                      help="pybullet quadrotor in a world (default) or a kinematic point mass")
    quad.add_argument("--world", default="room", help="indoor world: room, office or maze (default room)")
    quad.add_argument("--signing-key", type=Path, metavar="FILE",
                      help="require MAVLink 2 signing with this 32-byte key (file mode 0600)")
    quad.add_argument("--record", type=Path, metavar="FILE.mcap", help="record ground truth and mode changes")
    quad.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                      help="set an autopilot parameter at boot, e.g. COM_OBL_RC_ACT=4 (repeatable)")
    quad.add_argument("--fault-plan", type=Path, metavar="FILE",
                      help="device faults to inject (FaultPlan JSON: device_silent, sensor_stuck, sensor_noisy); "
                      "times count from the autopilot's first entry into OFFBOARD; link faults in it are ignored")
    quad.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    quad.add_argument("--log-format", choices=("json", "text"), default="json")
    quad.add_argument("--log-level", default="INFO")
    quad.set_defaults(func=_run_quad)

    from sim_backends.sphere_cli import register_sphere

    register_sphere(robots)


if __name__ == "__main__":
    from onboard.cli import main

    sys.exit(main(["sim", *sys.argv[1:]]))
