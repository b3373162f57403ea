"""The kernel's pty workers during a HIL cell: raised above the simulator, lowered after, one cell at a time."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil import cpu_layout
from hil.cpu_layout import KERNEL_WORKER_PRIORITY, claim_kernel_workers


def _policy(pid: int) -> tuple[int, int]:
    return os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority


@pytest.fixture
def workers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int]]:
    """Two stand-in "workers" (child processes under SCHED_OTHER) and a lock file in tmp_path."""
    children = [subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) for _ in range(2)]
    try:
        try:
            os.sched_setscheduler(children[0].pid, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setscheduler(children[0].pid, os.SCHED_OTHER, os.sched_param(0))
        except PermissionError:
            pytest.skip("SCHED_FIFO not permitted here")
        pids = [child.pid for child in children]
        monkeypatch.setattr(cpu_layout, "unbound_workers", lambda: list(pids))
        monkeypatch.setattr(cpu_layout, "lock_path", lambda: tmp_path / "workers.lock")
        yield pids
    finally:
        for child in children:
            child.kill()
            child.wait()


def test_workers_are_raised_for_the_cell_and_lowered_after(workers: list[int], tmp_path: Path) -> None:
    held = claim_kernel_workers(tmp_path)
    try:
        assert sorted(held.raised) == sorted(workers)
        assert all(_policy(pid) == (os.SCHED_FIFO, KERNEL_WORKER_PRIORITY) for pid in workers)
        record = json.loads((tmp_path / "cpu_layout.json").read_text())
        assert sorted(record["raised"]) == sorted(workers) and f"SCHED_FIFO {KERNEL_WORKER_PRIORITY}" in record["note"]
        kept = json.loads((tmp_path / "workers.lock").read_text())  # what a successor would restore
        assert {int(pid) for pid in kept} == set(workers)
    finally:
        held.release()
    assert all(_policy(pid) == (os.SCHED_OTHER, 0) for pid in workers)
    assert (tmp_path / "workers.lock").read_text() == ""
    held.release()  # idempotent


def test_a_worker_started_during_the_cell_is_raised_too(workers: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    visible = [workers[0]]
    monkeypatch.setattr(cpu_layout, "unbound_workers", lambda: list(visible))
    monkeypatch.setattr(cpu_layout, "WORKER_SCAN_PERIOD_S", 0.02)
    held = claim_kernel_workers()
    try:
        assert held.raised == [workers[0]]
        visible.append(workers[1])
        for _ in range(200):
            if _policy(workers[1])[0] == os.SCHED_FIFO:
                break
            time.sleep(0.01)
        assert _policy(workers[1]) == (os.SCHED_FIFO, KERNEL_WORKER_PRIORITY)
    finally:
        held.release()
    assert _policy(workers[1]) == (os.SCHED_OTHER, 0)


def test_a_second_cell_leaves_the_workers_to_the_first(workers: list[int]) -> None:
    first = claim_kernel_workers()
    second = claim_kernel_workers()
    try:
        assert second.raised == [] and "another cell" in second.note
        second.release()
        assert all(_policy(pid)[0] == os.SCHED_FIFO for pid in workers)  # still the first's
    finally:
        first.release()
    assert all(_policy(pid)[0] == os.SCHED_OTHER for pid in workers)


def test_workers_left_raised_by_a_killed_holder_are_restored_by_the_next(workers: list[int], tmp_path: Path) -> None:
    os.sched_setscheduler(workers[0], os.SCHED_FIFO, os.sched_param(KERNEL_WORKER_PRIORITY))
    (tmp_path / "workers.lock").write_text(json.dumps({str(workers[0]): [os.SCHED_OTHER, 0]}))
    held = claim_kernel_workers()
    try:
        assert "restored 1 worker" in held.note
        assert sorted(held.raised) == sorted(workers)  # then raised again, for this cell
    finally:
        held.release()
    assert all(_policy(pid) == (os.SCHED_OTHER, 0) for pid in workers)


def test_the_kernel_can_be_left_alone(workers: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cpu_layout.DISABLE_ENV, "off")
    held = claim_kernel_workers()
    assert held.raised == [] and "left alone" in held.note
    assert all(_policy(pid)[0] == os.SCHED_OTHER for pid in workers)
    held.release()


def test_unbound_workers_are_found_among_the_kernel_threads() -> None:
    try:
        if Path("/proc/2/comm").read_text().strip() != "kthreadd":
            pytest.skip("no kernel threads in this /proc")
    except OSError:
        pytest.skip("no kernel threads in this /proc")
    pids = cpu_layout.unbound_workers()
    assert pids, "a Linux kernel always has unbound workqueue workers"
    for pid in pids:
        with contextlib.suppress(FileNotFoundError):  # a worker may retire meanwhile
            assert Path(f"/proc/{pid}/comm").read_text().startswith("kworker/u")
