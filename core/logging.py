"""Structured logging on top of the standard ``logging`` module.

``setup_logging(fmt="json")`` writes one JSON object per line: ``ts`` (UNIX s), ``level``,
``logger``, ``msg``, every ``extra={...}`` field, and ``exc`` (traceback text) when present.
``fmt="text"`` writes ``HH:MM:SS.mmm LEVEL logger: msg key=value ...`` for a terminal.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any, Literal, TextIO

from core.jsonutil import json_default, to_jsonable

# Attributes every LogRecord has; anything else on a record came from `extra=`.
_STD_ATTRS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


def _extras(record: logging.LogRecord) -> dict[str, Any]:
    return {k: v for k, v in vars(record).items() if k not in _STD_ATTRS and not k.startswith("_")}


class JsonFormatter(logging.Formatter):
    """One JSON object per record (non-finite floats written as null)."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in _extras(record).items():
            out.setdefault(k, v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            out["stack"] = record.stack_info
        try:
            return json.dumps(out, default=json_default, allow_nan=False, ensure_ascii=False)
        except (ValueError, TypeError):
            return json.dumps(to_jsonable({k: v if _is_json(v) else repr(v) for k, v in out.items()}))


def _is_json(v: Any) -> bool:
    try:
        json.dumps(v, default=json_default)
    except (TypeError, ValueError):
        return False
    return True


class TextFormatter(logging.Formatter):
    """``HH:MM:SS.mmm LEVEL logger: msg key=value ...`` (local time)."""

    def format(self, record: logging.LogRecord) -> str:
        hms = time.strftime("%H:%M:%S", time.localtime(record.created))
        line = f"{hms}.{int(record.msecs):03d} {record.levelname:<7} {record.name}: {record.getMessage()}"
        extras = " ".join(f"{k}={v}" for k, v in _extras(record).items())
        if extras:
            line += " " + extras
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


_HANDLER_FLAG = "_jetbridge_handler"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of each record (it may be replaced,
    e.g. by a test's capture or a daemon's redirection, after logging was set up)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


def setup_logging(
    level: str | int = "INFO", fmt: Literal["json", "text"] = "json", stream: TextIO | None = None
) -> logging.Handler:
    """Configure the root logger to write ``fmt`` records of ``level`` and above to ``stream``
    (default stderr). Idempotent: replaces the handler a previous call installed."""
    if fmt not in ("json", "text"):
        raise ValueError(f"fmt must be 'json' or 'text', got {fmt!r}")
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, _HANDLER_FLAG, False):
            root.removeHandler(h)
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    setattr(handler, _HANDLER_FLAG, True)
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    return handler


def get_logger(name: str) -> logging.Logger:
    """The standard logger ``name`` (configure output once with ``setup_logging``)."""
    return logging.getLogger(name)
