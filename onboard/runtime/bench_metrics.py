"""``python -m onboard.runtime.bench_metrics``: a daemon's CPU with its metrics on and off, side by side.

Starts two simulated Mecanum bases (``jetbridge sim mwor``, each its own pty; the ``sim`` extra) and
two MWOR daemons on them at the same time, the same configuration but ``[metrics] port``: 0 for one,
a free port for the other, which is scraped every ``--scrape-interval`` s as a Prometheus server
would. Once both are "active" it reads each daemon's CPU time (user + system, all threads, from
``/proc/PID/stat``) over ``--seconds`` s and prints both (% of one core) and their ratio. Both run at
the same scheduling (``--realtime other`` by default, so the figure is the metrics' cost, not a
scheduling difference); every process it started is stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, TypeVar

T = TypeVar("T")

_STARTUP_S = 60.0


class _Child:
    """A child process in its own process group, its output to ``log``."""

    def __init__(self, name: str, argv: list[str], log: Path) -> None:
        self.name = name
        self.log = log
        self._out: IO[bytes] = open(log, "wb")  # noqa: SIM115  (closed in stop())
        self.proc = subprocess.Popen(argv, stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)

    def check(self) -> None:
        if self.proc.poll() is not None:
            tail = self.log.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{tail}")

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._out.close()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) of process ``pid`` (every thread), from ``/proc/PID/stat``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(what: str, ready: Callable[[], T | None], children: list[_Child], timeout_s: float = _STARTUP_S) -> T:
    """``ready()``'s first value that is not None (polled every 0.1 s); RuntimeError when a child
    exits or ``timeout_s`` passes first."""
    deadline = time.monotonic() + timeout_s
    while (value := ready()) is None:
        for child in children:
            child.check()
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} not ready within {timeout_s:g} s")
        time.sleep(0.1)
    return value


def _json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``; None while it is absent or being written."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _config(serial: str, out: Path, port: int, rate_hz: float, duration_s: float, realtime: str) -> str:
    return (f'[opencr]\nport = "{serial}"\n\n[control]\nrate_hz = {rate_hz}\n\n'
            f'[trajectory]\nkind = "figure_eight"\nduration = {duration_s}\nstart_delay_s = 1.0\n\n'
            f'[safety]\nwhen_done = "hold"\n\n[output]\nhealth = "{out / "health.json"}"\n\n'
            f'[realtime]\npolicy = "{realtime}"\n\n[metrics]\nport = {port}\n')


def run_bench(seconds: float, rate_hz: float, scrape_interval_s: float, realtime: str,
              work: Path) -> dict[str, float]:
    """Both daemons' CPU (% of one core) over ``seconds`` s and the ratio on/off."""
    cli = [sys.executable, "-m", "onboard.cli"]
    children: list[_Child] = []
    try:
        daemons: dict[str, tuple[_Child, Path, int]] = {}
        for name in ("off", "on"):
            folder = work / name
            folder.mkdir()
            endpoints = folder / "endpoints.json"
            sim = _Child(f"sim ({name})", [*cli, "sim", "mwor", "--endpoints", str(endpoints), "--no-lidar",
                                           "--log-format", "text"], folder / "sim.log")
            children.append(sim)
            serial = _wait_for(f"the simulator ({name})", lambda p=endpoints: _json(p), children)["opencr"]
            port = 0 if name == "off" else _free_port()
            config = folder / "mwor.toml"
            config.write_text(_config(serial, folder, port, rate_hz, seconds + 60.0, realtime))
            daemon = _Child(f"daemon ({name})", [*cli, "daemon", "mwor", "--config", str(config), "--log-format",
                                                 "text"], folder / "daemon.log")
            children.append(daemon)
            daemons[name] = (daemon, folder / "health.json", port)
        _wait_for("both daemons", lambda: all((_json(h) or {}).get("state") == "active"
                                              for _, h, _ in daemons.values()) or None, children)
        time.sleep(1.0)  # past the start-up's first-call costs
        url = f"http://127.0.0.1:{daemons['on'][2]}/metrics"
        cpu0 = {name: cpu_seconds(d.proc.pid) for name, (d, _, _) in daemons.items()}
        t0 = time.monotonic()
        scrapes = 0
        while (elapsed := time.monotonic() - t0) < seconds:
            for child in children:
                child.check()
            with urllib.request.urlopen(url, timeout=5.0) as response:
                response.read()
            scrapes += 1
            time.sleep(max(0.0, min(scrape_interval_s, seconds - (time.monotonic() - t0))))
        elapsed = time.monotonic() - t0
        cpu = {name: 100.0 * (cpu_seconds(d.proc.pid) - cpu0[name]) / elapsed for name, (d, _, _) in daemons.items()}
    finally:
        for child in reversed(children):
            child.stop()
    return {"seconds": round(elapsed, 2), "scrapes": scrapes, "cpu_off_percent": round(cpu["off"], 2),
            "cpu_on_percent": round(cpu["on"], 2),
            "ratio_on_off": round(cpu["on"] / cpu["off"], 3) if cpu["off"] > 0 else float("nan")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onboard.runtime.bench_metrics",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured time (s, default 20)")
    parser.add_argument("--rate", type=float, default=100.0, help="the daemons' control rate (Hz, default 100)")
    parser.add_argument("--scrape-interval", type=float, default=5.0,
                        help="how often the metrics daemon is scraped (s, default 5)")
    parser.add_argument("--realtime", choices=("other", "fifo"), default="other",
                        help="both daemons' [realtime] policy (default: other)")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-metrics-") as tmp:
        figures = run_bench(args.seconds, args.rate, args.scrape_interval, args.realtime, Path(tmp))
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"MWOR daemon at {args.rate:g} Hz, {figures['seconds']:g} s side by side: metrics off "
              f"{figures['cpu_off_percent']:.2f} % of a core, metrics on {figures['cpu_on_percent']:.2f} % "
              f"({figures['scrapes']} scrapes, every {args.scrape_interval:g} s); on/off {figures['ratio_on_off']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
