"""SimulatedMotorController(s): CANSimple 0.6 state machine, watchdog, RTR, cycles, limits, plant, fuzzing."""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.clock import SimClock, WallClock
from drivers.canmotor import protocol as p
from drivers.canmotor.protocol import AxisError, AxisState, ControlMode, DecodedFrame, InputMode, ProcedureResult
from sim_backends.canmotor import (
    ControllerConfig,
    FirstOrderPlant,
    FirstOrderPlantConfig,
    MotorPlant,
    SimulatedMotorController,
    SimulatedMotorControllers,
)

NODE = 1
DT = 0.001
WATCHDOG = AxisError.WATCHDOG_TIMER_EXPIRED


def _channel() -> str:
    return f"canmotor-test-{uuid.uuid4().hex}"


class Rig:
    """A controller on a virtual bus, a host bus on the same channel, and a SimClock (lock step)."""

    def __init__(self, config: ControllerConfig | None = None, nodes: tuple[int, ...] | None = None) -> None:
        self.clock = SimClock()
        channel = _channel()
        self.sim_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        config = config if config is not None else ControllerConfig(node_id=NODE)
        if nodes is None:
            self.ctl = SimulatedMotorController(config, bus=self.sim_bus, clock=self.clock)
            self.stepper: SimulatedMotorController | SimulatedMotorControllers = self.ctl
        else:
            self.group = SimulatedMotorControllers.create(self.sim_bus, nodes, config=config, clock=self.clock)
            self.stepper = self.group
        self.log: list[tuple[float, DecodedFrame]] = []
        self._us = 0  # the rig's time in whole µs, so that steps add up exactly

    def send(self, name: str, node: int = NODE, **signals: float) -> None:
        self.host.send(p.to_message(node, name, **signals))

    def run(self, seconds: float, dt: float = DT) -> list[tuple[float, DecodedFrame]]:
        """Advance the clock in steps of ``dt``; the (time, frame) of everything the host received."""
        got = []
        for _ in range(round(seconds / dt)):
            self._us += round(dt * 1e6)
            self.clock.sleep_until(self._us / 1e6)
            self.stepper.step()
            while (msg := self.host.recv(timeout=0.0)) is not None:
                got.append((self.clock.now(), p.from_message(msg)))
        self.log.extend(got)
        return got

    def stream(self, seconds: float, velocity: float, node: int = NODE, period: float = 0.01) -> list:
        """Host streams Set_Input_Vel every ``period`` s for ``seconds``."""
        got = []
        for _ in range(round(seconds / period)):
            self.send("Set_Input_Vel", node, Input_Vel=velocity)
            got += self.run(period)
        return got

    def close(self) -> None:
        self.sim_bus.shutdown()
        self.host.shutdown()


def named(frames: list[tuple[float, DecodedFrame]], name: str, node: int = NODE) -> list[tuple[float, DecodedFrame]]:
    return [(t, f) for t, f in frames if f.name == name and f.node_id == node]


def heartbeats(frames: list[tuple[float, DecodedFrame]], node: int = NODE) -> list[tuple[float, dict]]:
    return [(t, dict(f.signals)) for t, f in named(frames, "Heartbeat", node)]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def arm(rig: Rig, node: int = NODE) -> None:
    rig.send("Set_Axis_State", node, Axis_Requested_State=AxisState.CLOSED_LOOP_CONTROL)
    got = rig.stream(0.11, 0.0, node)
    assert heartbeats(got, node)[-1][1]["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL


# --------------------------------------------------------------------------- state machine
def test_boots_idle_and_heartbeats_report_it(rig: Rig) -> None:
    [(t, hb)] = heartbeats(rig.run(0.1))
    assert t == pytest.approx(0.1)
    assert hb == {"Axis_Error": 0, "Axis_State": AxisState.IDLE, "Procedure_Result": ProcedureResult.SUCCESS,
                  "Trajectory_Done_Flag": 1}
    assert rig.ctl.vel_setpoint is None and rig.ctl.control_mode == ControlMode.VELOCITY_CONTROL


def test_closed_loop_confirmed_in_the_next_heartbeat(rig: Rig) -> None:
    rig.run(0.05)
    rig.send("Set_Axis_State", Axis_Requested_State=AxisState.CLOSED_LOOP_CONTROL)
    got = rig.stream(0.06, 0.0)  # the host streams zero velocity while it waits
    [(t, hb)] = heartbeats(got)
    assert t == pytest.approx(0.1)
    assert hb["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL and hb["Procedure_Result"] == ProcedureResult.BUSY
    assert hb["Axis_Error"] == 0 and rig.ctl.axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert rig.ctl.command_log[0].name == "Set_Axis_State" and rig.ctl.command_log[0].accepted
    rig.send("Set_Axis_State", Axis_Requested_State=AxisState.IDLE)
    [(_, hb)] = heartbeats(rig.run(0.1))
    assert hb["Axis_State"] == AxisState.IDLE and hb["Procedure_Result"] == ProcedureResult.CANCELLED


def test_watchdog_expiry_disarms_and_sets_the_bit(rig: Rig) -> None:
    arm(rig)
    rig.stream(0.3, 1.0)
    last_feed = rig.ctl.command_log[-1].time
    got = rig.run(0.8)
    hbs = heartbeats(got)
    idle = [(t, hb) for t, hb in hbs if hb["Axis_State"] == AxisState.IDLE]
    assert all(t < last_feed + 0.5 for t, hb in hbs if hb["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL)
    first_idle_t, first_idle = idle[0]
    assert last_feed + 0.5 <= first_idle_t <= last_feed + 0.5 + 0.1 + DT
    assert first_idle["Axis_Error"] & WATCHDOG and first_idle["Procedure_Result"] == ProcedureResult.DISARMED
    assert rig.ctl.axis_state == AxisState.IDLE and rig.ctl.vel_setpoint is None
    rig.host.send(p.rtr_request(NODE, "Get_Error"))
    [(_, err)] = named(rig.run(DT), "Get_Error")
    assert err.signals["Active_Errors"] == WATCHDOG and err.signals["Disarm_Reason"] == WATCHDOG


def test_closed_loop_refused_until_clear_errors(rig: Rig) -> None:
    arm(rig)
    rig.run(0.7)  # no velocity stream: the watchdog expires
    assert rig.ctl.active_errors == WATCHDOG
    rig.send("Set_Axis_State", Axis_Requested_State=AxisState.CLOSED_LOOP_CONTROL)
    got = rig.stream(0.2, 0.0)
    assert all(hb["Axis_State"] == AxisState.IDLE and hb["Axis_Error"] == WATCHDOG for _, hb in heartbeats(got))
    assert heartbeats(got)[-1][1]["Procedure_Result"] == ProcedureResult.DISARMED
    [refused] = [r for r in rig.ctl.command_log if not r.accepted]
    assert refused.name == "Set_Axis_State" and "WATCHDOG_TIMER_EXPIRED" in refused.note
    assert rig.ctl.commands_refused == 1
    rig.send("Clear_Errors")
    [(_, hb)] = heartbeats(rig.run(0.1))
    assert hb["Axis_Error"] == 0 and hb["Axis_State"] == AxisState.IDLE  # clearing does not re-arm
    arm(rig)
    assert rig.ctl.active_errors == 0 and rig.ctl.disarm_reason == 0


def test_estop(rig: Rig) -> None:
    arm(rig)
    rig.stream(0.2, 2.0)
    rig.send("Estop")
    got = rig.run(0.1)
    [(_, hb)] = heartbeats(got)
    assert hb["Axis_State"] == AxisState.IDLE and hb["Axis_Error"] == AxisError.ESTOP_REQUESTED
    assert rig.ctl.vel_setpoint is None and rig.ctl.disarm_reason == AxisError.ESTOP_REQUESTED
    assert isinstance(rig.ctl.plant, FirstOrderPlant) and rig.ctl.plant.setpoint is None
    rig.send("Set_Input_Vel", Input_Vel=2.0)  # disarmed: a velocity does not move the motor
    rig.run(0.05)
    assert rig.ctl.vel_setpoint is None


def test_unsupported_axis_state_refused_with_invalid_state(rig: Rig) -> None:
    arm(rig)
    for state in (AxisState.FULL_CALIBRATION_SEQUENCE, AxisState.UNDEFINED, 99):
        rig.send("Set_Axis_State", Axis_Requested_State=int(state))
        got = rig.stream(0.1, 0.0)
        hb = heartbeats(got)[-1][1]
        assert hb["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL
        assert hb["Procedure_Result"] == ProcedureResult.INVALID_STATE
    assert rig.ctl.commands_refused == 3 and rig.ctl.frames_rejected == 0


# --------------------------------------------------------------------------- RTR and cycles
@pytest.mark.parametrize("name", p.requestable_names())
def test_rtr_answered_for_every_get(name: str) -> None:
    rig = Rig(ControllerConfig(node_id=NODE, heartbeat_period_s=0.0, encoder_period_s=0.0))
    try:
        rig.run(0.02)
        rig.host.send(p.rtr_request(NODE, name))
        got = rig.run(DT)
        assert [(f.name, f.node_id, f.is_request) for _, f in got] == [(name, NODE, False)]
        assert set(got[0][1].signals) == set(p.signal_names(name))
        rig.host.send(can.Message(arbitration_id=p.arbitration_id(NODE, p.cmd_id(name)), data=b"",
                                  is_extended_id=False))  # an empty data frame asks too
        assert [f.name for _, f in rig.run(DT)] == [name]
        rig.host.send(p.rtr_request(NODE + 1, name))  # another node's: not answered
        assert rig.run(DT) == []
        assert rig.ctl.requests_answered == 2 and rig.ctl.frames_rejected == 0
    finally:
        rig.close()


def test_version_answer(rig: Rig) -> None:
    rig.host.send(p.rtr_request(NODE, "Get_Version"))
    [(_, frame)] = named(rig.run(DT), "Get_Version")
    assert frame.signals["Fw_Version_Major"] == 0 and frame.signals["Fw_Version_Minor"] == 6


@pytest.mark.parametrize("dt", [DT, 0.0037, 0.05])
def test_cyclic_periods(dt: float) -> None:
    rig = Rig()
    try:
        counts = Counter(f.name for _, f in rig.run(1.0, dt))
        assert abs(counts["Heartbeat"] - 10) <= 1 and abs(counts["Get_Encoder_Estimates"] - 100) <= 1
        assert set(counts) == {"Heartbeat", "Get_Encoder_Estimates"}
        assert rig.ctl.cyclic_skipped == 0
    finally:
        rig.close()


def test_cyclic_periods_configurable_and_stamped_with_event_times() -> None:
    config = ControllerConfig(node_id=2, heartbeat_period_s=0.05, encoder_period_s=0.02, iq_period_s=0.25,
                              max_catch_up_s=2.0)
    ctl = SimulatedMotorController(config, clock=SimClock())
    frames = ctl.update(1.0)  # one coarse step still yields every message at its own time
    by_name: dict[str, list[float]] = {}
    for msg in frames:
        by_name.setdefault(p.from_message(msg).name, []).append(msg.timestamp)
    assert by_name["Heartbeat"] == pytest.approx([0.05 * k for k in range(1, 21)])
    assert len(by_name["Get_Encoder_Estimates"]) == 50 and by_name["Get_Iq"] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert all(msg.arbitration_id >> 5 == 2 for msg in frames) and ctl.frames_sent == len(frames)


def test_stalled_caller_skips_ahead_instead_of_bursting() -> None:
    ctl = SimulatedMotorController(ControllerConfig(), clock=SimClock())
    frames = ctl.update(5.0)
    assert len(frames) <= 2 * (10 + 1) and ctl.cyclic_skipped > 400
    assert len(ctl.update(5.1)) == 11  # then on schedule again


# --------------------------------------------------------------------------- velocity, limits, plant
def test_velocity_followed_by_the_first_order_plant(rig: Rig) -> None:
    arm(rig)
    rig.run(0.2)  # (watchdog: still within 0.5 s of the last feed)
    t0 = rig.clock.now() + DT  # the frame is handled at the next step
    rig.send("Set_Input_Vel", Input_Vel=2.0)
    got = rig.run(0.2)
    tau = FirstOrderPlantConfig().time_constant_s
    for t, frame in named(got, "Get_Encoder_Estimates"):
        expected = 2.0 * (1.0 - math.exp(-(t - t0) / tau))
        assert frame.signals["Vel_Estimate"] == pytest.approx(expected, abs=1e-4)
    t_last, final = named(got, "Get_Encoder_Estimates")[-1]
    final = final.signals
    elapsed = t_last - t0
    expected_pos = 2.0 * (elapsed - tau * (1.0 - math.exp(-elapsed / tau)))
    assert final["Pos_Estimate"] == pytest.approx(expected_pos, abs=1e-4)


def test_limits_clamp_the_velocity(rig: Rig) -> None:
    arm(rig)
    rig.send("Set_Limits", Velocity_Limit=1.0, Current_Limit=5.0)
    got = rig.stream(0.4, 3.0)
    assert rig.ctl.vel_setpoint == 1.0 and rig.ctl.vel_limit == 1.0 and rig.ctl.current_limit == 5.0
    assert named(got, "Get_Encoder_Estimates")[-1][1].signals["Vel_Estimate"] == pytest.approx(1.0, abs=1e-3)
    assert rig.ctl.command_log[-1].note == "clamped to 1 rev/s"
    got = rig.stream(0.4, -4.0)
    assert named(got, "Get_Encoder_Estimates")[-1][1].signals["Vel_Estimate"] == pytest.approx(-1.0, abs=1e-3)
    rig.send("Set_Limits", Velocity_Limit=-1.0, Current_Limit=5.0)
    rig.stream(0.02, 0.0)
    assert rig.ctl.vel_limit == 1.0 and not rig.ctl.command_log[-3].accepted


def test_vel_ramp_mode(rig: Rig) -> None:
    rig.send("Set_Controller_Mode", Control_Mode=ControlMode.VELOCITY_CONTROL, Input_Mode=InputMode.VEL_RAMP)
    arm(rig)
    rig.stream(0.1, 5.0)
    rate = rig.ctl.config.vel_ramp_rate
    assert rig.ctl.input_mode == InputMode.VEL_RAMP
    assert rig.ctl.vel_setpoint == pytest.approx(rate * 0.1, abs=rate * 0.011)
    rig.stream(0.5, 5.0)
    assert rig.ctl.vel_setpoint == 5.0


def test_unsupported_controller_mode_refused(rig: Rig) -> None:
    rig.send("Set_Controller_Mode", Control_Mode=ControlMode.POSITION_CONTROL, Input_Mode=InputMode.PASSTHROUGH)
    rig.send("Set_Controller_Mode", Control_Mode=ControlMode.VELOCITY_CONTROL, Input_Mode=InputMode.TRAP_TRAJ)
    rig.run(DT)
    assert rig.ctl.control_mode == ControlMode.VELOCITY_CONTROL and rig.ctl.input_mode == InputMode.PASSTHROUGH
    assert rig.ctl.commands_refused == 2 and rig.ctl.frames_rejected == 0


def test_stored_commands_without_effect(rig: Rig) -> None:
    arm(rig)
    rig.send("Set_Input_Pos", Input_Pos=3.0, Vel_FF=0.5)
    rig.send("Set_Input_Torque", Input_Torque=0.2)
    rig.send("Set_Vel_Gains", Vel_Gain=0.2, Vel_Integrator_Gain=0.4)
    rig.run(DT)
    assert [r.accepted for r in list(rig.ctl.command_log)[-3:]] == [True, True, True]
    assert rig.ctl.vel_setpoint == 0.0


def test_set_absolute_position(rig: Rig) -> None:
    rig.send("Set_Absolute_Position", Position=12.5)
    got = rig.run(0.02)
    assert named(got, "Get_Encoder_Estimates")[-1][1].signals["Pos_Estimate"] == pytest.approx(12.5)


def test_reboot(rig: Rig) -> None:
    rig.send("Set_Limits", Velocity_Limit=2.0, Current_Limit=3.0)
    arm(rig)
    rig.run(0.7)  # watchdog error
    rig.send("Reboot")
    rig.run(DT)
    assert rig.ctl.is_rebooting
    rig.send("Set_Axis_State", Axis_Requested_State=AxisState.CLOSED_LOOP_CONTROL)
    silent = rig.run(rig.ctl.config.reboot_time_s - 2 * DT)
    assert silent == [] and rig.ctl.rejections["rebooting"] == 1
    got = rig.run(0.2)
    assert heartbeats(got)[0][1] == {"Axis_Error": 0, "Axis_State": AxisState.IDLE,
                                     "Procedure_Result": ProcedureResult.SUCCESS, "Trajectory_Done_Flag": 1}
    assert rig.ctl.vel_limit == rig.ctl.config.vel_limit and rig.ctl.boots == 2


# --------------------------------------------------------------------------- garbage
def test_non_finite_velocity_is_rejected_and_does_not_feed_the_watchdog(rig: Rig) -> None:
    arm(rig)
    for _ in range(70):
        rig.host.send(can.Message(arbitration_id=0x02D, data=struct.pack("<ff", math.nan, 0.0), is_extended_id=False))
        rig.run(0.01)
    assert rig.ctl.axis_state == AxisState.IDLE and rig.ctl.active_errors == WATCHDOG
    assert rig.ctl.rejections["non-finite"] == 70 and rig.ctl.input_vel == 0.0


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x02D, data=bytes(8), is_extended_id=True),  # extended id
        can.Message(arbitration_id=0x028, data=bytes(8), is_extended_id=False),  # unknown cmd 0x08
        can.Message(arbitration_id=0x02D, data=bytes(3), is_extended_id=False),  # too short
        can.Message(arbitration_id=0x02D, is_remote_frame=True, dlc=8, is_extended_id=False),  # RTR of a command
        can.Message(arbitration_id=0x021, data=bytes(8), is_extended_id=False),  # a heartbeat sent to us
        can.Message(arbitration_id=0x029, data=bytes(8), is_extended_id=False),  # encoder estimates sent to us
    ],
)
def test_garbage_frames_counted_and_ignored(rig: Rig, msg: can.Message) -> None:
    arm(rig)
    before = (rig.ctl.axis_state, rig.ctl.input_vel, len(rig.ctl.command_log), rig.ctl.frames_rejected)
    rig.host.send(msg)
    got = rig.run(DT)
    assert all(not f.is_request for _, f in got)
    assert rig.ctl.frames_rejected == before[3] + 1 and rig.ctl.last_rejection
    assert (rig.ctl.axis_state, rig.ctl.input_vel, len(rig.ctl.command_log)) == before[:3]


def _snapshot(ctl: SimulatedMotorController) -> tuple:
    return (ctl.axis_state, ctl.active_errors, ctl.disarm_reason, ctl.procedure_result, ctl.control_mode,
            ctl.input_mode, ctl.input_vel, ctl.vel_setpoint, ctl.vel_limit, ctl.current_limit, len(ctl.command_log),
            ctl.is_rebooting, ctl.commands_accepted, ctl.commands_refused)


_frames = st.builds(
    lambda node, cmd, data, remote, extended, wide_id: can.Message(
        arbitration_id=wide_id if extended and wide_id is not None else node << 5 | cmd,
        data=b"" if remote else data,
        is_remote_frame=remote,
        dlc=8 if remote else len(data),
        is_extended_id=extended,
    ),
    node=st.sampled_from([NODE, NODE, NODE, 0, 63]),
    cmd=st.integers(0, 31),
    data=st.binary(max_size=8),
    remote=st.booleans(),
    extended=st.booleans(),
    wide_id=st.one_of(st.none(), st.integers(0, 0x1FFF_FFFF)),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_frames, min_size=1, max_size=6))
def test_fuzz_garbage_never_acted_on(frames: list[can.Message]) -> None:
    clock = SimClock()
    ctl = SimulatedMotorController(ControllerConfig(node_id=NODE), clock=clock)
    ctl.handle_frame(p.to_message(NODE, "Set_Axis_State", Axis_Requested_State=8), 0.0)
    ctl.handle_frame(p.to_message(NODE, "Set_Input_Vel", Input_Vel=1.0), 0.0)
    for i, msg in enumerate(frames):
        now = 0.001 * (i + 1)
        try:
            frame = p.from_message(msg)
        except p.ProtocolError:
            frame = None
        mine = msg.is_extended_id or msg.arbitration_id >> 5 == NODE
        garbage = mine and (
            frame is None
            or (not frame.is_request and p.is_requestable(frame.name))
            or any(isinstance(v, float) and not math.isfinite(v) for v in frame.signals.values())
        )
        before, rejected = _snapshot(ctl), ctl.frames_rejected
        rebooting = ctl.is_rebooting  # a rebooting controller rejects every frame of its own (counted)
        out = ctl.handle_frame(msg, now)
        if rebooting and mine:
            assert ctl.frames_rejected == rejected + 1
        elif garbage:
            assert ctl.frames_rejected == rejected + 1
            assert _snapshot(ctl) == before
            assert all(not o.is_remote_frame and o.arbitration_id >> 5 == NODE for o in out)
        else:
            assert ctl.frames_rejected == rejected
        for o in out:  # whatever it sends is valid CANSimple
            assert not p.from_message(o).is_request


# --------------------------------------------------------------------------- two nodes, real time
def test_two_nodes_on_one_bus() -> None:
    rig = Rig(ControllerConfig(), nodes=(0, 1))
    try:
        assert set(rig.group.nodes) == {0, 1} and rig.group[0].node_id == 0
        rig.send("Set_Axis_State", 1, Axis_Requested_State=AxisState.CLOSED_LOOP_CONTROL)
        got = rig.stream(0.3, 1.5, node=1)
        assert heartbeats(got, 1)[-1][1]["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL
        assert all(hb["Axis_State"] == AxisState.IDLE for _, hb in heartbeats(got, 0))
        assert len(heartbeats(got, 0)) == len(heartbeats(got, 1)) == 3
        assert rig.group[1].vel_setpoint == 1.5 and rig.group[0].vel_setpoint is None
        assert rig.group[0].frames_other_node == rig.group[1].frames_received > 0
        assert rig.group[0].frames_rejected == rig.group[1].frames_rejected == 0
        rig.host.send(p.rtr_request(0, "Get_Error"))
        assert [(f.name, f.node_id) for _, f in named(rig.run(DT), "Get_Error", 0)] == [("Get_Error", 0)]
    finally:
        rig.close()


def test_node_ids_configurable_and_distinct() -> None:
    bus = can.Bus(interface="virtual", channel=_channel(), receive_own_messages=False)
    try:
        group = SimulatedMotorControllers.create(bus, (3, 7), clock=SimClock())
        assert set(group.nodes) == {3, 7}
        with pytest.raises(ValueError, match="distinct"):
            SimulatedMotorControllers.create(bus, (2, 2), clock=SimClock())
    finally:
        bus.shutdown()


def test_follow_a_sim_clock() -> None:
    channel = _channel()
    clock = SimClock()
    with SimulatedMotorControllers.open(channel, clock=clock) as group:
        host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            group.follow(clock)
            for _ in range(50):
                clock.sleep(0.01)  # a 100 Hz host loop; the controllers step on every advance
            got = [p.from_message(m) for m in iter(lambda: host.recv(timeout=0.0), None)]
            assert Counter((f.name, f.node_id) for f in got)[("Heartbeat", 1)] == 5
        finally:
            host.shutdown()


def test_real_time_serve_thread() -> None:
    channel = _channel()
    config = ControllerConfig(heartbeat_period_s=0.05)
    with SimulatedMotorControllers.open(channel, config=config, clock=WallClock()) as group:
        host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            group.start()
            host.send(p.rtr_request(1, "Get_Version"))
            deadline, got = time.monotonic() + 0.5, []
            while time.monotonic() < deadline:
                msg = host.recv(timeout=0.05)
                if msg is not None:
                    got.append(p.from_message(msg))
            assert ("Get_Version", 1) in {(f.name, f.node_id) for f in got}
            assert Counter(f.name for f in got)["Heartbeat"] >= 8  # 2 nodes, 20 Hz, 0.5 s (loaded CPU: slack)
        finally:
            group.stop()
            host.shutdown()


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    "changes",
    [
        {"watchdog_timeout_s": 0.0},
        {"watchdog_timeout_s": 1.5},
        {"node_id": 64},
        {"heartbeat_period_s": -0.1},
        {"vel_limit": 0.0},
        {"control_mode": ControlMode.POSITION_CONTROL},
        {"input_mode": InputMode.TRAP_TRAJ},
    ],
)
def test_config_validation(changes: dict) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(ControllerConfig(), **changes)


def test_default_plant_is_a_motor_plant_and_controller_without_bus() -> None:
    assert isinstance(FirstOrderPlant(), MotorPlant)
    ctl = SimulatedMotorController(clock=SimClock())
    with pytest.raises(RuntimeError, match="no bus"):
        ctl.step(0.1)
    with pytest.raises(RuntimeError, match="no bus"):
        ctl.serve(threading.Event())
