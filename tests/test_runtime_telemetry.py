"""Telemetry MCAP log: round trip, numpy payloads, cut files, and loss bound under SIGKILL."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from core.clock import SimClock
from onboard.runtime.bench_telemetry import kill_loss
from onboard.runtime.telemetry import TelemetryRecord, TelemetryWriter, read_telemetry

REPO = Path(__file__).resolve().parents[1]


def test_round_trip_numpy_and_standard_reader(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    clk = SimClock()
    with TelemetryWriter(path, clk, metadata={"robot": "mwor"}) as w:
        for k in range(50):
            w.log("/mwor/cmd", {"k": k, "wheel_speed": np.full(4, 0.5 * k, np.float32), "mode": "pi"})
            w.log("/mwor/state", {"k": k, "pose": (np.float64(k), 2.0, np.int64(3)), "ok": np.bool_(True),
                                  "nested": {"v": np.arange(2)}, "gap": float("nan")}, t=100.0 + k)
            clk.advance(0.01)
    recs = list(read_telemetry(path))
    assert len(recs) == 100
    cmd = [r for r in recs if r.topic == "/mwor/cmd"]
    state = [r for r in recs if r.topic == "/mwor/state"]
    assert cmd[3] == TelemetryRecord("/mwor/cmd", pytest.approx(clk.wall_offset + 0.03),
                                     {"k": 3, "wheel_speed": [1.5] * 4, "mode": "pi"})
    assert state[7].t == 107.0
    assert state[7].payload == {"k": 7, "pose": [7.0, 2.0, 3], "ok": True, "nested": {"v": [0, 1]},
                                "gap": None}

    with open(path, "rb") as f:  # a complete file for any MCAP reader, with jsonschema schemas
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 100
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == \
            {"/mwor/cmd": "json", "/mwor/state": "json"}
        schema = next(s for s in summary.schemas.values() if s.name == "mwor.state")
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["properties"]["pose"]["type"] == "array"
        assert sum(1 for _ in reader.iter_messages()) == 100


def test_truncated_file_reads_up_to_last_whole_record(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    with TelemetryWriter(path) as w:
        for k in range(200):
            w.log("/a", {"k": k, "x": [k * 0.1] * 3}, t=float(k))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    prev = 0
    for n in [*range(0, 64), *range(64, len(data), 97), len(data)]:
        cut.write_bytes(data[:n])
        ks = [r.payload["k"] for r in read_telemetry(cut)]
        assert ks == list(range(len(ks)))  # a prefix, never a garbled record
        assert len(ks) >= prev
        prev = len(ks)
    assert prev == 200
    cut.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError):
        list(read_telemetry(cut))


def test_quiet_stream_is_flushed_by_timer(tmp_path: Path) -> None:
    path = tmp_path / "quiet.mcap"
    w = TelemetryWriter(path, flush_interval=0.1)
    try:
        w.log("/mwor/health", {"state": "running"})
        deadline = time.monotonic() + 5.0
        while not list(read_telemetry(path)) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [r.payload for r in read_telemetry(path)] == [{"state": "running"}]
    finally:
        w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError):
        w.log("/x", {})


def test_sigkill_loses_at_most_last_second(tmp_path: Path) -> None:
    logged, recs, t_kill = kill_loss(tmp_path / "killed.mcap", rate_hz=200.0, kill_after=1.6)
    got = [r.payload["k"] for r in recs]
    assert got == sorted(logged)[: len(got)]  # a prefix of what was logged, in order
    must_have = {k for k, t in logged.items() if t < t_kill - 1.0}
    assert len(must_have) > 50
    assert must_have <= set(got), f"lost {len(must_have - set(got))} records older than 1 s before the kill"
    assert all(r.t == pytest.approx(logged[r.payload["k"]], abs=1e-6) for r in recs)
