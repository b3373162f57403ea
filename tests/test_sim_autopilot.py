"""SimulatedAutopilot: PX4-compatible MAVLink 2 behaviour, message by message over a real pymavlink
UDP loopback pair, lock-step in SimClock time (the clock steps the point-mass vehicle)."""

from __future__ import annotations

import itertools
import math
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

import sim_backends.quad  # noqa: F401  (sets MAVLINK20=1 before pymavlink is imported)
from core.clock import SimClock
from sim_backends.quad.autopilot import (
    MODE_HOLD,
    MODE_LAND,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_TAKEOFF,
    AutopilotConfig,
    Px4Mode,
    SimulatedAutopilot,
)
from sim_backends.quad.params import (
    PARAM_TYPE_INT32,
    PARAM_TYPE_REAL32,
    PARAMS,
    ParamTable,
    decode_wire_value,
    encode_wire_value,
)
from sim_backends.quad.point_mass import PointMassConfig, PointMassVehicle, Setpoint

M: Any = mavutil.mavlink
DT = 0.01  # s, one lock-step
NAN = math.nan
WARMUP = AutopilotConfig().estimator_warmup_s
MASK_POSITION_YAW = 2552
MASK_VELOCITY_YAW = 2503
KEY = bytes(range(32))


class Rig:
    """Autopilot (``udpout``) and a ground-station side (``udpin`` on a free port) on loopback."""

    def __init__(self, config: AutopilotConfig | None = None, gcs_key: bytes | None = None) -> None:
        self.clock = SimClock()
        self.plant = PointMassVehicle()
        self.clock.add_listener(lambda t0, t1: self.plant.step(t1 - t0))
        self.gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        port = self.gcs.port.getsockname()[1]
        self.ap = SimulatedAutopilot(self.plant, f"udpout:127.0.0.1:{port}", config, clock=self.clock)
        if gcs_key is not None:
            self.gcs.setup_signing(gcs_key, sign_outgoing=True)
        self.inbox: list[tuple[float, Any]] = []
        self.tick()  # the first heartbeat: udpin learns the autopilot's address from it

    def close(self) -> None:
        self.ap.close()
        self.gcs.close()

    @property
    def now(self) -> float:
        return self.clock.now()

    def drain(self) -> None:
        while (msg := self.gcs.recv_msg()) is not None:
            if msg.get_type() != "BAD_DATA":
                self.inbox.append((self.now, msg))

    def tick(self) -> None:
        """One autopilot step at the current time (no time passes)."""
        self.ap.step()
        self.drain()

    def run(self, seconds: float, each: Callable[[Rig], None] | None = None) -> None:
        """Advance ``seconds`` in DT steps; ``each(rig)`` runs before every step (e.g. send setpoints)."""
        for _ in range(round(seconds / DT)):
            self.clock.advance(DT)
            if each is not None:
                each(self)
            self.tick()

    def of(self, kind: str, since: float = -1.0) -> list[Any]:
        return [m for t, m in self.inbox if m.get_type() == kind and t >= since]

    def times(self, kind: str, since: float = -1.0) -> list[float]:
        return [t for t, m in self.inbox if m.get_type() == kind and t >= since]

    def last(self, kind: str) -> Any:
        found = self.of(kind)
        assert found, f"no {kind} received"
        return found[-1]

    def command(self, command: int, *params: float, confirmation: int = 0, target: tuple[int, int] = (1, 1)) -> Any:
        """Send COMMAND_LONG (unused params NaN, as MAVSDK does); the ACK that came in the same step."""
        p = [*params, *([NAN] * (7 - len(params)))]
        mark = len(self.inbox)
        self.gcs.mav.command_long_send(target[0], target[1], command, confirmation, *p)
        self.tick()
        acks = [m for _, m in self.inbox[mark:] if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1, f"expected one COMMAND_ACK in the same poll, got {len(acks)}"
        assert acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == (255, 190)
        return acks[0]

    def send_setpoint(
        self,
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        mask: int = MASK_POSITION_YAW,
        frame: int = M.MAV_FRAME_LOCAL_NED,
    ) -> None:
        ms = int(self.now * 1e3)
        self.gcs.mav.set_position_target_local_ned_send(
            ms, 1, 1, frame, mask, *position, *velocity, 0.0, 0.0, 0.0, yaw, 0.0
        )

    def param_set(self, name: str, value: float, param_type: int) -> Any:
        mark = len(self.inbox)
        self.gcs.mav.param_set_send(1, 1, name.encode(), encode_wire_value(value, param_type), param_type)
        self.tick()
        echoes = [m for _, m in self.inbox[mark:] if m.get_type() == "PARAM_VALUE"]
        assert len(echoes) == 1
        return echoes[0]

    def ready(self) -> None:
        """Past the estimator warm-up: armable."""
        self.run(WARMUP + 0.1)

    def arm(self) -> None:
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED

    def take_off(self, seconds: float = 5.0) -> None:
        self.ready()
        self.arm()
        assert self.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
        self.run(seconds)
        assert self.ap.mode == MODE_HOLD

    def set_mode(self, mode: Px4Mode) -> Any:
        return self.command(M.MAV_CMD_DO_SET_MODE, 129, mode.main, mode.sub)

    def texts(self, since: float = -1.0) -> list[str]:
        return [m.text for m in self.of("STATUSTEXT", since)]


@pytest.fixture
def rig() -> Any:
    r = Rig()
    yield r
    r.close()


def hover_offboard(rig: Rig, target: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> Callable[[Rig], None]:
    """Take off, stream a position setpoint at 20 Hz, switch to OFFBOARD; returns the streamer."""
    rig.take_off()

    def stream(r: Rig) -> None:
        if round(r.now / DT) % 5 == 0:
            r.send_setpoint(target)

    rig.send_setpoint(target)
    rig.tick()
    assert rig.set_mode(MODE_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    rig.run(2.0, stream)
    return stream


# ----------------------------------------------------------------------------- telemetry
def test_heartbeat_contents_and_rate(rig: Rig) -> None:
    rig.run(5.0)
    beats = rig.of("HEARTBEAT")
    assert len(beats) == 6  # t = 0, 1, ..., 5 s
    for hb in beats:
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER
        assert hb.system_status == M.MAV_STATE_STANDBY and hb.mavlink_version == 3
        assert hb.get_header().incompat_flags == 0  # MAVLink 2, unsigned link
    times = rig.times("HEARTBEAT")
    assert all(abs(b - a - 1.0) <= DT / 2 for a, b in itertools.pairwise(times))
    rig.arm()
    rig.run(1.0)
    hb = rig.last("HEARTBEAT")
    assert hb.base_mode & 128 and hb.system_status == M.MAV_STATE_ACTIVE


def test_streams_present_unprompted(rig: Rig) -> None:
    rig.run(1.0)
    assert not rig.of("LOCAL_POSITION_NED")  # estimator warming up
    assert not rig.of("HOME_POSITION")
    early = rig.last("SYS_STATUS")
    assert not early.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    rig.run(3.0)
    since = WARMUP + 0.5
    expected_hz = {"ATTITUDE": 50, "LOCAL_POSITION_NED": 30, "SYS_STATUS": 2, "DISTANCE_SENSOR": 10}
    for kind, hz in expected_hz.items():
        n = len(rig.of(kind, since))
        assert abs(n - hz * (4.0 - since)) <= 1.5, (kind, n)
    assert 1 <= len(rig.of("EXTENDED_SYS_STATE", since)) <= 2  # 1 Hz default
    assert rig.of("HOME_POSITION")
    assert not rig.of("AUTOPILOT_VERSION") and not rig.of("COMMAND_ACK")
    sys_status = rig.last("SYS_STATUS")
    for bit in (M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL, M.MAV_SYS_STATUS_PREARM_CHECK,
                M.MAV_SYS_STATUS_SENSOR_LASER_POSITION):
        assert sys_status.onboard_control_sensors_present & bit
        assert sys_status.onboard_control_sensors_enabled & bit
        assert sys_status.onboard_control_sensors_health & bit
    assert sys_status.voltage_battery == 16200 and sys_status.battery_remaining == 100
    ds = rig.last("DISTANCE_SENSOR")
    assert ds.orientation == M.MAV_SENSOR_ROTATION_PITCH_270 and ds.current_distance == 0
    assert rig.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND
    lp = rig.last("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == (0.0, 0.0, 0.0)


def test_autopilot_version_and_home_on_request(rig: Rig) -> None:
    mark = len(rig.inbox)
    ack = rig.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    kinds = [m.get_type() for _, m in rig.inbox[mark:]]
    assert kinds.index("AUTOPILOT_VERSION") < kinds.index("COMMAND_ACK")
    version = rig.last("AUTOPILOT_VERSION")
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert version.flight_sw_version >> 24 == 1
    assert rig.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == M.MAV_RESULT_ACCEPTED
    assert len(rig.of("AUTOPILOT_VERSION")) == 2
    # Home is not set before the position is valid; MAVSDK asks again every 2 s.
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 242).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    rig.ready()
    n = len(rig.of("HOME_POSITION"))
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 242).result == M.MAV_RESULT_ACCEPTED
    assert len(rig.of("HOME_POSITION")) == n + 1
    home = rig.last("HOME_POSITION")
    assert home.latitude == round(47.397742e7) and home.altitude == 488_000 and home.z == 0.0
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 4242).result == M.MAV_RESULT_DENIED


def test_set_message_interval_changes_a_rate(rig: Rig) -> None:
    rig.ready()
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 100_000).result == M.MAV_RESULT_ACCEPTED  # 10 Hz
    t0 = rig.now
    rig.run(2.0)
    assert abs(len(rig.of("ATTITUDE", t0 + DT / 2)) - 20) <= 1
    assert rig.ap.stream_interval("ATTITUDE") == pytest.approx(0.1)
    mark = len(rig.inbox)
    assert rig.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 30).result == M.MAV_RESULT_ACCEPTED
    assert [m.interval_us for _, m in rig.inbox[mark:] if m.get_type() == "MESSAGE_INTERVAL"] == [100_000]
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1).result == M.MAV_RESULT_ACCEPTED  # off
    t1 = rig.now
    rig.run(1.0)
    assert not rig.of("ATTITUDE", t1 + DT / 2)
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0).result == M.MAV_RESULT_ACCEPTED  # default
    t2 = rig.now
    rig.run(1.0)
    assert abs(len(rig.of("ATTITUDE", t2 + DT / 2)) - 50) <= 1
    # MAVSDK sets EXTENDED_SYS_STATE to 1 Hz; 5 Hz here to see the change.
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 200_000).result == M.MAV_RESULT_ACCEPTED
    t3 = rig.now
    rig.run(1.0)
    assert abs(len(rig.of("EXTENDED_SYS_STATE", t3 + DT / 2)) - 5) <= 1
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100_000).result == M.MAV_RESULT_DENIED  # heartbeat
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, NAN).result == M.MAV_RESULT_DENIED
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1000).result == M.MAV_RESULT_DENIED


# ----------------------------------------------------------------------------- arming, takeoff, landing
def test_arming_denied_when_not_ready_and_accepted_when_ready(rig: Rig) -> None:
    rig.run(0.5)
    ack = rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_DENIED
    assert any("Arming denied" in t and "position" in t for t in rig.texts())
    assert not rig.ap.armed and not rig.last("HEARTBEAT").base_mode & 128
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, NAN).result == M.MAV_RESULT_DENIED  # never int(NaN)
    rig.ready()
    assert rig.last("SYS_STATUS").onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert rig.ap.armed and rig.ap.arm_log[-1].reason == "arm command"
    rig.run(1.0)
    assert rig.last("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED  # already armed
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED
    assert not rig.ap.armed
    # Position fault: refused again; forcing (param2 21196) skips the checks.
    rig.ap.position_fault = True
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_DENIED
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == M.MAV_RESULT_ACCEPTED
    assert rig.ap.armed and rig.ap.arm_log[-1].reason == "forced arm command"


def test_refusal_result_can_be_px4s_temporarily_rejected() -> None:
    r = Rig(AutopilotConfig(refusal_result=M.MAV_RESULT_TEMPORARILY_REJECTED))
    try:
        assert r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    finally:
        r.close()


def test_takeoff_with_nan_params_climbs_to_mis_takeoff_alt(rig: Rig) -> None:
    rig.ready()
    rig.arm()
    t0 = rig.now
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED  # all seven params NaN
    assert rig.ap.mode == MODE_TAKEOFF and rig.ap.landed_state == M.MAV_LANDED_STATE_TAKEOFF
    rig.run(1.0)
    assert rig.last("HEARTBEAT").custom_mode == MODE_TAKEOFF.custom_mode
    assert M.MAV_LANDED_STATE_TAKEOFF in {m.landed_state for m in rig.of("EXTENDED_SYS_STATE", t0)}
    rig.run(5.0)
    alt = rig.ap.params["MIS_TAKEOFF_ALT"]
    assert alt == 1.0
    state = rig.plant.state()
    assert state.height_above_floor == pytest.approx(alt, abs=0.05)
    assert rig.last("LOCAL_POSITION_NED").z == pytest.approx(-alt, abs=0.05)
    assert rig.last("DISTANCE_SENSOR").current_distance == pytest.approx(100 * alt, abs=5)
    assert rig.ap.mode == MODE_HOLD and rig.ap.mode_log[-1].reason == "takeoff complete"
    assert rig.last("HEARTBEAT").custom_mode == MODE_HOLD.custom_mode
    assert rig.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert max(-m.z for m in rig.of("LOCAL_POSITION_NED")) < alt + 0.1  # no overshoot to speak of
    assert not state.collision


def test_takeoff_altitude_follows_the_parameter_and_param7(rig: Rig) -> None:
    rig.ready()
    assert rig.param_set("MIS_TAKEOFF_ALT", 1.6, PARAM_TYPE_REAL32).param_value == pytest.approx(1.6)
    rig.arm()
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
    rig.run(6.0)
    assert rig.plant.state().height_above_floor == pytest.approx(1.6, abs=0.05)
    # param7 finite: an AMSL altitude (home 488 m) → 0.8 m above the floor.
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, 488.8).result == M.MAV_RESULT_ACCEPTED
    rig.run(6.0)
    assert rig.plant.state().height_above_floor == pytest.approx(1.6, abs=0.05)  # already above: stays
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, 400.0).result == M.MAV_RESULT_DENIED


def test_land_then_landed_then_auto_disarm(rig: Rig) -> None:
    rig.take_off()
    assert rig.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    assert rig.ap.mode == MODE_LAND
    touchdown: list[float] = []

    def watch(r: Rig) -> None:
        if not touchdown and r.plant.state().landed:
            touchdown.append(r.now)

    rig.run(6.0, watch)
    states = [m.landed_state for m in rig.of("EXTENDED_SYS_STATE")]
    assert M.MAV_LANDED_STATE_LANDING in states and states[-1] == M.MAV_LANDED_STATE_ON_GROUND
    assert touchdown and not rig.ap.armed
    disarm = rig.ap.arm_log[-1]
    assert disarm.reason == "auto-disarm: landed"
    assert disarm.time - touchdown[0] == pytest.approx(rig.ap.params["COM_DISARM_LAND"], abs=DT + 1e-6)
    assert not rig.last("HEARTBEAT").base_mode & 128
    assert not rig.plant.state().collision


def test_disarm_in_air_refused_unless_forced(rig: Rig) -> None:
    rig.take_off()
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_DENIED
    assert rig.ap.armed and any("Disarming denied" in t for t in rig.texts())
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == M.MAV_RESULT_ACCEPTED
    rig.run(2.0)
    state = rig.plant.state()
    assert state.landed and not rig.ap.armed  # fell from 1 m: a hard touchdown
    assert state.collision


def test_auto_disarm_when_not_taking_off(rig: Rig) -> None:
    rig.ready()
    assert rig.param_set("COM_DISARM_PRFLT", 3.0, PARAM_TYPE_REAL32).param_value == 3.0
    rig.arm()
    t_arm = rig.now
    rig.run(4.0)
    assert not rig.ap.armed and rig.ap.arm_log[-1].reason == "auto-disarm: no takeoff"
    assert rig.ap.arm_log[-1].time - t_arm == pytest.approx(3.0, abs=DT + 1e-6)


# ----------------------------------------------------------------------------- offboard
def test_offboard_refused_without_setpoint_and_accepted_with_one(rig: Rig) -> None:
    rig.ready()
    ack = rig.set_mode(MODE_OFFBOARD)
    assert ack.result == M.MAV_RESULT_DENIED and rig.ap.mode == MODE_HOLD
    assert any("OFFBOARD" in t for t in rig.texts())
    rig.send_setpoint((0.0, 0.0, 0.0))  # one setpoint, as MAVSDK's offboard.start() sends
    rig.tick()
    assert rig.ap.setpoints_accepted == 1
    assert rig.set_mode(MODE_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    assert rig.ap.mode == MODE_OFFBOARD
    rig.run(1.0)
    assert rig.last("HEARTBEAT").custom_mode == 6 << 16
    # A setpoint older than COM_OF_LOSS_T does not count.
    assert rig.set_mode(MODE_HOLD).result == M.MAV_RESULT_ACCEPTED
    rig.run(1.5)
    assert rig.set_mode(MODE_OFFBOARD).result == M.MAV_RESULT_DENIED


def test_offboard_during_takeoff(rig: Rig) -> None:
    rig.ready()
    rig.arm()
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
    rig.run(0.3)
    assert rig.ap.mode == MODE_TAKEOFF
    rig.send_setpoint((0.0, 0.0, -2.0))
    rig.tick()
    assert rig.set_mode(MODE_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    rig.run(5.0, lambda r: r.send_setpoint((0.0, 0.0, -2.0)) if round(r.now / DT) % 5 == 0 else None)
    assert rig.ap.mode == MODE_OFFBOARD
    assert rig.plant.state().height_above_floor == pytest.approx(2.0, abs=0.05)


def test_offboard_position_and_velocity_setpoints_followed(rig: Rig) -> None:
    target = (2.0, 1.0, -1.5)
    hover_offboard(rig, target)

    def stream(r: Rig) -> None:
        if round(r.now / DT) % 5 == 0:
            r.send_setpoint(target, yaw=0.5)

    rig.run(6.0, stream)
    lp = rig.last("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx(target, abs=0.05)
    assert rig.last("ATTITUDE").yaw == pytest.approx(0.5, abs=0.02)
    assert rig.last("DISTANCE_SENSOR").current_distance == pytest.approx(150, abs=5)
    # Velocity + yaw (type_mask 2503): 0.5 m/s north.
    x0 = rig.plant.state().position[0]

    def velocity(r: Rig) -> None:
        if round(r.now / DT) % 5 == 0:
            r.send_setpoint(velocity=(0.5, 0.0, 0.0), yaw=0.5, mask=MASK_VELOCITY_YAW)

    rig.run(3.0, velocity)
    state = rig.plant.state()
    assert state.velocity[0] == pytest.approx(0.5, abs=0.02)
    assert state.position[0] - x0 == pytest.approx(0.5 * 3.0, abs=0.25)
    assert rig.last("LOCAL_POSITION_NED").vx == pytest.approx(0.5, abs=0.02)
    # Velocities above MPC_XY_VEL_MAX are limited.
    rig.run(3.0, lambda r: r.send_setpoint(velocity=(9.0, 0.0, 0.0), mask=MASK_VELOCITY_YAW))
    assert rig.plant.state().velocity[0] == pytest.approx(rig.ap.params["MPC_XY_VEL_MAX"], abs=0.02)


def test_bad_setpoints_are_refused(rig: Rig) -> None:
    rig.ready()
    rig.send_setpoint((NAN, 0.0, -1.0))  # a used field that is NaN
    rig.send_setpoint((0.0, 0.0, -1.0), frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    rig.send_setpoint(mask=0b0000_1111_1111_1111 & ~0b111000000)  # acceleration only
    rig.tick()
    assert rig.ap.setpoints_refused == 3 and rig.ap.setpoints_accepted == 0
    assert rig.ap.last_setpoint_time is None


@pytest.mark.parametrize(
    ("action", "loss_timeout", "mode"),
    [(0, 1.0, MODE_POSCTL), (4, 0.5, MODE_LAND)],
    ids=["hold", "land"],
)
def test_setpoint_stream_loss_failsafe(rig: Rig, action: int, loss_timeout: float, mode: Px4Mode) -> None:
    echo = rig.param_set("COM_OBL_RC_ACT", action, PARAM_TYPE_INT32)
    assert echo.param_type == PARAM_TYPE_INT32 and decode_wire_value(echo.param_value, PARAM_TYPE_INT32) == action
    assert rig.param_set("COM_OF_LOSS_T", loss_timeout, PARAM_TYPE_REAL32).param_value == loss_timeout
    hover_offboard(rig)
    assert rig.ap.failsafe_time is None
    held = rig.plant.state().position
    t_stop = rig.now
    rig.run(0.5 + loss_timeout)  # the stream stops
    assert rig.ap.failsafe_time is not None
    record = rig.ap.failsafe_log[-1]
    assert record.last_setpoint_time is not None and record.last_setpoint_time <= t_stop
    latency = record.time - record.last_setpoint_time
    assert loss_timeout < latency <= loss_timeout + DT + 1e-6  # ± one step
    assert record.action == action and record.mode == mode and rig.ap.mode == mode
    assert rig.ap.mode_log[-1].reason == "failsafe: offboard lost"
    assert any("Failsafe" in t and "offboard" in t for t in rig.texts(record.time))
    rig.run(1.0)
    beats = rig.of("HEARTBEAT", record.time)
    assert beats and all(hb.custom_mode == mode.custom_mode for hb in beats)
    assert all(hb.system_status == M.MAV_STATE_CRITICAL for hb in beats)  # armed, in a failsafe
    rig.run(3.0)
    state = rig.plant.state()
    if mode == MODE_POSCTL:
        assert state.position == pytest.approx(held, abs=0.05) and rig.ap.armed
    else:
        assert state.landed and not rig.ap.armed  # landed, then auto-disarmed
        assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_DENIED
        assert any("failsafe" in t for t in rig.texts(rig.now))
        assert rig.set_mode(MODE_HOLD).result == M.MAV_RESULT_ACCEPTED  # selecting a mode clears it
        assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def test_dead_link_stops_everything_and_the_vehicle_fails_safe(rig: Rig) -> None:
    hover_offboard(rig)
    rig.ap.responsive = False
    mark = len(rig.inbox)
    rig.gcs.mav.command_long_send(1, 1, M.MAV_CMD_NAV_LAND, 0, *([NAN] * 7))
    rig.run(2.0, lambda r: r.send_setpoint((0.0, 0.0, -1.0)))
    assert len(rig.inbox) == mark  # nothing came back
    assert rig.ap.dropped_unresponsive > 0 and M.MAV_CMD_NAV_LAND not in {r.command for r in rig.ap.command_log}
    assert rig.ap.mode == MODE_POSCTL and rig.ap.failsafe_time is not None  # its own failsafe acted
    rig.ap.responsive = True
    rig.run(1.1)
    assert rig.of("HEARTBEAT", rig.now - 1.1)


def test_run_loop_in_simulated_and_in_wall_time(rig: Rig) -> None:
    stop = threading.Event()
    rig.clock.add_listener(lambda _t0, t1: stop.set() if t1 >= 1.015 else None)
    rig.ap.run(stop, period=0.01, step_plant=False)  # SimClock: sleeping advances the time at once
    rig.drain()
    assert rig.now == pytest.approx(1.02) and len(rig.of("HEARTBEAT")) == 2  # t = 0 and 1 s
    # Wall time, on a thread of its own (the autopilot's owner), stepping the plant itself.
    plant = PointMassVehicle()
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    ap = SimulatedAutopilot(plant, f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}")
    stop = threading.Event()
    thread = threading.Thread(target=ap.run, args=(stop, 0.01), daemon=True)
    thread.start()
    try:
        assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0) is not None
        t0 = time.monotonic()
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, *([NAN] * 6))
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert time.monotonic() - t0 < 0.5  # MAVSDK resends after 0.5 s
    finally:
        stop.set()
        thread.join(timeout=2.0)
        ap.close()
        gcs.close()
    assert not thread.is_alive() and plant.time > 0.0


# ----------------------------------------------------------------------------- parameters
def test_param_list_read_set_round_trip(rig: Rig) -> None:
    rig.gcs.mav.param_request_list_send(1, 1)
    rig.tick()
    values = rig.of("PARAM_VALUE")
    assert len(values) == len(PARAMS) and {v.param_count for v in values} == {len(PARAMS)}
    assert [v.param_index for v in values] == list(range(len(PARAMS)))
    assert [v.param_id for v in values] == sorted(s.name for s in PARAMS)
    by_name = {v.param_id: v for v in values}
    assert by_name["MIS_TAKEOFF_ALT"].param_type == PARAM_TYPE_REAL32 and by_name["MIS_TAKEOFF_ALT"].param_value == 1.0
    assert by_name["COM_OF_LOSS_T"].param_value == 1.0
    obl = by_name["COM_OBL_RC_ACT"]
    assert obl.param_type == PARAM_TYPE_INT32 and decode_wire_value(obl.param_value, PARAM_TYPE_INT32) == 0

    def read(name: str = "", index: int = -1) -> Any:
        mark = len(rig.inbox)
        rig.gcs.mav.param_request_read_send(1, 1, name.encode(), index)
        rig.tick()
        got = [m for _, m in rig.inbox[mark:] if m.get_type() == "PARAM_VALUE"]
        return got[0] if got else None

    idx = by_name["MIS_TAKEOFF_ALT"].param_index
    assert read("MIS_TAKEOFF_ALT").param_index == idx and read(index=idx).param_id == "MIS_TAKEOFF_ALT"
    assert read("NO_SUCH_PARAM") is None and read(index=len(PARAMS)) is None
    # Set and read back.
    echo = rig.param_set("MIS_TAKEOFF_ALT", 1.5, PARAM_TYPE_REAL32)
    assert (echo.param_id, echo.param_value, echo.param_index) == ("MIS_TAKEOFF_ALT", 1.5, idx)
    assert read("MIS_TAKEOFF_ALT").param_value == 1.5 and rig.ap.params["MIS_TAKEOFF_ALT"] == 1.5
    echo = rig.param_set("COM_OBL_RC_ACT", 4, PARAM_TYPE_INT32)  # bytewise, as PX4
    assert decode_wire_value(echo.param_value, PARAM_TYPE_INT32) == 4 and rig.ap.params["COM_OBL_RC_ACT"] == 4
    # Refused: wrong type, unsupported action, out of range, NaN → the unchanged value is echoed.
    assert rig.param_set("MIS_TAKEOFF_ALT", 2, PARAM_TYPE_INT32).param_value == 1.5
    assert decode_wire_value(rig.param_set("COM_OBL_RC_ACT", 3, PARAM_TYPE_INT32).param_value, PARAM_TYPE_INT32) == 4
    assert rig.param_set("COM_OF_LOSS_T", 100.0, PARAM_TYPE_REAL32).param_value == 1.0
    assert rig.param_set("COM_OF_LOSS_T", NAN, PARAM_TYPE_REAL32).param_value == 1.0
    assert [r.accepted for r in rig.ap.param_log] == [True, True, False, False, False, False]
    assert any("refused" in t for t in rig.texts())
    mark = len(rig.inbox)
    rig.gcs.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, PARAM_TYPE_REAL32)
    rig.tick()
    assert not [m for _, m in rig.inbox[mark:] if m.get_type() == "PARAM_VALUE"]
    assert rig.ap.param_errors >= 6


def test_param_wire_encoding_and_table() -> None:
    assert encode_wire_value(4, PARAM_TYPE_INT32) == struct.unpack("<f", struct.pack("<i", 4))[0]
    for value in (0, 4, -1, 7, 123456):
        assert decode_wire_value(encode_wire_value(value, PARAM_TYPE_INT32), PARAM_TYPE_INT32) == value
    assert decode_wire_value(encode_wire_value(0.7, PARAM_TYPE_REAL32), PARAM_TYPE_REAL32) == pytest.approx(0.7)
    assert math.isnan(decode_wire_value(1e300, PARAM_TYPE_INT32))
    table = ParamTable({"MIS_TAKEOFF_ALT": 1.2})
    assert table["MIS_TAKEOFF_ALT"] == 1.2 and "COM_OF_LOSS_T" in table and len(table) == len(PARAMS)
    with pytest.raises(ValueError, match="unknown parameter"):
        ParamTable({"NOPE": 1.0})
    with pytest.raises(ValueError, match="not supported"):
        ParamTable({"COM_OBL_RC_ACT": 2})


# ----------------------------------------------------------------------------- command handling
def test_unsupported_command_answers_unsupported(rig: Rig) -> None:
    for command in (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_REPOSITION, 31000):
        assert rig.command(command).result == M.MAV_RESULT_UNSUPPORTED
    assert rig.ap.unsupported_commands == 3
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 0, 4, 3).result == M.MAV_RESULT_DENIED  # not a custom mode
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 1, 2, 0).result == M.MAV_RESULT_DENIED  # ALTCTL: not flown here
    # For another system: no answer at all.
    mark = len(rig.inbox)
    rig.gcs.mav.command_long_send(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([NAN] * 6))
    rig.tick()
    assert not [m for _, m in rig.inbox[mark:] if m.get_type() == "COMMAND_ACK"]
    assert rig.ap.commands_not_for_us == 1
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 148, target=(0, 0)).result == M.MAV_RESULT_ACCEPTED  # broadcast


def test_duplicate_command_is_acked_again_not_executed_again(rig: Rig) -> None:
    rig.run(0.3)
    first = rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert first.result == M.MAV_RESULT_DENIED
    texts = len(rig.texts())
    rig.run(0.5)  # MAVSDK resends after 0.5 s with confirmation + 1
    again = rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)
    assert again.result == M.MAV_RESULT_DENIED and len(rig.texts()) == texts
    assert rig.ap.duplicate_commands == 1 and rig.ap.command_log[-1].duplicate
    rig.ready()
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED  # a new request
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1).result == M.MAV_RESULT_ACCEPTED
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=2).result == M.MAV_RESULT_ACCEPTED
    assert rig.ap.duplicate_commands == 3 and len(rig.ap.arm_log) == 1
    assert [r.duplicate for r in rig.ap.command_log] == [False, True, False, True, True]


def test_command_int_and_set_mode_message(rig: Rig) -> None:
    rig.ready()
    mark = len(rig.inbox)
    rig.gcs.mav.command_int_send(1, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0, 1, 3, 0, NAN, 2**31 - 1, 2**31 - 1, NAN)
    rig.tick()
    acks = [m for _, m in rig.inbox[mark:] if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [M.MAV_RESULT_ACCEPTED] and rig.ap.mode == MODE_POSCTL
    assert rig.ap.command_log[-1].message == "COMMAND_INT" and math.isnan(rig.ap.command_log[-1].params[4])
    rig.gcs.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_HOLD.custom_mode)
    rig.tick()
    assert rig.ap.mode == MODE_HOLD and rig.ap.command_log[-1].message == "SET_MODE"
    assert [(r.mode, r.reason) for r in rig.ap.mode_log] == [(MODE_POSCTL, "DO_SET_MODE"), (MODE_HOLD, "SET_MODE")]


# ----------------------------------------------------------------------------- signing
def test_signing_refuses_unsigned_commands_and_accepts_signed_ones() -> None:
    r = Rig(AutopilotConfig(signing_key=KEY), gcs_key=KEY)
    try:
        r.ready()
        hb = r.last("HEARTBEAT")
        assert hb.get_signed() and hb.get_header().incompat_flags & M.MAVLINK_IFLAG_SIGNED
        # Unsigned: a command and a setpoint get no action and no answer, and are counted.
        r.gcs.mav.signing.sign_outgoing = False
        mark = len(r.inbox)
        r.gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([NAN] * 6))
        r.send_setpoint((0.0, 0.0, -1.0))
        r.gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        r.tick()
        assert not r.ap.armed and not [m for _, m in r.inbox[mark:] if m.get_type() == "COMMAND_ACK"]
        assert r.ap.refused_unsigned == 2
        assert r.ap.refused_by_type == {"COMMAND_LONG": 1, "SET_POSITION_TARGET_LOCAL_NED": 1}
        assert not r.ap.command_log and r.ap.setpoints_accepted == 0
        assert (255, 190) in r.ap.peer_heartbeats  # an unsigned heartbeat is accepted
        # Signed with another key: refused as well.
        r.gcs.mav.signing.sign_outgoing = True
        r.gcs.mav.signing.secret_key = bytes(32)
        r.gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *([NAN] * 6))
        r.tick()
        assert r.ap.refused_unsigned == 3 and not r.ap.armed
        # Signed with the key: it works.
        r.gcs.mav.signing.secret_key = KEY
        ack = r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == M.MAV_RESULT_ACCEPTED and ack.get_signed()
        assert r.ap.armed and r.ap.command_log[-1].signed
    finally:
        r.close()


# ----------------------------------------------------------------------------- robustness
def _assert_did_nothing(ap: SimulatedAutopilot, params_before: dict[str, float]) -> None:
    assert ap.handler_errors == 0, ap.last_error
    assert not ap.armed and ap.mode == MODE_HOLD
    assert not ap.command_log and not ap.mode_log and not ap.arm_log and not ap.param_log
    assert ap.setpoints_accepted == 0 and ap.params.as_dict() == params_before


_garbage = st.one_of(
    st.binary(max_size=600),
    st.binary(min_size=1, max_size=300).map(lambda b: b"\xfd" + b),  # MAVLink 2 start marker
    st.binary(min_size=1, max_size=300).map(lambda b: b"\xfe" + b),  # MAVLink 1 start marker
)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_random_bytes_never_crash_or_act(key: bytes | None) -> None:
    r = Rig(AutopilotConfig(signing_key=key))
    try:
        r.ready()
        params_before = r.ap.params.as_dict()

        @settings(max_examples=250, deadline=None, derandomize=True, database=None)
        @given(data=_garbage)
        def feed(data: bytes) -> None:
            r.ap.handle_bytes(data)
            _assert_did_nothing(r.ap, params_before)

        feed()

        @settings(max_examples=40, deadline=None, derandomize=True, database=None)
        @given(data=_garbage)
        def datagram(data: bytes) -> None:  # the same through the socket
            r.gcs.write(data)
            r.run(DT)
            _assert_did_nothing(r.ap, params_before)

        datagram()
        assert r.ap.bad_data > 0  # the garbage did reach the parser
    finally:
        r.close()


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_COMMANDS = [400, 22, 21, 176, 511, 510, 512, 520, 410, 20, 0, 65535]


def _frames(encoder: Any) -> Any:
    long = st.builds(
        lambda ts, tc, cmd, conf, p: M.MAVLink_command_long_message(ts, tc, cmd, conf, *p).pack(encoder),
        st.sampled_from([0, 1, 2]), st.sampled_from([0, 1, 5]), st.sampled_from(_COMMANDS),
        st.integers(0, 255), st.lists(_f32, min_size=7, max_size=7),
    )
    cint = st.builds(
        lambda cmd, frame, p, x, y, z: M.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, *p, x, y, z).pack(encoder),
        st.sampled_from(_COMMANDS), st.integers(0, 255), st.lists(_f32, min_size=4, max_size=4),
        st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1), _f32,
    )
    target = st.builds(
        lambda frame, mask, v: M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *v).pack(encoder),
        st.sampled_from([1, 7, 8, 9, 0, 255]), st.integers(0, 65535), st.lists(_f32, min_size=11, max_size=11),
    )
    names = st.sampled_from([s.name for s in PARAMS] + ["", "X" * 16, "MIS_TAKEOFF_AL"])
    pset = st.builds(
        lambda n, v, t: M.MAVLink_param_set_message(1, 1, n.encode(), v, t).pack(encoder),
        names, _f32, st.integers(0, 255),
    )
    pread = st.builds(
        lambda n, i: M.MAVLink_param_request_read_message(1, 1, n.encode(), i).pack(encoder),
        names, st.integers(-(2**15), 2**15 - 1),
    )
    mode = st.builds(
        lambda b, c: M.MAVLink_set_mode_message(1, b, c).pack(encoder), st.integers(0, 255), st.integers(0, 2**32 - 1)
    )
    return st.one_of(long, cint, target, pset, pread, mode)


def test_well_formed_messages_with_wild_values_never_crash() -> None:
    r = Rig()
    encoder = M.MAVLink(None, 255, 190)
    try:
        r.ready()

        @settings(max_examples=400, deadline=None, derandomize=True, database=None)
        @given(frame=_frames(encoder))
        def feed(frame: bytes) -> None:
            acks, logged = r.ap.sent["COMMAND_ACK"], len(r.ap.command_log)
            r.ap.handle_bytes(frame)
            assert r.ap.handler_errors == 0, r.ap.last_error
            # Every command handled got exactly one ACK (SET_MODE has none).
            new = list(r.ap.command_log)[logged:]
            assert r.ap.sent["COMMAND_ACK"] - acks == sum(1 for rec in new if rec.message != "SET_MODE")
            r.run(DT)
            s = r.plant.state()
            assert all(math.isfinite(v) for v in (*s.position, *s.velocity, *s.attitude, *s.angular_velocity))

        feed()
        assert r.ap.handler_errors == 0 and r.ap.receive_errors == 0
    finally:
        r.close()


# ----------------------------------------------------------------------------- configuration, plant
def test_config_validation() -> None:
    with pytest.raises(ValueError, match="32 bytes"):
        AutopilotConfig(signing_key=b"short")
    with pytest.raises(ValueError, match="unknown stream"):
        AutopilotConfig(stream_rates_hz={"GPS_RAW_INT": 5.0})
    with pytest.raises(ValueError, match="MIS_TAKEOFF_ALT"):
        AutopilotConfig(params={"MIS_TAKEOFF_ALT": -1.0})
    with pytest.raises(ValueError, match="system_id"):
        AutopilotConfig(system_id=0)
    cfg = AutopilotConfig(stream_rates_hz={"ATTITUDE": 0.0}, params={"COM_OF_LOSS_T": 0.5})
    assert cfg.stream_rates_hz["ATTITUDE"] == 0.0
    assert Px4Mode.from_custom_mode(MODE_LAND.custom_mode) == MODE_LAND and MODE_LAND.name == "AUTO.LAND"
    assert MODE_OFFBOARD.custom_mode == 6 << 16 and MODE_TAKEOFF.custom_mode == (4 << 16) | (2 << 24)


def test_point_mass_limits_floor_and_free_fall() -> None:
    cfg = PointMassConfig(max_speed_xy=1.0, max_accel=2.0)
    v = PointMassVehicle(cfg)
    v.set_setpoint(Setpoint.hold((5.0, 0.0, -1.0)))
    v.step(1.0)
    assert v.state().landed  # disarmed: stays on the floor
    v.set_armed(True)
    peak_speed, peak_accel, last = 0.0, 0.0, 0.0
    for _ in range(400):
        v.step(0.02)
        s = v.state()
        speed = math.hypot(s.velocity[0], s.velocity[1])
        peak_speed = max(peak_speed, speed)
        peak_accel = max(peak_accel, abs(speed - last) / 0.02)
        last = speed
    s = v.state()
    assert s.position == pytest.approx((5.0, 0.0, -1.0), abs=0.02) and not s.landed
    assert peak_speed <= 1.0 + 1e-9 and peak_accel <= 2.0 + 1e-6
    v.land(0.5)
    v.step(4.0)
    assert v.state().landed and not v.state().collision
    v.set_setpoint(Setpoint.hold((0.0, 0.0, -2.0)))
    v.step(6.0)
    v.set_armed(False)
    v.step(2.0)
    s = v.state()
    assert s.landed and s.collision and s.position[2] == 0.0
    with pytest.raises(ValueError, match="needs a position or a velocity"):
        Setpoint(position=(NAN, 0.0, 0.0))
