"""Quadrotor HIL scenarios: ``jetbridge sim quad`` and ``jetbridge daemon quad`` as two processes.

Scenarios (each judged from the simulator's ground truth and logs, never the daemon's word):

- ``square``: takeoff, forward 1 m / turn right 90° four times, land. Position error after
  each forward command (ground truth vs the planned goal), hover-height error, landed at the
  end, setpoint rate.
- ``failsafe``: the daemon is killed (SIGKILL: no goodbye) in offboard flight; the autopilot
  must leave OFFBOARD within COM_OF_LOSS_T plus a margin and land (COM_OBL_RC_ACT = 4).
- ``unsigned``: the simulator requires MAVLink 2 signing, the daemon has no key: its arm
  command must be refused (no ACK, counted by the simulator) and the vehicle never arms.
- ``takeoff-land``: take off, hold, land, in the chosen world.

Faults (:data:`FAULT_NAMES`, for the flying scenarios square and takeoff-land). Window times
count from the scenario start, the daemon's command script in OFFBOARD: the simulator takes its
t = 0 (device faults) from its autopilot's first OFFBOARD entry; the harness starts the relay's
clock (link faults) when the daemon's health file reports its first command, which follows
within one heartbeat. ``faults.json`` has the windows as they really were.

- ``udp-partition``: the MAVLink link (a :class:`~hil.proxies.udp_relay.UdpRelay` between the
  two processes) passes nothing either way for 2 s from t = 2 s. Expected: the autopilot leaves
  OFFBOARD (COM_OBL_RC_ACT = 4: AUTO.LAND) within COM_OF_LOSS_T + margin of the last setpoint
  and of the partition's start; once the link is back the daemon sees the mode in the heartbeat,
  does not take control back (no OFFBOARD again, no setpoint applied after the failsafe),
  confirms the landing with a land (or disarm) command within a heartbeat period + margin and
  exits 5; the vehicle ends landed and disarmed.
- ``udp-loss``: 20 % of the datagrams lost both ways for 10 s: the square is flown within looser
  limits, no failsafe, and the stream the autopilot receives stays above a rate floor (per 1 s
  bin) with no gap near COM_OF_LOSS_T.
- ``udp-delay``: 80 ± 20 ms each way (order kept), the whole flight: the square within looser
  limits, no failsafe, the measured setpoint latency (sender's time_boot_ms vs arrival, same
  host clock) shows the delay.
- ``udp-duplicate-reorder``: 20 % duplicated and 20 % held back past the next 2 datagrams, the
  whole flight (landing commands included): stale setpoints the autopilot applied are at most
  a few stream periods old, no mode change after the landing command, the square within looser
  limits.
- ``autopilot-silent``: the flight controller stops sending and answering for 4 s from t = 2 s
  (device_silent, in the simulator). Expected: its failsafe (the setpoints are lost too); the
  daemon notices the silence after its link timeout (3 s), stops its stream (measured from the
  setpoints arriving at the simulator) and exits non-zero; nothing takes OFFBOARD back; landed.
- ``range-stuck`` / ``position-noisy``: the range finder reading frozen / 5 cm noise on the local
  position the daemon receives, the whole flight. The daemon flies the plan's position setpoints
  and uses the range finder for nothing: the square must be as good as without the fault.

Every fault cell writes ``faults.json`` (the windows as they happened, on the plots' time axis:
seconds from the simulator's first ground-truth sample, with what each window did) and shades
the windows in its plots.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.mavlink.signing import write_signing_key
from faults.plans import DEVICE_FAULTS, NO_FAULT, FaultPlan, FaultWindow
from hil.mwor_run import jetbridge_command
from hil.process import (
    ManagedProcess,
    ProcessFailedError,
    check_alive,
    free_udp_port,
    read_json,
    stop_all,
    wait_for_endpoints,
    wait_for_health_state,
)
from hil.proxies.udp_relay import UDP_FAULTS, UdpRelay, windows_on_axis
from hil.report import CellResult, Figure
from onboard.control.quad_commands import QuadCommandConfig
from onboard.daemons.quad import FlightConfig, LinkConfig, OutputConfig, QuadConfig
from onboard.runtime.config import dump_config
from onboard.runtime.telemetry import read_telemetry

SCENARIOS = ("square", "failsafe", "unsigned", "takeoff-land")
SCENARIO_NAMES = SCENARIOS
SQUARE_SCRIPT = ("forward", "turn_right") * 4
FLYING_SCENARIOS = ("square", "takeoff-land")
MAV_CMD_NAV_LAND = 21
MAV_CMD_COMPONENT_ARM_DISARM = 400
DAEMON_LINK_TIMEOUT_S = 3.0  # drivers.mavlink.client.MavlinkConfig.link_timeout_s
HEARTBEAT_PERIOD_S = 1.0


@dataclass(frozen=True)
class QuadFault:
    """A catalogue fault: its windows with their default timing and parameters."""

    name: str
    description: str
    windows: tuple[FaultWindow, ...]


FAULTS: dict[str, QuadFault] = {f.name: f for f in (
    QuadFault("udp-partition", "MAVLink link partitioned both ways in offboard flight",
              (FaultWindow("partition", 2.0, 2.0),)),
    QuadFault("udp-loss", "20 % datagram loss both ways",
              (FaultWindow("loss", 0.0, 10.0, {"rate": 0.2}),)),
    QuadFault("udp-delay", "80 ± 20 ms datagram delay both ways, order kept",
              (FaultWindow("delay", 0.0, math.inf, {"delay_ms": 80.0, "jitter_ms": 20.0, "keep_order": 1.0}),)),
    QuadFault("udp-duplicate-reorder", "20 % duplicated, 20 % reordered (past the next 2) both ways",
              (FaultWindow("duplicate", 0.0, math.inf, {"rate": 0.2, "copies": 1.0}),
               FaultWindow("reorder", 0.0, math.inf, {"rate": 0.2, "after": 2.0}))),
    QuadFault("autopilot-silent", "the flight controller stops sending and answering",
              (FaultWindow("device_silent", 2.0, 4.0),)),
    QuadFault("range-stuck", "the range finder reading frozen",
              (FaultWindow("sensor_stuck", 0.0, math.inf, {"sensor": 0.0}),)),
    QuadFault("position-noisy", "Gaussian noise on the local position the companion receives",
              (FaultWindow("sensor_noisy", 0.0, math.inf, {"sensor": 1.0, "sigma_m": 0.05}),)),
)}
FAULT_NAMES: tuple[str, ...] = ("none", *FAULTS)


def fault_plan(name: str, seed: int = 0, fault_params: Mapping[str, Any] | None = None) -> FaultPlan:
    """The catalogue fault ``name`` as a plan; ``fault_params`` overrides start_s, duration_s and
    the windows' own parameters (a parameter applies to every window that has it)."""
    if name == "none":
        if fault_params:
            raise ValueError("fault_params given for fault 'none'")
        return FaultPlan("none", (), seed)
    if name not in FAULTS:
        raise ValueError(f"unknown quad fault {name!r}; known: {', '.join(FAULT_NAMES)}")
    windows = FAULTS[name].windows
    overrides = dict(fault_params or {})
    allowed = {"start_s", "duration_s"} | {key for w in windows for key in w.params}
    for key, value in overrides.items():
        if key not in allowed:
            raise ValueError(f"fault {name}: unknown parameter {key!r}; known: {', '.join(sorted(allowed))}")
        if key == "duration_s" and value is None:
            continue
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ValueError(f"fault {name}: {key} must be a number, got {value!r}")
    out = []
    for window in windows:
        duration = overrides.get("duration_s", window.duration_s)
        out.append(FaultWindow(window.kind, float(overrides.get("start_s", window.start_s)),
                               math.inf if duration is None else float(duration),
                               {k: float(overrides.get(k, v)) for k, v in window.params.items()}))
    return FaultPlan(name, tuple(out), seed)


@dataclass(frozen=True)
class QuadRunSpec:
    """One quadrotor cell: scenario, vehicle model and world, and the pass criteria (m, s)."""

    scenario: str = "square"
    vehicle: str = "pybullet"
    world: str = "room"
    height_m: float = 1.0
    speed_mps: float = 0.5
    position_limit_m: float = 0.15
    height_limit_m: float = 0.15
    offboard_loss_s: float = 1.0
    failsafe_margin_s: float = 0.3
    startup_timeout_s: float = 60.0
    mission_timeout_s: float = 120.0
    fault: FaultPlan = field(default=NO_FAULT)
    seed: int = 0
    #: Limits of the fault cells: position/height error of a square flown over a degraded link
    #: (m), the daemon's reaction once the link is back (s), the margin on its link timeout (s),
    #: the autopilot's per-second setpoint rate floor (Hz), the age of a stale setpoint (ms).
    fault_position_limit_m: float = 0.3
    fault_height_limit_m: float = 0.25
    link_return_reaction_s: float = 2.5
    link_timeout_margin_s: float = 0.6
    autopilot_rate_floor_hz: float = 10.0
    stale_setpoint_limit_ms: float = 150.0
    landing_wait_s: float = 20.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if not isinstance(self.fault, FaultPlan):
            raise ValueError(f"fault must be a FaultPlan, got {self.fault!r}")
        if self.fault.windows and self.scenario not in FLYING_SCENARIOS:
            raise ValueError(f"fault {self.fault.name!r} needs offboard flight: scenario square or takeoff-land, "
                             f"not {self.scenario!r}")
        unknown = self.fault.kinds - UDP_FAULTS - DEVICE_FAULTS
        if unknown:
            raise ValueError(f"the quadrotor cell cannot inject {', '.join(sorted(unknown))}")

    @property
    def name(self) -> str:
        name = f"quad-{self.scenario}-{self.world}-{self.vehicle}"
        if self.fault.name != "none":
            name += f"-{self.fault.name}"
        if self.seed:
            name += f"-s{self.seed}"
        return name

    @property
    def script(self) -> tuple[str, ...]:
        if self.scenario == "square":
            return SQUARE_SCRIPT
        if self.scenario == "failsafe":
            return ("forward",) * 20  # long enough to be killed in flight
        return ("stop",)


_FIXED_FIELDS = ("scenario", "fault", "seed")


def cell_spec(scenario: str, fault: str = "none", seed: int = 0, params: Mapping[str, Any] | None = None,
              fault_params: Mapping[str, Any] | None = None) -> QuadRunSpec:
    """The RunSpec of one matrix cell (see the HIL cell contract); ValueError names what is wrong."""
    if scenario not in SCENARIO_NAMES:
        raise ValueError(f"unknown quad scenario {scenario!r}; known: {', '.join(SCENARIO_NAMES)}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    spec_fields = {f.name: f for f in dataclasses.fields(QuadRunSpec)}
    overrides: dict[str, Any] = {}
    for key, value in (params or {}).items():
        if key not in spec_fields or key in _FIXED_FIELDS:
            known = sorted(set(spec_fields) - set(_FIXED_FIELDS))
            raise ValueError(f"unknown quad parameter {key!r}; known: {', '.join(known)}")
        default = spec_fields[key].default
        if isinstance(default, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            value = float(value) if ok else value
        else:
            ok = isinstance(value, type(default)) and not (isinstance(value, bool) and not isinstance(default, bool))
        if not ok:
            raise ValueError(f"quad parameter {key} must be a {type(default).__name__}, got {value!r}")
        overrides[key] = value
    return QuadRunSpec(scenario=scenario, fault=fault_plan(fault, seed, fault_params), seed=seed, **overrides)


def daemon_config(connection: str, out_dir: Path, spec: QuadRunSpec) -> QuadConfig:
    return QuadConfig(
        link=LinkConfig(connection=connection, autopilot_timeout_s=spec.startup_timeout_s,
                        position_timeout_s=spec.startup_timeout_s),
        flight=FlightConfig(script=spec.script, settle_s=1.0),
        commands=QuadCommandConfig(speed_mps=spec.speed_mps, turn_deg=90.0, yaw_rate_dps=60.0,
                                   height_m=spec.height_m, stop_s=2.0),
        output=OutputConfig(tlog=out_dir / "flight.tlog", telemetry=out_dir / "daemon.mcap",
                            health=out_dir / "health.json"))


def _topics(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for record in read_telemetry(path):
        out.setdefault(record.topic, []).append(record)
    return out


def _ground_truth(sim: dict[str, list]) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    records = sim.get("/sim/quad/ground_truth", [])
    t = np.array([r.t for r in records])
    position = np.array([r.payload["position_ned"] for r in records]) if records else np.zeros((0, 3))
    return t, position, [r.payload for r in records]


def _takes_control_away(spec: QuadRunSpec) -> bool:
    """A fault that ends the offboard mission (the autopilot's failsafe takes over)."""
    return bool(spec.fault.kinds & {"partition", "device_silent"})


def judge(out_dir: Path, spec: QuadRunSpec, daemon_code: int | None,
          windows: list[dict[str, Any]] | None = None) -> list[Figure]:
    sim = _topics(out_dir / "sim.mcap")
    _t, position, truth = _ground_truth(sim)
    figures: list[Figure] = []
    ever_armed = any(p["armed"] for p in truth)
    collided = any(p["collision"] for p in truth)
    landed_at_end = bool(truth) and truth[-1]["landed"] and not truth[-1]["armed"]
    summaries = sim.get("/sim/summary", [])
    summary = summaries[-1].payload if summaries else {}
    figures += [
        Figure("sim_real_time_factor", summary.get("real_time_factor"), "", 0.95, ">=",
               "simulated time / wall time of the simulator process"),
        Figure("sim_physics_headroom", summary.get("physics_headroom"), "×",
               description="simulated time / compute time of the vehicle's physics"),
    ]
    link_fault = bool(spec.fault.kinds & UDP_FAULTS)
    position_limit = spec.fault_position_limit_m if link_fault else spec.position_limit_m
    height_limit = spec.fault_height_limit_m if link_fault else spec.height_limit_m
    if spec.scenario in FLYING_SCENARIOS and _takes_control_away(spec):
        figures += [
            Figure("landed_and_disarmed", float(landed_at_end), "", 1.0, ">=", "at the end of the run"),
            Figure("collisions", float(collided), "", 0.0, "<=", "contact with the world in flight"),
        ]
    elif spec.scenario in FLYING_SCENARIOS:
        daemon = _topics(out_dir / "daemon.mcap") if (out_dir / "daemon.mcap").exists() else {}
        done = [r for r in daemon.get("/quad/event", []) if r.payload.get("event") == "command done"]
        truth_t = np.array([r.t for r in sim.get("/sim/quad/ground_truth", [])])
        errors, heights = [], []
        for record in done:
            if not len(truth_t):
                break
            k = int(np.clip(np.searchsorted(truth_t, record.t), 0, len(truth_t) - 1))
            goal = record.payload["goal"]
            errors.append(float(math.hypot(position[k][0] - goal[0], position[k][1] - goal[1])))
            heights.append(float(abs(position[k][2] - goal[2])))
        forward = [e for e, r in zip(errors, done, strict=True) if r.payload["command"] == "forward"]
        figures += [
            Figure("commands_completed", float(len(done)), "", float(len(spec.script)), ">=",
                   "commands the daemon finished (judged from its event log)"),
            Figure("position_error_max", max(errors) if errors else None, "m", position_limit, "<=",
                   "ground truth vs the planned goal after each command (settled 1 s)"),
            Figure("forward_end_error_max", max(forward) if forward else None, "m",
                   description="the same for the 1 m forward commands only"),
            Figure("height_error_max", max(heights) if heights else None, "m", height_limit, "<=",
                   "constant-height flight: |z − planned z| after each command"),
            Figure("landed_and_disarmed", float(landed_at_end), "", 1.0, ">=", "at the end of the run"),
            Figure("collisions", float(collided), "", 0.0, "<=", "contact with the world in flight"),
            Figure("daemon_exit_code", daemon_code, "", 0.0, "<=", "0 = mission completed and landed"),
        ]
        health = read_json(out_dir / "health.json") if (out_dir / "health.json").exists() else {}
        figures += [
            Figure("setpoint_rate", health.get("setpoint_rate_hz"), "Hz", 20.0, ">=", "offboard stream rate"),
            Figure("setpoint_jitter_p99", health.get("setpoint_jitter_p99_ms"), "ms",
                   description="|interval − period| of the stream, 99th percentile"),
            Figure("command_round_trip_max", health.get("command_round_trip_max_ms"), "ms",
                   description="COMMAND_LONG → COMMAND_ACK, slowest"),
        ]
    elif spec.scenario == "failsafe":
        events = sim.get("/sim/quad/failsafe", [])
        latency = events[0].payload["seconds_after_last_setpoint"] if events else None
        figures += [
            Figure("failsafe_latency", latency, "s", spec.offboard_loss_s + spec.failsafe_margin_s, "<=",
                   "last setpoint → the autopilot leaves OFFBOARD (COM_OF_LOSS_T + margin)"),
            Figure("failsafe_latency_min", latency, "s", spec.offboard_loss_s, ">=",
                   "not before COM_OF_LOSS_T"),
            Figure("landed_and_disarmed", float(landed_at_end), "", 1.0, ">=", "failsafe action: land"),
            Figure("collisions", float(collided), "", 0.0, "<=", "contact with the world in flight"),
        ]
    else:  # unsigned
        refused = summary.get("refused_unsigned")
        figures += [
            Figure("refused_unsigned", refused, "", 1.0, ">=", "unsigned messages the signed link refused"),
            Figure("ever_armed", float(ever_armed), "", 0.0, "<=", "the vehicle must never arm"),
            Figure("daemon_exit_code", daemon_code, "", 4.0, ">=", "4 = a command got no acceptance"),
        ]
    if spec.fault.windows:
        figures += judge_faults(sim, spec, daemon_code, windows or [])
    return figures


# ---------------------------------------------------------------------------- fault judging
def _since(records: list, t: float) -> list:
    return [r for r in records if r.t >= t]


def _window_end(window: Mapping[str, Any], fallback: float) -> float:
    end = window.get("end_wall")
    return fallback if end is None else float(end)


def _ms_difference(a: int, b: int) -> int:
    """a − b for 32-bit millisecond stamps that may wrap."""
    return (int(a) - int(b) + 2**31) % 2**32 - 2**31


def judge_failsafe_on_lost_stream(sim: Mapping[str, list], window: Mapping[str, Any],
                                  spec: QuadRunSpec) -> list[Figure]:
    """The setpoint stream stops reaching the autopilot at the window's start: it must leave
    OFFBOARD within COM_OF_LOSS_T + margin, not before, and nothing may take OFFBOARD back."""
    start = float(window["start_wall"])
    failsafes = sim.get("/sim/quad/failsafe", [])
    first = next(iter(_since(failsafes, start)), None)
    latency = None if first is None else first.payload["seconds_after_last_setpoint"]
    bound = spec.offboard_loss_s + spec.failsafe_margin_s
    failsafe_t = math.inf if first is None else first.t
    reentries = sum(1 for r in sim.get("/sim/quad/mode", []) if r.t > failsafe_t and r.payload["mode"] == "OFFBOARD")
    applied = sum(1 for r in sim.get("/sim/quad/setpoint", [])
                  if r.t > failsafe_t and r.payload["outcome"] == "applied")
    return [
        Figure("failsafes_before_fault", float(sum(1 for r in failsafes if r.t < start)), "", 0.0, "<=",
               "no failsafe before the stream was cut"),
        Figure("failsafe_latency", latency, "s", bound, "<=",
               "last setpoint → the autopilot leaves OFFBOARD (COM_OF_LOSS_T + margin)"),
        Figure("failsafe_latency_min", latency, "s", spec.offboard_loss_s, ">=", "not before COM_OF_LOSS_T"),
        Figure("failsafe_after_fault_start", None if first is None else first.t - start, "s", bound, "<=",
               "fault start → the autopilot leaves OFFBOARD"),
        Figure("failsafe_mode_land", float(first is not None and first.payload["mode"] == "AUTO.LAND"), "", 1.0,
               ">=", "COM_OBL_RC_ACT = 4: the failsafe lands"),
        Figure("offboard_reentries", float(reentries), "", 0.0, "<=",
               "OFFBOARD entered again after the failsafe (control taken back)"),
        Figure("setpoints_applied_after_failsafe", float(applied), "", 0.0, "<=",
               "setpoints the autopilot flew after its failsafe"),
    ]


def judge_link_return(sim: Mapping[str, list], window: Mapping[str, Any], spec: QuadRunSpec,
                      daemon_code: int | None, run_end: float) -> list[Figure]:
    """After a partition: the daemon sees the autopilot's failsafe in the first heartbeats, ends
    the mission (exit 5) and confirms the landing (NAV_LAND, or a disarm once on the ground)."""
    end = _window_end(window, run_end)
    safe = [r for r in _since(sim.get("/sim/quad/command", []), end)
            if r.payload["command"] in (MAV_CMD_NAV_LAND, MAV_CMD_COMPONENT_ARM_DISARM)]
    return [
        Figure("daemon_safe_command_after_link_return", safe[0].t - end if safe else None, "s",
               spec.link_return_reaction_s, "<=", "link back → the daemon's land/disarm command reaches the autopilot"),
        Figure("daemon_exit_code", daemon_code, "", 5.0, ">=",
               "5 = the daemon saw the autopilot leave OFFBOARD and did not take control back"),
        Figure("daemon_exit_code_max", daemon_code, "", 5.0, "<=", "(exactly 5)"),
    ]


def judge_stale_link(sim: Mapping[str, list], window: Mapping[str, Any], spec: QuadRunSpec,
                     daemon_code: int | None, run_end: float) -> list[Figure]:
    """A silent autopilot: the daemon must notice after its link timeout, stop its stream (seen
    from the setpoints arriving at the simulator, dropped ones included) and not resume."""
    start, end = float(window["start_wall"]), _window_end(window, run_end)
    arrivals = [r.t for r in sim.get("/sim/quad/setpoint", []) if r.t >= start]
    inside = [t for t in arrivals if t < end]
    stop_after = (max(inside) - start) if inside else None
    return [
        Figure("daemon_stream_stop_after_silence", stop_after, "s", DAEMON_LINK_TIMEOUT_S + spec.link_timeout_margin_s,
               "<=", "silence starts → the daemon's last setpoint (its link timeout + margin)"),
        Figure("daemon_stream_stop_after_silence_min", stop_after, "s",
               DAEMON_LINK_TIMEOUT_S - spec.link_timeout_margin_s, ">=", "the daemon does not give up too early"),
        Figure("setpoints_after_silence", float(sum(1 for t in arrivals if t >= end)), "", 0.0, "<=",
               "setpoints sent after the autopilot spoke again (the daemon does not resume blindly)"),
        Figure("daemon_exit_code", daemon_code, "", 1.0, ">=", "non-zero: the daemon reports the lost link"),
    ]


def judge_setpoint_stream(sim: Mapping[str, list], windows: list[Mapping[str, Any]], spec: QuadRunSpec,
                          run_end: float) -> list[Figure]:
    """The stream as the autopilot received it during the fault windows, up to the landing:
    rate per 1 s bin, longest gap, latency, and stale (reordered) setpoints it applied."""
    setpoints = sim.get("/sim/quad/setpoint", [])
    lands = [r.t for r in sim.get("/sim/quad/command", []) if r.payload["command"] == MAV_CMD_NAV_LAND]
    stream_end = min(lands) if lands else run_end
    rates, gaps, latencies = [], [], []
    for window in windows:
        start, end = float(window["start_wall"]), min(_window_end(window, run_end), stream_end)
        times = [r.t for r in setpoints if start <= r.t < end and r.payload["outcome"] != "dropped"]
        edges = np.arange(start, end - 1.0 + 1e-9, 1.0)
        rates += [sum(1 for t in times if e <= t < e + 1.0) for e in edges]
        if len(times) > 1:
            gaps.append(float(np.max(np.diff(times))))
        latencies += [_ms_difference(r.payload["received_ms"], r.payload["time_boot_ms"]) for r in setpoints
                      if start <= r.t < end]
    newest: int | None = None
    stale, stale_max, repeated = 0, 0.0, 0
    seen: set[int] = set()
    for record in setpoints:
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
    failsafes = len(sim.get("/sim/quad/failsafe", []))
    after_land = [r for r in sim.get("/sim/quad/mode", []) if lands and r.t > min(lands) and
                  r.payload["mode"] != "AUTO.LAND"]
    return [
        Figure("failsafes", float(failsafes), "", 0.0, "<=", "the degraded link must not trip the failsafe"),
        Figure("autopilot_setpoint_rate_min", float(min(rates)) if rates else None, "Hz",
               spec.autopilot_rate_floor_hz, ">=", "setpoints the autopilot received, slowest 1 s bin"),
        Figure("autopilot_setpoint_gap_max", max(gaps) if gaps else None, "s", spec.offboard_loss_s / 2, "<=",
               "longest silence of the stream at the autopilot (half of COM_OF_LOSS_T)"),
        Figure("setpoint_latency_p50", float(np.percentile(latencies, 50)) if latencies else None, "ms",
               description="daemon's time_boot_ms (CLOCK_MONOTONIC) → arrival at the autopilot, same host"),
        Figure("setpoint_latency_p95", float(np.percentile(latencies, 95)) if latencies else None, "ms"),
        Figure("stale_setpoints_applied", float(stale), "",
               description="setpoints applied after a newer one (reordered on the link)"),
        Figure("stale_setpoint_age_max", stale_max, "ms", spec.stale_setpoint_limit_ms, "<=",
               "how much older than the newest applied one a stale setpoint was"),
        Figure("setpoints_applied_twice", float(repeated), "", description="duplicated datagrams (idempotent)"),
        Figure("mode_changes_after_land", float(len(after_land)), "", 0.0, "<=",
               "no late or repeated command takes the vehicle out of AUTO.LAND"),
    ]


def judge_faults(sim: Mapping[str, list], spec: QuadRunSpec, daemon_code: int | None,
                 windows: list[dict[str, Any]]) -> list[Figure]:
    """The fault figures of a cell from the simulator's record and the windows as they happened."""
    truth = sim.get("/sim/quad/ground_truth", [])
    run_end = truth[-1].t if truth else time.time()
    figures = [Figure("fault_windows_reached", float(len(windows)), "", float(len(spec.fault.windows)), ">=",
                      "every planned window happened")]
    if not windows:
        return figures
    affected = sum(int(v) for w in windows for k, v in w.items()
                   if isinstance(v, int | float) and not isinstance(v, bool) and
                   k.endswith(("_blocked", "_lost", "_duplicated", "_reordered", "_delayed", "messages_changed",
                               "received_discarded")))
    figures.append(Figure("fault_events", float(affected), "", 1.0, ">=",
                          "datagrams/messages the fault acted on (it really happened)"))
    kinds = spec.fault.kinds
    first = windows[0]
    if "partition" in kinds:
        figures += judge_failsafe_on_lost_stream(sim, first, spec)
        figures += judge_link_return(sim, first, spec, daemon_code, run_end)
    elif "device_silent" in kinds:
        figures += judge_failsafe_on_lost_stream(sim, first, spec)
        figures += judge_stale_link(sim, first, spec, daemon_code, run_end)
    elif kinds & UDP_FAULTS:
        figures += judge_setpoint_stream(sim, windows, spec, run_end)
        for window in spec.fault.windows:
            if window.kind == "delay":
                low = window.param("delay_ms", 50.0) - window.param("jitter_ms", 0.0)
                p50 = next(f for f in figures if f.name == "setpoint_latency_p50")
                figures.append(Figure("setpoint_latency_p50_min", p50.value, "ms", low, ">=",
                                      "the delay reached the autopilot (delay − jitter)"))
    return figures


_SHADES = {"partition": "C3", "loss": "C1", "delay": "C4", "duplicate": "C5", "reorder": "C6",
           "device_silent": "C3", "sensor_stuck": "C7", "sensor_noisy": "C8"}


def _shade(ax: Any, windows: list[dict[str, Any]], t_end: float) -> None:
    """Shade each fault window (start_s/end_s on the plot's axis) with its kind as label."""
    labelled: set[str] = set()
    for w in windows:
        end = t_end if w.get("end_s") is None else float(w["end_s"])
        kind = str(w["kind"])
        ax.axvspan(float(w["start_s"]), end, color=_SHADES.get(kind, "C3"), alpha=0.15, lw=0,
                   label=None if kind in labelled else f"fault: {kind}")
        labelled.add(kind)


def plot(out_dir: Path, spec: QuadRunSpec, windows: list[dict[str, Any]] | None = None) -> list[Path]:
    """Top view of the flown path with the planned goals, height over time with the flight modes,
    and (fault cells) the setpoint stream at the autopilot; fault windows shaded (PNG)."""
    windows = windows or []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = _topics(out_dir / "sim.mcap")
    t, position, truth = _ground_truth(sim)
    if not len(t):
        return []
    t_start = float(t[0])
    t = t - t_start
    goals = []
    if (out_dir / "daemon.mcap").exists():
        goals = [r.payload["goal"] for r in _topics(out_dir / "daemon.mcap").get("/quad/event", [])
                 if r.payload.get("event") == "command done"]
    paths = []
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(position[:, 1], position[:, 0], "C0", lw=1.5, label="flown (simulator ground truth)")
    if goals:
        g = np.array(goals)
        ax.plot(g[:, 1], g[:, 0], "k+", ms=10, mew=1.5, label="planned goal of each command")
    ax.set_aspect("equal")
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_title(f"{spec.name}: path (top view)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    paths.append(out_dir / "path.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    ax.plot(t, -position[:, 2], "C2", label="height (ground truth)")
    armed = np.array([p["armed"] for p in truth], dtype=float)
    ax.fill_between(t, 0, armed * max(1.0, float(np.max(-position[:, 2]))) * 1.05, color="C1", alpha=0.12,
                    label="armed")
    for record in sim.get("/sim/quad/mode", []):
        ax.axvline(record.t - t_start, color="grey", lw=0.6, ls=":")
        ax.text(record.t - t_start, 0.02, record.payload["mode"], rotation=90, fontsize=6, va="bottom",
                color="grey")
    _shade(ax, windows, float(t[-1]))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("height (m)")
    ax.set_title(f"{spec.name}: height and flight modes", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    paths.append(out_dir / "height.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if windows:
        paths.append(_plot_stream(out_dir, spec, sim, t_start, float(t[-1]), windows))
    return paths


def _plot_stream(out_dir: Path, spec: QuadRunSpec, sim: Mapping[str, list], t_start: float, t_end: float,
                 windows: list[dict[str, Any]]) -> Path:
    """Setpoints arriving at the autopilot (per 0.1 s, by outcome) and the commands it received."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    bins = np.arange(0.0, t_end + 0.1, 0.1)
    records = sim.get("/sim/quad/setpoint", [])
    for outcome, colour in (("applied", "C0"), ("accepted", "C2"), ("dropped", "C3"), ("refused", "k")):
        times = [r.t - t_start for r in records if r.payload["outcome"] == outcome]
        if times:
            counts, _ = np.histogram(times, bins)
            ax.step(bins[:-1], counts * 10.0, where="post", color=colour, lw=1, label=f"setpoints {outcome}")
    for record in sim.get("/sim/quad/command", []):
        ax.axvline(record.t - t_start, color="k", lw=0.6, ls="--")
        ax.text(record.t - t_start, 1.0, f"cmd {record.payload['command']}", rotation=90, fontsize=6,
                va="bottom")
    for record in sim.get("/sim/quad/failsafe", []):
        ax.axvline(record.t - t_start, color="C3", lw=1.2, label="failsafe")
    _shade(ax, windows, t_end)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("setpoints at the autopilot (Hz)")
    ax.set_title(f"{spec.name}: setpoint stream and commands at the autopilot", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    path = out_dir / "stream.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _wait_for_landed(path: Path, procs: tuple[ManagedProcess, ...], timeout: float) -> bool:
    """Poll the simulator's record until its vehicle is landed and disarmed (True) or ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        check_alive(*procs)
        truth = [r for r in read_telemetry(path) if r.topic == "/sim/quad/ground_truth"] if path.exists() else []
        if truth and truth[-1].payload["landed"] and not truth[-1].payload["armed"]:
            return True
        time.sleep(1.0)
    return False


def _wait_for_offboard_flight(health_path: Path, procs: tuple[ManagedProcess, ...], timeout: float,
                              index: int = 1) -> None:
    """Until the daemon reports command ``index`` of its script (it flies in OFFBOARD)."""
    wait_for_health_state(health_path, "active", procs, timeout)
    deadline = time.monotonic() + timeout
    while not str(read_json(health_path).get("phase", "")).startswith(f"command {index}/"):
        check_alive(*procs)
        if time.monotonic() > deadline:
            raise ProcessFailedError("the daemon never reached offboard flight")
        time.sleep(0.02)


def fault_windows(out_dir: Path, relay: UdpRelay | None) -> list[dict[str, Any]]:
    """The windows as they happened (relay and simulator records), on the plots' time axis
    (seconds from the simulator's first ground-truth sample), for ``faults.json``."""
    sim = _topics(out_dir / "sim.mcap")
    truth = sim.get("/sim/quad/ground_truth", [])
    zero = truth[0].t if truth else 0.0
    entries = []
    raw = relay.window_records() if relay is not None else []
    for entry, record in zip(windows_on_axis(raw, zero, "udp-relay"), [r for r in raw if r["started_wall"]],
                             strict=True):
        entries.append({**entry, "start_wall": record["started_wall"], "end_wall": record["ended_wall"]})
    latest: dict[int, dict] = {}
    for record in sim.get("/sim/fault", []):
        latest[int(record.payload["index"])] = record.payload
    device = [latest[i] for i in sorted(latest)]
    for entry, record in zip(windows_on_axis(device, zero, "simulator"), [r for r in device if r["started_wall"]],
                             strict=True):
        entries.append({**entry, "start_wall": record["started_wall"], "end_wall": record["ended_wall"]})
    return entries


def run_cell(out_dir: Path, spec: QuadRunSpec, progress=print) -> CellResult:
    """Run one quadrotor cell in ``out_dir``; never leaves a process behind."""
    out_dir = out_dir.absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    label = {"failsafe": "daemon killed", "unsigned": "unsigned commands"}.get(spec.scenario, "none")
    result = CellResult(name=spec.name, robot="quad", scenario=spec.scenario,
                        fault=spec.fault.name if spec.fault.windows else label)
    t0 = time.monotonic()
    sim = daemon = None
    relay: UdpRelay | None = None
    cmd = jetbridge_command()
    daemon_code: int | None = None
    link_plan = spec.fault.only(UDP_FAULTS)
    device_plan = spec.fault.only(DEVICE_FAULTS)
    try:
        if link_plan.windows:
            daemon_port = free_udp_port()
            relay = UdpRelay(link_plan, daemon_port).start()
            port = relay.listen_port
        else:
            port = daemon_port = free_udp_port()
        endpoints_path = out_dir / "endpoints.json"
        endpoints_path.unlink(missing_ok=True)
        sim_argv = [*cmd, "sim", "quad", "--endpoints", str(endpoints_path), "--record", str(out_dir / "sim.mcap"),
                    "--vehicle", spec.vehicle, "--world", spec.world, "--mavlink", f"udpout:127.0.0.1:{port}"]
        sim_argv += ["--param", f"COM_OF_LOSS_T={spec.offboard_loss_s}", "--param", "COM_OBL_RC_ACT=4"]
        if spec.scenario == "unsigned":
            key_path = out_dir / "signing.key"
            write_signing_key(key_path, os.urandom(32))
            sim_argv += ["--signing-key", str(key_path)]
        if device_plan.windows:
            sim_argv += ["--fault-plan", str(device_plan.save(out_dir / "fault_plan.json"))]
        sim = ManagedProcess("simulator", sim_argv, out_dir / "sim.log")
        endpoints = wait_for_endpoints(endpoints_path, sim, spec.startup_timeout_s)
        connection = endpoints["mavlink"]
        if relay is not None:
            if connection != f"udpin:127.0.0.1:{relay.listen_port}":
                raise ProcessFailedError(f"the simulator names {connection}, the relay listens on {relay.listen_port}")
            connection = f"udpin:127.0.0.1:{daemon_port}"
            progress(f"[{spec.name}] simulator up: MAVLink {endpoints['mavlink']} → UDP relay → {connection}")
        else:
            progress(f"[{spec.name}] simulator up: MAVLink {connection}")
        config_path = out_dir / "quad.toml"
        config_path.write_text(dump_config(daemon_config(connection, out_dir, spec)))
        daemon = ManagedProcess("daemon", [*cmd, "daemon", "quad", "--config", str(config_path)],
                                out_dir / "daemon.log")
        health = out_dir / "health.json"
        if spec.scenario == "failsafe":
            _wait_for_offboard_flight(health, (sim, daemon), spec.mission_timeout_s, index=2)
            progress(f"[{spec.name}] in offboard flight: killing the daemon (SIGKILL)")
            os.killpg(daemon.pid, signal.SIGKILL)
            daemon.wait(5.0)
            time.sleep(spec.offboard_loss_s + 8.0)  # failsafe, then the landing
        elif relay is not None:
            _wait_for_offboard_flight(health, (sim, daemon), spec.mission_timeout_s)
            relay.start_scenario()
            progress(f"[{spec.name}] offboard flight: fault plan {link_plan.name} started on the relay")
            daemon_code = daemon.wait(spec.mission_timeout_s)
        else:
            daemon_code = daemon.wait(spec.mission_timeout_s)
        if spec.fault.windows and not _wait_for_landed(out_dir / "sim.mcap", (sim,), spec.landing_wait_s):
            progress(f"[{spec.name}] the vehicle did not land within {spec.landing_wait_s:.0f} s")
        time.sleep(0.5)
        progress(f"[{spec.name}] daemon finished ({daemon_code}); stopping the simulator")
        sim.terminate(10.0)
        if relay is not None:
            relay.stop()
            result.logs["udp relay counters"] = json.dumps(relay.counters())
        windows: list[dict[str, Any]] = []
        if spec.fault.windows:
            windows = fault_windows(out_dir, relay)
            (out_dir / "faults.json").write_text(json.dumps(
                [{k: v for k, v in w.items() if k not in ("start_wall", "end_wall")} for w in windows], indent=1)
                + "\n")
        result.figures = judge(out_dir, spec, daemon_code, windows)
        result.plots = plot(out_dir, spec, windows)
    except (ProcessFailedError, OSError, KeyError, ValueError) as exc:
        result.error = f"{type(exc).__name__}: {exc}"
    finally:
        if relay is not None:
            relay.stop()
        stop_all((sim, daemon), result.logs)
        result.duration_s = time.monotonic() - t0
    return result
