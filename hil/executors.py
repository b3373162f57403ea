"""Where HIL cells run: each in its own worker process, on this machine or on a Dask cluster.

A cell runs in a fresh Python process (``python -m hil.executors TASK``) started in its own
session, which imports the robot's run module, calls ``cell_spec`` and ``run_cell`` and writes the
raw ``CellResult`` as JSON into the cell's folder. The process that asked waits for it with the
cell's timeout; a cell that overruns, or a run that is interrupted, is stopped with its whole
process tree: SIGTERM to the worker (which stops the simulator and daemon it started, as
``hil.process`` does on a signal), then SIGKILL to every process and process group still left of
that tree. One process per cell, rather than a shared pool, lets one hung cell be killed without
touching the cells beside it, and works inside a Dask worker too (daemonic processes there may not
use ``multiprocessing`` children).

Executors, both ``submit(task, cell_dir) -> concurrent.futures.Future[CellOutcome]``:

- ``LocalExecutor(jobs)``: at most ``jobs`` cells at once on this machine.
- ``DaskExecutor(address)``: each cell is a task on a Dask distributed cluster; the worker runs it
  in a temporary folder and returns the folder as a tar archive, unpacked here into ``cell_dir``,
  so the artefacts end up on the machine that asked. Needs the ``cluster`` extra.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hil.report import CellResult, Figure

TASK_FILE = "cell-task.json"
RESULT_FILE = "cell-result.json"
WORKER_LOG = "worker.log"
STOP_GRACE_S = 15.0


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to run one cell: the cell (``Cell.to_dict()``) and its robot's module."""

    name: str
    cell: Mapping[str, Any]
    module: str
    timeout_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "cell": dict(self.cell), "module": self.module, "timeout_s": self.timeout_s}


@dataclass
class CellOutcome:
    """How a cell's worker ended: ``done`` (result holds the raw CellResult as a dict), ``timeout``,
    ``crashed`` (no result) or ``interrupted`` (the run was stopped)."""

    status: str
    result: dict[str, Any] | None = None
    message: str = ""
    host: str = field(default_factory=platform.node)
    wall_s: float = 0.0
    started: float = 0.0


# ----------------------------------------------------------------------------------------- (de)serialising


def result_to_dict(result: CellResult, cell_dir: Path) -> dict[str, Any]:
    """A CellResult as JSON-able data; plot paths relative to ``cell_dir`` when inside it."""
    cell_dir = cell_dir.absolute()
    plots = [str(p.absolute().relative_to(cell_dir)) if p.absolute().is_relative_to(cell_dir) else str(p)
             for p in result.plots]
    return {"name": result.name, "robot": result.robot, "scenario": result.scenario, "fault": result.fault,
            "figures": [asdict(f) for f in result.figures], "plots": plots, "logs": dict(result.logs),
            "error": result.error, "duration_s": result.duration_s, "expect": result.expect,
            "expect_failed": list(result.expect_failed), "control": result.control}


def result_from_dict(data: Mapping[str, Any], cell_dir: Path) -> CellResult:
    """The inverse of ``result_to_dict``; relative plot paths are resolved against ``cell_dir``."""
    return CellResult(name=data["name"], robot=data["robot"], scenario=data["scenario"],
                      fault=data.get("fault", "none"), figures=[Figure(**f) for f in data.get("figures", [])],
                      plots=[cell_dir / p for p in data.get("plots", [])], logs=dict(data.get("logs", {})),
                      error=data.get("error"), duration_s=float(data.get("duration_s", 0.0)),
                      expect=data.get("expect", "pass"), expect_failed=tuple(data.get("expect_failed", ())),
                      control=data.get("control", "none"))


# ----------------------------------------------------------------------------------------- the worker


def _worker_main(cell_dir: Path) -> int:
    """Entry of the worker process: run the cell described by ``cell_dir/cell-task.json``."""
    from hil.cli_common import stop_processes_on_signals
    from hil.engine import load_harness, register_harness, run_cell
    from hil.matrix import Cell

    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]
    stop_processes_on_signals()
    task = json.loads((cell_dir / TASK_FILE).read_text())
    cell = Cell.from_dict(task["cell"])
    started = time.monotonic()

    def progress(message: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)

    try:
        register_harness(cell.robot, task["module"])  # the asking side's registry entry
        harness = load_harness(cell.robot)
        spec = cell.spec(harness)
        progress(f"cell {cell.name}: {spec!r}")
        result = run_cell(cell_dir, spec, progress, harness)
    except Exception as exc:  # a cell that raises is a failed cell, not a crashed runner
        traceback.print_exc()
        result = CellResult(name=cell.name, robot=cell.robot, scenario=cell.scenario, fault=cell.fault,
                            error=f"{type(exc).__name__}: {exc}", duration_s=time.monotonic() - started)
    result.name = cell.name
    data = result_to_dict(result, cell_dir)
    tmp = cell_dir / (RESULT_FILE + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    tmp.replace(cell_dir / RESULT_FILE)
    progress(f"cell {cell.name}: {'passed' if result.passed else 'failed'} in {result.duration_s:.1f} s")
    return 0


def _worker_env() -> dict[str, str]:
    """The environment of a worker: this one, with this interpreter's import path (so modules a
    caller registered, from wherever it imported them, import there too)."""
    paths = [p for p in sys.path if p]
    old = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([*paths, *([old] if old else [])])}


# ----------------------------------------------------------------------------------------- process trees


def kill_tree(pid: int, grace_s: float | None = None) -> int:
    """Stop process ``pid`` and every descendant: SIGTERM to ``pid``, up to ``grace_s`` s for it to
    stop its own children, then SIGKILL to every process (and its process group) of the tree still
    alive. Returns how many processes the tree had."""
    import psutil

    grace_s = STOP_GRACE_S if grace_s is None else grace_s
    try:
        root = psutil.Process(pid)
        tree = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0
    with contextlib.suppress(psutil.NoSuchProcess):
        root.send_signal(signal.SIGTERM)
    psutil.wait_procs([root], timeout=grace_s)
    with contextlib.suppress(psutil.NoSuchProcess):
        tree += [p for p in root.children(recursive=True) if p not in tree]
    kill_processes(tree)
    return len(tree)


def kill_processes(procs: list[Any]) -> None:
    """SIGKILL each psutil process still running and its process group (never this process's own)."""
    import psutil

    own_group = os.getpgrp()
    for proc in procs:
        try:
            if not proc.is_running():
                continue
            group = os.getpgid(proc.pid)
            if group != own_group and group > 1:
                os.killpg(group, signal.SIGKILL)
            proc.kill()
        except (psutil.NoSuchProcess, ProcessLookupError, PermissionError):
            pass
    psutil.wait_procs(procs, timeout=5.0)


def become_subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux ``PR_SET_CHILD_SUBREAPER``),
    so a process whose parent died is still found among this process's children at teardown."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    return libc.prctl(36, 1, 0, 0, 0) == 0  # PR_SET_CHILD_SUBREAPER


def kill_descendants() -> int:
    """SIGKILL every descendant of this process (teardown of the runner itself); returns how many."""
    import psutil

    procs = psutil.Process().children(recursive=True)
    kill_processes(procs)
    for proc in procs:  # orphans re-parented here are not known to subprocess: reap them
        with contextlib.suppress(ChildProcessError, OSError):
            os.waitpid(proc.pid, os.WNOHANG)
    return len(procs)


def log_tails(cell_dir: Path, lines: int = 25) -> dict[str, str]:
    """The last ``lines`` of every log file in ``cell_dir``, by file name."""
    tails = {}
    for path in sorted(cell_dir.glob("*.log")):
        with contextlib.suppress(OSError):
            tails[f"{path.name} (tail)"] = "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    return tails


# ----------------------------------------------------------------------------------------- one cell


def run_isolated(task: CellTask, cell_dir: Path, should_stop: Callable[[], bool] = lambda: False,
                 poll_s: float = 0.2) -> CellOutcome:
    """Run ``task`` in a fresh worker process writing into ``cell_dir`` (emptied first); wait for it
    up to the task's timeout and kill its process tree on a timeout or when ``should_stop()``."""
    cell_dir = cell_dir.absolute()
    if cell_dir.exists():
        shutil.rmtree(cell_dir)
    cell_dir.mkdir(parents=True)
    (cell_dir / TASK_FILE).write_text(json.dumps(task.to_dict(), indent=1, default=str))
    started_wall, started = time.time(), time.monotonic()
    with open(cell_dir / WORKER_LOG, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "hil.executors", str(cell_dir)], stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                env=_worker_env(), cwd=cell_dir)
    status, message = "done", ""
    try:
        while proc.poll() is None:
            if time.monotonic() - started > task.timeout_s:
                count = kill_tree(proc.pid)
                status = "timeout"
                message = (f"timed out after {task.timeout_s:g} s: the cell was killed with its process tree "
                           f"({count} processes)")
                break
            if should_stop():
                kill_tree(proc.pid)
                status, message = "interrupted", "the run was interrupted"
                break
            time.sleep(poll_s)
    finally:
        if proc.poll() is None:  # an exception here (e.g. KeyboardInterrupt) must not leave it behind
            kill_tree(proc.pid)
        proc.wait()
    outcome = CellOutcome(status=status, message=message, wall_s=time.monotonic() - started, started=started_wall)
    result_path = cell_dir / RESULT_FILE
    if status == "done":
        if result_path.exists():
            outcome.result = json.loads(result_path.read_text())
        else:
            outcome.status = "crashed"
            outcome.message = f"the worker exited with {proc.returncode} without a result"
    return outcome


def outcome_result(task: CellTask, outcome: CellOutcome, cell_dir: Path) -> CellResult:
    """The raw CellResult of an outcome; for a cell without one, a failed result with its log tails."""
    if outcome.result is not None:
        return result_from_dict(outcome.result, cell_dir)
    cell = task.cell
    return CellResult(name=task.name, robot=cell["robot"], scenario=cell["scenario"], fault=cell.get("fault", "none"),
                      error=f"{outcome.status}: {outcome.message}", logs=log_tails(cell_dir),
                      duration_s=outcome.wall_s)


# ----------------------------------------------------------------------------------------- executors


class LocalExecutor:
    """Up to ``jobs`` cells at once, each in its own worker process on this machine."""

    def __init__(self, jobs: int = 1) -> None:
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = jobs
        self.description = f"local processes, {jobs} at a time"
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="hil-cell")

    def submit(self, task: CellTask, cell_dir: Path) -> Future[CellOutcome]:
        return self._pool.submit(run_isolated, task, cell_dir, self._stop.is_set)

    def shutdown(self, kill: bool = False) -> None:
        """Wait for the running cells, or (``kill``) stop them with their process trees."""
        if kill:
            self._stop.set()
        self._pool.shutdown(wait=True, cancel_futures=kill)


def _pack(folder: Path) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        for path in sorted(folder.rglob("*")):
            if path.is_file() and not path.is_symlink():
                tar.add(path, arcname=str(path.relative_to(folder)), recursive=False)
    return buffer.getvalue()


def _unpack(archive: bytes, folder: Path) -> None:
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(folder, filter="data")


def run_remote(task_data: dict[str, Any], stop_event: str) -> tuple[dict[str, Any], bytes]:
    """A Dask task: run the cell in a temporary folder on the worker's machine and return the outcome
    and the folder as a tar.gz archive. Stops early when the Dask event ``stop_event`` is set."""
    from distributed import Event

    task = CellTask(**task_data)
    event = Event(stop_event)
    last_check = [0.0]

    def should_stop() -> bool:
        if time.monotonic() - last_check[0] < 1.0:
            return False
        last_check[0] = time.monotonic()
        return bool(event.is_set())

    with tempfile.TemporaryDirectory(prefix="jetbridge-hil-") as tmp:
        cell_dir = Path(tmp) / task.name
        outcome = run_isolated(task, cell_dir, should_stop)
        return asdict(outcome), _pack(cell_dir)


class DaskExecutor:
    """Each cell a task on the Dask distributed cluster at ``address`` (e.g. ``tcp://10.0.0.5:8786``),
    or on a given ``distributed.Client``; at most ``jobs`` cells in flight (default: the cluster's
    worker threads)."""

    def __init__(self, address: str | Any, jobs: int | None = None, connect_timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError as exc:
            raise RuntimeError("--cluster needs Dask distributed: pip install 'jetbridge[cluster]'") from exc
        if isinstance(address, str):
            self.client = Client(address, timeout=connect_timeout_s)
            self._own_client = True
        else:
            self.client, self._own_client = address, False
        threads = sum(self.client.nthreads().values()) or 1
        self.jobs = jobs or threads
        self.description = f"Dask cluster {self.client.scheduler.address}, {self.jobs} cells in flight"
        self._stop = threading.Event()
        self._stop_event = f"jetbridge-hil-stop-{uuid.uuid4().hex}"
        self._pool = ThreadPoolExecutor(max_workers=self.jobs, thread_name_prefix="hil-dask")

    def submit(self, task: CellTask, cell_dir: Path) -> Future[CellOutcome]:
        return self._pool.submit(self._run, task, cell_dir)

    def _run(self, task: CellTask, cell_dir: Path) -> CellOutcome:
        if self._stop.is_set():
            return CellOutcome("interrupted", message="the run was interrupted")
        future = self.client.submit(run_remote, task.to_dict(), self._stop_event, pure=False,
                                    key=f"hil-{task.name}-{uuid.uuid4().hex[:8]}")
        while True:
            try:
                outcome_data, archive = future.result(timeout=0.5)
                break
            except TimeoutError:
                if self._stop.is_set():
                    future.cancel()
                    return CellOutcome("interrupted", message="the run was interrupted")
        _unpack(archive, cell_dir.absolute())
        return CellOutcome(**outcome_data)

    def shutdown(self, kill: bool = False) -> None:
        if kill:
            from distributed import Event

            self._stop.set()
            with contextlib.suppress(Exception):
                Event(self._stop_event, client=self.client).set()
        self._pool.shutdown(wait=True, cancel_futures=kill)
        if self._own_client:
            self.client.close()


if __name__ == "__main__":
    sys.exit(_worker_main(Path(sys.argv[1])))
