"""``jetbridge log export``: a telemetry MCAP as one CSV per topic, or one PNG plot per topic.

Reads every log ``onboard.runtime.telemetry.read_telemetry`` reads: a closed file, one still being
written, and one cut short by a kill (no summary section; read up to the last whole record). Each
JSON payload is flattened to columns: nested fields join their keys with ``.`` and list items
their index (``pose.0``, ``values.goal_velocity``, ``header.stamp.sec``); a field that changes shape
between messages (a scalar that becomes a list, a list that grows) gets every column it ever had,
empty where a message lacks it. Fields holding big blobs (a base64 image or map, any string longer
than ``ExportConfig.max_string_chars``; a list longer than ``max_list_items``) are left out with a
note on stderr, and a topic left with nothing else is skipped.

The export reads the log twice: the first pass finds each topic's columns, the second writes the
rows (or collects the plotted values), so memory stays bounded for long logs. ``--plot`` needs
matplotlib (the ``sim`` extra), imported only when asked for.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import re
import sys
import time
from array import array
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from onboard.runtime.config import bounded
from onboard.runtime.telemetry import TelemetryRecord, read_telemetry

__all__ = ["ExportConfig", "ExportError", "TopicColumns", "export_csv", "export_plots", "flatten", "scan_log"]

#: Exit codes of ``export``.
EXIT_OK, EXIT_USAGE = 0, 2

#: One step of a field's path: a dict key or a list index.
PathPart = str | int
Scalar = str | int | float | bool | None


class ExportError(ValueError):
    """Bad input to an export (no such file, not an MCAP, an unknown topic, a bad window)."""


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """What an export reads and writes."""

    topics: tuple[str, ...] = ()  #: topics to export (empty: every topic of the log)
    start_s: float | None = bounded(None, ge=0.0, doc="window start, s after the log's first message")
    end_s: float | None = bounded(None, ge=0.0, doc="window end, s after the log's first message")
    max_string_chars: int = bounded(1024, ge=1, doc="a longer string is a blob: its field is left out")
    max_list_items: int = bounded(1024, ge=1, doc="a longer list is a blob: its field is left out")
    lines_per_axes: int = bounded(4, ge=1, doc="plot: at most this many series in one axes")
    max_axes: int = bounded(12, ge=1, doc="plot: at most this many axes in one topic's figure")
    max_plot_points: int = bounded(100_000, ge=2, doc="plot: a topic with more messages is plotted every k-th")
    progress_interval_s: float = bounded(1.0, gt=0.0, doc="a message count on stderr this often (s) for big logs")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            bounds = f.metadata.get("bounds", {})
            if value is None or not bounds:
                continue
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise ExportError(f"{f.name} must be a finite number, got {value!r}")
            for op, limit in bounds.items():
                ok = {"ge": value >= limit, "gt": value > limit, "le": value <= limit, "lt": value < limit}[op]
                if not ok:
                    raise ExportError(f"{f.name} must be {_OPS[op]} {limit}, got {value}")
        if self.start_s is not None and self.end_s is not None and self.end_s < self.start_s:
            raise ExportError(f"the window ends ({self.end_s} s) before it starts ({self.start_s} s)")
        if any(not t for t in self.topics):
            raise ExportError("an empty topic name in the topic list")


_OPS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


# -- flattening ---------------------------------------------------------------------------------


def flatten(payload: Any, max_string_chars: int = 1024, max_list_items: int = 1024
            ) -> Iterator[tuple[tuple[PathPart, ...], Scalar, bool]]:
    """The leaves of a JSON value as ``(path, value, is_blob)``: dict keys and list indices make the
    path, scalars (and ``None``) are the values. A string longer than ``max_string_chars`` or a list
    longer than ``max_list_items`` is yielded once as a blob (value ``None``) instead of its content.
    An empty dict or list yields nothing; a scalar payload yields the empty path."""
    stack: list[tuple[tuple[PathPart, ...], Any]] = [((), payload)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, dict):
            stack.extend(((*path, str(k)), v) for k, v in reversed(value.items()))
        elif isinstance(value, list):
            if len(value) > max_list_items:
                yield path, None, True
            else:
                stack.extend(((*path, i), v) for i, v in reversed(list(enumerate(value))))
        elif isinstance(value, str) and len(value) > max_string_chars:
            yield path, None, True
        else:
            yield path, value, False


def column_name(path: tuple[PathPart, ...]) -> str:
    """``("pose", 0)`` → ``"pose.0"``; the empty path (a scalar payload) → ``"value"``."""
    return ".".join(str(p) for p in path) if path else "value"


class _Node:
    """One field of a topic's payloads, with the fields under it (a trie of paths)."""

    __slots__ = ("blob", "children", "leaf", "numeric", "seen")

    def __init__(self) -> None:
        self.children: dict[PathPart, _Node] = {}
        self.leaf = False  # some message holds a scalar here
        self.numeric = True  # every non-null scalar here is a number (or bool)
        self.seen = False  # some message holds a non-null scalar here
        self.blob = False  # some message holds a blob here


def _is_number(value: Scalar) -> bool:
    return isinstance(value, int | float) and (not isinstance(value, float) or math.isfinite(value))


@dataclasses.dataclass
class TopicColumns:
    """What the first pass learned of one topic: its columns in order, which are numeric, which
    fields were left out as blobs, and how many messages fall in the window."""

    topic: str
    columns: list[str]
    numeric: list[bool]
    blobs: list[str]
    messages: int
    first_t: float
    last_t: float


class _TopicScan:
    def __init__(self, topic: str, t: float) -> None:
        self.topic = topic
        self.root = _Node()
        self.messages = 0
        self.first_t = self.last_t = t

    def add(self, rec: TelemetryRecord, config: ExportConfig) -> None:
        self.messages += 1
        self.first_t, self.last_t = min(self.first_t, rec.t), max(self.last_t, rec.t)
        for path, value, is_blob in flatten(rec.payload, config.max_string_chars, config.max_list_items):
            node = self.root
            for part in path:
                child = node.children.get(part)
                if child is None:
                    child = node.children[part] = _Node()
                node = child
            if is_blob:
                node.blob = True
                continue
            node.leaf = True
            if value is not None:
                node.seen = True
                if not _is_number(value):
                    node.numeric = False

    def result(self) -> TopicColumns:
        columns: list[str] = []
        numeric: list[bool] = []
        blobs: list[str] = []

        def walk(node: _Node, path: tuple[PathPart, ...]) -> None:
            if node.blob:  # the field and everything under it stay out
                blobs.append(column_name(path))
                return
            if node.leaf:
                columns.append(column_name(path))
                numeric.append(node.numeric and node.seen)
            keys = list(node.children)
            indices = sorted(k for k in keys if isinstance(k, int))
            names = [k for k in keys if not isinstance(k, int)]
            for key in indices + names:  # list items in index order, dict keys as first seen
                walk(node.children[key], (*path, key))

        walk(self.root, ())
        # Two paths may share a name (a dict key "0" beside a list index 0): they share the column.
        merged: dict[str, bool] = {}
        for name, is_numeric in zip(columns, numeric, strict=True):
            merged[name] = merged.get(name, True) and is_numeric
        return TopicColumns(self.topic, list(merged), list(merged.values()), blobs, self.messages,
                            self.first_t, self.last_t)


# -- reading ------------------------------------------------------------------------------------


class _Progress:
    """A message count on stderr, every ``interval_s`` once a pass has run that long."""

    def __init__(self, label: str, interval_s: float, stream: TextIO) -> None:
        self.label = label
        self.interval_s = interval_s
        self.stream = stream
        self.count = 0
        self.started = self._last = time.monotonic()
        self.shown = False

    def tick(self) -> None:
        self.count += 1
        if self.count & 0x3FF:
            return
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self.shown = True
            print(f"{self.label}: {self.count} messages read", file=self.stream, flush=True)

    def done(self) -> None:
        if self.shown:
            print(f"{self.label}: {self.count} messages read in {time.monotonic() - self.started:.1f} s",
                  file=self.stream, flush=True)


def _records(log: Path, label: str, config: ExportConfig, stream: TextIO) -> Iterator[TelemetryRecord]:
    progress = _Progress(label, config.progress_interval_s, stream)
    try:
        for rec in read_telemetry(log):
            progress.tick()
            yield rec
    except ValueError as exc:  # not an MCAP file
        raise ExportError(str(exc)) from None
    except OSError as exc:
        raise ExportError(f"{log}: cannot read: {exc.strerror or exc}") from None
    progress.done()


def _check_log(log: Path) -> None:
    if not log.exists():
        raise ExportError(f"{log}: no such file")
    if not log.is_file():
        raise ExportError(f"{log}: not a file")


def scan_log(log: Path, config: ExportConfig, stream: TextIO | None = None
             ) -> tuple[float | None, dict[str, TopicColumns]]:
    """First pass: the time of the log's first message (UNIX s; None for a log without messages)
    and, per topic with messages in the window, its columns. Raises ExportError for a missing file,
    a file that is not MCAP, or a requested topic the log does not have. Notes and progress go to
    ``stream`` (default: stderr)."""
    stream = stream if stream is not None else sys.stderr
    _check_log(log)
    t0: float | None = None
    scans: dict[str, _TopicScan] = {}
    all_topics: set[str] = set()
    wanted = set(config.topics)
    for rec in _records(log, f"{log.name} (pass 1 of 2)", config, stream):
        if t0 is None:
            t0 = rec.t
        all_topics.add(rec.topic)
        if (wanted and rec.topic not in wanted) or not _in_window(rec.t, t0, config):
            continue
        scan = scans.get(rec.topic)
        if scan is None:
            scan = scans[rec.topic] = _TopicScan(rec.topic, rec.t)
        scan.add(rec, config)
    unknown = sorted(wanted - all_topics)
    if unknown:
        have = ", ".join(sorted(all_topics)) or "none"
        raise ExportError(f"{log}: no topic {', '.join(unknown)} in this log (its topics: {have})")
    return t0, {topic: scans[topic].result() for topic in sorted(scans)}


def _in_window(t: float, t0: float, config: ExportConfig) -> bool:
    if config.start_s is not None and t < t0 + config.start_s:
        return False
    return config.end_s is None or t <= t0 + config.end_s


def topic_file_stem(topic: str) -> str:
    """``/mwor/cmd`` → ``mwor.cmd`` (the schema's name); other characters than letters, digits,
    ``.``, ``_`` and ``-`` become ``_``."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", topic.strip("/").replace("/", "."))
    return stem.strip(".") or "root"


def _stems(topics: Sequence[str]) -> dict[str, str]:
    stems: dict[str, str] = {}
    used: set[str] = set()
    for topic in topics:
        stem, n = topic_file_stem(topic), 1
        while stem in used:
            n += 1
            stem = f"{topic_file_stem(topic)}-{n}"
        used.add(stem)
        stems[topic] = stem
    return stems


def _cell(value: Scalar) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _row(rec: TelemetryRecord, index: dict[str, int], config: ExportConfig) -> list[str]:
    row = [""] * (len(index) + 1)
    row[0] = f"{rec.t:.6f}"  # the reader's float holds the UNIX time to about 0.2 µs
    for path, value, is_blob in flatten(rec.payload, config.max_string_chars, config.max_list_items):
        if not is_blob:
            i = index.get(column_name(path))
            if i is not None:
                row[i + 1] = _cell(value)
    return row


def _prepare(log: Path, config: ExportConfig, out_dir: Path, stream: TextIO
             ) -> tuple[float | None, dict[str, TopicColumns]]:
    t0, topics = scan_log(log, config, stream)
    if t0 is None:
        raise ExportError(f"{log}: holds no JSON messages (an empty log, or cut before its first message)")
    if not topics:
        raise ExportError(f"{log}: no message of the chosen topics in the chosen window")
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    for cols in topics.values():
        if cols.blobs:
            print(f"{cols.topic}: left out {len(cols.blobs)} blob field(s) (strings over {config.max_string_chars} "
                  f"characters or lists over {config.max_list_items} items): {_some(cols.blobs)}", file=stream)
    return t0, topics


def _some(names: Sequence[str], n: int = 5) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def export_csv(log: Path, out_dir: Path, config: ExportConfig | None = None, stream: TextIO | None = None
               ) -> dict[str, Path]:
    """One CSV per topic in ``out_dir``: ``log_time`` (UNIX s, to the µs) then the flattened payload's
    columns, one row per message in the window. Returns topic → file written."""
    config = config if config is not None else ExportConfig()
    stream = stream if stream is not None else sys.stderr
    t0, topics = _prepare(log, config, out_dir, stream)
    assert t0 is not None
    writable = {t: c for t, c in topics.items() if c.columns}
    for topic in topics.keys() - writable.keys():
        print(f"{topic}: skipped (nothing but blob fields)", file=stream)
    stems = _stems(list(writable))
    paths = {topic: out_dir / f"{stems[topic]}.csv" for topic in writable}
    indices = {topic: {name: i for i, name in enumerate(c.columns)} for topic, c in writable.items()}
    with ExitStack() as stack:
        writers: dict[str, Any] = {}
        for topic, path in paths.items():
            f = stack.enter_context(open(path, "w", newline="", encoding="utf-8"))
            writer = csv.writer(f)
            writer.writerow(["log_time", *writable[topic].columns])
            writers[topic] = writer
        for rec in _records(log, f"{log.name} (pass 2 of 2)", config, stream):
            writer = writers.get(rec.topic)
            if writer is not None and _in_window(rec.t, t0, config):
                writer.writerow(_row(rec, indices[rec.topic], config))
    return paths


# -- plots --------------------------------------------------------------------------------------


def _import_pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise ExportError("--plot needs matplotlib, which this install lacks: install the sim extra "
                          "(pip install 'jetbridge[sim]') or export with --csv") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _axes_groups(columns: Sequence[str], numeric: Sequence[bool], lines_per_axes: int) -> list[list[str]]:
    """Numeric columns in axes: the items of one list share axes (one quantity, one unit), at most
    ``lines_per_axes`` to an axes; every other field has its own."""
    groups: list[list[str]] = []
    by_list: dict[str, list[str]] = {}
    for name, is_numeric in zip(columns, numeric, strict=True):
        if not is_numeric:
            continue
        parent, _, last = name.rpartition(".")
        if parent and last.isdigit():
            group = by_list.get(parent)
            if group is None or len(group) >= lines_per_axes:
                group = by_list[parent] = []
                groups.append(group)
            group.append(name)
        else:
            groups.append([name])
    return groups


def _break_gaps(xs: array, ys: array, factor: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """The series with a NaN put in every gap longer than ``factor`` times its median interval, so
    a stretch without messages (a lost link) shows as a break, not as a straight line."""
    x, y = np.frombuffer(xs, dtype=float), np.frombuffer(ys, dtype=float)
    if len(x) < 3:
        return x, y
    dt = np.diff(x)
    gaps = np.flatnonzero(dt > factor * max(float(np.median(dt)), 1e-9)) + 1
    return np.insert(x, gaps, np.nan), np.insert(y, gaps, np.nan)


def export_plots(log: Path, out_dir: Path, config: ExportConfig | None = None, stream: TextIO | None = None
                 ) -> dict[str, Path]:
    """One PNG per topic with numeric fields and at least two messages in ``out_dir``: each field's
    time series (s after the log's first message) in a stack of axes. Returns topic → file written."""
    config = config if config is not None else ExportConfig()
    stream = stream if stream is not None else sys.stderr
    plt = _import_pyplot()
    t0, topics = _prepare(log, config, out_dir, stream)
    assert t0 is not None
    plotted: dict[str, list[list[str]]] = {}
    for topic, cols in topics.items():
        groups = _axes_groups(cols.columns, cols.numeric, config.lines_per_axes)
        if cols.messages < 2:
            print(f"{topic}: a single message, not plotted (see --csv)", file=stream)
            continue
        if not groups:
            print(f"{topic}: no numeric field, not plotted", file=stream)
            continue
        if len(groups) > config.max_axes:
            left = [name for g in groups[config.max_axes:] for name in g]
            print(f"{topic}: plotted the first {config.max_axes} axes; left out {_some(left)} (see --csv)",
                  file=stream)
            groups = groups[: config.max_axes]
        plotted[topic] = groups
    if not plotted:
        raise ExportError(f"{log}: no topic with numeric fields to plot")
    stride = {t: max(1, math.ceil(topics[t].messages / config.max_plot_points)) for t in plotted}
    for topic, k in stride.items():
        if k > 1:
            print(f"{topic}: {topics[topic].messages} messages, every {k}th plotted", file=stream)
    series = {t: {name: (array("d"), array("d")) for g in groups for name in g} for t, groups in plotted.items()}
    seen = dict.fromkeys(plotted, 0)
    for rec in _records(log, f"{log.name} (pass 2 of 2)", config, stream):
        columns = series.get(rec.topic)
        if columns is None or not _in_window(rec.t, t0, config):
            continue
        seen[rec.topic] += 1
        if (seen[rec.topic] - 1) % stride[rec.topic]:
            continue
        x = rec.t - t0
        for path, value, is_blob in flatten(rec.payload, config.max_string_chars, config.max_list_items):
            if is_blob or not _is_number(value):
                continue
            xy = columns.get(column_name(path))
            if xy is not None:
                xy[0].append(x)
                xy[1].append(float(value))  # type: ignore[arg-type]
    stems = _stems(list(plotted))
    written: dict[str, Path] = {}
    start = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t0))
    for topic, groups in plotted.items():
        fig, axes = plt.subplots(len(groups), 1, sharex=True, squeeze=False, layout="constrained",
                                 figsize=(10.0, 1.2 + 1.9 * len(groups)))
        for ax, group in zip(axes[:, 0], groups, strict=True):
            for name in group:
                xs, ys = _break_gaps(*series[topic][name])
                ax.plot(xs, ys, label=name, linewidth=0.9, marker="." if len(xs) < 50 else None)
            ax.legend(loc="upper right", fontsize="small")
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel(f"time since the log's first message (s), {start}")
        fig.suptitle(topic)
        path = out_dir / f"{stems[topic]}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written[topic] = path
    return written


# -- the command --------------------------------------------------------------------------------


def _error(message: str) -> int:
    print(f"jetbridge log export: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _export(args: argparse.Namespace) -> int:
    topics = tuple(t.strip() for t in args.topics.split(",")) if args.topics is not None else ()
    try:
        config = ExportConfig(topics=topics, start_s=args.start, end_s=args.end)
        if args.plot is not None:
            written = export_plots(args.log, args.plot, config)
            kind, folder = "PNG", args.plot
        else:
            written = export_csv(args.log, args.csv, config)
            kind, folder = "CSV", args.csv
    except ExportError as exc:
        return _error(str(exc))
    except OSError as exc:
        return _error(f"{exc.filename or args.log}: {exc.strerror or exc}")
    print(f"wrote {len(written)} {kind} file(s) to {folder}")
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge log export``: telemetry logs as CSV tables or PNG plots."""
    parser = subparsers.add_parser(
        "log",
        help="export telemetry logs (MCAP) as CSV or PNG plots",
        description="The robots' telemetry logs (MCAP, JSON messages; see docs/telemetry.md), and the "
        "simulators' --record logs, as tables and plots.",
    )
    actions = parser.add_subparsers(dest="log_action", metavar="ACTION", required=True)
    exporter = actions.add_parser(
        "export",
        help="one CSV (or PNG plot) per topic",
        description="Export a telemetry log: one CSV per topic (--csv), columns log_time (UNIX s) and the "
        "payload's fields flattened (nested keys joined with '.', list items by index: pose.0, "
        "values.goal_velocity), or one PNG per topic with numeric fields (--plot; their time series, "
        "needs matplotlib from the sim extra). Reads closed logs and logs of a killed process (up to "
        "the last whole record). Fields with big blobs (strings over 1024 characters such as base64 "
        "images and maps, lists over 1024 items) are left out with a note. Exit status: 0 written, "
        "2 bad input (missing file, not an MCAP, unknown topic, bad window).",
    )
    exporter.add_argument("log", type=Path, metavar="LOG", help="telemetry log (.mcap)")
    out = exporter.add_mutually_exclusive_group(required=True)
    out.add_argument("--csv", type=Path, metavar="DIR", help="write one CSV per topic into DIR (created)")
    out.add_argument("--plot", type=Path, metavar="DIR", help="write one PNG per numeric topic into DIR (created)")
    exporter.add_argument("--topics", metavar="T1,T2", help="only these topics (comma-separated, e.g. "
                          "/mwor/cmd,/mwor/state; default: every topic)")
    exporter.add_argument("--start", type=float, metavar="S", help="only messages from S s after the log's "
                          "first message")
    exporter.add_argument("--end", type=float, metavar="S", help="only messages up to S s after the log's "
                          "first message")
    exporter.set_defaults(func=_export)
