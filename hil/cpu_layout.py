"""The device CPU: a core of its own for a cell's simulator, with the kernel's unbound workers kept off it.

The simulator stands in for devices with processors of their own (a microcontroller, motor
controllers, an autopilot) and runs under SCHED_FIFO (:data:`hil.cpu_load.SIMULATOR_PRIORITY`). A
SCHED_FIFO process holds its core for as long as a physics step takes; the kernel threads that are
not real-time wait behind it. One of them carries every byte of a pty: the tty layer hands a
write on one side to the other in a worker of the kernel's unbound workqueue (SCHED_OTHER). A worker
that wakes on the simulator's core waits out the step, and the daemon's command reaches the device
(and the wire tap) milliseconds late — late the daemon is not. Measured on the 2-core development
PC (``python -m hil.bench_pty``: a SCHED_FIFO writer every 10 ms, a SCHED_FIFO reader,
a SCHED_FIFO process busy in 3 ms bursts, two SCHED_BATCH burners): pty latency p99 3.0 ms;
with the busy process on a core of its own 2.1 ms; with the unbound workers also kept off that
core 0.09 ms.

So while a cell runs, :func:`claim_device_cpu` gives its simulator the machine's last CPU (the
``taskset`` prefix of :attr:`DeviceCpu.prefix`) and, where the machine lets it (root: the sysfs file
:data:`WORKQUEUE_CPUMASK`), moves the unbound workqueue's workers to the other CPUs — the isolation
Linux's own real-time guides describe (Documentation/admin-guide/kernel-per-CPU-kthreads.rst) —
restoring the mask when the cell ends. Those workers then share their CPUs with the perception
load, and an ordinary (SCHED_OTHER) task woken beside a running one waits for the next scheduler
tick on this kernel (up to 4 ms at HZ=250): the holder also puts every unbound worker under
SCHED_FIFO :data:`KERNEL_WORKER_PRIORITY` (1: above every ordinary task, below the simulator, the
harness and the daemons), looks for new ones every :data:`WORKER_SCAN_PERIOD_S`, and gives each
its own policy back at the end. One cell at a time holds the device CPU (an ``flock`` on
:func:`lock_path`, held for the cell); a cell running beside it (``--jobs 2``) runs its simulator
unpinned, and says so. A holder killed before it restored the mask leaves it in the lock file: the
next holder restores it first. On one CPU, without ``taskset``, or where affinity is refused, nothing
changes; ``JETBRIDGE_HIL_DEVICE_CPU=off`` leaves the layout alone. The layout a cell ran under is
written to its folder (``cpu_layout.json``).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import IO, Any

__all__ = ["DISABLE_ENV", "WORKQUEUE_CPUMASK", "DeviceCpu", "claim_device_cpu", "lock_path", "mask_without"]

#: Set to "off" (or 0/no/false) to leave the CPU layout alone: the simulator unpinned, the mask unchanged.
DISABLE_ENV = "JETBRIDGE_HIL_DEVICE_CPU"

#: SCHED_FIFO priority of the kernel's unbound workers while a cell runs: above every SCHED_OTHER task
#: (the perception load), below the simulator (40), the harness (44), the wire taps (45) and the daemons.
KERNEL_WORKER_PRIORITY = 1
#: How often (s) the holder looks for unbound workers the kernel started during the cell.
WORKER_SCAN_PERIOD_S = 0.5
#: The kernel's thread starter: every kernel thread is its child.
_KTHREADD_CHILDREN = Path("/proc/2/task/2/children")

#: The cpumask of the kernel's unbound workqueues (hex, as the kernel writes it).
WORKQUEUE_CPUMASK = Path("/sys/devices/virtual/workqueue/cpumask")


def lock_path() -> Path:
    """The lock file whose ``flock`` holder owns the device CPU (it also keeps the mask to restore)."""
    return Path(tempfile.gettempdir()) / "jetbridge-hil-device-cpu.lock"


def mask_without(mask_hex: str, cpu: int) -> str | None:
    """The hex cpumask ``mask_hex`` without ``cpu``; None when nothing would be left or the mask is not hex.

    The kernel writes long masks in comma-separated 32-bit groups ("ff,ffffffff"); they are read so."""
    try:
        value = int(mask_hex.strip().replace(",", ""), 16)
    except ValueError:
        return None
    left = value & ~(1 << cpu)
    return None if left == 0 else format(left, "x")


@dataclass
class DeviceCpu:
    """The layout a cell runs under: the simulator's CPU (None: unpinned) and the workqueue's mask."""

    cpu: int | None = None
    #: the command prefix that starts the simulator on ``cpu`` ([] when unpinned)
    prefix: list[str] = field(default_factory=list)
    #: the unbound workqueue's mask before and during the cell (None: not changed)
    workqueue_mask_before: str | None = None
    workqueue_mask_during: str | None = None
    #: the unbound workers raised to SCHED_FIFO :data:`KERNEL_WORKER_PRIORITY` (their pids)
    raised_workers: list[int] = field(default_factory=list)
    #: why the layout is what it is, in words
    note: str = ""
    _lock: IO[str] | None = field(default=None, repr=False)
    _worker_policies: dict[int, tuple[int, int]] = field(default_factory=dict, repr=False)
    _scan_stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _scanner: threading.Thread | None = field(default=None, repr=False)

    def _raise_workers(self) -> int:
        """Put every unbound worker not yet raised under SCHED_FIFO; how many were raised now."""
        raised = 0
        for pid in unbound_workers():
            if pid in self._worker_policies:
                continue
            try:
                before = os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(KERNEL_WORKER_PRIORITY))
            except OSError:
                continue
            self._worker_policies[pid] = before
            self.raised_workers.append(pid)
            raised += 1
        return raised

    def _scan(self) -> None:
        while not self._scan_stop.wait(WORKER_SCAN_PERIOD_S):
            self._raise_workers()

    def _lower_workers(self) -> None:
        self._scan_stop.set()
        if self._scanner is not None:
            self._scanner.join(5.0)
            self._scanner = None
        for pid, (policy, priority) in self._worker_policies.items():
            with contextlib.suppress(OSError):
                os.sched_setscheduler(pid, policy, os.sched_param(priority))
        self._worker_policies.clear()

    def as_record(self) -> dict[str, Any]:
        """What the cell's folder keeps (``cpu_layout.json``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")}

    def release(self) -> None:
        """Restore the workqueue's mask and give the device CPU back (idempotent)."""
        if self._lock is None:
            return
        try:
            self._lower_workers()
            if self.workqueue_mask_before is not None:
                with contextlib.suppress(OSError):
                    WORKQUEUE_CPUMASK.write_text(self.workqueue_mask_before + "\n")
            self._lock.seek(0)
            self._lock.truncate()
            self._lock.flush()
        finally:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None


def _restore_left_behind(lock: IO[str]) -> str:
    """Restore the mask a killed holder left applied; what was done, in words ('' when nothing)."""
    lock.seek(0)
    text = lock.read().strip()
    if not text:
        return ""
    try:
        left = json.loads(text)
        before, during = str(left["before"]), str(left["during"])
    except (ValueError, KeyError, TypeError):
        return ""
    try:
        if WORKQUEUE_CPUMASK.read_text().strip() == during:
            WORKQUEUE_CPUMASK.write_text(before + "\n")
            return f"restored the workqueue mask {before} a stopped cell had left at {during}; "
    except OSError:
        pass
    return ""


def claim_device_cpu(out_dir: Path | None = None) -> DeviceCpu:
    """Claim the device CPU for one cell (see the module's text); :meth:`DeviceCpu.release` gives it back.
    Never raises for a machine that refuses any part of it: the returned layout says what applied."""
    layout = DeviceCpu()
    try:
        return _written(_claim(layout), out_dir)
    except BaseException:
        layout.release()
        raise


def _claim(layout: DeviceCpu) -> DeviceCpu:
    if os.environ.get(DISABLE_ENV, "").strip().lower() in ("0", "off", "no", "false"):
        layout.note = f"{DISABLE_ENV}={os.environ[DISABLE_ENV]}: the CPU layout is left alone"
        return layout
    cpus = sorted(os.sched_getaffinity(0))
    taskset = shutil.which("taskset")
    if len(cpus) < 2 or taskset is None:
        layout.note = "one CPU: the simulator shares it" if len(cpus) < 2 else "no taskset: the simulator is unpinned"
        return layout
    try:
        lock = open(lock_path(), "a+")  # noqa: SIM115 - held for the cell, closed in release()
        os.chmod(lock.name, 0o666)
    except OSError as exc:
        with contextlib.suppress(Exception):
            lock.close()
        layout.note = f"no lock file ({exc}): the simulator is unpinned"
        return layout
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        layout.note = "another cell holds the device CPU: the simulator is unpinned"
        return layout
    layout._lock = lock
    note = _restore_left_behind(lock)
    layout.cpu = cpus[-1]
    layout.prefix = [taskset, "-c", str(layout.cpu)]
    try:
        before = WORKQUEUE_CPUMASK.read_text().strip()
        during = mask_without(before, layout.cpu)
        if during is None:
            note += f"workqueue mask {before} unchanged (nothing left without CPU {layout.cpu})"
        else:
            lock.seek(0)
            lock.truncate()
            lock.write(json.dumps({"before": before, "during": during}))
            lock.flush()
            WORKQUEUE_CPUMASK.write_text(during + "\n")
            layout.workqueue_mask_before, layout.workqueue_mask_during = before, during
            note += f"unbound kernel workers moved off CPU {layout.cpu} (mask {before} -> {during})"
    except OSError as exc:
        lock.seek(0)
        lock.truncate()
        note += f"unbound kernel workers left where they are ({exc.strerror or exc})"
    if layout.workqueue_mask_during is not None and layout._raise_workers():
        note += f"; unbound kernel workers under SCHED_FIFO {KERNEL_WORKER_PRIORITY}"
        layout._scanner = threading.Thread(target=layout._scan, name="kernel-worker-scan", daemon=True)
        layout._scanner.start()
    layout.note = f"simulator on CPU {layout.cpu}; " + note
    return layout


def unbound_workers() -> list[int]:
    """The pids of the kernel's unbound workqueue workers ("kworker/uN:M"); [] where /proc hides them."""
    try:
        children = _KTHREADD_CHILDREN.read_text().split()
    except OSError:
        return []
    pids = []
    for text in children:
        try:
            if Path(f"/proc/{text}/comm").read_text().startswith("kworker/u"):
                pids.append(int(text))
        except (OSError, ValueError):
            continue
    return pids


def _written(layout: DeviceCpu, out_dir: Path | None) -> DeviceCpu:
    if out_dir is not None:
        with contextlib.suppress(OSError):
            (Path(out_dir) / "cpu_layout.json").write_text(json.dumps(layout.as_record(), indent=2) + "\n")
    return layout
