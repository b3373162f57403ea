"""The sphere daemon on the one lifecycle (``onboard.runtime.lifecycle``), in lock step.

The whole scaffold (``SphereDaemon.run``) drives the daemon against ``LockstepSphereSimulator``
on a SimClock: the health states and their order, ``[realtime]`` between configure and activate,
the exit codes (0 at the path's end, 3 after a fault, 0 for a stop while waiting for the IMU), the
"safe" state of ``on_fault = "hold"``; and the output timing: each tick sends the setpoints the
previous tick computed before it computes.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from core.clock import SimClock
from drivers.canmotor.protocol import AxisState
from onboard.daemons.sphere import (
    CanLinkConfig,
    ImuConfig,
    SafetyConfig,
    SphereConfig,
    SphereDaemon,
    SphereOutputConfig,
    TrajectoryConfig,
    open_client,
)
from onboard.runtime import lifecycle
from onboard.runtime.config import dump_config, load_config
from onboard.runtime.daemon import OutputConfig as BaseOutputConfig
from onboard.runtime.loop import FixedRateLoop
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from onboard.runtime.telemetry import read_telemetry
from sim_backends.sphere_sim import LockstepSphereSimulator, SphereSimConfig


@pytest.fixture
def fake_realtime(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """``apply_realtime`` recorded instead of applied (the test process keeps its scheduling)."""
    calls: list[str] = []

    def fake(cfg: RealtimeConfig) -> RealtimeStatus:
        calls.append(f"{cfg.policy}/{cfg.priority}")
        return RealtimeStatus(policy="other", priority=0, memory_locked=False, fallback_reason="test")

    monkeypatch.setattr(lifecycle, "apply_realtime", fake)
    return calls


@contextmanager
def scaffolded(tmp_path: Path, **changes: Any) -> Iterator[tuple[SimClock, LockstepSphereSimulator, SphereDaemon]]:
    """The daemon as ``run()`` drives it, on the lock-step simulator's virtual bus."""
    clock = SimClock()
    sim = LockstepSphereSimulator(clock, SphereSimConfig.for_run())
    try:
        config = SphereConfig(can=CanLinkConfig(interface="virtual", channel=sim.channel),
                              trajectory=TrajectoryConfig(kind="line", length=1.0),
                              output=SphereOutputConfig(telemetry=tmp_path / "daemon.mcap",
                                                        health=tmp_path / "health.json"))
        config = replace(config, **changes)
        client, receiver = open_client(config, clock, background=False)
        yield clock, sim, SphereDaemon(config, client, receiver, clock)
    finally:
        sim.close()


def _states(tmp_path: Path) -> list[str]:
    """The state changes in the telemetry log (opened in "configuring", so from "inactive" on)."""
    return [r.payload["state"] for r in read_telemetry(tmp_path / "daemon.mcap") if r.topic == "/sphere/lifecycle"]


def _health(tmp_path: Path) -> dict[str, Any]:
    return json.loads((tmp_path / "health.json").read_text())


def _at(clock: SimClock, t: float, action: Callable[[], None]) -> None:
    """Call ``action`` once when the sim clock passes ``t`` (s)."""
    done = []

    def listener(_old: float, new: float) -> None:
        if new >= t and not done:
            done.append(True)
            action()

    clock.add_listener(listener)


def test_output_config_is_the_shared_one() -> None:
    assert issubclass(SphereOutputConfig, BaseOutputConfig)
    from onboard.daemons.sphere import OutputConfig

    assert OutputConfig is SphereOutputConfig  # the name the harness builds the configuration with


def test_run_to_the_path_end_walks_the_lifecycle(tmp_path: Path, fake_realtime: list[str]) -> None:
    with scaffolded(tmp_path, safety=SafetyConfig(when_done="exit")) as (_clock, sim, daemon):
        assert daemon.run() == 0
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
    assert fake_realtime == ["fifo/50"]
    assert _states(tmp_path) == ["inactive", "active", "deactivating", "finalized"]
    health = _health(tmp_path)
    assert health["state"] == "finalized" and health["phase"] == "done, axes idle" and "fault" not in health
    assert health["loop"]["ticks"] > 100 and health["path_progress_m"] > 0.95
    topics = {r.topic for r in read_telemetry(tmp_path / "daemon.mcap")}
    assert {"/sphere/state", "/sphere/cmd", "/sphere/loop", "/sphere/summary", "/sphere/event"} <= topics


def test_realtime_comes_after_the_link_and_before_the_bring_up(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    order: list[str] = []
    with scaffolded(tmp_path, safety=SafetyConfig(when_done="exit")) as (_clock, _sim, daemon):
        configure, start = daemon.on_configure, daemon.start

        def fake(cfg: RealtimeConfig) -> RealtimeStatus:
            order.append("realtime")
            return RealtimeStatus(policy="other", priority=0, memory_locked=False)

        monkeypatch.setattr(lifecycle, "apply_realtime", fake)
        monkeypatch.setattr(daemon, "on_configure", lambda: (order.append("configure"), configure())[-1])
        monkeypatch.setattr(daemon, "start", lambda: (order.append("start"), start())[-1])
        assert daemon.run() == 0
    assert order == ["configure", "realtime", "start"]


def test_a_fault_in_the_loop_exits_3_with_health_fault(tmp_path: Path, fake_realtime: list[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    with scaffolded(tmp_path, trajectory=TrajectoryConfig(kind="line", length=5.0)) as (clock, sim, daemon):
        _at(clock, 2.0, lambda: monkeypatch.setattr(sim, "_publish_imu", lambda t: None))
        assert daemon.run() == 3
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
        assert 2.0 < clock.now() < 2.0 + daemon.config.imu.max_age_s + 0.1
    assert _states(tmp_path) == ["inactive", "active", "fault"]
    health = _health(tmp_path)
    assert health["state"] == "fault" and health["last_error"].startswith("IMU silent")
    assert health["phase"] == "fault: axes idle"


def test_a_fault_with_hold_goes_safe_and_stays_up(tmp_path: Path, fake_realtime: list[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    with scaffolded(tmp_path, trajectory=TrajectoryConfig(kind="line", length=5.0),
                    safety=SafetyConfig(on_fault="hold")) as (clock, sim, daemon):
        _at(clock, 2.0, lambda: monkeypatch.setattr(sim, "_publish_imu", lambda t: None))
        _at(clock, 3.0, daemon.request_stop)  # as SIGTERM does
        assert daemon.run() == 0
        assert clock.now() == pytest.approx(3.0, abs=0.02)
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
    assert _states(tmp_path) == ["inactive", "active", "safe", "deactivating", "finalized"]
    assert _health(tmp_path)["fault"].startswith("IMU silent")


def test_stop_while_waiting_for_the_imu_is_a_clean_stop(tmp_path: Path, fake_realtime: list[str],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    with scaffolded(tmp_path, imu=ImuConfig(startup_timeout_s=5.0)) as (clock, sim, daemon):
        monkeypatch.setattr(sim, "_publish_imu", lambda t: None)
        _at(clock, 0.5, daemon.request_stop)
        assert daemon.run() == 0
        assert clock.now() < 1.0
    assert _states(tmp_path)[-1] == "finalized"


def test_absent_imu_exits_3(tmp_path: Path, fake_realtime: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    with scaffolded(tmp_path, imu=ImuConfig(startup_timeout_s=0.3)) as (_clock, sim, daemon):
        monkeypatch.setattr(sim, "_publish_imu", lambda t: None)
        assert daemon.run() == 3
    health = _health(tmp_path)
    assert health["state"] == "fault" and "no usable IMU reading" in health["last_error"]


def test_frames_leave_at_the_tick_start_with_the_previous_ticks_setpoints(tmp_path: Path) -> None:
    """Per tick: Set_Input_Vel first (the setpoints stored by the tick before), then the compute
    and the new setpoints; so the send time does not depend on the compute time."""
    with scaffolded(tmp_path, trajectory=TrajectoryConfig(kind="line", length=3.0)) as (clock, _sim, daemon):
        daemon.start()
        client, events = daemon.client, []
        send, set_velocity, command = client.send_velocities, client.set_velocity, daemon.controller.command

        def sending(now: float | None = None, hold_off_s: float = 0.0) -> int:
            events.append(("send", clock.now(), tuple(client.status(n).setpoint for n in (0, 1))))
            return send(now, hold_off_s)

        def setting(node: int, rev_s: float, torque_ff: float = 0.0) -> bool:
            events.append(("set", node, rev_s))
            return set_velocity(node, rev_s, torque_ff)

        def computing(*args: Any, **kwargs: Any) -> Any:
            events.append(("compute",))
            return command(*args, **kwargs)

        client.send_velocities, client.set_velocity = sending, setting  # type: ignore[method-assign]
        daemon.controller.command = computing  # type: ignore[method-assign]
        loop = FixedRateLoop(daemon.config.control.rate_hz, clock, daemon.control_step)
        daemon.loop = loop
        loop.run(3.0)
        client.send_velocities, client.set_velocity = send, set_velocity  # type: ignore[method-assign]
        daemon.shutdown()
    ticks = [i for i, e in enumerate(events) if e[0] == "send"]
    assert len(ticks) == 300
    previous: tuple[float, ...] | None = None
    moving = 0
    for a, b in zip(ticks, [*ticks[1:], len(events)], strict=True):
        tick = events[a:b]
        assert [e[0] for e in tick] == ["send", "compute", "set", "set"], tick
        if previous is not None:
            assert tick[0][2] == previous  # the frame carries what the previous tick computed
        previous = (tick[2][2], tick[3][2])
        moving += abs(previous[0]) > 0.1
        assert tick[0][1] == pytest.approx(loop.stats.period * ticks.index(a) + events[ticks[0]][1], abs=1e-9)
    assert moving > 100


def test_the_configuration_round_trips(tmp_path: Path) -> None:
    config = SphereConfig(output=SphereOutputConfig(telemetry=tmp_path / "t.mcap", bus_stats_period_s=2.0))
    (tmp_path / "sphere.toml").write_text(dump_config(config))
    assert load_config(tmp_path / "sphere.toml", SphereConfig) == config
