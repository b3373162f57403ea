"""The quadrotor harness: the quad's cells under the one cell engine (:mod:`hil.engine`).

A cell starts ``jetbridge sim quad`` (a PX4-compatible simulated autopilot over MAVLink 2 on UDP,
flying the point-mass or the pybullet vehicle, recording to ``sim.mcap``), places a
:class:`~hil.proxies.udp_relay.UdpRelay` between the two for link faults, starts ``jetbridge daemon
quad`` with a config naming the link, waits for its health file to say "active" and starts the
scenario at once (SIGUSR1 to the simulator: the plan's t = 0, recorded on ``/sim/scenario``; the
relay's clock starts at the same moment). The daemon arms, takes off, flies its script in OFFBOARD
and lands; the cell ends when it exits (or ``mission_timeout_s``), after the vehicle is seen landed
and disarmed in the simulator's record (or ``landing_wait_s``).

Scenarios: ``square`` (forward 1 m / turn right 90° four times), ``takeoff-land`` (take off, hold
2 s, land), ``failsafe`` (the daemon is SIGKILLed in offboard flight: the autopilot's
offboard-loss failsafe must land), ``unsigned`` (the link requires MAVLink 2 signing: before the
daemon starts, the harness sends an unsigned arm, takeoff, OFFBOARD mode change and setpoints,
which must be refused; then the daemon, holding the key, flies takeoff-land signed).

What is judged, and from what (the daemon's telemetry and health never decide):

* **The goals** are rebuilt by the judge from the scenario's script and the trajectory generators'
  parameters (:func:`onboard.control.quad_commands.plan_command`), from the plan's origin: the
  first setpoint the autopilot applied in OFFBOARD (``/sim/quad/setpoint``), itself judged against
  the ground truth there and the scenario's height (``plan_origin_offset``, ``plan_origin_height_error``).
* **Each command's end** is found in the autopilot's record of the setpoints it applied: the last
  setpoint of the contiguous run whose target is the command's rebuilt goal (the daemon's settle
  time ends there); the goal was reached when the ground truth at that moment is within the limits
  (``commands_reached``, ``position_error_max``, ``height_error_max``, ``yaw_error_max``). A goal
  the autopilot was never sent counts as not reached.
* **Progress**: ``path_progress``, the fraction of the script's path (in the horizontal plane)
  along which the vehicle passed, in order, within the position limit at the flight height;
  ``height_reached`` (the takeoff); ``landing_position_error`` (where the landing began vs the last goal).
* **The setpoint stream** from the autopilot's record of arrival times (the kernel's receive time of
  each datagram): rate, period error p50/p99/max (p99 judged, ``period_error_p99_limit_ms``: 2 ms;
  the cpu-load cells of the shipped matrices stream at 100 Hz and judge 6 ms, see docs/hil.md),
  longest gap; no failsafe caused by the daemon's lateness. The daemon runs under SCHED_FIFO at
  ``realtime_priority`` (50: above the simulator's 40, which stands in for the autopilot's own
  processor).
* **A lost link** cuts the script: only the commands the rebuilt schedule finishes before the
  window starts are due (from OFFBOARD, or from :data:`OFFBOARD_BY_S` after the scenario's start
  when OFFBOARD never came); a window that starts before OFFBOARD was due leaves the plan's
  origin as information.
* **Faults**: windows as the relay and the simulator recorded them; a lost link (``udp-partition``,
  ``autopilot-silent``) must end in the autopilot's failsafe landing (in OFFBOARD), no OFFBOARD
  taken back, no setpoint applied after the failsafe, the daemon's land command (or a disarm)
  reaching the autopilot once the link is back, landed and disarmed; ``stuck`` (a tethered vehicle)
  must fail on ``height_reached``, ``commands_reached`` and ``path_progress``.
* **Exit codes** exactly: simulator 0; daemon 0 (mission done), 5 (control lost in flight, landed),
  7 (takeoff failed: a held vehicle); not judged when the harness kills it (``failsafe``).

The daemon's own figures (its per-command errors, stream statistics, refused datagrams, real-time
status) appear as information (``source = "daemon"``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from drivers.mavlink.signing import write_signing_key
from hil.engine import CellRun, RobotHarness, exit_code_figures, jetbridge_command
from hil.judging import command_period_figures, period_errors_ms
from hil.process import ProcessFailedError, free_udp_port, read_json
from hil.proxies.udp_relay import UDP_FAULTS, UdpRelay, windows_on_axis
from hil.report import Figure
from onboard.control.quad_commands import Pose, QuadCommandConfig, parse_command, plan_command
from onboard.daemons.quad import (
    EXIT_CONTROL_LOST,
    EXIT_OK,
    EXIT_TAKEOFF_FAILED,
    FlightConfig,
    LinkConfig,
    OutputConfig,
    QuadConfig,
)
from onboard.runtime.config import dump_config
from onboard.runtime.realtime import RealtimeConfig
from onboard.runtime.telemetry import read_telemetry

SQUARE_SCRIPT = ("forward", "turn_right") * 4
SCRIPTS: dict[str, tuple[str, ...]] = {
    "square": SQUARE_SCRIPT,
    "takeoff-land": ("stop",),
    "unsigned": ("stop",),
    "failsafe": ("forward",) * 20,  # long enough to be killed in flight
}
#: The script the ``wrong-path`` control flies instead (the real daemon, another path).
WRONG_SCRIPTS: dict[str, tuple[str, ...]] = {
    "square": ("forward", "turn_left") * 4,
    "takeoff-land": ("forward",),
    "unsigned": ("forward",),
    "failsafe": ("right",) * 20,
}
SCENARIOS: dict[str, str] = {
    "square": "take off, forward 1 m / turn right 90° four times, land: goals, progress, stream, landed",
    "takeoff-land": "take off, hold 2 s, land: the takeoff height reached and held, landed where it took off",
    "failsafe": "the daemon SIGKILLed in offboard flight: the autopilot leaves OFFBOARD within COM_OF_LOSS_T + "
    "margin and lands",
    "unsigned": "signed link: an unsigned arm, takeoff, mode change and setpoints are refused, the same signed "
    "(the daemon with the key) fly takeoff-land",
}
FLYING = ("square", "takeoff-land", "unsigned")
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
LOST_LINK = frozenset({"partition", "device_silent"})
#: the heartbeat period of the autopilot (s): the daemon sees a mode change within it
HEARTBEAT_PERIOD_S = 1.0
#: the allowance for arming, takeoff, the switch to OFFBOARD and the landing in a mission's length (s)
TAKEOFF_LANDING_S = 12.0
#: by when (s after the scenario's start) a daemon is in OFFBOARD: it is due in a lost-link cell whose
#: window starts later (about 3.5 s on the point-mass vehicle)
OFFBOARD_BY_S = 5.0
_MATCH_POSITION_M = 0.01
_MATCH_YAW_RAD = math.radians(0.5)


@dataclass(frozen=True)
class QuadParams:
    """A quadrotor cell's parameters: vehicle model and world, flight (m, m/s), stream rates (Hz),
    and the pass criteria (m, deg, s, Hz, ms)."""

    vehicle: str = "pybullet"
    world: str = "room"
    height_m: float = 1.0
    speed_mps: float = 0.5
    settle_s: float = 1.0
    setpoint_hz: float = 30.0
    loop_hz: float = 30.0
    realtime: str = "fifo"
    #: the daemon's SCHED_FIFO priority: above the simulator's (:data:`hil.cpu_load.SIMULATOR_PRIORITY`,
    #: 40), which stands in for the autopilot's own processor
    realtime_priority: int = 50
    position_limit_m: float = 0.15
    height_limit_m: float = 0.15
    yaw_limit_deg: float = 10.0
    origin_limit_m: float = 0.25
    progress_min: float = 0.95
    offboard_loss_s: float = 1.0
    failsafe_margin_s: float = 0.3
    startup_timeout_s: float = 60.0
    mission_timeout_s: float = 120.0
    mission_margin_s: float = 20.0
    takeoff_timeout_s: float = 10.0
    #: Limits of the fault cells: position/height error of a square flown over a degraded link (m),
    #: the daemon's reaction once the link is back (s), the autopilot's per-second setpoint rate
    #: floor (Hz), the age of a stale setpoint (ms), the wait for the landing after the daemon (s).
    fault_position_limit_m: float = 0.3
    fault_height_limit_m: float = 0.25
    link_return_reaction_s: float = 2.5
    interruption_s: float = 0.5
    stream_stop_margin_s: float = 0.6
    autopilot_rate_floor_hz: float = 10.0
    stale_setpoint_limit_ms: float = 150.0
    landing_wait_s: float = 25.0
    #: the stream's period error p99 (ms) and the slowest setpoint rate (fraction of setpoint_hz)
    period_error_p99_limit_ms: float = 2.0
    rate_fraction_min: float = 0.9

    def __post_init__(self) -> None:
        if self.vehicle not in ("pybullet", "point-mass"):
            raise ValueError(f"vehicle must be pybullet or point-mass, got {self.vehicle!r}")
        if self.realtime not in ("fifo", "other"):
            raise ValueError(f"realtime must be fifo or other, got {self.realtime!r}")
        if not 20.0 <= self.setpoint_hz <= 200.0 or not 5.0 <= self.loop_hz <= 200.0:
            raise ValueError("setpoint_hz must be 20..200 Hz and loop_hz 5..200 Hz")


class _RelayHandle:
    """A :class:`UdpRelay` as the engine sees a relay (``set_t0``, ``stop``, ``stats``)."""

    def __init__(self, relay: UdpRelay) -> None:
        self.relay = relay
        self.stopped = False

    def set_t0(self, t0_monotonic: float) -> None:
        self.relay.start_scenario(t0_monotonic)

    def stop(self) -> None:
        if not self.stopped:
            self.stopped = True
            self.relay.stop()

    @property
    def stats(self) -> dict[str, dict[str, int]]:
        return self.relay.counters()


# ------------------------------------------------------------------------------------------- the judge's pieces


def rebuild_goals(script: Sequence[str], origin: Pose, commands: QuadCommandConfig) -> list[tuple[str, Pose]]:
    """Each command's planned goal, chained from ``origin`` as the daemon plans them."""
    goals = []
    start = origin
    for name in script:
        trajectory = plan_command(parse_command(name), start, commands)
        goals.append((name, trajectory.goal))
        start = trajectory.goal
    return goals


def _matches(target: Sequence[float], goal: Pose) -> bool:
    return (len(target) >= 7 and math.hypot(target[0] - goal.x, target[1] - goal.y) <= _MATCH_POSITION_M
            and abs(target[2] - goal.z) <= _MATCH_POSITION_M
            and abs(math.remainder(target[6] - goal.yaw, 2 * math.pi)) <= _MATCH_YAW_RAD
            and math.hypot(target[3], target[4]) <= 0.01)


def command_ends(applied: Sequence[tuple[float, Sequence[float]]],
                 goals: Sequence[tuple[str, Pose]]) -> list[float | None]:
    """For each goal in order, the time of the last setpoint of the first contiguous run (after the
    previous goal's) whose target is that goal at rest; None for a goal never sent (nor any after it)."""
    ends: list[float | None] = []
    i = 0
    for _name, goal in goals:
        while i < len(applied) and not _matches(applied[i][1], goal):
            i += 1
        if i >= len(applied):
            ends.append(None)
            continue
        while i + 1 < len(applied) and _matches(applied[i + 1][1], goal):
            i += 1
        ends.append(applied[i][0])
    for k in range(1, len(ends)):
        if ends[k - 1] is None:
            ends[k] = None
    return ends


def path_progress(truth_xy: np.ndarray, truth_z: np.ndarray, path_xy: np.ndarray, flight_z: float,
                  tolerance_m: float, height_tolerance_m: float, step_m: float = 0.01) -> float | None:
    """The fraction of the polyline ``path_xy`` (m) the vehicle passed along in order: a pointer
    on the path sampled every ``step_m`` advances while the next sample is within ``tolerance_m``
    (horizontal) of the vehicle flying within ``height_tolerance_m`` of ``flight_z``. None for a
    path of zero length."""
    if len(path_xy) < 2:
        return None
    segments = np.diff(path_xy, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    total = float(lengths.sum())
    if total <= 0:
        return None
    samples = [path_xy[0]]
    for start, seg, length in zip(path_xy[:-1], segments, lengths, strict=True):
        n = max(1, math.ceil(length / step_m))
        samples += [start + seg * (k / n) for k in range(1, n + 1)]
    points = np.array(samples)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    j = 0
    for (x, y), z in zip(truth_xy, truth_z, strict=True):
        if abs(z - flight_z) > height_tolerance_m:
            continue
        if j == 0 and math.hypot(points[0][0] - x, points[0][1] - y) > tolerance_m:
            continue
        while j + 1 < len(points) and math.hypot(points[j + 1][0] - x, points[j + 1][1] - y) <= tolerance_m:
            j += 1
    return float(arc[j] / total)


def _ms_difference(a: int, b: int) -> int:
    """a − b for 32-bit millisecond stamps that may wrap."""
    return (int(a) - int(b) + 2**31) % 2**32 - 2**31


@dataclass
class Record:
    """The simulator's record of one cell, as the judge reads it (wall-clock s; m, rad)."""

    truth_t: np.ndarray
    truth: list[dict[str, Any]]
    position: np.ndarray
    yaw: np.ndarray
    setpoints: list[Any]
    modes: list[Any]
    commands: list[Any]
    failsafes: list[Any]
    arms: list[Any]
    refused: list[Any]
    summary: dict[str, Any]
    scenario_start: float | None

    @classmethod
    def of(cls, sim: Mapping[str, list]) -> Record:
        truth = sim.get("/sim/quad/ground_truth", [])
        scenario = sim.get("/sim/scenario", [])
        summaries = sim.get("/sim/summary", [])
        return cls(
            truth_t=np.array([r.t for r in truth]), truth=[r.payload for r in truth],
            position=np.array([r.payload["position_ned"] for r in truth]) if truth else np.zeros((0, 3)),
            yaw=np.array([r.payload["attitude_rpy"][2] for r in truth]) if truth else np.zeros(0),
            setpoints=sim.get("/sim/quad/setpoint", []), modes=sim.get("/sim/quad/mode", []),
            commands=sim.get("/sim/quad/command", []), failsafes=sim.get("/sim/quad/failsafe", []),
            arms=sim.get("/sim/quad/arm", []), refused=sim.get("/sim/quad/refused", []),
            summary=summaries[-1].payload if summaries else {},
            scenario_start=scenario[0].payload["start_wall"] if scenario else None)

    def at(self, t: float) -> int:
        """Index of the last ground-truth sample at or before ``t`` (the first one before the record)."""
        return int(np.clip(np.searchsorted(self.truth_t, t, side="right") - 1, 0, max(0, len(self.truth_t) - 1)))

    def first_mode(self, mode: str, after: float = -math.inf) -> float | None:
        return next((r.t for r in self.modes if r.payload["mode"] == mode and r.t >= after), None)

    def first_command(self, command: int, after: float = -math.inf, accepted: bool = True) -> float | None:
        return next((r.t for r in self.commands if r.payload["command"] == command and r.t >= after
                     and (not accepted or r.payload["result"] == 0)), None)

    def applied(self) -> list[tuple[float, list[float]]]:
        return [(r.t, r.payload.get("target", [])) for r in self.setpoints if r.payload["outcome"] == "applied"]

    def arrivals(self, start: float, end: float) -> np.ndarray:
        """Arrival times (kernel receive time, else the record's) of setpoints in [start, end)."""
        out = [r.payload.get("arrival_wall") or r.t for r in self.setpoints
               if start <= r.t < end and r.payload["outcome"] != "dropped"]
        return np.sort(np.array(out, dtype=float))

    def landed_and_disarmed(self) -> bool:
        return bool(self.truth) and bool(self.truth[-1]["landed"]) and not self.truth[-1]["armed"]


# ------------------------------------------------------------------------------------------- the harness


class QuadHarness(RobotHarness):
    """The quadrotor: MAVLink 2 over UDP to a PX4-compatible autopilot, a command script in OFFBOARD."""

    robot = "quad"
    Params = QuadParams
    scenarios: ClassVar[Mapping[str, str]] = SCENARIOS
    controls: ClassVar[Mapping[str, str]] = {
        "zero-commands": "connects with pymavlink, sends heartbeats and zero-velocity setpoints (never arms), "
        "reports itself active with the phases of the script and logs plausible 'command done' events",
        "wrong-path": "the real daemon flying another script (the square turned left, takeoff-land with a "
        "forward step, failsafe flying right)",
    }
    config_name = "quad.toml"

    # ---- the catalogue side
    def not_applicable(self, scenario: str, fault: str) -> str | None:
        if scenario == "failsafe" and fault in ("udp-partition", "udp-loss", "udp-delay", "udp-duplicate-reorder",
                                                "autopilot-silent"):
            return ("the scenario measures the autopilot's reaction to a setpoint stream lost when the daemon "
                    "dies; a link fault or a silent autopilot would cut or delay the stream itself, so the "
                    "latency judged would not be the failsafe's")
        if scenario == "unsigned" and fault in ("udp-partition", "udp-loss", "udp-delay", "udp-duplicate-reorder",
                                                "autopilot-silent"):
            return ("the scenario proves what a signed link refuses; lost or held datagrams would make a refusal "
                    "indistinguishable from a datagram that never arrived (the link faults run with the square "
                    "and takeoff-land)")
        return None

    # ---- hooks
    def simulator_argv(self, run: CellRun) -> list[str]:
        p: QuadParams = run.params
        daemon_port = free_udp_port()
        sim_port = daemon_port
        if run.spec.link_plan.windows:
            relay = UdpRelay(run.spec.link_plan, daemon_port).start()
            run.relays.append(_RelayHandle(relay))
            sim_port = relay.listen_port
        run.extra["daemon_port"] = daemon_port
        argv = [*jetbridge_command(), "sim", "quad", "--endpoints", str(run.out_dir / "endpoints.json"),
                "--record", str(run.sim_record), "--vehicle", p.vehicle, "--world", p.world,
                "--mavlink", f"udpout:127.0.0.1:{sim_port}",
                "--param", f"COM_OF_LOSS_T={p.offboard_loss_s}", "--param", "COM_OBL_RC_ACT=4"]
        if run.spec.scenario == "unsigned":
            key_path = run.out_dir / "signing.key"
            key_path.unlink(missing_ok=True)
            write_signing_key(key_path, os.urandom(32))
            argv += ["--signing-key", str(key_path)]
        return argv

    def connect(self, run: CellRun, endpoints: dict[str, Any]) -> dict[str, Any]:
        out = dict(endpoints)
        port = run.extra["daemon_port"]
        out["mavlink"] = f"udpin:127.0.0.1:{port}"
        if run.relays:
            run.progress(f"[{run.spec.name}] MAVLink {endpoints['mavlink']} → UDP relay → {out['mavlink']}: "
                         f"{', '.join(sorted(run.spec.link_plan.kinds))}")
        if run.spec.scenario == "unsigned":
            run.extra["probe"] = send_unsigned_probe(port, run.params.height_m)
            run.progress(f"[{run.spec.name}] unsigned probe sent: {run.extra['probe']}")
        return out

    def config(self, run: CellRun, endpoints: Mapping[str, Any], script: Sequence[str] | None = None) -> QuadConfig:
        """The daemon's configuration for this cell (``script``: another one, for wrong-path)."""
        p: QuadParams = run.params
        key = run.out_dir / "signing.key"
        return QuadConfig(
            link=LinkConfig(connection=str(endpoints["mavlink"]), setpoint_hz=p.setpoint_hz,
                            autopilot_timeout_s=p.startup_timeout_s, position_timeout_s=p.startup_timeout_s,
                            interruption_s=p.interruption_s,
                            signing_key_file=str(key) if run.spec.scenario == "unsigned" else None),
            flight=FlightConfig(script=tuple(script or SCRIPTS[run.spec.scenario]), rate_hz=p.loop_hz,
                                settle_s=p.settle_s, takeoff_timeout_s=p.takeoff_timeout_s),
            commands=self.command_config(p),
            output=OutputConfig(tlog=run.out_dir / "flight.tlog", telemetry=run.daemon_record,
                                health=run.health_path),
            realtime=RealtimeConfig(policy=p.realtime, priority=p.realtime_priority),  # type: ignore[arg-type]
        )

    @staticmethod
    def command_config(p: QuadParams) -> QuadCommandConfig:
        return QuadCommandConfig(speed_mps=p.speed_mps, turn_deg=90.0, yaw_rate_dps=60.0, height_m=p.height_m,
                                 stop_s=2.0)

    def daemon_config(self, run: CellRun, endpoints: dict[str, Any]) -> str:
        return dump_config(self.config(run, endpoints))

    def control_argv(self, run: CellRun, control: str, config_path: Path) -> list[str]:
        if control == "zero-commands":
            return [sys.executable, "-m", "hil.controls", "quad.zero-commands", "--config", str(config_path)]
        if control == "wrong-path":
            wrong = config_path.with_name("wrong-path.toml")
            wrong.write_text(dump_config(self.config(run, run.daemon_endpoints, WRONG_SCRIPTS[run.spec.scenario])))
            return self.daemon_argv(run, wrong)
        return super().control_argv(run, control, config_path)

    def wait_active(self, run: CellRun, timeout_s: float | None = None) -> None:
        super().wait_active(run, run.params.startup_timeout_s if timeout_s is None else timeout_s)

    def run_scenario(self, run: CellRun) -> None:
        p: QuadParams = run.params
        assert run.daemon is not None and run.sim is not None

        def status() -> str:
            return f"daemon phase: {run.health().get('phase', '?')}"

        deadline = time.monotonic() + min(p.mission_timeout_s, self.expected_mission_s(run) + p.mission_margin_s)
        if run.spec.scenario == "failsafe":
            first = plan_command(parse_command(SCRIPTS["failsafe"][0]), Pose(0, 0, -p.height_m, 0),
                                 self.command_config(p))
            self._wait_phase(run, "command 2/", time.monotonic() + TAKEOFF_LANDING_S + first.duration + p.settle_s
                             + p.mission_margin_s)
            if run.daemon.alive():
                run.progress(f"[{run.spec.name}] killing the daemon (SIGKILL) in flight")
                with contextlib.suppress(ProcessLookupError):  # it may exit in the same instant
                    os.killpg(run.daemon.pid, signal.SIGKILL)
                run.daemon.wait(5.0)
                run.exit_codes["daemon"] = None
            else:  # it gave up before its second command (e.g. a vehicle that never left the ground)
                run.progress(f"[{run.spec.name}] the daemon exited ({run.daemon.returncode()}) before it could be "
                             "killed in flight")
            time.sleep(p.offboard_loss_s + 2.0)
        else:
            next_report = time.monotonic() + 5.0
            while run.daemon.alive() and time.monotonic() < deadline:
                if not run.sim.alive():
                    raise ProcessFailedError(f"the simulator exited early ({run.sim.returncode()}):\n"
                                             f"{run.sim.log_tail()}")
                if time.monotonic() >= next_report:
                    since = time.monotonic() - (run.t_start or time.monotonic())
                    run.progress(f"[{run.spec.name}] {since:5.1f} s  {status()}")
                    next_report += 5.0
                time.sleep(0.1)
            if run.daemon.alive():
                run.progress(f"[{run.spec.name}] the daemon is still running after {p.mission_timeout_s:.0f} s")
        if not wait_landed(run.sim_record, run, p.landing_wait_s):
            run.progress(f"[{run.spec.name}] the vehicle is not landed and disarmed after {p.landing_wait_s:.0f} s")
        time.sleep(0.5)

    def expected_mission_s(self, run: CellRun) -> float:
        """The mission's length by the scenario's definition (s): takeoff and landing allowances
        (:data:`TAKEOFF_LANDING_S`) and each command's duration and settle time. A daemon still
        running ``mission_margin_s`` after it gets SIGTERM (it lands)."""
        commands = self.command_config(run.params)
        total = TAKEOFF_LANDING_S
        start = Pose(0.0, 0.0, -commands.height_m, 0.0)
        for name in SCRIPTS[run.spec.scenario]:
            trajectory = plan_command(parse_command(name), start, commands)
            start = trajectory.goal
            total += trajectory.duration + run.params.settle_s
        return total

    def _wait_phase(self, run: CellRun, prefix: str, deadline: float) -> None:
        """Until the daemon's health reports ``prefix`` (a trigger, never judged) or ``deadline``."""
        assert run.daemon is not None
        while time.monotonic() < deadline and run.daemon.alive():
            if str(run.health().get("phase", "")).startswith(prefix):
                return
            run.check_alive()
            time.sleep(0.05)

    def stop(self, run: CellRun) -> None:
        killed = run.spec.scenario == "failsafe"
        if run.daemon is not None and not killed:
            run.exit_codes["daemon"] = run.daemon.terminate(10.0)
        for relay in run.relays:
            run.extra["relay_windows"] = relay.relay.window_records()
            run.extra["relay_stats"] = relay.stats
            relay.stop()
        if run.sim is not None:
            run.exit_codes["simulator"] = run.sim.terminate(10.0)

    # ---- the judge
    def expected_exit_code(self, run: CellRun, landing_before_loss: bool = False) -> int | None:
        """The exit code the scenario and fault call for; ``landing_before_loss``: the autopilot had
        the land command before the link was lost, so the landing went on and the mission ended as
        planned (0)."""
        kinds = run.spec.plan.kinds
        if run.spec.scenario == "failsafe":
            return None
        if "body_stuck" in kinds:
            return EXIT_TAKEOFF_FAILED
        if kinds & LOST_LINK and not landing_before_loss:
            return EXIT_CONTROL_LOST
        return EXIT_OK

    def judge(self, run: CellRun) -> list[Figure]:
        sim = run.sim_topics()
        rec = Record.of(sim)
        if not rec.truth:
            raise ValueError("the simulator recorded no ground truth")
        p: QuadParams = run.params
        scenario, kinds = run.spec.scenario, run.spec.plan.kinds
        windows = self.windows(run, sim)
        figures: list[Figure] = [
            Figure("sim_real_time_factor", rec.summary.get("real_time_factor"), "", 0.95, ">=",
                   "simulated time / wall time of the simulator process"),
            Figure("sim_physics_headroom", rec.summary.get("physics_headroom"), "×",
                   description="simulated time / compute time of the vehicle's physics"),
            Figure("landed_and_disarmed", float(rec.landed_and_disarmed()), "", 1.0, ">=",
                   "the vehicle landed and disarmed at the end (ground truth and the autopilot's state)"),
            Figure("collisions", float(any(t["collision"] for t in rec.truth)), "", 0.0, "<=",
                   "contact with the world in flight"),
        ]
        lost_link = bool(kinds & LOST_LINK)
        landing_before_loss = lost_link and self.landing_before_loss(rec, windows)
        if scenario == "failsafe":
            figures += self.judge_failsafe(rec, p)
        else:
            if scenario == "unsigned":
                figures += self.judge_unsigned(rec, run.extra.get("probe", {}))
            figures += self.judge_flight(run, rec, p, windows)
            if lost_link:
                figures += self.judge_lost_link(rec, p, windows, kinds, landing_before_loss)
            elif kinds & UDP_FAULTS:
                figures += judge_setpoint_stream(rec, windows, p)
            else:
                figures += self.judge_stream(rec, p)
        if run.spec.plan.windows:
            figures += self.judge_windows(run, windows)
        figures += exit_code_figures(run, self.expected_exit_code(run, landing_before_loss))
        figures += self.daemon_figures(run)
        return figures

    @staticmethod
    def landing_before_loss(rec: Record, windows: list[dict[str, Any]]) -> bool:
        """True when the autopilot had accepted the land command before the lost-link window began
        (its own record): from then on the landing is the autopilot's and needs nothing more."""
        window = next((w for w in windows if w["kind"] in LOST_LINK), None)
        if window is None:
            return False
        t_land = rec.first_command(MAV_CMD_NAV_LAND, rec.scenario_start or -math.inf)
        return t_land is not None and t_land < float(window["start_wall"])

    def origin(self, rec: Record, p: QuadParams) -> tuple[Pose | None, float | None, list[Figure]]:
        """The plan's origin (the first setpoint applied in OFFBOARD), when OFFBOARD began, and its checks."""
        t_off = rec.first_mode("OFFBOARD", rec.scenario_start or -math.inf)
        applied = [(t, target) for t, target in rec.applied() if t_off is not None and t >= t_off]
        if t_off is None or not applied:
            figures = [Figure("plan_origin_offset", None, "m", p.origin_limit_m, "<=",
                              "no setpoint applied in OFFBOARD: the flight never began")]
            return None, t_off, figures
        target = applied[0][1]
        origin = Pose(target[0], target[1], target[2], target[6])
        k = rec.at(t_off)
        offset = math.hypot(origin.x - rec.position[k][0], origin.y - rec.position[k][1])
        figures = [
            Figure("plan_origin_offset", offset, "m", p.origin_limit_m, "<=",
                   "the plan's origin (first setpoint applied in OFFBOARD) vs the ground truth there"),
            Figure("plan_origin_height_error", abs(-origin.z - p.height_m), "m", p.height_limit_m, "<=",
                   "the plan's height vs the scenario's"),
        ]
        return origin, t_off, figures

    def judge_flight(self, run: CellRun, rec: Record, p: QuadParams, windows: list[dict[str, Any]]) -> list[Figure]:
        """Takeoff, each command's goal, progress along the path, where the landing began."""
        kinds = run.spec.plan.kinds
        degraded = bool(kinds & UDP_FAULTS) or bool(kinds & LOST_LINK)
        position_limit = p.fault_position_limit_m if degraded else p.position_limit_m
        height_limit = p.fault_height_limit_m if degraded else p.height_limit_m
        script = SCRIPTS[run.spec.scenario]
        heights = -rec.position[:, 2]
        figures = [Figure("height_reached", float(np.max(heights)) if len(heights) else None, "m",
                          p.height_m - height_limit, ">=", "the highest the vehicle flew (ground truth): the takeoff")]
        origin, t_off, origin_figures = self.origin(rec, p)
        lost_window = min((w["start_wall"] for w in windows if w["kind"] in LOST_LINK), default=None)
        offboard_due = (rec.scenario_start or -math.inf) + OFFBOARD_BY_S
        if kinds & LOST_LINK and lost_window is not None and (
                (t_off is None and lost_window <= offboard_due) or (t_off is not None and t_off >= lost_window)):
            # the link was lost before OFFBOARD was due or reached: no plan is due; the origin is information
            origin_figures = [dataclasses.replace(f, limit=None) for f in origin_figures]
        figures += origin_figures
        goals = rebuild_goals(script, origin, self.command_config(p)) if origin is not None else []
        ends = command_ends(rec.applied(), goals) if goals else [None] * len(script)
        errors: list[float | None] = []
        heights_err: list[float | None] = []
        yaws: list[float | None] = []
        for k_goal, t_end in enumerate(ends):
            goal = goals[k_goal][1] if goals else None
            if t_end is None or goal is None:
                errors.append(None)
                heights_err.append(None)
                yaws.append(None)
                continue
            k = rec.at(t_end)
            pos = rec.position[k]
            errors.append(math.hypot(pos[0] - goal.x, pos[1] - goal.y))
            heights_err.append(abs(pos[2] - goal.z))
            yaws.append(math.degrees(abs(math.remainder(rec.yaw[k] - goal.yaw, 2 * math.pi))))
        lost = kinds & LOST_LINK
        window_start = min((w["start_wall"] for w in windows if w["kind"] in LOST_LINK), default=None)
        due = len(script)
        if lost:
            # only the commands whose rebuilt schedule ends before the link was lost are due
            t_plan = t_off if t_off is not None else (offboard_due if window_start is not None
                                                        and window_start > offboard_due else None)
            due = commands_due(script, self.command_config(p), p.settle_s, t_plan, window_start)
        reached = sum(1 for e, h, y in zip(errors[:due], heights_err[:due], yaws[:due], strict=True)
                      if e is not None and h is not None and y is not None
                      and e <= position_limit and h <= height_limit and y <= p.yaw_limit_deg)
        judged_errors = [e for e in errors[:due] if e is not None]
        judged_heights = [h for h in heights_err[:due] if h is not None]
        judged_yaws = [y for y in yaws[:due] if y is not None]
        complete = len(judged_errors) == due
        figures += [
            Figure("commands_reached", float(reached), "", float(due), ">=",
                   "commands whose rebuilt goal the vehicle reached (ground truth at the command's end in the "
                   "autopilot's setpoint record)" + (" before the link was lost" if lost else "")),
            Figure("position_error_max", max(judged_errors) if complete and judged_errors else None, "m",
                   position_limit if due else None, "<=", "ground truth vs the rebuilt goal at each command's end"),
            Figure("height_error_max", max(judged_heights) if complete and judged_heights else None, "m",
                   height_limit if due else None, "<=", "|z − planned z| at each command's end"),
            Figure("yaw_error_max", max(judged_yaws) if complete and judged_yaws else None, "deg",
                   p.yaw_limit_deg if due else None, "<=", "heading vs the rebuilt goal at each command's end"),
        ]
        if not lost:
            path = np.array([[origin.x, origin.y]] + [[g.x, g.y] for _, g in goals]) if origin is not None else None
            progress = None
            if path is not None and len(rec.truth_t):
                progress = path_progress(rec.position[:, :2], rec.position[:, 2], path, -p.height_m,
                                         position_limit, height_limit)
            if any(parse_command(name).name in ("FORWARD", "RIGHT", "LEFT") for name in script):
                figures.append(Figure("path_progress", progress, "", p.progress_min, ">=",
                                      "fraction of the script's path flown in order (within the position limit)"))
            t_land = rec.first_mode("AUTO.LAND", t_off if t_off is not None else math.inf)
            landing_error = None
            if t_land is not None and goals:
                k = rec.at(t_land)
                last = goals[-1][1]
                landing_error = math.hypot(rec.position[k][0] - last.x, rec.position[k][1] - last.y)
            figures.append(Figure("landing_position_error", landing_error, "m", position_limit, "<=",
                                  "where the landing began vs the last command's goal"))
        return figures

    def judge_stream(self, rec: Record, p: QuadParams) -> list[Figure]:
        """The offboard stream as the autopilot received it (kernel arrival times), OFFBOARD → landing."""
        t_off = rec.first_mode("OFFBOARD", rec.scenario_start or -math.inf)
        t_land = rec.first_command(MAV_CMD_NAV_LAND, t_off if t_off is not None else math.inf)
        period = 1.0 / p.setpoint_hz
        arrivals = rec.arrivals(t_off, t_land) if t_off is not None and t_land is not None else np.zeros(0)
        errors = period_errors_ms(arrivals, period)
        duration = (arrivals[-1] - arrivals[0]) if len(arrivals) > 1 else 0.0
        rate = (len(arrivals) - 1) / duration if duration > 0 else None
        failsafes = [r for r in rec.failsafes if t_off is not None and r.t >= t_off]
        return [
            Figure("setpoint_rate", rate, "Hz", p.rate_fraction_min * p.setpoint_hz, ">=",
                   "setpoints the autopilot received per second, OFFBOARD → land command"),
            *command_period_figures(errors, what="setpoints arriving at the autopilot (kernel receive times)",
                                    limit_ms=p.period_error_p99_limit_ms),
            Figure("setpoint_gap_max", float(np.max(np.diff(arrivals))) if len(arrivals) > 1 else None, "s",
                   p.offboard_loss_s / 2, "<=", "longest silence of the stream (half of COM_OF_LOSS_T)"),
            Figure("failsafes", float(len(failsafes)), "", 0.0, "<=",
                   "offboard-loss failsafes in flight (the daemon's own lateness would cause them)"),
        ]

    def judge_failsafe(self, rec: Record, p: QuadParams) -> list[Figure]:
        t_off = rec.first_mode("OFFBOARD", rec.scenario_start or -math.inf)
        first = next((r for r in rec.failsafes if t_off is not None and r.t >= t_off), None)
        latency = None if first is None else first.payload["seconds_after_last_setpoint"]
        k = rec.at(first.t) if first is not None else None
        airborne = None if k is None else float(-rec.position[k][2])
        applied_after = sum(1 for r in rec.setpoints if first is not None and r.t > first.t
                            and r.payload["outcome"] == "applied")
        origin, _t, _figures = self.origin(rec, p)
        first_goal_error = None
        if origin is not None:
            (_name, goal), = rebuild_goals(SCRIPTS["failsafe"][:1], origin, self.command_config(p))
            (t_end,) = command_ends([a for a in rec.applied() if first is None or a[0] < first.t], [("", goal)])
            if t_end is not None:
                k = rec.at(t_end)
                first_goal_error = math.hypot(rec.position[k][0] - goal.x, rec.position[k][1] - goal.y)
        return [
            Figure("offboard_reached", float(t_off is not None), "", 1.0, ">=", "the flight reached OFFBOARD"),
            Figure("first_goal_error", first_goal_error, "m", p.position_limit_m, "<=",
                   "the script's first command (forward 1 m) flown before the daemon was killed: ground truth vs "
                   "its rebuilt goal"),
            Figure("height_at_failsafe", airborne, "m", p.height_m - p.height_limit_m, ">=",
                   "the vehicle was flying at the scenario's height when the stream was lost"),
            Figure("failsafe_latency", latency, "s", p.offboard_loss_s + p.failsafe_margin_s, "<=",
                   "last setpoint → the autopilot leaves OFFBOARD (COM_OF_LOSS_T + margin)"),
            Figure("failsafe_latency_min", latency, "s", p.offboard_loss_s, ">=", "not before COM_OF_LOSS_T"),
            Figure("failsafe_mode_land", float(first is not None and first.payload["mode"] == "AUTO.LAND"), "", 1.0,
                   ">=", "COM_OBL_RC_ACT = 4: the failsafe lands"),
            Figure("setpoints_applied_after_failsafe", float(applied_after) if first is not None else None, "", 0.0,
                   "<=", "setpoints the autopilot flew after its failsafe"),
        ]

    def judge_unsigned(self, rec: Record, probe: Mapping[str, Any]) -> list[Figure]:
        """What the signed autopilot refused and accepted, from its own record."""
        refused_commands = sum(1 for r in rec.refused if r.payload["message"] in ("COMMAND_LONG", "SET_MODE"))
        refused_setpoints = sum(1 for r in rec.refused if r.payload["message"] == "SET_POSITION_TARGET_LOCAL_NED")
        unsigned_executed = sum(1 for r in rec.commands if not r.payload.get("signed", False))
        unsigned_setpoints = sum(1 for r in rec.setpoints if not r.payload.get("signed", False)
                                 and r.payload["outcome"] in ("applied", "accepted"))
        signed_arm = next((r.t for r in rec.commands if r.payload["command"] == MAV_CMD_COMPONENT_ARM_DISARM
                           and r.payload.get("signed") and r.payload["result"] == 0), None)
        first_arm = next((r.t for r in rec.arms if r.payload["armed"]), None)
        armed_unsigned = first_arm is not None and (signed_arm is None or first_arm < signed_arm)
        signed_ok = [r for r in rec.commands if r.payload.get("signed") and r.payload["result"] == 0]
        sent = probe.get("commands", 3) if isinstance(probe, Mapping) else 3
        return [
            Figure("unsigned_commands_refused", float(refused_commands), "", float(sent), ">=",
                   "unsigned arm, takeoff and mode change the signed autopilot refused"),
            Figure("unsigned_setpoints_refused", float(refused_setpoints), "", 1.0, ">=",
                   "unsigned offboard setpoints refused"),
            Figure("unsigned_commands_executed", float(unsigned_executed), "", 0.0, "<=",
                   "commands the autopilot handled without a signature"),
            Figure("unsigned_setpoints_taken", float(unsigned_setpoints), "", 0.0, "<=",
                   "setpoints the autopilot took without a signature"),
            Figure("armed_by_unsigned", float(armed_unsigned), "", 0.0, "<=",
                   "the vehicle armed before a signed arm command"),
            Figure("signed_arm_accepted", float(any(r.payload["command"] == MAV_CMD_COMPONENT_ARM_DISARM
                                                    for r in signed_ok)), "", 1.0, ">=", "the same arm, signed"),
            Figure("signed_takeoff_accepted", float(any(r.payload["command"] == MAV_CMD_NAV_TAKEOFF
                                                        for r in signed_ok)), "", 1.0, ">=",
                   "the same takeoff, signed"),
        ]

    def judge_lost_link(self, rec: Record, p: QuadParams, windows: list[dict[str, Any]],
                        kinds: frozenset[str], landing_before_loss: bool = False) -> list[Figure]:
        """A lost link in flight: the autopilot's failsafe (in OFFBOARD), nothing taken back, the
        daemon's landing command once the link is back (not needed when the autopilot was already
        landing: ``landing_before_loss``), the stream stopped and not resumed."""
        window = next((w for w in windows if w["kind"] in LOST_LINK), None)
        if window is None:
            return [Figure("lost_link_window", None, "", 1.0, ">=", "the window never started")]
        start, end = float(window["start_wall"]), float(window["end_wall"] or rec.truth_t[-1])
        t_off = rec.first_mode("OFFBOARD", rec.scenario_start or -math.inf)
        in_offboard = t_off is not None and t_off < start and not any(
            r.t < start and r.t > t_off and r.payload["mode"] != "OFFBOARD" for r in rec.modes)
        first = next((r for r in rec.failsafes if r.t >= start), None)
        failsafe_t = math.inf if first is None else first.t
        reentries = sum(1 for r in rec.modes if r.t > min(failsafe_t, end) and r.payload["mode"] == "OFFBOARD")
        applied_after = sum(1 for r in rec.setpoints
                            if r.t > min(failsafe_t, end) and r.payload["outcome"] == "applied")
        safe = [r.t for r in rec.commands if r.t >= end and r.payload["command"] in (MAV_CMD_NAV_LAND,
                                                                                     MAV_CMD_COMPONENT_ARM_DISARM)]
        def on_ground_disarmed(t: float) -> bool:
            k = rec.at(t)
            return bool(rec.truth[k]["landed"]) and not rec.truth[k]["armed"]

        # nothing left to command when the vehicle is down and disarmed by the end of the window, or
        # by the time the daemon is given to react (the failsafe landing finished meanwhile)
        no_land_needed = (landing_before_loss or on_ground_disarmed(end)
                          or on_ground_disarmed(end + p.link_return_reaction_s))
        figures = [
            Figure("failsafes_before_fault", float(sum(1 for r in rec.failsafes if r.t < start)), "", 0.0, "<=",
                   "no failsafe before the link was lost"),
            Figure("offboard_reentries", float(reentries), "", 0.0, "<=",
                   "OFFBOARD entered again after the link was lost (control taken back)"),
            Figure("setpoints_applied_after_loss", float(applied_after), "", 0.0, "<=",
                   "setpoints the autopilot flew after its failsafe or the link's return"),
            Figure("daemon_land_after_link_return", None if no_land_needed else
                   (safe[0] - end if safe else None), "s",
                   None if no_land_needed else p.link_return_reaction_s, "<=",
                   "link back → the daemon's land/disarm command reaches the autopilot (not judged when "
                   "the vehicle had landed, or was landing on the autopilot's land command, before)"),
        ]
        if in_offboard:
            latency = None if first is None else first.payload["seconds_after_last_setpoint"]
            bound = p.offboard_loss_s + p.failsafe_margin_s
            figures += [
                Figure("failsafe_latency", latency, "s", bound, "<=",
                       "last setpoint → the autopilot leaves OFFBOARD (COM_OF_LOSS_T + margin)"),
                Figure("failsafe_latency_min", latency, "s", p.offboard_loss_s, ">=", "not before COM_OF_LOSS_T"),
                Figure("failsafe_mode_land", float(first is not None and first.payload["mode"] == "AUTO.LAND"), "",
                       1.0, ">=", "COM_OBL_RC_ACT = 4: the failsafe lands"),
            ]
        if "device_silent" in kinds:
            arrivals = [r.t for r in rec.setpoints if start <= r.t < end]
            stop_after = (max(arrivals) - start) if arrivals else 0.0
            figures += [
                Figure("daemon_stream_stop_after_silence", stop_after, "s", p.interruption_s + p.stream_stop_margin_s,
                       "<=", "silence starts → the daemon's last setpoint (its interruption time + margin)"),
                Figure("setpoints_after_silence", float(sum(1 for r in rec.setpoints if r.t >= end)), "", 0.0, "<=",
                       "setpoints sent after the autopilot spoke again (the daemon does not resume)"),
            ]
        return figures

    def judge_windows(self, run: CellRun, windows: list[dict[str, Any]]) -> list[Figure]:
        kinds = run.spec.plan.kinds - {"cpu_load"}
        planned = [w for w in run.spec.plan.windows if w.kind in kinds]
        if not planned:
            return []
        reached = [w for w in windows if w["kind"] in kinds]
        affected = sum(int(v) for w in reached for k, v in w.items()
                       if isinstance(v, int | float) and not isinstance(v, bool) and
                       k.endswith(("_blocked", "_lost", "_duplicated", "_reordered", "_delayed", "messages_changed",
                                   "received_discarded", "_partitioned")))
        figures = [Figure("fault_windows_reached", float(len(reached)), "", float(len(planned)), ">=",
                          "every planned window happened (relay and simulator records)")]
        if kinds - {"body_stuck"}:
            figures.append(Figure("fault_events", float(affected), "", 1.0, ">=",
                                  "datagrams/messages the fault acted on (it really happened)"))
        return figures

    def daemon_figures(self, run: CellRun) -> list[Figure]:
        """What the daemon says about itself: information only."""
        health = read_json(run.health_path) if run.health_path.exists() else {}
        rt = health.get("realtime") or {}
        out = [
            Figure("daemon_commands_done", _num(health.get("commands_done")), "", source="daemon",
                   description="commands the daemon reports finished"),
            Figure("daemon_position_error_max", _num(health.get("position_error_max_m")), "m", source="daemon"),
            Figure("daemon_setpoint_rate", _num(health.get("setpoint_rate_hz")), "Hz", source="daemon"),
            Figure("daemon_setpoint_jitter_p99", _num(health.get("setpoint_jitter_p99_ms")), "ms", source="daemon"),
            Figure("daemon_datagrams_refused", _num(health.get("datagrams_refused")), "", source="daemon",
                   description="datagrams from another address than the bound peer"),
            Figure("daemon_realtime_fifo", None if not rt else float(rt.get("policy") == "fifo"), "", source="daemon",
                   description=str(rt.get("fallback_reason") or rt.get("policy") or "")),
        ]
        return out

    # ---- windows and plots
    def windows(self, run: CellRun, sim: Mapping[str, list]) -> list[dict[str, Any]]:
        """The fault windows as they happened (relay and simulator records), with wall-clock bounds."""
        end_wall = sim["/sim/quad/ground_truth"][-1].t if sim.get("/sim/quad/ground_truth") else time.time()
        entries: list[dict[str, Any]] = []
        for record in run.extra.get("relay_windows", []):
            if record.get("started_wall") is not None:
                entries.append({**record, "start_wall": record["started_wall"],
                                "end_wall": record["ended_wall"] or end_wall})
        latest: dict[int, dict] = {}
        for record in sim.get("/sim/fault", []):
            latest[int(record.payload["index"])] = record.payload
        for index in sorted(latest):
            record = latest[index]
            if record.get("started_wall") is not None:
                entries.append({**record, "start_wall": record["started_wall"],
                                "end_wall": record["ended_wall"] or end_wall})
        zero = run.t_start_wall or (sim["/sim/quad/ground_truth"][0].t if sim.get("/sim/quad/ground_truth") else 0)
        axis = windows_on_axis([{k: v for k, v in e.items() if k not in ("start_wall", "end_wall")} for e in entries],
                               zero, "record")
        if entries:
            (run.out_dir / "faults.json").write_text(json.dumps(axis, indent=1) + "\n")
        return entries

    def plot(self, run: CellRun) -> list[Path]:
        """Top view of the flown path with the rebuilt goals; height and flight modes over time."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rec = Record.of(run.sim_topics())
        if not len(rec.truth_t):
            return []
        p: QuadParams = run.params
        origin, _t_off, _ = self.origin(rec, p)
        goals = rebuild_goals(SCRIPTS[run.spec.scenario], origin, self.command_config(p)) if origin else []
        t0 = run.t_start_wall or float(rec.truth_t[0])
        paths = []
        fig, ax = plt.subplots(figsize=(5.5, 5))
        ax.plot(rec.position[:, 1], rec.position[:, 0], "C0", lw=1.5, label="flown (simulator ground truth)")
        if goals:
            g = np.array([[goal.x, goal.y] for _, goal in goals])
            ax.plot(g[:, 1], g[:, 0], "k+", ms=10, mew=1.5, label="rebuilt goal of each command")
        ax.set_aspect("equal")
        ax.set_xlabel("east y (m)")
        ax.set_ylabel("north x (m)")
        ax.set_title(f"{run.spec.name}: path (top view)", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        paths.append(run.out_dir / "path.png")
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7.5, 3.2))
        t = rec.truth_t - t0
        ax.plot(t, -rec.position[:, 2], "C2", label="height (ground truth)")
        for record in rec.modes:
            ax.axvline(record.t - t0, color="grey", lw=0.6, ls=":")
            ax.text(record.t - t0, 0.02, record.payload["mode"], rotation=90, fontsize=6, va="bottom", color="grey")
        for w in self.windows(run, run.sim_topics()):
            ax.axvspan(w["start_wall"] - t0, w["end_wall"] - t0, color="C3", alpha=0.15, lw=0)
        ax.set_xlabel("time from the scenario's start (s)")
        ax.set_ylabel("height (m)")
        ax.set_title(f"{run.spec.name}: height and flight modes", fontsize=10)
        ax.grid(alpha=0.3)
        paths.append(run.out_dir / "height.png")
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
        return paths


def _num(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def commands_due(script: Sequence[str], commands: QuadCommandConfig, settle_s: float, t_off: float | None,
                 before: float | None, margin_s: float = 0.5) -> int:
    """How many commands of ``script`` the rebuilt schedule (from OFFBOARD, one heartbeat period for
    the daemon to see it, each command's duration and settle time) finishes before ``before``."""
    if t_off is None or before is None:
        return 0
    t = t_off + HEARTBEAT_PERIOD_S + margin_s
    due = 0
    start = Pose(0.0, 0.0, -commands.height_m, 0.0)
    for name in script:
        trajectory = plan_command(parse_command(name), start, commands)
        start = trajectory.goal
        t += trajectory.duration + settle_s
        if t > before:
            break
        due += 1
    return due


def judge_setpoint_stream(rec: Record, windows: list[dict[str, Any]], p: QuadParams) -> list[Figure]:
    """The stream as the autopilot received it during degrading link windows, up to the landing:
    rate per 1 s bin, longest gap, latency, and stale (reordered) setpoints it applied."""
    lands = [r.t for r in rec.commands if r.payload["command"] == MAV_CMD_NAV_LAND]
    t_off = rec.first_mode("OFFBOARD", rec.scenario_start or -math.inf)
    stream_end = min(lands) if lands else (rec.truth_t[-1] if len(rec.truth_t) else math.inf)
    rates, gaps, latencies = [], [], []
    for window in windows:
        if window["kind"] not in UDP_FAULTS:
            continue
        start = max(float(window["start_wall"]), t_off if t_off is not None else math.inf)
        end = min(float(window["end_wall"]), stream_end)
        if not start < end:  # OFFBOARD never reached, or only after the window: no stream to judge in it
            continue
        times = [r.t for r in rec.setpoints if start <= r.t < end and r.payload["outcome"] != "dropped"]
        edges = np.arange(start, end - 1.0 + 1e-9, 1.0)
        rates += [sum(1 for t in times if e <= t < e + 1.0) for e in edges]
        if len(times) > 1:
            gaps.append(float(np.max(np.diff(times))))
        latencies += [_ms_difference(r.payload["received_ms"], r.payload["time_boot_ms"]) for r in rec.setpoints
                      if start <= r.t < end]
    newest: int | None = None
    stale, stale_max, repeated = 0, 0.0, 0
    seen: set[int] = set()
    for record in rec.setpoints:
        if record.payload["outcome"] != "applied":
            continue
        stamp = int(record.payload["time_boot_ms"])
        if stamp in seen:
            repeated += 1
        seen.add(stamp)
        if newest is None or _ms_difference(stamp, newest) > 0:
            newest = stamp
        elif _ms_difference(newest, stamp) > 0:
            stale += 1
            stale_max = max(stale_max, float(_ms_difference(newest, stamp)))
    after_land = [r for r in rec.modes if lands and r.t > min(lands) and r.payload["mode"] != "AUTO.LAND"]
    figures = [
        Figure("failsafes", float(len(rec.failsafes)), "", 0.0, "<=", "the degraded link must not trip the failsafe"),
        Figure("autopilot_setpoint_rate_min", float(min(rates)) if rates else None, "Hz",
               p.autopilot_rate_floor_hz, ">=", "setpoints the autopilot received, slowest 1 s bin"),
        Figure("autopilot_setpoint_gap_max", max(gaps) if gaps else None, "s", p.offboard_loss_s / 2, "<=",
               "longest silence of the stream at the autopilot (half of COM_OF_LOSS_T)"),
        Figure("setpoint_latency_p50", float(np.percentile(latencies, 50)) if latencies else None, "ms",
               description="daemon's time_boot_ms (CLOCK_MONOTONIC) → arrival at the autopilot, same host"),
        Figure("setpoint_latency_p95", float(np.percentile(latencies, 95)) if latencies else None, "ms"),
        Figure("stale_setpoints_applied", float(stale), "", description="setpoints applied after a newer one"),
        Figure("stale_setpoint_age_max", stale_max, "ms", p.stale_setpoint_limit_ms, "<=",
               "how much older than the newest applied one a stale setpoint was"),
        Figure("setpoints_applied_twice", float(repeated), "", description="duplicated datagrams (idempotent)"),
        Figure("mode_changes_after_land", float(len(after_land)), "", 0.0, "<=",
               "no late or repeated command takes the vehicle out of AUTO.LAND"),
    ]
    for window in windows:
        if window["kind"] == "delay" and latencies:
            low = float(window.get("delay_ms", 50.0)) - float(window.get("jitter_ms", 0.0))
            figures.append(Figure("setpoint_latency_p50_min", float(np.percentile(latencies, 50)), "ms",
                                  low if "delay_ms" in window else 40.0, ">=",
                                  "the delay reached the autopilot (delay − jitter)"))
            break
    return figures


def wait_landed(record: Path, run: CellRun, timeout_s: float) -> bool:
    """Poll the simulator's record until its vehicle is landed and disarmed (True) or ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if run.sim is not None and not run.sim.alive():
            raise ProcessFailedError(f"the simulator exited ({run.sim.returncode()}):\n{run.sim.log_tail()}")
        truth = None
        if record.exists():
            for r in read_telemetry(record):
                if r.topic == "/sim/quad/ground_truth":
                    truth = r.payload
        if truth is not None and truth["landed"] and not truth["armed"]:
            return True
        time.sleep(1.0)
    return False


def send_unsigned_probe(port: int, height_m: float, timeout_s: float = 10.0) -> dict[str, Any]:
    """Play an unsigned sender on the signed link before the daemon starts: on the daemon's port,
    learn the autopilot's address from its heartbeat, then send an unsigned arm, takeoff and OFFBOARD
    mode change and 1 s of setpoints (each command twice). Returns what was sent."""
    from pymavlink import mavutil

    import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191,
                                      dialect="common")
    mav = mavutil.mavlink
    try:
        deadline = time.monotonic() + timeout_s
        heard = False
        while time.monotonic() < deadline and not heard:
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            heard = msg is not None and msg.get_srcSystem() == 1
        if not heard:
            return {"commands": 0, "setpoints": 0, "error": "no heartbeat from the autopilot"}
        nan = float("nan")
        sent_commands = 0
        for command, params in ((mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, nan, nan, nan, nan, nan, nan)),
                                (mav.MAV_CMD_NAV_TAKEOFF, (nan,) * 7),
                                (mav.MAV_CMD_DO_SET_MODE, (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0,
                                                           nan, nan, nan, nan))):
            for attempt in range(2):
                conn.mav.command_long_send(1, 1, command, attempt, *params)
                sent_commands += 1
                time.sleep(0.1)
        setpoints = 0
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            conn.mav.set_position_target_local_ned_send(int(time.monotonic() * 1000) & 0xFFFFFFFF, 1, 1,
                                                        mav.MAV_FRAME_LOCAL_NED, 2552, 0.0, 0.0, -height_m,
                                                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            setpoints += 1
            time.sleep(1 / 30)
        time.sleep(0.3)
        return {"commands": sent_commands, "setpoints": setpoints}
    finally:
        conn.close()


__all__ = ["FLYING", "SCENARIOS", "SCRIPTS", "WRONG_SCRIPTS", "QuadHarness", "QuadParams", "Record",
           "command_ends", "commands_due", "path_progress", "rebuild_goals"]
