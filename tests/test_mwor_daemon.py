"""The mwor daemon in-process, in simulated time, against the simulated OpenCR over a real pty."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.clock import SimClock
from drivers.opencr import OpenCRClient
from onboard.daemons.mwor import MworConfig, MworDaemon, OpenCRLinkConfig, TrajectoryConfig, main
from onboard.runtime.health import HealthReporter
from onboard.runtime.loop import FixedRateLoop, LoopTick
from onboard.runtime.telemetry import TelemetryWriter, read_telemetry
from sim_backends.mwor_sim import LockstepMworSimulator


@pytest.fixture
def lockstep() -> Iterator[tuple[SimClock, LockstepMworSimulator]]:
    clock = SimClock()
    sim = LockstepMworSimulator(clock).start()
    try:
        yield clock, sim
    finally:
        sim.close()


def _daemon(clock: SimClock, sim: LockstepMworSimulator, trajectory: TrajectoryConfig,
            tmp_path: Path | None = None, rate_hz: float = 50.0) -> MworDaemon:
    """The daemon on a test-owned loop: the outputs the lifecycle scaffold would open, set here."""
    config = MworConfig(opencr=OpenCRLinkConfig(port=sim.serial_path),
                        trajectory=trajectory)
    config = replace(config, control=replace(config.control, rate_hz=rate_hz))
    client = OpenCRClient(sim.serial_path, clock=clock.now, heartbeat_period_s=config.opencr.heartbeat_period_s)
    daemon = MworDaemon(config, client=client, clock=clock)
    if tmp_path:
        daemon.telemetry = TelemetryWriter(tmp_path / "daemon.mcap", clock=clock)
        daemon.health = HealthReporter(tmp_path / "health.json", clock=clock)
    return daemon


def _start(daemon: MworDaemon) -> None:
    """Configure and activate, as ``run`` does before its loop."""
    daemon.on_configure()
    daemon.on_activate()


def _loop(daemon: MworDaemon, clock: SimClock) -> FixedRateLoop:
    """The scaffold's loop body: one step, then the health publication when due."""
    def body(tick: LoopTick) -> bool:
        keep_going = daemon.step(tick)
        daemon.publish_health()
        return keep_going

    return FixedRateLoop(daemon.loop_rate_hz(), clock, body)


def _shutdown(daemon: MworDaemon) -> None:
    """Deactivate and finalize, as ``run`` does after its loop, and close the telemetry."""
    daemon.on_deactivate()
    daemon.on_finalize()
    if daemon.telemetry is not None:
        daemon.telemetry.close()


def _errors(sim: LockstepMworSimulator, daemon: MworDaemon, t_start: float, duration: float) -> np.ndarray:
    out = []
    for t, x, y, _theta in sim.trace:
        tt = t - t_start
        if 0.0 <= tt <= duration:
            ref = daemon.trajectory.at(tt)
            out.append(math.hypot(x - ref.pose[0], y - ref.pose[1]))
    return np.array(out)


def test_pi_law_tracks_a_circle_in_simulated_time(lockstep, tmp_path: Path) -> None:
    clock, sim = lockstep
    traj = TrajectoryConfig(kind="circle", duration=12.0, start_delay_s=0.5, radius=0.6, heading="tangent")
    daemon = _daemon(clock, sim, traj, tmp_path)
    _start(daemon)
    t0 = clock.now() + 0.5
    stats = _loop(daemon, clock).run(duration=13.5)
    _shutdown(daemon)
    errors = _errors(sim, daemon, t0, 12.0)
    assert len(errors) > 500
    rms = float(np.sqrt(np.mean(errors**2)))
    print(f"circle r=0.6 m at 0.3 m/s, simulated time: RMS {rms * 100:.2f} cm, max {errors.max() * 100:.2f} cm")
    assert rms < 0.02 and errors.max() < 0.05
    assert stats.overruns == 0
    # The robot actually went round: a quarter of the circle's extent at least.
    xs = [p[1] for p in sim.trace]
    assert max(xs) - min(xs) > 0.5
    # Every command and state was logged; the last command is a stop.
    topics = [r.topic for r in read_telemetry(tmp_path / "daemon.mcap")]
    assert topics.count("/mwor/cmd") == topics.count("/mwor/state") > 600
    assert sim.device.read_item("cmd_velocity_linear_x") == 0
    # Heartbeat writes every 100 ms (the 50 Hz loop sends one every fifth tick).
    beats = [r.time for r in sim.device.command_log if "heartbeat" in r.values]
    assert np.allclose(np.diff(beats), 0.1, atol=1e-6)


def test_tracks_on_a_slippery_floor(lockstep) -> None:
    # With a third of the friction the wheels slip under load; the PI law still holds the line.
    clock, sim = lockstep
    sim.world.set_friction_scale(0.3)
    traj = TrajectoryConfig(kind="line", duration=8.0, start_delay_s=0.2, speed=0.25)
    daemon = _daemon(clock, sim, traj)
    _start(daemon)
    t0 = clock.now() + 0.2
    _loop(daemon, clock).run(duration=8.2)
    _shutdown(daemon)
    errors = _errors(sim, daemon, t0, 8.0)
    assert np.mean(errors[-50:]) < 0.02


def test_lost_board_stops_the_wheels_and_the_daemon_recovers(lockstep, tmp_path: Path) -> None:
    clock, sim = lockstep
    traj = TrajectoryConfig(kind="line", duration=30.0, start_delay_s=0.0, speed=0.2)
    daemon = _daemon(clock, sim, traj, tmp_path)
    _start(daemon)
    loop = _loop(daemon, clock)
    loop.run(duration=2.0)
    assert daemon.link_up and np.any(sim.device.wheel_goals != 0.0)
    sim.device.responsive = False  # the board hangs: answers nothing
    t_hang = clock.now()
    loop.run(duration=1.0)
    assert not daemon.link_up and daemon.link_losses == 1
    # The firmware's heartbeat rule stopped the wheels within 500 ms + one 20 ms tick.
    stale = [g for g in sim.device.goal_log if g.reason == "heartbeat_stale"]
    assert stale and stale[0].time - t_hang <= 0.52
    assert np.all(sim.device.wheel_goals == 0.0)
    health = json.loads((tmp_path / "health.json").read_text())  # the daemon holds the robot safe, still running
    assert health["state"] == "safe" and health["link"] == "lost" and "link lost" in health["safe_reason"]
    sim.device.responsive = True
    loop.run(duration=1.5)
    assert daemon.link_up and daemon.failures == 0
    assert np.any(sim.device.wheel_goals != 0.0)
    assert json.loads((tmp_path / "health.json").read_text())["state"] == "active"
    _shutdown(daemon)
    events = [r.payload["event"] for r in read_telemetry(tmp_path / "daemon.mcap") if r.topic == "/mwor/event"]
    assert events[:3] == ["started", "link_lost", "link_restored"] and events[-1] == "stopped"


def test_unplugged_board_is_reported_and_reopened_under_its_stable_name(tmp_path: Path) -> None:
    clock = SimClock()
    sim = LockstepMworSimulator(clock, link=tmp_path / "ttyOpenCR").start()
    try:
        traj = TrajectoryConfig(kind="line", duration=30.0, start_delay_s=0.0, speed=0.2)
        daemon = _daemon(clock, sim, traj, tmp_path)
        assert daemon.config.opencr.port == str(tmp_path / "ttyOpenCR")
        _start(daemon)
        loop = _loop(daemon, clock)
        loop.run(duration=1.0)
        assert daemon.link_up and np.any(sim.device.wheel_goals != 0.0)
        sim.unplug()
        loop.run(duration=1.0)
        assert not daemon.link_up and "PortLostError" in (daemon.last_error or "")
        assert np.all(sim.device.wheel_goals == 0.0)  # heartbeat rule, the firmware kept running
        sim.replug()
        loop.run(duration=1.5)
        assert daemon.link_up and np.any(sim.device.wheel_goals != 0.0)
        _shutdown(daemon)
    finally:
        sim.close()
    events = [r.payload["event"] for r in read_telemetry(tmp_path / "daemon.mcap") if r.topic == "/mwor/event"]
    assert events == ["started", "link_lost", "link_restored", "stopped"]


def test_implausible_state_stops_the_wheels_without_a_crash(lockstep) -> None:
    clock, sim = lockstep
    daemon = _daemon(clock, sim, TrajectoryConfig(kind="line", duration=30.0, start_delay_s=0.0, speed=0.2))
    _start(daemon)
    loop = _loop(daemon, clock)
    loop.run(duration=1.0)
    assert sim.device.read_item("cmd_velocity_linear_x") > 0
    # A NaN orientation that passes the CRC (the board's IMU failed).
    sim.device.memory[96:100] = struct.pack("<f", math.nan)
    assert daemon.step() is True
    assert daemon.failures == 1 and "finite" in (daemon.last_error or "")
    assert sim.device.read_item("cmd_velocity_linear_x") == 0  # stopped, not a wrong command
    loop.run(duration=0.5)  # the next firmware tick refreshed the IMU: tracking goes on
    assert daemon.failures == 0 and daemon.link_up and sim.device.read_item("cmd_velocity_linear_x") > 0
    _shutdown(daemon)


def test_bad_config_is_a_clear_error_naming_key_and_file(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "mwor.toml"
    cfg.write_text('[control]\nrate_hz = 500\n[trajectroy]\nkind = "circle"\n')
    assert main(cfg, log_format="text") == 2
    err = capsys.readouterr().err
    assert "mwor.toml" in err and "control.rate_hz" in err and "trajectroy" in err and "trajectory" in err


def test_unknown_trajectory_parameter_is_a_config_error(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "mwor.toml"
    cfg.write_text('[trajectory]\nkind = "circle"\nside = 2.0\n')
    assert main(cfg, log_format="text") == 2
    assert "side" in capsys.readouterr().err


def test_example_config_loads() -> None:
    from onboard.runtime.config import load_config

    path = Path(__file__).resolve().parents[1] / "docs" / "examples" / "mwor.toml"
    config = load_config(path, MworConfig)
    assert config.control.rate_hz == 100.0 and config.trajectory.heading == "tangent"
    assert config.output.telemetry == path.parent / "mwor-telemetry.mcap"


def test_a_start_write_is_tried_again_after_a_lost_answer_and_gives_up_after_three() -> None:
    from drivers.opencr.errors import CommError, PortLostError
    from onboard.daemons.mwor import START_ATTEMPTS, MworConfig, MworDaemon

    daemon = MworDaemon(MworConfig())
    calls: list[int] = []

    def flaky() -> None:
        calls.append(1)
        if len(calls) == 1:
            raise CommError(-3001, "torque (id 200)")  # COMM_RX_TIMEOUT once

    daemon._start_write("torque on", flaky)
    assert len(calls) == 2

    def dead() -> None:
        calls.append(1)
        raise CommError(-3001, "torque (id 200)")

    calls.clear()
    with pytest.raises(CommError):
        daemon._start_write("torque on", dead)
    assert len(calls) == START_ATTEMPTS == 3

    def unplugged() -> None:
        calls.append(1)
        raise PortLostError("/dev/opencr: port lost")

    calls.clear()
    with pytest.raises(PortLostError):
        daemon._start_write("torque on", unplugged)
    assert len(calls) == 1  # a lost port is not a lost answer: no retry
