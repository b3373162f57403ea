"""The quad daemon on the one lifecycle: health states at each transition, [realtime] applied to the
link's threads before the mission, a signal that lands, and the exit codes of a failed start."""

from __future__ import annotations

import itertools
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from hil.process import free_udp_port
from onboard.control.quad_commands import QuadCommandConfig
from onboard.daemons import quad
from onboard.daemons.quad import FlightConfig, LinkConfig, QuadConfig, QuadDaemon, QuadOutputConfig, run
from onboard.runtime import lifecycle
from onboard.runtime.health import HEALTH_STATES
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from onboard.runtime.telemetry import read_telemetry
from sim_backends.quad import AutopilotConfig, PointMassVehicle, SimulatedAutopilot

#: Scheduling left as it is (the test process is not a daemon).
NO_REALTIME = RealtimeConfig(policy="other", lock_memory=False)


@pytest.fixture
def autopilot() -> Iterator[tuple[SimulatedAutopilot, PointMassVehicle, int]]:
    port = free_udp_port()
    vehicle = PointMassVehicle()
    pilot = SimulatedAutopilot(vehicle, f"udpout:127.0.0.1:{port}", AutopilotConfig(estimator_warmup_s=0.2))
    stop = threading.Event()
    thread = threading.Thread(target=pilot.run, args=(stop,), kwargs={"period": 0.01}, daemon=True)
    thread.start()
    yield pilot, vehicle, port
    stop.set()
    thread.join(2.0)
    pilot.close()


def _states(docs: list[dict]) -> list[str]:
    out: list[str] = []
    for d in docs:
        if not out or out[-1] != d["state"]:
            out.append(d["state"])
    return out


def _config(port: int, tmp_path: Path, script: tuple[str, ...] = ("stop",), **link: object) -> QuadConfig:
    return QuadConfig(
        link=LinkConfig(**{"connection": f"udpin:127.0.0.1:{port}", "autopilot_timeout_s": 5.0,  # type: ignore[arg-type]
                           "position_timeout_s": 5.0, "command_timeout_s": 0.3, **link}),
        flight=FlightConfig(script=script, settle_s=0.3),
        commands=QuadCommandConfig(speed_mps=1.5, yaw_rate_dps=90.0, height_m=1.0, stop_s=0.3),
        output=QuadOutputConfig(tlog=tmp_path / "tlog" / "flight.tlog", telemetry=tmp_path / "quad.mcap",
                                health=tmp_path / "health.json"),
        realtime=NO_REALTIME)


def test_mission_goes_through_the_lifecycle_with_realtime_on_the_link_threads(
        autopilot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, published: list[dict]) -> None:
    pilot, vehicle, port = autopilot
    seen: dict[str, object] = {}
    daemon = QuadDaemon(_config(port, tmp_path))

    def fake(cfg: RealtimeConfig) -> RealtimeStatus:
        seen["threads"] = {t.name for t in threading.enumerate()}
        seen["phase"] = daemon.mission.phase if daemon.mission is not None else None
        seen["commands"] = len(pilot.command_log)
        return RealtimeStatus("other", 0, False, "SCHED_FIFO refused: EPERM (test)")

    monkeypatch.setattr(lifecycle, "apply_realtime", fake)
    assert daemon.run() == 0
    assert vehicle.state().landed and not pilot.armed
    # the link's threads (the setpoint stream's among them) run when the policy is applied, the mission not yet
    assert {"mavlink-rx", "mavlink-tx"} <= seen["threads"]  # type: ignore[operator]
    assert seen["phase"] == "starting" and seen["commands"] == 0
    assert _states(published) == ["configuring", "inactive", "active", "deactivating", "finalized"]
    assert set(_states(published)) <= set(HEALTH_STATES)
    first_active = next(d for d in published if d["state"] == "active" and d.get("phase") != "starting")
    assert first_active["phase"] == "waiting for the autopilot"  # the harness starts its scenario here
    phases = [d.get("phase") for d in published if d["state"] == "active"]
    assert "taking off" in phases and "command 1/1: stop" in phases and phases[-1] == "landed"
    final = json.loads((tmp_path / "health.json").read_text())
    assert final["state"] == "finalized" and final["commands_done"] == 1 and "last_error" not in final
    assert final["realtime"]["fallback_reason"].startswith("SCHED_FIFO refused")
    assert final["setpoint_rate_hz"] > 20.0 and "control_lost" not in final
    records = list(read_telemetry(tmp_path / "quad.mcap"))
    assert [r.payload["state"] for r in records if r.topic == "/quad/lifecycle"] == \
        ["inactive", "active", "deactivating", "finalized"]
    assert any(r.topic == "/quad/summary" for r in records)
    assert (tmp_path / "tlog" / "flight.tlog").stat().st_size > 0


def test_the_mission_pings_the_watchdog_from_inside_its_phases(autopilot, tmp_path: Path,
                                                               published: list[dict]) -> None:
    """The unit's 3 s watchdog holds only if no phase (the autopilot wait, the takeoff, a command's
    settle, the landing) goes long without a ping: the longest gap while active stays near the
    0.25 s sleep slice, far below the phases themselves (seconds)."""
    pilot, vehicle, port = autopilot
    daemon = QuadDaemon(_config(port, tmp_path, ("forward",)))
    pings: list[tuple[float, str]] = []

    def alive() -> None:
        pings.append((time.monotonic(), daemon.mission.phase if daemon.mission is not None else ""))

    daemon.watchdog_alive = alive  # type: ignore[method-assign]
    t0 = time.monotonic()
    assert daemon.run() == 0
    assert vehicle.state().landed and not pilot.armed
    active = [t for t, phase in pings if phase not in ("", "starting")]
    assert active[-1] - active[0] > 2.0  # the mission took seconds: the gaps below are inside phases
    gaps = [b - a for a, b in itertools.pairwise(active)]
    assert max(gaps) < 0.6, (max(gaps), time.monotonic() - t0)
    assert {"taking off", "command 1/1: forward", "landed"} <= {phase for _, phase in pings}


def test_sigterm_in_flight_lands_and_exits_0(autopilot, tmp_path: Path) -> None:
    pilot, vehicle, port = autopilot
    config = _config(port, tmp_path, ("forward", "forward", "forward"))
    health = tmp_path / "health.json"

    def terminate_in_flight() -> None:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            try:
                if json.loads(health.read_text()).get("phase", "").startswith("command 1"):
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGTERM)

    previous = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=terminate_in_flight, daemon=True)
    thread.start()
    assert run(config) == 0
    thread.join(1.0)
    assert signal.getsignal(signal.SIGTERM) is previous
    assert vehicle.state().landed and not pilot.armed
    assert any(r.command == 21 for r in pilot.command_log)  # the daemon's land command
    final = json.loads(health.read_text())
    assert final["state"] == "finalized" and final["phase"] == "landed" and final["commands_done"] == 0


def test_takeoff_that_never_reaches_its_height_is_a_fault_exit_7_landed(autopilot, tmp_path: Path) -> None:
    pilot, vehicle, port = autopilot
    vehicle.hold_in_place(vehicle.state().position)
    base = _config(port, tmp_path)
    config = QuadConfig(link=base.link, flight=FlightConfig(script=("stop",), takeoff_timeout_s=2.0),
                        commands=base.commands, output=base.output, realtime=NO_REALTIME)
    assert run(config) == quad.EXIT_TAKEOFF_FAILED
    assert vehicle.state().landed and not pilot.armed
    final = json.loads((tmp_path / "health.json").read_text())
    assert final["state"] == "fault" and "TakeoffFailedError" in final["last_error"] and final["phase"] == "landed"


def test_a_connection_that_cannot_be_opened_exits_3_fault(tmp_path: Path) -> None:
    config = _config(free_udp_port(), tmp_path)
    config = QuadConfig(link=LinkConfig(connection=str(tmp_path / "no-such-tty") + ",57600"),
                        flight=config.flight, commands=config.commands, output=config.output, realtime=NO_REALTIME)
    assert run(config) == quad.EXIT_NO_AUTOPILOT
    final = json.loads((tmp_path / "health.json").read_text())
    assert final["state"] == "fault" and "ConnectionLostError" in final["last_error"]


def test_no_autopilot_is_a_fault_exit_3(tmp_path: Path, published: list[dict]) -> None:
    config = _config(free_udp_port(), tmp_path, autopilot_timeout_s=0.5)
    assert run(config) == quad.EXIT_NO_AUTOPILOT
    assert _states(published) == ["configuring", "inactive", "active", "fault"]
    final = json.loads((tmp_path / "health.json").read_text())
    assert "AutopilotNotFoundError" in final["last_error"] and final["phase"] == "waiting for the autopilot"


def test_a_refused_signing_key_exits_2(tmp_path: Path) -> None:
    config = _config(free_udp_port(), tmp_path, signing_key_file=str(tmp_path / "missing.key"))
    assert run(config) == quad.EXIT_OUTPUTS
    final = json.loads((tmp_path / "health.json").read_text())
    assert final["state"] == "fault" and "SigningKeyError" in final["last_error"]


def test_main_reads_the_toml_config(tmp_path: Path) -> None:
    from onboard.runtime.config import dump_config

    path = tmp_path / "quad.toml"
    config = _config(free_udp_port(), tmp_path, autopilot_timeout_s=0.3)
    path.write_text(dump_config(config))
    assert quad.main(path, log_format="text") == quad.EXIT_NO_AUTOPILOT
    (tmp_path / "bad.toml").write_text("[link]\nsetpoint_hz = 5.0\n")
    assert quad.main(tmp_path / "bad.toml", log_format="text") == quad.EXIT_OUTPUTS
