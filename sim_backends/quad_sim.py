"""The simulated quadrotor process: a PX4-style autopilot over MAVLink 2 on UDP, flying a vehicle.

Contract (as PX4's simulators): MAVLink goes out to ``udpout:127.0.0.1:14540`` (the
companion's port) unless ``mavlink`` says otherwise; the endpoints file names the connection
string a companion uses (``udpin:127.0.0.1:14540``) once the autopilot is sending heartbeats.

The vehicle is a :class:`~sim_backends.quad.point_mass.PointMassVehicle` (``vehicle="point-mass"``:
fast, for protocol and mission tests) or the pybullet quadrotor in an indoor world
(``vehicle="pybullet"``). Ground truth (position, velocity, attitude, mode, armed, collision) is
recorded to MCAP at ``record_hz`` when ``record`` is given, with the autopilot's own record
of what it received and did, each at the time it happened: ``/sim/quad/mode`` (every mode
change), ``/sim/quad/failsafe``, ``/sim/quad/command`` (every command and its result),
``/sim/quad/setpoint`` (every offboard setpoint: the sender's ``time_boot_ms``, whether it
was applied, accepted, refused or dropped, the target it carried and whether it was signed),
``/sim/quad/arm`` (every arming and disarming), ``/sim/quad/refused`` (every message refused
unsigned on a signed link), ``/sim/scenario`` (the scenario's start, when
:meth:`QuadSimulator.start_scenario` is called: SIGUSR1 to the process) and ``/sim/fault`` (each
device-fault window).

Device faults (``fault_plan``, the ``--fault-plan`` option): see
:mod:`sim_backends.quad.device_faults`; their t = 0 is the scenario's start.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import sim_backends.quad  # noqa: F401  (MAVLink 2 before pymavlink)
from core.logging import get_logger
from faults.plans import FaultPlan
from onboard.runtime.telemetry import TelemetryWriter
from sim_backends.quad.autopilot import AutopilotConfig, SimulatedAutopilot
from sim_backends.quad.device_faults import QuadDeviceFaults
from sim_backends.quad.point_mass import PointMassVehicle

log = get_logger("jetbridge.sim.quad")
VEHICLES = ("point-mass", "pybullet")


def companion_connection(mavlink_out: str) -> str:
    """The pymavlink string a companion uses to receive what ``udpout:HOST:PORT`` sends."""
    kind, _, address = mavlink_out.partition(":")
    if kind != "udpout" or ":" not in address:
        raise ValueError(f"mavlink must be udpout:HOST:PORT, got {mavlink_out!r}")
    host, _, port = address.rpartition(":")
    if host != "127.0.0.1":
        raise ValueError("the simulator talks on loopback only (127.0.0.1)")
    return f"udpin:{host}:{int(port)}"


def make_vehicle(kind: str, world: str) -> Any:
    if kind == "point-mass":
        return PointMassVehicle()
    if kind == "pybullet":
        import pybullet

        from sim_backends.quad.pybullet_quad import PybulletQuadrotor
        from sim_backends.quad.worlds import WORLD_NAMES, load_world

        if world not in WORLD_NAMES:
            raise ValueError(f"unknown world {world!r}; worlds: {', '.join(WORLD_NAMES)}")
        client = pybullet.connect(pybullet.DIRECT)
        return PybulletQuadrotor(world=load_world(client, world))
    raise ValueError(f"vehicle must be one of {VEHICLES}, got {kind!r}")


class _TimedPlant:
    """Forwards to a vehicle and counts its simulated time and the compute time its steps cost (s)."""

    def __init__(self, plant: Any) -> None:
        self._plant = plant
        self.simulated_s = 0.0
        self.compute_s = 0.0

    def step(self, dt: float) -> None:
        start = time.perf_counter()
        self._plant.step(dt)
        self.compute_s += time.perf_counter() - start
        self.simulated_s += dt

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)


class QuadSimulator:
    """Autopilot + vehicle, stepped in real time on a thread; ``stop()`` from anywhere ends it."""

    def __init__(self, mavlink: str = "udpout:127.0.0.1:14540", vehicle: str = "point-mass",
                 world: str = "room", signing_key: bytes | None = None, record: Path | None = None,
                 record_hz: float = 50.0, params: dict[str, float] | None = None, period_s: float = 0.005,
                 fault_plan: FaultPlan | None = None) -> None:
        self.connection = companion_connection(mavlink)
        self.mavlink = mavlink
        self.world = world
        self.vehicle_kind = vehicle
        self.vehicle = _TimedPlant(make_vehicle(vehicle, world))
        self.autopilot = SimulatedAutopilot(self.vehicle, mavlink, AutopilotConfig(
            signing_key=signing_key, params=params or {}))
        self.recorder = TelemetryWriter(record) if record is not None else None
        self.record_period = 1.0 / record_hz
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = time.monotonic()
        self._failsafes_logged = 0
        self._run_started: float | None = None
        self._wall_offset = time.time() - time.monotonic()
        self.faults = QuadDeviceFaults(fault_plan or FaultPlan(), self._wall_offset)
        self._logged = {"mode": 0, "command": 0, "setpoint": 0, "arm": 0, "refused": 0}
        self._scenario_logged = False
        self._fault_state: list[dict[str, Any]] = self.faults.window_records()

    def start(self) -> QuadSimulator:
        self._run_started = time.monotonic()
        pilot = self.autopilot
        self._thread = threading.Thread(target=pilot.run, args=(self._stop,),
                                        kwargs={"period": self.period_s,
                                                "before_step": lambda now: self.faults(now, pilot)},
                                        name="quad-autopilot", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def start_scenario(self, monotonic_s: float | None = None) -> None:
        """The scenario's t = 0 (default now): the device faults' clock starts; recorded once."""
        self.faults.start_at(time.monotonic() if monotonic_s is None else monotonic_s)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def endpoints(self) -> dict[str, Any]:
        return {"mavlink": self.connection, "robot": "quad", "vehicle": self.vehicle_kind, "world": self.world,
                "autopilot": "px4-compatible", "system_id": self.autopilot.config.system_id,
                "signed": self.autopilot.config.signing_key is not None}

    def run(self, duration: float | None = None) -> None:
        """Record ground truth until stopped (or ``duration`` s)."""
        deadline = None if duration is None else time.monotonic() + duration
        while not self._stop.wait(self.record_period):
            if deadline is not None and time.monotonic() >= deadline:
                break
            self._record()
        self._stop.set()

    def _wall(self, monotonic_s: float) -> float:
        return monotonic_s + self._wall_offset

    def _new(self, name: str, log: Any) -> list[Any]:
        """The records of an autopilot log not yet written (logs only grow; read on this thread)."""
        records = list(log)
        done = self._logged[name]
        self._logged[name] = len(records)
        return records[done:]

    def _record(self) -> None:
        if self.recorder is None:
            return
        pilot = self.autopilot
        state = self.vehicle.state()
        mode = pilot.mode.name
        self.recorder.log("/sim/quad/ground_truth", {
            "position_ned": list(state.position), "velocity_ned": list(state.velocity),
            "attitude_rpy": list(state.attitude), "height_above_floor": state.height_above_floor,
            "landed": state.landed, "collision": state.collision, "armed": pilot.armed, "mode": mode})
        for record in self._new("mode", pilot.mode_log):
            self.recorder.log("/sim/quad/mode", {"mode": record.mode.name, "previous": record.previous.name,
                                                 "reason": record.reason,
                                                 "failsafe": record.reason.startswith("failsafe")},
                              t=self._wall(record.time))
        failsafes = list(pilot.failsafe_log)
        for record in failsafes[self._failsafes_logged:]:
            since = None if record.last_setpoint_time is None else record.time - record.last_setpoint_time
            self.recorder.log("/sim/quad/failsafe", {
                "action": record.action, "mode": record.mode.name, "seconds_after_last_setpoint": since,
                "last_setpoint_wall": None if record.last_setpoint_time is None
                else self._wall(record.last_setpoint_time)}, t=self._wall(record.time))
        self._failsafes_logged = len(failsafes)
        for record in self._new("command", pilot.command_log):
            self.recorder.log("/sim/quad/command", {
                "message": record.message, "command": record.command, "result": record.result,
                "duplicate": record.duplicate, "source": list(record.source), "signed": record.signed,
                "params": [None if math.isnan(v) else v for v in record.params]}, t=self._wall(record.time))
        for record in self._new("setpoint", pilot.setpoint_log):
            self.recorder.log("/sim/quad/setpoint", {
                "time_boot_ms": record.time_boot_ms, "outcome": record.outcome,
                "received_ms": int(record.time * 1000) & 0xFFFF_FFFF, "target": list(record.target),
                "signed": record.signed, "arrival_wall": record.arrival_wall}, t=self._wall(record.time))
        for record in self._new("arm", pilot.arm_log):
            self.recorder.log("/sim/quad/arm", {"armed": record.armed, "reason": record.reason},
                              t=self._wall(record.time))
        for record in self._new("refused", pilot.refused_log):
            self.recorder.log("/sim/quad/refused", {"message": record.kind, "reason": "unsigned on a signed link"},
                              t=self._wall(record.time))
        start = self.faults.scenario_start
        if start is not None and not self._scenario_logged:
            self.recorder.log("/sim/scenario", {"start_wall": self._wall(start)}, t=self._wall(start))
            self._scenario_logged = True
        self._record_faults()

    def _record_faults(self) -> None:
        records = self.faults.window_records()
        for before, now in zip(self._fault_state, records, strict=True):
            if now != before:
                self.recorder.log("/sim/fault", now)
        self._fault_state = records

    def figures(self) -> dict[str, Any]:
        pilot = self.autopilot
        wall = time.monotonic() - self._run_started if self._run_started is not None else 0.0
        timed = self.vehicle
        return {"uptime_s": round(time.monotonic() - self._started, 2),
                "real_time_factor": round(timed.simulated_s / wall, 4) if wall > 0 else None,
                "physics_headroom": (round(timed.simulated_s / timed.compute_s, 1)
                                     if timed.compute_s > 0 else None),
                "commands": pilot.commands_handled, "setpoints": pilot.setpoints_accepted,
                "refused_unsigned": pilot.refused_unsigned, "failsafes": len(pilot.failsafe_log),
                "scenario_start_wall": self.faults.scenario_start_wall,
                "dropped_unresponsive": pilot.dropped_unresponsive, "suppressed_sends": pilot.suppressed_sends}

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.autopilot.close()
        self.faults.close(time.time())
        if self.recorder is not None:
            self._record()
            self.recorder.log("/sim/summary", self.figures())
            self.recorder.close()
