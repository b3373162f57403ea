"""drivers.canmotor on the driver contract (``drivers.base``): the error root, a lost bus or axis
as LinkLostError, ``open()`` returning the client, an idempotent ``close()``, ``is_open``, the
context manager, and the older ways of making a client (on an open bus, ``CanMotorClient.open``
on the class, ``from_endpoint``) still working."""

from __future__ import annotations

import inspect
import uuid
from collections.abc import Iterator

import can
import pytest

from core.clock import SimClock
from drivers.base import DriverClient, DriverError, LinkLostError
from drivers.canmotor import client as client_module
from drivers.canmotor import errors, protocol
from drivers.canmotor.client import CanMotorClient
from drivers.canmotor.config import AxisConfig, CanBusConfig, axes_for
from drivers.canmotor.errors import (
    AxisLostError,
    BusLostError,
    BusOpenError,
    BusSendError,
    CanMotorError,
    ClientClosedError,
    ProtocolError,
    RequestTimeoutError,
)
from sim_backends.canmotor import ControllerConfig, SimulatedMotorControllers

NODES = (0, 1)
AXIS = AxisConfig(node_id=0, heartbeat_wait_s=1.0, state_timeout_s=1.0, request_timeout_s=0.05)


@pytest.fixture
def channel() -> str:
    return f"canmotor-contract-{uuid.uuid4().hex}"


def _client(channel: str | None, **kwargs: object) -> CanMotorClient:
    """A client not yet open on a virtual bus (``None``: an slcan adapter that is not there)."""
    bus = (CanBusConfig("virtual", channel) if channel is not None
           else CanBusConfig("slcan", "/dev/jetbridge-no-such-adapter", sleep_after_open=0.0))
    return CanMotorClient(bus, axes_for(list(NODES), AXIS), **kwargs)  # type: ignore[arg-type]


def test_every_error_derives_from_the_driver_root() -> None:
    classes = [c for _, c in inspect.getmembers(errors, inspect.isclass)
               if issubclass(c, BaseException) and c.__module__ == errors.__name__]
    assert len(classes) >= 10
    assert all(issubclass(c, DriverError) for c in classes)
    for lost in (BusLostError, BusOpenError, BusSendError, AxisLostError):
        assert issubclass(lost, LinkLostError) and issubclass(lost, CanMotorError)
    assert issubclass(ProtocolError, ValueError)
    for name in ("BusOpenError", "BusSendError", "NodeNotFoundError", "BringUpError", "RequestTimeoutError",
                 "StateNotConfirmedError"):  # the client module's names still work
        assert getattr(client_module, name) is getattr(errors, name)


def test_open_returns_the_client_and_close_is_idempotent(channel: str) -> None:
    client = _client(channel)
    assert isinstance(client, DriverClient) and not client.is_open and client.closed
    assert client.open() is client and client.is_open and not client.closed
    assert client.open() is client and client.is_open  # a second open is a no-op
    client.close()
    assert not client.is_open
    client.close()
    assert not client.is_open
    assert client.open() is client and client.is_open  # a client made on a configuration opens again
    client.close()


def test_unreachable_bus_is_a_lost_link() -> None:
    client = _client(None)
    with pytest.raises(BusOpenError, match="no-such-adapter") as ei:
        client.open()
    assert isinstance(ei.value, LinkLostError) and not client.is_open
    with pytest.raises(LinkLostError):
        CanMotorClient(CanBusConfig("slcan", "/dev/jetbridge-no-such-adapter", sleep_after_open=0.0),
                       axes_for(list(NODES), AXIS)).open()


def test_operations_on_a_client_not_open_and_unanswered_are_driver_errors(channel: str) -> None:
    client = _client(channel)
    with pytest.raises(ClientClosedError, match="not open"):
        client.request(0, "Get_Error")
    with pytest.raises(ClientClosedError):
        _ = client.bus
    with client, pytest.raises(RequestTimeoutError):  # nobody on the bus answers
        client.request(0, "Get_Error")
    with pytest.raises(ClientClosedError, match="closed"):
        client.bring_up()
    assert client.send_velocities() == 0  # nothing is streamed by a closed client


def test_a_client_on_an_open_bus_and_from_endpoint_are_open_at_once(channel: str) -> None:
    opened = CanMotorClient(CanBusConfig("virtual", channel), axes_for(list(NODES), AXIS)).open()
    assert isinstance(opened, CanMotorClient) and opened.is_open
    opened.close()
    bus = can.Bus(interface="virtual", channel=channel)
    on_bus = CanMotorClient(bus, axes_for(list(NODES), AXIS), background=False, clock=SimClock())
    assert on_bus.is_open and on_bus.open() is on_bus
    with on_bus:
        assert on_bus.is_open
    assert not on_bus.is_open
    with pytest.raises(ClientClosedError, match="make a new client"):  # its bus was shut down with it
        on_bus.open()
    endpoint = CanMotorClient.from_endpoint({"can": {"interface": "virtual", "channel": channel}, "nodes": [0]})
    assert endpoint.is_open and endpoint.nodes == (0,)
    endpoint.close()


@pytest.fixture
def controllers(channel: str) -> Iterator[tuple[SimClock, SimulatedMotorControllers]]:
    clock = SimClock()
    sims = SimulatedMotorControllers.create(can.Bus(interface="virtual", channel=channel), NODES,
                                            config=ControllerConfig(watchdog_timeout_s=0.5), clock=clock,
                                            owns_bus=True)
    sims.follow(clock)
    try:
        yield clock, sims
    finally:
        sims.close()


def test_a_silent_axis_is_a_lost_link(channel: str, controllers: tuple[SimClock, SimulatedMotorControllers]) -> None:
    clock, _sims = controllers
    with CanMotorClient(CanBusConfig("virtual", channel), axes_for(list(NODES), AXIS), clock=clock,
                        background=False) as client:
        client.bring_up()
        client.health().check()  # safe: nothing raised
        other = can.Bus(interface="virtual", channel=channel)
        try:
            other.send(protocol.to_message(1, "Reboot", Action=0))  # node 1 goes silent for 0.5 s
        finally:
            other.shutdown()
        for _ in range(40):
            clock.sleep(0.01)
            client.service()
        with pytest.raises(AxisLostError, match="node 1: lost") as ei:
            client.health().check()
        assert isinstance(ei.value, LinkLostError)
        client.stop_stream()
        for _ in range(70):  # node 0's watchdog disarms it: out of closed loop, not lost
            clock.sleep(0.01)
            client.service()
        with pytest.raises(CanMotorError, match="node 0") as e0:
            client.health(0).check()
        assert not isinstance(e0.value, LinkLostError)
