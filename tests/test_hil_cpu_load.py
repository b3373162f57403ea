"""The cpu_load host fault: perception processes started, running, judged, and stopped without trace."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from faults.plans import FaultPlan, FaultWindow
from hil.cpu_load import (
    MIN_FPS,
    SIMULATOR_PRIORITY,
    STATUS_DIR,
    cpu_load_figures,
    device_realtime_prefix,
    load_kinds,
    start_cpu_load,
)
from hil.process import ProcessFailedError, read_json


def _plan(processes: float | None = 2.0) -> FaultPlan:
    params = {} if processes is None else {"processes": processes}
    return FaultPlan("cpu-load", (FaultWindow("cpu_load", 0.0, params=params),))


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_kinds_alternate() -> None:
    assert load_kinds(1) == ["segnet"]
    assert load_kinds(3) == ["segnet", "lanes", "segnet"]


def test_no_window_starts_nothing(tmp_path: Path) -> None:
    assert start_cpu_load(tmp_path, FaultPlan()) == []


@pytest.mark.parametrize("bad", [0.0, 1.5, 65.0])
def test_bad_process_count(tmp_path: Path, bad: float) -> None:
    with pytest.raises(ValueError, match="processes"):
        start_cpu_load(tmp_path, _plan(bad))


def test_bad_batch_flag(tmp_path: Path) -> None:
    plan = FaultPlan("x", (FaultWindow("cpu_load", 0.0, params={"batch": 0.5}),))
    with pytest.raises(ValueError, match="batch"):
        start_cpu_load(tmp_path, plan)


def test_device_realtime_prefix_runs_under_fifo() -> None:
    prefix = device_realtime_prefix()
    if not prefix:
        pytest.skip("chrt missing or SCHED_FIFO refused here")
    probe = "import os; print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)"
    out = subprocess.run([*prefix, sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.split() == [str(os.SCHED_FIFO), str(SIMULATOR_PRIORITY)]


def test_two_windows_refused(tmp_path: Path) -> None:
    plan = FaultPlan("x", (FaultWindow("cpu_load", 0.0), FaultWindow("cpu_load", 1.0)))
    with pytest.raises(ValueError, match="one window"):
        start_cpu_load(tmp_path, plan)


def _write(folder: Path, name: str, doc: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps(doc))


def test_figures_judge_each_process(tmp_path: Path) -> None:
    folder = tmp_path / STATUS_DIR
    _write(folder, "plan.json", {"processes": 2, "kinds": ["segnet", "lanes"]})
    _write(folder, "0_segnet.json", {"state": "stopped", "frames": 50, "fps": 12.5, "latency_ms": {"p50": 40.0}})
    _write(folder, "1_lanes.json", {"state": "stopped", "frames": 1, "fps": 0.2})
    figs = {f.name: f for f in cpu_load_figures(tmp_path)}
    assert figs["cpu_load_processes"].passed and figs["cpu_load_processes"].value == 2
    assert figs["cpu_load_0_segnet_fps"].passed and figs["cpu_load_0_segnet_fps"].limit == MIN_FPS
    assert not figs["cpu_load_1_lanes_fps"].passed  # too slow: the load did not really run
    assert not figs["cpu_load_0_segnet_latency_p50"].judged
    assert all(f.source == "judge" for f in figs.values())


def test_figures_fail_when_the_load_never_ran(tmp_path: Path) -> None:
    _write(tmp_path / STATUS_DIR, "plan.json", {"processes": 2, "kinds": ["segnet", "lanes"]})
    figs = {f.name: f for f in cpu_load_figures(tmp_path)}
    assert not figs["cpu_load_processes"].passed
    assert figs["cpu_load_0_segnet_fps"].value is None and not figs["cpu_load_0_segnet_fps"].passed
    assert not figs["cpu_load_1_lanes_fps"].passed
    assert not [f for f in cpu_load_figures(tmp_path / "nothing") if f.passed and f.judged]


@pytest.mark.hil
def test_load_runs_consumes_cpu_and_stops_clean(tmp_path: Path) -> None:
    procs = start_cpu_load(tmp_path, _plan(2.0))
    pids = [p.pid for p in procs]
    try:
        assert len(procs) == 2
        folder = tmp_path / STATUS_DIR
        for i, kind in enumerate(["segnet", "lanes"]):
            status = read_json(folder / f"{i}_{kind}.json")
            assert status["state"] == "running" and status["policy"] == "batch"
        for pid in pids:  # every thread of the load (onnxruntime's pool too) is SCHED_BATCH
            assert {os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{pid}/task")} == {os.SCHED_BATCH}
        cpu0 = [sum(psutil.Process(pid).cpu_times()[:2]) for pid in pids]
        time.sleep(3.0)
        cpu1 = [sum(psutil.Process(pid).cpu_times()[:2]) for pid in pids]
        assert all(b - a > 0.5 for a, b in zip(cpu0, cpu1, strict=True)), (cpu0, cpu1)
        assert all(p.alive() for p in procs)
    finally:
        codes = [p.terminate(5.0) for p in procs]
    assert codes == [0, 0]  # a clean stop on SIGTERM
    assert all(_gone(pid) for pid in pids)
    for i, kind in enumerate(["segnet", "lanes"]):
        status = read_json(tmp_path / STATUS_DIR / f"{i}_{kind}.json")
        assert status["state"] == "stopped" and status["frames"] >= 3 and status["latency_ms"]["p50"] > 0
        assert status["cpu_s"] > 0.5
    figs = cpu_load_figures(tmp_path)
    assert all(f.passed for f in figs if f.judged), [(f.name, f.value) for f in figs]


@pytest.mark.hil
def test_start_timeout_is_clear_and_leaves_nothing(tmp_path: Path) -> None:
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    with pytest.raises(ProcessFailedError, match="not running within"):
        start_cpu_load(tmp_path, _plan(1.0), timeout_s=0.0)
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before and not _gone(p.pid)]
    assert left == []


def test_a_model_that_cannot_load_is_reported(tmp_path: Path) -> None:
    import signal

    from hil.cpu_load import run_load

    before = signal.getsignal(signal.SIGTERM)
    status = tmp_path / "s.json"
    assert run_load("segnet", status, model="no_such_model", policy="other") == 2
    doc = read_json(status)
    assert doc["state"] == "error" and "no_such_model" in doc["error"]
    assert signal.getsignal(signal.SIGTERM) is before
