"""The mwor daemon's whole lifecycle (``run``) in simulated time against the simulated OpenCR over a
real pty: health states, realtime between configuration and activation, exit codes, safe on a lost
link, the wheels stopped at every end."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.clock import SimClock
from onboard.daemons.mwor import (
    MworConfig,
    MworDaemon,
    OpenCRLinkConfig,
    OutputConfig,
    SafetyConfig,
    TrajectoryConfig,
)
from onboard.runtime import lifecycle
from onboard.runtime.health import HEALTH_STATES
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from onboard.runtime.telemetry import read_telemetry
from sim_backends.mwor_sim import LockstepMworSimulator


@pytest.fixture
def lockstep() -> Iterator[tuple[SimClock, LockstepMworSimulator]]:
    clock = SimClock()
    sim = LockstepMworSimulator(clock).start()
    try:
        yield clock, sim
    finally:
        sim.close()


class FakeRealtime:
    """Stands in for ``apply_realtime`` (the tests run as root: no SCHED_FIFO for pytest); each call
    is recorded with what ``probe`` (set by a test) says about the daemon at that moment."""

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []
        self.probe: Callable[[], dict[str, Any]] = dict

    def __call__(self, cfg: RealtimeConfig) -> RealtimeStatus:
        self.calls.append({"policy": cfg.policy, **self.probe()})
        return RealtimeStatus("other", 0, False, "SCHED_FIFO refused: EPERM (test)")


@pytest.fixture
def realtime(monkeypatch: pytest.MonkeyPatch) -> FakeRealtime:
    fake = FakeRealtime()
    monkeypatch.setattr(lifecycle, "apply_realtime", fake)
    return fake


def _states(docs: list[dict]) -> list[str]:
    out: list[str] = []
    for d in docs:
        if not out or out[-1] != d["state"]:
            out.append(d["state"])
    return out


def _config(tmp_path: Path, port: str, duration: float = 2.0, **opencr: Any) -> MworConfig:
    return MworConfig(
        opencr=OpenCRLinkConfig(port=port, **opencr),
        trajectory=TrajectoryConfig(kind="line", duration=duration, start_delay_s=0.2, speed=0.2),
        safety=SafetyConfig(when_done="exit"),
        output=OutputConfig(telemetry=tmp_path / "out" / "daemon.mcap", health=tmp_path / "out" / "health.json"),
    )


def _at(clock: SimClock, t: float, action: Callable[[], None]) -> None:
    """Run ``action`` once when the simulated time first reaches ``t`` (s)."""
    done = False

    def listener(_t_old: float, t_new: float) -> None:
        nonlocal done
        if not done and t_new >= t:
            done = True
            action()

    clock.add_listener(listener)


def _events(tmp_path: Path) -> list[str]:
    return [r.payload["event"] for r in read_telemetry(tmp_path / "out" / "daemon.mcap") if r.topic == "/mwor/event"]


def test_mission_runs_through_every_state_and_exits_zero(lockstep, tmp_path: Path, published: list[dict],
                                                         realtime: FakeRealtime) -> None:
    clock, sim = lockstep
    daemon = MworDaemon(_config(tmp_path, sim.serial_path), clock=clock)
    # The realtime policy comes after the board was identified and before the first WRITE (torque,
    # velocity, heartbeat) reached it.
    realtime.probe = lambda: {"identified": daemon.identity is not None, "writes": len(sim.device.command_log)}
    assert daemon.run() == 0
    assert realtime.calls == [{"policy": "fifo", "identified": True, "writes": 0}]
    assert _states(published) == ["configuring", "inactive", "active", "deactivating", "finalized"]
    assert set(_states(published)) <= set(HEALTH_STATES)
    final = json.loads((tmp_path / "out" / "health.json").read_text())
    assert final["state"] == "finalized" and final["link"] == "up" and final["link_losses"] == 0
    assert final["state_reads"] > 100 and final["commands_sent"] == final["state_reads"]
    assert final["driver_cycle_p50_ms"] > 0 and final["estimated_rms_error_m"] < 0.02
    assert final["realtime"]["fallback_reason"].startswith("SCHED_FIFO refused")
    assert final["loop"]["rate_hz"] == pytest.approx(50.0) and final["loop"]["overruns"] == 0
    assert sim.device.read_item("cmd_velocity_linear_x") == 0  # the last command is a stop
    assert _events(tmp_path) == ["started", "stopped"]
    recs = list(read_telemetry(tmp_path / "out" / "daemon.mcap"))
    assert [r.payload["state"] for r in recs if r.topic == "/mwor/lifecycle"] == \
        ["inactive", "active", "deactivating", "finalized"]
    loop = [r.payload for r in recs if r.topic == "/mwor/loop"]
    assert len(loop) == 1 and loop[0]["ticks"] >= 2.2 * 50


def test_lost_link_is_safe_then_active_again(lockstep, tmp_path: Path, published: list[dict],
                                             realtime: FakeRealtime) -> None:
    clock, sim = lockstep
    daemon = MworDaemon(_config(tmp_path, sim.serial_path, duration=4.0), clock=clock)
    t0 = clock.now()

    def hang() -> None:
        sim.device.responsive = False

    def answer() -> None:
        sim.device.responsive = True

    _at(clock, t0 + 1.0, hang)
    _at(clock, t0 + 2.0, answer)
    assert daemon.run() == 0
    assert _states(published) == ["configuring", "inactive", "active", "safe", "active", "deactivating",
                                  "finalized"]
    safe = next(d for d in published if d["state"] == "safe")
    assert safe["link"] == "lost" and "link lost" in safe["safe_reason"]
    stale = [g for g in sim.device.goal_log if g.reason == "heartbeat_stale"]
    assert stale and stale[0].time - (t0 + 1.0) <= 0.52  # the firmware's heartbeat rule stopped the wheels
    final = published[-1]
    assert final["state"] == "finalized" and final["link_losses"] == 1 and "safe_reason" not in final
    assert _events(tmp_path) == ["started", "link_lost", "link_restored", "stopped"]


def test_a_burst_of_corrupt_packets_costs_a_control_period_not_the_reconnect_period(
        lockstep, tmp_path: Path, published: list[dict], realtime: FakeRealtime) -> None:
    """Three corrupted answers in a row on a live line: the link counts as lost (safe, wheels
    stopped), and the first reopen comes at the next step, so tracking resumes within a few
    periods instead of after ``reconnect_period_s`` (0.5 s)."""
    from drivers.opencr.errors import CommError

    clock, sim = lockstep
    daemon = MworDaemon(_config(tmp_path, sim.serial_path, duration=3.0), clock=clock)
    t0 = clock.now()
    times: dict[str, float] = {}

    def corrupt_three() -> None:
        real = daemon.client.read_state
        left = [3]

        def read_state() -> Any:
            if left[0]:
                left[0] -= 1
                raise CommError(-3002, "read_state (id 200)")
            daemon.client.read_state = real  # type: ignore[method-assign]
            return real()

        daemon.client.read_state = read_state  # type: ignore[method-assign]

    def watch(_t_old: float, t_new: float) -> None:
        if not daemon.link_up and "lost" not in times:
            times["lost"] = t_new
        if "lost" in times and daemon.link_up and "restored" not in times:
            times["restored"] = t_new

    _at(clock, t0 + 1.0, corrupt_three)
    clock.add_listener(watch)
    assert daemon.run() == 0
    assert daemon.link_losses == 1 and _events(tmp_path) == ["started", "link_lost", "link_restored", "stopped"]
    assert times["restored"] - times["lost"] <= 3 * 0.02 + 1e-6  # within three 50 Hz periods


def test_unplugged_port_is_lost_at_once(tmp_path: Path, published: list[dict],
                                        realtime: FakeRealtime) -> None:
    # A port that is gone (LinkLostError) is not retried max_consecutive_failures times.
    clock = SimClock()
    sim = LockstepMworSimulator(clock, link=tmp_path / "ttyOpenCR").start()
    try:
        config = _config(tmp_path, sim.serial_path, duration=3.0)
        config = replace(config, safety=replace(config.safety, max_consecutive_failures=50))
        daemon = MworDaemon(config, clock=clock)
        t0 = clock.now()
        _at(clock, t0 + 1.0, sim.unplug)
        _at(clock, t0 + 1.1, lambda: pytest.fail("unplug not declared a lost link") if daemon.link_up else None)
        _at(clock, t0 + 1.5, sim.replug)
        assert daemon.run() == 0
    finally:
        sim.close()
    assert daemon.link_losses == 1 and "PortLostError" in next(
        d["safe_reason"] for d in published if d["state"] == "safe")
    assert _states(published)[-4:] == ["safe", "active", "deactivating", "finalized"]


def test_absent_board_exits_3_in_fault_without_activation(tmp_path: Path, published: list[dict],
                                                          realtime: FakeRealtime) -> None:
    clock = SimClock()
    daemon = MworDaemon(_config(tmp_path, str(tmp_path / "ttyNone"), startup_timeout_s=1.0), clock=clock)
    assert daemon.run() == 3
    assert clock.now() >= 1.0  # it waited for the board
    assert realtime.calls == []  # never activated
    assert _states(published) == ["configuring", "fault"]
    final = published[-1]
    assert "PortLostError" in final["last_error"] and final["state_reads"] == 0
    assert _events(tmp_path) == ["stopped"]


def test_stop_while_waiting_for_the_board_exits_zero(tmp_path: Path, published: list[dict],
                                                     realtime: FakeRealtime) -> None:
    clock = SimClock()
    daemon = MworDaemon(_config(tmp_path, str(tmp_path / "ttyNone"), startup_timeout_s=10.0), clock=clock)
    _at(clock, 0.5, daemon.request_stop)
    assert daemon.run() == 0
    assert clock.now() < 1.0 and realtime.calls == []
    assert _states(published) == ["configuring", "inactive", "finalized"]


def test_error_in_the_control_step_stops_the_wheels_and_exits_1(lockstep, tmp_path: Path, published: list[dict],
                                                                realtime: FakeRealtime,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    clock, sim = lockstep
    daemon = MworDaemon(_config(tmp_path, sim.serial_path, duration=10.0), clock=clock)
    original = daemon._command

    def command(now: float, pose: np.ndarray) -> Any:
        if now >= 1.5:
            raise RuntimeError("control law broke")
        return original(now, pose)

    monkeypatch.setattr(daemon, "_command", command)
    assert daemon.run() == 1
    assert _states(published) == ["configuring", "inactive", "active", "fault"]
    assert "control law broke" in published[-1]["last_error"]
    assert sim.device.read_item("cmd_velocity_linear_x") == 0  # stopped on the way out
    assert _events(tmp_path) == ["started", "stopped"]


def test_outputs_that_cannot_be_written_exit_2_before_touching_the_board(lockstep, tmp_path: Path,
                                                                        realtime: FakeRealtime) -> None:
    clock, sim = lockstep
    (tmp_path / "file").write_text("")
    config = replace(_config(tmp_path, sim.serial_path),
                     output=OutputConfig(telemetry=tmp_path / "file" / "daemon.mcap", health=tmp_path / "health.json"))
    assert MworDaemon(config, clock=clock).run() == 2
    assert sim.endpoint.rx_bytes == 0
    assert json.loads((tmp_path / "health.json").read_text())["state"] == "fault"
