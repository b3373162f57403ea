"""Telemetry log: every command sent and every state read, as MCAP with JSON messages.

One channel per topic (``/mwor/cmd``, ``/mwor/state``, ...), message encoding ``json``, with a
jsonschema schema registered on the topic's first message (inferred from that payload unless one
is given with ``add_topic``). ``log_time`` = ``publish_time`` = wall time in ns.

Crash safety: the file is written unchunked (every record goes straight to the file in order)
and flushed to the OS at least every ``flush_interval`` s, on ``log`` calls and from a timer
thread, so a SIGKILLed process loses at most the records of its last ``flush_interval`` s.
``read_telemetry`` reads such a file (no summary, no footer, maybe a cut record) up to its last
complete record. See docs/telemetry.md.
"""

from __future__ import annotations

import io
import json
import os
import struct
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, NamedTuple

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from core.clock import Clock
from core.jsonutil import json_default, to_jsonable

__all__ = ["TelemetryRecord", "TelemetryWriter", "read_telemetry"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_DATA_END = 0x0F
_SEP = (",", ":")


class TelemetryRecord(NamedTuple):
    """One logged message: topic, wall time ``t`` (UNIX s) and decoded JSON payload."""

    topic: str
    t: float
    payload: Any


def _json_type(v: Any) -> dict[str, Any]:
    if isinstance(v, bool):
        return {"type": "boolean"}
    if isinstance(v, int | float):
        return {"type": ["number", "null"]}  # ints and floats mix; NaN is written as null
    if isinstance(v, str):
        return {"type": "string"}
    if isinstance(v, Mapping):
        return {"type": "object", "properties": {str(k): _json_type(x) for k, x in v.items()}}
    if isinstance(v, list):
        return {"type": "array", "items": _json_type(v[0])} if v else {"type": "array"}
    return {}


def infer_schema(topic: str, payload: Mapping[str, Any]) -> dict[str, Any]:
    """jsonschema (draft 2020-12) of a payload, field types taken from an example payload."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": topic,
            **_json_type(to_jsonable(payload))}


class TelemetryWriter:
    """Append-only MCAP telemetry log at ``path`` (thread-safe).

    ``clock`` supplies ``wall()`` for records logged without ``t`` (default: ``time.time``).
    ``flush_interval`` (s) bounds the data lost on a kill; ``fsync=True`` also fsyncs on every
    periodic flush (survives power loss; costs eMMC writes). ``metadata`` is written as an MCAP
    metadata record named "jetbridge" (e.g. robot, software version, config hash).
    """

    def __init__(
        self,
        path: str | Path,
        clock: Clock | None = None,
        *,
        flush_interval: float = 0.5,
        fsync: bool = False,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        if not flush_interval > 0.0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval}")
        self.path = Path(path)
        self.flush_interval = flush_interval
        self._wall = clock.wall if clock is not None else time.time
        self._fsync = fsync
        self._lock = threading.Lock()
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE,
                              index_types=IndexType.NONE)
        self._writer.start(profile="", library="jetbridge")
        if metadata:
            self._writer.add_metadata("jetbridge", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._dirty = False
        self._closed = False
        self._last_flush = time.monotonic()
        self._flush_now()
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._timer_loop, name=f"telemetry-flush:{self.path.name}",
                                       daemon=True)
        self._timer.start()

    # -- public -------------------------------------------------------------------------------

    def add_topic(self, topic: str, schema: Mapping[str, Any] | None = None) -> int:
        """Register ``topic`` with a jsonschema (``{}`` = any JSON) ahead of its first message;
        returns the channel id. ``log`` does this itself with an inferred schema."""
        with self._lock:
            return self._add_topic_locked(topic, schema if schema is not None else {})

    def log(self, topic: str, payload: Mapping[str, Any], t: float | None = None) -> None:
        """Append ``payload`` (JSON-able; numpy values converted) on ``topic`` at wall time ``t``
        (UNIX s; default now)."""
        if t is None:
            t = self._wall()
        try:
            data = json.dumps(payload, separators=_SEP, allow_nan=False, default=json_default)
        except ValueError:  # NaN/inf somewhere: standard JSON has no such numbers -> null
            data = json.dumps(to_jsonable(payload), separators=_SEP)
        ns = round(float(t) * 1e9)
        with self._lock:
            if self._closed:
                raise ValueError(f"telemetry log {self.path} is closed")
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._add_topic_locked(topic, infer_schema(topic, payload))
            seq = self._seq[cid] = self._seq[cid] + 1
            self._writer.add_message(cid, log_time=ns, data=data.encode(), publish_time=ns, sequence=seq)
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_interval:
                self._flush_now()

    def flush(self) -> None:
        """Push everything written so far to the OS (and to disk if ``fsync``)."""
        with self._lock:
            if not self._closed:
                self._flush_now()

    def close(self) -> None:
        """Write the MCAP summary and footer and close the file (idempotent)."""
        self._stop.set()
        if self._timer is not threading.current_thread():
            self._timer.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _add_topic_locked(self, topic: str, schema: Mapping[str, Any]) -> int:
        if topic in self._channels:
            return self._channels[topic]
        sid = self._writer.register_schema(name=topic.strip("/").replace("/", ".") or topic,
                                           encoding="jsonschema", data=json.dumps(schema).encode())
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = cid
        self._seq[cid] = 0
        return cid

    def _flush_now(self) -> None:
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._dirty = False
        self._last_flush = time.monotonic()

    def _timer_loop(self) -> None:
        period = self.flush_interval / 2.0  # flushes within flush_interval of the first dirty write
        while not self._stop.wait(period):
            with self._lock:
                if self._dirty and not self._closed:
                    self._flush_now()


def _complete_records(f: BinaryIO, block: int = 1 << 20) -> Iterator[bytes]:
    """Yield runs of whole MCAP records of the data section (after the magic), stopping at
    DataEnd, at a cut record, or at a record whose length runs past the end of the file."""
    buf = b""
    while True:
        chunk = f.read(block)
        at_eof = len(chunk) == 0
        buf += chunk
        pos, end = 0, len(buf)
        while end - pos >= 9:
            opcode, length = struct.unpack_from("<BQ", buf, pos)
            if opcode == _OP_DATA_END:
                if pos:
                    yield buf[:pos]
                return
            if pos + 9 + length > end:
                break
            pos += 9 + length
        if pos:
            yield buf[:pos]
            buf = buf[pos:]
        if at_eof:
            return


def read_telemetry(path: str | Path) -> Iterator[TelemetryRecord]:
    """Records of a telemetry file in file order: complete files, files still being written,
    and files cut short by a kill (stops at the last whole record; never raises on a cut file).
    Non-JSON channels are skipped. Raises ValueError if the file is not MCAP at all."""
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        magic = f.read(len(_MAGIC))
        if magic != _MAGIC:
            if len(magic) < len(_MAGIC) and _MAGIC.startswith(magic):
                return  # cut before the end of the magic: an empty log
            raise ValueError(f"{path}: not an MCAP file")
        for run in _complete_records(f):
            records = StreamReader(io.BytesIO(run), skip_magic=True).records
            while True:
                try:
                    rec = next(records)
                except (StopIteration, EndOfFile):  # end of this run of whole records
                    break
                except (McapError, struct.error, UnicodeDecodeError):  # corrupt: stop here
                    return
                if isinstance(rec, Channel):
                    if rec.message_encoding == "json":
                        topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in topics:
                    try:
                        payload = json.loads(rec.data)
                    except ValueError:
                        continue
                    yield TelemetryRecord(topics[rec.channel_id], rec.log_time / 1e9, payload)
