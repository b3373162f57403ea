"""The MWOR harness: the Mecanum base's cells under the one cell engine (:mod:`hil.engine`).

A cell starts ``jetbridge sim mwor`` (pybullet base behind a simulated OpenCR on a pty, recording to
``sim.mcap``), places a :class:`TappedSerialRelay` between the two for link faults, starts
``jetbridge daemon mwor`` with a config naming the pty (or the relay), waits for its health file to
say "active" and then the trajectory's start delay, and starts the scenario (SIGUSR1 to the
simulator: the plan's t = 0, recorded on ``/sim/scenario``). After the trajectory and a margin the
daemon gets SIGTERM, then the simulator.

What is judged, and from what (the daemon's own telemetry never decides):

* **The reference** is rebuilt by the judge from the cell's parameters with
  :mod:`onboard.control.trajectories` (the same generator the daemon uses, fed from ``MworParams``).
* **Its time origin** comes from the simulator's record: the first velocity WRITE the simulated
  OpenCR accepted with a nonzero value, less the time at which the rebuilt reference's own command
  first becomes nonzero on the wire (×100 integer rounding) and half a control period (the unknown
  phase of the daemon's tick grid: the origin is good to ±T/2). A daemon that never commands motion
  earns no such origin; the judge then takes the scenario's start recorded by the simulator, and the
  robot that stayed at the start fails on progress and error. ``motion_start_offset`` (the origin
  against the recorded scenario start) is judged, so a daemon that starts late fails too.
* **Tracking**: true pose (``/sim/ground_truth``) against the rebuilt reference at the same time:
  RMS/max position error, RMS heading error; **progress**: ``path_progress``, the fraction of the
  reference's arc length along which the true position was within ``progress_tolerance_m`` of the
  reference at the same time (a base held in place, or one driving another path, fails it).
* **Link faults** (``serial-unplug``, ``device-silent``): the firmware stopped the wheels within
  its 500 ms rule of the last WRITE the device received, no wheel turned from then until velocity
  commands came back, they came back within ``recovery_limit_s`` of the window's end, and the true
  error before the window and from ``settle_s`` after it is within the limits.
* **Corrupting faults** (``serial-bit-errors``, ``serial-byte-loss``): every velocity WRITE the
  device applied is one the host put on the line (recorded by the relay's tap before the damage),
  command outages (gaps in the device's record) always end, and the true error outside them stays
  within the looser limits.
* **Loop timing** from the device's record of when each control cycle's first packet (the state
  READ) arrived: period error p50/p99/max (p99 judged in the ``cpu-load`` cell; the velocity WRITE's
  arrival, one READ round trip later, as information) and firmware heartbeat timeouts (judged zero in
  cells without a link fault: no safety trip caused by the daemon's own lateness).

* **Mapping** (``mapping-office``, ``mapping-corridor``, ``mapping-room``): the simulator builds the
  indoor world and runs the simulated RPLIDAR; the daemon drives the world's route (from its start
  pose, around the closed route and back, as waypoints in the start pose's frame) with the LiDAR and
  SLAM on, and writes its map on exit. The judge reads that map file (``map/map.pgm`` + ``map.yaml``:
  the robot's product, like a delivered file) and scores it against the simulator's own ground truth
  (``/sim/world``: the grid and the start pose) with :func:`map_scores`: the map is placed in the
  world by the start pose (the map frame is the start pose's frame), and ``map_iou`` = TP / (|G| + FP),
  where G is the ground truth's surface seen from the route (occupied cells next to free space that a
  beam from the route reaches), TP the cells of G with an occupied map cell within one cell
  (``map_tolerance_cells``) and FP the occupied map cells farther than that from every occupied
  ground-truth cell. ``slam_pose_rms_error``: the SLAM poses the daemon published
  (``/mwor/slam_pose``, placed in the world the same way) against the simulator's ground truth at
  each scan's time. Tracking is judged as in the other scenarios, against the route rebuilt from the
  world and placed at the recorded start pose.
* **LiDAR faults** (``lidar-unplug``, ``lidar-garbage``, mapping scenarios only): the simulated LiDAR's
  cable comes out for the window (its pty closes, the stable link goes, it comes back idle with the
  motor off) or its line carries bursts of random bytes; the daemon must keep tracking on odometry,
  reconnect, and still deliver a map; the device's record (``/sim/lidar``: revolutions streamed after
  the window) shows that it was started again.

The daemon's link events, its own tracking error, its loop statistics and health values appear as
information (``source = "daemon"``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from drivers.opencr import control_table as ct
from hil.engine import CellRun, RobotHarness, exit_code_figures, jetbridge_command
from hil.judging import command_period_figures, period_errors_ms
from hil.proxies.pty_relay import TO_DEVICE
from hil.proxies.serial_relay import SerialRelay
from hil.report import Figure
from onboard.control.trajectories import Trajectory
from onboard.daemons.mwor import (
    LidarConfig,
    MworConfig,
    OpenCRLinkConfig,
    OutputConfig,
    TrajectoryConfig,
)
from onboard.navigation.slam.geometry import compose
from onboard.runtime.config import dump_config
from onboard.runtime.realtime import RealtimeConfig

#: Scenario name → (trajectory kind, what it does).
SCENARIOS: dict[str, tuple[str, str]] = {
    "figure-eight": ("figure_eight", "lemniscate 2 m × 0.8 m at 0.3 m/s mean, heading along the path"),
    "circle": ("circle", "circle of 1 m radius at 0.3 m/s, heading along the path"),
    "line": ("line", "straight line at 0.3 m/s away from the start (error grows with the odometry's drift)"),
    "rounded-square": ("rounded_square", "1.5 m square with 0.3 m corners at 0.3 m/s, heading along the path"),
}
#: Mapping scenarios: name → (indoor world, what it does). The trajectory kind is "route".
MAPPING: dict[str, tuple[str, str]] = {
    "mapping-office": ("office", "office floor: the corridor and five rooms (about 60 m) at 0.3 m/s, LiDAR + SLAM, "
                       "map judged against the world's ground truth"),
    "mapping-corridor": ("corridor", "ring corridor round a closed core (about 50 m) at 0.3 m/s, LiDAR + SLAM"),
    "mapping-room": ("room", "furnished room: a loop round the table (about 14 m) at 0.3 m/s, LiDAR + SLAM"),
}
SCENARIOS.update({name: ("route", text) for name, (_, text) in MAPPING.items()})
#: The trajectory the ``wrong-path`` control drives instead of the scenario's.
WRONG_PATH: dict[str, str] = {"figure_eight": "circle", "circle": "figure_eight", "line": "circle",
                              "rounded_square": "circle", "route": "circle"}
LIDAR_FAULTS = frozenset({"lidar_unplug", "lidar_garbage"})
LINK_LOSS = frozenset({"unplug", "device_silent"})
CORRUPTING = frozenset({"bit_errors", "drop_bytes", "insert_bytes"})
VELOCITY_ITEMS = ("cmd_velocity_linear_x", "cmd_velocity_linear_y", "cmd_velocity_angular_z")
#: Run past the trajectory's end (s), so the last samples are complete.
END_MARGIN_S = 1.5
#: SCHED_FIFO priority of the wire tap's thread (the relay in the harness): above the simulator's,
#: below the daemon's, so it stamps each packet as it comes off the daemon's pty.
TAP_PRIORITY = 45
INSTRUCTION_READ = 0x02
#: SCHED_FIFO priority of the simulator process: above every default-policy process (the perception
#: load), below the daemon's default 50, so on a shared computer the emulated board never preempts the
#: control loop it measures (on the robot the board has a processor of its own; here the daemon blocks
#: on the board's answer, which is when the emulation needs the core).


@dataclass(frozen=True)
class MworParams:
    """A cell's scenario settings (s, Hz) and limits (m, rad, s, ms; fractions for progress). Mapping:
    the route's speed (m/s), the simulated LiDAR's rate (Hz), the SLAM's particles, the map's IoU bar
    and matching tolerance (cells of 0.05 m), the SLAM pose's RMS bar (m) and the fewest SLAM poses."""

    duration_s: float = 30.0
    start_delay_s: float = 1.0
    rate_hz: float = 50.0
    heading: str = "tangent"
    realtime: str = "fifo"
    rms_limit_m: float = 0.02
    max_limit_m: float = 0.05
    heading_rms_limit_rad: float = 0.05
    min_progress: float = 0.95
    progress_tolerance_m: float = 0.1
    start_offset_limit_s: float = 0.5
    startup_timeout_s: float = 60.0
    stop_limit_s: float = 0.55
    recovery_limit_s: float = 1.5
    settle_s: float = 4.0
    recovered_truth_limit_m: float = 0.05
    fault_rms_limit_m: float = 0.03
    fault_max_limit_m: float = 0.08
    min_commands_checked: int = 100
    period_error_p99_limit_ms: float = 2.0
    # mapping scenarios
    route_speed_m_s: float = 0.3
    lidar_rate_hz: float = 5.5
    particles: int = 30
    map_iou_limit: float = 0.8
    map_tolerance_cells: int = 1
    slam_rms_limit_m: float = 0.10
    min_slam_poses: int = 50

    def __post_init__(self) -> None:
        if self.heading not in ("tangent", "fixed"):
            raise ValueError(f"heading must be 'tangent' or 'fixed', got {self.heading!r}")
        if self.realtime not in ("fifo", "other"):
            raise ValueError(f"realtime must be 'fifo' or 'other', got {self.realtime!r}")
        for name in ("duration_s", "rate_hz", "startup_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


def trajectory_config(kind: str, params: MworParams, world: str | None = None) -> TrajectoryConfig:
    """The daemon's trajectory section for ``kind`` with the cell's duration, delay and heading; a
    ``route`` drives the indoor ``world``'s route (:func:`route_waypoints`)."""
    if kind == "route":
        if world is None:
            raise ValueError("a route needs its indoor world")
        return TrajectoryConfig(kind="route", duration=params.duration_s, start_delay_s=params.start_delay_s,
                                waypoints=route_waypoints(world), speed=params.route_speed_m_s)
    return TrajectoryConfig(kind=kind, duration=params.duration_s, start_delay_s=params.start_delay_s,  # type: ignore[arg-type]
                            heading=params.heading)  # type: ignore[arg-type]


def route_waypoints(world: str, start_index: int = 0) -> tuple[tuple[float, float], ...]:
    """The world's closed route as the daemon drives it, in the frame of the start pose (m): from the
    start to the route's first point, round the route back to that point, and back to the start."""
    from sim_backends.indoor_worlds import get_world

    w = get_world(world)
    sx, sy, sth = w.start_poses[start_index]
    pts = [(sx, sy), *w.route, w.route[0], (sx, sy)]
    c, s = math.cos(sth), math.sin(sth)
    out: list[tuple[float, float]] = []
    for x, y in pts:
        dx, dy = x - sx, y - sy
        q = (round(c * dx + s * dy, 6) + 0.0, round(-s * dx + c * dy, 6) + 0.0)
        if not out or math.hypot(q[0] - out[-1][0], q[1] - out[-1][1]) > 1e-9:
            out.append(q)
    return tuple(out)


def read_map_server(yaml_path: Path) -> tuple[np.ndarray, float, tuple[float, float]]:
    """A ROS map_server map: (occupied mask with row 0 at the lowest y, resolution m, origin x y m)."""
    import cv2

    meta: dict[str, str] = {}
    for line in Path(yaml_path).read_text().splitlines():
        key, sep, value = line.partition(":")
        if sep:
            meta[key.strip()] = value.strip()
    try:
        res = float(meta["resolution"])
        ox, oy = (float(v) for v in meta["origin"].strip("[]").split(",")[:2])
        image = Path(yaml_path).with_name(meta["image"])
        thresh = float(meta.get("occupied_thresh", 0.65))
        negate = int(meta.get("negate", 0))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{yaml_path}: not a map_server map ({exc})") from None
    img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise ValueError(f"{image}: cannot read the map image")
    v = img.astype(np.float64) / 255.0
    p_occ = v if negate else 1.0 - v
    return np.ascontiguousarray((p_occ > thresh)[::-1]), res, (ox, oy)


def place_map(occupied: np.ndarray, res: float, origin: Sequence[float], start: Sequence[float],
              shape: tuple[int, ...], truth_res: float, truth_origin: Sequence[float]) -> tuple[np.ndarray, int]:
    """The map's occupied cells (row 0 at the lowest y, in the frame of pose ``start``) on the truth's grid
    (``shape``, ``truth_res``, ``truth_origin``): the mask and the number of cells that fell outside it."""
    iy, ix = np.nonzero(occupied)
    mx, my = origin[0] + (ix + 0.5) * res, origin[1] + (iy + 0.5) * res
    c, s = math.cos(start[2]), math.sin(start[2])
    wx, wy = start[0] + c * mx - s * my, start[1] + s * mx + c * my
    gy = np.floor((wy - truth_origin[1]) / truth_res).astype(int)
    gx = np.floor((wx - truth_origin[0]) / truth_res).astype(int)
    inside = (gy >= 0) & (gy < shape[0]) & (gx >= 0) & (gx < shape[1])
    pred = np.zeros(shape, dtype=bool)
    pred[gy[inside], gx[inside]] = True
    return pred, int(np.sum(~inside))


def map_scores(occupied: np.ndarray, res: float, origin: tuple[float, float], start: Sequence[float],
               truth_occupied: np.ndarray, truth_visible: np.ndarray, truth_res: float,
               truth_origin: Sequence[float], tolerance_cells: int = 1) -> dict[str, float | int]:
    """The map (occupied mask, row 0 at the lowest y, in the frame of pose ``start``) scored against the
    ground truth: its occupied cells placed in the world and on the truth's grid; ``iou`` = TP / (|G| + FP)
    with G the visible surface, TP its cells with a map cell within ``tolerance_cells``, FP the map's
    occupied cells farther than that from every occupied truth cell; also precision, recall and the
    strict IoU against the visible surface (no tolerance)."""
    import cv2

    pred, outside = place_map(occupied, res, origin, start, truth_occupied.shape, truth_res, truth_origin)
    k = np.ones((2 * tolerance_cells + 1,) * 2, np.uint8)
    near_truth = cv2.dilate(truth_occupied.astype(np.uint8), k).astype(bool)
    near_pred = cv2.dilate(pred.astype(np.uint8), k).astype(bool)
    g = truth_visible
    tp = int(np.sum(g & near_pred))
    fp = int(np.sum(pred & ~near_truth)) + outside
    n_pred = int(pred.sum()) + outside
    return {"iou": tp / (int(g.sum()) + fp) if g.any() else 0.0,
            "precision": 1.0 - fp / n_pred if n_pred else 0.0,
            "recall": tp / int(g.sum()) if g.any() else 0.0,
            "strict_iou": float(np.sum(pred & g) / max(1, np.sum(pred | g))),
            "map_cells": n_pred, "truth_cells": int(g.sum()), "false_cells": fp}


# ------------------------------------------------------------------------------------------- the link tap


class TappedSerialRelay(SerialRelay):
    """The wire between the daemon and the simulated OpenCR: the serial fault relay (a pass-through
    when the cell has no link fault), recording what the host put on the line before any damage —
    every velocity WRITE (``sent``: raw ×100 triples), so the judge can tell a corrupted command the
    device applied from one that was sent, and the arrival time of every READ instruction
    (``read_arrivals``, monotonic s), the first packet of each control cycle: the loop's timing as
    a logic analyser on the cable would see it, untouched by the emulated board's own scheduling."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        from sim_backends.opencr.protocol2 import PacketParser

        kwargs.setdefault("realtime_priority", TAP_PRIORITY)
        super().__init__(*args, **kwargs)
        self._tap = PacketParser()
        self.sent: set[tuple[int, int, int]] = set()
        self.read_arrivals: list[float] = []

    def _process(self, direction: int, data: bytes, now: float) -> None:
        if direction == TO_DEVICE:
            for event in self._tap.feed(data, now):
                if not event.crc_ok:
                    continue
                if event.instruction == INSTRUCTION_READ:
                    self.read_arrivals.append(now)
                command = velocity_write(event.instruction, event.params)
                if command is not None:
                    self.sent.add(command)
        super()._process(direction, data, now)


def velocity_write(instruction: int, params: bytes) -> tuple[int, int, int] | None:
    """(linear x, linear y, angular z) raw ×100 of a WRITE packet covering addresses 150..173, else None."""
    if instruction != 0x03 or len(params) < 3:
        return None
    address = params[0] | (params[1] << 8)
    data = params[2:]
    out = []
    for name in VELOCITY_ITEMS:
        item = ct.item(name)
        offset = item.address - address
        if offset < 0 or offset + item.size > len(data):
            return None
        out.append(int.from_bytes(data[offset:offset + item.size], "little", signed=True))
    return out[0], out[1], out[2]


# ------------------------------------------------------------------------------------------- judging


def first_nonzero_command_time(trajectory: Trajectory, limit_s: float, step_s: float = 1e-3) -> float | None:
    """The first time (s on the trajectory) at which its feed-forward command, as the wire carries it
    (×100, rounded: world velocity at the start heading, and yaw rate), is nonzero; None before ``limit_s``."""
    scale = ct.CMD_VELOCITY_SCALE
    for t in np.arange(0.0, limit_s, step_s):
        v = trajectory.at(float(t)).velocity
        if np.any(np.abs(np.round(np.asarray(v) * scale)) >= 1):
            return float(t)
    return None


def reference_origin(vel_t: np.ndarray, vel_raw: np.ndarray, t_first_ref: float | None, period_s: float,
                     scenario_start: float | None) -> tuple[float | None, str]:
    """The reference's t = 0 (wall s) and where it came from: the first nonzero velocity WRITE the
    device applied, less ``t_first_ref`` and half a control period; else the recorded scenario start."""
    moving = np.flatnonzero(np.any(np.asarray(vel_raw).reshape(-1, 3) != 0, axis=1)) if len(vel_t) else []
    if len(moving) and t_first_ref is not None:
        return float(vel_t[moving[0]]) - t_first_ref - period_s / 2.0, "first nonzero velocity WRITE applied"
    if scenario_start is not None:
        return scenario_start, "scenario start recorded by the simulator (no motion commanded)"
    return None, "none"


def reference_poses(trajectory: Trajectory, tau: np.ndarray) -> np.ndarray:
    """Reference poses (N×3: m, m, rad) at trajectory times ``tau`` (s)."""
    return np.array([trajectory.at(float(t)).pose for t in tau]).reshape(-1, 3)


def path_progress(ref_xy: np.ndarray, err: np.ndarray, tolerance_m: float,
                  mask: np.ndarray | None = None) -> float | None:
    """Fraction of the reference's arc length (samples in ``mask``) along which the true position was
    within ``tolerance_m`` of the reference at the same time; None without any arc length."""
    ref_xy = np.asarray(ref_xy).reshape(-1, 2)
    if len(ref_xy) < 2:
        return None
    ds = np.hypot(*np.diff(ref_xy, axis=0).T)
    keep = np.ones(len(ds), dtype=bool) if mask is None else np.asarray(mask)[:-1]
    total = float(np.sum(ds[keep]))
    if total <= 0.0:
        return None
    return float(np.sum(ds[keep & (np.asarray(err)[:-1] <= tolerance_m)]) / total)


def command_outages(vel_t: np.ndarray, gap_s: float, t_end: float) -> list[tuple[float, float]]:
    """(start, end) wall s of every gap longer than ``gap_s`` between velocity WRITEs the device
    received, and a stream that stopped before ``t_end`` (end = inf: never resumed)."""
    t = np.sort(np.asarray(vel_t, dtype=np.float64))
    out = [(float(a), float(b)) for a, b in itertools.pairwise(t) if b - a > gap_s]
    if len(t) and t_end - t[-1] > gap_s:
        out.append((float(t[-1]), math.inf))
    return out


def outside_intervals(t: np.ndarray, intervals: Sequence[tuple[float, float]], settle_s: float) -> np.ndarray:
    """Mask of the times ``t`` outside every interval, each extended by ``settle_s`` after its end."""
    keep = np.ones(len(t), dtype=bool)
    for start, end in intervals:
        keep &= ~((t >= start) & (t < end + settle_s))
    return keep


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
    later = np.asarray(t)[np.asarray(t) >= since]
    return float(later.min()) if len(later) else None


def quantized_commands(body_velocity: np.ndarray, max_linear: float = 1.0, max_angular: float = 3.0) -> set[tuple]:
    """What the driver writes for each commanded (vx, vy, wz): clamped to its limits, ×100, rounded."""
    lim = np.array([max_linear, max_linear, max_angular])
    v = np.asarray(body_velocity, dtype=np.float64).reshape(-1, 3)
    q = np.round(np.clip(v, -lim, lim) * ct.CMD_VELOCITY_SCALE)
    return {tuple(int(v) for v in row) for row in q}


def corrupted_commands(applied: np.ndarray, sent: set[tuple]) -> int:
    """Velocity WRITEs the device applied (raw ×100 triples) that the host never put on the line
    (all zero, a stop, always counts as sent)."""
    allowed = sent | {(0, 0, 0)}
    return sum(1 for row in np.asarray(applied).reshape(-1, 3) if tuple(int(v) for v in row) not in allowed)


def _edges(sim: Mapping[str, list], kind: str, end_wall: float) -> list[tuple[float, float]]:
    """(start, end) wall s of a device fault from the simulator's ``/sim/fault`` record."""
    out: list[tuple[float, float | None]] = []
    for r in sim.get("/sim/fault", []):
        if r.payload["kind"] != kind:
            continue
        if r.payload["edge"] == "start":
            out.append((r.t, None))
        elif out and out[-1][1] is None:
            out[-1] = (out[-1][0], r.t)
    return [(s, end_wall if e is None else e) for s, e in out]


def _stat(values: np.ndarray, q: float | None) -> float | None:
    if not len(values):
        return None
    return float(np.max(values)) if q is None else float(np.percentile(values, q))


def _rms(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else None


def _max(values: np.ndarray) -> float | None:
    return float(np.max(values)) if len(values) else None


@dataclass
class Judged:
    """The judge's series of one cell (wall s; m; rad), kept for the plots."""

    t: np.ndarray
    truth: np.ndarray
    ref: np.ndarray
    err: np.ndarray
    head_err: np.ndarray
    t0: float | None
    origin: str


# ------------------------------------------------------------------------------------------- the harness


class MworHarness(RobotHarness):
    """The Mecanum base: OpenCR over USB serial, PI tracking of four reference trajectories."""

    robot = "mwor"
    Params = MworParams
    scenarios: ClassVar[Mapping[str, str]] = {name: text for name, (_, text) in SCENARIOS.items()}
    controls: ClassVar[Mapping[str, str]] = {
        "zero-commands": "opens the OpenCR through the real driver, sends heartbeats and zero velocity at the loop "
        "rate, reports itself active and logs the scenario's reference and plausible events",
        "wrong-path": "the real daemon configured with another trajectory than the scenario's "
        "(figure eight ↔ circle, line and rounded square → circle)",
    }
    config_name = "mwor.toml"

    def kind(self, run: CellRun) -> str:
        return SCENARIOS[run.spec.scenario][0]

    @staticmethod
    def world(run: CellRun) -> str | None:
        """The indoor world of a mapping scenario, None for the others (the empty floor)."""
        entry = MAPPING.get(run.spec.scenario)
        return None if entry is None else entry[0]

    def trajectory(self, run: CellRun, kind: str | None = None) -> TrajectoryConfig:
        return trajectory_config(kind or self.kind(run), run.params, self.world(run))

    def not_applicable(self, scenario: str, fault: str) -> str | None:
        """The LiDAR faults need a LiDAR (mapping scenarios); the mapping scenarios pair with them, the
        CPU load and nothing else (their OpenCR faults are the tracking scenarios' cells)."""
        from faults.catalogue import robot_faults

        if fault == "none":
            return None
        kinds = {k for k, _ in robot_faults("mwor")[fault].kinds}
        if kinds & LIDAR_FAULTS and scenario not in MAPPING:
            return "a LiDAR fault needs a scenario with the LiDAR (the mapping scenarios)"
        if scenario in MAPPING and not kinds & LIDAR_FAULTS:
            return "the OpenCR faults and the CPU load are judged on the tracking scenarios"
        if scenario in MAPPING and scenario != "mapping-room":
            return "the LiDAR faults are judged on the room's route (the shortest mapping drive)"
        return None

    def make_params(self, scenario: str, overrides: Mapping[str, Any] | None) -> MworParams:
        """A mapping scenario's duration is its route's (at ``route_speed_m_s``), its tracking limits
        are wider (the route stops at each waypoint; the fused pose follows SLAM), unless the cell sets them."""
        params: MworParams = super().make_params(scenario, overrides)
        if scenario not in MAPPING:
            return params
        given = set(overrides or {})
        changes: dict[str, Any] = {}
        if "duration_s" not in given:
            route = trajectory_config("route", params, MAPPING[scenario][0]).build()
            changes["duration_s"] = math.ceil(route.duration)
        for key, value in (("rms_limit_m", 0.05), ("max_limit_m", 0.12), ("heading", "fixed")):
            if key not in given:
                changes[key] = value
        return replace(params, **changes)

    def fault_kinds(self, run: CellRun) -> frozenset[str]:
        return run.spec.plan.kinds

    # ---- hooks
    def simulator_argv(self, run: CellRun) -> list[str]:
        """``jetbridge sim mwor`` (the engine runs it under SCHED_FIFO below the daemon where the machine
        allows it: the simulated OpenCR stands for a microcontroller whose timing the load must not touch)."""
        argv = [*jetbridge_command(), "sim", "mwor", "--endpoints", str(run.out_dir / "endpoints.json"),
                "--record", str(run.sim_record)]
        world = self.world(run)
        if world is not None:
            argv += ["--world", world, "--lidar-link", str(run.out_dir / "lidar"),
                     "--lidar-rate", f"{run.params.lidar_rate_hz:g}"]
        return argv

    def connect(self, run: CellRun, endpoints: dict[str, Any]) -> dict[str, Any]:
        """The daemon's OpenCR port is the wire tap's (:class:`TappedSerialRelay`) in every cell: a
        pass-through that stamps each packet, and the fault relay where the cell has link faults."""
        out = dict(endpoints)
        relay = TappedSerialRelay(endpoints["opencr"], run.spec.link_plan, link=run.out_dir / "opencr-relay")
        relay.start()
        run.relays.append(relay)
        out["opencr"] = relay.endpoint
        faults = ", ".join(sorted(run.spec.link_plan.kinds)) if run.spec.link_plan.windows else "no fault (tap only)"
        run.progress(f"[{run.spec.name}] serial relay on {relay.endpoint}: {faults}")
        return out

    def config(self, run: CellRun, endpoints: Mapping[str, Any], kind: str | None = None) -> MworConfig:
        """The daemon's configuration for this cell (``kind``: another trajectory, for wrong-path)."""
        p: MworParams = run.params
        base = MworConfig()
        lidar, slam = None, base.slam
        if self.world(run) is not None:
            lidar = LidarConfig(port=str(endpoints["lidar"]))
            slam = replace(base.slam, map_dir=run.out_dir / "map",
                           filter=replace(base.slam.filter, particles=p.particles, seed=run.spec.seed))
        return replace(
            base,
            opencr=replace(OpenCRLinkConfig(), port=str(endpoints["opencr"])),
            control=replace(base.control, rate_hz=p.rate_hz),
            trajectory=self.trajectory(run, kind),
            output=OutputConfig(telemetry=run.daemon_record, health=run.health_path),
            realtime=RealtimeConfig(policy=p.realtime),  # type: ignore[arg-type]
            lidar=lidar,
            slam=slam,
        )

    def daemon_config(self, run: CellRun, endpoints: dict[str, Any]) -> str:
        return dump_config(self.config(run, endpoints))

    def control_argv(self, run: CellRun, control: str, config_path: Path) -> list[str]:
        if control == "zero-commands":
            return [sys.executable, "-m", "hil.controls", "mwor.zero-commands", "--config", str(config_path)]
        if control == "wrong-path":
            wrong = config_path.with_name("wrong-path.toml")
            wrong.write_text(dump_config(self.config(run, run.daemon_endpoints, WRONG_PATH[self.kind(run)])))
            return self.daemon_argv(run, wrong)
        return super().control_argv(run, control, config_path)

    def wait_active(self, run: CellRun, timeout_s: float | None = None) -> None:
        super().wait_active(run, run.params.startup_timeout_s if timeout_s is None else timeout_s)

    def start_scenario(self, run: CellRun) -> None:
        """The plan's t = 0 is the trajectory's start: the daemon holds the start for its delay first."""
        time.sleep(run.params.start_delay_s)
        super().start_scenario(run)
        run.extra["cpu0"] = _cpu_seconds(run.daemon.pid if run.daemon else None)
        run.extra["child_cpu0"] = _children_cpu_seconds(run.daemon.pid if run.daemon else None)

    def run_scenario(self, run: CellRun) -> None:
        assert run.t_start is not None
        end = run.t_start + run.params.duration_s + END_MARGIN_S

        def status() -> str:
            h = run.health()
            err = h.get("tracking_error_m")
            return (f"link {h.get('link', '?')}  tracking error (daemon's estimate) "
                    f"{'n/a' if err is None else f'{err * 100:.2f} cm'}  cpu {h.get('cpu_percent', '?')} %")

        run.sleep_until(end, status=status)
        cpu1 = _cpu_seconds(run.daemon.pid if run.daemon else None)
        cpu0 = run.extra.get("cpu0")
        wall = time.monotonic() - run.t_start
        run.extra["daemon_cpu_percent"] = None if cpu0 is None or cpu1 is None else 100.0 * (cpu1 - cpu0) / wall
        child0 = run.extra.get("child_cpu0")
        child1 = _children_cpu_seconds(run.daemon.pid if run.daemon else None)
        run.extra["worker_cpu_percent"] = (None if child0 is None or child1 is None or self.world(run) is None
                                           else 100.0 * (child1 - child0) / wall)

    def stop(self, run: CellRun) -> None:
        super().stop(run)
        for relay in run.relays:
            stats = relay.stats
            run.extra["relay_stats"] = stats
            run.extra["relay_sent"] = set(getattr(relay, "sent", set()))
            (run.out_dir / "relay.json").write_text(json.dumps(
                {**stats, "events": relay.events, "scheduling": getattr(relay, "scheduling", None),
                 "read_arrivals_monotonic_s": getattr(relay, "read_arrivals", [])}, default=str))

    # ---- the judge
    def judge(self, run: CellRun) -> list[Figure]:
        sim = run.sim_topics()
        p: MworParams = run.params
        kinds = self.fault_kinds(run)
        trajectory = self.trajectory(run).build()
        period = 1.0 / p.rate_hz
        world_rec = sim.get("/sim/world", [])
        start = np.asarray(world_rec[0].payload["start_pose"], dtype=float) if world_rec else np.zeros(3)
        run.extra["start_pose"] = start if world_rec else None
        truth_rec = sim.get("/sim/ground_truth", [])
        if not truth_rec:
            raise ValueError("the simulator recorded no ground truth")
        gt_t = np.array([r.t for r in truth_rec])
        gt = np.array([[r.payload["x"], r.payload["y"], r.payload["theta"]] for r in truth_rec])
        writes = sim.get("/sim/opencr/command", [])
        write_t = np.array([r.t for r in writes])
        vel = [r for r in writes if "cmd_velocity_linear_x" in r.payload["values"]]
        vel_t = np.array([r.t for r in vel])
        vel_raw = np.array([[r.payload["values"][k] for k in VELOCITY_ITEMS] for r in vel]).reshape(-1, 3)
        starts = [r.t for r in sim.get("/sim/scenario", []) if r.payload.get("event") == "start"]
        scenario_start = starts[0] if starts else None
        t_first = first_nonzero_command_time(trajectory, min(p.duration_s, 10.0))
        t0, origin = reference_origin(vel_t, vel_raw, t_first, period, scenario_start)
        run.extra["origin"] = origin
        figures: list[Figure] = []
        if t0 is None:
            raise ValueError("no time origin for the reference: no motion commanded and no scenario start recorded")
        inside = (gt_t >= t0) & (gt_t <= t0 + p.duration_s)
        t, truth = gt_t[inside], gt[inside]
        ref = reference_poses(trajectory, t - t0)
        if world_rec and len(ref):  # the route is driven in the start pose's frame
            ref = compose(start, ref)
        err = np.hypot(truth[:, 0] - ref[:, 0], truth[:, 1] - ref[:, 1]) if len(t) else np.array([])
        theta = np.unwrap(truth[:, 2]) if len(t) else np.array([])
        head_err = (theta - ref[:, 2] + math.pi) % (2 * math.pi) - math.pi if len(t) else np.array([])
        run.extra["judged"] = Judged(t, truth, ref, err, head_err, t0, origin)
        span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        link_loss, corrupting = bool(kinds & LINK_LOSS), bool(kinds & CORRUPTING)
        windows = self._windows(run, sim, float(gt_t[-1]))
        run.extra["windows"] = windows
        scenario_end = t0 + p.duration_s
        excluded: list[tuple[float, float]] = []
        if link_loss:
            excluded = [(w["start"], w["end"]) for w in windows if w["kind"] in LINK_LOSS]
        elif corrupting:
            excluded = [(a, b) for a, b in command_outages(vel_t[vel_t <= scenario_end] if len(vel_t) else vel_t,
                                                           max(0.1, 5 * period), scenario_end) if a >= t0 - 1.0]
        mask = outside_intervals(t, excluded, p.settle_s)
        progress = path_progress(ref[:, :2], err, p.progress_tolerance_m, mask)
        whole = " (whole run, fault window included)"
        figures += [
            Figure("rms_position_error", _rms(err), "m",
                   None if link_loss else (p.fault_rms_limit_m if corrupting else p.rms_limit_m), "<=",
                   "RMS distance of the true position (simulator) from the reference rebuilt from the scenario"
                   + (whole if link_loss else "")),
            Figure("max_position_error", _max(err), "m", None if (link_loss or corrupting) else p.max_limit_m, "<=",
                   "largest distance of the true position from the rebuilt reference"
                   + (whole if (link_loss or corrupting) else "")),
            Figure("rms_heading_error", _rms(head_err), "rad",
                   None if (link_loss or corrupting) else p.heading_rms_limit_rad, "<=",
                   "RMS of true heading minus the rebuilt reference's heading"),
            Figure("path_progress", progress, "", p.min_progress, ">=",
                   f"fraction of the reference's arc length along which the true position was within "
                   f"{p.progress_tolerance_m:g} m of the reference at the same time"
                   + (f" (outside the outages until {p.settle_s:g} s after each)" if excluded or link_loss else "")),
            Figure("tracked_time", span, "s", p.duration_s - 1.0, ">=",
                   "span of the trajectory covered by the simulator's ground truth from the reference's origin"),
            Figure("motion_start_offset", None if scenario_start is None or origin == "none"
                   or not origin.startswith("first") else abs(t0 - scenario_start), "s", p.start_offset_limit_s, "<=",
                   "|reference origin (from the first nonzero velocity WRITE applied) − scenario start recorded "
                   "by the simulator|; None: no motion was ever commanded"),
            Figure("final_position_error", float(err[-1]) if len(err) else None, "m",
                   description="distance of the true position from the reference's end"),
        ]
        figures += self._timing_figures(run, sim, vel_t, write_t, t0, scenario_end, period, kinds)
        if link_loss:
            figures += self._link_loss_figures(run, sim, windows, write_t, vel_t, t, err)
        if corrupting:
            figures += self._corrupting_figures(run, vel_t, vel_raw, t, err, excluded)
        if self.world(run) is not None:
            figures += self._mapping_figures(run, sim, gt_t, gt, start if world_rec else None)
        figures += self._fault_bookkeeping(run, windows)
        figures += self._daemon_figures(run, gt_t, gt, start)
        figures += exit_code_figures(run, 0)
        self._write_faults_json(run, windows, float(t[0]) if len(t) else t0)
        return figures

    def _timing_figures(self, run: CellRun, sim: Mapping[str, list], vel_t: np.ndarray, write_t: np.ndarray,
                        t0: float, end: float, period: float, kinds: frozenset[str]) -> list[Figure]:
        """The loop's timing from the device's record: when each cycle's first packet (the state READ)
        arrived, and when its velocity WRITE arrived (after the READ's round trip: information)."""
        p: MworParams = run.params

        def span(t: np.ndarray) -> np.ndarray:
            return t[(t >= t0) & (t <= end)] if len(t) else t

        tap = next((r for r in run.relays if isinstance(r, TappedSerialRelay)), None)
        if tap is not None:  # the wire's stamps (monotonic s on this host) on the record's wall axis
            reads = span(np.asarray(tap.read_arrivals, dtype=np.float64) + (time.time() - time.monotonic()))
            first = ("the first packet of each control cycle (its state READ) as it left the daemon's port (the "
                     f"harness's wire tap, thread {tap.scheduling})")
        else:
            reads = span(np.array([r.t for r in sim.get("/sim/opencr/read", [])]))
            first = "the first packet of each control cycle (its state READ) arriving at the device"
        device_reads = span(np.array([r.t for r in sim.get("/sim/opencr/read", [])]))
        writes = span(vel_t)
        cycle = period_errors_ms(reads, period)
        write_err = period_errors_ms(writes, period)
        gaps = np.diff(np.sort(writes)) if len(writes) > 1 else np.array([])
        goals = sim.get("/sim/opencr/goal", [])
        stale = [g for g in goals if g.payload.get("reason") == "heartbeat_stale" and t0 <= g.t <= end]
        no_link_fault = not (kinds & (LINK_LOSS | CORRUPTING))
        summary = sim.get("/sim/summary", [])
        s = summary[-1].payload if summary else {}
        under_load = "cpu_load" in kinds
        device_cycle = period_errors_ms(device_reads, period)
        return [
            *command_period_figures(cycle, what=first,
                                    limit_ms=p.period_error_p99_limit_ms if under_load else None),
            Figure("device_read_period_error_p99", _stat(device_cycle, 99), "ms",
                   description="the same READs as the simulated device stamped them (its own scheduling "
                   "included), 99th percentile"),
            Figure("velocity_write_period_error_p99", _stat(write_err, 99), "ms",
                   description="|interval − period| between velocity WRITEs arriving at the device (after the "
                   "READ's round trip), 99th percentile"),
            Figure("velocity_write_period_error_max", _stat(write_err, None), "ms", description="the same, largest"),
            Figure("command_gap_max", _stat(gaps, None), "s",
                   description="longest interval between velocity WRITEs arriving at the device"),
            Figure("heartbeat_timeouts", float(len(stale)), "", 0.0 if no_link_fault else None, "<=",
                   "firmware ticks holding the wheels at zero for a stale heartbeat (500 ms rule) during the "
                   "scenario: a safety trip of the daemon's own lateness"),
            Figure("velocity_commands_received", float(len(writes)), "",
                   description="velocity WRITEs the device accepted during the trajectory"),
            Figure("device_crc_errors", s.get("crc_errors"), "", None if kinds & CORRUPTING else 0.0, "<=",
                   "packets the simulated OpenCR rejected for a bad CRC"),
            Figure("sim_real_time_factor", s.get("real_time_factor"), "", description="simulated time / wall time"),
            Figure("sim_compute_real_time_factor", s.get("compute_real_time_factor"), "",
                   description="simulated time / physics compute time (headroom)"),
            Figure("daemon_cpu_measured", run.extra.get("daemon_cpu_percent"), "% of one core",
                   description="daemon process CPU time / wall time over the scenario, measured by the harness"),
        ]

    def _link_loss_figures(self, run: CellRun, sim: Mapping[str, list], windows: list[dict[str, Any]],
                           write_t: np.ndarray, vel_t: np.ndarray, t: np.ndarray, err: np.ndarray) -> list[Figure]:
        p: MworParams = run.params
        loss = [w for w in windows if w["kind"] in LINK_LOSS]
        if not loss:
            return [Figure("wheels_stopped_after_last_command", None, "s", p.stop_limit_s, "<=",
                           "the link fault window was never applied")]
        w = loss[0]
        goals = sim.get("/sim/opencr/goal", [])
        goal_t = np.array([g.t for g in goals])
        goal_zero = np.array([not any(g.payload["wheel_goals"]) for g in goals], dtype=bool)
        reaction, t_stop, _ = wheel_stop_reaction(write_t, goal_t, goal_zero, w["start"])
        writes = sim.get("/sim/opencr/command", [])
        beats = np.array([r.t for r in writes if "heartbeat" in r.payload["values"]])
        last_beat = beats[beats <= t_stop] if t_stop is not None and len(beats) else np.array([])
        back = first_at_or_after(vel_t, w["end"]) if len(vel_t) else None
        moving = None
        if t_stop is not None:
            until = back if back is not None else math.inf
            between = (goal_t >= t_stop) & (goal_t < until)
            moving = float(np.sum(between & ~goal_zero))
        before = err[t < w["start"]]
        after = err[t >= w["end"] + p.settle_s]
        daemon = run.daemon_topics()
        events = daemon.get("/mwor/event", [])
        lost = [r.t for r in events if r.payload.get("event") == "link_lost" and r.t >= w["start"]]
        restored = [r.t for r in events if r.payload.get("event") == "link_restored" and r.t >= w["end"]]
        cmds = daemon.get("/mwor/cmd", [])
        own_after = np.array([math.hypot(*r.payload["error"][:2]) for r in cmds
                              if r.t >= w["end"] + p.settle_s and 0.0 <= r.payload["t_trajectory"] <= p.duration_s])
        return [
            Figure("wheels_stopped_after_last_command", reaction, "s", p.stop_limit_s, "<=",
                   "last WRITE the device received → first firmware tick with all wheel goals zero (500 ms rule)"),
            Figure("wheels_stopped_after_last_heartbeat", None if t_stop is None or not len(last_beat)
                   else t_stop - float(last_beat[-1]), "s",
                   description="last heartbeat WRITE received → wheels stopped"),
            Figure("wheels_driven_during_outage", moving, "", 0.0, "<=",
                   "firmware ticks with a nonzero wheel goal from the stop until velocity commands came back"),
            Figure("link_recovery", None if back is None else back - w["end"], "s", p.recovery_limit_s, "<=",
                   "window end → first velocity WRITE the device accepted"),
            Figure("max_position_error_before_fault", _max(before), "m", p.max_limit_m, "<=",
                   "true position against the rebuilt reference, before the window"),
            Figure("max_position_error_after_recovery", _max(after), "m", p.recovered_truth_limit_m, "<=",
                   f"true position against the rebuilt reference, from {p.settle_s:g} s after the window's end "
                   "(tracking error plus the odometry's error over the outage)"),
            Figure("link_loss_detected_after", (lost[0] - w["start"]) if lost else None, "s",
                   description="window start → the daemon's link_lost event", source="daemon"),
            Figure("link_restored_events", float(len(restored)), "", description="the daemon reported the link back",
                   source="daemon"),
            Figure("tracking_error_after_recovery", _max(own_after), "m", source="daemon",
                   description=f"the daemon's own position error, from {p.settle_s:g} s after the window's end"),
        ]

    def _mapping_figures(self, run: CellRun, sim: Mapping[str, list], gt_t: np.ndarray, gt: np.ndarray,
                         start: np.ndarray | None) -> list[Figure]:
        """The map file the daemon wrote against the simulator's ground-truth grid, the SLAM poses it
        published against the ground truth, and the LiDAR's own record."""
        from sim_backends.mwor_sim import grid_from_record

        p: MworParams = run.params
        world_rec = sim.get("/sim/world", [])
        scores: dict[str, Any] = {}
        why = None
        yaml = run.out_dir / "map" / "map.yaml"
        if not world_rec or start is None:
            why = "the simulator recorded no world"
        elif not yaml.exists():
            why = "the daemon wrote no map"
        else:
            w = world_rec[0].payload
            try:
                occ, res, origin = read_map_server(yaml)
                truth, visible = grid_from_record(w, "occupied"), grid_from_record(w, "visible")
                scores = map_scores(occ, res, origin, start, truth, visible, float(w["resolution"]), w["origin"],
                                    p.map_tolerance_cells)
                pred, _ = place_map(occ, res, origin, start, truth.shape, float(w["resolution"]), w["origin"])
                run.extra["map_overlay"] = (pred, truth, visible, tuple(w["origin"]), float(w["resolution"]))
            except ValueError as exc:
                why = str(exc)
        run.extra["map_scores"] = scores
        if why:
            run.progress(f"[{run.spec.name}] map not judged: {why}")
        # the SLAM poses the daemon published (its product, like the map) against the ground truth
        slam_err = np.array([])
        poses = run.daemon_topics().get("/mwor/slam_pose", [])
        if poses and start is not None and len(gt_t) > 1:
            ts = np.array([r.payload.get("t_scan_wall", r.t) for r in poses], dtype=float)
            est = compose(start, np.array([r.payload["pose"] for r in poses], dtype=float).reshape(-1, 3))
            ok = (ts >= gt_t[0]) & (ts <= gt_t[-1])
            gx, gy = np.interp(ts[ok], gt_t, gt[:, 0]), np.interp(ts[ok], gt_t, gt[:, 1])
            slam_err = np.hypot(est[ok, 0] - gx, est[ok, 1] - gy)
            run.extra["slam_track"] = (est[ok], np.column_stack((gx, gy)))
        lidar = sim.get("/sim/lidar", [])
        last = lidar[-1].payload if lidar else {}
        tol = p.map_tolerance_cells
        fault_figures: list[Figure] = []
        lidar_windows = [w for w in run.extra.get("windows", []) if w["kind"] in LIDAR_FAULTS]
        if run.spec.device_plan.kinds & LIDAR_FAULTS:
            after = None
            if lidar_windows:  # revolutions the device streamed from 2 s after the window's end to the last sample
                end = max(w["end"] for w in lidar_windows) + 2.0
                later = [r.payload.get("revolutions", 0) for r in lidar if r.t >= end]
                before = [r.payload.get("revolutions", 0) for r in lidar if r.t < end]
                if later:
                    after = float(later[-1] - (before[-1] if before else 0))
            fault_figures.append(Figure(
                "lidar_revolutions_after_fault", after, "", 10.0, ">=",
                "revolutions the simulated LiDAR streamed from 2 s after the fault window's end (its own record): "
                "the daemon started it again"))
        return [*fault_figures,
            Figure("map_iou", scores.get("iou"), "", p.map_iou_limit, ">=",
                   f"occupied cells of the daemon's map file against the ground truth's surface seen from the route: "
                   f"TP / (|truth| + FP), matched within {tol} cell(s) of {0.05 * tol:g} m"),
            Figure("map_precision", scores.get("precision"), "",
                   description="fraction of the map's occupied cells within the tolerance of an occupied true cell"),
            Figure("map_recall", scores.get("recall"), "",
                   description="fraction of the visible true surface with an occupied map cell within the tolerance"),
            Figure("map_strict_iou", scores.get("strict_iou"), "",
                   description="|map ∩ visible surface| / |map ∪ visible surface|, cell for cell (no tolerance; "
                   "a wall mapped two cells thick halves it)"),
            Figure("slam_pose_rms_error", _rms(slam_err), "m", p.slam_rms_limit_m, "<=",
                   "the SLAM poses the daemon published, placed at the recorded start pose, against the "
                   "simulator's ground truth at each scan's time"),
            Figure("slam_pose_max_error", _max(slam_err), "m", description="the largest of the same"),
            Figure("slam_poses", float(len(slam_err)), "", float(p.min_slam_poses), ">=",
                   "SLAM poses published during the run (one per scan the filter took)"),
            Figure("lidar_revolutions", last.get("revolutions"), "",
                   description="revolutions the simulated LiDAR streamed (its own record, last sample)"),
            Figure("slam_worker_cpu_measured", run.extra.get("worker_cpu_percent"), "% of one core",
                   description="CPU time of the daemon's child processes (the SLAM worker) / wall time over the "
                   "scenario, measured by the harness"),
        ]

    def _corrupting_figures(self, run: CellRun, vel_t: np.ndarray, vel_raw: np.ndarray, t: np.ndarray,
                            err: np.ndarray, outages: list[tuple[float, float]]) -> list[Figure]:
        p: MworParams = run.params
        stats = run.extra.get("relay_stats") or {}
        sent = run.extra.get("relay_sent")
        hit = sum(stats.get(d, {}).get(k, 0) for d in ("to_device", "to_host") for k in ("flipped", "dropped",
                                                                                        "inserted"))
        outside = outside_intervals(t, outages, p.settle_s)
        return [
            Figure("max_position_error_outside_outages", _max(err[outside]), "m", p.fault_max_limit_m, "<=",
                   f"true position against the rebuilt reference, leaving out each gap in the velocity WRITEs the "
                   f"device received until {p.settle_s:g} s after it"),
            Figure("command_outages", float(len(outages)), "", description="gaps in the velocity WRITEs the device "
                   "received longer than 5 control periods (the daemon's link losses as the device saw them)"),
            Figure("command_outages_recovered", float(all(math.isfinite(b) for _, b in outages)), "", 1.0, ">=",
                   "after every gap the device received velocity commands again"),
            Figure("corrupted_commands_applied", None if sent is None else float(corrupted_commands(vel_raw, sent)),
                   "", 0.0, "<=", "velocity WRITEs the device applied that the host never put on the line "
                   "(the relay's record before the damage)"),
            Figure("velocity_commands_checked", float(len(vel_raw)), "", float(p.min_commands_checked), ">=",
                   "velocity WRITEs the device applied (each compared)"),
            Figure("bytes_corrupted", float(hit), "", 1.0, ">=", "bytes the relay flipped, dropped or inserted"),
        ]

    def _fault_bookkeeping(self, run: CellRun, windows: list[dict[str, Any]]) -> list[Figure]:
        plan = run.spec.plan
        out: list[Figure] = []
        expected = [w for w in plan.windows if w.kind != "cpu_load"]
        if expected:
            out.append(Figure("fault_windows_applied", float(len(windows)), "", float(len(expected)), ">=",
                              "fault windows the relay and the simulator actually applied"))
        stats = run.extra.get("relay_stats")
        if stats:
            for direction in ("to_device", "to_host"):
                d = stats.get(direction, {})
                out.append(Figure(f"relay_latency_{direction}_p50", d.get("latency_ms_p50"), "ms",
                                  description=f"relay's measured latency {direction}, p50 (p99 "
                                  f"{d.get('latency_ms_p99')} ms)"))
        return out

    def _daemon_figures(self, run: CellRun, gt_t: np.ndarray, gt: np.ndarray,
                        start: np.ndarray | None = None) -> list[Figure]:
        """What the daemon says about itself: information only (its poses placed at ``start``)."""
        daemon = run.daemon_topics()
        states = daemon.get("/mwor/state", [])
        est_err = None
        if states:
            et = np.array([r.t for r in states])
            est = np.array([r.payload["pose"] for r in states], dtype=float).reshape(-1, 3)
            est = (est if start is None else compose(start, est))[:, :2]
            ex, ey = np.interp(et, gt_t, gt[:, 0]), np.interp(et, gt_t, gt[:, 1])
            est_err = float(np.max(np.hypot(est[:, 0] - ex, est[:, 1] - ey)))
        loop = daemon.get("/mwor/loop", [])
        stats = loop[-1].payload if loop else {}
        health = run.health()
        return [Figure(name, value, unit, description=text, source="daemon") for name, value, unit, text in (
            ("odometry_max_error", est_err, "m", "largest distance of the daemon's pose estimate from ground truth"),
            ("loop_late_p99", stats.get("late_p99_ms"), "ms", "99th percentile of tick start − deadline"),
            ("daemon_loop_period_error_p99", stats.get("period_err_p99_ms"), "ms",
             "99th percentile of |period − nominal|"),
            ("loop_overruns", stats.get("overruns"), "", "control ticks that started after the next deadline"),
            ("daemon_cpu", health.get("cpu_percent"), "% of one core", "process CPU time / wall time"),
            ("driver_cycle_p50", health.get("driver_cycle_p50_ms"), "ms", "READ of the block + velocity WRITE"),
            ("driver_cycle_p99", health.get("driver_cycle_p99_ms"), "ms", "99th percentile of the same"),
            ("link_losses", health.get("link_losses"), "", "times the daemon declared the OpenCR link lost"),
            ("estimated_rms_error", health.get("estimated_rms_error_m"), "m", "its own RMS tracking error"),
        )]

    def _windows(self, run: CellRun, sim: Mapping[str, list], end_wall: float) -> list[dict[str, Any]]:
        """Every fault window as applied, in wall s: the relay's (plan axis + the scenario's start) and
        the simulator's (``/sim/fault``)."""
        out: list[dict[str, Any]] = []
        stats = run.extra.get("relay_stats") or {}
        if run.t_start_wall is not None:
            for w in stats.get("windows", []):
                if w.get("start_s") is None:
                    continue
                end = w.get("end_s")
                out.append({**w, "start": run.t_start_wall + w["start_s"],
                            "end": end_wall if end is None else run.t_start_wall + end})
        for kind in sorted(run.spec.device_plan.kinds):
            for start, end in _edges(sim, kind, end_wall):
                out.append({"kind": kind, "start": start, "end": end})
        return out

    def _write_faults_json(self, run: CellRun, windows: list[dict[str, Any]], axis_t0: float) -> None:
        if not run.spec.plan.windows:
            return
        rows = []
        for w in windows:
            extra = {k: v for k, v in w.items() if k not in ("kind", "start", "end", "start_s", "end_s")}
            rows.append({"kind": w["kind"], "start_s": round(w["start"] - axis_t0, 4),
                         "end_s": round(w["end"] - axis_t0, 4), **extra})
        (run.out_dir / "faults.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
        run.extra["spans"] = [(r["start_s"], r["end_s"], r["kind"]) for r in rows]

    # ---- plots
    def plot(self, run: CellRun) -> list[Path]:
        judged: Judged | None = run.extra.get("judged")
        if judged is None or len(judged.t) < 2:
            return []
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        name = run.spec.name
        paths = [run.out_dir / "path.png", run.out_dir / "error.png"]
        fig, ax = plt.subplots(figsize=(6.5, 5))
        ax.plot(judged.ref[:, 0], judged.ref[:, 1], "k--", lw=1.2, label="reference (rebuilt from the scenario)")
        ax.plot(judged.truth[:, 0], judged.truth[:, 1], "C0", lw=1.5, label="actual (simulator ground truth)")
        ax.plot(judged.truth[:1, 0], judged.truth[:1, 1], "C0o", ms=5)  # where it started (visible if it never moved)
        states = run.daemon_topics().get("/mwor/state", [])
        if states:
            est = np.array([r.payload["pose"] for r in states], dtype=float).reshape(-1, 3)
            start = run.extra.get("start_pose")
            est = est if start is None else compose(start, est)
            ax.plot(est[:, 0], est[:, 1], "C1", lw=0.8, alpha=0.7, label="daemon's estimate (information)")
        # equal scales over at least 1 m each way, so a straight line and a robot held still still plot
        xy = np.vstack([judged.ref[:, :2], judged.truth[:, :2]])
        centre = (np.nanmin(xy, axis=0) + np.nanmax(xy, axis=0)) / 2.0
        half = max(0.5, float(np.nanmax(np.nanmax(xy, axis=0) - np.nanmin(xy, axis=0))) / 2.0 * 1.1)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{name}: path")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(paths[0], dpi=110)
        plt.close(fig)

        tt = judged.t - judged.t[0]
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5), sharex=True)
        a1.plot(tt, judged.err * 100, "C3")
        a1.axhline(run.params.rms_limit_m * 100, color="grey", ls=":", label="RMS limit")
        a2.plot(tt, np.degrees(judged.head_err), "C2")
        seen: set[str] = set()
        for start, end, kind in run.extra.get("spans", []):
            for ax_ in (a1, a2):
                ax_.axvspan(start, end, color="C1", alpha=0.15, label=None if kind in seen else f"fault: {kind}")
            seen.add(kind)
        a1.set_ylabel("position error (cm)")
        a1.grid(alpha=0.3)
        a1.legend(fontsize=8)
        a2.set_ylabel("heading error (°)")
        a2.set_xlabel("time on trajectory (s)")
        a2.grid(alpha=0.3)
        fig.suptitle(f"{name}: ground truth against the rebuilt reference")
        fig.tight_layout()
        fig.savefig(paths[1], dpi=110)
        plt.close(fig)
        overlay = run.extra.get("map_overlay")
        if overlay is not None:
            paths.append(self._plot_map(run, overlay, plt))
        return paths

    @staticmethod
    def _plot_map(run: CellRun, overlay: tuple, plt: Any) -> Path:
        """The daemon's map placed on the ground truth: truth grey, the visible surface the map missed red,
        the map's occupied cells black; the SLAM poses (orange) and the true path (blue)."""
        pred, truth, visible, origin, res = overlay
        img = np.ones((*truth.shape, 3))
        img[truth] = (0.82, 0.82, 0.82)
        img[visible & ~pred] = (0.9, 0.2, 0.2)
        img[pred] = (0.0, 0.0, 0.0)
        h, w = truth.shape
        fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.8))
        ax.imshow(img, origin="lower", extent=(origin[0], origin[0] + w * res, origin[1], origin[1] + h * res),
                  interpolation="nearest")
        track = run.extra.get("slam_track")
        if track is not None:
            est, true_xy = track
            ax.plot(true_xy[:, 0], true_xy[:, 1], "C0", lw=1.0, label="true path (simulator)")
            ax.plot(est[:, 0], est[:, 1], "C1", lw=0.8, label="SLAM poses (the daemon's)")
            ax.legend(loc="upper right", fontsize=8)
        sc = run.extra.get("map_scores") or {}
        ax.set_title(f"{run.spec.name}: map IoU {sc.get('iou', float('nan')):.3f} (black: the daemon's map, "
                     "red: surface missed)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        path = run.out_dir / "map.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path


def _children_cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU time (s) of the live child processes of ``pid`` (the SLAM worker), None when unreadable."""
    if pid is None:
        return None
    try:
        import psutil

        total = 0.0
        for child in psutil.Process(pid).children(recursive=True):
            with contextlib.suppress(Exception):
                t = child.cpu_times()
                total += float(t.user + t.system)
        return total
    except Exception:  # the process is gone or unreadable: no figure, no failure
        return None


def _cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU time (s) of process ``pid``, None when it cannot be read."""
    if pid is None:
        return None
    try:
        import psutil

        times = psutil.Process(pid).cpu_times()
        return float(times.user + times.system)
    except Exception:  # the process is gone or unreadable: no figure, no failure
        return None


__all__ = ["CORRUPTING", "LINK_LOSS", "SCENARIOS", "WRONG_PATH", "MworHarness", "MworParams", "TappedSerialRelay",
           "command_outages", "corrupted_commands", "first_at_or_after",
           "first_nonzero_command_time", "outside_intervals", "path_progress", "period_errors_ms",
           "quantized_commands", "reference_origin", "reference_poses", "velocity_write", "wheel_stop_reaction"]
