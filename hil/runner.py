"""The HIL matrix runner: every cell of a matrix in its own worker process, judged, reported.

``run_matrix`` submits the cells to an executor (``hil.executors``: local processes by default,
or a Dask cluster), applies each cell's criteria from the matrix to the figures it produced,
keeps one folder per cell (logs, telemetry, plots, ``cell.json``) and writes ``results.json``,
``junit.xml``, ``report.html`` and ``report.md`` over all cells. A progress bar on stderr shows
cells done, passed and failed and the estimated time left.

Resume: a cell whose folder holds a ``cell.json`` written for the same cell definition is taken
from there and not run again; a cell without one (interrupted, or never started) runs.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from hil.executors import CellOutcome, CellTask, LocalExecutor, outcome_result, result_from_dict, result_to_dict
from hil.matrix import ROBOT_MODULES, Cell, Matrix, apply_criteria
from hil.report import CellResult

CELL_FILE = "cell.json"


class Executor(Protocol):
    """Runs cells somewhere: ``submit`` returns a future of the cell's outcome."""

    jobs: int
    description: str

    def submit(self, task: CellTask, cell_dir: Path) -> Future[CellOutcome]: ...

    def shutdown(self, kill: bool = False) -> None: ...


@dataclass
class CellRecord:
    """One cell of a run: its definition, its judged result and where/how it ran."""

    cell: Cell
    result: CellResult
    folder: Path
    status: str = "done"          # done, timeout, crashed, resumed
    host: str = ""
    started: float = 0.0


@dataclass
class MatrixRun:
    """The outcome of ``run_matrix``: every finished cell, the run's metadata and report paths."""

    matrix: Matrix
    out_dir: Path
    records: list[CellRecord] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    reports: dict[str, Path] = field(default_factory=dict)
    interrupted: bool = False

    @property
    def passed(self) -> bool:
        return not self.interrupted and all(r.result.passed for r in self.records)

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1


def _task(cell: Cell) -> CellTask:
    return CellTask(name=cell.name, cell=cell.to_dict(), module=ROBOT_MODULES[cell.robot], timeout_s=cell.timeout_s)


def load_finished(cell: Cell, folder: Path) -> CellRecord | None:
    """The record of ``cell`` from ``folder/cell.json`` if it finished there with the same definition."""
    try:
        data = json.loads((folder / CELL_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if data.get("fingerprint") != cell.fingerprint() or "raw" not in data:
        return None
    result = apply_criteria(result_from_dict(data["raw"], folder), cell.criteria)
    return CellRecord(cell, result, folder, status="resumed", host=data.get("host", ""),
                      started=float(data.get("started", 0.0)))


def _write_cell_file(record: CellRecord, raw: CellResult, status: str) -> None:
    data = {"cell": record.cell.to_dict(), "fingerprint": record.cell.fingerprint(), "status": status,
            "host": record.host, "started": record.started, "finished": time.time(),
            "passed": record.result.passed, "raw": result_to_dict(raw, record.folder),
            "result": result_to_dict(record.result, record.folder)}
    tmp = record.folder / (CELL_FILE + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    tmp.replace(record.folder / CELL_FILE)


def _progress_bar(total: int, initial: int, title: str) -> Any:
    """A tqdm bar on stderr, or None without tqdm (then each finished cell is still printed)."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc=title, unit="cell", file=sys.stderr, dynamic_ncols=True,
                mininterval=0.5, bar_format="{desc} | {n_fmt}/{total_fmt} cells done |{bar}| "
                "{elapsed} elapsed, {remaining} left")


def run_matrix(matrix: Matrix, out_dir: Path, jobs: int = 1, only: tuple[str, ...] | list[str] = (),
               resume_dir: Path | None = None, executor: Executor | None = None,
               progress_bar: bool = True) -> MatrixRun:
    """Run the cells of ``matrix`` (those matching ``only``, fnmatch patterns) into ``out_dir``.

    ``resume_dir``: an earlier run's folder; its finished cells are reused (copied into ``out_dir``
    when it is another folder). ``executor``: where cells run (default ``LocalExecutor(jobs)``).
    Interrupted (KeyboardInterrupt, SystemExit from a signal handler): the running cells are killed
    with their process trees, the reports are written for the finished cells, and the exception
    propagates.
    """
    selected = matrix.select(list(only))
    if not selected.cells:
        raise ValueError(f"no cell of matrix {matrix.name!r} matches {', '.join(only)}")
    out_dir = out_dir.absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    run = MatrixRun(matrix=selected, out_dir=out_dir)
    started_wall, started = time.time(), time.monotonic()
    pending: list[Cell] = []
    for cell in selected.cells:
        folder = out_dir / cell.name
        record = load_finished(cell, resume_dir.absolute() / cell.name) if resume_dir is not None else None
        if record is not None:
            if record.folder != folder:
                if folder.exists():
                    shutil.rmtree(folder)
                shutil.copytree(record.folder, folder)
                record = load_finished(cell, folder) or record
            run.records.append(record)
        else:
            pending.append(cell)
    own_executor = executor is None
    executor = executor or LocalExecutor(jobs)
    run.meta = _metadata(selected, executor, started_wall)
    bar = _progress_bar(len(selected.cells), len(run.records), selected.name) if progress_bar else None
    _update_bar(bar, run, selected.name)
    futures: dict[Future[CellOutcome], Cell] = {}
    try:
        for cell in pending:
            futures[executor.submit(_task(cell), out_dir / cell.name)] = cell
        waiting = set(futures)
        while waiting:
            done, waiting = wait(waiting, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                record = _finish(futures[future], future.result(), out_dir / futures[future].name)
                if record is not None:
                    run.records.append(record)
                    _announce(bar, record, progress_bar)
            _update_bar(bar, run, selected.name, force=True)
    except BaseException:
        run.interrupted = True
        executor.shutdown(kill=True)
        raise
    else:
        if own_executor:
            executor.shutdown(kill=False)
    finally:
        if bar is not None:
            bar.close()
        order = {c.name: i for i, c in enumerate(selected.cells)}
        run.records.sort(key=lambda r: order[r.cell.name])
        run.meta.update(end=_iso(time.time()), wall_s=round(time.monotonic() - started, 2),
                        interrupted=run.interrupted, cells_run=len(run.records),
                        cells_resumed=sum(r.status == "resumed" for r in run.records))
        from hil.matrix_report import write_matrix_reports

        run.reports = write_matrix_reports(run)
    return run


def _finish(cell: Cell, outcome: CellOutcome, folder: Path) -> CellRecord | None:
    """Judge a finished cell and write its cell.json; None for an interrupted one (left to rerun)."""
    if outcome.status == "interrupted":
        return None
    task = _task(cell)
    raw = outcome_result(task, outcome, folder)
    raw.name = cell.name
    record = CellRecord(cell, apply_criteria(raw, cell.criteria), folder, status=outcome.status,
                        host=outcome.host, started=outcome.started)
    _write_cell_file(record, raw, outcome.status)
    return record


def _announce(bar: Any, record: CellRecord, show: bool) -> None:
    line = (f"{'PASS' if record.result.passed else 'FAIL'} {record.cell.name} "
            f"({record.result.duration_s:.1f} s{', ' + record.status if record.status != 'done' else ''})")
    if not record.result.passed:
        line += ": " + "; ".join(record.result.failures())[:300]
    if bar is not None:
        bar.write(line, file=sys.stderr)
    elif show:
        print(line, file=sys.stderr, flush=True)


def _update_bar(bar: Any, run: MatrixRun, title: str, force: bool = False) -> None:
    """Show the counts; redraw on a change, or (on a terminal, for the clock) when ``force``."""
    if bar is None:
        return
    passed = sum(r.result.passed for r in run.records)
    desc = f"{title}: {passed} passed, {len(run.records) - passed} failed"
    if bar.n != len(run.records) or bar.desc != desc:
        bar.n = len(run.records)
        bar.set_description_str(desc, refresh=False)
        bar.refresh()
    elif force and sys.stderr.isatty():
        bar.refresh()


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(t))


def _metadata(matrix: Matrix, executor: Executor, started: float) -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"matrix": matrix.name, "matrix_description": matrix.description, "matrix_file": matrix.source,
            "jobs": executor.jobs, "executor": executor.description, "host": platform.node(),
            "machine": f"{platform.machine()}, {platform.system()} {platform.release()}",
            "cpus": os.cpu_count(), "load_average_at_start": None if load is None else [round(x, 2) for x in load],
            "python": platform.python_version(), "start": _iso(started)}
