"""The telemetry's live view (``onboard.runtime.live``): a Foxglove WebSocket server that a plain
WebSocket client, speaking the protocol from its specification (``websocket-client``, not the SDK's
own client), connects to, subscribes on and decodes; every message it gets is the one the MCAP log
holds. Then the MWOR daemon driving the simulated OpenCR serves it, a taken port leaves the daemon
driving, and a live view without a log is a configuration error."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import websocket
from mcap.reader import make_reader

from core.clock import SimClock
from onboard.daemons.mwor import MworConfig, MworDaemon, OpenCRLinkConfig, OutputConfig, SafetyConfig, TrajectoryConfig
from onboard.runtime import foxglove, lifecycle
from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.live import LiveServer
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from onboard.runtime.telemetry import TelemetryWriter, read_telemetry
from sim_backends.mwor_sim import LockstepMworSimulator

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01  # server → client binary opcode: u32 subscription id, u64 log time (ns), payload


@dataclass(frozen=True)
class LiveMessage:
    topic: str
    log_time_ns: int
    payload: dict[str, Any]


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol, as much as a viewer needs: read the
    advertised channels, subscribe by topic, decode message data."""

    def __init__(self, url: str, timeout_s: float = 5.0) -> None:
        self.ws = websocket.create_connection(url, subprotocols=[SUBPROTOCOL], timeout=timeout_s)
        assert self.ws.getsubprotocol() == SUBPROTOCOL
        self.channels: dict[str, dict[str, Any]] = {}  # topic → advertised channel
        self.server_info: dict[str, Any] | None = None
        self._subscriptions: dict[int, str] = {}  # subscription id → topic

    def _handle_text(self, text: str) -> None:
        if not text:  # websocket-client's recv gives "" for the server's close frame
            raise websocket.WebSocketConnectionClosedException("the server closed the connection")
        message = json.loads(text)
        if message["op"] == "serverInfo":
            self.server_info = message
        elif message["op"] == "advertise":
            self.channels.update({c["topic"]: c for c in message["channels"]})

    def wait_for_channels(self, *topics: str, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not set(topics) <= set(self.channels):
            assert time.monotonic() < deadline, f"never advertised: {set(topics) - set(self.channels)}"
            frame = self.ws.recv()
            assert isinstance(frame, str), "message data before any subscription"
            self._handle_text(frame)

    def subscribe(self, *topics: str) -> None:
        subscriptions = []
        for topic in topics:
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = topic
            subscriptions.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def receive(self) -> LiveMessage | None:
        """The next message's data (None for a text frame, which is handled)."""
        frame = self.ws.recv()
        if isinstance(frame, str):
            self._handle_text(frame)
            return None
        assert frame[0] == OP_MESSAGE_DATA, f"unexpected binary opcode {frame[0]:#x}"
        sub_id, log_time_ns = struct.unpack_from("<IQ", frame, 1)
        assert sub_id in self._subscriptions, f"data for subscription {sub_id}, never asked for"
        return LiveMessage(self._subscriptions[sub_id], log_time_ns, json.loads(frame[13:]))

    def close(self) -> None:
        self.ws.close()


def _logged(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """(topic, log time in ns) → payload of every message of the MCAP log."""
    with open(path, "rb") as f:
        return {(channel.topic, message.log_time): json.loads(message.data)
                for _schema, channel, message in make_reader(f).iter_messages()}


def test_a_subscribed_client_decodes_what_the_log_holds(tmp_path: Path) -> None:
    live = LiveServer(0)
    writer = TelemetryWriter(tmp_path / "t.mcap", live=live)
    t0 = 1_700_000_000.0
    writer.log("/mwor/cmd", {"vx": 0.0, "vy": 0.0, "wz": 0.0}, t=t0)  # advertised before anyone connects
    foxglove.publish(writer, "/mwor/pose", "foxglove.PoseInFrame",
                     foxglove.pose_in_frame(t0, foxglove.FRAME_WORLD, 0.0, 0.0, yaw=0.0), t0)
    client = FoxgloveClient(live.url)
    try:
        client.wait_for_channels("/mwor/cmd", "/mwor/pose")
        assert client.server_info is not None and client.server_info["name"] == "jetbridge"
        pose_channel = client.channels["/mwor/pose"]
        assert (pose_channel["schemaName"], pose_channel["encoding"], pose_channel["schemaEncoding"]) == \
            ("foxglove.PoseInFrame", "json", "jsonschema")
        assert json.loads(pose_channel["schema"]) == foxglove.SCHEMAS["foxglove.PoseInFrame"]
        client.subscribe("/mwor/pose")  # not /mwor/cmd: its messages must not come
        time.sleep(0.3)  # the subscription reaches the server
        for i in range(1, 21):
            t = t0 + 0.05 * i
            writer.log("/mwor/cmd", {"vx": 0.01 * i, "vy": 0.0, "wz": -0.02 * i}, t=t)
            foxglove.publish(writer, "/mwor/pose", "foxglove.PoseInFrame",
                             foxglove.pose_in_frame(t, foxglove.FRAME_WORLD, 0.1 * i, -0.05 * i, yaw=0.01 * i), t)
        received: list[LiveMessage] = []
        while len(received) < 20:
            message = client.receive()
            if message is not None:
                received.append(message)
    finally:
        writer.close()  # closes the server too
        client.close()
    assert {m.topic for m in received} == {"/mwor/pose"}
    logged = _logged(tmp_path / "t.mcap")
    for i, message in enumerate(received, start=1):
        assert message.log_time_ns == round((t0 + 0.05 * i) * 1e9)
        assert message.payload == logged[("/mwor/pose", message.log_time_ns)]
        assert message.payload["pose"]["position"]["x"] == pytest.approx(0.1 * i)
    with pytest.raises((ConnectionError, OSError, websocket.WebSocketException)):
        FoxgloveClient(live.url, timeout_s=2.0)


def test_publishing_after_close_is_a_no_op() -> None:
    live = LiveServer(0)
    live.close()
    live.close()
    live.publish("/x", "x", b"{}", b"{}", 0)


def _no_realtime(_cfg: RealtimeConfig) -> RealtimeStatus:
    return RealtimeStatus("other", 0, False, "not applied in this test")


def _mwor_config(sim: LockstepMworSimulator, output: OutputConfig) -> MworConfig:
    return MworConfig(
        opencr=OpenCRLinkConfig(port=sim.serial_path, response_timeout_s=0.2),  # a busy test machine
        trajectory=TrajectoryConfig(kind="line", duration=1.5, start_delay_s=0.2, speed=0.2),
        safety=SafetyConfig(when_done="exit"),
        output=output,
    )


def test_the_mwor_daemon_serves_its_telemetry_live_while_it_drives(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lifecycle, "apply_realtime", _no_realtime)
    clock = SimClock()  # lockstep: the daemon's loop waits while the client subscribes
    sim = LockstepMworSimulator(clock).start()
    subscribed = threading.Event()
    received: list[LiveMessage] = []
    failures: list[BaseException] = []
    daemon: MworDaemon | None = None

    def viewer(url: str) -> None:
        try:
            client = FoxgloveClient(url)
            try:
                client.wait_for_channels("/mwor/pose", "/mwor/cmd")
                client.subscribe("/mwor/pose", "/mwor/cmd")
                time.sleep(0.3)
                subscribed.set()
                while True:
                    message = client.receive()
                    if message is not None:
                        received.append(message)
            except (websocket.WebSocketConnectionClosedException, ConnectionError, OSError):
                return  # the daemon stopped: its server closed the connection
            finally:
                client.close()
        except BaseException as exc:
            failures.append(exc)
            subscribed.set()

    def listener(_t_old: float, t_new: float) -> None:  # in the daemon's loop thread
        if t_new >= 0.5 and not subscribed.is_set():
            assert daemon is not None
            url = daemon.health.fields["live"]["url"]
            threading.Thread(target=viewer, args=(url,), daemon=True).start()
            subscribed.wait(10.0)

    try:
        daemon = MworDaemon(_mwor_config(sim, OutputConfig(telemetry=tmp_path / "mwor.mcap", live_port=0)),
                            clock=clock)
        clock.add_listener(listener)
        assert daemon.run() == 0, daemon.last_error
    finally:
        sim.close()
    deadline = time.monotonic() + 5.0
    while not failures and time.monotonic() < deadline and not any(m.topic == "/mwor/cmd" for m in received):
        time.sleep(0.05)
    assert not failures, failures
    logged = _logged(tmp_path / "mwor.mcap")
    by_topic = {topic: [m for m in received if m.topic == topic] for topic in ("/mwor/pose", "/mwor/cmd")}
    # 1.3 s of the run after the subscription: poses at 20 Hz, commands at the 50 Hz loop
    assert len(by_topic["/mwor/pose"]) >= 15 and len(by_topic["/mwor/cmd"]) >= 40
    for message in received:
        assert message.payload == logged[(message.topic, message.log_time_ns)]
    assert any(m.payload["body_velocity"][0] > 0.1 for m in by_topic["/mwor/cmd"])  # the line at 0.2 m/s, live


def test_a_taken_port_leaves_the_daemon_driving(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lifecycle, "apply_realtime", _no_realtime)
    clock = SimClock()
    sim = LockstepMworSimulator(clock).start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            port = taken.getsockname()[1]
            output = OutputConfig(telemetry=tmp_path / "mwor.mcap", health=tmp_path / "health.json", live_port=port)
            daemon = MworDaemon(_mwor_config(sim, output), clock=clock)
            assert daemon.run() == 0, daemon.last_error
    finally:
        sim.close()
    assert daemon.commands_sent > 50
    assert f"127.0.0.1:{port}" in json.loads((tmp_path / "health.json").read_text())["live"]["error"]
    assert any(r.topic == "/mwor/cmd" for r in read_telemetry(tmp_path / "mwor.mcap"))


@pytest.mark.parametrize(("output", "message"), [
    ({"live_port": 8765}, "set telemetry too"),
    ({"telemetry": "t.mcap", "live_port": 70000}, "live_port"),
    ({"telemetry": "t.mcap", "live_port": 8765, "live_host": " "}, "live_host"),
])
def test_bad_live_configuration_is_a_config_error(output: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_dict({"opencr": {"port": "/dev/opencr"}, "output": output}, MworConfig)
