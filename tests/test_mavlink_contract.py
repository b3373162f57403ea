"""The MAVLink client under the one driver contract (``drivers.base``): the error root, a lost link
as a LinkLostError, open() → self, an idempotent close(), is_open and the context manager."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any
from unittest import mock

import pytest

import drivers.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from drivers import base
from drivers.mavlink import errors
from drivers.mavlink.client import MavlinkClient, MavlinkConfig
from hil.process import free_udp_port
from sim_backends.quad import AutopilotConfig, PointMassVehicle, SimulatedAutopilot


@pytest.mark.parametrize("name", ["NotOpenError", "LinkLostError", "ConnectionLostError", "AutopilotNotFoundError",
                                  "CommandError", "CommandTimeoutError", "CommandDeniedError",
                                  "CommandUnsupportedError", "ParameterError", "SigningKeyError"])
def test_every_error_has_the_shared_root(name: str) -> None:
    cls = getattr(errors, name)
    assert issubclass(cls, errors.MavlinkError) and issubclass(cls, base.DriverError)


def test_a_gone_link_is_a_link_lost_error() -> None:
    for cls in (errors.LinkLostError, errors.ConnectionLostError, errors.AutopilotNotFoundError):
        assert issubclass(cls, base.LinkLostError)
    for cls in (errors.CommandError, errors.ParameterError, errors.SigningKeyError, errors.NotOpenError):
        assert not issubclass(cls, base.LinkLostError)


def test_open_returns_the_client_close_is_idempotent_and_context_manager() -> None:
    client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}"))
    assert isinstance(client, base.DriverClient) and not client.is_open
    client.close()  # closing a client never opened is a no-op
    assert client.open() is client and client.is_open
    threads = {t.name for t in threading.enumerate()}
    assert {"mavlink-rx", "mavlink-tx"} <= threads
    assert client.open() is client  # no-op when open
    client.close()
    client.close()
    assert not client.is_open
    assert not any(t.name in ("mavlink-rx", "mavlink-tx") and t.is_alive() for t in client._threads)
    with MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}")) as c:
        assert c.is_open
    assert not c.is_open


def test_an_operation_on_a_closed_client_is_a_driver_error() -> None:
    client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}"))
    with pytest.raises(errors.NotOpenError, match="not open"):
        client.arm()
    with pytest.raises(base.DriverError):
        client.get_param("MIS_TAKEOFF_ALT")


def test_an_endpoint_that_cannot_be_opened_is_a_link_lost_error(tmp_path: Path) -> None:
    client = MavlinkClient(MavlinkConfig(connection=f"{tmp_path / 'no-such-tty'},57600"))
    with pytest.raises(errors.ConnectionLostError, match="cannot open") as info:
        client.open()
    assert isinstance(info.value, base.LinkLostError) and not client.is_open


def test_a_refused_signing_key_leaves_the_client_closed(tmp_path: Path) -> None:
    client = MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}",
                                         signing_key_file=str(tmp_path / "missing.key")))
    with pytest.raises(errors.SigningKeyError):
        client.open()
    assert not client.is_open and not client._threads


def test_no_autopilot_is_a_link_lost_error() -> None:
    with MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}")) as client, \
            pytest.raises(base.LinkLostError, match="no heartbeat"):
        client.wait_for_autopilot(0.3)


def test_a_silent_autopilot_is_a_link_lost_error() -> None:
    port = free_udp_port()
    vehicle = PointMassVehicle()
    pilot = SimulatedAutopilot(vehicle, f"udpout:127.0.0.1:{port}", AutopilotConfig(estimator_warmup_s=0.2))
    stop = threading.Event()
    thread = threading.Thread(target=pilot.run, args=(stop,), kwargs={"period": 0.01}, daemon=True)
    thread.start()
    try:
        with MavlinkClient(MavlinkConfig(connection=f"udpin:127.0.0.1:{port}", link_timeout_s=0.5)) as client:
            client.wait_for_autopilot(5.0)
            client.require_link()
            pilot.responsive = False
            client.wait_for(lambda: not client.link_alive(), 5.0, "link lost")
            with pytest.raises(errors.LinkLostError, match="nothing from the autopilot") as info:
                client.require_link()
            assert isinstance(info.value, base.LinkLostError)
            assert not isinstance(info.value, errors.ConnectionLostError) and client.connection_error is None
    finally:
        stop.set()
        thread.join(2.0)
        pilot.close()


def test_a_failing_connection_under_the_receive_thread_is_reported_as_lost() -> None:
    conn = mock.MagicMock()
    conn.recv_match.side_effect = OSError(5, "Input/output error")

    def connect(*_args: Any, **_kwargs: Any) -> Any:
        return conn

    client = MavlinkClient(MavlinkConfig(connection="/dev/ttyTHS2,921600", link_timeout_s=0.2), connect=connect)
    with client:
        deadline = time.monotonic() + 5.0
        while client.connection_error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert client.connection_error is not None and "Input/output error" in client.connection_error
        with pytest.raises(errors.ConnectionLostError, match="Input/output error") as info:
            client.require_link()
        assert isinstance(info.value, base.LinkLostError)
    conn.close.assert_called_once()
    client.close()
    conn.close.assert_called_once()  # idempotent: the connection is closed once
