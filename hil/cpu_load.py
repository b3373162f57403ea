"""The ``cpu_load`` host fault: the robot computer's perception running beside the daemon.

On the robot, SegNet (scene segmentation) and the lane pipeline run at full rate in their own
processes next to the control daemon. A ``cpu_load`` window of a cell's fault plan recreates that
load: :func:`start_cpu_load` starts ``processes`` perception processes (default 2; kinds alternate
"segnet", "lanes", "segnet", ...), each ``python -m hil.cpu_load --kind segnet|lanes --status FILE``:

* ``segnet``: the shipped CamVid SegNet (manifest model ``segnet_camvid``, loaded and verified
  through ``onboard.runtime.models`` as ``jetbridge segment`` does) segmenting synthetic frames of
  the model's input size (pre-processing, inference, class map);
* ``lanes``: the lane pipeline (``onboard.perception.lanes.pipeline``, method "segnet", as
  ``jetbridge lanes`` builds it) on synthetic road frames of the pipeline's working size.

Each infers in a loop as fast as it goes with onnxruntime's default thread count (one per core),
under SCHED_BATCH (window parameter ``batch``, default 1; 0 leaves SCHED_OTHER) at nice 10 (window
parameter ``nice``, 0..19; ``jetbridge deploy`` installs perception at ``Nice=10``): a daemon
without real-time scheduling loses its deadlines to it. So do the kernel's own ordinary threads,
among them the tty layer's flip-buffer workers that carry every pty byte (woken beside a running
perception thread they wait for the next scheduler tick, up to 4 ms): while a cell runs the engine
raises them above the load (:mod:`hil.cpu_layout`). It writes its status JSON every second
(``state`` "loading" → "running" → "stopped" or "error", frames, frames/s, frame latency
p50/p95/max in ms, CPU time used). :func:`start_cpu_load` returns
once every process reports "running", so the load is on before the daemon starts; the engine
terminates the processes when the cell ends. The window's ``start_s`` and ``duration_s`` are not
applied: the load runs for the whole cell.

:func:`cpu_load_figures` judges each process's frames/s (``>=`` :data:`MIN_FPS`) and the number of
processes that ran, so a load that silently did not run fails the cell.

The engine starts every cell's simulator under SCHED_FIFO (:func:`device_realtime_prefix`,
:data:`SIMULATOR_PRIORITY` 40: above the load, below the daemons' 50): it stands in for hardware
with a processor of its own that the onboard computer's load cannot slow down, and its record of
when commands arrived is what judges the daemon's timing. Under SCHED_OTHER the load delays the
simulator's own reading of the commands by milliseconds, which would be blamed on the daemon; above
the daemon it would preempt the daemon on a 2-core machine (measured: command period p99 2.7 ms at
60 against 0.66 ms at 40, MWOR cpu-load cell).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from faults.plans import FaultPlan
from hil.process import ManagedProcess, ProcessFailedError, read_json
from hil.report import Figure

__all__ = ["LOAD_KINDS", "MIN_FPS", "SIMULATOR_PRIORITY", "STATUS_DIR", "cpu_load_figures", "device_realtime_prefix",
           "load_kinds", "start_cpu_load"]

LOAD_KINDS = ("segnet", "lanes")
#: Frames/s below which a perception process counts as not having run.
#: nice value of the load processes: perception below the kernel's own nice-0 work (tty workers).
DEFAULT_NICE = 10
MIN_FPS = 1.0
#: Folder of a cell's output folder that holds the load's status files and logs.
STATUS_DIR = "cpu_load"
#: SCHED_FIFO priority of a cpu-load cell's simulator: above the daemons' default (50).
SIMULATOR_PRIORITY = 40
_PLAN_NAME = "plan.json"
_STATUS_PERIOD_S = 1.0
_LATENCY_WINDOW = 200


def load_kinds(processes: int) -> list[str]:
    """The kinds of ``processes`` perception processes: "segnet", "lanes", alternating."""
    return [LOAD_KINDS[i % len(LOAD_KINDS)] for i in range(processes)]


def _load_settings(plan: FaultPlan) -> tuple[int, str, int]:
    """(processes, scheduling policy, nice) of ``plan``'s cpu_load window; (0, "", 0) without one."""
    windows = [w for w in plan.windows if w.kind == "cpu_load"]
    if not windows:
        return 0, "", 0
    if len(windows) > 1:
        raise ValueError(f"fault plan {plan.name!r}: {len(windows)} cpu_load windows; the load is one window")
    value = windows[0].param("processes", 2.0)
    if not (value >= 1 and value == int(value) and value <= 64):
        raise ValueError(f"fault plan {plan.name!r}: cpu_load processes must be an integer in 1..64, got {value:g}")
    batch = windows[0].param("batch", 1.0)
    if batch not in (0.0, 1.0):
        raise ValueError(f"fault plan {plan.name!r}: cpu_load batch must be 0 or 1, got {batch:g}")
    nice = windows[0].param("nice", float(DEFAULT_NICE))
    if not (0 <= nice <= 19 and nice == int(nice)):
        raise ValueError(f"fault plan {plan.name!r}: cpu_load nice must be an integer in 0..19, got {nice:g}")
    return int(value), "batch" if batch else "other", int(nice)


def start_cpu_load(out_dir: Path, plan: FaultPlan, *, timeout_s: float = 90.0) -> list[ManagedProcess]:
    """Start the perception processes of ``plan``'s cpu_load window and return them once every one
    reports "running" (none: no window). Status files and logs go to ``out_dir/cpu_load/``.

    Raises ProcessFailedError (every started process stopped) when one exits or ``timeout_s`` s pass
    first; ValueError for a bad window.
    """
    count, policy, nice = _load_settings(plan)
    folder = Path(out_dir).absolute() / STATUS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.iterdir():
        if stale.is_file():
            stale.unlink()
    if count == 0:
        return []
    kinds = load_kinds(count)
    (folder / _PLAN_NAME).write_text(json.dumps({"processes": count, "kinds": kinds}) + "\n")
    root = Path(__file__).resolve().parents[1]
    procs: list[ManagedProcess] = []
    try:
        for i, kind in enumerate(kinds):
            stem = f"{i}_{kind}"
            argv = [sys.executable, "-m", "hil.cpu_load", "--kind", kind, "--status", str(folder / f"{stem}.json"),
                    "--policy", policy, "--nice", str(nice)]
            procs.append(ManagedProcess(f"cpu-load {stem}", argv, folder / f"{stem}.log", cwd=root))
        deadline = time.monotonic() + timeout_s
        waiting = list(range(count))
        while waiting:
            for i in list(waiting):
                proc = procs[i]
                status = read_json(folder / f"{i}_{kinds[i]}.json")
                if status.get("state") == "running":
                    waiting.remove(i)
                elif not proc.alive() or status.get("state") == "error":
                    raise ProcessFailedError(f"{proc.name} failed before running (exit {proc.returncode()}, "
                                             f"{status.get('error', 'no error reported')}):\n{proc.log_tail()}")
            if waiting and time.monotonic() > deadline:
                names = ", ".join(procs[i].name for i in waiting)
                raise ProcessFailedError(f"cpu load: {names} not running within {timeout_s:.0f} s:\n"
                                         + "\n".join(procs[i].log_tail(10) for i in waiting))
            if waiting:
                time.sleep(0.05)
    except BaseException:
        for proc in procs:
            proc.terminate(5.0)
        raise
    return procs


@functools.cache
def device_realtime_prefix(priority: int = SIMULATOR_PRIORITY) -> list[str]:
    """``chrt -f PRIORITY``: the command prefix that runs a cell's simulator under SCHED_FIFO (below the
    daemons' priority, above the load), since the hardware it stands in for (a microcontroller, an
    autopilot) is not slowed by the onboard computer's load; [] where chrt is missing or SCHED_FIFO is
    refused (the simulator then runs as an ordinary process)."""
    chrt = shutil.which("chrt")
    if chrt is None:
        return []
    prefix = [chrt, "-f", str(priority)]
    try:
        ok = subprocess.run([*prefix, sys.executable, "-c", ""], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return []
    return prefix if ok else []


def cpu_load_figures(out_dir: Path) -> list[Figure]:
    """Judged figures of the load of a cell: processes that ran (``>=`` the plan's count) and each
    process's frames/s (``>=`` MIN_FPS); its frame latency p50 as information."""
    folder = Path(out_dir) / STATUS_DIR
    plan = read_json(folder / _PLAN_NAME)
    expected = int(plan.get("processes", 1))
    kinds = list(plan.get("kinds", []))
    figures: list[Figure] = []
    ran = 0
    for i in range(max(expected, len(kinds))):
        kind = kinds[i] if i < len(kinds) else "?"
        status = read_json(folder / f"{i}_{kind}.json")
        fps = status.get("fps")
        fps = float(fps) if isinstance(fps, int | float) and math.isfinite(fps) else None
        if status.get("frames", 0) > 0:
            ran += 1
        figures.append(Figure(f"cpu_load_{i}_{kind}_fps", fps, "1/s", MIN_FPS, ">=",
                              f"frames/s of perception process {i} ({kind}) beside the daemon"))
        p50 = (status.get("latency_ms") or {}).get("p50")
        if isinstance(p50, int | float):
            figures.append(Figure(f"cpu_load_{i}_{kind}_latency_p50", float(p50), "ms", None, "<=",
                                  f"frame latency of perception process {i} ({kind}), information"))
    figures.insert(0, Figure("cpu_load_processes", float(ran), "", float(expected), ">=",
                             "perception processes that ran beside the daemon"))
    return figures


# ------------------------------------------------------------------------------ the load process


def _segnet_step(model_name: str) -> tuple[Callable[[int], None], str, tuple[int, int]]:
    """One SegNet frame per call, on synthetic frames of the model's input size."""
    import numpy as np

    from onboard.perception.segmenter import Segmenter
    from onboard.runtime.models import Manifest, SessionConfig, load_model

    model = load_model(model_name, SessionConfig(intra_op_threads=0), Manifest.load())
    segmenter = Segmenter(model)
    height, width = segmenter.spec.input_height, segmenter.spec.input_width
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(4)]

    def step(i: int) -> None:
        segmenter.segment(frames[i % len(frames)])

    return step, model_name, (width, height)


def _road_frame(width: int, height: int, shift: int, rng: Any) -> Any:
    """A synthetic road: grey asphalt, two bright lane lines converging to the horizon, noise."""
    import cv2
    import numpy as np

    img = np.full((height, width, 3), 70, np.uint8)
    img[: height // 2] = (150, 170, 200)
    horizon = height // 2
    for x_bottom in (width // 4 + shift, 3 * width // 4 + shift):
        cv2.line(img, (x_bottom, height - 1), (width // 2 + shift // 4, horizon), (235, 235, 235), 12)
    noise = rng.integers(-12, 13, img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def _lanes_step() -> tuple[Callable[[int], None], str, tuple[int, int]]:
    """One lane-pipeline frame per call, on synthetic road frames of the working size."""
    import numpy as np

    from onboard.perception.lanes.pipeline import LanePipeline, LanesConfig
    from onboard.perception.lanes.types import WORK_HEIGHT, WORK_WIDTH

    config = LanesConfig(method="segnet", threads=0)
    pipeline = LanePipeline.from_config(config)
    rng = np.random.default_rng(0)
    frames = [_road_frame(WORK_WIDTH, WORK_HEIGHT, s, rng) for s in (-40, -10, 10, 40)]

    def step(i: int) -> None:
        pipeline.process(frames[i % len(frames)], i / 30.0)

    return step, config.model, (WORK_WIDTH, WORK_HEIGHT)


def _write_status(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc) + "\n")
    os.replace(tmp, path)


def run_load(kind: str, status_path: Path, *, model: str = "segnet_camvid", max_s: float | None = None,
             policy: str = "batch", nice: int = 0) -> int:
    """Infer as fast as it goes until SIGTERM/SIGINT (or ``max_s`` s), writing the status file every
    second; 0 on a clean stop, 2 when the model cannot be loaded or a frame fails. ``policy``
    "batch": SCHED_BATCH (set before the model's threads start, so they inherit it); "other": as is;
    ``nice``: added to the process's nice value first (0..19)."""
    stop = {"flag": False}

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop["flag"] = True

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        if nice:
            os.nice(nice)
        return _infer_loop(kind, status_path, model, max_s, stop, policy)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _infer_loop(kind: str, status_path: Path, model: str, max_s: float | None, stop: dict[str, bool],
                policy: str) -> int:
    if policy == "batch":
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    base: dict[str, Any] = {"kind": kind, "pid": os.getpid(), "state": "loading", "frames": 0, "policy": policy}
    _write_status(status_path, {**base, "time": time.time()})
    try:
        step, model_name, size = _segnet_step(model) if kind == "segnet" else _lanes_step()
        step(0)  # warm-up: the first frame pays the session's one-time set-up
    except Exception as exc:  # any failure to set the load up is reported in the status
        _write_status(status_path, {**base, "state": "error", "error": f"{type(exc).__name__}: {exc}",
                                    "time": time.time()})
        print(f"cpu load {kind}: cannot start: {exc}", file=sys.stderr)
        return 2
    base.update(model=model_name, frame_size=list(size))
    latencies: deque[float] = deque(maxlen=_LATENCY_WINDOW)
    frames, frames_at_last, state, error = 0, 0, "running", None
    cpu0 = time.process_time()
    t0 = last = time.monotonic()

    def status() -> dict[str, Any]:
        now = time.monotonic()
        ordered = sorted(latencies)
        lat = ({"p50": round(ordered[len(ordered) // 2], 3),
                "p95": round(ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))], 3),
                "max": round(ordered[-1], 3)} if ordered else None)
        elapsed = now - t0
        return {**base, "state": state, "frames": frames, "elapsed_s": round(elapsed, 3),
                "fps": round(frames / elapsed, 3) if elapsed > 0 else 0.0,
                "fps_last_s": round((frames - frames_at_last) / max(now - last, 1e-9), 3),
                "latency_ms": lat, "cpu_s": round(time.process_time() - cpu0, 3), "error": error,
                "time": time.time()}

    _write_status(status_path, status())
    try:
        while not stop["flag"] and (max_s is None or time.monotonic() - t0 < max_s):
            t = time.perf_counter()
            step(frames + 1)
            latencies.append(1e3 * (time.perf_counter() - t))
            frames += 1
            if time.monotonic() - last >= _STATUS_PERIOD_S:
                _write_status(status_path, status())
                frames_at_last, last = frames, time.monotonic()
    except Exception as exc:  # a failing frame ends the load; the status says why
        state, error = "error", f"{type(exc).__name__}: {exc}"
    if state == "running":
        state = "stopped"
    _write_status(status_path, status())
    return 0 if state == "stopped" else 2


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.cpu_load --kind segnet|lanes --status FILE``."""
    parser = argparse.ArgumentParser(prog="python -m hil.cpu_load", description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=LOAD_KINDS, required=True)
    parser.add_argument("--status", type=Path, required=True, help="status JSON, rewritten every second")
    parser.add_argument("--model", default="segnet_camvid", help="manifest model of the segnet kind")
    parser.add_argument("--max-s", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--policy", choices=("batch", "other"), default="batch",
                        help="scheduling of the load: SCHED_BATCH (default) or left as it is")
    parser.add_argument("--nice", type=int, choices=range(0, 20), default=0, metavar="0..19",
                        help="added to the load's nice value (the cpu_load fault uses 10)")
    args = parser.parse_args(argv)
    args.status.parent.mkdir(parents=True, exist_ok=True)
    return run_load(args.kind, args.status, model=args.model, max_s=args.max_s, policy=args.policy,
                    nice=args.nice)


if __name__ == "__main__":
    sys.exit(main())
