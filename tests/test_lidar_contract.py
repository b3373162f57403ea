"""drivers.lidar on the driver contract (``drivers.base``): the error root, a lost port as LinkLostError,
``open()`` returning the client, an idempotent ``close()``, ``is_open``, the context manager, and errors
for operations on a closed client or one nobody answers."""

from __future__ import annotations

import inspect
import os
from collections.abc import Iterator

import pytest

from drivers.base import DriverClient, DriverError, LinkLostError
from drivers.lidar import RplidarClient
from drivers.lidar import errors as lidar_errors


@pytest.fixture
def pty() -> Iterator[str]:
    """A pseudo-terminal's path: a serial endpoint that opens, with nobody answering."""
    master, slave = os.openpty()
    try:
        yield os.ttyname(slave)
    finally:
        os.close(slave)
        os.close(master)


def _client(endpoint: str | None) -> RplidarClient:
    return RplidarClient(endpoint or "/dev/jetbridge-no-such-port", timeout_s=0.05)


def test_every_error_derives_from_the_root() -> None:
    classes = [c for _, c in inspect.getmembers(lidar_errors, inspect.isclass)
               if issubclass(c, BaseException) and c.__module__ == lidar_errors.__name__]
    assert len(classes) == 5 and all(issubclass(c, DriverError) for c in classes)
    assert issubclass(lidar_errors.LidarPortLostError, LinkLostError)


def test_open_close_and_context_manager(pty: str) -> None:
    client = _client(pty)
    assert isinstance(client, DriverClient) and not client.is_open
    assert client.open() is client and client.open() is client and client.is_open
    client.close()
    client.close()
    assert not client.is_open
    with pytest.raises(RuntimeError, match="inside"), client:
        assert client.is_open
        raise RuntimeError("inside")
    assert not client.is_open


def test_unreachable_port_is_a_lost_link() -> None:
    client = _client(None)
    with pytest.raises(LinkLostError) as ei:
        client.open()
    assert isinstance(ei.value, lidar_errors.LidarPortLostError) and not client.is_open


def test_closed_and_unanswered_operations_are_driver_errors(pty: str) -> None:
    client = _client(pty)
    with pytest.raises(DriverError):
        client.get_info()
    with client, pytest.raises(lidar_errors.LidarTimeoutError):
        client.get_info()
    with pytest.raises(DriverError):
        client.get_health()
