"""The telemetry live: a Foxglove WebSocket server that republishes every telemetry message.

A laptop on the robot's network opens Foxglove, connects to ``ws://ROBOT:PORT`` and sees the same
topics the MCAP log holds (the Foxglove schemas draw the robot, its scan, map and camera without a
layout), as they are written. The server is the ``foxglove-sdk`` package's (the ``live`` extra);
the daemon's ``[output] live_port`` turns it on (docs/telemetry.md, "Live view").

Publishing never blocks the writer: a message goes out only while a client subscribes to its
topic, and the SDK queues it per client (a slow client loses messages, the control loop waits for
nothing).
"""

from __future__ import annotations

import threading
from typing import Any

__all__ = ["LiveServer", "LiveServerError"]


class LiveServerError(RuntimeError):
    """The live server cannot start (the SDK missing, the port taken)."""


class LiveServer:
    """A Foxglove WebSocket server on ``host:port`` (``port`` 0: one the OS picks, see :attr:`port`)
    with its own logging context, so nothing else in the process publishes on it."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "jetbridge") -> None:
        try:
            import foxglove
        except ImportError as exc:
            raise LiveServerError("the live view needs the 'live' extra (pip install 'jetbridge[live]')") from exc
        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        except Exception as exc:  # the SDK raises its own error types (address in use, bad host)
            raise LiveServerError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.host = host
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._closed = False

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, topic: str, schema_name: str, schema: bytes, data: bytes, log_time_ns: int) -> None:
        """Republish one JSON-encoded message (``data``) of ``topic``, whose jsonschema is ``schema``
        named ``schema_name``; the channel is advertised on first use. A no-op once closed."""
        with self._lock:
            if self._closed:
                return
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._foxglove.Channel(
                    topic, schema=self._foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema),
                    message_encoding="json", context=self._context)
                self._channels[topic] = channel
        if channel.has_sinks():
            channel.log(data, log_time=log_time_ns)

    def close(self) -> None:
        """Stop the server (idempotent); connected clients are disconnected."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._server.stop()
