"""The quad daemon's mission against the simulated autopilot (point-mass vehicle) over UDP loopback."""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil

import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from drivers.mavlink.client import MavlinkClient, MavlinkConfig
from hil.process import free_udp_port
from onboard.control.quad_commands import QuadCommandConfig
from onboard.daemons.quad import FlightConfig, LinkConfig, OutputConfig, QuadConfig, QuadMission, run
from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.telemetry import read_telemetry
from sim_backends.quad import AutopilotConfig, PointMassVehicle, SimulatedAutopilot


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


def _config(port: int, tmp_path: Path, script: tuple[str, ...]) -> QuadConfig:
    return QuadConfig(
        link=LinkConfig(connection=f"udpin:127.0.0.1:{port}", autopilot_timeout_s=5.0, position_timeout_s=5.0,
                        command_timeout_s=0.3),
        flight=FlightConfig(script=script, settle_s=0.3),
        commands=QuadCommandConfig(speed_mps=1.5, yaw_rate_dps=90.0, height_m=1.0, stop_s=0.3),
        output=OutputConfig(tlog=tmp_path / "flight.tlog", telemetry=tmp_path / "quad.mcap",
                            health=tmp_path / "health.json"))


def test_square_mission_lands_and_logs(autopilot, tmp_path: Path) -> None:
    pilot, vehicle, port = autopilot
    code = run(_config(port, tmp_path, ("forward", "right", "turn_left", "stop", "left")))
    assert code == 0
    state = vehicle.state()
    assert state.landed and not pilot.armed
    health = json.loads((tmp_path / "health.json").read_text())
    assert health["state"] == "finalized" and health["commands_done"] == 5
    assert health["position_error_max_m"] < 0.1 and health["height_error_max_m"] < 0.1
    assert health["setpoint_rate_hz"] > 20.0
    tlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    kinds = set()
    while (message := tlog.recv_match()) is not None:
        kinds.add(message.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK"} <= kinds


def test_abort_in_flight_lands(autopilot, tmp_path: Path) -> None:
    pilot, vehicle, port = autopilot
    config = _config(port, tmp_path, ("forward", "forward", "forward"))
    client = MavlinkClient(MavlinkConfig(connection=config.link.connection, command_timeout_s=0.3)).open()
    mission = QuadMission(config, client)
    try:
        worker = threading.Thread(target=_run_quietly, args=(mission,), daemon=True)
        worker.start()
        client.wait_for(lambda: mission.phase.startswith("command 1"), 20.0, "first command")
        mission.abort()
        worker.join(10.0)
        assert mission.make_safe() == "landed"
        assert vehicle.state().landed and not pilot.armed
        assert len(mission.results) == 0
    finally:
        client.close()


def _run_quietly(mission: QuadMission) -> None:
    with contextlib.suppress(Exception):  # the abort surfaces as an exception in the mission thread
        mission.run()


def test_no_autopilot_exits_3(tmp_path: Path) -> None:
    config = _config(free_udp_port(), tmp_path, ("stop",))
    config = QuadConfig(link=LinkConfig(connection=config.link.connection, autopilot_timeout_s=0.5),
                        flight=config.flight, commands=config.commands, output=OutputConfig())
    assert run(config) == 3


def test_unknown_command_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="backflip"):
        config_from_dict({"flight": {"script": ["forward", "backflip"]}}, QuadConfig)


def _silence_when(pilot: SimulatedAutopilot, health: Path, phase: str, seconds: float) -> threading.Thread:
    """Make the autopilot's link dead both ways for ``seconds`` once the daemon reports ``phase``."""
    def silence() -> None:
        import time

        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError):
                if json.loads(health.read_text()).get("phase", "").startswith(phase):
                    break
            time.sleep(0.02)
        pilot.responsive = False
        time.sleep(seconds)
        pilot.responsive = True

    thread = threading.Thread(target=silence, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize(("phase", "seconds"), [
    ("taking off", 2.0), pytest.param("command 1", 2.0, marks=pytest.mark.slow), ("command 1", 4.0)])
def test_a_lost_link_in_flight_ends_the_mission_landed_exit_5(autopilot, tmp_path: Path, phase: str,
                                                               seconds: float) -> None:
    """In the takeoff or in offboard flight, shorter or longer than the 3 s link timeout: the daemon
    stops its stream, waits for the link, commands the landing and exits 5, landed and disarmed."""
    pilot, vehicle, port = autopilot
    config = _config(port, tmp_path, ("forward", "forward", "forward"))
    thread = _silence_when(pilot, tmp_path / "health.json", phase, seconds)
    assert run(config) == 5
    thread.join(1.0)
    assert vehicle.state().landed and not pilot.armed
    # a land command, or a disarm when the link came back with the vehicle still on the ground
    safe = [r for r in pilot.command_log if r.command == 21 or (r.command == 400 and r.params[0] == 0.0)]
    assert safe, [(r.command, r.params[0]) for r in pilot.command_log]
    health = json.loads((tmp_path / "health.json").read_text())
    assert health["state"] == "finalized" and health["realtime"]["policy"] in ("fifo", "other")
    assert health["control_lost"] and health["phase"] == "landed"
    states = [r.payload["state"] for r in read_telemetry(tmp_path / "quad.mcap") if r.topic == "/quad/lifecycle"]
    assert states == ["inactive", "active", "safe", "deactivating", "finalized"]  # safe while control was lost


def test_takeoff_that_never_reaches_its_height_exits_7_landed(autopilot, tmp_path: Path) -> None:
    pilot, vehicle, port = autopilot
    vehicle.hold_in_place(vehicle.state().position)
    config = _config(port, tmp_path, ("stop",))
    config = QuadConfig(link=config.link, flight=FlightConfig(script=("stop",), takeoff_timeout_s=2.0),
                        commands=config.commands, output=config.output)
    assert run(config) == 7
    assert vehicle.state().landed and not pilot.armed
