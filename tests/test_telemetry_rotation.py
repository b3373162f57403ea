"""Telemetry log rotation: by size and age, every file a whole MCAP, the disk budget kept, the
[output] settings, and the SIGKILL loss bound in the current file."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from core.clock import SimClock
from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.daemon import OutputConfig
from onboard.runtime.lifecycle import LifecycleDaemon
from onboard.runtime.loop import LoopTick
from onboard.runtime.telemetry import (
    RotationPolicy,
    TelemetryWriter,
    read_telemetry,
    read_telemetry_series,
    rotated_path,
    telemetry_files,
)

STATE = {"wheel_position": [0.1, 0.2, 0.3, 0.4], "pose": [0.5, -0.2, 0.7], "battery_voltage": 12.0}


def _read_whole(path: Path) -> list[dict]:
    """The messages of a closed MCAP through the standard reader (summary and footer required)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, f"{path.name} has no summary"
        payloads = [json.loads(m.data) for _, _, m in reader.iter_messages()]
        assert summary.statistics.message_count == len(payloads)
        assert {c.topic for c in summary.channels.values()} == {"/mwor/state", "/mwor/event"}
    with open(path, "rb") as f:
        metadata = [r.metadata for r in StreamReader(f).records if isinstance(r, Metadata)]
    assert metadata == [{"robot": "mwor"}]  # every file says whose it is
    return payloads


def test_size_rotation_closes_whole_files_that_read_back_in_order(tmp_path: Path) -> None:
    path = tmp_path / "daemon.mcap"
    limit = 20_000
    with TelemetryWriter(path, metadata={"robot": "mwor"}, rotation=RotationPolicy(max_bytes=limit)) as w:
        w.log("/mwor/event", {"event": "started"}, t=1.0)
        for k in range(1500):
            w.log("/mwor/state", {"k": k, **STATE}, t=2.0 + k * 0.01)
    files = telemetry_files(path)
    assert files[0] == path and files[1] == tmp_path / "daemon.0001.mcap" == rotated_path(path, 1)
    assert len(files) == w.rotations + 1 >= 5
    ks: list[int] = []
    for f in files:
        size = f.stat().st_size
        assert size <= limit, f"{f.name}: {size} bytes"
        payloads = _read_whole(f)
        ks += [p["k"] for p in payloads if "k" in p]
        if f != files[-1]:
            assert size > limit - 200  # filled up to the limit, less one record
    assert ks == list(range(1500))  # nothing lost or repeated at the seams
    series = list(read_telemetry_series(path))
    assert [r.payload["k"] for r in series if r.topic == "/mwor/state"] == ks
    assert series[0].payload == {"event": "started"}
    sequences = []
    with open(files[2], "rb") as f:
        sequences = [m.sequence for _, c, m in make_reader(f).iter_messages() if c.topic == "/mwor/state"]
    assert sequences[0] > 1 and sequences == list(range(sequences[0], sequences[0] + len(sequences)))


def test_budget_deletes_the_oldest_and_the_log_stays_within_it(tmp_path: Path) -> None:
    path = tmp_path / "daemon.mcap"
    policy = RotationPolicy(max_bytes=10_000, budget_bytes=35_000)
    peak = 0
    with TelemetryWriter(path, metadata={"robot": "mwor"}, rotation=policy) as w:
        w.log("/mwor/event", {"event": "started"}, t=1.0)
        for k in range(3000):
            w.log("/mwor/state", {"k": k, **STATE}, t=2.0 + k * 0.01)
            if k % 50 == 0:
                w.flush()
                peak = max(peak, sum(f.stat().st_size for f in telemetry_files(path)))
    files = telemetry_files(path)
    total = sum(f.stat().st_size for f in files)
    assert w.rotations >= 15
    assert total <= policy.budget_bytes and peak <= policy.budget_bytes, (total, peak)
    assert not path.exists()  # the first file was the oldest
    names = [f.name for f in files]
    assert names == [rotated_path(path, i).name for i in range(w.rotations - len(files) + 1, w.rotations + 1)]
    assert len(files) == 3  # two closed files and the current one fit in 35 kB of 10 kB files
    ks = [p["k"] for f in files for p in _read_whole(f) if "k" in p]
    assert ks[-1] == 2999 and ks == list(range(ks[0], 3000))  # the newest data, unbroken


def test_age_rotation(tmp_path: Path) -> None:
    path = tmp_path / "daemon.mcap"
    with TelemetryWriter(path, metadata={"robot": "mwor"}, rotation=RotationPolicy(max_age_s=0.15)) as w:
        w.log("/mwor/event", {"event": "started"})
        t_end = time.monotonic() + 0.5
        k = 0
        while time.monotonic() < t_end:
            w.log("/mwor/state", {"k": k, **STATE})
            k += 1
            time.sleep(0.005)
    files = telemetry_files(path)
    assert 3 <= len(files) <= 4, [f.name for f in files]
    assert [p["k"] for f in files for p in _read_whole(f) if "k" in p] == list(range(k))


def test_a_new_run_with_rotation_keeps_the_earlier_runs_and_without_it_touches_nothing(tmp_path: Path) -> None:
    path = tmp_path / "daemon.mcap"
    stale = [rotated_path(path, i) for i in (1, 2, 12345)]
    for f in stale:
        f.write_bytes(b"old")
    other = tmp_path / "daemon.0001.mcap.bak"
    other.write_bytes(b"keep")
    TelemetryWriter(path).close()
    assert all(f.exists() for f in stale)  # no rotation configured: the writer owns only its file
    assert telemetry_files(path) == [path, *stale]
    # a restart (after a crash, say) goes on after the last file: the crashed run's log stays
    with TelemetryWriter(path, rotation=RotationPolicy(max_bytes=5_000)) as w:
        w.log("/t/x", {"k": 1})
        assert w.current_path == rotated_path(path, 12346) and w.rotations == 0
    assert telemetry_files(path) == [path, *stale, rotated_path(path, 12346)] and other.exists()
    assert [r.payload["k"] for r in read_telemetry(rotated_path(path, 12346))] == [1]


def test_a_restart_keeps_to_the_budget_deleting_the_oldest_runs_first(tmp_path: Path) -> None:
    path = tmp_path / "daemon.mcap"
    policy = RotationPolicy(max_bytes=4_000, budget_bytes=12_000)
    for run in range(6):  # six short runs, one file each
        with TelemetryWriter(path, rotation=policy) as w:
            for k in range(20):
                w.log("/t/x", {"run": run, "k": k, "pad": "x" * 40})
    files = telemetry_files(path)
    assert sum(f.stat().st_size for f in files) <= policy.budget_bytes
    runs = [r.payload["run"] for f in files for r in read_telemetry(f)][::20]
    assert runs == list(range(6 - len(files), 6)) and len(files) >= 2  # the newest runs, whole, in order


def test_rotation_settings_of_the_output_table() -> None:
    assert OutputConfig().rotation is None  # off by default
    out = config_from_dict({"telemetry": "t.mcap", "rotate_mb": 2, "rotate_s": 600, "budget_mb": 50.5}, OutputConfig)
    assert out.rotation == RotationPolicy(max_bytes=2_000_000, max_age_s=600.0, budget_bytes=50_500_000)
    assert config_from_dict({"rotate_s": 60}, OutputConfig).rotation == RotationPolicy(max_age_s=60.0)
    bad = [({"rotate_mb": 0}, "rotate_mb"), ({"budget_mb": 10}, "needs a size limit"),
           ({"rotate_mb": 20, "budget_mb": 10}, "must not exceed"), ({"rotate_s": -1}, "rotate_s")]
    for table, message in bad:
        with pytest.raises(ConfigError, match=message):
            config_from_dict(table, OutputConfig)


@dataclass(frozen=True)
class _ChattyConfig:
    ticks: int = 400
    output: OutputConfig = field(default_factory=OutputConfig)


class _Chatty(LifecycleDaemon[_ChattyConfig]):
    """A daemon that logs one state per tick, to see the scaffold open a rotating log."""

    name = "chatty"
    config_type = _ChattyConfig

    def loop_rate_hz(self) -> float:
        return 100.0

    def step(self, tick: LoopTick | None) -> bool:
        assert self.telemetry is not None and tick is not None
        self.telemetry.log("/chatty/state", {"k": tick.index, **STATE})
        return tick.index + 1 < self.config.ticks


def test_the_daemon_scaffold_opens_a_rotating_log(tmp_path: Path) -> None:
    out = OutputConfig(telemetry=tmp_path / "log" / "chatty.mcap", rotate_mb=0.01)
    assert _Chatty(_ChattyConfig(output=out), clock=SimClock()).run() == 0
    files = telemetry_files(out.telemetry)  # type: ignore[arg-type]
    assert len(files) >= 3 and all(f.stat().st_size <= 10_000 for f in files)
    ks = [r.payload["k"] for r in read_telemetry_series(out.telemetry) if r.topic == "/chatty/state"]  # type: ignore[arg-type]
    assert ks == list(range(400))


_CHILD = """
import sys, time
from onboard.runtime.telemetry import RotationPolicy, TelemetryWriter
w = TelemetryWriter(sys.argv[1], flush_interval=0.5, rotation=RotationPolicy(max_bytes=8_000))
k = 0
next_t = time.monotonic()
while True:
    t = time.time()
    w.log("/mwor/state", {"k": k, "pose": [0.0, 1.0, 2.0]}, t=t)
    sys.stdout.write(f"{k} {t!r}\\n")
    sys.stdout.flush()
    k += 1
    next_t += 0.005
    time.sleep(max(0.0, next_t - time.monotonic()))
"""


def test_sigkill_loses_at_most_the_bound_in_the_current_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        time.sleep(1.6)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        rest = proc.stdout.read()
    finally:
        proc.kill()
        proc.wait(timeout=10)
    logged = {int(k): float(t) for k, t in (line.split() for line in (first + rest).splitlines())}
    files = telemetry_files(path)
    assert len(files) >= 3  # rotated while it ran: closed files and the cut current one
    for f in files[:-1]:
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None  # closed whole
    got = [r.payload["k"] for f in files for r in read_telemetry(f)]
    assert got == sorted(logged)[: len(got)]  # a prefix of what was logged, in order, across the files
    must_have = {k for k, t in logged.items() if t < t_kill - 1.0}
    assert len(must_have) > 50
    assert must_have <= set(got), f"lost {len(must_have - set(got))} records older than 1 s before the kill"
    in_current = [r.payload["k"] for r in read_telemetry(files[-1])]
    assert in_current, "the current file holds what was flushed into it"
