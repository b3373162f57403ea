"""The named faults a HIL matrix cell can ask for (``fault = "serial-unplug"``), per robot.

Each :class:`CatalogueFault` says which windows it opens (kind, default start and duration, default
parameters), who plays it (a relay on the link, the simulated device, or the harness on the host)
and, in one sentence, what it does to the robot. ``docs/hil.md``'s fault table is generated from
this catalogue (:func:`markdown_table`), and a test keeps the two equal.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from faults.plans import DEVICE_FAULTS, HOST_FAULTS, LINK_FAULTS, FaultPlan, FaultWindow


@dataclass(frozen=True)
class CatalogueFault:
    """One named fault of one robot: its windows (kind, parameters) from ``start_s`` for
    ``duration_s`` (s after the scenario's start; inf = to the end of the cell)."""

    name: str
    robot: str
    description: str
    kinds: tuple[tuple[str, Mapping[str, float]], ...]
    start_s: float = 0.0
    duration_s: float = math.inf
    extra_params: frozenset[str] = field(default_factory=frozenset)

    @property
    def played_by(self) -> str:
        """"link relay", "simulator" or "harness (host)"."""
        kinds = {k for k, _ in self.kinds}
        if kinds <= LINK_FAULTS:
            return "link relay"
        if kinds <= DEVICE_FAULTS:
            return "simulator"
        if kinds <= HOST_FAULTS:
            return "harness (host)"
        return "relay + simulator"

    def parameters(self) -> set[str]:
        return {"start_s", "duration_s", *self.extra_params, *(k for _, params in self.kinds for k in params)}

    def plan(self, seed: int = 0, overrides: Mapping[str, Any] | None = None) -> FaultPlan:
        """The fault as a plan; ``overrides`` sets start_s, duration_s (None: to the end) and any of
        the windows' parameters (a parameter applies to every window that has it). ValueError names
        an unknown or non-finite parameter."""
        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - self.parameters())
        if unknown:
            raise ValueError(f"fault {self.name}: unknown parameter(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(self.parameters()))}")
        for key, value in overrides.items():
            if key == "duration_s" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"fault {self.name}: {key} must be a finite number, got {value!r}")
        start = float(overrides.pop("start_s", self.start_s))
        duration = overrides.pop("duration_s", self.duration_s)
        duration = math.inf if duration is None else float(duration)
        windows = []
        for kind, params in self.kinds:
            merged = {**params, **{k: float(v) for k, v in overrides.items()
                                   if k in params or k in self.extra_params}}
            windows.append(FaultWindow(kind, start, duration, merged))
        return FaultPlan(self.name, tuple(windows), seed)

    def timing(self) -> str:
        endless = math.isinf(self.duration_s) or self.duration_s >= 1e6
        end = "end" if endless else f"{self.start_s + self.duration_s:g} s"
        return f"{self.start_s:g} s → {end}"


def _f(robot: str, name: str, description: str, kinds: tuple[tuple[str, Mapping[str, float]], ...],
       start_s: float = 0.0, duration_s: float = math.inf, extra: tuple[str, ...] = ()) -> CatalogueFault:
    return CatalogueFault(name, robot, description, kinds, start_s, duration_s, frozenset(extra))


#: cpu-load: the perception of the robot computer (SegNet and lane inference at full rate, in
#: processes of their own) runs beside the daemon for the whole cell.
_CPU_LOAD = ("cpu_load", {"processes": 2.0, "nice": 10.0})
#: stuck: the simulator holds the robot's body in place while everything else runs.
_STUCK = ("body_stuck", {})

CATALOGUE: tuple[CatalogueFault, ...] = (
    # ---- Mecanum base: OpenCR over USB serial (serial relay), the simulated board
    _f("mwor", "serial-unplug", "USB cable unplugged 2 s mid-run, then replugged under the same name",
       (("unplug", {}),), 8.0, 2.0, ("direction",)),
    _f("mwor", "serial-bit-errors", "one bit flipped in 2·10⁻⁴ of the bytes, both ways",
       (("bit_errors", {"rate": 2e-4}),), 2.0, math.inf, ("direction",)),
    _f("mwor", "serial-byte-loss", "10⁻⁴ of the bytes dropped and as many random bytes inserted, both ways",
       (("drop_bytes", {"rate": 1e-4}), ("insert_bytes", {"rate": 1e-4})), 2.0, math.inf, ("direction",)),
    _f("mwor", "serial-delay", "2 ms + up to 1 ms added latency each way",
       (("delay", {"delay_ms": 2.0, "jitter_ms": 1.0}),), 0.0, math.inf, ("direction",)),
    _f("mwor", "device-silent", "the board's serial side hangs 2 s (no answers), its firmware still runs",
       (("device_silent", {}),), 8.0, 2.0),
    _f("mwor", "stuck", "the base pinned against an immovable obstacle from 2 s on: wheels spin, it cannot move",
       (_STUCK,), 2.0),
    _f("mwor", "cpu-load", "SegNet and lane inference at full rate in other processes, the whole cell",
       (_CPU_LOAD,)),
    _f("mwor", "lidar-unplug", "the LiDAR's USB cable unplugged 3 s mid-run, then replugged under the same name",
       (("lidar_unplug", {}),), 15.0, 3.0),
    _f("mwor", "lidar-garbage", "bursts of 64 random bytes in the LiDAR's stream every 0.5 s for 10 s",
       (("lidar_garbage", {"bytes": 64.0, "period_s": 0.5}),), 10.0, 10.0),
    # ---- quadrotor: MAVLink 2 over UDP (UDP relay), the simulated autopilot
    _f("quad", "udp-partition", "MAVLink link partitioned both ways for 2 s in flight",
       (("partition", {}),), 2.0, 2.0, ("direction",)),
    _f("quad", "udp-loss", "20 % datagram loss both ways for 10 s",
       (("loss", {"rate": 0.2}),), 0.0, 10.0, ("direction",)),
    _f("quad", "udp-delay", "80 ± 20 ms datagram delay both ways, order kept",
       (("delay", {"delay_ms": 80.0, "jitter_ms": 20.0, "keep_order": 1.0}),), 0.0, math.inf, ("direction",)),
    _f("quad", "udp-duplicate-reorder", "20 % duplicated, 20 % reordered (past the next 2) both ways",
       (("duplicate", {"rate": 0.2, "copies": 1.0}), ("reorder", {"rate": 0.2, "after": 2.0})), 0.0, math.inf,
       ("direction",)),
    _f("quad", "autopilot-silent", "the flight controller stops sending and answering for 4 s",
       (("device_silent", {}),), 2.0, 4.0),
    _f("quad", "range-stuck", "the range finder's reading frozen",
       (("sensor_stuck", {"sensor": 0.0}),)),
    _f("quad", "position-noisy", "Gaussian noise (σ 5 cm) on the local position the companion receives",
       (("sensor_noisy", {"sensor": 1.0, "sigma_m": 0.05}),)),
    _f("quad", "stuck", "the vehicle on a tether from the start: it arms and spins up but cannot leave its spot",
       (_STUCK,), 0.0),
    _f("quad", "cpu-load", "SegNet and lane inference at full rate in other processes, the whole cell",
       (_CPU_LOAD,)),
    # ---- spherical robot: two motor controllers on CAN (CAN relay over slcan), the simulated IMU
    _f("sphere", "can-loss", "every CAN frame lost both ways for 1 s",
       (("frame_loss", {"rate": 1.0}),), 3.0, 1.0, ("direction",)),
    _f("sphere", "can-bus-off", "the bus off for 1 s (the adapter stops passing frames)",
       (("bus_off", {}),), 3.0, 1.0, ("direction",)),
    _f("sphere", "can-error-frames", "1 % of the frames destroyed by error frames",
       (("error_frames", {"rate": 0.01}),), 0.0, math.inf, ("direction",)),
    _f("sphere", "motor-error", "the left motor controller reports a motor error from 3 s on",
       (("motor_error", {"node": 0.0, "error": 0x20}),), 3.0),
    _f("sphere", "imu-stuck", "the IMU's readings frozen for 2 s",
       (("sensor_stuck", {}),), 3.0, 2.0),
    _f("sphere", "imu-noisy", "Gaussian noise (σ 0.02) on the IMU's readings",
       (("sensor_noisy", {"sigma": 0.02}),)),
    _f("sphere", "stuck", "the shell held in place from 2 s on: the motors turn, the ball cannot roll",
       (_STUCK,), 2.0),
    _f("sphere", "cpu-load", "SegNet and lane inference at full rate in other processes, the whole cell",
       (_CPU_LOAD,)),
)


def robot_faults(robot: str) -> dict[str, CatalogueFault]:
    """The named faults of ``robot``, in catalogue order."""
    return {f.name: f for f in CATALOGUE if f.robot == robot}


def fault_plan(robot: str, name: str, seed: int = 0, overrides: Mapping[str, Any] | None = None) -> FaultPlan:
    """The plan of ``robot``'s fault ``name`` ("none": the empty plan); ValueError names the fault."""
    if name == "none":
        if overrides:
            raise ValueError(f"{robot}: fault_params given for fault 'none'")
        return FaultPlan("none", (), seed)
    faults = robot_faults(robot)
    if name not in faults:
        raise ValueError(f"{robot}: unknown fault {name!r}; known: {', '.join(('none', *faults))}")
    return faults[name].plan(seed, overrides)


def markdown_table() -> str:
    """The fault table of ``docs/hil.md``: robot, fault, played by, window, what it does."""
    lines = ["| robot | fault | played by | window (from the scenario's start) | what it does |",
             "|---|---|---|---|---|"]
    for f in CATALOGUE:
        lines.append(f"| {f.robot} | `{f.name}` | {f.played_by} | {f.timing()} | {f.description} |")
    return "\n".join(lines) + "\n"
