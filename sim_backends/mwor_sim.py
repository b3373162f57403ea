"""The MWOR simulator process: a pybullet Mecanum base behind a simulated OpenCR on a pty.

The physics runs in real time (absolute deadlines) on the main thread; the OpenCR's serial
side answers on the pty endpoint's thread; the firmware's 20 ms tick (heartbeat rule, wheel
goals, sensor refresh) runs on the physics thread under the endpoint's lock. Ground truth and
the device's own record of what it received and applied go to an MCAP file (``--record``),
which the HIL harness judges a run by.

Device faults (``fault_plan``, a ``faults.plans.FaultPlan``; see :class:`DeviceFaultSchedule` for
its time origin): ``device_silent`` — the board's serial side hangs for the window: it reads and
answers nothing (the firmware's tick keeps running, so its 500 ms heartbeat rule stops the
wheels); ``body_stuck`` — the base is pinned where it stands for the window (an immovable obstacle:
:meth:`MecanumWorld.hold_in_place`), while the wheels, odometry and firmware keep running. Each
window's start and end go to ``/sim/fault`` in the record.

The scenario's start (the plan's t = 0, SIGUSR1 from the harness or ``--fault-epoch``) is recorded
once on ``/sim/scenario`` (``{"event": "start"}`` at that moment's wall time), whether or not the plan
has windows: the judge's fallback origin for the reference trajectory.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import serial

from faults.clock import DeviceFaultSchedule
from faults.plans import NO_FAULT, FaultPlan
from onboard.runtime.telemetry import TelemetryWriter
from sim_backends.mecanum_world import MecanumWorld, MecanumWorldConfig
from sim_backends.opencr.device import SimulatedOpenCR
from sim_backends.opencr.protocol2 import build_packet
from sim_backends.transport.pty import PtySerialEndpoint

if TYPE_CHECKING:
    from core.clock import SimClock

log = logging.getLogger("jetbridge.sim.mwor")

INST_PING = 0x01


@dataclass(frozen=True)
class MworSimConfig:
    """Physics world, firmware tick (s), physics chunk per pacing step (s), record rate (Hz), and
    Python's thread switch interval while the real-time simulator runs (s): the pty thread that
    answers the host (and time-stamps what arrives) must not wait the default 5 ms for the GIL
    while the physics thread computes."""

    world: MecanumWorldConfig = field(default_factory=MecanumWorldConfig)
    firmware_tick_s: float = 0.02
    chunk_s: float = 0.004
    record_rate_hz: float = 100.0
    gil_switch_interval_s: float = 2e-4


class _MworRig:
    """World + firmware + pty endpoint, shared by the real-time and the lock-step simulators.

    ``link``: a stable path (like udev's /dev/serial/by-id/…) kept pointing at the current pty, so
    an unplugged and replugged board comes back under the same name, as on the robot.
    """

    def __init__(self, config: MworSimConfig | None, link: Path | None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or MworSimConfig()
        self.world = MecanumWorld(self.config.world)
        self.device = SimulatedOpenCR(self.world, self.config.world.geometry)
        self._lock = threading.RLock()
        self._clock = clock
        self.link = link
        self.endpoint = self._new_endpoint()

    def _new_endpoint(self) -> PtySerialEndpoint:
        endpoint = PtySerialEndpoint(self.device.handle_bytes, lock=self._lock, clock=self._clock,
                                     name="opencr-pty")
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.tmp{os.getpid()}")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(endpoint.path)
            os.replace(tmp, self.link)
        return endpoint

    @property
    def serial_path(self) -> str:
        """What a host opens: the stable link when there is one, else the pty itself."""
        return str(self.link) if self.link is not None else self.endpoint.path

    def unplug(self) -> None:
        """The USB cable comes out: the pty closes (the host's reads fail) and the link goes."""
        self.endpoint.stop()
        if self.link is not None:
            self.link.unlink(missing_ok=True)

    def replug(self) -> None:
        """The cable goes back in: a new pty, the link pointing at it; the board kept its state."""
        self.endpoint.stop()
        self.endpoint = self._new_endpoint()
        self.endpoint.start()

    def _start_rig(self, now: float) -> None:
        self.endpoint.start()
        with self._lock:
            self.device.tick(now)

    def _close_rig(self) -> None:
        self.endpoint.stop()
        if self.link is not None and self.link.is_symlink():
            self.link.unlink(missing_ok=True)
        self.world.close()


class MworSimulator(_MworRig):
    """``run()`` paces the physics in real time until ``stop()``; the firmware ticks on this thread."""

    def __init__(self, config: MworSimConfig | None = None, record: Path | None = None,
                 link: Path | None = None, fault_plan: FaultPlan = NO_FAULT) -> None:
        super().__init__(config, link)
        self.recorder = TelemetryWriter(record) if record is not None else None
        self.faults = DeviceFaultSchedule(fault_plan, {"device_silent", "body_stuck"})
        self._stop = threading.Event()
        self._start_recorded = False
        self.busy_s = 0.0
        self.wall_s = 0.0

    def start(self) -> None:
        self._start_rig(time.monotonic())

    def check_answers(self, timeout: float = 2.0) -> None:
        """PING the device through its own pty, as a host would; raises when it does not answer."""
        ping = build_packet(200, INST_PING, b"")
        with serial.Serial(self.serial_path, 1_000_000, timeout=timeout) as port:
            port.reset_input_buffer()
            port.write(ping)
            reply = port.read(14)
        if len(reply) < 14 or reply[7] != 0x55:
            raise RuntimeError(f"the simulated OpenCR did not answer PING on {self.serial_path}: {reply!r}")

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Step physics in real time; firmware ticks every ``firmware_tick_s``."""
        cfg = self.config
        t0 = time.monotonic()
        next_deadline = t0
        next_tick = t0
        next_record = t0
        record_period = 1.0 / cfg.record_rate_hz
        previous_interval = sys.getswitchinterval()
        sys.setswitchinterval(cfg.gil_switch_interval_s)
        gc.collect()
        gc.freeze()  # start-up's objects out of the collector's way: no full-heap pause holds the GIL
        try:
            self._run_loop(cfg, t0, duration, next_deadline, next_tick, next_record, record_period)
        finally:
            sys.setswitchinterval(previous_interval)
        self.wall_s = time.monotonic() - t0

    def _run_loop(self, cfg: MworSimConfig, t0: float, duration: float | None, next_deadline: float,
                  next_tick: float, next_record: float, record_period: float) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            if now < next_deadline:
                self._stop.wait(next_deadline - now)
                continue
            busy0 = time.perf_counter()
            self.world.step(cfg.chunk_s)
            next_deadline += cfg.chunk_s
            if next_deadline < now - 0.1:  # fell far behind (machine overloaded): do not burst
                next_deadline = now
            if now >= next_tick:
                with self._lock:
                    self._apply_faults(now)
                    self.device.tick(now)
                    self._drain_device_record()
                next_tick += cfg.firmware_tick_s
            if self.recorder is not None and now >= next_record:
                self._record_ground_truth()
                next_record += record_period
            self.busy_s += time.perf_counter() - busy0

    def _apply_faults(self, now: float) -> None:
        """Device faults at a firmware tick: the serial side hangs while a device_silent window is on,
        the base is held in place while a body_stuck window is on. Records the scenario's start once."""
        offset = time.time() - time.monotonic()
        if not self._start_recorded and self.faults.t0 is not None:
            self._start_recorded = True
            if self.recorder is not None:
                self.recorder.log("/sim/scenario", {"event": "start"}, t=self.faults.t0 + offset)
        edges = self.faults.edges(now)
        if not edges:
            return
        self.device.responsive = not self.faults.active(now, "device_silent")
        self.world.hold_in_place(bool(self.faults.active(now, "body_stuck")))
        for window, starting in edges:
            log.info("device fault %s %s", window.kind, "starts" if starting else "ends")
            if self.recorder is not None:
                self.recorder.log("/sim/fault", {"kind": window.kind, "edge": "start" if starting else "end",
                                                 "plan_t": self.faults.plan_time(now),
                                                 "params": dict(window.params)}, t=now + offset)

    def _record_ground_truth(self) -> None:
        assert self.recorder is not None
        pose = self.world.pose()
        vx, vy, wz = self.world.body_velocity()
        self.recorder.log("/sim/ground_truth", {
            "sim_time": self.world.time, "x": pose.x, "y": pose.y, "theta": pose.theta,
            "body_velocity": [vx, vy, wz],
        })

    def _drain_device_record(self) -> None:
        """Move the device's record of READs and WRITEs received and goals applied into the MCAP."""
        dev = self.device
        offset = time.time() - time.monotonic()
        while dev.command_log:
            rec = dev.command_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/command", {"values": dict(rec.values)}, t=rec.time + offset)
        while dev.read_log:
            read = dev.read_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/read", {"address": read.address, "length": read.length},
                                  t=read.time + offset)
        while dev.goal_log:
            goal = dev.goal_log.popleft()
            if self.recorder is not None:
                self.recorder.log("/sim/opencr/goal", {"wheel_goals": list(goal.wheel_goals),
                                                       "reason": goal.reason}, t=goal.time + offset)

    def figures(self) -> dict[str, float | int]:
        """Real-time factor achieved, the headroom (sim s per compute s) and device counters."""
        sim_time = self.world.time
        dev = self.device
        return {
            "sim_time_s": round(sim_time, 3),
            "real_time_factor": round(sim_time / self.wall_s, 4) if self.wall_s else 0.0,
            "compute_real_time_factor": round(sim_time / self.busy_s, 2) if self.busy_s else 0.0,
            "packets_ok": dev.packets_ok, "crc_errors": dev.crc_errors,
            "garbage_bytes": dev.garbage_bytes, "access_errors": dev.access_errors,
            "ignored_bytes": dev.ignored_bytes, "range_errors": dev.range_errors,
            "length_errors": dev.length_errors, "instruction_errors": dev.instruction_errors,
        }

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.log("/sim/summary", self.figures())
            self.recorder.close()
        self._close_rig()


class LockstepMworSimulator(_MworRig):
    """The same world, firmware and pty, stepped by a simulated clock instead of real time.

    Register it on a ``SimClock`` (``core.clock``): every advance of the clock steps
    the physics by exactly that interval and runs the firmware ticks that fall inside it, so an
    in-process test of a daemon is deterministic in simulated time while the bytes still cross a
    real pty through the unmodified driver.
    """

    def __init__(self, clock: SimClock, config: MworSimConfig | None = None, link: Path | None = None) -> None:
        super().__init__(config, link, clock=clock.now)
        self.clock = clock
        self._next_tick = clock.now()
        self.trace: list[tuple[float, float, float, float]] = []  # (t, x, y, θ) at every firmware tick
        clock.add_listener(self._advance)

    def start(self) -> LockstepMworSimulator:
        self._start_rig(self.clock.now())
        self._next_tick = self.clock.now() + self.config.firmware_tick_s
        return self

    def _advance(self, t_old: float, t_new: float) -> None:
        t = t_old
        while self._next_tick <= t_new:
            self.world.step(self._next_tick - t)
            t = self._next_tick
            with self._lock:
                self.device.tick(t)
            pose = self.world.pose()
            self.trace.append((t, pose.x, pose.y, pose.theta))
            self._next_tick += self.config.firmware_tick_s
        if t_new > t:
            self.world.step(t_new - t)

    def close(self) -> None:
        self.clock.remove_listener(self._advance)
        self._close_rig()
