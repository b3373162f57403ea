"""The MWOR tracking HIL run: simulator and daemon as two processes, exactly as deployed.

1. ``jetbridge sim mwor --endpoints … --record sim.mcap`` starts; its endpoints file names the pty.
2. A daemon config (TOML, the deployed format) naming that pty is written, and
   ``jetbridge daemon mwor --config mwor.toml`` starts.
3. After the trajectory (plus its start delay and a margin) the daemon gets SIGTERM, then the
   simulator; both must exit 0.
4. The run is judged from the simulator's ground truth against the daemon's reference
   (both time-stamped in wall time): RMS and maximum position error, the heading error, and
   the health of the processes; the plots show reference and actual paths and the error.

Fault cells (``FAULT_NAMES``; ``cell_spec`` builds them): a :class:`hil.proxies.serial_relay.SerialRelay`
between the daemon and the simulator's pty carries the link faults (the daemon's config names the
relay's stable path), the simulator applies the device faults (``--fault-plan``). The scenario's
start (the plan's t = 0) is the moment the daemon's trajectory begins: the cell waits for the
daemon's "active" health plus the trajectory's start delay, then starts the relay's clock and
sends the simulator SIGUSR1. The catalogue and what each fault cell asserts:

* ``serial-unplug`` (USB unplugged 2 s mid-run) and ``device-silent`` (the board's serial side
  hangs 2 s): the wheels stop within the firmware's 500 ms of the last command the device received
  (``wheels_stopped_after_last_command`` ≤ 0.5 s + one 20 ms tick + 30 ms margin, from the
  simulator's record of received writes and applied goals); the daemon declares the link lost; the
  device receives velocity commands again within ``recovery_limit_s`` of the window's end; from
  ``settle_s`` after it the daemon's own tracking error is back below ``recovered_limit_m`` and the
  true error below ``recovered_truth_limit_m`` (on reconnect the daemon's odometry counts the wheels'
  motion during the outage, bounded by what the last command could have driven before the
  firmware stopped it).
* ``serial-bit-errors`` (one bit flipped in 2·10⁻⁴ of the bytes, both ways) and
  ``serial-byte-loss`` (10⁻⁴ of the bytes dropped and as many random bytes inserted): zero
  corrupted velocity commands applied (every cmd_velocity WRITE the device accepted equals one the
  daemon sent, after the driver's clamping and ×100 rounding); tracking within the looser
  ``fault_rms_limit_m`` / ``fault_max_limit_m``, the maximum judged outside the link losses the
  daemon may declare during a burst of damage (it stops the wheels; the bound resumes ``settle_s``
  after the link is back, and every loss must be followed by the link coming back); the relay really corrupted bytes.
* ``serial-delay`` (2 ms + up to 1 ms each way): tracking within the normal limits, no link loss,
  the added latency measured.

Each cell writes ``faults.json`` (the windows as applied, seconds on the plots' time axis, with the
relay's counts) and shades the windows in its error plot.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.opencr import control_table as ct
from faults.plans import DEVICE_FAULTS, LINK_FAULTS, NO_FAULT, FaultPlan, FaultWindow
from hil.process import (
    ManagedProcess,
    ProcessFailedError,
    check_alive,
    read_json,
    stop_all,
    wait_for_endpoints,
    wait_for_health_state,
)
from hil.proxies.serial_relay import SerialRelay
from hil.report import CellResult, Figure
from onboard.daemons.mwor import MworConfig, OpenCRLinkConfig, OutputConfig, TrajectoryConfig
from onboard.runtime.config import dump_config
from onboard.runtime.telemetry import read_telemetry


@dataclass(frozen=True)
class MworRunSpec:
    """One tracking run: trajectory, its duration (s), loop rate (Hz) and the pass criteria (m)."""

    name: str = "mwor-figure-eight"
    trajectory: str = "figure_eight"
    heading: str = "tangent"
    duration_s: float = 30.0
    start_delay_s: float = 1.0
    rate_hz: float = 50.0
    rms_limit_m: float = 0.02
    max_limit_m: float = 0.05
    heading_rms_limit_rad: float = 0.05
    startup_timeout_s: float = 60.0
    fault: FaultPlan = field(default=NO_FAULT)
    seed: int = 0
    stop_limit_s: float = 0.55
    recovery_limit_s: float = 1.5
    settle_s: float = 4.0
    recovered_limit_m: float = 0.05
    recovered_truth_limit_m: float = 0.05
    fault_rms_limit_m: float = 0.03
    fault_max_limit_m: float = 0.08
    min_commands_checked: int = 100

    def __post_init__(self) -> None:
        suffix = ("" if self.fault.name == "none" else f"-{self.fault.name}") + (f"-s{self.seed}" if self.seed else "")
        if suffix and not self.name.endswith(suffix):
            object.__setattr__(self, "name", self.name + suffix)


#: Scenario name → trajectory kind.
SCENARIOS = {"figure-eight": "figure_eight", "circle": "circle", "line": "line", "rounded-square": "rounded_square"}
SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIOS)


@dataclass(frozen=True)
class FaultSpec:
    """A catalogue fault: its window kinds with their parameters, and the default window (s)."""

    kinds: tuple[tuple[str, Mapping[str, float]], ...]
    start_s: float
    duration_s: float

    def plan(self, name: str, seed: int, overrides: Mapping[str, Any] | None = None) -> FaultPlan:
        """The plan, ``overrides`` (start_s, duration_s, any of the kinds' parameters) applied."""
        overrides = dict(overrides or {})
        known = {"start_s", "duration_s"} | {k for _, params in self.kinds for k in params} | {"direction"}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"fault {name}: unknown parameter(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}")
        for key, value in overrides.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"fault {name}: {key} must be a finite number, got {value!r}")
        start = float(overrides.pop("start_s", self.start_s))
        duration = float(overrides.pop("duration_s", self.duration_s))
        windows = []
        for kind, params in self.kinds:
            merged = {**params, **{k: v for k, v in overrides.items() if k in params or k == "direction"}}
            windows.append(FaultWindow(kind, start, duration, merged))
        return FaultPlan(name, tuple(windows), seed)


FAULTS: dict[str, FaultSpec] = {
    "serial-unplug": FaultSpec((("unplug", {}),), 8.0, 2.0),
    "serial-bit-errors": FaultSpec((("bit_errors", {"rate": 2e-4}),), 2.0, 1e9),
    "serial-byte-loss": FaultSpec((("drop_bytes", {"rate": 1e-4}), ("insert_bytes", {"rate": 1e-4})), 2.0, 1e9),
    "serial-delay": FaultSpec((("delay", {"delay_ms": 2.0, "jitter_ms": 1.0}),), 0.0, 1e9),
    "device-silent": FaultSpec((("device_silent", {}),), 8.0, 2.0),
}
FAULT_NAMES: tuple[str, ...] = ("none", *FAULTS)
_LINK_LOSS = frozenset({"unplug", "device_silent"})
_CORRUPTING = frozenset({"bit_errors", "drop_bytes", "insert_bytes"})


def cell_spec(scenario: str, fault: str = "none", seed: int = 0, params: Mapping[str, Any] | None = None,
              fault_params: Mapping[str, Any] | None = None) -> MworRunSpec:
    """The RunSpec of one cell: ``scenario`` (SCENARIO_NAMES), ``fault`` (FAULT_NAMES), ``seed``;
    ``params`` override RunSpec fields (limits included), ``fault_params`` the fault's window
    (start_s, duration_s) and parameters. ValueError names the bad scenario/fault/key/value."""
    if scenario not in SCENARIOS:
        raise ValueError(f"mwor: unknown scenario {scenario!r}; known: {', '.join(SCENARIO_NAMES)}")
    if fault not in FAULT_NAMES:
        raise ValueError(f"mwor: unknown fault {fault!r}; known: {', '.join(FAULT_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"mwor: seed must be an integer >= 0, got {seed!r}")
    if fault == "none" and fault_params:
        raise ValueError("mwor: fault_params given for fault 'none'")
    plan = NO_FAULT if fault == "none" else FAULTS[fault].plan(fault, seed, fault_params)
    overrides = dict(params or {})
    fields = set(MworRunSpec.__dataclass_fields__) - {"fault", "seed", "name", "trajectory"}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"mwor: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    for key, value in overrides.items():
        default = getattr(MworRunSpec, key)
        if isinstance(default, int | float) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"mwor: parameter {key} must be a finite number, got {value!r}")
        elif not isinstance(value, type(default)):
            raise ValueError(f"mwor: parameter {key} must be a {type(default).__name__}, got {value!r}")
    return MworRunSpec(name=f"mwor-{scenario}", trajectory=SCENARIOS[scenario], fault=plan, seed=seed, **overrides)


def jetbridge_command() -> list[str]:
    """The installed ``jetbridge`` console script beside this interpreter (as deployed)."""
    script = Path(sys.executable).with_name("jetbridge")
    if script.exists():
        return [str(script)]
    found = shutil.which("jetbridge")
    if found:
        return [found]
    return [sys.executable, "-m", "onboard.cli"]


@dataclass
class _Series:
    t: np.ndarray
    values: np.ndarray


def _series(records: list, keys: list[str]) -> _Series:
    t = np.array([r.t for r in records], dtype=np.float64)
    values = np.array([[np.asarray(r.payload[k], dtype=np.float64) for k in keys] for r in records])
    return _Series(t, values.reshape(len(records), -1))


def _by_topic(path: Path) -> dict[str, list]:
    """Every record of a telemetry file, grouped by topic (one pass over the file)."""
    out: dict[str, list] = {}
    for record in read_telemetry(path):
        out.setdefault(record.topic, []).append(record)
    return out


def judge(out_dir: Path, spec: MworRunSpec) -> tuple[list[Figure], dict[str, np.ndarray]]:
    """Figures of one run from ``sim.mcap`` (ground truth) and ``daemon.mcap`` (reference)."""
    sim_log, daemon_log = _by_topic(out_dir / "sim.mcap"), _by_topic(out_dir / "daemon.mcap")
    truth, summary = sim_log.get("/sim/ground_truth", []), sim_log.get("/sim/summary", [])
    cmds, states = daemon_log.get("/mwor/cmd", []), daemon_log.get("/mwor/state", [])
    loop = daemon_log.get("/mwor/loop", [])
    if not truth or not cmds:
        raise ProcessFailedError(f"no data to judge: {len(truth)} ground-truth and {len(cmds)} command records")
    gt = _series(truth, ["x", "y", "theta"])
    tracking = [r for r in cmds if 0.0 <= r.payload["t_trajectory"] <= spec.duration_s]
    ref = _series(tracking, ["reference_pose"])
    t = ref.t
    inside = (t >= gt.t[0]) & (t <= gt.t[-1])
    t, ref_pose = t[inside], ref.values[inside]
    x = np.interp(t, gt.t, gt.values[:, 0])
    y = np.interp(t, gt.t, gt.values[:, 1])
    theta = np.interp(t, gt.t, np.unwrap(gt.values[:, 2]))
    pos_err = np.hypot(x - ref_pose[:, 0], y - ref_pose[:, 1])
    head_err = (theta - ref_pose[:, 2] + math.pi) % (2 * math.pi) - math.pi
    covered = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    est = _series(states, ["pose"]) if states else None
    est_err = None
    if est is not None:
        ex = np.interp(est.t, gt.t, gt.values[:, 0])
        ey = np.interp(est.t, gt.t, gt.values[:, 1])
        est_err = float(np.max(np.hypot(est.values[:, 0] - ex, est.values[:, 1] - ey)))
    periods = np.diff(np.array([r.t for r in cmds]))
    sim = summary[-1].payload if summary else {}
    loop_stats = loop[-1].payload if loop else {}
    figures = [
        Figure("rms_position_error", float(np.sqrt(np.mean(pos_err**2))), "m", spec.rms_limit_m,
               description="RMS distance of the true position (simulator) from the reference"),
        Figure("max_position_error", float(np.max(pos_err)), "m", spec.max_limit_m,
               description="largest distance of the true position from the reference"),
        Figure("rms_heading_error", float(np.sqrt(np.mean(head_err**2))), "rad", spec.heading_rms_limit_rad,
               description="RMS of true heading minus reference heading"),
        Figure("tracked_time", covered, "s", spec.duration_s - 1.0, ">=",
               description="span of the trajectory covered by ground truth and commands"),
        Figure("odometry_max_error", est_err, "m",
               description="largest distance of the daemon's pose estimate from ground truth"),
        Figure("command_period_p99", float(np.percentile(periods, 99)) * 1e3 if len(periods) else None, "ms",
               description="99th percentile of the interval between logged commands"),
        Figure("loop_late_p99", loop_stats.get("late_p99_ms"), "ms",
               description="daemon's own measure: 99th percentile of tick start − deadline"),
        Figure("loop_period_error_p99", loop_stats.get("period_err_p99_ms"), "ms",
               description="daemon's own measure: 99th percentile of |actual period − nominal|"),
        Figure("loop_overruns", loop_stats.get("overruns"), "",
               description="control ticks that started after the next tick's deadline"),
        Figure("sim_real_time_factor", sim.get("real_time_factor"), "",
               description="simulated time / wall time"),
        Figure("sim_compute_real_time_factor", sim.get("compute_real_time_factor"), "",
               description="simulated time / physics compute time (headroom)"),
        Figure("device_crc_errors", sim.get("crc_errors"), "", 0, "<=",
               description="packets the simulated OpenCR rejected for a bad CRC"),
    ]
    series = {"t": t - t[0], "t_wall": t, "x": x, "y": y, "ref_x": ref_pose[:, 0], "ref_y": ref_pose[:, 1],
              "pos_err": pos_err, "head_err": head_err}
    if est is not None:
        series["est_x"], series["est_y"] = est.values[:, 0], est.values[:, 1]
    return figures, series


# ------------------------------------------------------------------------------ fault judging
def wheel_stop_reaction(write_t: np.ndarray, goal_t: np.ndarray, goal_zero: np.ndarray,
                        window_start: float) -> tuple[float | None, float | None, float | None]:
    """(reaction s, stop time, last write time): the first tick at or after ``window_start`` (s)
    whose wheel goals are all zero, less the last WRITE the device accepted before it."""
    after = np.flatnonzero((goal_t >= window_start) & goal_zero)
    if not len(after):
        return None, None, None
    t_stop = float(goal_t[after[0]])
    before = write_t[write_t <= t_stop]
    if not len(before):
        return None, t_stop, None
    return t_stop - float(before[-1]), t_stop, float(before[-1])


def first_at_or_after(t: np.ndarray, since: float) -> float | None:
    """The first time in ``t`` at or after ``since`` (s), or None."""
    later = t[t >= since]
    return float(later.min()) if len(later) else None


def quantized_commands(body_velocity: np.ndarray, max_linear: float = 1.0, max_angular: float = 3.0) -> set[tuple]:
    """What the driver writes for each commanded (vx, vy, wz): clamped to its limits, ×100, rounded."""
    lim = np.array([max_linear, max_linear, max_angular])
    v = np.asarray(body_velocity, dtype=np.float64).reshape(-1, 3)
    q = np.round(np.clip(v, -lim, lim) * ct.CMD_VELOCITY_SCALE)
    return {tuple(int(v) for v in row) for row in q}


def corrupted_commands(applied: np.ndarray, sent: set[tuple]) -> int:
    """Velocity WRITEs the device applied (raw ×100 triples) that the daemon never sent (a stop,
    all zero, is always a sent command: the daemon's safety writes)."""
    allowed = sent | {(0, 0, 0)}
    return sum(1 for row in np.asarray(applied).reshape(-1, 3) if tuple(int(v) for v in row) not in allowed)


def _window_edges(sim_log: dict[str, list], kind: str) -> list[tuple[float, float | None]]:
    """(start, end) wall times of a device fault from the simulator's ``/sim/fault`` record."""
    out: list[tuple[float, float | None]] = []
    for r in sim_log.get("/sim/fault", []):
        if r.payload["kind"] != kind:
            continue
        if r.payload["edge"] == "start":
            out.append((r.t, None))
        elif out and out[-1][1] is None:
            out[-1] = (out[-1][0], r.t)
    return out


def fault_windows_wall(spec: MworRunSpec, sim_log: dict[str, list], relay_windows: list[dict],
                       t0_wall: float | None, end_wall: float) -> list[dict[str, Any]]:
    """Every fault window as applied, in wall time: the relay's (plan axis + t0) and the simulator's."""
    out: list[dict[str, Any]] = []
    if t0_wall is not None:
        for w in relay_windows:
            if w.get("start_s") is None:
                continue
            end = w.get("end_s")
            out.append({**w, "start": t0_wall + w["start_s"], "end": end_wall if end is None else t0_wall + end})
    for kind in sorted(spec.fault.kinds & DEVICE_FAULTS):
        for start, end in _window_edges(sim_log, kind):
            out.append({"kind": kind, "start": start, "end": end_wall if end is None else end})
    return out


def outside_link_losses(t: np.ndarray, lost_t: list[float], restored_t: list[float], settle_s: float) -> np.ndarray:
    """Mask of the samples at times t (s) outside every declared link loss: from a link_lost time to
    settle_s after the first link_restored that follows it (to the end when the link never came back)."""
    keep = np.ones(len(t), dtype=bool)
    for lost in lost_t:
        back = next((r for r in sorted(restored_t) if r >= lost), math.inf)
        keep &= ~((t >= lost) & (t < back + settle_s))
    return keep


def judge_faults(spec: MworRunSpec, sim_log: dict[str, list], daemon_log: dict[str, list],
                 series: dict[str, np.ndarray], windows: list[dict[str, Any]],
                 relay_stats: dict[str, Any] | None) -> list[Figure]:
    """The fault cell's own figures (see the module docstring), from the simulator's record."""
    kinds = spec.fault.kinds
    figures: list[Figure] = []
    writes = sim_log.get("/sim/opencr/command", [])
    write_t = np.array([r.t for r in writes])
    vel_writes = [r for r in writes if "cmd_velocity_linear_x" in r.payload["values"]]
    vel_t = np.array([r.t for r in vel_writes])
    goals = sim_log.get("/sim/opencr/goal", [])
    goal_t = np.array([r.t for r in goals])
    goal_zero = np.array([not any(r.payload["wheel_goals"]) for r in goals], dtype=bool)
    t_wall, err = series["t_wall"], series["pos_err"]
    loss = [w for w in windows if w["kind"] in _LINK_LOSS]
    if loss:
        w = loss[0]
        reaction, t_stop, _t_last = wheel_stop_reaction(write_t, goal_t, goal_zero, w["start"])
        beats = np.array([r.t for r in writes if "heartbeat" in r.payload["values"]])
        last_beat = beats[beats <= t_stop] if t_stop is not None else np.array([])
        back = first_at_or_after(vel_t, w["end"])
        before = err[t_wall < w["start"]]
        after = err[t_wall >= w["end"] + spec.settle_s]
        cmds = [r for r in daemon_log.get("/mwor/cmd", []) if 0.0 <= r.payload["t_trajectory"] <= spec.duration_s]
        own_after = np.array([math.hypot(*r.payload["error"][:2]) for r in cmds if r.t >= w["end"] + spec.settle_s])
        events = daemon_log.get("/mwor/event", [])
        lost = [r.t for r in events if r.payload.get("event") == "link_lost" and r.t >= w["start"]]
        restored = [r.t for r in events if r.payload.get("event") == "link_restored" and r.t >= w["end"]]
        figures += [
            Figure("wheels_stopped_after_last_command", reaction, "s", spec.stop_limit_s, "<=",
                   "last WRITE the device received → first firmware tick with all wheel goals zero (500 ms rule)"),
            Figure("wheels_stopped_after_last_heartbeat", None if t_stop is None or not len(last_beat)
                   else t_stop - float(last_beat[-1]), "s",
                   description="last heartbeat WRITE received → wheels stopped"),
            Figure("link_loss_detected_after", (lost[0] - w["start"]) if lost else None, "s", 2.0, "<=",
                   "window start → the daemon's link_lost event"),
            Figure("link_recovery", None if back is None else back - w["end"], "s", spec.recovery_limit_s, "<=",
                   "window end → first velocity command the device accepted"),
            Figure("link_restored_events", float(len(restored)), "", 1.0, ">=", "the daemon reported the link back"),
            Figure("max_position_error_before_fault", float(np.max(before)) if len(before) else None, "m",
                   spec.max_limit_m, "<=", "before the window"),
            Figure("max_position_error_after_recovery", float(np.max(after)) if len(after) else None, "m",
                   spec.recovered_truth_limit_m, "<=", f"ground truth, from {spec.settle_s:g} s after the window's "
                   "end: tracking error plus the odometry's error (the wheels' motion during the outage is "
                   "counted on reconnect)"),
            Figure("tracking_error_after_recovery", float(np.max(own_after)) if len(own_after) else None, "m",
                   spec.recovered_limit_m, "<=", f"daemon's own position error vs. the reference, from "
                   f"{spec.settle_s:g} s after the window's end (tracking resumed)"),
        ]
    if kinds & _CORRUPTING:
        applied = np.array([[r.payload["values"][k] for k in ("cmd_velocity_linear_x", "cmd_velocity_linear_y",
                                                                "cmd_velocity_angular_z")] for r in vel_writes])
        sent = quantized_commands(np.array([r.payload["body_velocity"] for r in daemon_log.get("/mwor/cmd", [])]))
        hit = 0
        if relay_stats is not None:
            hit = sum(relay_stats[d].get(k, 0) for d in ("to_device", "to_host")
                      for k in ("flipped", "dropped", "inserted"))
        # A burst of damaged packets can make the daemon declare the link lost (its safe reaction: the
        # wheels stop while the reference runs on), so the tracking bound holds outside those episodes:
        # from each link_lost event to settle_s after the next link_restored.
        events = daemon_log.get("/mwor/event", [])
        lost_t = [r.t for r in events if r.payload.get("event") == "link_lost"]
        restored_t = [r.t for r in events if r.payload.get("event") == "link_restored"]
        outside = outside_link_losses(t_wall, lost_t, restored_t, spec.settle_s)
        figures += [
            Figure("max_position_error_outside_link_losses", float(np.max(err[outside])) if outside.any() else None,
                   "m", spec.fault_max_limit_m, "<=", "ground truth, leaving out each declared link loss until "
                   f"{spec.settle_s:g} s after the link came back"),
            Figure("link_losses_recovered", float(len(restored_t) >= len(lost_t)), "", 1.0, ">=",
                   "every link loss the daemon declared was followed by the link coming back"),
            Figure("corrupted_commands_applied", float(corrupted_commands(applied, sent)), "", 0.0, "<=",
                   "velocity WRITEs the device applied that the daemon never sent"),
            Figure("velocity_commands_checked", float(len(applied)), "", float(spec.min_commands_checked), ">=",
                   "velocity WRITEs the device applied (each compared)"),
            Figure("bytes_corrupted", float(hit), "", 1.0, ">=", "bytes the relay flipped, dropped or inserted"),
        ]
    if relay_stats is not None:
        for direction in ("to_device", "to_host"):
            d = relay_stats[direction]
            figures.append(Figure(f"relay_latency_{direction}_p50", d.get("latency_ms_p50"), "ms",
                                  description=f"relay's measured latency {direction}, p50 (p99 "
                                  f"{d.get('latency_ms_p99')} ms)"))
    return figures


def _fault_limits(spec: MworRunSpec, figures: list[Figure]) -> list[Figure]:
    """The base figures' limits under the cell's fault."""
    kinds = spec.fault.kinds
    out = []
    for f in figures:
        if kinds & _LINK_LOSS and f.name in ("rms_position_error", "max_position_error", "rms_heading_error",
                                             "link_losses"):
            f = replace(f, limit=None, description=f.description + " (whole run, fault window included)")
        elif kinds & _CORRUPTING:
            if f.name == "rms_position_error":
                f = replace(f, limit=spec.fault_rms_limit_m)
            elif f.name == "max_position_error":
                f = replace(f, limit=None, description=f.description + " (whole run, link-loss episodes included)")
            elif f.name in ("rms_heading_error", "device_crc_errors", "link_losses"):
                f = replace(f, limit=None)
        out.append(f)
    return out


def write_faults_json(out_dir: Path, windows: list[dict[str, Any]], axis_t0: float) -> list[tuple[float, float, str]]:
    """``faults.json``: the windows on the cell's time axis (s since ``axis_t0``, wall); returns
    (start, end, kind) for the plots."""
    rows = []
    for w in windows:
        extra = {k: v for k, v in w.items() if k not in ("kind", "start", "end", "start_s", "end_s")}
        rows.append({"kind": w["kind"], "start_s": round(w["start"] - axis_t0, 4),
                     "end_s": round(w["end"] - axis_t0, 4), **extra})
    (out_dir / "faults.json").write_text(json.dumps(rows, indent=1) + "\n")
    return [(r["start_s"], r["end_s"], r["kind"]) for r in rows]


def shade(ax: Any, spans: list[tuple[float, float, str]]) -> None:
    """Shade fault windows (s on the axis) on a matplotlib axis, labelled once per kind."""
    seen: set[str] = set()
    for start, end, kind in spans:
        ax.axvspan(start, end, color="C1", alpha=0.15, label=None if kind in seen else f"fault: {kind}")
        seen.add(kind)


def plot(out_dir: Path, series: dict[str, np.ndarray], spec: MworRunSpec,
         fault_spans: list[tuple[float, float, str]] | None = None) -> list[Path]:
    """Path plot (reference, ground truth, estimate) and error over time, as PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6.5, 5))
    ax.plot(series["ref_x"], series["ref_y"], "k--", lw=1.2, label="reference")
    ax.plot(series["x"], series["y"], "C0", lw=1.5, label="actual (simulator ground truth)")
    if "est_x" in series:
        ax.plot(series["est_x"], series["est_y"], "C1", lw=0.8, alpha=0.7, label="daemon estimate")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{spec.name}: path")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    paths.append(out_dir / "path.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5), sharex=True)
    a1.plot(series["t"], series["pos_err"] * 100, "C3")
    a1.axhline(spec.rms_limit_m * 100, color="grey", ls=":", label="RMS limit")
    shade(a1, fault_spans or [])
    shade(a2, fault_spans or [])
    a1.set_ylabel("position error (cm)")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    a2.plot(series["t"], np.degrees(series["head_err"]), "C2")
    a2.set_ylabel("heading error (°)")
    a2.set_xlabel("time on trajectory (s)")
    a2.grid(alpha=0.3)
    fig.suptitle(f"{spec.name}: tracking error against ground truth")
    paths.append(out_dir / "error.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def daemon_config(port: str, out_dir: Path, spec: MworRunSpec) -> MworConfig:
    base = MworConfig()
    return replace(
        base,
        opencr=replace(OpenCRLinkConfig(), port=port),
        control=replace(base.control, rate_hz=spec.rate_hz),
        trajectory=TrajectoryConfig(kind=spec.trajectory, duration=spec.duration_s,  # type: ignore[arg-type]
                                    start_delay_s=spec.start_delay_s, heading=spec.heading),  # type: ignore[arg-type]
        output=OutputConfig(telemetry=out_dir / "daemon.mcap", health=out_dir / "health.json"),
    )


def run_cell(out_dir: Path, spec: MworRunSpec, progress=print) -> CellResult:
    """Run one tracking cell in ``out_dir``; never leaves a process behind."""
    out_dir = out_dir.absolute()  # the daemon resolves relative paths against its config's folder
    out_dir.mkdir(parents=True, exist_ok=True)
    result = CellResult(name=spec.name, robot="mwor", scenario=f"track-{spec.trajectory}", fault=spec.fault.name)
    t0 = time.monotonic()
    sim = daemon = None
    relay: SerialRelay | None = None
    cmd = jetbridge_command()
    link_plan = spec.fault.only(LINK_FAULTS)
    device_plan = spec.fault.only(DEVICE_FAULTS)
    t0_wall: float | None = None
    try:
        endpoints_path = out_dir / "endpoints.json"
        endpoints_path.unlink(missing_ok=True)
        (out_dir / "faults.json").unlink(missing_ok=True)
        sim_argv = [*cmd, "sim", "mwor", "--endpoints", str(endpoints_path), "--record", str(out_dir / "sim.mcap")]
        if device_plan.windows:
            sim_argv += ["--fault-plan", str(device_plan.save(out_dir / "fault_plan.json"))]
        sim = ManagedProcess("simulator", sim_argv, out_dir / "sim.log")
        endpoints = wait_for_endpoints(endpoints_path, sim, spec.startup_timeout_s)
        progress(f"[{spec.name}] simulator up: OpenCR on {endpoints['opencr']}")
        port = endpoints["opencr"]
        if link_plan.windows:
            relay = SerialRelay(port, link_plan, link=out_dir / "opencr-relay").start()
            port = relay.endpoint
            progress(f"[{spec.name}] serial fault relay on {port}: {', '.join(sorted(link_plan.kinds))}")
        config_path = out_dir / "mwor.toml"
        config_path.write_text(dump_config(daemon_config(port, out_dir, spec)))
        daemon = ManagedProcess("daemon", [*cmd, "daemon", "mwor", "--config", str(config_path)],
                                out_dir / "daemon.log")
        health_path = out_dir / "health.json"
        wait_for_health_state(health_path, "active", (sim, daemon), spec.startup_timeout_s)
        progress(f"[{spec.name}] daemon tracking {spec.trajectory} for {spec.duration_s:.0f} s")
        started = time.monotonic()
        if spec.fault.windows:  # the plan's t = 0: the trajectory's start
            scenario_start = started + spec.start_delay_s
            time.sleep(max(0.0, scenario_start - time.monotonic()))
            t0_wall = time.time()
            if relay is not None:
                relay.set_t0(scenario_start)
            if device_plan.windows:
                os.kill(sim.pid, signal.SIGUSR1)
        run_for = spec.start_delay_s + spec.duration_s + 1.5
        next_report = 5.0
        while (elapsed := time.monotonic() - started) < run_for:
            check_alive(sim, daemon)
            if elapsed >= next_report:
                health = read_json(health_path)
                err = health.get("tracking_error_m")
                err_text = "n/a" if err is None else f"{err * 100:.2f} cm"
                progress(f"[{spec.name}] {elapsed:4.0f}/{run_for:.0f} s  link {health.get('link', '?')}  "
                         f"tracking error (daemon's estimate) {err_text}  cpu {health.get('cpu_percent', '?')} %")
                next_report += 5.0
            time.sleep(0.2)
        daemon_code = daemon.terminate(10.0)
        relay_stats = None
        if relay is not None:
            relay.stop()
            relay_stats = relay.stats
            (out_dir / "relay.json").write_text(json.dumps({**relay_stats, "events": relay.events}, indent=1))
        sim_code = sim.terminate(10.0)
        figures, series = judge(out_dir, spec)
        spans: list[tuple[float, float, str]] = []
        if spec.fault.windows:
            sim_log, daemon_log = _by_topic(out_dir / "sim.mcap"), _by_topic(out_dir / "daemon.mcap")
            windows = fault_windows_wall(spec, sim_log, relay_stats["windows"] if relay_stats else [], t0_wall,
                                         float(series["t_wall"][-1]))
            spans = write_faults_json(out_dir, windows, float(series["t_wall"][0]))
            figures = _fault_limits(spec, figures) + judge_faults(spec, sim_log, daemon_log, series, windows,
                                                                   relay_stats)
            figures.append(Figure("fault_windows_applied", float(len(windows)), "", float(len(spec.fault.windows)),
                                  ">=", "fault windows the relay and the simulator actually applied"))
        result.figures = [*figures,
                          Figure("daemon_exit_code", daemon_code, "", 0, "<=", "0 = clean stop on SIGTERM"),
                          Figure("simulator_exit_code", sim_code, "", 0, "<=", "0 = clean stop on SIGTERM")]
        health = read_json(health_path)
        link_limit = None if spec.fault.kinds & (_LINK_LOSS | _CORRUPTING) else 0
        link_op = "<="
        if spec.fault.kinds & _LINK_LOSS:
            link_limit, link_op = 1, ">="
        result.figures += [
            Figure("daemon_cpu", health.get("cpu_percent"), "% of one core",
                   description="daemon process CPU time / wall time, from the board identified to the stop"),
            Figure("driver_cycle_p50", health.get("driver_cycle_p50_ms"), "ms",
                   description="driver time per control cycle: READ of the block + velocity WRITE (+ heartbeat)"),
            Figure("driver_cycle_p99", health.get("driver_cycle_p99_ms"), "ms",
                   description="99th percentile of the same"),
            Figure("link_losses", health.get("link_losses"), "", link_limit, link_op,
                   description="times the daemon declared the OpenCR link lost"),
        ]
        result.plots = plot(out_dir, series, spec, spans)
    except (ProcessFailedError, OSError, KeyError, ValueError) as exc:
        result.error = f"{type(exc).__name__}: {exc}"
    finally:
        if relay is not None:
            relay.stop()
        stop_all((sim, daemon), result.logs)
        result.duration_s = time.monotonic() - t0
    return result
