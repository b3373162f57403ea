"""TOML configuration loaded into (frozen) dataclasses, with errors that name file and key.

A config class is a dataclass whose nested dataclass fields are TOML tables. Field types:
``bool``, ``int``, ``float`` (TOML integers accepted), ``str``, ``Literal[...]``, ``pathlib.Path``
(relative paths resolved against the config file's folder), ``tuple[X, ...]`` and fixed-length
``tuple[X, Y]`` (from TOML arrays), ``list[X]``, ``dict[str, X]``, ``X | None`` (None when the
key is absent), unions, and nested dataclasses (also inside tuples, as arrays of tables). Numeric
ranges are declared with ``bounded(...)``; bounds apply to every number of a tuple field.

Every problem raises :class:`ConfigError`; all problems of a file are reported at once, one per
line, each as ``<file>: <dotted key>: <what is wrong>``.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import tomllib
import types
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")

__all__ = ["ConfigError", "bounded", "config_from_dict", "dump_config", "load_config"]


class ConfigError(ValueError):
    """Invalid configuration. ``problems`` holds one ``"<key>: <message>"`` line per problem."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__("\n".join(f"{source}: {p}" for p in self.problems))


def bounded(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with a numeric range (checked on load) and a doc line (written as a
    comment by ``dump_config``). Omit ``default`` for a required field."""
    if isinstance(default, list | dict | set):
        raise TypeError("bounded(): use an immutable default (tuple), not a mutable one")
    bounds = {k: v for k, v in (("ge", ge), ("gt", gt), ("le", le), ("lt", lt)) if v is not None}
    return dataclasses.field(default=default, metadata={"bounds": bounds, "doc": doc})


class _BadValueError(Exception):
    """One invalid value at ``key``."""

    def __init__(self, key: str, msg: str) -> None:
        super().__init__(f"{key}: {msg}")


@dataclasses.dataclass
class _Ctx:
    base_dir: Path | None
    problems: list[str] = dataclasses.field(default_factory=list)


_FAILED = object()
_OPS = {"ge": (">=", lambda v, b: v >= b), "gt": (">", lambda v, b: v > b),
        "le": ("<=", lambda v, b: v <= b), "lt": ("<", lambda v, b: v < b)}


def _num(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _range_text(bounds: Mapping[str, float]) -> str:
    return " and ".join(f"{_OPS[k][0]} {_num(b)}" for k, b in bounds.items())


def _describe(tp: Any) -> str:
    """Human name of an expected type, for messages."""
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp) if a is not type(None))
    if origin in (tuple, list) or tp in (tuple, list):
        return "an array"
    if origin is dict or tp is dict or dataclasses.is_dataclass(tp):
        return "a table"
    if isinstance(tp, type) and issubclass(tp, PurePath):
        return "a path (string)"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def _check_bounds(v: float, raw: Any, key: str, bounds: Mapping[str, float]) -> None:
    if any(not _OPS[name][1](v, b) for name, b in bounds.items()):  # NaN fails every bound
        raise _BadValueError(key, f"{raw!r} is out of range (must be {_range_text(bounds)})")


def _convert(tp: Any, v: Any, key: str, ctx: _Ctx, bounds: Mapping[str, float]) -> Any:
    """Check and convert one TOML value to ``tp``; raises _BadValueError (nested tables add to ctx)."""
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:
        return v
    if origin in (Union, types.UnionType):
        arms = [a for a in args if a is not type(None)]
        if v is None and len(arms) < len(args):
            return None
        if len(arms) == 1:
            return _convert(arms[0], v, key, ctx, bounds)
        for arm in arms:  # first arm that converts without any problem wins
            scratch = _Ctx(ctx.base_dir)
            try:
                out = _convert(arm, v, key, scratch, bounds)
            except _BadValueError:
                continue
            if not scratch.problems:
                return out
        raise _BadValueError(key, f"expected {_describe(tp)}, got {v!r}")
    if origin is Literal:
        for a in args:
            if v == a and type(v) is type(a):
                return a
        raise _BadValueError(key, f"expected {_describe(tp)}, got {v!r}")
    if tp is bool:
        if isinstance(v, bool):
            return v
    elif tp is int or tp is float:
        if isinstance(v, int | float) and not isinstance(v, bool) and (tp is float or isinstance(v, int)):
            _check_bounds(v, v, key, bounds)
            return tp(v)
    elif tp is str:
        if isinstance(v, str):
            return v
    elif isinstance(tp, type) and issubclass(tp, PurePath):
        if isinstance(v, str | PurePath):
            p = Path(v).expanduser()
            return p if p.is_absolute() or ctx.base_dir is None else ctx.base_dir / p
    elif origin in (tuple, list) or tp in (tuple, list):
        if isinstance(v, list | tuple):
            if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
                if len(v) != len(args):
                    raise _BadValueError(key, f"expected an array of {len(args)} elements, got {len(v)}")
                elem_types = list(args)
            else:
                elem_types = [args[0] if args else Any] * len(v)
            out = [_convert(t, x, f"{key}[{i}]", ctx, bounds)
                   for i, (t, x) in enumerate(zip(elem_types, v, strict=True))]
            return list(out) if (origin or tp) is list else tuple(out)
    elif origin is dict or tp is dict:
        if isinstance(v, Mapping):
            vt = args[1] if args else Any
            return {k: _convert(vt, x, f"{key}.{k}", ctx, bounds) for k, x in v.items()}
    elif dataclasses.is_dataclass(tp):
        if isinstance(v, Mapping):
            return _build(tp, v, key + ".", ctx)
    else:
        raise TypeError(f"{key}: unsupported config field type {tp!r}")
    raise _BadValueError(key, f"expected {_describe(tp)}, got {v!r}")


def _is_optional(tp: Any) -> bool:
    return get_origin(tp) in (Union, types.UnionType) and type(None) in get_args(tp)


def _build(cls: Any, data: Mapping[str, Any], prefix: str, ctx: _Ctx) -> Any:
    """Construct dataclass ``cls`` from table ``data``; problems go to ctx (returns _FAILED)."""
    n_before = len(ctx.problems)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in data:
        if k not in fields:
            near = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f" (did you mean '{prefix}{near[0]}'?)" if near else ""
            ctx.problems.append(f"unknown key '{prefix}{k}'{hint}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key, tp = prefix + name, hints[name]
        if name in data:
            try:
                kwargs[name] = _convert(tp, data[name], key, ctx, f.metadata.get("bounds", {}))
            except _BadValueError as e:
                ctx.problems.append(str(e))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            if _is_optional(tp):
                kwargs[name] = None
            elif dataclasses.is_dataclass(tp):  # absent table: fine if all its keys have defaults
                kwargs[name] = _build(tp, {}, key + ".", ctx)
            else:
                ctx.problems.append(f"missing required key '{key}'")
    if len(ctx.problems) > n_before:
        return _FAILED
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:  # __post_init__ validation
        ctx.problems.append(f"{prefix.rstrip('.') or '(top level)'}: {e}")
        return _FAILED


def config_from_dict(
    data: Mapping[str, Any], cls: type[T], source: str = "<dict>", *, base_dir: Path | None = None
) -> T:
    """Build config ``cls`` from a parsed TOML document; relative paths resolve against
    ``base_dir`` (kept relative when None). Raises ConfigError listing every problem."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    ctx = _Ctx(base_dir)
    obj = _build(cls, data, "", ctx)
    if obj is _FAILED:
        raise ConfigError(source, ctx.problems)
    return obj


def load_config(path: str | Path, cls: type[T]) -> T:
    """Load TOML file ``path`` into ``cls``. Raises ConfigError (with file and key, or line)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(str(path), [f"cannot read: {e.strerror or e}"]) from e
    except UnicodeDecodeError as e:
        raise ConfigError(str(path), [f"not UTF-8 text: {e}"]) from e
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), [f"TOML syntax error: {e}"]) from e
    return config_from_dict(data, cls, str(path), base_dir=path.absolute().parent)


# ----------------------------------------------------------------------------- dump

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str | PurePath):
        return json.dumps(str(v), ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        v = {f.name: getattr(v, f.name) for f in dataclasses.fields(v)}
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()
                               if x is not None) + "}"
    raise TypeError(f"cannot write {type(v).__name__} value {v!r} as TOML")


def _dump_table(obj: Any, path: list[str], out: list[str]) -> None:
    tables = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            tables.append((f, v))
            continue
        doc, bounds = f.metadata.get("doc", ""), f.metadata.get("bounds", {})
        comment = "; ".join(x for x in (doc, f"range {_range_text(bounds)}" if bounds else "") if x)
        if comment:
            out.append(f"# {comment}")
        out.append(f"# {f.name} is unset" if v is None else f"{_toml_key(f.name)} = {_toml_value(v)}")
    for f, v in tables:
        out.extend(["", f"[{'.'.join(_toml_key(p) for p in [*path, f.name])}]"])
        if f.metadata.get("doc"):
            out.append(f"# {f.metadata['doc']}")
        _dump_table(v, [*path, f.name], out)


def dump_config(obj: Any) -> str:
    """TOML text of config dataclass ``obj`` (docs and ranges as comments; None fields left
    out). ``load_config`` of the text gives back an equal object, provided its Paths are
    absolute (as they are after loading)."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"{obj!r} is not a dataclass instance")
    out: list[str] = []
    _dump_table(obj, [], out)
    return "\n".join(out).lstrip("\n") + "\n"
