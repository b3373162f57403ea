"""Spherical-robot HIL scenarios: the simulator and the ``sphere`` daemon as two processes, over the
simulated USB-CAN adapter (python-can ``slcan`` on a pty), exactly as on the robot with SocketCAN.

The field is 8 m × 4 m, x from 0 to 8 m, y from −2 to 2 m; its left centre is (0, 0). Every path
starts there and runs along +x (the paper's runs, after its Figs. 10–17 and 22–24):

- ``line-centre`` / ``line-centre-motion``: the straight centre line y = 0 over 6 m from the left
  centre, without and with the motion controller.
- ``line-above`` / ``line-above-motion``: the same line, the robot starting 0.5 m above it, at
  (0, 0.5).
- ``curve-fan``: a sine y = 0.5·sin(2πx/4 m) over 7 m with the fan fitted, motion and balance
  control on; ``curve-fan-nobalance`` the same with the balance controller off (the fan-tilt
  figure without it).
- ``watchdog``: the centre line with the motion controller; 4 s into the run the daemon is killed
  (SIGKILL: no goodbye); the controllers' watchdogs must disarm both axes 0.5 s after the last
  Set_Input_Vel.

Disturbance: the car is placed 5° off the path's direction (counter-clockwise, toward +y) in every
scenario. A robot put down by hand is never aligned exactly, and the paper's Gazebo runs drift the
same way without the motion controller; on this flat, symmetric floor a heading offset is the one
disturbance that makes the open-loop error grow (about 0.087 m per metre travelled) while the
closed-loop runs must remove it.

Each cell is judged from the simulator's ground truth (``sim.mcap``), never from the daemon's own
estimate: trajectory error = distance of the ball's centre from the reference path, over the run
(from the daemon's start on the path to its "path done" event, or the kill). Criteria
(``SphereRunSpec``): open loop, the error must grow (its mean over the last fifth ≥ the first
fifth's + 0.2 m); closed loop, RMS ≤ 0.05 m and max ≤ 0.10 m on the centre line, the error
starting at 0.5 m above it must fall below 0.10 m within the first 3 m and stay there with an
overshoot ≤ 0.10 m; the curve RMS ≤ 0.06 m, max ≤ 0.15 m and |fan tilt| ≤ 10°. Every cell also
reports the bus frames per second and load (bits on the wire with stuff bits / 1 Mbit/s, from the
simulator's bus monitor), the daemon's control-loop jitter, the odometry's error, the exit codes,
and that both axes are IDLE after the daemon's SIGTERM. Plots: trajectory, error over time and,
with the fan, fan tilt over time (PNG, into the report).

Fault cells (``FAULT_NAMES``, built by ``cell_spec``): link faults go through a
:class:`hil.proxies.can_relay.SlcanRelay` between the daemon's slcan channel and the simulator's
adapter pty; device faults through the simulator's ``--fault-plan``. The plan's t = 0 is the moment
the daemon reports it is following the path (the relay's clock starts, the simulator gets SIGUSR1).
Defined behaviour and its figures:

* ``can-loss`` (1 s of 100 % frame loss) and ``can-bus-off`` (1 s bus-off): the daemon cannot reach
  the controllers, so it must go safe — it declares a fault (its IMU goes silent within
  ``imu.timeout_s``) within ``safe_limit_s``, tries to idle the axes and exits 3 for systemd to
  restart it — and the controllers' watchdogs disarm both axes 0.5 s (± 5 ms, + 50 ms) after the
  last Set_Input_Vel they received; both axes stay IDLE to the end. A restarted daemon brings the
  robot up again; recovery inside one daemon's life is not a requirement.
* ``can-error-frames`` (1 % of the frames each way destroyed: garbled lines both ends must reject):
  zero corrupted commands executed (every Set_Input_Vel the controllers applied equals, in float32,
  a motor speed the daemon commanded, or zero), the adapter rejected every garbled line the relay
  sent it, and the path is completed within the looser ``fault_rms_limit_m`` / ``fault_max_limit_m``.
* ``motor-error`` (axis 0 reports DRV_FAULT 3 s into the run): the daemon stops the other axis too,
  within ``motor_error_limit_s`` of the fault axis's disarm, and exits 3; both axes IDLE at the end.
* ``imu-stuck`` (the IMU repeats its last reading for 2 s): the daemon has no stuck-value detector
  (fresh frames keep coming), so the honest criterion is that the deviation stays bounded
  (``stuck_max_limit_m``) and the path is completed; ``imu_stuck_detected`` reports whether the daemon
  noticed.
* ``imu-noisy`` (σ = 0.02 rad on roll, pitch, yaw for the whole run): the path is completed within
  ``fault_rms_limit_m`` / ``fault_max_limit_m``.

Each cell writes ``faults.json`` (windows as applied, s on the plots' time axis, with the relay's
counts) and shades them in its error plot.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.canmotor.protocol import AxisError, AxisState
from faults.plans import DEVICE_FAULTS, LINK_FAULTS, NO_FAULT, FaultPlan
from hil.mwor_run import FaultSpec, jetbridge_command, shade, write_faults_json
from hil.process import ManagedProcess, ProcessFailedError, check_alive, read_json, stop_all, wait_for_endpoints
from hil.proxies.can_relay import SlcanRelay
from hil.report import CellResult, Figure
from onboard.control.sphere_paths import make_path
from onboard.daemons.sphere import (
    CanLinkConfig,
    ControlConfig,
    OdometryConfig,
    OutputConfig,
    SafetyConfig,
    SphereConfig,
    TrajectoryConfig,
)
from onboard.runtime.config import dump_config
from onboard.runtime.telemetry import read_telemetry

FIELD = ((0.0, 8.0), (-2.0, 2.0))
LEFT_CENTRE = (0.0, 0.0)


@dataclass(frozen=True)
class Scenario:
    """Path kind and length (m), start (m), fan, which controllers run, whether the daemon is killed."""

    kind: str
    length_m: float
    start: tuple[float, float]
    fan: bool
    motion: bool
    balance: bool
    kill: bool = False


SCENARIOS: dict[str, Scenario] = {
    "line-centre": Scenario("line", 6.0, LEFT_CENTRE, fan=False, motion=False, balance=False),
    "line-centre-motion": Scenario("line", 6.0, LEFT_CENTRE, fan=False, motion=True, balance=False),
    "line-above": Scenario("line", 6.0, (0.0, 0.5), fan=False, motion=False, balance=False),
    "line-above-motion": Scenario("line", 6.0, (0.0, 0.5), fan=False, motion=True, balance=False),
    "curve-fan": Scenario("sine", 7.0, LEFT_CENTRE, fan=True, motion=True, balance=True),
    "curve-fan-nobalance": Scenario("sine", 7.0, LEFT_CENTRE, fan=True, motion=True, balance=False),
    "watchdog": Scenario("line", 6.0, LEFT_CENTRE, fan=False, motion=True, balance=False, kill=True),
}


@dataclass(frozen=True)
class SphereRunSpec:
    """One cell: the scenario, overrides (path length m, speed m/s, heading offset deg), the kill
    time (s into the run) and the pass criteria (m, deg, s)."""

    scenario: str = "line-centre-motion"
    length_m: float | None = None
    speed_mps: float = 0.3
    heading_offset_deg: float = 5.0
    amplitude_m: float = 0.5
    wavelength_m: float = 4.0
    kill_after_s: float = 4.0
    watchdog_s: float = 0.5
    growth_min_m: float = 0.2
    line_rms_limit_m: float = 0.05
    line_max_limit_m: float = 0.10
    converge_within_m: float = 3.0
    converged_limit_m: float = 0.10
    overshoot_limit_m: float = 0.10
    curve_rms_limit_m: float = 0.06
    curve_max_limit_m: float = 0.15
    fan_tilt_limit_deg: float = 10.0
    startup_timeout_s: float = 60.0
    fault: FaultPlan = field(default=NO_FAULT)
    seed: int = 0
    safe_limit_s: float = 0.5
    motor_error_limit_s: float = 0.3
    fault_rms_limit_m: float = 0.08
    fault_max_limit_m: float = 0.15
    stuck_max_limit_m: float = 0.3
    min_commands_checked: int = 100

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {self.scenario!r}")
        if self.length_m is not None and not self.length_m > 0:
            raise ValueError(f"length_m must be > 0, got {self.length_m!r}")

    @property
    def definition(self) -> Scenario:
        base = SCENARIOS[self.scenario]
        return base if self.length_m is None else replace(base, length_m=self.length_m)

    @property
    def name(self) -> str:
        length = "" if self.length_m is None else f"-{self.length_m:g}m"
        fault = "" if self.fault.name == "none" else f"-{self.fault.name}"
        seed = f"-s{self.seed}" if self.seed else ""
        return f"sphere-{self.scenario}{length}{fault}{seed}"

    @property
    def goes_safe(self) -> bool:
        """Whether the fault takes the link away, so that the daemon must stop and exit."""
        return bool(self.fault.kinds & {"bus_off"}) or any(
            w.kind == "frame_loss" and w.param("rate", 0.0) >= 1.0 for w in self.fault.windows)

    def trajectory(self) -> TrajectoryConfig:
        d = self.definition
        return TrajectoryConfig(kind=d.kind, start=LEFT_CENTRE, length=d.length_m, speed=self.speed_mps,  # type: ignore[arg-type]
                                amplitude=self.amplitude_m, wavelength=self.wavelength_m)

    def expected_run_s(self) -> float:
        """About how long the daemon takes over the path (s)."""
        path = make_path(self.trajectory())
        return path.length / self.speed_mps + 4.0


SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIOS)
FAULTS: dict[str, FaultSpec] = {
    "can-loss": FaultSpec((("frame_loss", {"rate": 1.0}),), 3.0, 1.0),
    "can-bus-off": FaultSpec((("bus_off", {}),), 3.0, 1.0),
    "can-error-frames": FaultSpec((("error_frames", {"rate": 0.01}),), 0.0, 1e9),
    "motor-error": FaultSpec((("motor_error", {"node": 0.0, "error": 0x20}),), 3.0, 1e9),
    "imu-stuck": FaultSpec((("sensor_stuck", {}),), 3.0, 2.0),
    "imu-noisy": FaultSpec((("sensor_noisy", {"sigma": 0.02}),), 0.0, 1e9),
}
FAULT_NAMES: tuple[str, ...] = ("none", *FAULTS)


def cell_spec(scenario: str, fault: str = "none", seed: int = 0, params: Mapping[str, Any] | None = None,
              fault_params: Mapping[str, Any] | None = None) -> SphereRunSpec:
    """The RunSpec of one cell (see ``hil.mwor_run.cell_spec``); ValueError names the bad item."""
    if scenario not in SCENARIOS:
        raise ValueError(f"sphere: unknown scenario {scenario!r}; known: {', '.join(SCENARIO_NAMES)}")
    if fault not in FAULT_NAMES:
        raise ValueError(f"sphere: unknown fault {fault!r}; known: {', '.join(FAULT_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"sphere: seed must be an integer >= 0, got {seed!r}")
    if fault == "none" and fault_params:
        raise ValueError("sphere: fault_params given for fault 'none'")
    plan = NO_FAULT if fault == "none" else FAULTS[fault].plan(fault, seed, fault_params)
    overrides = dict(params or {})
    fields = set(SphereRunSpec.__dataclass_fields__) - {"fault", "seed", "scenario"}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"sphere: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    for key, value in overrides.items():
        if key == "length_m" and value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"sphere: parameter {key} must be a finite number, got {value!r}")
    return SphereRunSpec(scenario=scenario, fault=plan, seed=seed, **overrides)


def simulator_command() -> list[str]:
    """``jetbridge sim sphere``, through the installed console script (as deployed)."""
    return [*jetbridge_command(), "sim", "sphere"]


def daemon_command() -> list[str]:
    """``jetbridge daemon sphere``, through the installed console script (as deployed)."""
    return [*jetbridge_command(), "daemon", "sphere"]


def daemon_config(endpoints: dict[str, Any], out_dir: Path, spec: SphereRunSpec) -> SphereConfig:
    """The deployed configuration naming the simulator's endpoint."""
    can = endpoints["can"]
    d = spec.definition
    return SphereConfig(
        can=CanLinkConfig(interface=can["interface"], channel=can["channel"], bitrate=int(can["bitrate"]),
                          sleep_after_open=0.0, nodes=tuple(endpoints["nodes"])),  # type: ignore[arg-type]
        control=ControlConfig(motion=d.motion, balance=d.balance),
        trajectory=spec.trajectory(),
        odometry=OdometryConfig(start=d.start),
        safety=SafetyConfig(when_done="hold", on_fault="exit"),
        output=OutputConfig(telemetry=out_dir / "daemon.mcap", health=out_dir / "health.json"),
    )


def _topics(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    if not path.exists():
        return out
    for record in read_telemetry(path):
        out.setdefault(record.topic, []).append(record)
    return out


def _first_fifth_last_fifth(values: np.ndarray) -> tuple[float, float]:
    n = max(1, len(values) // 5)
    return float(np.mean(values[:n])), float(np.mean(values[-n:]))


def judge(out_dir: Path, spec: SphereRunSpec, codes: dict[str, int | None],
          kill_wall: float | None = None, interrupted: bool = False) -> tuple[list[Figure], dict[str, np.ndarray]]:
    """Figures of one cell from ``sim.mcap`` (ground truth, bus, axes) and ``daemon.mcap`` (its run)."""
    d = spec.definition
    sim, daemon = _topics(out_dir / "sim.mcap"), _topics(out_dir / "daemon.mcap")
    truth = sim.get("/sim/sphere/ground_truth", [])
    cmds = daemon.get("/sphere/cmd", [])
    if not truth or not cmds:
        raise ProcessFailedError(f"no data to judge: {len(truth)} ground-truth and {len(cmds)} command records")
    t_truth = np.array([r.t for r in truth])
    pos = np.array([r.payload["position"][:2] for r in truth])
    run_start = next((r.t for r in cmds if r.payload["t_path"] >= 0.0), cmds[-1].t)
    done = [r.t for r in daemon.get("/sphere/event", []) if r.payload.get("event") == "path done"]
    run_end = kill_wall if kill_wall is not None else (done[0] if done else cmds[-1].t)
    stopped = d.kill or interrupted
    inside = (t_truth >= run_start) & (t_truth <= run_end)
    if inside.sum() < 10:
        raise ProcessFailedError(f"only {int(inside.sum())} ground-truth samples inside the run")
    path = make_path(spec.trajectory())
    t_run = t_truth[inside] - run_start
    xy = pos[inside]
    err = path.distance(xy[:, 0], xy[:, 1])
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    fan = np.array([np.nan if r.payload["fan_tilt"] is None else r.payload["fan_tilt"] for r in truth])[inside]
    rms, peak = float(np.sqrt(np.mean(err**2))), float(np.max(err))
    first, last = _first_fifth_last_fifth(err)
    figures: list[Figure] = []
    closed_loop = d.motion
    if stopped:
        figures += [Figure("rms_trajectory_error", rms, "m", description="until the kill or fault"),
                    Figure("max_trajectory_error", peak, "m", description="until the kill or fault")]
    elif not closed_loop:
        figures += [
            Figure("rms_trajectory_error", rms, "m", description="distance of the ball's centre from the path, RMS"),
            Figure("max_trajectory_error", peak, "m", description="largest distance from the path"),
            Figure("error_first_fifth", first, "m", description="mean error over the first fifth of the run"),
            Figure("error_last_fifth", last, "m", description="mean error over the last fifth of the run"),
            Figure("error_growth", last - first, "m", spec.growth_min_m, ">=",
                   "without the motion controller the error must grow (last fifth − first fifth)"),
        ]
    elif d.kind == "line" and d.start == LEFT_CENTRE:
        figures += [
            Figure("rms_trajectory_error", rms, "m", spec.line_rms_limit_m, "<=", "distance from the line, RMS"),
            Figure("max_trajectory_error", peak, "m", spec.line_max_limit_m, "<=", "largest distance from the line"),
            Figure("error_last_fifth", last, "m", description="mean error over the last fifth of the run"),
        ]
    elif d.kind == "line":
        after = travelled >= spec.converge_within_m
        settled = float(np.max(err[after])) if after.any() else None
        cross = xy[:, 1]  # the centre line is y = 0 and the start above it: below it is overshoot
        figures += [
            Figure("rms_trajectory_error", rms, "m", description="distance from the line, RMS (starts at 0.5 m)"),
            Figure("max_trajectory_error", peak, "m", description="largest distance from the line"),
            Figure("error_after_converging", settled, "m", spec.converged_limit_m, "<=",
                   f"largest error once {spec.converge_within_m:g} m have been travelled"),
            Figure("overshoot", float(max(0.0, -np.min(cross))), "m", spec.overshoot_limit_m, "<=",
                   "how far the ball crossed to the other side of the line"),
            Figure("error_last_fifth", last, "m", description="mean error over the last fifth of the run"),
        ]
    else:
        figures += [
            Figure("rms_trajectory_error", rms, "m", spec.curve_rms_limit_m, "<=", "distance from the sine, RMS"),
            Figure("max_trajectory_error", peak, "m", spec.curve_max_limit_m, "<=", "largest distance from the sine"),
        ]
    if d.fan:
        tilt_max = float(np.degrees(np.nanmax(np.abs(fan)))) if np.isfinite(fan).any() else None
        figures.append(Figure("max_fan_tilt", tilt_max, "deg", spec.fan_tilt_limit_deg if d.balance else None,
                              "<=", "largest |φ_b| of the fan over the run (ground truth)"))
    figures.append(Figure("path_completed", float(bool(done)) if not stopped else None, "",
                          None if stopped else 1.0, ">=", "the daemon reported the path's end"))
    figures += _bus_figures(sim, run_start, run_end)
    figures += _daemon_figures(daemon, read_json(out_dir / "health.json").get("loop") or {}, t_truth, pos,
                               run_start, run_end)
    figures += _axis_figures(sim, spec, codes, kill_wall)
    series = {"t": t_run, "t_wall": t_truth[inside], "x": xy[:, 0], "y": xy[:, 1], "err": err, "fan": fan,
              "ref_x": path.points[:, 0], "ref_y": path.points[:, 1]}
    state = daemon.get("/sphere/state", [])
    est = np.array([r.payload["position"] for r in state if run_start <= r.t <= run_end])
    if len(est):
        series["est_x"], series["est_y"] = est[:, 0], est[:, 1]
    return figures, series


def _bus_figures(sim: dict[str, list], start: float, end: float) -> list[Figure]:
    windows = [r.payload for r in sim.get("/sim/can/stats", []) if start <= r.t <= end]
    summary = sim.get("/sim/summary", [])
    bus = summary[-1].payload.get("bus", {}) if summary else {}
    fps = float(np.mean([w["frames_per_s"] for w in windows])) if windows else None
    load = float(np.mean([w["load"] for w in windows])) if windows else None
    peak = float(np.max([w["load"] for w in windows])) if windows else None
    per_msg: dict[str, float] = {}
    for w in windows:
        for name, n in w["by_name"].items():
            per_msg[name] = per_msg.get(name, 0.0) + n / w["window_s"] / len(windows)
    return [
        Figure("bus_frames_per_s", fps, "1/s", description="all frames on the bus during the run (monitor windows of "
               "1 s): " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(per_msg.items()))),
        Figure("bus_load", None if load is None else 100.0 * load, "%", 30.0, "<=",
               "bits on the wire (stuff bits included) / 1 Mbit/s, mean over the run"),
        Figure("bus_load_peak", None if peak is None else 100.0 * peak, "%", description="busiest 1 s window"),
        Figure("bus_load_nominal_total", None if not bus.get("load_nominal") else 100.0 * bus["load_nominal"], "%",
               description="whole simulator run, frames without stuff bits (47 + 8n bits)"),
    ]


def _daemon_figures(daemon: dict[str, list], health_loop: dict, t_truth: np.ndarray, pos: np.ndarray,
                    start: float, end: float) -> list[Figure]:
    """Odometry error and loop timing: the daemon's final loop record, or (killed) the last one its
    health file carried."""
    loop = daemon.get("/sphere/loop", [])
    stats = loop[-1].payload if loop else health_loop
    state = [r for r in daemon.get("/sphere/state", []) if start <= r.t <= end]
    odo = None
    if state:
        t = np.array([r.t for r in state])
        est = np.array([r.payload["position"] for r in state])
        gx, gy = np.interp(t, t_truth, pos[:, 0]), np.interp(t, t_truth, pos[:, 1])
        odo = float(np.max(np.hypot(est[:, 0] - gx, est[:, 1] - gy)))
    periods = np.diff([r.t for r in daemon.get("/sphere/cmd", []) if start <= r.t <= end])
    return [
        Figure("odometry_max_error", odo, "m", description="largest distance of the daemon's dead-reckoned position "
               "from ground truth"),
        Figure("loop_period_error_p99", stats.get("period_err_p99_ms"), "ms", 10.0 if stats else None, "<=",
               "daemon's loop: 99th percentile of |actual period − 10 ms| (within one period: the rate holds)"),
        Figure("loop_late_p99", stats.get("late_p99_ms"), "ms",
               description="daemon's loop: tick start − deadline, p99"),
        Figure("loop_late_max", stats.get("late_max_ms"), "ms", description="daemon's loop: worst start lateness"),
        Figure("loop_overruns", stats.get("overruns"), "", description="ticks that ended after the next deadline"),
        Figure("command_period_p99", float(np.percentile(periods, 99)) * 1e3 if len(periods) > 1 else None, "ms",
               description="interval between logged commands, 99th percentile"),
    ]


def _axis_figures(sim: dict[str, list], spec: SphereRunSpec, codes: dict[str, int | None],
                  kill_wall: float | None) -> list[Figure]:
    truth = sim.get("/sim/sphere/ground_truth", [])
    figures = [Figure("simulator_exit_code", codes.get("simulator"), "", 0.0, "<=", "0 = clean stop on SIGTERM")]
    last_states = truth[-1].payload["axis_state"] if truth else []
    idle = float(bool(last_states) and all(s == int(AxisState.IDLE) for s in last_states))
    if kill_wall is None:
        figures += [
            Figure("daemon_exit_code", codes.get("daemon"), "", 0.0, "<=", "0 = clean stop on SIGTERM"),
            Figure("axes_idle_after_stop", idle, "", 1.0, ">=", "both axes IDLE after the daemon's SIGTERM"),
        ]
        return figures
    watchdog = int(AxisError.WATCHDOG_TIMER_EXPIRED)
    events = [r.payload for r in sim.get("/sim/axis/state", []) if r.t >= kill_wall - 1.0]
    beats = [r.payload for r in sim.get("/sim/can/heartbeat_state", []) if r.t >= kill_wall - 1.0]
    for node in sorted({e["node"] for e in events} | {b["node"] for b in beats} | {0, 1}):
        disarm = next((e for e in events if e["node"] == node and e["axis_state"] == int(AxisState.IDLE)
                       and e["axis_error"] & watchdog), None)
        beat = next((b for b in beats if b["node"] == node and b["axis_state"] == int(AxisState.IDLE)
                     and b["axis_error"] & watchdog), None)
        latency = None if disarm is None else disarm["since_last_set_input_vel_s"]
        reported = None if beat is None else beat["since_last_set_input_vel_s"]
        figures += [
            Figure(f"watchdog_disarm_node{node}", latency, "s", spec.watchdog_s + 0.05, "<=",
                   "last Set_Input_Vel (the controller's record) → axis IDLE with WATCHDOG_TIMER_EXPIRED"),
            Figure(f"watchdog_disarm_min_node{node}", latency, "s", spec.watchdog_s - 0.005, ">=",
                   "not before the watchdog timeout"),
            Figure(f"watchdog_reported_node{node}", reported, "s", spec.watchdog_s + 0.1 + 0.05, "<=",
                   "last Set_Input_Vel on the wire → the heartbeat that reports the disarm (100 ms cycle)"),
        ]
    figures.append(Figure("axes_idle_after_kill", idle, "", 1.0, ">=", "both axes IDLE at the end"))
    return figures


def plot(out_dir: Path, series: dict[str, np.ndarray], spec: SphereRunSpec, kill_s: float | None = None,
         fault_spans: list[tuple[float, float, str]] | None = None) -> list[Path]:
    """Trajectory, error over time and (with the fan) fan tilt over time, as PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    d = spec.definition
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    (x0, x1), (y0, y1) = FIELD
    ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.6", lw=1.0, ls="-"))
    ax.plot(series["ref_x"], series["ref_y"], "k--", lw=1.2, label="reference path")
    ax.plot(series["x"], series["y"], "C0", lw=1.6, label="ball centre (simulator ground truth)")
    if "est_x" in series:
        ax.plot(series["est_x"], series["est_y"], "C1", lw=0.8, alpha=0.8, label="daemon's dead reckoning")
    ax.plot(*d.start, "go", ms=6, label="start")
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{spec.name}: trajectory")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    paths.append(out_dir / "trajectory.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8.0, 3.4))
    ax.plot(series["t"], series["err"] * 100.0, "C3", lw=1.4)
    shade(ax, fault_spans or [])
    if kill_s is not None:
        ax.axvline(kill_s, color="k", ls=":", label="daemon killed")
    if kill_s is not None or fault_spans:
        ax.legend(fontsize=8)
    ax.set_xlabel("time on the path (s)")
    ax.set_ylabel("trajectory error (cm)")
    ax.set_title(f"{spec.name}: distance of the ball's centre from the path")
    ax.grid(alpha=0.3)
    paths.append(out_dir / "error.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if d.fan and np.isfinite(series["fan"]).any():
        fig, ax = plt.subplots(figsize=(8.0, 3.4))
        ax.plot(series["t"], np.degrees(series["fan"]), "C2", lw=1.2)
        if d.balance:
            for sign in (1, -1):
                ax.axhline(sign * spec.fan_tilt_limit_deg, color="grey", ls=":")
        ax.set_xlabel("time on the path (s)")
        ax.set_ylabel("fan tilt φ_b (°, + backward)")
        ax.set_title(f"{spec.name}: fan tilt (balance control {'on' if d.balance else 'off'})")
        ax.grid(alpha=0.3)
        paths.append(out_dir / "fan_tilt.png")
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _wait_for_phase(health_path: Path, prefix: str, procs: tuple[ManagedProcess, ...], timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        check_alive(*procs)
        health = read_json(health_path)
        if str(health.get("phase", "")).startswith(prefix):
            return health
        if health.get("state") == "fault":
            raise ProcessFailedError(f"the daemon reported a fault: {health.get('last_error')}")
        time.sleep(0.05)
    raise ProcessFailedError(f"the daemon never reached '{prefix}' within {timeout:.0f} s:\n"
                             + "\n".join(p.log_tail() for p in procs))


def float32(value: float) -> float:
    """``value`` as the CAN frame carries it (IEEE float32)."""
    return float(np.float32(value))


def corrupted_input_vel(applied: list[tuple[int, float]], commanded: Mapping[int, set[float]]) -> int:
    """Set_Input_Vel values (node, rev/s) the controllers applied that the daemon never commanded
    (compared in float32; zero, the daemon's bring-up and stop value, always counts as commanded)."""
    return sum(1 for node, value in applied if value != 0.0 and float32(value) not in commanded.get(node, set()))


def reaction_between(events: list[dict], first_node: int, other_node: int, error_bits: int) -> float | None:
    """Seconds from ``first_node`` going IDLE with ``error_bits`` to ``other_node`` going IDLE after it."""
    fault = next((e for e in events if e["node"] == first_node and e["axis_state"] == int(AxisState.IDLE)
                  and e["axis_error"] & error_bits), None)
    if fault is None:
        return None
    other = next((e for e in events if e["node"] == other_node and e["t"] >= fault["t"]
                  and e["axis_state"] == int(AxisState.IDLE)), None)
    return None if other is None else other["t"] - fault["t"]


def _fault_windows_wall(spec: SphereRunSpec, sim: dict[str, list], relay_windows: list[dict],
                        t0_wall: float | None, end_wall: float) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if t0_wall is not None:
        for w in relay_windows:
            if w.get("start_s") is not None:
                start, end = t0_wall + w["start_s"], w.get("end_s")
                # a window still open when the record ends closes there (never before it began)
                out.append({**w, "start": start,
                            "end": max(start, end_wall if end is None else min(end_wall, t0_wall + end))})
    for r in sim.get("/sim/fault", []):
        if r.payload["edge"] == "start":
            out.append({"kind": r.payload["kind"], "start": r.t, "end": max(r.t, end_wall)})
        else:
            for w in reversed(out):
                if w["kind"] == r.payload["kind"] and w["end"] == max(w["start"], end_wall):
                    w["end"] = r.t
                    break
    return out


def judge_faults(spec: SphereRunSpec, sim: dict[str, list], daemon: dict[str, list], windows: list[dict[str, Any]],
                 relay_stats: dict[str, Any] | None, codes: dict[str, int | None]) -> list[Figure]:
    """The fault cell's own figures (module docstring), from the simulator's record."""
    kinds = spec.fault.kinds
    figures: list[Figure] = []
    events = [r.payload for r in sim.get("/sim/axis/state", [])]
    faults = [r for r in daemon.get("/sphere/event", []) if r.payload.get("event") == "fault"]
    start = min((w["start"] for w in windows), default=None)
    if spec.goes_safe or "motor_error" in kinds:
        first_fault = next((r for r in faults if start is not None and r.t >= start - 0.05), None)
        cmd_t = [r.t for r in daemon.get("/sphere/cmd", [])]
        last_cmd = max(cmd_t) if cmd_t else None
        figures += [
            Figure("daemon_stopped_driving_after", None if last_cmd is None or start is None or first_fault is None
                   else max(0.0, last_cmd - start), "s",
                   spec.safe_limit_s if spec.goes_safe else spec.motor_error_limit_s, "<=",
                   "fault window start → the daemon's last control command (it then idles the axes)"),
            Figure("daemon_fault_event_after", None if first_fault is None or start is None else first_fault.t - start,
                   "s", description="fault window start → the daemon's fault event (logged once its IDLE requests "
                   "were confirmed or timed out)"),
            Figure("daemon_went_safe", 1.0 if codes.get("daemon") == 3 else 0.0, "", 1.0, ">=",
                   f"the daemon exited 3 after the fault (for systemd to restart it); exit code {codes.get('daemon')}"),
        ]
    if "motor_error" in kinds:
        w = next(w for w in spec.fault.windows if w.kind == "motor_error")
        node = int(w.param("node", 0))
        other = next(n for n in (0, 1) if n != node)
        figures.append(Figure("other_axis_idle_after_motor_error",
                              reaction_between(events, node, other, int(w.param("error", 0x20))), "s",
                              spec.motor_error_limit_s, "<=",
                              "faulted axis disarmed (error in its heartbeat) → the other axis IDLE"))
    if kinds & {"error_frames", "frame_loss"} and not spec.goes_safe:
        commanded: dict[int, set[float]] = {0: set(), 1: set()}
        for r in daemon.get("/sphere/cmd", []):
            for n, v in enumerate(r.payload["motor_speed"]):
                commanded.setdefault(n, set()).add(float32(v))
        applied = [(int(r.payload["node"]), float(r.payload["input_vel"]))
                   for r in sim.get("/sim/canmotor/input_vel", []) if r.payload["accepted"]]
        summary = sim.get("/sim/summary", [])
        adapter = summary[-1].payload.get("adapter", {}) if summary else {}
        to_dev = (relay_stats or {}).get("to_device", {})
        garbled = to_dev.get("garbled", 0) + (relay_stats or {}).get("to_host", {}).get("garbled", 0)
        figures += [
            Figure("corrupted_commands_executed", float(corrupted_input_vel(applied, commanded)), "", 0.0, "<=",
                   "Set_Input_Vel the controllers applied that the daemon never commanded"),
            Figure("commands_checked", float(len(applied)), "", float(spec.min_commands_checked), ">=",
                   "Set_Input_Vel the controllers applied (each compared)"),
            Figure("frames_destroyed", float(garbled + to_dev.get("lost", 0)), "", 1.0, ">=",
                   "frames the relay garbled or lost"),
            Figure("adapter_rejected_lines", float(adapter.get("errors", 0)), "", float(to_dev.get("garbled", 0)),
                   ">=", "lines the simulated adapter refused (bell): at least every garbled line sent to it"),
        ]
    if "sensor_stuck" in kinds:
        w = next(w for w in windows if w["kind"] == "sensor_stuck")
        noticed = any(w["start"] <= r.t <= w["end"] + 0.5 for r in faults)
        figures.append(Figure("imu_stuck_detected", 1.0 if noticed else 0.0, "",
                              description="whether the daemon declared a fault while the IMU was stuck"))
    if relay_stats is not None:
        for direction in ("to_device", "to_host"):
            d = relay_stats[direction]
            figures.append(Figure(f"relay_frames_{direction}", float(d.get("frames", 0)), "",
                                  description=f"frame lines through the relay {direction}; " + ", ".join(
                                      f"{k} {v}" for k, v in d.items() if k in ("lost", "garbled", "bus_off_dropped",
                                                                                  "bells", "invalid_frame_lines"))))
    return figures


def _fault_limits(spec: SphereRunSpec, figures: list[Figure]) -> list[Figure]:
    kinds = spec.fault.kinds
    out = []
    for f in figures:
        if kinds & {"error_frames", "sensor_noisy"} and not spec.goes_safe:
            if f.name == "rms_trajectory_error":
                f = replace(f, limit=spec.fault_rms_limit_m, op="<=")
            elif f.name == "max_trajectory_error":
                f = replace(f, limit=spec.fault_max_limit_m, op="<=")
        if "sensor_stuck" in kinds:
            if f.name == "rms_trajectory_error":
                f = replace(f, limit=None)
            elif f.name == "max_trajectory_error":
                f = replace(f, limit=spec.stuck_max_limit_m, op="<=")
        if (spec.goes_safe or "motor_error" in kinds) and f.name in ("daemon_exit_code", "loop_period_error_p99"):
            continue  # exit 3 is the expected outcome (judged by daemon_went_safe)
        if f.name.startswith("error_") and kinds & {"sensor_stuck", "sensor_noisy", "error_frames"}:
            f = replace(f, limit=None)
        out.append(f)
    return out


def run_cell(out_dir: Path, spec: SphereRunSpec, progress: Callable[[str], None] = print) -> CellResult:
    """Run one spherical-robot cell in ``out_dir``; never leaves a process behind."""
    out_dir = out_dir.absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    d = spec.definition
    fault_name = spec.fault.name if spec.fault.windows else ("daemon killed" if d.kill else "none")
    result = CellResult(name=spec.name, robot="sphere", scenario=spec.scenario, fault=fault_name)
    t0 = time.monotonic()
    sim = daemon = None
    relay: SlcanRelay | None = None
    codes: dict[str, int | None] = {}
    link_plan, device_plan = spec.fault.only(LINK_FAULTS), spec.fault.only(DEVICE_FAULTS)
    t0_wall: float | None = None
    try:
        endpoints_path = out_dir / "endpoints.json"
        endpoints_path.unlink(missing_ok=True)
        for name in ("sim.mcap", "daemon.mcap", "health.json", "faults.json"):
            (out_dir / name).unlink(missing_ok=True)
        heading = spec.heading_offset_deg
        sim_argv = [*simulator_command(), "--endpoints", str(endpoints_path), "--record", str(out_dir / "sim.mcap"),
                    f"--start={d.start[0]},{d.start[1]}", f"--heading={heading}"]
        if d.fan:
            sim_argv.append("--fan")
        if device_plan.windows:
            sim_argv += ["--fault-plan", str(device_plan.save(out_dir / "fault_plan.json"))]
        sim = ManagedProcess("simulator", sim_argv, out_dir / "sim.log")
        endpoints = wait_for_endpoints(endpoints_path, sim, spec.startup_timeout_s)
        progress(f"[{spec.name}] simulator up: {endpoints['can']['interface']} on {endpoints['can']['channel']}")
        if link_plan.windows:
            relay = SlcanRelay(endpoints["can"]["channel"], link_plan, link=out_dir / "can-relay").start()
            endpoints = {**endpoints, "can": {**endpoints["can"], "channel": relay.endpoint}}
            progress(f"[{spec.name}] CAN fault relay on {relay.endpoint}: {', '.join(sorted(link_plan.kinds))}")
        config_path = out_dir / "sphere.toml"
        config_path.write_text(dump_config(daemon_config(endpoints, out_dir, spec)))
        daemon = ManagedProcess("daemon", [*daemon_command(), "--config", str(config_path)], out_dir / "daemon.log")
        health_path = out_dir / "health.json"
        _wait_for_phase(health_path, "following", (sim, daemon), spec.startup_timeout_s)
        started = time.monotonic()
        if spec.fault.windows:  # the plan's t = 0: the daemon is on the path
            t0_wall = time.time()
            if relay is not None:
                relay.set_t0(started)
            if device_plan.windows:
                os.kill(sim.pid, signal.SIGUSR1)
        kill_wall = None
        interrupted = spec.goes_safe or "motor_error" in spec.fault.kinds
        if d.kill:
            while time.monotonic() - started < spec.kill_after_s:
                check_alive(sim, daemon)
                time.sleep(0.05)
            progress(f"[{spec.name}] killing the daemon (SIGKILL) {spec.kill_after_s:g} s into the run")
            kill_wall = time.time()
            os.killpg(daemon.pid, signal.SIGKILL)
            codes["daemon"] = daemon.wait(5.0)
            time.sleep(spec.watchdog_s + 1.0)
        elif interrupted:  # the daemon must go safe; watch until 3 s after the (last) window's start
            progress(f"[{spec.name}] {spec.fault.name}: the daemon must go safe")
            deadline = started + max(w.start_s for w in spec.fault.windows) + 3.0
            while time.monotonic() < deadline:
                check_alive(sim)
                time.sleep(0.05)
            codes["daemon"] = daemon.terminate(10.0)
        else:
            progress(f"[{spec.name}] daemon on the path ({spec.definition.kind}, about {spec.expected_run_s():.0f} s)")
            _wait_for_phase(health_path, "done", (sim, daemon), spec.expected_run_s() * 1.5 + 10.0)
            time.sleep(0.5)
            codes["daemon"] = daemon.terminate(10.0)
            time.sleep(0.3)  # the simulator records the axes going idle
        relay_stats = None
        if relay is not None:
            relay.stop()
            relay_stats = relay.stats
            (out_dir / "relay.json").write_text(json.dumps({**relay_stats, "events": relay.events}, indent=1))
        codes["simulator"] = sim.terminate(10.0)
        window_start = None
        if spec.goes_safe and t0_wall is not None:
            window_start = t0_wall + min(w.start_s for w in spec.fault.windows)
        figures, series = judge(out_dir, spec, codes, kill_wall if kill_wall is not None else window_start,
                                interrupted=interrupted)
        spans: list[tuple[float, float, str]] = []
        if spec.fault.windows:
            sim_log, daemon_log = _topics(out_dir / "sim.mcap"), _topics(out_dir / "daemon.mcap")
            windows = _fault_windows_wall(spec, sim_log, relay_stats["windows"] if relay_stats else [], t0_wall,
                                          time.time())  # every process has stopped: windows still open end now
            axis0 = float(series["t_wall"][0] - series["t"][0])
            spans = write_faults_json(out_dir, windows, axis0)
            figures = _fault_limits(spec, figures) + judge_faults(spec, sim_log, daemon_log, windows, relay_stats,
                                                                  codes)
            figures.append(Figure("fault_windows_applied", float(len(windows)), "", float(len(spec.fault.windows)),
                                  ">=", "fault windows the relay and the simulator actually applied"))
        result.figures = figures
        result.plots = plot(out_dir, series, spec, spec.kill_after_s if kill_wall is not None else None, spans)
    except (ProcessFailedError, OSError, KeyError, ValueError) as exc:
        result.error = f"{type(exc).__name__}: {exc}"
    finally:
        if relay is not None:
            relay.stop()
        stop_all((sim, daemon), result.logs)
        result.duration_s = time.monotonic() - t0
    return result


__all__ = ["FAULT_NAMES", "SCENARIOS", "SCENARIO_NAMES", "Scenario", "SphereRunSpec", "cell_spec", "daemon_config",
           "judge", "plot", "run_cell"]
