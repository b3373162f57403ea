"""The companion MAVLink driver against the simulated PX4-style autopilot over UDP loopback (real time)."""

from __future__ import annotations

import dataclasses
import math
import os
import random
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from drivers.mavlink.client import (
    TYPE_MASK_POSITION_YAW,
    MavlinkClient,
    MavlinkConfig,
    Setpoint,
    param_from_wire,
    param_to_wire,
)
from drivers.mavlink.errors import (
    AutopilotNotFoundError,
    CommandDeniedError,
    CommandTimeoutError,
    CommandUnsupportedError,
    SigningKeyError,
)
from drivers.mavlink.px4 import Px4Mode, mode_from_custom
from drivers.mavlink.signing import load_signing_key, write_signing_key
from hil.process import free_udp_port
from sim_backends.quad import AutopilotConfig, PointMassVehicle, SimulatedAutopilot

KEY = bytes(range(32))




@dataclass
class Rig:
    autopilot: SimulatedAutopilot
    vehicle: PointMassVehicle
    client: MavlinkClient


@pytest.fixture
def rig_factory() -> Iterator:
    started: list[tuple[threading.Event, threading.Thread, SimulatedAutopilot, MavlinkClient]] = []

    def make(autopilot_key: bytes | None = None, client_key_file: str | None = None, **params: float) -> Rig:
        port = free_udp_port()
        client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{port}", command_timeout_s=0.3,
                                             command_retries=3, signing_key_file=client_key_file)).open()
        vehicle = PointMassVehicle()
        autopilot = SimulatedAutopilot(vehicle, f"udpout:127.0.0.1:{port}", AutopilotConfig(
            estimator_warmup_s=0.2, signing_key=autopilot_key, params=params))
        stop = threading.Event()
        thread = threading.Thread(target=autopilot.run, args=(stop,), kwargs={"period": 0.01}, daemon=True)
        thread.start()
        started.append((stop, thread, autopilot, client))
        return Rig(autopilot, vehicle, client)

    yield make
    for stop, thread, autopilot, client in started:
        client.close()
        stop.set()
        thread.join(2.0)
        autopilot.close()


def _ready(rig: Rig) -> None:
    rig.client.wait_for_autopilot(5.0)
    rig.client.wait_for_position(5.0)


def test_modes_round_trip() -> None:
    for mode in Px4Mode:
        assert mode_from_custom(mode.custom_mode) is mode
    assert Px4Mode.OFFBOARD.custom_mode == 6 << 16
    assert Px4Mode.AUTO_LAND.custom_mode == 4 << 16 | 6 << 24


def test_integer_parameters_travel_bytewise() -> None:
    wire = param_to_wire(4, 6)  # MAV_PARAM_TYPE_INT32
    assert wire != 4.0 and param_from_wire(wire, 6) == 4.0
    assert param_from_wire(2.5, 9) == 2.5
    with pytest.raises(ValueError):
        param_to_wire(1.5, 6)


def test_connect_arm_takeoff_offboard_land(rig_factory) -> None:
    rig = rig_factory()
    _ready(rig)
    client = rig.client
    assert client.snapshot()["local_position"]["age_s"] < 0.5
    client.arm()
    client.wait_for(client.armed, 2.0, "armed")
    client.takeoff()
    client.wait_for(lambda: rig.vehicle.state().height_above_floor > 0.9, 10.0, "takeoff height")
    here = client.telemetry("LOCAL_POSITION_NED").value
    client.start_offboard(Setpoint(position=(here.x + 1.0, here.y, here.z), yaw=0.0))
    assert client.mode() is Px4Mode.OFFBOARD
    client.wait_for(lambda: abs(rig.vehicle.state().position[0] - (here.x + 1.0)) < 0.05, 10.0, "offboard x")
    stats = client.setpoint_rate_stats()
    assert stats["rate_hz"] > 20.0
    client.land()
    client.wait_for(lambda: client.landed_state() == 1, 15.0, "landed")
    client.wait_for(lambda: not client.armed(), 5.0, "auto-disarm")
    assert client.stats.command_round_trips and max(client.stats.command_round_trips) < 0.3


def test_arming_denied_with_the_reason(rig_factory) -> None:
    rig = rig_factory()
    rig.client.wait_for_autopilot(5.0)
    rig.autopilot.position_fault = True
    with pytest.raises(CommandDeniedError, match="COMPONENT_ARM_DISARM"):
        rig.client.arm()
    rig.client.wait_for(lambda: any("position" in text for _, _, text in rig.client.statustexts), 1.0,
                        "the STATUSTEXT saying why")


def test_offboard_refused_without_a_stream(rig_factory) -> None:
    rig = rig_factory()
    _ready(rig)
    with pytest.raises(CommandDeniedError, match="DO_SET_MODE"):
        rig.client.set_mode(Px4Mode.OFFBOARD)


def test_stream_loss_triggers_the_failsafe(rig_factory) -> None:
    rig = rig_factory(COM_OF_LOSS_T=0.5)
    _ready(rig)
    client = rig.client
    client.arm()
    client.takeoff()
    client.wait_for(lambda: rig.vehicle.state().height_above_floor > 0.9, 10.0, "takeoff height")
    here = client.telemetry("LOCAL_POSITION_NED").value
    client.start_offboard(Setpoint(position=(here.x, here.y, here.z), yaw=0.0, type_mask=TYPE_MASK_POSITION_YAW))
    client.stop_setpoint_stream()
    stopped = client.stats.setpoint_times[-1]
    client.wait_for(lambda: client.mode() is not Px4Mode.OFFBOARD, 3.0, "failsafe")
    assert rig.autopilot.failsafe_active
    latency = rig.autopilot.failsafe_time - rig.autopilot.last_setpoint_time
    assert 0.5 <= latency < 0.7
    assert time.monotonic() - stopped < 2.0


def test_parameters_real_and_integer(rig_factory) -> None:
    rig = rig_factory()
    rig.client.wait_for_autopilot(5.0)
    rig.client.set_param("MIS_TAKEOFF_ALT", 1.5)
    assert rig.client.get_param("MIS_TAKEOFF_ALT") == pytest.approx(1.5)
    rig.client.set_param("COM_OBL_RC_ACT", 4, param_type=6)
    assert rig.client.get_param("COM_OBL_RC_ACT") == 4.0


def test_unsupported_command(rig_factory) -> None:
    rig = rig_factory()
    rig.client.wait_for_autopilot(5.0)
    with pytest.raises(CommandUnsupportedError):
        rig.client.command_long(31010)  # MAV_CMD_USER_1


def test_dead_link_times_out_after_retries(rig_factory) -> None:
    rig = rig_factory()
    rig.client.wait_for_autopilot(5.0)
    rig.autopilot.responsive = False
    sent_before = rig.client.stats.commands_sent
    with pytest.raises(CommandTimeoutError, match="3 sends"):
        rig.client.arm()
    assert rig.client.stats.commands_sent - sent_before == 3
    rig.client.wait_for(lambda: not rig.client.link_alive(), 5.0, "link lost")


class _AcksLost(dict):
    """Every COMMAND_ACK lost on the way back (the commands themselves get through)."""

    def __setitem__(self, key: object, value: object) -> None:
        pass


def test_a_command_whose_ack_is_lost_is_accepted_from_its_effect(rig_factory) -> None:
    """On a lossy link the ACK is lost as often as the command: arm, mode and land count as accepted
    once the heartbeat shows their effect; a command with no visible effect still times out."""
    rig = rig_factory()
    _ready(rig)
    # 3 sends of 0.8 s: the 1 Hz heartbeat and EXTENDED_SYS_STATE show the effect within them
    rig.client.config = dataclasses.replace(rig.client.config, command_timeout_s=0.8)
    rig.client._acks = _AcksLost()
    rig.client.arm()
    assert rig.client.armed() and rig.client.stats.commands_confirmed_by_state == 1
    rig.client.takeoff()
    rig.client.wait_for(lambda: rig.client.landed_state() == 2, 10.0, "in the air")
    rig.client.land()
    assert (rig.client.mode() is Px4Mode.AUTO_LAND or rig.client.landed_state() == 4)
    assert rig.client.stats.commands_confirmed_by_state == 3
    sent = rig.client.stats.commands_sent
    with pytest.raises(CommandTimeoutError, match=r"3 sends of 0\.80 s"):
        rig.client.set_message_interval(33, 0.1)  # accepted by the autopilot, but nothing in the heartbeat shows it
    assert rig.client.stats.commands_sent - sent == 3


def test_no_autopilot() -> None:
    client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}")).open()
    try:
        with pytest.raises(AutopilotNotFoundError, match="no heartbeat"):
            client.wait_for_autopilot(0.5)
    finally:
        client.close()


def test_signed_link(rig_factory, tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    write_signing_key(key_file, KEY)
    rig = rig_factory(autopilot_key=KEY, client_key_file=str(key_file))
    _ready(rig)
    rig.client.arm()
    rig.client.wait_for(rig.client.armed, 2.0, "armed")
    assert rig.autopilot.refused_unsigned == 0


def test_unsigned_command_refused_on_a_signed_link(rig_factory) -> None:
    rig = rig_factory(autopilot_key=KEY)  # the client has no key
    rig.client.wait_for_autopilot(5.0)  # a client without the key still parses signed messages
    with pytest.raises(CommandTimeoutError):
        rig.client.arm()  # refused unsigned: no action, no ACK
    assert rig.autopilot.refused_unsigned > 0
    assert not rig.autopilot.armed


def test_signing_key_file_checks(tmp_path: Path) -> None:
    path = tmp_path / "k"
    write_signing_key(path, KEY)
    assert load_signing_key(path) == KEY
    os.chmod(path, 0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_signing_key(path)
    path.write_bytes(b"short")
    os.chmod(path, 0o600)
    with pytest.raises(SigningKeyError, match="32 bytes"):
        load_signing_key(path)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def test_config_and_setpoint_validation() -> None:
    with pytest.raises(ValueError, match="setpoint_hz"):
        MavlinkConfig(connection="udpin:127.0.0.1:14540", setpoint_hz=5.0)
    with pytest.raises(ValueError, match="finite"):
        Setpoint(position=(math.nan, 0.0, -1.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(min_size=0, max_size=96))
def test_signing_key_parser_rejects_garbage(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "fuzz.key"
    path.write_bytes(data)
    os.chmod(path, 0o600)
    try:
        key = load_signing_key(path)
    except SigningKeyError:
        return
    assert len(key) == 32


def test_garbage_datagrams_do_not_disturb_the_link(rig_factory) -> None:
    rig = rig_factory()
    _ready(rig)
    port = int(rig.client.config.connection.rsplit(":", 1)[1])
    rng = random.Random(7)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as noise:
        for _ in range(300):
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            if rng.random() < 0.3:
                payload = b"\xfd" + payload  # looks like the start of a MAVLink 2 frame
            noise.sendto(payload, ("127.0.0.1", port))
    rig.client.arm()  # still answered, and the telemetry stays fresh
    rig.client.wait_for(rig.client.armed, 2.0, "armed")
    rig.client.wait_for_position(2.0)
    assert rig.client.link_alive()


def test_a_spoofed_datagram_neither_redirects_the_setpoints_nor_gets_parsed(rig_factory) -> None:
    """udpin binds the peer of the autopilot's first heartbeat: a datagram from another port (a
    spoofed heartbeat of the autopilot's own ids) is refused and counted, and the setpoint stream
    keeps reaching the autopilot and only it."""
    from pymavlink.dialects.v20 import common as mavlink2

    rig = rig_factory()
    _ready(rig)
    peer = rig.client.peer
    assert peer is not None and peer[0] == "127.0.0.1"
    port = int(rig.client.config.connection.rsplit(":", 1)[1])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
        spoofer.bind(("127.0.0.1", 0))
        spoofer.settimeout(0.05)
        fake = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        beat = fake.heartbeat_encode(2, 12, 0, 0, 4).pack(fake)  # the autopilot's ids, from another port
        for _ in range(5):
            spoofer.sendto(beat, ("127.0.0.1", port))
        rig.client.set_setpoint(Setpoint(position=(0.0, 0.0, -1.0), yaw=0.0, type_mask=TYPE_MASK_POSITION_YAW))
        rig.client.start_setpoint_stream()
        before = rig.autopilot.setpoints_accepted
        time.sleep(0.5)
        received = 0
        with pytest.raises(TimeoutError):
            while True:
                spoofer.recv(2048)
                received += 1
    assert received == 0, "the daemon sent to the spoofer"
    assert rig.autopilot.setpoints_accepted - before >= 10, "the setpoints must still reach the autopilot"
    assert rig.client.datagrams_refused() >= 5
    assert rig.client.peer == peer
    assert rig.client.heartbeat_age() < 1.5 and rig.client.mode() is not None


def test_a_configured_peer_is_the_only_one_accepted(rig_factory) -> None:
    with pytest.raises(ValueError, match="peer must be HOST:PORT"):
        MavlinkConfig(connection="udpin:127.0.0.1:14540", peer="localhost")
    port = free_udp_port()
    client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{port}", peer="127.0.0.1:9")).open()
    try:
        autopilot = SimulatedAutopilot(PointMassVehicle(), f"udpout:127.0.0.1:{port}")
        for _ in range(3):
            autopilot.step()
            time.sleep(0.05)
        time.sleep(0.2)
        assert client.telemetry("HEARTBEAT") is None  # the autopilot is not the configured peer
        assert client.datagrams_refused() >= 1
        autopilot.close()
    finally:
        client.close()


def test_typed_telemetry_values(rig_factory) -> None:
    rig = rig_factory()
    _ready(rig)
    rig.client.wait_for(lambda: rig.client.battery() is not None, 3.0, "SYS_STATUS")
    position, attitude, battery = rig.client.position_velocity_ned(), rig.client.attitude(), rig.client.battery()
    assert position is not None and attitude is not None and battery is not None
    assert abs(position.down_m) < 0.05 and abs(position.north_mps) < 0.05
    assert math.isfinite(attitude.yaw_rad) and abs(attitude.roll_rad) < 0.01
    assert battery.voltage_v == pytest.approx(16.2, abs=0.01) and battery.remaining == pytest.approx(1.0)
    assert position.received <= time.monotonic()
