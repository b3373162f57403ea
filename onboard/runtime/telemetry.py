"""Telemetry log: every command sent and every state read, as MCAP with JSON messages.

One channel per topic (``/mwor/cmd``, ``/mwor/state``, ...), message encoding ``json``, with a
jsonschema schema registered on the topic's first message (inferred from that payload unless one
is given with ``add_topic``). ``log_time`` = ``publish_time`` = wall time in ns.

Crash safety: the file is written unchunked (every record goes straight to the file in order)
and flushed to the OS at least every ``flush_interval`` s, on ``log`` calls and from a timer
thread, so a SIGKILLed process loses at most the records of its last ``flush_interval`` s.
``read_telemetry`` reads such a file (no summary, no footer, maybe a cut record) up to its last
complete record.

Rotation (``RotationPolicy``, off by default): the log closes its file properly (summary, footer)
and goes on in the next one, ``NAME.0001.mcap``, ``NAME.0002.mcap``, ... (the first file keeps the
configured ``NAME.mcap``), by size and by age; a disk budget deletes the oldest files of the run.
``telemetry_files`` lists a log's files in order, ``read_telemetry_series`` reads them all. See
docs/telemetry.md.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO, NamedTuple

from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, McapRecord, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from core.clock import Clock
from core.jsonutil import json_default, to_jsonable

if TYPE_CHECKING:
    from onboard.runtime.live import LiveServer

__all__ = ["RotationPolicy", "TelemetryRecord", "TelemetryWriter", "read_telemetry", "read_telemetry_series",
           "rotated_path", "telemetry_files"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_DATA_END = 0x0F
_SEP = (",", ":")
_MB = 1_000_000
_log = logging.getLogger("jetbridge.telemetry")

# Bytes an unchunked, unindexed MCAP file adds at close besides the schema and channel records it
# repeats in its summary: DataEnd (13), Statistics (55 + 10 per channel), three SummaryOffsets (26
# each), Footer (29) and the closing magic (8).
_SUMMARY_FIXED = 13 + 55 + 3 * 26 + 29 + len(_MAGIC)
_STATISTICS_PER_CHANNEL = 10
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log and publish time


@dataclass(frozen=True)
class RotationPolicy:
    """When the telemetry log goes on in a new file, and how much disk its files may take.

    ``max_bytes``: a file is closed before a message would take it (with its summary and footer)
    past this size; ``max_age_s``: a file is closed at the first message logged this long (s) after
    it was opened; ``budget_bytes``: after each rotation the oldest closed files of the run are
    deleted until they and a full current file (``max_bytes``) fit in it, so the log never takes
    more (needs ``max_bytes`` <= ``budget_bytes``). Unset = no such limit.
    """

    max_bytes: int | None = None
    max_age_s: float | None = None
    budget_bytes: int | None = None

    def __post_init__(self) -> None:
        for name in ("max_bytes", "max_age_s", "budget_bytes"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if self.budget_bytes is not None:
            if self.max_bytes is None:
                raise ValueError("a disk budget needs a size limit per file (max_bytes) to keep to it")
            if self.max_bytes > self.budget_bytes:
                raise ValueError(f"max_bytes ({self.max_bytes}) must not exceed budget_bytes ({self.budget_bytes})")

    @classmethod
    def from_config(cls, rotate_mb: float | None, rotate_s: float | None,
                    budget_mb: float | None) -> RotationPolicy | None:
        """The policy of the ``[output]`` settings (MB = 10⁶ bytes, s); None when all are unset."""
        if rotate_mb is None and rotate_s is None and budget_mb is None:
            return None
        return cls(None if rotate_mb is None else int(rotate_mb * _MB), rotate_s,
                   None if budget_mb is None else int(budget_mb * _MB))


def rotated_path(path: str | Path, index: int) -> Path:
    """The ``index``-th file after the first of the log ``path``: ``NAME.0001.mcap`` for index 1."""
    p = Path(path)
    return p.with_name(f"{p.stem}.{index:04d}{p.suffix}")


def _rotated_siblings(path: Path) -> list[tuple[int, Path]]:
    pattern = re.compile(rf"^{re.escape(path.stem)}\.(\d{{4,}}){re.escape(path.suffix)}$")
    found = []
    if path.parent.is_dir():
        for p in path.parent.iterdir():
            m = pattern.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
    return sorted(found)


def telemetry_files(path: str | Path) -> list[Path]:
    """The files of the log ``path`` that exist, oldest first: ``path`` itself, then ``NAME.0001.mcap``, ..."""
    p = Path(path)
    return ([p] if p.exists() else []) + [f for _, f in _rotated_siblings(p)]


def read_telemetry_series(path: str | Path) -> Iterator[TelemetryRecord]:
    """Records of every file of the log ``path`` (:func:`telemetry_files`), in order."""
    for f in telemetry_files(path):
        yield from read_telemetry(f)


def _record_size(record: McapRecord) -> int:
    builder = RecordBuilder()
    record.write(builder)
    return len(builder.end())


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
    metadata record named "jetbridge" (e.g. robot, software version, config hash), in every file.
    ``rotation``: go on in ``NAME.0001.mcap``, ... by size and age within a disk budget (see
    :class:`RotationPolicy`); with one, a new run keeps the files earlier runs left (a daemon
    restarted after a crash keeps the crashed run's log): it goes on in the next free
    ``NAME.NNNN.mcap`` and the budget counts those files too, deleting the oldest first. Without
    rotation ``NAME.mcap`` is overwritten and no other file is touched. ``live``: a
    :class:`~onboard.runtime.live.LiveServer` that every message is republished on as it is written;
    the writer closes it on :meth:`close`.
    """

    def __init__(
        self,
        path: str | Path,
        clock: Clock | None = None,
        *,
        flush_interval: float = 0.5,
        fsync: bool = False,
        metadata: Mapping[str, str] | None = None,
        rotation: RotationPolicy | None = None,
        live: LiveServer | None = None,
    ) -> None:
        if not flush_interval > 0.0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval}")
        self.path = Path(path)
        self.flush_interval = flush_interval
        self.rotation = rotation
        self.live = live
        self._wall = clock.wall if clock is not None else time.time
        self._fsync = fsync
        self._metadata = {str(k): str(v) for k, v in metadata.items()} if metadata else None
        self._lock = threading.Lock()
        #: topic → (schema name, schema JSON bytes), in registration order (re-registered in each file)
        self._topics: dict[str, tuple[str, bytes]] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._closed_files: deque[tuple[Path, int]] = deque()  # this run's closed files and their sizes
        self._index = 0
        self._dirty = False
        self._closed = False
        first = self.path
        if rotation is not None:
            earlier = telemetry_files(self.path)
            for f in earlier:
                with contextlib.suppress(OSError):
                    self._closed_files.append((f, f.stat().st_size))
            siblings = _rotated_siblings(self.path)
            if earlier:
                self._index = (siblings[-1][0] if siblings else 0) + 1
                first = rotated_path(self.path, self._index)
        self._first_index = self._index
        self._open_file(first)
        if rotation is not None:
            self._keep_budget()
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._timer_loop, name=f"telemetry-flush:{self.path.name}",
                                       daemon=True)
        self._timer.start()

    # -- public -------------------------------------------------------------------------------

    @property
    def current_path(self) -> Path:
        """The file being written now (``path`` until the first rotation)."""
        return self._current

    @property
    def rotations(self) -> int:
        """Files this run closed by rotation so far."""
        return self._index - self._first_index

    def add_topic(self, topic: str, schema: Mapping[str, Any] | None = None, *, schema_name: str | None = None) -> int:
        """Register ``topic`` with a jsonschema (``{}`` = any JSON) named ``schema_name`` (default: the
        topic's, ``/mwor/cmd`` → ``mwor.cmd``) ahead of its first message; returns the channel id. A
        topic already registered keeps its schema. ``log`` does this itself with an inferred schema."""
        with self._lock:
            return self._add_topic_locked(topic, schema if schema is not None else {}, schema_name)

    def log(self, topic: str, payload: Mapping[str, Any], t: float | None = None) -> None:
        """Append ``payload`` (JSON-able; numpy values converted) on ``topic`` at wall time ``t``
        (UNIX s; default now)."""
        try:
            data = json.dumps(payload, separators=_SEP, allow_nan=False, default=json_default).encode()
        except ValueError:  # NaN/inf somewhere: standard JSON has no such numbers -> null
            data = json.dumps(to_jsonable(payload), separators=_SEP).encode()
        self._append(topic, data, t, payload)

    def log_json(self, topic: str, data: bytes, t: float | None = None) -> None:
        """Append one message already encoded as a JSON object (UTF-8 ``data``, not checked) on
        ``topic``, registered first with :meth:`add_topic`; for large messages built faster than
        ``json.dumps`` would encode them (a base64 blob spliced in)."""
        if topic not in self._channels:
            raise ValueError(f"register {topic} with add_topic before logging encoded JSON on it")
        self._append(topic, data, t, None)

    def _append(self, topic: str, data: bytes, t: float | None, payload: Mapping[str, Any] | None) -> None:
        if t is None:
            t = self._wall()
        ns = round(float(t) * 1e9)
        with self._lock:
            if self._closed:
                raise ValueError(f"telemetry log {self.path} is closed")
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._add_topic_locked(topic, infer_schema(topic, payload or {}), None)
            size = _MESSAGE_OVERHEAD + len(data)
            if self.rotation is not None and self._file_messages and self._rotation_due(size):
                self._rotate_locked()
            seq = self._seq[cid] = self._seq[cid] + 1
            self._writer.add_message(cid, log_time=ns, data=data, publish_time=ns, sequence=seq)
            self._bytes += size
            self._file_messages += 1
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_interval:
                self._flush_now()
            registered = self._topics[topic] if self.live is not None else None
        if registered is not None and self.live is not None:
            self.live.publish(topic, *registered, data, ns)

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
            self._finish_file()
        if self.live is not None:
            self.live.close()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _open_file(self, path: Path) -> None:
        """Start ``path`` as the current file: header, metadata, every topic known so far."""
        self._current = path
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 (closed in _finish_file())
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE,
                              index_types=IndexType.NONE)
        self._writer.start(profile="", library="jetbridge")
        if self._metadata:
            self._writer.add_metadata("jetbridge", self._metadata)
        self._bytes = self._file.tell()  # what the header and metadata took (both written through)
        self._summary_bytes = _SUMMARY_FIXED
        self._file_messages = 0
        self._opened_at = time.monotonic()
        topics, self._topics, self._channels = self._topics, {}, {}
        for topic, (name, schema) in topics.items():
            self._register_locked(topic, name, schema)
        self._flush_now()

    def _finish_file(self) -> None:
        try:
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def _add_topic_locked(self, topic: str, schema: Mapping[str, Any], schema_name: str | None) -> int:
        if topic in self._channels:
            return self._channels[topic]
        name = schema_name or topic.strip("/").replace("/", ".") or topic
        return self._register_locked(topic, name, json.dumps(schema).encode())

    def _register_locked(self, topic: str, name: str, schema: bytes) -> int:
        sid = self._writer.register_schema(name=name, encoding="jsonschema", data=schema)
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        records = (_record_size(Schema(id=sid, name=name, encoding="jsonschema", data=schema))
                   + _record_size(Channel(id=cid, schema_id=sid, topic=topic, message_encoding="json", metadata={})))
        self._bytes += records
        self._summary_bytes += records + _STATISTICS_PER_CHANNEL  # repeated in the summary
        self._topics[topic] = (name, schema)
        self._channels[topic] = cid
        self._seq.setdefault(cid, 0)
        return cid

    def _rotation_due(self, size: int) -> bool:
        policy = self.rotation
        assert policy is not None
        if policy.max_bytes is not None and self._bytes + size + self._summary_bytes > policy.max_bytes:
            return True
        return policy.max_age_s is not None and time.monotonic() - self._opened_at >= policy.max_age_s

    def _rotate_locked(self) -> None:
        """Close the current file whole and go on in the next; then keep to the disk budget."""
        closed = self._current
        self._finish_file()
        self._closed_files.append((closed, closed.stat().st_size))
        self._index += 1
        try:
            self._open_file(rotated_path(self.path, self._index))
        except OSError:
            self._closed = True  # nothing left open to write to: later calls say so
            raise
        self._keep_budget()

    def _keep_budget(self) -> None:
        policy = self.rotation
        assert policy is not None
        if policy.budget_bytes is None or policy.max_bytes is None:
            return
        total = sum(size for _, size in self._closed_files)
        while self._closed_files and total + policy.max_bytes > policy.budget_bytes:
            oldest, size = self._closed_files.popleft()
            try:
                oldest.unlink(missing_ok=True)
            except OSError as exc:
                _log.warning("cannot delete an old telemetry file", extra={"file": str(oldest), "error": str(exc)})
            total -= size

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
