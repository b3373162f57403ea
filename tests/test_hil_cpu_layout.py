"""The device CPU of a HIL cell: the simulator's core, the unbound workqueue's mask, one holder at a time."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil import cpu_layout
from hil.cpu_layout import claim_device_cpu, mask_without


@pytest.fixture
def machine(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A 2-CPU machine whose workqueue mask is a file in tmp_path (\"3\": both CPUs)."""
    mask = tmp_path / "cpumask"
    mask.write_text("3\n")
    monkeypatch.setattr(cpu_layout, "WORKQUEUE_CPUMASK", mask)
    monkeypatch.setattr(cpu_layout, "lock_path", lambda: tmp_path / "device-cpu.lock")
    monkeypatch.setattr(cpu_layout.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(cpu_layout.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(cpu_layout, "unbound_workers", lambda: [])
    return mask


def test_mask_without_known_answers() -> None:
    assert mask_without("3", 1) == "1"
    assert mask_without("f\n", 0) == "e"
    assert mask_without("ff,ffffffff", 39) == "7fffffffff"
    assert mask_without("1", 0) is None  # nothing left
    assert mask_without("zz", 0) is None  # not a mask


def test_claim_pins_the_simulator_and_moves_the_workers_until_released(machine: Path, tmp_path: Path) -> None:
    layout = claim_device_cpu(tmp_path)
    assert layout.cpu == 1
    assert layout.prefix == ["/usr/bin/taskset", "-c", "1"]
    assert machine.read_text().strip() == "1"
    record = json.loads((tmp_path / "cpu_layout.json").read_text())
    assert record["workqueue_mask_before"] == "3" and record["workqueue_mask_during"] == "1"
    layout.release()
    assert machine.read_text().strip() == "3"
    layout.release()  # idempotent
    assert machine.read_text().strip() == "3"


def test_a_second_cell_runs_unpinned_while_the_first_holds_the_cpu(machine: Path) -> None:
    first = claim_device_cpu()
    second = claim_device_cpu()
    try:
        assert second.cpu is None and second.prefix == []
        assert "another cell" in second.note
        assert machine.read_text().strip() == "1"
        second.release()
        assert machine.read_text().strip() == "1"  # the holder's mask stays
    finally:
        first.release()
    assert machine.read_text().strip() == "3"
    third = claim_device_cpu()  # free again
    assert third.cpu == 1
    third.release()


def test_a_mask_left_by_a_killed_holder_is_restored_by_the_next(machine: Path, tmp_path: Path) -> None:
    machine.write_text("1\n")
    (tmp_path / "device-cpu.lock").write_text(json.dumps({"before": "3", "during": "1"}))
    layout = claim_device_cpu()
    assert "restored the workqueue mask 3" in layout.note
    assert layout.workqueue_mask_before == "3"
    layout.release()
    assert machine.read_text().strip() == "3"


def test_a_refused_mask_still_pins_the_simulator(machine: Path) -> None:
    machine.unlink()  # no such file: as on a kernel without it
    layout = claim_device_cpu()
    try:
        assert layout.cpu == 1 and layout.workqueue_mask_before is None
        assert "left where they are" in layout.note
    finally:
        layout.release()


def test_one_cpu_changes_nothing(machine: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cpu_layout.os, "sched_getaffinity", lambda pid: {0})
    layout = claim_device_cpu()
    assert layout.cpu is None and layout.prefix == []
    assert machine.read_text().strip() == "3"


def test_the_layout_can_be_left_alone(machine: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cpu_layout.DISABLE_ENV, "off")
    layout = claim_device_cpu()
    assert layout.cpu is None and layout.prefix == [] and "left alone" in layout.note
    assert machine.read_text().strip() == "3"


def test_unbound_workers_are_raised_while_held_and_lowered_after(machine: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel's unbound workers (here a stand-in child process) run under SCHED_FIFO 1 while the
    cell holds the device CPU, and under their own policy again after it."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        try:
            os.sched_setscheduler(child.pid, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setscheduler(child.pid, os.SCHED_OTHER, os.sched_param(0))
        except PermissionError:
            pytest.skip("SCHED_FIFO not permitted here")
        monkeypatch.setattr(cpu_layout, "unbound_workers", lambda: [child.pid])
        layout = claim_device_cpu()
        try:
            assert layout.raised_workers == [child.pid]
            assert os.sched_getscheduler(child.pid) == os.SCHED_FIFO
            assert os.sched_getparam(child.pid).sched_priority == cpu_layout.KERNEL_WORKER_PRIORITY
        finally:
            layout.release()
        assert os.sched_getscheduler(child.pid) == os.SCHED_OTHER
    finally:
        child.kill()
        child.wait()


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
