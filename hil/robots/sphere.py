"""The spherical robot's HIL harness: ``jetbridge sim sphere`` and the ``sphere`` daemon as two
processes over the simulated USB-CAN adapter (python-can ``slcan`` on a pty), as on the robot with
SocketCAN, driven by :func:`hil.engine.run_cell`.

The field is 8 m × 4 m, x from 0 to 8 m, y from −2 to 2 m; its left centre is (0, 0). Every path
starts there and runs along +x (the paper's runs, after its Figs. 10–17 and 22–24):

- ``line-centre`` / ``line-centre-motion``: the centre line y = 0 over 6 m, without and with the
  motion controller; ``line-above`` / ``line-above-motion``: the same line, the robot starting
  0.5 m above it, at (0, 0.5);
- ``curve-fan``: a sine y = 0.5·sin(2πx/4 m) over 7 m with the fan, motion and balance control on;
  ``curve-fan-nobalance`` the same with the balance controller off;
- ``watchdog``: the centre line with the motion controller; ``kill_after_s`` into the run the
  daemon is killed (SIGKILL); the controllers' watchdogs must disarm both axes 0.5 s after the last
  Set_Input_Vel.

The car is placed 5° off the path's direction (toward +y) in every scenario: open loop the error
grows (about 0.087 m per metre), closed loop it must be removed.

The judge (:func:`judge_records`) reads only the simulator's record (``sim.mcap``: ground truth of
the ball's centre, the Set_Input_Vel frames the controllers received and when, the axis states,
the bus monitor, the fault edges, the scenario's start) and the scenario's definition (the
reference path rebuilt from :class:`SphereParams`, the reference progress s_ref(t) rebuilt from the
daemon's documented start delay and speed ramp, the fault plan). Its time origin is the start the
simulator recorded (``/sim/scenario``). Judged, per cell:

* **progress**: ``path_progress`` = the furthest arc length along the reference path the ball's
  true centre reached (its projection); a full run must reach ``length − end_tolerance_m``
  (``path_completed``, within the nominal duration + ``time_margin_s``), a run interrupted by the
  kill or a fault at time t must have reached ``progress_fraction`` × s_ref(t). A ball that never
  leaves its start fails, whatever its distance from the path;
* **tracking**: distance of the true centre from the path (RMS, max; the open-loop error must grow);
  the curve's fan tilt;
* **loop timing**: the period error (|Δt − 10 ms|, p50/p99/max) of the Set_Input_Vel frames as they
  reached each controller, and ``safety_trips``: axes leaving closed loop before the daemon was
  stopped when no fault was injected;
* **faults**: the daemon stopped driving (the last non-zero Set_Input_Vel the controllers received
  after the window's start), the axes went IDLE (their record), the adapter rejected every garbled
  line, both axes IDLE at the end, exit codes exactly as expected (3: gone safe).

What the daemon says of itself (its "path done" event, odometry, loop statistics, CPU) is
reported as information (``source = "daemon"``) and never decides.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from drivers.canmotor.protocol import AxisError, AxisState, cmd_id
from faults.catalogue import fault_plan
from faults.plans import FaultPlan
from hil.engine import CellRun, CellSpecError, RobotHarness
from hil.judging import command_period_figures, period_errors_ms
from hil.process import ProcessFailedError, read_json
from hil.proxies.can_relay import SlcanRelay, frame_of
from hil.proxies.pty_relay import TO_DEVICE
from hil.report import Figure
from onboard.control.sphere_paths import ReferencePath, make_path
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

FIELD = ((0.0, 8.0), (-2.0, 2.0))
LEFT_CENTRE = (0.0, 0.0)
#: The daemon's documented timing the reference progress is rebuilt from (ControlConfig's defaults).
_CONTROL = ControlConfig()
#: Set_Input_Vel period the daemon streams at (s), 100 Hz.
STREAM_PERIOD_S = 0.01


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
SCENARIO_TEXT: dict[str, str] = {
    "line-centre": "6 m of the centre line, motion controller off: the error must grow; progress judged",
    "line-centre-motion": "6 m of the centre line with the motion controller: RMS/max error, progress, loop timing",
    "line-above": "the centre line from 0.5 m above it, open loop: the error must grow; progress judged",
    "line-above-motion": "the centre line from 0.5 m above it, closed loop: converge within 3 m, overshoot",
    "curve-fan": "a 7 m sine with the fan, motion and balance control: error, fan tilt, progress",
    "curve-fan-nobalance": "the sine with the fan, balance control off: error and progress (fan tilt shown)",
    "watchdog": "the daemon killed 4 s into the centre line: both watchdogs disarm 0.5 s after the last frame",
}


@dataclass(frozen=True)
class SphereParams:
    """A cell's parameters: path overrides (length m, speed m/s, the car's heading offset deg, sine
    amplitude and wavelength m), the kill time (s into the run) and the pass criteria (m, deg, s,
    ms, %)."""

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
    safe_limit_s: float = 0.5
    motor_error_limit_s: float = 0.3
    imu_freeze_limit_s: float = 0.6
    fault_rms_limit_m: float = 0.08
    fault_max_limit_m: float = 0.15
    min_commands_checked: int = 100
    end_tolerance_m: float = 0.15
    progress_fraction: float = 0.5
    time_margin_s: float = 6.0
    period_error_p99_limit_ms: float = 2.0
    bus_load_limit_pct: float = 30.0

    def __post_init__(self) -> None:
        if self.length_m is not None and not self.length_m > 0:
            raise ValueError(f"length_m must be > 0, got {self.length_m!r}")
        if not self.speed_mps > 0:
            raise ValueError(f"speed_mps must be > 0, got {self.speed_mps!r}")


def definition(scenario: str, params: SphereParams) -> Scenario:
    base = SCENARIOS[scenario]
    return base if params.length_m is None else replace(base, length_m=params.length_m)


def trajectory(scenario: str, params: SphereParams, direction_deg: float = 0.0) -> TrajectoryConfig:
    """The scenario's reference path (the daemon's ``[trajectory]``; the judge rebuilds it the same way)."""
    d = definition(scenario, params)
    return TrajectoryConfig(kind=d.kind, start=LEFT_CENTRE, length=d.length_m, speed=params.speed_mps,  # type: ignore[arg-type]
                            amplitude=params.amplitude_m, wavelength=params.wavelength_m, direction_deg=direction_deg)


def reference_progress(t: np.ndarray | float, speed: float, length: float,
                       start_delay_s: float = _CONTROL.start_delay_s, ramp_s: float = _CONTROL.ramp_s) -> np.ndarray:
    """s_ref(t): arc length (m) the reference has run ``t`` s after the scenario's start: still for
    ``start_delay_s``, a smoothstep speed ramp over ``ramp_s``, then ``speed``; at most ``length``."""
    tt = np.maximum(np.asarray(t, dtype=np.float64) - start_delay_s, 0.0)
    if ramp_s > 0.0:
        u = np.minimum(tt / ramp_s, 1.0)
        ramp = speed * ramp_s * (u**3 - 0.5 * u**4)
        s = np.where(tt < ramp_s, ramp, 0.5 * speed * ramp_s + speed * (tt - ramp_s))
    else:
        s = speed * tt
    return np.minimum(s, length)


def nominal_duration_s(length: float, speed: float) -> float:
    """How long the reference takes over the path (s): start delay, ramps up and down, cruise."""
    return _CONTROL.start_delay_s + 0.5 * _CONTROL.ramp_s + length / speed + _CONTROL.stop_s


def goes_safe(plan: FaultPlan) -> bool:
    """Whether the plan takes the daemon's means away, so that it must stop and exit 3: the link
    (bus off, all frames lost), an axis (motor error) or its IMU (frozen readings)."""
    return bool(plan.kinds & {"bus_off", "motor_error", "sensor_stuck"}) or any(
        w.kind == "frame_loss" and w.param("rate", 0.0) >= 1.0 for w in plan.windows)


def float32(value: float) -> float:
    """``value`` as the CAN frame carries it (IEEE float32)."""
    return float(np.float32(value))


def corrupted_input_vel(applied: list[tuple[int, float]], commanded: Mapping[int, set[float]]) -> int:
    """Set_Input_Vel values (node, rev/s) applied that were never commanded (float32; zero always counts)."""
    return sum(1 for node, value in applied if value != 0.0 and float32(value) not in commanded.get(node, set()))


def progress_along(path: ReferencePath, xy: np.ndarray) -> np.ndarray:
    """The arc length (m) of each position's projection onto ``path``, searched near the last one."""
    out = np.empty(len(xy))
    s: float | None = None
    for i, (x, y) in enumerate(xy):
        s, _ = path.project(float(x), float(y), s, window=1.0)
        out[i] = s
    return out


# ------------------------------------------------------------------------------------------ the judge
def scenario_start(sim: Mapping[str, list]) -> float | None:
    """The scenario's start as the simulator recorded it (UNIX s), or None."""
    starts = [r.payload["t_wall"] for r in sim.get("/sim/scenario", []) if r.payload.get("event") == "start"]
    return float(starts[0]) if starts else None


def judge_records(sim: Mapping[str, list], scenario: str, params: SphereParams, plan: FaultPlan,
                  exit_codes: Mapping[str, int | None], kill_wall: float | None = None,
                  relay_stats: Mapping[str, Any] | None = None, stop_wall: float | None = None, *,
                  wire_arrivals: Mapping[int, Sequence[float]] | None = None) -> list[Figure]:
    """Every judged figure of one cell from the simulator's record ``sim`` (topic → records with
    ``t`` and ``payload``) and the scenario's definition; see the module docstring. ``kill_wall`` and
    ``stop_wall``: when the harness killed the daemon (the watchdog scenario) and when it stopped it
    (UNIX s; the run is judged up to then). ``wire_arrivals``: node → when each Set_Input_Vel frame
    left the daemon's port (the harness's wire tap, UNIX s); the loop's period error is judged on
    them where given, else on the simulator's stamps."""
    d = definition(scenario, params)
    p = params
    t0 = scenario_start(sim)
    truth = sim.get("/sim/sphere/ground_truth", [])
    if t0 is None or len(truth) < 10:
        return [Figure("path_progress", None, "m", d.length_m - p.end_tolerance_m, ">=",
                       f"no scenario start recorded by the simulator or no ground truth ({len(truth)} samples)")]
    path = make_path(trajectory(scenario, p))
    nominal = nominal_duration_s(path.length, p.speed_mps)
    safe = goes_safe(plan)
    window_start = t0 + min((w.start_s for w in plan.windows if w.kind not in ("cpu_load",)), default=0.0)
    if d.kill:
        end = kill_wall if kill_wall is not None else t0 + p.kill_after_s
    elif safe:
        end = window_start
    else:
        end = t0 + nominal + p.time_margin_s
        if stop_wall is not None:
            end = min(end, stop_wall)
    interrupted = d.kill or safe
    t_truth = np.array([r.t for r in truth])
    pos = np.array([r.payload["position"][:2] for r in truth], dtype=np.float64)
    inside = (t_truth >= t0) & (t_truth <= end)
    figures: list[Figure] = []
    if inside.sum() < 2:
        return [Figure("path_progress", None, "m", d.length_m - p.end_tolerance_m, ">=",
                       f"only {int(inside.sum())} ground-truth samples between the start and the end of the run")]
    t_run, xy = t_truth[inside] - t0, pos[inside]
    s_true = progress_along(path, xy)
    reached = float(np.max(s_true))
    err = path.distance(xy[:, 0], xy[:, 1])
    s_ref = reference_progress(t_run, p.speed_mps, path.length)
    lag = float(np.max(s_ref - s_true))
    if interrupted:
        ref_at_end = float(reference_progress(end - t0, p.speed_mps, path.length))
        figures.append(Figure("path_progress", reached, "m", round(p.progress_fraction * ref_at_end, 4), ">=",
                              f"furthest arc length the ball's true centre reached before the "
                              f"{'kill' if d.kill else 'fault'} ({p.progress_fraction:g} × the reference's "
                              f"{ref_at_end:.2f} m then)"))
    else:
        goal = path.length - p.end_tolerance_m
        at_goal = np.nonzero(s_true >= goal)[0]
        t_done = float(t_run[at_goal[0]]) if len(at_goal) else None
        figures += [
            Figure("path_progress", reached, "m", round(goal, 4), ">=",
                   "furthest arc length along the path the ball's true centre reached (simulator ground truth)"),
            Figure("path_completed", 1.0 if t_done is not None else 0.0, "", 1.0, ">=",
                   f"the true centre within {p.end_tolerance_m:g} m of the path's end within "
                   f"{nominal + p.time_margin_s:.1f} s of the start"),
            Figure("time_to_complete", t_done, "s", description=f"start → the true centre at the end "
                   f"(nominal {nominal:.1f} s)"),
        ]
    figures.append(Figure("progress_lag_max", lag, "m", description="largest s_ref(t) − s(t): the reference "
                          "rebuilt from the scenario ahead of the ball"))
    figures += _tracking_figures(d, p, plan, err, xy, s_true, truth, inside, interrupted)
    figures += _bus_figures(sim, t0, end, p)
    figures += _loop_figures(sim, t0, end, plan, p, interrupted, kill_wall, wire_arrivals)
    figures += _axis_figures(sim, d, p, plan, kill_wall, window_start, safe)
    figures += _fault_figures(sim, p, plan, relay_stats, window_start)
    daemon_expected: int | None = None if d.kill else (3 if safe else 0)
    figures += _exit_figures(exit_codes, daemon_expected)
    return figures


def _tracking_figures(d: Scenario, p: SphereParams, plan: FaultPlan, err: np.ndarray, xy: np.ndarray,
                      s_true: np.ndarray, truth: list, inside: np.ndarray, interrupted: bool) -> list[Figure]:
    rms, peak = float(np.sqrt(np.mean(err**2))), float(np.max(err))
    n = max(1, len(err) // 5)
    first, last = float(np.mean(err[:n])), float(np.mean(err[-n:]))
    lossy = bool(plan.kinds & {"error_frames", "sensor_noisy"})
    rms_limit, max_limit = (p.fault_rms_limit_m, p.fault_max_limit_m) if lossy else (None, None)
    figures: list[Figure] = []
    if not d.motion:
        figures += [
            Figure("rms_trajectory_error", rms, "m", description="distance of the ball's centre from the path, RMS"),
            Figure("max_trajectory_error", peak, "m", description="largest distance from the path"),
            Figure("error_first_fifth", first, "m", description="mean error over the first fifth of the run"),
            Figure("error_last_fifth", last, "m", description="mean error over the last fifth of the run"),
        ]
        if not interrupted:
            figures.append(Figure("error_growth", last - first, "m", p.growth_min_m, ">=",
                                  "without the motion controller the error must grow (last fifth − first fifth)"))
    elif d.kind == "line" and d.start == LEFT_CENTRE:
        figures += [
            Figure("rms_trajectory_error", rms, "m", rms_limit or p.line_rms_limit_m, "<=",
                   "distance from the line, RMS"),
            Figure("max_trajectory_error", peak, "m", max_limit or p.line_max_limit_m, "<=",
                   "largest distance from the line"),
            Figure("error_last_fifth", last, "m", description="mean error over the last fifth of the run"),
        ]
    elif d.kind == "line":
        after = s_true >= p.converge_within_m
        settled = float(np.max(err[after])) if after.any() else None
        figures += [
            Figure("rms_trajectory_error", rms, "m", description="distance from the line, RMS (starts at 0.5 m)"),
            Figure("max_trajectory_error", peak, "m", description="largest distance from the line"),
            Figure("error_after_converging", settled, "m", None if interrupted else p.converged_limit_m, "<=",
                   f"largest error once {p.converge_within_m:g} m of the path have been passed"),
            Figure("overshoot", float(max(0.0, -np.min(xy[:, 1]))), "m", p.overshoot_limit_m, "<=",
                   "how far the ball crossed to the other side of the line"),
        ]
    else:
        figures += [
            Figure("rms_trajectory_error", rms, "m", rms_limit or p.curve_rms_limit_m, "<=",
                   "distance from the sine, RMS"),
            Figure("max_trajectory_error", peak, "m", max_limit or p.curve_max_limit_m, "<=",
                   "largest distance from the sine"),
        ]
    if d.fan:
        fan = np.array([np.nan if r.payload.get("fan_tilt") is None else r.payload["fan_tilt"] for r in truth])[inside]
        tilt = float(np.degrees(np.nanmax(np.abs(fan)))) if np.isfinite(fan).any() else None
        figures.append(Figure("max_fan_tilt", tilt, "deg", p.fan_tilt_limit_deg if d.balance else None, "<=",
                              "largest |φ_b| of the fan over the run (ground truth)"))
    return figures


def _bus_figures(sim: Mapping[str, list], start: float, end: float, p: SphereParams) -> list[Figure]:
    windows = [r.payload for r in sim.get("/sim/can/stats", []) if start <= r.t <= end]
    fps = float(np.mean([w["frames_per_s"] for w in windows])) if windows else None
    load = float(np.mean([w["load"] for w in windows])) if windows else None
    peak = float(np.max([w["load"] for w in windows])) if windows else None
    return [
        Figure("bus_frames_per_s", fps, "1/s", description="all frames on the bus during the run (1 s windows)"),
        Figure("bus_load", None if load is None else 100.0 * load, "%", p.bus_load_limit_pct, "<=",
               "bits on the wire (stuff bits included) / 1 Mbit/s, mean over the run"),
        Figure("bus_load_peak", None if peak is None else 100.0 * peak, "%", description="busiest 1 s window"),
    ]


#: SCHED_FIFO priority of the wire tap's thread: above the simulator's (40), below the daemon's (50).
TAP_PRIORITY = 45
SET_INPUT_VEL = cmd_id("Set_Input_Vel")


class TappedSlcanRelay(SlcanRelay):
    """The CAN wire between the daemon's adapter and the simulated controllers: the slcan fault relay
    (a pass-through when the cell has no link fault) that also records when each Set_Input_Vel frame
    came off the daemon's port, before any fault (``input_vel_arrivals``: node → monotonic s), its
    thread under SCHED_FIFO above the simulator so the stamps are the wire's, not the emulation's."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("realtime_priority", TAP_PRIORITY)
        super().__init__(*args, **kwargs)
        self.input_vel_arrivals: dict[int, list[float]] = {}

    def _tap_line(self, direction: int, line: bytes, now: float) -> None:
        if direction != TO_DEVICE:
            return
        frame = frame_of(line)
        if frame is None or frame.extended or frame.remote or frame.arbitration_id & 0x1F != SET_INPUT_VEL:
            return
        self.input_vel_arrivals.setdefault(frame.arbitration_id >> 5, []).append(now)


def input_vel_times(sim: Mapping[str, list], start: float, end: float) -> dict[int, list[float]]:
    """When each controller's Set_Input_Vel frames came onto the bus from the adapter (``bus_t``,
    else when the controller handled them; UNIX s) within [start, end]."""
    out: dict[int, list[float]] = {}
    for r in sim.get("/sim/canmotor/input_vel", []):
        if start <= r.t <= end:
            t = r.payload.get("bus_t")
            out.setdefault(int(r.payload["node"]), []).append(float(r.t if t is None else t))
    return out


def _stream_errors_ms(arrivals: Mapping[int, Sequence[float]]) -> np.ndarray:
    """Period errors (ms) of each node's stream, together."""
    return np.concatenate([period_errors_ms(t, STREAM_PERIOD_S) for t in arrivals.values()]) if arrivals \
        else np.zeros(0)


def _loop_figures(sim: Mapping[str, list], start: float, end: float, plan: FaultPlan, p: SphereParams,
                  interrupted: bool, kill_wall: float | None,
                  wire_arrivals: Mapping[int, Sequence[float]] | None = None) -> list[Figure]:
    arrivals = input_vel_times(sim, start, end)
    device_errors = _stream_errors_ms(arrivals)
    if wire_arrivals is not None:
        errors = _stream_errors_ms({n: [t for t in ts if start <= t <= end] for n, ts in wire_arrivals.items()})
        what = ("the Set_Input_Vel frames as they left the daemon's slcan port (the harness's wire tap; each "
                "node's stream)")
    else:
        errors = device_errors
        what = "the Set_Input_Vel frames as they reached the controllers (simulator's record; each node's stream)"
    # judged over full runs without a link fault; a run cut short by a fault or the kill is too
    # short for a 99th percentile and ends in the daemon's own stop
    timed = not interrupted and not plan.kinds & {"frame_loss", "error_frames", "bus_off"}
    figures = [
        *command_period_figures(errors, what=what, limit_ms=p.period_error_p99_limit_ms if timed else None),
        Figure("device_input_vel_period_error_p99",
               float(np.percentile(device_errors, 99)) if len(device_errors) else None, "ms",
               description="the same frames as the simulated controllers stamped them (the simulator's own "
               "scheduling included), 99th percentile"),
        Figure("commands_received", float(sum(len(t) for t in arrivals.values())), "",
               description="Set_Input_Vel frames the controllers received during the run"),
    ]
    if not plan.windows or plan.kinds <= {"cpu_load"}:
        stopped_at = kill_wall if kill_wall is not None else end
        trips = [e.payload for e in sim.get("/sim/axis/state", [])
                 if start <= e.t <= stopped_at and e.payload["axis_state"] != int(AxisState.CLOSED_LOOP_CONTROL)]
        figures.append(Figure("safety_trips", float(len(trips)), "", 0.0, "<=",
                              "axes that left closed loop during the run with no fault injected (watchdog "
                              "disarms, the daemon's own safe stops)"))
    return figures


def _axis_figures(sim: Mapping[str, list], d: Scenario, p: SphereParams, plan: FaultPlan, kill_wall: float | None,
                  window_start: float, safe: bool) -> list[Figure]:
    truth = sim.get("/sim/sphere/ground_truth", [])
    last_states = truth[-1].payload["axis_state"] if truth else []
    idle = float(bool(last_states) and all(s == int(AxisState.IDLE) for s in last_states))
    figures = [Figure("axes_idle_at_end", idle, "", 1.0, ">=", "both axes IDLE when the simulator stopped "
                      "(after the daemon's stop, kill or safe stop)")]
    if kill_wall is None:
        return figures
    return figures + watchdog_figures(sim, p, kill_wall)


def link_lost(plan: FaultPlan) -> bool:
    """Whether the plan cuts the link between daemon and controllers (bus off, every frame lost)."""
    return "bus_off" in plan.kinds or any(w.kind == "frame_loss" and w.param("rate", 0.0) >= 1.0
                                          for w in plan.windows)


def watchdog_figures(sim: Mapping[str, list], p: SphereParams, since_wall: float) -> list[Figure]:
    """Each controller's watchdog disarm after ``since_wall`` (the daemon killed, the link cut): the
    time from the last Set_Input_Vel it received to its axis going IDLE with WATCHDOG_TIMER_EXPIRED,
    from the controllers' own record, within [timeout − 5 ms, timeout + 50 ms]."""
    figures: list[Figure] = []
    watchdog = int(AxisError.WATCHDOG_TIMER_EXPIRED)
    events = [r.payload for r in sim.get("/sim/axis/state", []) if r.t >= since_wall - 1.0]
    for node in (0, 1):
        disarm = next((e for e in events if e["node"] == node and e["axis_state"] == int(AxisState.IDLE)
                       and e["axis_error"] & watchdog), None)
        latency = None if disarm is None else disarm["since_last_set_input_vel_s"]
        figures += [
            Figure(f"watchdog_disarm_node{node}", latency, "s", p.watchdog_s + 0.05, "<=",
                   "last Set_Input_Vel (the controller's record) → axis IDLE with WATCHDOG_TIMER_EXPIRED"),
            Figure(f"watchdog_disarm_min_node{node}", latency, "s", p.watchdog_s - 0.005, ">=",
                   "not before the watchdog timeout"),
        ]
    return figures


#: The simulator stamps a fault's edge and the axis state it causes microseconds apart, in either
#: order (s): an IDLE this close before a time still counts as after it.
SAME_INSTANT_S = 0.002


def _first_idle_after(sim: Mapping[str, list], node: int, t: float) -> float | None:
    return next((float(r.t) for r in sim.get("/sim/axis/state", []) if r.payload["node"] == node
                 and r.t >= t - SAME_INSTANT_S and r.payload["axis_state"] == int(AxisState.IDLE)), None)


def _fault_figures(sim: Mapping[str, list], p: SphereParams, plan: FaultPlan, relay_stats: Mapping[str, Any] | None,
                   window_start: float) -> list[Figure]:
    kinds = plan.kinds
    figures: list[Figure] = []
    device_edges = [r for r in sim.get("/sim/fault", []) if r.payload["edge"] == "start"]
    device_kinds = {w.kind for w in plan.windows} & {"motor_error", "sensor_stuck", "sensor_noisy", "body_stuck"}
    if device_kinds:
        figures.append(Figure("device_faults_applied", float(len(device_edges)), "",
                              float(len([w for w in plan.windows if w.kind in device_kinds])), ">=",
                              "fault windows the simulator recorded starting"))
        starts = [float(r.t) for r in device_edges]
        if starts:
            window_start = min(starts)
    if goes_safe(plan):
        applied = [r for r in sim.get("/sim/canmotor/input_vel", []) if r.payload["accepted"]]
        driving = [float(r.t) for r in applied if r.t >= window_start and r.payload["input_vel"] != 0.0]
        limit = (p.motor_error_limit_s if "motor_error" in kinds else
                 p.imu_freeze_limit_s if "sensor_stuck" in kinds else p.safe_limit_s)
        figures.append(Figure("stopped_driving_after", max(driving) - window_start if driving else 0.0, "s", limit,
                              "<=", "fault window start → the last non-zero Set_Input_Vel the controllers applied"))
        idle = [_first_idle_after(sim, n, window_start) for n in (0, 1)]
        both = None if any(t is None for t in idle) else max(t for t in idle if t is not None) - window_start
        figures.append(Figure("axes_idle_after_fault", both, "s", limit + p.watchdog_s + 0.05, "<=",
                              "fault window start → both axes IDLE (the controllers' record; the daemon's idle request "
                              "or, with the link gone, the watchdogs)"))
    if link_lost(plan):
        figures += watchdog_figures(sim, p, window_start)
    if "motor_error" in kinds:
        w = next(w for w in plan.windows if w.kind == "motor_error")
        node = int(w.param("node", 0))
        other = 1 - node if node in (0, 1) else 0
        fault_idle = _first_idle_after(sim, node, window_start)
        other_idle = None if fault_idle is None else _first_idle_after(sim, other, fault_idle)
        figures.append(Figure("other_axis_idle_after_motor_error", None if other_idle is None or fault_idle is None
                              else other_idle - fault_idle, "s", p.motor_error_limit_s, "<=",
                              "faulted axis disarmed → the other axis IDLE (the controllers' record)"))
    if kinds & {"error_frames", "frame_loss"} and not goes_safe(plan):
        applied = [(int(r.payload["node"]), float(r.payload["input_vel"]))
                   for r in sim.get("/sim/canmotor/input_vel", []) if r.payload["accepted"]]
        summary = sim.get("/sim/summary", [])
        adapter = summary[-1].payload.get("adapter", {}) if summary else {}
        to_dev = dict((relay_stats or {}).get("to_device", {}))
        garbled = to_dev.get("garbled", 0) + dict((relay_stats or {}).get("to_host", {})).get("garbled", 0)
        figures += [
            Figure("commands_checked", float(len(applied)), "", float(p.min_commands_checked), ">=",
                   "Set_Input_Vel the controllers applied"),
            Figure("commands_out_of_range", float(sum(1 for _, v in applied if not abs(v) <= 10.0)), "", 0.0, "<=",
                   "applied Set_Input_Vel beyond the axes' velocity limit (10 rev/s): a corrupted frame executed"),
            Figure("frames_destroyed", float(garbled + to_dev.get("lost", 0)), "", 1.0, ">=",
                   "frames the relay garbled or lost (the relay's record)"),
            Figure("adapter_rejected_lines", float(adapter.get("errors", 0)), "", float(to_dev.get("garbled", 0)),
                   ">=", "lines the simulated adapter refused: at least every garbled line sent to it"),
        ]
    if relay_stats is not None:
        for direction in ("to_device", "to_host"):
            dd = dict(relay_stats.get(direction, {}))
            figures.append(Figure(f"relay_frames_{direction}", float(dd.get("frames", 0)), "",
                                  description=f"frame lines through the relay {direction}; " + ", ".join(
                                      f"{k} {v}" for k, v in dd.items() if k in ("lost", "garbled", "bus_off_dropped",
                                                                                  "bells", "invalid_frame_lines"))))
    return figures


def _exit_figures(codes: Mapping[str, int | None], daemon_expected: int | None) -> list[Figure]:
    def code(name: str) -> float | None:
        c = codes.get(name)
        return None if c is None else float(c)

    figures = [Figure("simulator_exit_code", code("simulator"), "", 0.0, "==", "0 = clean stop on SIGTERM")]
    if daemon_expected is None:
        figures.append(Figure("daemon_exit_code", code("daemon"), "", description="killed by the scenario"))
    else:
        meaning = "3 = gone safe after the fault" if daemon_expected == 3 else "0 = clean stop on SIGTERM"
        figures.append(Figure("daemon_exit_code", code("daemon"), "", float(daemon_expected), "==", meaning))
    return figures


def daemon_figures(daemon: Mapping[str, list], health: Mapping[str, Any], truth: list,
                   t0: float | None) -> list[Figure]:
    """What the daemon says of itself: information only (``source = "daemon"``)."""
    events = [r for r in daemon.get("/sphere/event", []) if r.payload.get("event") == "path done"]
    faults = [r for r in daemon.get("/sphere/event", []) if r.payload.get("event") == "fault"]
    loop = daemon.get("/sphere/loop", [])
    stats = loop[-1].payload if loop else (health.get("loop") or {})
    summary = daemon.get("/sphere/summary", [])
    cpu = summary[-1].payload.get("cpu_percent") if summary else health.get("cpu_percent")
    odo = None
    state = daemon.get("/sphere/state", [])
    if state and truth:
        t = np.array([r.t for r in state])
        est = np.array([r.payload["position"] for r in state])
        tt = np.array([r.t for r in truth])
        pos = np.array([r.payload["position"][:2] for r in truth])
        gx, gy = np.interp(t, tt, pos[:, 0]), np.interp(t, tt, pos[:, 1])
        odo = float(np.max(np.hypot(est[:, 0] - gx, est[:, 1] - gy)))
    return [
        Figure("daemon_path_done", 1.0 if events else 0.0, "", description="the daemon's own \"path done\" event",
               source="daemon"),
        Figure("daemon_fault_event_after", None if not faults or t0 is None else faults[0].t - t0, "s",
               description="scenario start → the daemon's first fault event: " + (
                   str(faults[0].payload.get("error", ""))[:120] if faults else "none"), source="daemon"),
        Figure("daemon_odometry_max_error", odo, "m", description="the daemon's dead reckoning vs ground truth",
               source="daemon"),
        Figure("daemon_loop_period_error_p99", stats.get("period_err_p99_ms"), "ms", source="daemon",
               description="the daemon's own loop statistics"),
        Figure("daemon_loop_exec_p99", stats.get("exec_p99_ms"), "ms", source="daemon",
               description="the daemon's loop body time, p99"),
        Figure("daemon_loop_overruns", stats.get("overruns"), "", source="daemon",
               description="ticks that ended after the next deadline"),
        Figure("daemon_cpu_percent_reported", cpu, "%", source="daemon", description="the daemon's own CPU figure"),
    ]


# ------------------------------------------------------------------------------------------ the harness
class SphereHarness(RobotHarness):
    """The spherical robot under :func:`hil.engine.run_cell` (see the module docstring)."""

    robot = "sphere"
    Params = SphereParams
    scenarios: ClassVar[Mapping[str, str]] = SCENARIO_TEXT
    controls: ClassVar[Mapping[str, str]] = {
        "zero-commands": "opens the CAN link through drivers.canmotor, arms both axes and streams zero velocity, "
                         "while logging a plausible reference, state and a \"path completed\" event",
        "wrong-path": "the real sphere daemon driving the scenario's path turned 90° to the left",
    }
    config_name = "sphere.toml"

    def not_applicable(self, scenario: str, fault: str) -> str | None:
        """The watchdog scenario is about the controllers disarming after the daemon dies: a fault
        that takes the robot to safe before the kill (3 s < 4 s) leaves nothing for it to judge."""
        if SCENARIOS[scenario].kill and fault != "none" and goes_safe(fault_plan(self.robot, fault)):
            return ("the fault takes the robot to safe before the daemon is killed; the watchdog scenario "
                    "judges the controllers' disarm after the kill (its go-safe figures are judged on every "
                    "tracking scenario)")
        return None

    def make_params(self, scenario: str, overrides: Mapping[str, Any] | None) -> SphereParams:
        return super().make_params(scenario, overrides)

    # ---- hooks
    def simulator_argv(self, run: CellRun) -> list[str]:
        from hil.engine import jetbridge_command

        d = definition(run.spec.scenario, run.params)
        argv = [*jetbridge_command(), "sim", "sphere", "--endpoints", str(run.out_dir / "endpoints.json"),
                "--record", str(run.sim_record), f"--start={d.start[0]},{d.start[1]}",
                f"--heading={run.params.heading_offset_deg}"]
        for stale in ("sim.mcap", "daemon.mcap", "relay.json"):
            (run.out_dir / stale).unlink(missing_ok=True)
        return [*argv, "--fan"] if d.fan else argv

    def connect(self, run: CellRun, endpoints: dict[str, Any]) -> dict[str, Any]:
        """The daemon's slcan channel is the wire tap's (:class:`TappedSlcanRelay`) in every cell: a
        pass-through that stamps each frame, and the fault relay where the cell has link faults."""
        relay = TappedSlcanRelay(endpoints["can"]["channel"], run.spec.link_plan,
                                 link=run.out_dir / "can-relay").start()
        run.relays.append(relay)
        kinds = ", ".join(sorted(run.spec.link_plan.kinds)) if run.spec.link_plan.windows else "no fault (tap only)"
        run.progress(f"[{run.spec.name}] CAN relay on {relay.endpoint}: {kinds}")
        return {**endpoints, "can": {**endpoints["can"], "channel": relay.endpoint}}

    def config_for(self, run: CellRun, endpoints: dict[str, Any], direction_deg: float = 0.0,
                   motion: bool | None = None) -> SphereConfig:
        """The deployed configuration naming ``endpoints`` (``direction_deg``/``motion``: the wrong-path control's)."""
        can = endpoints["can"]
        d = definition(run.spec.scenario, run.params)
        return SphereConfig(
            can=CanLinkConfig(interface=can["interface"], channel=can["channel"], bitrate=int(can["bitrate"]),
                              sleep_after_open=0.0, nodes=tuple(endpoints["nodes"])),  # type: ignore[arg-type]
            control=ControlConfig(motion=d.motion if motion is None else motion, balance=d.balance),
            trajectory=trajectory(run.spec.scenario, run.params, direction_deg),
            odometry=OdometryConfig(start=d.start),
            safety=SafetyConfig(when_done="hold", on_fault="exit"),
            output=OutputConfig(telemetry=run.daemon_record, health=run.health_path),
        )

    def daemon_config(self, run: CellRun, endpoints: dict[str, Any]) -> str:
        return dump_config(self.config_for(run, endpoints))

    def control_argv(self, run: CellRun, control: str, config_path: Path) -> list[str]:
        if control == "wrong-path":
            wrong = run.out_dir / "sphere-wrong-path.toml"
            wrong.write_text(dump_config(self.config_for(run, run.daemon_endpoints, direction_deg=90.0, motion=True)))
            return self.daemon_argv(run, wrong)
        if control == "zero-commands":
            return [sys.executable, "-m", "hil.controls", "sphere.zero-commands", "--config", str(config_path)]
        if control == "idle":
            return super().control_argv(run, control, config_path)
        raise CellSpecError(f"sphere: control {control!r} has no command")

    def wait_active(self, run: CellRun, timeout_s: float = 60.0) -> None:
        super().wait_active(run, run.params.startup_timeout_s)

    def _wait(self, run: CellRun, until: float, stop_on_done: bool = False) -> None:
        """Until monotonic ``until`` (the simulator must stay up; the daemon may exit: that is judged)."""
        next_report = time.monotonic() + 5.0
        while (now := time.monotonic()) < until:
            if run.sim is not None and not run.sim.alive():
                raise ProcessFailedError(f"simulator exited early with {run.sim.returncode()}:\n{run.sim.log_tail()}")
            if now >= next_report:
                health = read_json(run.health_path)
                since = now - (run.t_start or now)
                run.progress(f"[{run.spec.name}] {since:5.1f} s  daemon: {health.get('phase', '')}")
                next_report += 5.0
            if stop_on_done and str(read_json(run.health_path).get("phase", "")).startswith("done"):
                until = min(until, now + 1.0)
                stop_on_done = False
            time.sleep(0.05)

    def run_scenario(self, run: CellRun) -> None:
        d, p = definition(run.spec.scenario, run.params), run.params
        assert run.t_start is not None and run.daemon is not None
        run.extra["cpu0"] = (run.daemon.cpu_seconds(), time.monotonic())
        if d.kill:
            self._wait(run, run.t_start + p.kill_after_s)
            self._note_cpu(run)
            run.progress(f"[{run.spec.name}] killing the daemon (SIGKILL) {p.kill_after_s:g} s into the run")
            run.extra["kill_wall"] = time.time()
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(run.daemon.pid, signal.SIGKILL)
            run.exit_codes["daemon"] = run.daemon.wait(5.0)
            self._wait(run, time.monotonic() + p.watchdog_s + 1.0)
        elif goes_safe(run.spec.plan):
            last = max(w.start_s for w in run.spec.plan.windows)
            self._wait(run, run.t_start + last + 3.0)
            self._note_cpu(run)
        else:
            path = make_path(trajectory(run.spec.scenario, p))
            self._wait(run, run.t_start + nominal_duration_s(path.length, p.speed_mps) + p.time_margin_s,
                       stop_on_done=run.spec.control == "none")
            self._note_cpu(run)

    def _note_cpu(self, run: CellRun) -> None:
        cpu0, t0 = run.extra.get("cpu0", (None, None))
        cpu1 = run.daemon.cpu_seconds() if run.daemon is not None else None
        if cpu0 is not None and cpu1 is not None and t0 is not None and time.monotonic() > t0:
            run.extra["daemon_cpu_percent"] = 100.0 * (cpu1 - cpu0) / (time.monotonic() - t0)

    def stop(self, run: CellRun) -> None:
        run.extra["stop_wall"] = time.time()
        if run.daemon is not None:
            code = run.daemon.terminate(10.0)
            run.exit_codes.setdefault("daemon", code)
        time.sleep(0.3)  # the simulator records the axes going idle
        for relay in run.relays:
            relay.stop()
        if run.sim is not None:
            run.exit_codes["simulator"] = run.sim.terminate(10.0)

    def judge(self, run: CellRun) -> list[Figure]:
        sim = run.sim_topics()
        relay = run.relays[0] if run.relays else None
        relay_stats = relay.stats if relay is not None else None
        wire: dict[int, list[float]] | None = None
        if isinstance(relay, TappedSlcanRelay):  # the tap's monotonic stamps on the record's wall axis
            offset = time.time() - time.monotonic()
            wire = {node: [t + offset for t in times] for node, times in relay.input_vel_arrivals.items()}
        if relay_stats is not None:
            (run.out_dir / "relay.json").write_text(json.dumps(
                {**relay_stats, "scheduling": getattr(relay, "scheduling", None), "input_vel_arrivals_wall_s": wire},
                default=str))
        figures = judge_records(sim, run.spec.scenario, run.params, run.spec.plan, run.exit_codes,
                                run.extra.get("kill_wall"), relay_stats, run.extra.get("stop_wall"),
                                wire_arrivals=wire)
        figures.append(Figure("daemon_cpu_measured", run.extra.get("daemon_cpu_percent"), "% of one core",
                              description="the daemon process's CPU over the run until it stopped or was killed "
                              "(the harness's /proc reading)"))
        figures += daemon_figures(run.daemon_topics(), read_json(run.health_path),
                                  sim.get("/sim/sphere/ground_truth", []), scenario_start(sim))
        return figures

    def plot(self, run: CellRun) -> list[Path]:
        try:
            return plot(run)
        except (ValueError, KeyError, IndexError):
            return []


def plot(run: CellRun) -> list[Path]:
    """Trajectory and error over time (PNG) from the simulator's ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = run.sim_topics()
    t0 = scenario_start(sim)
    truth = sim.get("/sim/sphere/ground_truth", [])
    if t0 is None or not truth:
        return []
    d = definition(run.spec.scenario, run.params)
    path = make_path(trajectory(run.spec.scenario, run.params))
    t = np.array([r.t for r in truth]) - t0
    xy = np.array([r.payload["position"][:2] for r in truth])
    keep = t >= 0.0
    t, xy = t[keep], xy[keep]
    paths: list[Path] = []
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    (x0, x1), (y0, y1) = FIELD
    ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.6", lw=1.0))
    ax.plot(path.points[:, 0], path.points[:, 1], "k--", lw=1.2, label="reference path")
    ax.plot(xy[:, 0], xy[:, 1], "C0", lw=1.6, label="ball centre (simulator ground truth)")
    ax.plot(*d.start, "go", ms=6, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{run.spec.name}: trajectory")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    paths.append(run.out_dir / "trajectory.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8.0, 3.4))
    ax.plot(t, path.distance(xy[:, 0], xy[:, 1]) * 100.0, "C3", lw=1.4, label="distance from the path")
    for w in run.spec.plan.windows:
        if w.kind != "cpu_load":
            ax.axvspan(w.start_s, min(w.end_s, float(t[-1]) if len(t) else w.start_s), color="C1", alpha=0.15)
    ax.set_xlabel("time since the scenario's start (s)")
    ax.set_ylabel("trajectory error (cm)")
    ax.set_title(f"{run.spec.name}: distance of the ball's centre from the path")
    ax.grid(alpha=0.3)
    paths.append(run.out_dir / "error.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


__all__ = ["SCENARIOS", "Scenario", "SphereHarness", "SphereParams", "goes_safe", "judge_records",
           "nominal_duration_s", "reference_progress", "scenario_start", "trajectory"]
