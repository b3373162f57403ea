"""`jetbridge log export`: telemetry MCAP → one CSV per topic (values parsed back), PNG plots, cut
logs, big blobs, and bad input."""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.commands.log import ExportConfig, column_name, export_csv, flatten, register
from onboard.runtime.telemetry import TelemetryWriter, read_telemetry

T0 = 1_700_000_000.0
BIG = "iVBORw0KGgo" * 200  # a base64 PNG's worth of characters (2200)

NESTED_1 = {"pose": [1.5, -2.0, 0.25], "values": {"goal_velocity": 3, "name": 'a,b "q"'}, "flag": True,
            "missing": None, "deep": {"list": [{"a": 1}, {"a": 2, "b": [7, 8]}]}}
#: The same topic changing shape: a longer list, a field gone, a dict that became a scalar.
NESTED_2 = {"pose": [1.0, 2.0, 3.0, 4.0], "values": {"goal_velocity": 4.5}, "flag": False, "missing": 9,
            "deep": 5, "gap": float("nan")}


def _jetbridge(argv: list[str]) -> int:
    """The `jetbridge log` command as the dispatcher runs it (without depending on the install's
    entry points)."""
    parser = argparse.ArgumentParser(prog="jetbridge")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


@pytest.fixture
def log(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    with TelemetryWriter(path) as w:
        w.log("/test/nested", NESTED_1, t=T0)
        w.log("/test/blob", {"image": {"format": "png", "data": BIG}, "stamp": 12}, t=T0 + 0.25)
        w.log("/test/only_blob", {"data": BIG}, t=T0 + 0.3)
        w.log("/test/nested", NESTED_2, t=T0 + 0.5)
        w.log("/test/event", {"event": "started"}, t=T0 + 0.6)
        w.log("/test/event", {"event": "stopped"}, t=T0 + 0.9)
    return path


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def test_csv_holds_exactly_the_logged_values(log: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "csv"
    assert _jetbridge(["log", "export", str(log), "--csv", str(out)]) == 0
    err = capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["test.blob.csv", "test.event.csv", "test.nested.csv"]

    header, rows = _read_csv(out / "test.nested.csv")
    assert header == ["log_time", "pose.0", "pose.1", "pose.2", "pose.3", "values.goal_velocity", "values.name",
                      "flag", "missing", "deep", "deep.list.0.a", "deep.list.1.a", "deep.list.1.b.0",
                      "deep.list.1.b.1", "gap"]
    assert [float(r["log_time"]) for r in rows] == [T0, T0 + 0.5]
    first, second = rows
    assert [float(first[f"pose.{i}"]) for i in range(3)] == [1.5, -2.0, 0.25] and first["pose.3"] == ""
    assert [float(second[f"pose.{i}"]) for i in range(4)] == [1.0, 2.0, 3.0, 4.0]
    assert int(first["values.goal_velocity"]) == 3 and float(second["values.goal_velocity"]) == 4.5
    assert first["values.name"] == 'a,b "q"' and second["values.name"] == ""
    assert (first["flag"], second["flag"]) == ("true", "false")
    assert (first["missing"], int(second["missing"])) == ("", 9)
    assert first["deep"] == "" and int(second["deep"]) == 5
    assert [int(first[c]) for c in ("deep.list.0.a", "deep.list.1.a", "deep.list.1.b.0", "deep.list.1.b.1")] == \
        [1, 2, 7, 8]
    assert all(second[c] == "" for c in ("deep.list.0.a", "deep.list.1.b.1"))
    assert second["gap"] == ""  # NaN is logged as null

    header, rows = _read_csv(out / "test.blob.csv")
    assert header == ["log_time", "image.format", "stamp"]  # the base64 blob left out
    assert rows == [{"log_time": "1700000000.250000", "image.format": "png", "stamp": "12"}]
    assert "/test/blob" in err and "image.data" in err
    assert "/test/only_blob: skipped" in err

    _, rows = _read_csv(out / "test.event.csv")
    assert [r["event"] for r in rows] == ["started", "stopped"]


def test_topics_and_time_window(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    assert _jetbridge(["log", "export", str(log), "--csv", str(out), "--topics", "/test/nested,/test/event",
                       "--start", "0.4", "--end", "0.7"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["test.event.csv", "test.nested.csv"]
    assert [float(r["log_time"]) for r in _read_csv(out / "test.nested.csv")[1]] == [T0 + 0.5]
    assert [r["event"] for r in _read_csv(out / "test.event.csv")[1]] == ["started"]


def test_cut_log_is_read_up_to_the_cut(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    with TelemetryWriter(full) as w:
        for k in range(3000):
            w.log("/mwor/state", {"k": k, "pose": [0.001 * k, 0.0, 0.5]}, t=T0 + 0.01 * k)
    data = full.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6) + 5])  # no summary, and the last record cut in two
    out, err = tmp_path / "csv", io.StringIO()
    export_csv(cut, out, ExportConfig(progress_interval_s=1e-9), stream=err)
    rows = _read_csv(out / "mwor.state.csv")[1]
    ks = [int(r["k"]) for r in rows]
    assert 1000 < len(ks) < 3000 and ks == list(range(len(ks)))  # every whole record, in order
    assert len(ks) == sum(1 for _ in read_telemetry(cut))
    assert [float(r["pose.0"]) for r in rows[:3]] == [0.0, 0.001, 0.002]
    assert "1024 messages read" in err.getvalue()  # progress on the stream for a big log


def test_plot_writes_a_png_per_numeric_topic(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    log = tmp_path / "run.mcap"
    with TelemetryWriter(log) as w:
        for k in range(5):
            w.log("/test/state", {"pose": [0.1 * k, -0.1 * k], "speed": 0.2, "mode": "line"}, t=T0 + k)
            w.log("/test/event", {"event": f"tick {k}"}, t=T0 + k)
        w.log("/test/summary", {"ticks": 5}, t=T0 + 5)
    out = tmp_path / "plots"
    assert _jetbridge(["log", "export", str(log), "--plot", str(out)]) == 0
    err = capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["test.state.png"]
    assert (out / "test.state.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "/test/event: no numeric field" in err and "/test/summary: a single message" in err


def test_plot_without_matplotlib_says_what_to_install(log: Path, tmp_path: Path, capsys,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    assert _jetbridge(["log", "export", str(log), "--plot", str(tmp_path / "plots")]) == 2
    err = capsys.readouterr().err
    assert "matplotlib" in err and "sim" in err and "--csv" in err
    assert not (tmp_path / "plots").exists()


@pytest.mark.parametrize("case", ["garbage", "missing", "empty", "unknown-topic", "bad-window"])
def test_bad_input_exits_2_with_a_message(case: str, log: Path, tmp_path: Path, capsys) -> None:
    target, extra = log, []
    if case == "garbage":
        target = tmp_path / "garbage.mcap"
        target.write_bytes(b"PK\x03\x04 this is a zip, not a log" * 10)
    elif case == "missing":
        target = tmp_path / "absent.mcap"
    elif case == "empty":
        target = tmp_path / "empty.mcap"
        target.write_bytes(b"")
    elif case == "unknown-topic":
        extra = ["--topics", "/test/nested,/nope"]
    else:
        extra = ["--start", "2", "--end", "1"]
    assert _jetbridge(["log", "export", str(target), "--csv", str(tmp_path / "csv"), *extra]) == 2
    err = capsys.readouterr().err
    expected = {"garbage": "not an MCAP file", "missing": "no such file", "empty": "no JSON messages",
                "unknown-topic": "no topic /nope", "bad-window": "ends"}[case]
    assert err.startswith("jetbridge log export: error:") and expected in err
    if case == "unknown-topic":
        assert "/test/nested" in err  # names the topics the log has


# -- flattening of arbitrary nested JSON ----------------------------------------------------------

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: st.lists(children, min_size=1, max_size=4)
    | st.dictionaries(st.text("abcxyz_", min_size=1, max_size=4), children, min_size=1, max_size=4),
    max_leaves=12,
)


def _rebuild(leaves: list[tuple[tuple[Any, ...], Any]]) -> Any:
    """The JSON value back from its leaves (int parts are list indices, str parts dict keys)."""
    if len(leaves) == 1 and leaves[0][0] == ():
        return leaves[0][1]
    heads: dict[Any, list[tuple[tuple[Any, ...], Any]]] = {}
    for path, value in leaves:
        heads.setdefault(path[0], []).append((path[1:], value))
    if all(isinstance(k, int) for k in heads):
        assert list(heads) == list(range(len(heads)))  # indices in order, none missing
        return [_rebuild(v) for v in heads.values()]
    return {k: _rebuild(v) for k, v in heads.items()}


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.text("abc", min_size=1, max_size=3), _json, min_size=1, max_size=4))
def test_flatten_keeps_every_leaf_of_any_nested_json(payload: dict[str, Any]) -> None:
    leaves = list(flatten(payload, max_string_chars=1024, max_list_items=1024))
    assert not any(is_blob for _, _, is_blob in leaves)
    assert _rebuild([(p, v) for p, v, _ in leaves]) == payload


def test_flatten_marks_blobs_and_names_columns() -> None:
    payload = {"scan": {"ranges": list(range(2000)), "frame_id": "laser"}, "map": {"data": BIG}}
    leaves = list(flatten(payload, max_string_chars=1024, max_list_items=1024))
    assert [(column_name(p), v, b) for p, v, b in leaves] == \
        [("scan.ranges", None, True), ("scan.frame_id", "laser", False), ("map.data", None, True)]
    assert column_name(()) == "value" and column_name(("poses", 0, "position", "x")) == "poses.0.position.x"
