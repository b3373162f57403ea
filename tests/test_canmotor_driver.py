"""drivers.canmotor.client against the simulated motor controllers: one test body, two backends.

The ``rig`` fixture runs every backend-agnostic test twice, in real time:

* ``virtual``: SimulatedMotorControllers on a python-can virtual bus, the client on the same
  channel (``{"can": {"interface": "virtual", ...}}``);
* ``slcan``: the same controllers behind the simulated USB-CAN adapter on a pty, the client
  through python-can's own slcan interface (``{"can": {"interface": "slcan", "channel": <pty>}}``).

``Rig.inject`` is a further bus on the controllers' channel, for frames from "elsewhere" (another
host, garbage). A lock-step variant on a SimClock and the configuration tests follow.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.clock import SimClock
from drivers.canmotor import protocol
from drivers.canmotor.client import (
    BringUpError,
    BusOpenError,
    BusSendError,
    CanMotorClient,
    NodeNotFoundError,
    RequestTimeoutError,
    open_bus,
)
from drivers.canmotor.config import AxisConfig, CanBusConfig, CanEndpoint, axes_for
from drivers.canmotor.errors import CanMotorError, ProtocolError
from drivers.canmotor.protocol import AxisError, AxisState, ControlMode, InputMode, ProcedureResult
from drivers.canmotor.slcan_reader import MAX_ANSWER, SlcanAnswerSplitter, SlcanBus
from sim_backends.canmotor import CommandRecord, ControllerConfig, SimulatedMotorControllers
from sim_backends.canmotor import controller as sim_controller
from sim_backends.canmotor.slcan import SlcanPtyAdapter

NODES = (0, 1)
#: Tolerant settings for a loaded machine: a heartbeat may be late by up to 1 s before "lost".
AXIS = AxisConfig(
    node_id=0,
    vel_limit=5.0,
    current_limit=8.0,
    heartbeat_lost_periods=10.0,
    heartbeat_wait_s=1.0,
    state_timeout_s=1.0,
    request_timeout_s=1.0,
)
SIM = ControllerConfig(watchdog_timeout_s=0.5)  # plant: first order, time constant 0.05 s
PLANT_TAU_S = 0.05


def _channel() -> str:
    return f"canmotor-driver-{uuid.uuid4().hex}"


def wait_until(predicate: Callable[[], bool], timeout_s: float, step_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(step_s)
    return True


class Rig:
    """Simulated controllers (real time) reachable through one backend's endpoint."""

    def __init__(self, backend: str) -> None:
        self.backend = backend
        self.channel = _channel()
        self.sims = SimulatedMotorControllers.open(self.channel, node_ids=NODES, config=SIM)
        self.inject = can.Bus(interface="virtual", channel=self.channel)
        self._adapter: SlcanPtyAdapter | None = None
        self._adapter_bus: can.BusABC | None = None
        self._clients: list[CanMotorClient] = []
        if backend == "virtual":
            can_endpoint: dict[str, Any] = {"interface": "virtual", "channel": self.channel, "bitrate": 1_000_000}
        else:
            self._adapter_bus = can.Bus(interface="virtual", channel=self.channel)
            self._adapter = SlcanPtyAdapter(self._adapter_bus).start()
            can_endpoint = {"interface": "slcan", "channel": self._adapter.path, "bitrate": 1_000_000}
        self.endpoint: dict[str, Any] = {"can": can_endpoint, "nodes": list(NODES)}
        self.sims.start()

    def client(self, axis: AxisConfig = AXIS, nodes: tuple[int, ...] = NODES, **kwargs: Any) -> CanMotorClient:
        endpoint = {**self.endpoint, "nodes": list(nodes)}
        extra = {"sleep_after_open": 0} if self.backend == "slcan" else {}
        client = CanMotorClient.from_endpoint(endpoint, axis, **extra, **kwargs)
        self._clients.append(client)
        return client

    def commands(self, node: int, name: str | None = None) -> list[CommandRecord]:
        return [c for c in list(self.sims[node].command_log) if name is None or c.name == name]

    def send(self, frame_id: int, data: bytes = b"", **kwargs: Any) -> None:
        self.inject.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, **kwargs))

    def close(self) -> None:
        for client in self._clients:
            with contextlib.suppress(Exception):
                client.close()
        if self._adapter is not None:
            self._adapter.stop()
        self.sims.close()
        for bus in (self.inject, self._adapter_bus):
            if bus is not None:
                bus.shutdown()


@pytest.fixture(params=["virtual", "slcan"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    rig = Rig(request.param)
    try:
        yield rig
    finally:
        rig.close()


def _vel(record: CommandRecord) -> float:
    return float(record.signals["Input_Vel"])


# --- bring-up -----------------------------------------------------------------------------------
def test_bring_up_two_axes_reaches_closed_loop(rig: Rig) -> None:
    client = rig.client()
    start = time.monotonic()
    reports = client.bring_up()
    elapsed = time.monotonic() - start
    print(f"[{rig.backend}] bring-up of 2 axes: {elapsed * 1e3:.1f} ms")
    assert set(reports) == set(NODES)
    for node in NODES:
        report = reports[node]
        assert report.attempts == 1 and report.cleared_errors == 0 and report.cleared == "no error"
        beat = client.heartbeat(node)
        assert beat is not None and beat.axis_state == AxisState.CLOSED_LOOP_CONTROL and beat.axis_error == 0
        assert client.status(node).armed
        sim = rig.sims[node]
        assert sim.axis_state == AxisState.CLOSED_LOOP_CONTROL
        assert sim.vel_limit == pytest.approx(5.0) and sim.current_limit == pytest.approx(8.0)
        log = rig.commands(node)
        names = [c.name for c in log]
        request = next(
            i
            for i, c in enumerate(log)
            if c.name == "Set_Axis_State" and c.signals["Axis_Requested_State"] == AxisState.CLOSED_LOOP_CONTROL
        )
        assert names.index("Set_Limits") < names.index("Set_Controller_Mode") < request
        mode = log[names.index("Set_Controller_Mode")].signals
        assert (mode["Control_Mode"], mode["Input_Mode"]) == (ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH)
        # zero velocity streamed before and while closed loop is requested
        feeds_before = [c for c in log[:request] if c.name == "Set_Input_Vel"]
        assert feeds_before and all(_vel(c) == 0.0 for c in feeds_before)
        assert "Clear_Errors" not in names
    health = client.health()
    assert health.safe and health.problems == () and client.is_safe_to_stream()


def test_bring_up_of_an_errored_axis_clears_errors_first(rig: Rig) -> None:
    rig.send(*protocol.encode(1, "Estop"))
    assert wait_until(lambda: rig.sims[1].active_errors == AxisError.ESTOP_REQUESTED, 2.0)
    client = rig.client()
    reports = client.bring_up()
    assert reports[0].cleared_errors == 0
    assert reports[1].cleared_errors == AxisError.ESTOP_REQUESTED and reports[1].cleared == "ESTOP_REQUESTED"
    assert reports[1].disarm_reason == 0  # estopped while IDLE: nothing was disarmed
    names = [c.name for c in rig.commands(1)]
    assert names[0] == "Estop"
    assert names.index("Clear_Errors") < names.index("Set_Axis_State")
    assert rig.sims[1].axis_state == AxisState.CLOSED_LOOP_CONTROL and rig.sims[1].active_errors == 0
    assert "Clear_Errors" not in [c.name for c in rig.commands(0)]
    assert client.is_safe_to_stream()


def test_absent_node_is_a_clear_error_within_the_timeout(rig: Rig) -> None:
    axis = AxisConfig(node_id=0, heartbeat_wait_s=0.5, request_timeout_s=0.3, heartbeat_lost_periods=10.0)
    client = rig.client(axis, nodes=(0, 1, 5))
    start = time.monotonic()
    with pytest.raises(NodeNotFoundError, match="node 5 not on the bus"):
        client.bring_up(5)
    elapsed = time.monotonic() - start
    assert 0.45 <= elapsed < 1.5
    with pytest.raises(RequestTimeoutError, match="node 5: no Get_Version"):
        client.request(5, "Get_Version")
    status = client.status(5)
    assert status.heartbeat is None and status.lost and "no heartbeat received" in status.problems
    assert not client.is_safe_to_stream()
    assert client.bring_up(0)[0].attempts == 1  # the others are unaffected
    start = time.monotonic()
    client.close()  # bounded: node 5 is never waited for
    assert time.monotonic() - start < 1.5


def test_closed_loop_refused_is_retried_then_a_clear_error(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    original = sim_controller._HANDLERS["Set_Axis_State"]

    def refuse_node_1(ctl: Any, signals: Any, now: float) -> tuple[bool, str]:
        if ctl.node_id == 1 and int(signals["Axis_Requested_State"]) == AxisState.CLOSED_LOOP_CONTROL:
            ctl._procedure_result = ProcedureResult.INVALID_STATE
            return False, "refused by the test"
        return original(ctl, signals, now)

    monkeypatch.setitem(sim_controller._HANDLERS, "Set_Axis_State", refuse_node_1)
    axis = AxisConfig(node_id=0, state_timeout_s=0.3, closed_loop_attempts=2, heartbeat_lost_periods=10.0)
    client = rig.client(axis)
    start = time.monotonic()
    with pytest.raises(
        BringUpError,
        match=r"node 1: CLOSED_LOOP_CONTROL not confirmed after 2 .*state IDLE"
        r".*INVALID_STATE",
    ):
        client.bring_up(1)
    assert time.monotonic() - start < 1.5
    requests = [
        c
        for c in rig.commands(1, "Set_Axis_State")
        if c.signals["Axis_Requested_State"] == AxisState.CLOSED_LOOP_CONTROL
    ]
    assert len(requests) == 2
    assert client.status(1).phase == "off" and not client.status(1).streaming
    assert client.bring_up(0)[0].attempts == 1


def test_errors_that_do_not_clear_are_a_clear_error(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    original = sim_controller._HANDLERS["Clear_Errors"]

    def keep_errors_on_node_1(ctl: Any, signals: Any, now: float) -> tuple[bool, str]:
        if ctl.node_id == 1:
            return True, "ignored by the test"
        return original(ctl, signals, now)

    monkeypatch.setitem(sim_controller._HANDLERS, "Clear_Errors", keep_errors_on_node_1)
    rig.send(*protocol.encode(1, "Estop"))
    assert wait_until(lambda: rig.sims[1].active_errors == AxisError.ESTOP_REQUESTED, 2.0)
    client = rig.client(AxisConfig(node_id=0, state_timeout_s=0.3, heartbeat_lost_periods=10.0))
    start = time.monotonic()
    with pytest.raises(BringUpError, match=r"node 1: errors still set 0\.3 s after Clear_Errors: ESTOP_REQUESTED"):
        client.bring_up(1)
    assert time.monotonic() - start < 1.5
    # never asked to arm with errors set; left IDLE and not streamed
    assert wait_until(lambda: rig.commands(1, "Set_Axis_State") != [], 2.0)
    time.sleep(0.05)
    assert [c.signals["Axis_Requested_State"] for c in rig.commands(1, "Set_Axis_State")] == [AxisState.IDLE]
    assert not client.status(1).streaming
    assert client.status(1).phase == "off"


# --- streaming ------------------------------------------------------------------------------------
def test_streamed_velocity_is_followed(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    targets = {0: 2.0, 1: -1.5}
    start = time.monotonic()
    for node, target in targets.items():
        assert client.set_velocity(node, target) is True

    def close_enough() -> bool:
        est = [client.estimates(n) for n in NODES]
        return all(
            e is not None and abs(e.velocity - targets[n]) < 0.02 * abs(targets[n])
            for n, e in zip(NODES, est, strict=True)
        )

    assert wait_until(close_enough, 3.0)
    reached = time.monotonic() - start
    # 2 % is ln(50) ≈ 3.9 time constants of the plant, plus the stream and encoder periods
    print(
        f"[{rig.backend}] within 2 % of the setpoint after {reached * 1e3:.0f} ms (plant {PLANT_TAU_S * 3.9e3:.0f} ms)"
    )
    assert reached < 1.5
    feeds_before = len(rig.commands(0, "Set_Input_Vel"))
    time.sleep(0.5)
    fed = len(rig.commands(0, "Set_Input_Vel")) - feeds_before
    print(f"[{rig.backend}] {fed} Set_Input_Vel in 0.5 s (period 10 ms)")
    assert 20 <= fed <= 60
    for node, target in targets.items():
        status = client.status(node)
        assert status.ok and status.encoder_age_s < 0.5 and status.feed_age_s < 0.5
        assert _vel(rig.commands(node, "Set_Input_Vel")[-1]) == pytest.approx(target)
        assert rig.sims[node].estimates().velocity == pytest.approx(target, rel=0.02)
    counters = client.counters()
    assert counters.sent["Set_Input_Vel"] >= 2 * fed and counters.received["Get_Encoder_Estimates"] > 10
    assert counters.rejected == 0 and counters.unexpected == 0 and counters.bus_errors == 0


def test_limits_are_set_and_clamp(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    assert rig.sims[0].vel_limit == pytest.approx(AXIS.vel_limit)
    client.set_velocity(0, AXIS.vel_limit)  # at the limit: accepted
    sent_before = client.counters().sent["Set_Input_Vel"]
    for bad in (AXIS.vel_limit + 0.01, -AXIS.vel_limit - 1.0, 1e30):
        with pytest.raises(ValueError, match="beyond the limit"):
            client.set_velocity(0, bad)
    with pytest.raises(ValueError, match="torque_ff"):
        client.set_velocity(1, 0.0, torque_ff=AXIS.torque_ff_limit * 2)
    assert client.status(0).setpoint == AXIS.vel_limit and client.status(1).torque_ff == 0.0
    # The controller clamps to the limit the client set: a frame above it from elsewhere.
    rig.send(*protocol.encode(0, "Set_Input_Vel", Input_Vel=8.0))
    assert wait_until(lambda: any("clamped to 5" in c.note for c in rig.commands(0, "Set_Input_Vel")), 2.0)
    assert wait_until(lambda: (e := client.estimates(0)) is not None and e.velocity > 0.98 * AXIS.vel_limit, 3.0)
    time.sleep(0.1)
    assert rig.sims[0].estimates().velocity <= AXIS.vel_limit + 1e-6
    assert client.counters().sent["Set_Input_Vel"] > sent_before
    assert all(abs(_vel(c)) <= AXIS.vel_limit for c in rig.commands(1, "Set_Input_Vel"))


def test_non_finite_setpoint_is_refused_and_nothing_sent(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    client.set_velocity(0, 1.0)
    for velocity, torque in ((math.nan, 0.0), (math.inf, 0.0), (-math.inf, 0.0), (0.5, math.nan), (0.5, math.inf)):
        with pytest.raises(ValueError, match="finite"):
            client.set_velocity(0, velocity, torque)
    with pytest.raises(ValueError, match="not configured"):
        client.set_velocity(9, 0.0)
    with pytest.raises(ValueError):
        client.set_velocity(True, 0.0)  # type: ignore[arg-type]
    time.sleep(0.15)
    status = client.status(0)
    assert status.setpoint == 1.0 and status.torque_ff == 0.0
    for node in NODES:
        feeds = rig.commands(node, "Set_Input_Vel")
        assert feeds and all(_vel(c) in (0.0, 1.0) and c.signals["Input_Torque_FF"] == 0.0 for c in feeds)
        assert rig.sims[node].rejections["non-finite"] == 0
    assert {_vel(c) for c in rig.commands(1, "Set_Input_Vel")} == {0.0}


def test_stream_stopped_watchdog_disarms_and_is_reported(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    client.set_velocity(0, 1.0)
    time.sleep(0.1)
    client.stop_stream()
    stopped = time.monotonic()
    assert wait_until(lambda: client.status(0).dropped_out and client.status(1).dropped_out, 3.0)
    after = time.monotonic() - stopped
    print(f"[{rig.backend}] watchdog drop-out reported {after * 1e3:.0f} ms after the stream stopped")
    assert after >= 0.4  # the 0.5 s watchdog, less the age of the last feed
    status = client.status(0)
    assert "left CLOSED_LOOP_CONTROL" in status.dropout and "WATCHDOG_TIMER_EXPIRED" in status.dropout
    assert "state IDLE" in status.dropout
    assert status.setpoint == 0.0 and not status.streaming
    assert rig.sims[0].axis_state == AxisState.IDLE
    assert rig.sims[0].active_errors & AxisError.WATCHDOG_TIMER_EXPIRED
    health = client.health()
    assert not health.safe and not client.is_safe_to_stream()
    assert any("WATCHDOG_TIMER_EXPIRED" in p and p.startswith("node 0") for p in health.problems)
    error = client.get_error(0)
    assert error.active_errors == AxisError.WATCHDOG_TIMER_EXPIRED and "WATCHDOG_TIMER_EXPIRED" in error.disarm
    # bring-up again clears the watchdog error first and resumes the stream
    reports = client.bring_up()
    assert reports[0].cleared_errors == AxisError.WATCHDOG_TIMER_EXPIRED
    assert reports[0].disarm_reason == AxisError.WATCHDOG_TIMER_EXPIRED
    assert client.stream_enabled and client.is_safe_to_stream()
    assert rig.sims[0].axis_state == AxisState.CLOSED_LOOP_CONTROL


def test_silent_controllers_are_reported_lost(rig: Rig) -> None:
    axis = AxisConfig(node_id=0, heartbeat_lost_periods=3.0, state_timeout_s=1.0)
    client = rig.client(axis, close_timeout_s=0.6)
    client.bring_up()
    rig.sims.stop()
    assert wait_until(lambda: client.status(0).lost and client.status(1).lost, 2.0)
    health = client.health()
    assert not health.safe and any("lost: last heartbeat" in p for p in health.problems)
    start = time.monotonic()
    client.close()  # best effort and bounded when nobody answers
    assert time.monotonic() - start < 1.5


# --- requests and states --------------------------------------------------------------------------
def test_rtr_requests_are_answered(rig: Rig) -> None:
    client = rig.client()
    version = client.request(0, "Get_Version")
    assert (version.signals["Fw_Version_Major"], version.signals["Fw_Version_Minor"]) == (0, 6)
    assert version.node_id == 0 and not version.is_request
    bus = client.axis(1).request("Get_Bus_Voltage_Current")
    assert bus.signals["Bus_Voltage"] == pytest.approx(24.0)
    assert client.request(1, "Get_Temperature").signals["FET_Temperature"] == pytest.approx(30.0)
    error = client.get_error(1)
    assert error.active_errors == 0 and error.disarm == "no error"
    beat = client.request(0, "Heartbeat")
    assert beat.signals["Axis_State"] == AxisState.IDLE
    with pytest.raises(ProtocolError, match="cannot be requested"):
        client.request(0, "Set_Input_Vel")
    assert rig.sims[0].requests_answered >= 2 and rig.sims[1].requests_answered >= 3
    latest = client.latest(0, "Get_Version")
    assert latest is not None and latest[0] == version
    assert client.counters().sent["Get_Version (RTR)"] == 1


def test_estop_one_then_all(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    client.set_velocity(0, 1.0)
    client.set_velocity(1, -1.0)
    assert client.estop(0, confirm_timeout_s=1.0) is True
    assert rig.sims[0].axis_state == AxisState.IDLE and rig.sims[0].active_errors == AxisError.ESTOP_REQUESTED
    assert rig.sims[1].axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert client.status(0).phase == "off" and not client.status(0).dropped_out and client.status(1).armed
    assert not client.is_safe_to_stream() and client.is_safe_to_stream(1)
    assert client.estop(confirm_timeout_s=1.0) is True
    for node in NODES:
        assert rig.sims[node].axis_state == AxisState.IDLE
        assert rig.sims[node].active_errors & AxisError.ESTOP_REQUESTED
        assert client.status(node).setpoint == 0.0 and not client.status(node).streaming


def test_idle_and_close_leave_both_axes_idle(rig: Rig) -> None:
    client = rig.client()
    client.bring_up()
    client.set_velocity(0, 1.0)
    client.set_velocity(1, 1.0)
    client.idle(1)
    assert rig.sims[1].axis_state == AxisState.IDLE and client.status(1).phase == "off"
    assert rig.sims[0].axis_state == AxisState.CLOSED_LOOP_CONTROL
    client.bring_up(1)
    start = time.monotonic()
    client.close()
    elapsed = time.monotonic() - start
    print(f"[{rig.backend}] close: {elapsed * 1e3:.1f} ms")
    assert elapsed < 1.5 and client.closed
    for node in NODES:
        sim = rig.sims[node]
        assert sim.axis_state == AxisState.IDLE and sim.active_errors == 0  # not by watchdog nor estop
        assert sim.procedure_result == ProcedureResult.CANCELLED
        last = rig.commands(node, "Set_Axis_State")[-1]
        assert last.signals["Axis_Requested_State"] == AxisState.IDLE
    client.close()  # idempotent
    with pytest.raises(CanMotorError, match="closed"):
        client.request(0, "Get_Version")
    assert client.send_velocities() == 0


# --- garbage --------------------------------------------------------------------------------------
def test_garbage_frames_are_counted_not_acted_on(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    client = rig.client()
    client.bring_up()
    client.set_velocity(0, 0.5)
    caplog.set_level(logging.INFO, logger="drivers.canmotor.client")
    before = client.counters()
    nan_estimate = struct.pack("<ff", math.nan, 0.0)
    bad_heartbeat = struct.pack("<IBBB", int(AxisError.DRV_FAULT), int(AxisState.IDLE), 0, 0) + b"\0"
    garbage: list[tuple[int, bytes, dict[str, Any]]] = [
        (0 << 5 | 0x01, bad_heartbeat[:3], {}),  # Heartbeat, 3 bytes: malformed
        (1 << 5 | 0x09, b"\0\0\0\0", {}),  # encoder estimates, 4 bytes: malformed
        (0 << 5 | 0x03, b"\x01\x00", {}),  # Get_Error, 2 bytes: malformed
        (0 << 5 | 0x04, bytes(8), {}),  # 0x04 (RxSdo) is not in the DBC
        (1 << 5 | 0x1E, bytes(8), {}),  # 0x1E: unknown command
        (0 << 5 | 0x1F, b"", {}),  # 0x1F: unknown command
        (0x1234567, bytes(8), {"is_extended_id": True}),  # 29-bit id
        (1 << 5 | 0x09, nan_estimate, {}),  # well formed, NaN position
        (7 << 5 | 0x01, bad_heartbeat, {}),  # heartbeat of node 7 (faulted)
        (9 << 5 | 0x0D, bytes(8), {}),  # Set_Input_Vel to node 9
        (0 << 5 | 0x11, struct.pack("<f", 3.0) + bytes(4), {}),  # Set_Traj_Vel_Limit from another host
        (1 << 5 | 0x00, b"", {"is_remote_frame": True, "dlc": 8}),  # another host asks node 1 for Get_Version
    ]
    for frame_id, data, extra in garbage:
        msg = can.Message(arbitration_id=frame_id, data=data, **{"is_extended_id": False, **extra})
        rig.inject.send(msg)
    expected_rejected = {"malformed": 3, "unknown command": 3, "not CANSimple": 1, "non-finite": 1}
    expected_unexpected = {"other node": 2, "host command": 1, "request": 1}

    def arrived() -> bool:
        c = client.counters()
        return c.rejected - before.rejected >= 8 and c.unexpected - before.unexpected >= 4

    assert wait_until(arrived, 3.0)
    time.sleep(0.1)
    after = client.counters()
    assert dict(after.rejections) == expected_rejected
    assert dict(after.unexpected_reasons) == expected_unexpected
    assert after.bus_errors == 0
    # nothing acted on: both axes still armed and healthy, no heartbeat with errors taken in
    assert client.is_safe_to_stream()
    for node in NODES:
        beat = client.heartbeat(node)
        assert beat is not None and beat.axis_error == 0 and beat.in_closed_loop
        assert rig.sims[node].axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert 7 not in client.nodes
    estimate = client.estimates(1)
    assert estimate is not None and math.isfinite(estimate.position)
    assert client.latest(1, "Get_Version") is not None  # the controller's answer to the other host
    # logged at a rate limit: one record for the three malformed frames
    malformed = [r for r in caplog.records if "ignored CAN frame (malformed)" in r.getMessage()]
    assert len(malformed) == 1
    assert rig.sims[0].command_log[-1].name == "Set_Input_Vel"  # the stream goes on


def test_bus_errors_are_counted_and_close_is_bounded() -> None:
    channel = _channel()
    sims = SimulatedMotorControllers.open(channel, node_ids=NODES, config=SIM).start()
    other = can.Bus(interface="virtual", channel=channel)
    client = CanMotorClient.from_endpoint({"can": {"interface": "virtual", "channel": channel}, "nodes": [0, 1]}, AXIS)
    try:
        client.bring_up()
        other.send(can.Message(arbitration_id=0x20000080, is_error_frame=True, is_extended_id=True))
        assert wait_until(lambda: client.counters().bus_errors == 1, 2.0)
        assert client.counters().rejected == 0 and client.is_safe_to_stream()
        client.bus.shutdown()  # the bus dies under the client
        with pytest.raises(BusSendError, match="Set_Input_Vel"):
            client.send_velocities()
        assert wait_until(lambda: client.counters().bus_errors >= 5, 2.0)  # receive and stream errors
        start = time.monotonic()
        client.close()
        assert time.monotonic() - start < 2.0 and client.closed
    finally:
        client.close()
        other.shutdown()
        sims.close()


# --- lock step (SimClock) -----------------------------------------------------------------------
def test_lock_step_on_a_sim_clock() -> None:
    clock = SimClock()
    channel = _channel()
    sim_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    sims = SimulatedMotorControllers.create(sim_bus, NODES, config=SIM, clock=clock, owns_bus=True)
    sims.follow(clock)
    wall = time.monotonic()
    client = CanMotorClient(host_bus, axes_for(list(NODES), AXIS), clock=clock, background=False)
    try:
        reports = client.bring_up()
        assert all(r.attempts == 1 for r in reports.values())
        assert reports[1].duration_s < 0.05  # sim time: a few stream periods
        assert all(sims[n].axis_state == AxisState.CLOSED_LOOP_CONTROL for n in NODES)
        client.set_velocity(0, 3.0)
        client.set_velocity(1, -2.0)
        for _ in range(50):  # 0.5 s = 10 time constants
            client.service()
            clock.sleep(0.01)
        client.poll()
        est0, est1 = client.estimates(0), client.estimates(1)
        assert est0 is not None and est1 is not None
        assert est0.velocity == pytest.approx(3.0, abs=1e-3) and est1.velocity == pytest.approx(-2.0, abs=1e-3)
        assert client.send_velocities() == 2
        assert client.is_safe_to_stream()
        last_feed = clock.now()
        # no more feeds: the watchdog disarms 0.5 s after the last one, the next heartbeat reports it
        for _ in range(70):
            clock.sleep(0.01)
            client.poll()
            if client.status(0).dropped_out:
                break
        assert client.status(0).dropped_out and "WATCHDOG_TIMER_EXPIRED" in client.status(0).dropout
        assert 0.5 <= clock.now() - last_feed <= 0.5 + SIM.heartbeat_period_s + 0.011
        client.close()
        assert all(sims[n].axis_state == AxisState.IDLE for n in NODES)
    finally:
        client.close()
        sims.close()
    print(f"lock step: {clock.now():.2f} s simulated in {time.monotonic() - wall:.2f} s")


# --- configuration --------------------------------------------------------------------------------
def test_endpoint_is_the_simulators_dict() -> None:
    endpoint = CanEndpoint.from_dict(
        {"can": {"interface": "slcan", "channel": "/dev/pts/7", "bitrate": 1000000}, "nodes": [0, 1]}
    )
    assert endpoint.nodes == (0, 1)
    assert endpoint.bus == CanBusConfig("slcan", "/dev/pts/7", 1_000_000)
    assert endpoint.bus.bus_kwargs() == {"interface": "slcan", "channel": "/dev/pts/7", "bitrate": 1_000_000}
    tuned = CanEndpoint.from_dict(
        '{"can": {"interface": "slcan", "channel": "/dev/ttyACM0"}, "nodes": [3]}', sleep_after_open=0
    )
    assert tuned.bus.bus_kwargs()["sleep_after_open"] == 0.0 and tuned.nodes == (3,)
    assert CanBusConfig().bus_kwargs() == {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000}
    assert "sleep_after_open" not in CanBusConfig("virtual", "x", sleep_after_open=0).bus_kwargs()
    for bad in (
        {"can": {"interface": "slcan"}, "nodes": [0]},
        {"can": {"interface": "slcan", "channel": "x", "baud": 1}, "nodes": [0]},
        {"can": {"interface": "slcan", "channel": "x"}, "nodes": [0, 0]},
        {"can": {"interface": "slcan", "channel": "x"}, "nodes": [64]},
        {"can": {"interface": "slcan", "channel": "x"}},
        "not json",
    ):
        with pytest.raises(ValueError):
            CanEndpoint.from_dict(bad)  # type: ignore[arg-type]


def test_axis_config_is_validated() -> None:
    assert AxisConfig(node_id=3).heartbeat_timeout_s == pytest.approx(0.3)
    assert [a.node_id for a in axes_for([0, 1], AXIS)] == [0, 1] and axes_for([2])[0] == AxisConfig(node_id=2)
    for kwargs in (
        {"node_id": 64},
        {"node_id": -1},
        {"node_id": 0, "vel_limit": math.nan},
        {"node_id": 0, "current_limit": 0},
        {"node_id": 0, "watchdog_timeout_s": 1.5},
        {"node_id": 0, "stream_period_s": 0.2},
        {"node_id": 0, "input_mode": InputMode.TRAP_TRAJ},
        {"node_id": 0, "closed_loop_attempts": 0},
        {"node_id": 0, "torque_ff_limit": -1.0},
    ):
        with pytest.raises(ValueError):
            AxisConfig(**kwargs)
    with pytest.raises(ValueError, match="differs"):
        axes_for([0, 1], {0: AxisConfig(node_id=0), 1: AxisConfig(node_id=0)})


def test_open_bus_errors_are_clear(tmp_path: Any) -> None:
    missing = str(tmp_path / "ttyACM9")
    with pytest.raises(BusOpenError, match=r"slcan:.*ttyACM9"):
        open_bus(CanBusConfig("slcan", missing, sleep_after_open=0))
    with pytest.raises(BusOpenError, match="nosuch"):
        open_bus(CanBusConfig("nosuch", "x"))
    with pytest.raises(BusOpenError, match="socketcan:jbnocan9"):
        open_bus(CanBusConfig("socketcan", "jbnocan9"))
    with pytest.raises(BusOpenError):
        CanMotorClient.from_endpoint(
            {"can": {"interface": "slcan", "channel": missing}, "nodes": [0]}, sleep_after_open=0
        )


# ---------------------------------------------------------------------- slcan reader (whole reads)

_BODY = st.binary(max_size=40).map(lambda b: bytes(c for c in b if c not in (0x0D, 0x07)))
_ANSWER = st.tuples(_BODY, st.sampled_from([b"\r", b"\a"])).map(lambda t: t[0] + t[1])


@given(st.lists(_ANSWER, max_size=30), st.lists(st.integers(1, 64), min_size=1, max_size=20))
@settings(max_examples=300, deadline=None)
def test_splitter_gives_every_answer_whatever_the_chunks(answers: list[bytes], cuts: list[int]) -> None:
    data = b"".join(answers)
    splitter, out, at, i = SlcanAnswerSplitter(), [], 0, 0
    while at < len(data):
        size = cuts[i % len(cuts)]
        out += splitter.feed(data[at:at + size])
        at, i = at + size, i + 1
    assert out == answers
    assert splitter.pending == 0


@given(st.lists(st.binary(max_size=600), max_size=20))
@settings(max_examples=300, deadline=None)
def test_splitter_takes_any_bytes(chunks: list[bytes]) -> None:
    splitter = SlcanAnswerSplitter()
    for chunk in chunks:
        for answer in splitter.feed(chunk):
            assert answer[-1:] in (b"\r", b"\a")
            assert b"\r" not in answer[:-1] and b"\a" not in answer[:-1]
        assert splitter.pending <= MAX_ANSWER


def test_splitter_drops_an_overlong_answer() -> None:
    splitter = SlcanAnswerSplitter(max_answer=8)
    assert splitter.feed(b"x" * 20) == []
    assert splitter.overflows == 1 and splitter.pending <= 8
    assert splitter.feed(b"\rt1230\r") in ([b"\r", b"t1230\r"], [b"xxxxxxxx\r", b"t1230\r"])


def test_slcan_bus_reads_whole_chunks_through_the_adapter() -> None:
    """open_bus("slcan") gives SlcanBus: frames arrive intact, in order, in far fewer reads than bytes."""
    channel = f"slcan-{uuid.uuid4().hex[:8]}"
    sim_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    with SlcanPtyAdapter(sim_bus) as adapter:
        host = open_bus(CanBusConfig("slcan", adapter.path, 1_000_000, sleep_after_open=0.0))
        try:
            assert isinstance(host, SlcanBus)
            opened = time.monotonic() + 2.0
            while not adapter.adapter.open and time.monotonic() < opened:  # the adapter takes "O" on its thread
                time.sleep(0.01)
            peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            try:
                sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i] * 8))
                        for i in range(50)]
                for msg in sent:
                    peer.send(msg)
                got = []
                deadline = time.monotonic() + 5.0
                while len(got) < len(sent) and time.monotonic() < deadline:
                    msg = host.recv(timeout=0.5)
                    if msg is not None:
                        got.append(msg)
                assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
                    (m.arbitration_id, bytes(m.data)) for m in sent]
                assert host.reads < 50 * 22 / 4  # whole reads, not one byte per call
                t0 = time.monotonic()
                assert host.recv(timeout=0.2) is None  # an idle bus: one wait, no polling
                assert time.monotonic() - t0 >= 0.19
            finally:
                peer.shutdown()
        finally:
            host.shutdown()
    sim_bus.shutdown()


def test_a_ticks_frames_leave_the_slcan_adapter_in_one_write(monkeypatch: pytest.MonkeyPatch) -> None:
    """send_velocities on slcan: both axes' Set_Input_Vel in one write (the receive thread cannot slip
    between them); both reach their controllers; a failed write counts neither as sent."""
    rig = Rig("slcan")
    try:
        client = rig.client()
        client.bring_up()
        client.stop_stream()  # only this test's sends
        client.set_velocity(0, 1.5)
        client.set_velocity(1, -2.0)
        port = client.bus.serialPortOrig
        writes: list[bytes] = []
        real_write = port.write

        def counting_write(data: bytes) -> int | None:
            writes.append(bytes(data))
            return real_write(data)

        monkeypatch.setattr(port, "write", counting_write)
        before = client.counters().sent.get("Set_Input_Vel", 0)
        client.start_stream()
        client.send_velocities(hold_off_s=10.0)  # the stream thread stays quiet for 10 s
        time.sleep(0.05)
        writes.clear()
        assert client.send_velocities(hold_off_s=10.0) == 2
        assert len(writes) == 1 and writes[0].count(b"\r") == 2, writes
        assert writes[0].startswith(b"t00D8") and b"\rt02D8" in writes[0]
        assert wait_until(lambda: _vel(rig.commands(0, "Set_Input_Vel")[-1]) == pytest.approx(1.5)
                          and _vel(rig.commands(1, "Set_Input_Vel")[-1]) == pytest.approx(-2.0), 2.0)
        sent = client.counters().sent["Set_Input_Vel"]
        assert sent >= before + 2

        def broken_write(data: bytes) -> int:
            raise OSError(5, "Input/output error")

        monkeypatch.setattr(port, "write", broken_write)
        with pytest.raises(BusSendError, match=r"0x00D, 0x02D"):
            client.send_velocities(hold_off_s=10.0)
        assert client.counters().sent["Set_Input_Vel"] == sent
    finally:
        rig.close()
