"""The driver contract (``drivers.base``) over every driver that adopts it.

A driver joins by adding a :class:`Contract` to ``CONTRACTS``: its errors module, the error it
raises for a lost link, and a factory of a client on an endpoint that can be opened (``None``:
one that cannot be reached) plus the call of one operation.
"""

from __future__ import annotations

import inspect
import os
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import ModuleType

import pytest

from drivers.base import DriverClient, DriverError, LinkLostError


@dataclass(frozen=True)
class Contract:
    """How the contract test drives one driver."""

    name: str
    errors: ModuleType
    link_lost: type[DriverError]
    #: endpoint → client (not opened); endpoint None: one that cannot be reached.
    make: Callable[[str | None], DriverClient]
    #: one operation on the client (must raise a DriverError when the client is not open).
    operate: Callable[[DriverClient], object]
    #: a fixture-like generator of an endpoint that opens (no device needs to answer).
    endpoint: Callable[[], Iterator[str]]


def _pty() -> Iterator[str]:
    """A pseudo-terminal's device path: a serial endpoint that opens, with nobody answering."""
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave)
    finally:
        os.close(slave)
        os.close(master)


def _opencr() -> Contract:
    from drivers.opencr import OpenCRClient, PortLostError
    from drivers.opencr import errors as opencr_errors

    def make(endpoint: str | None) -> DriverClient:
        return OpenCRClient(endpoint or "/dev/jetbridge-no-such-port", response_timeout_s=0.02, lock_timeout_s=0.5)

    return Contract("opencr", opencr_errors, PortLostError, make, lambda c: c.read_state(), _pty)  # type: ignore[attr-defined]


def _udp_port() -> Iterator[str]:
    """A MAVLink UDP endpoint on loopback that opens, with no autopilot behind it."""
    from hil.process import free_udp_port

    yield f"udpin:127.0.0.1:{free_udp_port()}"


def _mavlink() -> Contract:
    import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
    from drivers.mavlink import errors as mavlink_errors
    from drivers.mavlink.client import MavlinkClient, MavlinkConfig

    def make(endpoint: str | None) -> DriverClient:
        return MavlinkClient(MavlinkConfig(connection=endpoint or "/dev/jetbridge-no-such-tty,57600",
                                           command_timeout_s=0.05, command_retries=1))

    return Contract("mavlink", mavlink_errors, mavlink_errors.ConnectionLostError, make,
                    lambda c: c.arm(), _udp_port)  # type: ignore[attr-defined]


def _virtual_can() -> Iterator[str]:
    """A python-can virtual channel of its own: a bus that opens, with no controller on it."""
    yield f"contract-{uuid.uuid4().hex}"


def _canmotor() -> Contract:
    from drivers.canmotor import errors as canmotor_errors
    from drivers.canmotor.client import CanMotorClient
    from drivers.canmotor.config import AxisConfig, CanBusConfig, axes_for

    def make(endpoint: str | None) -> DriverClient:
        bus = (CanBusConfig("virtual", endpoint) if endpoint is not None
               else CanBusConfig("slcan", "/dev/jetbridge-no-such-adapter", sleep_after_open=0.0))
        return CanMotorClient(bus, axes_for([0, 1], AxisConfig(node_id=0, request_timeout_s=0.05)))

    return Contract("canmotor", canmotor_errors, canmotor_errors.BusLostError, make,
                    lambda c: c.request(0, "Get_Error"), _virtual_can)  # type: ignore[attr-defined]


def _lidar() -> Contract:
    from drivers.lidar import errors as lidar_errors
    from drivers.lidar.client import RplidarClient

    def make(endpoint: str | None) -> DriverClient:
        return RplidarClient(endpoint or "/dev/jetbridge-no-such-port", timeout_s=0.05)

    return Contract("lidar", lidar_errors, lidar_errors.LidarPortLostError, make, lambda c: c.get_info(),  # type: ignore[attr-defined]
                    _pty)


CONTRACTS = [_opencr(), _mavlink(), _canmotor(), _lidar()]


@pytest.fixture(params=CONTRACTS, ids=lambda c: c.name)
def contract(request: pytest.FixtureRequest) -> Contract:
    return request.param


@pytest.fixture
def endpoint(contract: Contract) -> Iterator[str]:
    yield from contract.endpoint()


def test_every_error_derives_from_the_root(contract: Contract) -> None:
    classes = [c for _, c in inspect.getmembers(contract.errors, inspect.isclass)
               if issubclass(c, BaseException) and c.__module__ == contract.errors.__name__]
    assert classes, f"{contract.name}: no error classes found"
    for cls in classes:
        assert issubclass(cls, DriverError), f"{cls.__qualname__} does not derive from DriverError"
    assert issubclass(contract.link_lost, LinkLostError)


def test_open_returns_the_client_and_close_is_idempotent(contract: Contract, endpoint: str) -> None:
    client = contract.make(endpoint)
    assert isinstance(client, DriverClient) and not client.is_open
    assert client.open() is client and client.is_open
    assert client.open() is client and client.is_open  # a second open is a no-op
    client.close()
    assert not client.is_open
    client.close()  # closing twice is fine
    assert not client.is_open


def test_context_manager_opens_and_always_closes(contract: Contract, endpoint: str) -> None:
    client = contract.make(endpoint)
    with client as entered:
        assert entered is client and client.is_open
    assert not client.is_open
    with pytest.raises(RuntimeError, match="inside"), client:
        raise RuntimeError("inside")
    assert not client.is_open


def test_unreachable_endpoint_is_a_lost_link(contract: Contract) -> None:
    client = contract.make(None)
    with pytest.raises(LinkLostError) as ei:
        client.open()
    assert isinstance(ei.value, contract.link_lost) and isinstance(ei.value, DriverError)
    assert not client.is_open


def test_operation_on_a_closed_client_is_a_driver_error(contract: Contract, endpoint: str) -> None:
    client = contract.make(endpoint)
    with pytest.raises(DriverError):
        contract.operate(client)
    with client:
        pass
    with pytest.raises(DriverError):
        contract.operate(client)


def test_an_unanswered_operation_is_a_driver_error(contract: Contract, endpoint: str) -> None:
    with contract.make(endpoint) as client, pytest.raises(DriverError):
        contract.operate(client)
