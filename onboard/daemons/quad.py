"""The ``quad`` daemon: the quadrotor's companion process.

It connects to the flight controller (MAVLink 2), waits for its heartbeat and a position
estimate, sets the takeoff height, arms and takes off (AUTO.TAKEOFF), switches to OFFBOARD
with the setpoint stream already running, flies a command script — a list of the six commands
(forward, right, left, stop, turn_left, turn_right), each sampled from its trajectory
generator at ``flight.rate_hz`` — and lands (AUTO.LAND), then waits for the autopilot to
disarm. The DQN policy will choose commands at the same place the script does.

Every exit path leaves the vehicle landed or in a safe hold: on SIGTERM/SIGINT, a refused
command or any error in flight it commands AUTO.LAND and waits for the landing (bounded).

A lost link, in any phase once armed (arming, takeoff, offboard flight; the landing itself is
already what it would command): the autopilot's silence longer than ``link.interruption_s``
ends the mission. The daemon stops its setpoint stream at once (nothing stale is flown when the
link returns; in OFFBOARD the autopilot's offboard-loss failsafe, COM_OF_LOSS_T and
COM_OBL_RC_ACT, lands the vehicle), waits for the link to return (up to
``flight.land_timeout_s``), then commands AUTO.LAND (or a disarm once on the ground), waits for
landed and disarmed, and exits 5. If the autopilot leaves OFFBOARD during the script (its
failsafe, or a pilot), the daemon does not take control back: the same landing, exit 5.

Exit codes: 0 mission completed and landed (also after a SIGTERM/SIGINT that ended it early and
landed); 1 any other error; 2 the configuration (the signing key file included) or the outputs
cannot be used; 3 no autopilot (the connection cannot be opened, or no heartbeat); 4 a command or
parameter not accepted before takeoff (refused, or unanswered as on a signed link without the
key); 5 control lost in flight (lost link or OFFBOARD left), landing commanded when possible and
landed; 6 the link was lost in flight and did not return within ``flight.land_timeout_s`` (the
autopilot's failsafe is in charge, the landing is not confirmed); 7 the takeoff did not reach its
height within ``flight.takeoff_timeout_s`` (the vehicle held or blocked): landed and disarmed.

The health file ends "finalized" after 0 and 5 (5 with ``control_lost``, the reason): the vehicle
is landed; every other code ends it "fault" with ``last_error`` (a configuration the loader refuses
exits 2 before any health file is written).

It runs on the one daemon lifecycle (``onboard.runtime.lifecycle``): configure opens the outputs and
the link (the receive thread and the send thread, which keeps the heartbeat and the setpoint
stream); ``[realtime]`` (:class:`~onboard.runtime.realtime.RealtimeConfig`: SCHED_FIFO, locked
memory, the interpreter's 0.5 ms switch interval) is then applied to every thread of the process,
the link's included, before the mission starts; the health file says "active" from the first phase
of the mission (waiting for the autopilot) on, and each ``step`` runs the next phase (the command
script's commands one at a time, each flown by its own timed loop at ``flight.rate_hz``); while
control is lost it says "safe". Deactivate makes the vehicle safe (lands it) when the mission did
not end landed; finalize writes the summary and closes the link.

Every MAVLink message received goes to a tlog (pymavlink's format, opened by standard tools);
each command's result goes to the MCAP telemetry log and the health file, and the vehicle's pose
(NED) to ``/quad/pose`` and ``/tf`` in Foxglove's schemas at ``output.foxglove_pose_hz``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from core.logging import get_logger
from drivers.mavlink.client import TYPE_MASK_POSITION_VELOCITY_YAW, MavlinkClient, MavlinkConfig, Setpoint
from drivers.mavlink.errors import (
    AutopilotNotFoundError,
    CommandError,
    ConnectionLostError,
    LinkLostError,
    MavlinkError,
    ParameterError,
    SigningKeyError,
)
from drivers.mavlink.px4 import Px4Mode
from onboard.control.quad_commands import Pose, QuadCommand, QuadCommandConfig, parse_command, plan_command
from onboard.runtime import daemon as runtime_daemon
from onboard.runtime import foxglove
from onboard.runtime.config import bounded
from onboard.runtime.daemon import module_cli
from onboard.runtime.lifecycle import LifecycleDaemon, LifecycleError, Phase
from onboard.runtime.loop import LoopTick
from onboard.runtime.metrics import MetricsConfig, MetricsSample
from onboard.runtime.realtime import RealtimeConfig
from onboard.runtime.telemetry import TelemetryWriter

log = get_logger("jetbridge.quad")
_SLEEP_SLICE_S = 0.25  # longest sleep between two watchdog pings in a mission wait (s)
_POLL_S = 0.05  # poll period of waits a stop request does not end (s)


def _nothing() -> None:
    """The default ``alive`` hook: no watchdog to ping."""
MAV_LANDED_STATE_ON_GROUND = 1
EXIT_OK, EXIT_ERROR, EXIT_OUTPUTS, EXIT_NO_AUTOPILOT, EXIT_NOT_ACCEPTED = 0, 1, 2, 3, 4
EXIT_CONTROL_LOST, EXIT_LINK_NOT_BACK, EXIT_TAKEOFF_FAILED = 5, 6, 7


@dataclass(frozen=True)
class LinkConfig:
    """The flight controller's MAVLink endpoint and the companion's link settings."""

    connection: str = "/dev/ttyTHS2,921600"
    setpoint_hz: float = bounded(30.0, ge=20.0, le=200.0, doc="offboard setpoint stream rate (Hz)")
    command_timeout_s: float = bounded(0.5, gt=0.0, le=5.0, doc="wait for each COMMAND_ACK (s)")
    command_retries: int = bounded(4, ge=1, le=20, doc="sends of a command before giving up")
    signing_key_file: str | None = None
    autopilot_timeout_s: float = bounded(15.0, gt=0.0, doc="wait for the autopilot's heartbeat (s)")
    position_timeout_s: float = bounded(15.0, gt=0.0, doc="wait for a position estimate (s)")
    interruption_s: float = bounded(0.5, ge=0.1, le=3.0,
                                    doc="silence of the autopilot that ends the mission once armed (s)")
    peer: str | None = None  # "HOST:PORT" the udpin link accepts (unset: the first autopilot heartbeat's source)


@dataclass(frozen=True)
class FlightConfig:
    """The mission: takeoff height (m), command script, the mission loop rate (Hz), settling time
    after each command (s), and the bounds on takeoff and landing (s)."""

    script: tuple[str, ...] = ("forward", "right", "forward", "left")
    rate_hz: float = bounded(30.0, ge=5.0, le=200.0, doc="setpoint update rate of the mission (Hz)")
    settle_s: float = bounded(1.0, ge=0.0, le=30.0, doc="hold after each command before judging it (s)")
    takeoff_timeout_s: float = bounded(20.0, gt=0.0, doc="from takeoff command to the takeoff height (s)")
    takeoff_tolerance_m: float = bounded(0.15, gt=0.0, doc="height error that counts as at takeoff height (m)")
    land_timeout_s: float = bounded(30.0, gt=0.0, doc="from land command to landed and disarmed (s)")

    def __post_init__(self) -> None:
        for name in self.script:
            parse_command(name)  # an unknown command is a configuration error

    @property
    def commands(self) -> list[QuadCommand]:
        return [parse_command(name) for name in self.script]


@dataclass(frozen=True)
class QuadOutputConfig(runtime_daemon.OutputConfig):
    """The daemon's outputs (:class:`onboard.runtime.daemon.OutputConfig`: telemetry MCAP, health
    file JSON, health period in s) and the tlog of every MAVLink message received; unset = not written."""

    tlog: Path | None = None


#: The name of the quad's ``[output]`` table type for its configurations and the harness.
OutputConfig = QuadOutputConfig


@dataclass(frozen=True)
class QuadConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    commands: QuadCommandConfig = field(default_factory=QuadCommandConfig)
    output: QuadOutputConfig = field(default_factory=QuadOutputConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)


@dataclass
class CommandResult:
    """How one command ended: the planned goal and the measured pose after settling (m, rad)."""

    command: str
    goal: tuple[float, float, float, float]
    measured: tuple[float, float, float, float]
    position_error_m: float
    height_error_m: float
    yaw_error_rad: float
    duration_s: float


class Aborted(Exception):  # noqa: N818  (a control-flow signal, not an error)
    """The mission was asked to stop (signal) before it finished."""


class OffboardLostError(MavlinkError):
    """The autopilot left OFFBOARD during the command script: something else has control."""


class LinkInterruptedError(LinkLostError):
    """The autopilot was silent longer than ``link.interruption_s`` while armed."""


class TakeoffFailedError(MavlinkError):
    """The takeoff did not reach its height in time (the vehicle is held or blocked)."""


class QuadMission:
    """Takeoff, the command script, landing; ``abort()`` from any thread ends it safely.

    ``phases()`` runs it one phase at a time (``run()`` all at once); ``on_phase(name)`` is called at
    each change of ``phase`` (the daemon publishes its health there)."""

    def __init__(self, config: QuadConfig, client: MavlinkClient, telemetry: TelemetryWriter | None = None,
                 on_phase: Callable[[str], None] | None = None, alive: Callable[[], None] | None = None) -> None:
        self.config = config
        self.client = client
        self.telemetry = telemetry
        self.on_phase = on_phase
        #: Called in every wait and period of the mission (the service watchdog's ping).
        self.alive = alive if alive is not None else _nothing
        self.results: list[CommandResult] = []
        self.phase = "starting"
        self.hover_height_errors: list[float] = []
        self._abort = threading.Event()
        self._in_offboard = False
        self._armed_by_us = False

    # -- helpers -----------------------------------------------------------------------------
    def abort(self) -> None:
        self._abort.set()

    def _check(self) -> None:
        if self._abort.is_set():
            raise Aborted("stop requested")
        if self._armed_by_us and self.client.silence_s() > self.config.link.interruption_s:
            raise LinkInterruptedError(f"nothing from the autopilot for {self.client.silence_s():.2f} s in flight")
        self.client.require_link()
        if self._in_offboard:
            mode = self.client.mode()
            if mode is not Px4Mode.OFFBOARD:
                raise OffboardLostError(f"the autopilot left OFFBOARD (now {mode.name if mode else 'unknown'}): "
                                        "its failsafe or a pilot has control")

    def _pose(self) -> Pose:
        position = self.client.position_velocity_ned()
        attitude = self.client.attitude()
        if position is None or attitude is None:
            raise MavlinkError("no position or attitude from the autopilot")
        return Pose(position.north_m, position.east_m, position.down_m, attitude.yaw_rad)

    def record_event(self, name: str, **fields: Any) -> None:
        """Log an event and write it to the telemetry log (``/quad/event``)."""
        self._event(name, **fields)

    def _event(self, name: str, **fields: Any) -> None:
        log.info(name, extra=fields)
        if self.telemetry is not None:
            self.telemetry.log("/quad/event", {"event": name, **fields})

    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        if self.on_phase is not None:
            self.on_phase(phase)

    def _sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` (in slices of at most 0.25 s, each one a watchdog ping); ``Aborted`` on a stop."""
        end = time.monotonic() + seconds
        while True:
            self.alive()
            left = end - time.monotonic()
            if left <= 0.0:
                return
            if self._abort.wait(min(left, _SLEEP_SLICE_S)):
                raise Aborted("stop requested")

    def _pause(self) -> None:
        """One poll period of a wait that a stop request does not end (landing, link back)."""
        self.alive()
        time.sleep(_POLL_S)

    # -- the mission -------------------------------------------------------------------------
    def run(self) -> None:
        """The whole mission (every phase of :meth:`phases`)."""
        for _ in self.phases():
            pass

    def phases(self) -> Iterator[str]:
        """The mission one phase at a time: each ``next`` runs the next phase and yields the name
        of the phase done (waiting for the autopilot, arming, taking off, switching to offboard,
        each command of the script, landing); its errors end the mission."""
        cfg = self.config
        self._set_phase("waiting for the autopilot")
        self.client.wait_for_autopilot(cfg.link.autopilot_timeout_s)
        self.client.wait_for_position(cfg.link.position_timeout_s)
        self.client.set_param("MIS_TAKEOFF_ALT", cfg.commands.height_m)
        self._check()
        yield self.phase
        self._set_phase("arming")
        self._armed_by_us = True  # from the first arm command on, a silent link ends the mission
        self._command(self.client.arm)
        yield self.phase
        self._set_phase("taking off")
        self._command(self.client.takeoff)
        self._wait_for_height()
        yield self.phase
        pose = self._pose()
        plan_start = Pose(pose.x, pose.y, -cfg.commands.height_m, pose.yaw)
        self._set_phase("switching to offboard")
        self._command(lambda: self.client.start_offboard(self._setpoint_at_rest(plan_start)))
        self._in_offboard = True
        self._event("offboard", setpoint_hz=cfg.link.setpoint_hz)
        yield self.phase
        for index, command in enumerate(cfg.flight.commands, 1):
            self._check()
            self._set_phase(f"command {index}/{len(cfg.flight.commands)}: {command.name.lower()}")
            plan_start = self._fly(command, plan_start)
            yield self.phase
        self.land()
        yield self.phase

    def _command(self, send: Any) -> None:
        """A command in flight: unanswered while the link was down (now, or at any moment of its
        attempts: a link back just before the last retry) counts as an interruption."""
        started = time.monotonic()
        try:
            send()
        except (CommandError, MavlinkError) as exc:
            silent = self.client.longest_silence_since(started)
            if silent > self.config.link.interruption_s:
                raise LinkInterruptedError(f"{exc} (the autopilot silent for {silent:.2f} s meanwhile)") from exc
            raise

    def _setpoint_at_rest(self, pose: Pose) -> Setpoint:
        return Setpoint(position=(pose.x, pose.y, pose.z), velocity=(0.0, 0.0, 0.0), yaw=pose.yaw,
                        type_mask=TYPE_MASK_POSITION_VELOCITY_YAW)

    def _wait_for_height(self) -> None:
        cfg = self.config
        deadline = time.monotonic() + cfg.flight.takeoff_timeout_s
        while True:
            self._check()
            pose = self._pose()
            if abs(-pose.z - cfg.commands.height_m) <= cfg.flight.takeoff_tolerance_m:
                return
            if time.monotonic() > deadline:
                raise TakeoffFailedError(f"takeoff did not reach {cfg.commands.height_m:.2f} m within "
                                         f"{cfg.flight.takeoff_timeout_s:.0f} s (height {-pose.z:.2f} m)")
            self._sleep(0.05)

    def _fly(self, command: QuadCommand, start: Pose) -> Pose:
        """Stream the command's setpoints, settle, judge; returns the planned goal (the next start)."""
        trajectory = plan_command(command, start, self.config.commands)
        period = 1.0 / self.config.flight.rate_hz
        t0 = time.monotonic()
        next_tick = t0
        while True:
            self._check()
            t = time.monotonic() - t0
            point = trajectory.sample(t)
            self.client.set_setpoint(Setpoint(position=point.position, velocity=point.velocity, yaw=point.yaw,
                                              type_mask=TYPE_MASK_POSITION_VELOCITY_YAW))
            if trajectory.done(t):
                break
            next_tick += period
            self._sleep(max(0.0, next_tick - time.monotonic()))
        self._sleep(self.config.flight.settle_s)
        measured = self._pose()
        goal = trajectory.goal
        result = CommandResult(
            command=command.name.lower(), goal=(goal.x, goal.y, goal.z, goal.yaw),
            measured=(measured.x, measured.y, measured.z, measured.yaw),
            position_error_m=math.hypot(measured.x - goal.x, measured.y - goal.y),
            height_error_m=abs(measured.z - goal.z),
            yaw_error_rad=abs(math.remainder(measured.yaw - goal.yaw, 2 * math.pi)),
            duration_s=time.monotonic() - t0)
        self.results.append(result)
        self.hover_height_errors.append(result.height_error_m)
        self._event("command done", **asdict(result))
        return goal

    def land(self) -> None:
        """AUTO.LAND, then wait (bounded) for landed and disarmed; the stream stops once landing."""
        self._in_offboard = False
        self._set_phase("landing")
        self._command(self.client.land)
        self.client.stop_setpoint_stream()
        self._wait_landed()

    def _wait_landed(self) -> None:
        """Until the autopilot reports landed and disarmed (bounded by ``flight.land_timeout_s``;
        a silent link meanwhile does not end the wait: the landing goes on without us)."""
        deadline = time.monotonic() + self.config.flight.land_timeout_s
        while self.client.landed_state() != MAV_LANDED_STATE_ON_GROUND or self.client.armed() \
                or not self.client.link_alive():
            if time.monotonic() > deadline:
                raise LinkLostError(f"not landed and disarmed within {self.config.flight.land_timeout_s:.0f} s"
                                    + ("" if self.client.link_alive() else " (the link is lost)"))
            self._pause()
        self._set_phase("landed")
        self._event("landed")

    def land_after_loss(self, reason: str) -> int:
        """Control was lost in flight (``reason``): stop the stream, wait for the link, command the
        landing (a disarm once on the ground) and wait for landed and disarmed; the exit code."""
        client = self.client
        self._in_offboard = False
        client.stop_setpoint_stream()
        self._set_phase("control lost: waiting for the link")
        self._event("control lost", reason=reason)
        deadline = time.monotonic() + self.config.flight.land_timeout_s
        while client.silence_s() > 0.2 or client.heartbeat_age() > 1.5:
            if time.monotonic() > deadline:
                self._event("link not back", waited_s=self.config.flight.land_timeout_s)
                return EXIT_LINK_NOT_BACK
            self._pause()
        self._set_phase("control lost: landing")
        try:
            landed = client.landed_state() == MAV_LANDED_STATE_ON_GROUND
            if landed and client.armed():
                client.disarm()
            elif not landed:
                client.land()
            self._event("landing commanded after the loss", on_ground=landed)
            self._wait_landed()
        except MavlinkError as exc:
            log.error("landing after the loss not confirmed", extra={"error": str(exc)})
            return EXIT_LINK_NOT_BACK
        return EXIT_CONTROL_LOST

    def make_safe(self) -> str:
        """Best effort on an abnormal exit: land if airborne; returns what was done."""
        client = self.client
        try:
            if not client.link_alive():
                client.stop_setpoint_stream()
                return "link lost: setpoints stopped, the autopilot's offboard-loss failsafe acts"
            landed = client.landed_state() == MAV_LANDED_STATE_ON_GROUND
            if landed and not client.armed():
                return "already landed and disarmed"
            if landed:
                client.disarm()
                return "landed: disarmed"
            self._abort.clear()
            self.land()
            return "landed"
        except MavlinkError as exc:
            client.stop_setpoint_stream()
            try:
                client.set_mode(Px4Mode.AUTO_LOITER)
                return f"landing failed ({exc}); holding position"
            except MavlinkError:
                return f"landing failed ({exc}); setpoints stopped, the autopilot's failsafe acts"

    def summary(self) -> dict[str, Any]:
        errors = [r.position_error_m for r in self.results]
        stats = self.client.setpoint_rate_stats()
        trips = list(self.client.stats.command_round_trips)
        return {
            "commands_done": len(self.results),
            "position_error_max_m": max(errors) if errors else None,
            "position_error_mean_m": sum(errors) / len(errors) if errors else None,
            "height_error_max_m": max(self.hover_height_errors) if self.hover_height_errors else None,
            "setpoint_rate_hz": stats.get("rate_hz"),
            "setpoint_jitter_p99_ms": stats.get("jitter_p99_ms"),
            "command_round_trip_max_ms": 1e3 * max(trips) if trips else None,
            "command_retries": self.client.stats.command_retries,
            "datagrams_refused": self.client.datagrams_refused(),
            "phase": self.phase,
        }


class QuadDaemon(LifecycleDaemon[QuadConfig]):
    """The quad daemon on the one lifecycle (``onboard.runtime.lifecycle``): configure opens the
    link (its threads start), activate starts the mission, each step runs its next phase,
    deactivate makes the vehicle safe when the mission did not end landed, finalize writes the
    summary and closes the link. ``client``: use this one instead of building the configured one."""

    name = "quad"
    config_type = QuadConfig

    def __init__(self, config: QuadConfig, client: MavlinkClient | None = None) -> None:
        super().__init__(config)
        self.client = client
        self.mission: QuadMission | None = None
        #: The exit code of a mission that ended without an error (0, or 5 after a lost control).
        self.exit_code = EXIT_OK
        self.control_lost: str | None = None
        self._phases: Iterator[str] | None = None
        self._foxglove_pose: foxglove.PosePublisher | None = None

    # ------------------------------------------------------------------------------ lifecycle
    def on_configure(self) -> None:
        cfg = self.config
        if cfg.output.tlog is not None:
            cfg.output.tlog.parent.mkdir(parents=True, exist_ok=True)
        if self.client is None:
            try:
                link = MavlinkConfig(
                    connection=cfg.link.connection, setpoint_hz=cfg.link.setpoint_hz,
                    command_timeout_s=cfg.link.command_timeout_s, command_retries=cfg.link.command_retries,
                    signing_key_file=cfg.link.signing_key_file, peer=cfg.link.peer,
                    tlog_path=str(cfg.output.tlog) if cfg.output.tlog else None)
            except ValueError as exc:
                raise LifecycleError(f"link configuration: {exc}", EXIT_OUTPUTS) from exc
            self.client = MavlinkClient(link)
        self.mission = QuadMission(cfg, self.client, self.telemetry, on_phase=self._on_phase,
                                   alive=self._alive)
        self.client.on_wait = self.watchdog_alive  # called under the client's lock: no telemetry there
        if self.telemetry is not None and cfg.output.foxglove_topics:
            self._foxglove_pose = foxglove.PosePublisher(
                self.telemetry, "/quad/pose", cfg.output.foxglove_pose_hz, frame_id=foxglove.FRAME_NED,
                static=[(foxglove.FRAME_WORLD, foxglove.FRAME_NED, (0.0, 0.0, 0.0), foxglove.NED_IN_WORLD)])
        self.client.open()

    def on_activate(self) -> None:
        assert self.mission is not None
        self._phases = self.mission.phases()

    def step(self, tick: LoopTick | None) -> bool | None:
        """The mission's next phase; False once it has ended (landed, stopped, or control lost)."""
        assert self.mission is not None and self._phases is not None
        mission = self.mission
        try:
            next(self._phases)
        except StopIteration:
            return False
        except Aborted:  # a stop request: deactivate lands the vehicle
            return False
        except (OffboardLostError, LinkInterruptedError) as exc:
            self.log.error("control lost in flight; landing once the link allows",
                           extra={"error": str(exc), "phase": mission.phase})
            self.control_lost = str(exc)
            self.count_error("control_lost")
            self.set_safe(f"control lost: {exc}")
            code = mission.land_after_loss(str(exc))
            if code != EXIT_CONTROL_LOST:
                raise LifecycleError(f"control lost in flight ({exc}); the landing is not confirmed", code) from exc
            self.exit_code = code
            return False
        return None

    def on_deactivate(self) -> None:
        mission, client = self.mission, self.client
        if mission is None or client is None or not client.is_open:
            return
        if mission.phase in ("landed", "starting", "waiting for the autopilot") \
                or mission.phase.startswith("control lost"):
            return
        if self.stop_requested:
            self.log.warning("mission stopped before its end", extra={"phase": mission.phase})
        outcome = mission.make_safe()
        self.log.info("vehicle made safe", extra={"outcome": outcome})

    def on_finalize(self) -> None:
        try:
            if self.mission is not None:
                summary = self.mission.summary()
                self.log.info("quad stopped", extra=summary)
                if self.telemetry is not None:
                    self.telemetry.log("/quad/summary", summary)
                self.health.update(**summary)
        finally:
            if self.client is not None:
                self.client.close()

    def health_fields(self) -> dict[str, Any]:
        mission, client = self.mission, self.client
        if mission is None or client is None:
            return {}
        return {"phase": mission.phase, "link": "up" if client.link_alive() else "lost",
                "commands_done": len(mission.results), "control_lost": self.control_lost}

    def metrics_sample(self, sample: MetricsSample) -> None:
        """At a scrape: the MAVLink link, the setpoints and commands sent, the age (s) of the
        autopilot's heartbeat, position, attitude and range finder messages."""
        client = self.client
        if client is None:
            return
        sample.link("mavlink", client.link_alive())
        sample.commands_sent(client.stats.setpoints_sent, "setpoint")
        sample.commands_sent(client.stats.commands_sent, "command_long")
        for sensor, kind in (("heartbeat", "HEARTBEAT"), ("position", "LOCAL_POSITION_NED"),
                             ("attitude", "ATTITUDE"), ("range", "DISTANCE_SENSOR")):
            stamped = client.telemetry(kind)
            sample.sensor_age(sensor, None if stamped is None else stamped.age())

    def on_error(self, exc: Exception, phase: Phase) -> int:
        where = self.mission.phase if self.mission is not None else phase
        self.last_error = f"{type(exc).__name__}: {exc}"
        extra = {"error": str(exc), "phase": where}
        if isinstance(exc, LifecycleError):
            self.log.error(str(exc), extra=extra)
            return exc.code
        if isinstance(exc, AutopilotNotFoundError) or (isinstance(exc, ConnectionLostError) and phase == "configure"):
            self.log.error("flight controller unavailable", extra=extra)
            return EXIT_NO_AUTOPILOT
        if isinstance(exc, TakeoffFailedError):
            self.log.error("takeoff failed", extra=extra)
            return EXIT_TAKEOFF_FAILED
        if isinstance(exc, CommandError | ParameterError):
            self.log.error("the autopilot did not accept a command or parameter", extra=extra)
            return EXIT_NOT_ACCEPTED
        if isinstance(exc, SigningKeyError):
            self.log.error(f"signing key refused: {exc}", extra=extra)
            return EXIT_OUTPUTS
        if isinstance(exc, OSError) and phase == "configure":
            self.log.error("cannot write the daemon's outputs", extra=extra)
            return EXIT_OUTPUTS
        self.log.exception("mission failed", extra=extra)
        return EXIT_ERROR

    def request_stop(self) -> None:
        """Stop (a signal): the mission is aborted where it is, and deactivate lands the vehicle."""
        super().request_stop()
        if self.mission is not None:
            self.mission.abort()

    def run(self) -> int:
        """Run the lifecycle; the exit code (the module docstring lists them)."""
        code = super().run()
        return self.exit_code if code == EXIT_OK else code

    # ------------------------------------------------------------------------------ internals
    def _on_phase(self, phase: str) -> None:
        self.publish_health(force=True)

    def _alive(self) -> None:
        """Every wait and period of the mission's own: the watchdog's ping, then the Foxglove pose when due."""
        self.watchdog_alive()
        publisher, client = self._foxglove_pose, self.client
        if publisher is None or client is None or not publisher.gate.due(time.monotonic()):
            return
        position, attitude = client.position_velocity_ned(), client.attitude()
        if position is None or attitude is None:
            return
        wall = time.time() - (time.monotonic() - position.received)
        publisher.publish(wall, position.north_m, position.east_m, position.down_m, roll=attitude.roll_rad,
                          pitch=attitude.pitch_rad, yaw=attitude.yaw_rad)


def run(config: QuadConfig, client: MavlinkClient | None = None) -> int:
    """Run the mission; the exit code (the module docstring lists them). ``client``: use this one
    instead of building the configured one."""
    return QuadDaemon(config, client).run()


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon quad --config FILE``."""
    return QuadDaemon.main(config_path, log_format=log_format, log_level=log_level)


if __name__ == "__main__":
    import sys

    sys.exit(module_cli("onboard.daemons.quad", __doc__.splitlines()[0], main))
