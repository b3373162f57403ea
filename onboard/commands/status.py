"""``jetbridge status``: every installed daemon's service state, health and key metrics in one table.

``jetbridge status [--root DIR] [--unit-dir DIR] [--json] [--timeout S]`` finds the daemons from the
units ``jetbridge deploy install`` wrote (``jetbridge-<robot>.service`` in ``--unit-dir``, default
``<root>/etc/systemd/system``), reads each unit's configuration (its ``ExecStart`` names it; robot
paths are taken under ``--root``) and shows, per daemon:

* ``SYSTEMD``: ``systemctl show -p LoadState,ActiveState,SubState,NRestarts`` (ActiveState/SubState
  and the restarts), when the root is ``/`` and systemctl answers; "unknown" otherwise;
* ``HEALTH`` and ``AGE``: the health file's ``state`` (with the reason when "safe", the error when
  "fault") and the age of the document (s, from its ``time``); "missing", "unreadable", or "stale"
  when older than ``max(5 s, 3 × output.health_period_s)``; ``PHASE``: its ``phase``;
* ``METRICS``: the metrics port's answer and the port (``[metrics] port``): "ok", "off" (port 0),
  "refused" (nothing listens), "timeout" or "error"; from its metrics: ``P99 ERR``, the loop period
  error's 99th percentile estimated from the ``jetbridge_loop_jitter_seconds`` histogram (ms; linear
  within the bucket, ">" when beyond the last bound), ``LINK`` (``jetbridge_link_up``), ``COMMANDS``
  (``jetbridge_commands_sent_total``, all kinds) and ``ERRORS`` (``jetbridge_errors_total``, all kinds);
* ``RUNTIME``: the model runtime chosen for this machine, read from the JSON file that
  ``[metrics] runtime_choice`` names (written by ``jetbridge bench --select``): its ``summary``
  string, else its scalar fields; "—" when unset or absent.

``RUNNING``: "running" when systemd says the unit is active (or activating, deactivating), or,
without systemd, when the metrics answered or the health file is fresh and not in a final state;
else "not running". ``--json`` prints the same as one JSON document.

Exit status: 0 every installed daemon is running, its health fresh and "active", its metrics
answering (or off); 1 at least one is not; 2 no daemon installed there (or bad arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.request
from collections.abc import Iterable, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

EXIT_OK, EXIT_NOT_OK, EXIT_USAGE = 0, 1, 2
UNIT_DIR = PurePosixPath("etc/systemd/system")
UNIT_GLOB = "jetbridge-*.service"
#: A health document older than this (s), or than 3 health periods, is stale.
STALE_MIN_S = 5.0
STALE_PERIODS = 3.0
ABSENT = "—"
_RUNNING_STATES = frozenset({"active", "activating", "deactivating", "reloading"})
_FINAL_STATES = frozenset({"finalized", "fault"})
_COLUMNS = ("DAEMON", "RUNNING", "SYSTEMD", "HEALTH", "AGE", "PHASE", "METRICS", "P99 ERR", "LINK", "COMMANDS",
            "ERRORS", "RUNTIME")
_MAX_CELL = 48


class StatusError(Exception):
    """A problem reported as one line and exit status 2."""


# ------------------------------------------------------------------------------------ the pieces
def under_root(root: Path, path: str | Path, base: Path | None = None) -> Path:
    """A robot path seen from this machine: an absolute one under ``root``, a relative one against
    ``base`` (a folder already under root)."""
    p = Path(path)
    if p.is_absolute():
        return root / p.relative_to("/")
    return (base if base is not None else root) / p


def parse_unit(text: str) -> tuple[str | None, str | None]:
    """(robot, config path) from a unit's ``ExecStart=… daemon ROBOT --config PATH …``; None when absent."""
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        if sep and key.strip() == "ExecStart":
            try:
                words = shlex.split(value.strip().lstrip("-@:+!"))
            except ValueError:
                return None, None
            robot = words[words.index("daemon") + 1] if "daemon" in words[:-1] else None
            config = words[words.index("--config") + 1] if "--config" in words[:-1] else None
            return robot, config
    return None, None


def systemd_state(unit: str, root: Path) -> dict[str, Any] | None:
    """``systemctl show`` of ``unit`` (LoadState, ActiveState, SubState, NRestarts); None ("unknown")
    when the root is not ``/``, systemctl is absent, or it does not answer."""
    if root.resolve() != Path("/") or shutil.which("systemctl") is None:
        return None
    try:
        done = subprocess.run(["systemctl", "show", "-p", "LoadState,ActiveState,SubState,NRestarts", unit],
                              capture_output=True, text=True, timeout=3.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if done.returncode != 0:
        return None
    fields = dict(line.split("=", 1) for line in done.stdout.splitlines() if "=" in line)
    if "ActiveState" not in fields:
        return None
    restarts = fields.get("NRestarts", "")
    return {"load_state": fields.get("LoadState"), "active_state": fields["ActiveState"],
            "sub_state": fields.get("SubState"), "restarts": int(restarts) if restarts.isdigit() else None}


def read_health(path: Path | None, period_s: float, now: float) -> dict[str, Any]:
    """The health file's state, phase, safe reason, last error and age (s); ``status`` "ok",
    "stale", "missing", "unreadable" or "unset" (no health file configured)."""
    if path is None:
        return {"status": "unset", "path": None}
    out: dict[str, Any] = {"path": str(path)}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {**out, "status": "missing"}
    except (OSError, ValueError) as exc:
        return {**out, "status": "unreadable", "error": str(exc)}
    if not isinstance(doc, dict):
        return {**out, "status": "unreadable", "error": "not a JSON object"}
    stamp = doc.get("time")
    age = now - float(stamp) if isinstance(stamp, int | float) else now - path.stat().st_mtime
    stale_after = max(STALE_MIN_S, STALE_PERIODS * period_s)
    return {**out, "status": "stale" if age > stale_after else "ok", "state": doc.get("state"),
            "phase": doc.get("phase"), "safe_reason": doc.get("safe_reason"), "last_error": doc.get("last_error"),
            "pid": doc.get("pid"), "age_s": round(age, 3), "stale_after_s": stale_after}


def histogram_quantile(q: float, buckets: Iterable[tuple[float, float]]) -> tuple[float | None, bool]:
    """The ``q`` quantile of a Prometheus histogram (``(le, cumulative count)`` pairs, ``+Inf`` last),
    linear within its bucket as Prometheus estimates it; (None, False) without observations. The
    flag says the quantile lies beyond the last finite bound (the value is that bound)."""
    pairs = sorted(buckets)
    if not pairs or pairs[-1][1] <= 0:
        return None, False
    total = pairs[-1][1]
    rank = q * total
    lower, below = 0.0, 0.0
    for upper, count in pairs:
        if count >= rank:
            if math.isinf(upper):
                return lower, True
            if count == below:
                return upper, False
            return lower + (upper - lower) * (rank - below) / (count - below), False
        lower, below = upper, count
    return lower, True


def scrape(port: int, timeout_s: float) -> dict[str, Any]:
    """The key figures of the metrics on ``127.0.0.1:port``: ``status`` "ok", "off" (port 0),
    "refused", "timeout" or "error"."""
    if port == 0:
        return {"status": "off", "port": 0}
    url = f"http://127.0.0.1:{port}/metrics"
    out: dict[str, Any] = {"port": port, "url": url}
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            text = response.read().decode("utf-8")
        families = {f.name: f for f in text_string_to_metric_families(text)}
    except urllib.error.URLError as exc:
        reason = exc.reason
        if isinstance(reason, ConnectionRefusedError):
            return {**out, "status": "refused"}
        if isinstance(reason, TimeoutError):
            return {**out, "status": "timeout"}
        return {**out, "status": "error", "error": str(reason)}
    except TimeoutError:
        return {**out, "status": "timeout"}
    except (OSError, ValueError) as exc:
        return {**out, "status": "error", "error": f"{type(exc).__name__}: {exc}"}
    out["status"] = "ok"
    jitter = families.get("jetbridge_loop_jitter_seconds")
    if jitter is not None:
        buckets = [(float(s.labels["le"]), s.value) for s in jitter.samples if s.name.endswith("_bucket")]
        p99, beyond = histogram_quantile(0.99, buckets)
        out["period_error_p99_ms"] = None if p99 is None else round(p99 * 1e3, 4)
        out["period_error_p99_beyond_last_bucket"] = beyond
        out["loop_periods"] = int(max((v for _, v in buckets), default=0))
    links = families.get("jetbridge_link_up")
    if links is not None:
        out["links"] = {s.labels.get("link", ""): "up" if s.value >= 1.0 else "lost" for s in links.samples}
    for key, name in (("commands_sent", "jetbridge_commands_sent"), ("errors", "jetbridge_errors")):
        family = families.get(name)
        if family is not None:
            out[key] = int(sum(s.value for s in family.samples if s.name.endswith("_total")))
        elif key == "errors":
            out[key] = 0
    state = families.get("jetbridge_lifecycle_state")
    if state is not None:
        current = [s.labels.get("jetbridge_lifecycle_state") for s in state.samples if s.value >= 1.0]
        out["lifecycle_state"] = current[0] if current else None
    return out


def read_runtime(path: Path | None) -> dict[str, Any] | None:
    """The model-runtime choice (JSON object) at ``path``; None when unset or absent."""
    if path is None:
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        return {"path": str(path), "error": str(exc)}
    return {"path": str(path), "choice": doc}


def _runtime_text(runtime: dict[str, Any] | None) -> str:
    if runtime is None:
        return ABSENT
    if "error" in runtime:
        return "unreadable"
    choice = runtime["choice"]
    if isinstance(choice, dict):
        if isinstance(choice.get("summary"), str):
            return choice["summary"]
        return " ".join(f"{k}={v}" for k, v in choice.items() if isinstance(v, str | int | float | bool)) or ABSENT
    return str(choice)


# ------------------------------------------------------------------------------------ one daemon
def _config_values(config_path: Path | None, root: Path) -> tuple[dict[str, Any], str | None]:
    """The health path, health period (s), metrics port and runtime choice path of a configuration."""
    values: dict[str, Any] = {"health": None, "health_period_s": 1.0, "port": 0, "runtime_choice": None}
    if config_path is None:
        return values, "the unit names no --config"
    try:
        doc = tomllib.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        return values, f"cannot read {config_path}: {exc}"
    output, metrics = doc.get("output", {}), doc.get("metrics", {})
    base = config_path.parent
    if isinstance(output, dict):
        if isinstance(output.get("health"), str):
            values["health"] = under_root(root, output["health"], base)
        if isinstance(output.get("health_period_s"), int | float):
            values["health_period_s"] = float(output["health_period_s"])
    if isinstance(metrics, dict):
        if isinstance(metrics.get("port"), int):
            values["port"] = metrics["port"]
        if isinstance(metrics.get("runtime_choice"), str):
            values["runtime_choice"] = under_root(root, metrics["runtime_choice"], base)
    return values, None


def daemon_status(unit_path: Path, root: Path, *, timeout_s: float = 1.0, now: float | None = None) -> dict[str, Any]:
    """Everything ``status`` shows of the daemon of ``unit_path`` (JSON types)."""
    now = time.time() if now is None else now
    robot, config = parse_unit(unit_path.read_text(encoding="utf-8", errors="replace"))
    name = unit_path.name
    robot = robot or name.removeprefix("jetbridge-").removesuffix(".service")
    config_path = under_root(root, config) if config is not None else None
    values, problem = _config_values(config_path, root)
    systemd = systemd_state(name, root)
    health = read_health(values["health"], values["health_period_s"], now)
    metrics = scrape(values["port"], timeout_s)
    runtime = read_runtime(values["runtime_choice"])
    fresh = health["status"] == "ok"
    if systemd is not None:
        running = systemd["active_state"] in _RUNNING_STATES
    else:
        running = metrics["status"] == "ok" or (fresh and health.get("state") not in _FINAL_STATES)
    ok = running and fresh and health.get("state") == "active" and metrics["status"] in ("ok", "off")
    return {"robot": robot, "unit": str(unit_path), "config": None if config_path is None else str(config_path),
            "config_problem": problem, "running": running, "ok": ok, "systemd": systemd, "health": health,
            "metrics": metrics, "runtime": runtime}


# ------------------------------------------------------------------------------------ the table
def _age_text(age_s: float) -> str:
    """An age for the table: s below a minute, then min, then h."""
    if age_s < 60.0:
        return f"{age_s:.1f} s"
    return f"{age_s / 60.0:.0f} min" if age_s < 3600.0 else f"{age_s / 3600.0:.1f} h"


def _short(text: str, width: int = _MAX_CELL) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def _row(d: dict[str, Any]) -> list[str]:
    sd = d["systemd"]
    if sd is None:
        systemd = "unknown"
    else:
        systemd = f"{sd['active_state']}/{sd['sub_state']}"
        if sd.get("restarts"):
            systemd += f" ({sd['restarts']} restarts)"
        if sd.get("load_state") not in (None, "loaded"):
            systemd += f" [{sd['load_state']}]"
    h = d["health"]
    if h["status"] in ("ok", "stale"):
        health = str(h.get("state"))
        if h.get("state") == "safe" and h.get("safe_reason"):
            health += f": {h['safe_reason']}"
        elif h.get("state") == "fault" and h.get("last_error"):
            health += f": {h['last_error']}"
        if h["status"] == "stale":
            health = f"stale ({health})"
        age = _age_text(h["age_s"])
    else:
        health, age = h["status"], ABSENT
    phase = str(h.get("phase") or ABSENT)
    m = d["metrics"]
    metrics = f"{m['status']} :{m['port']}" if m["port"] else m["status"]
    err = link = commands = errors = ABSENT
    if m["status"] == "ok":
        p99 = m.get("period_error_p99_ms")
        err = ABSENT if p99 is None else (">" if m.get("period_error_p99_beyond_last_bucket") else "") + f"{p99:.3g} ms"
        links = m.get("links")
        link = ABSENT if not links else ", ".join(s if len(links) == 1 else f"{k} {s}" for k, s in links.items())
        commands = str(m.get("commands_sent", ABSENT))
        errors = str(m.get("errors", ABSENT))
    return [d["robot"], "running" if d["running"] else "not running", systemd, _short(health), age, _short(phase),
            metrics, err, link, commands, errors, _short(_runtime_text(d["runtime"]), 32)]


def format_table(daemons: Sequence[dict[str, Any]]) -> str:
    """The status table (one row per daemon, columns padded)."""
    rows = [list(_COLUMNS), *(_row(d) for d in daemons)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(_COLUMNS))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def find_units(unit_dir: Path) -> list[Path]:
    """The jetbridge daemon units in ``unit_dir``, sorted by name."""
    return sorted(p for p in unit_dir.glob(UNIT_GLOB) if p.is_file())


def status(root: Path, unit_dir: Path | None = None, *, timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """The status of every daemon installed under ``root`` (units in ``unit_dir``, default
    ``<root>/etc/systemd/system``); StatusError when there is none."""
    folder = unit_dir if unit_dir is not None else root / UNIT_DIR
    if not folder.is_dir():
        raise StatusError(f"no unit folder {folder}")
    units = find_units(folder)
    if not units:
        raise StatusError(f"no jetbridge daemon installed: no {UNIT_GLOB} in {folder} (jetbridge deploy install)")
    return [daemon_status(u, root, timeout_s=timeout_s) for u in units]


# ------------------------------------------------------------------------------------ the command
def _run(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if not args.timeout > 0.0:
        print("jetbridge status: error: --timeout must be > 0 s", file=sys.stderr)
        return EXIT_USAGE
    try:
        daemons = status(root, Path(args.unit_dir) if args.unit_dir else None, timeout_s=args.timeout)
    except StatusError as exc:
        print(f"jetbridge status: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    code = EXIT_OK if all(d["ok"] for d in daemons) else EXIT_NOT_OK
    if args.json:
        print(json.dumps({"root": str(root), "time": round(time.time(), 3), "exit_status": code,
                          "daemons": daemons}, indent=1, allow_nan=False, default=str))
    else:
        print(format_table(daemons))
    return code


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge status [--root DIR] [--unit-dir DIR] [--json]``."""
    parser = subparsers.add_parser(
        "status", help="every installed daemon's systemd state, health and key metrics in one table",
        description="Show every daemon that `jetbridge deploy install` installed: its systemd state, its health "
        "file (state, phase, age) and key figures of its metrics port (loop period error p99, link, commands "
        "sent, errors), and the model runtime chosen for this machine. Exit status: 0 every daemon running "
        "and active, 1 any not, 2 none installed. Details: docs/deploy.md.")
    parser.add_argument("--root", default="/", metavar="DIR",
                        help="the file system root the daemons were installed under (default: /)")
    parser.add_argument("--unit-dir", metavar="DIR",
                        help="where the units are (default: ROOT/etc/systemd/system)")
    parser.add_argument("--json", action="store_true", help="print the same as JSON")
    parser.add_argument("--timeout", type=float, default=1.0, metavar="S",
                        help="how long to wait for each metrics port (s, default: 1)")
    parser.set_defaults(func=_run)
