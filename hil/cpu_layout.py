"""The kernel's pty workers above the perception load while a cell runs.

Every byte of a pty crosses it in a kernel thread: the tty layer hands a write on one side to the
other in a worker of the kernel's unbound workqueue ("kworker/uN:M"), an ordinary SCHED_OTHER
thread. In a HIL cell that worker competes with the perception load, beside which an ordinary
thread woken on this kernel waits for the next scheduler tick (up to 4 ms at HZ=250), and with the
simulator, which runs under SCHED_FIFO (:data:`hil.cpu_load.SIMULATOR_PRIORITY` 40) and holds its
core for a whole physics step. Either way a daemon's command reaches the device, and the wire tap
that judges its timing, milliseconds after the daemon wrote it: late the daemon was not.

So while a cell runs, :func:`claim_kernel_workers` puts every unbound worker under SCHED_FIFO
:data:`KERNEL_WORKER_PRIORITY` (1: above every ordinary task, below the simulator, the harness's
threads, the taps and the daemons, so kernel work never starves what the cell measures; a real-time
worker woken behind the simulator's step is pushed to the other core by the real-time scheduler),
looks every :data:`WORKER_SCAN_PERIOD_S` for workers the kernel started meanwhile, and gives each
its own policy back when the cell ends. That needs root (or CAP_SYS_NICE); where refused nothing
changes, and the cell says so. One cell at a time holds the workers (an ``flock`` on
:func:`lock_path`, held for the cell; a cell beside it at ``--jobs 2`` runs without); the holder
keeps the policies to restore in the lock file, so the next holder restores what a killed one left
raised. ``JETBRIDGE_HIL_KERNEL_WORKERS=off`` leaves the kernel alone. What applied is written to the
cell's folder (``cpu_layout.json``). ``python -m hil.bench_pty`` measures a pty's latency with and
without.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
import threading
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import IO, Any

__all__ = ["DISABLE_ENV", "KERNEL_WORKER_PRIORITY", "KernelWorkers", "claim_kernel_workers", "lock_path",
           "unbound_workers"]

#: Set to "off" (or 0/no/false) to leave the kernel's workers alone.
DISABLE_ENV = "JETBRIDGE_HIL_KERNEL_WORKERS"
#: SCHED_FIFO priority of the kernel's unbound workers while a cell runs.
KERNEL_WORKER_PRIORITY = 1
#: How often (s) the holder looks for unbound workers the kernel started during the cell.
WORKER_SCAN_PERIOD_S = 0.5
#: The kernel's thread starter: every kernel thread is its child.
_KTHREADD_CHILDREN = Path("/proc/2/task/2/children")


def lock_path() -> Path:
    """The lock file whose ``flock`` holder owns the workers (it also keeps the policies to restore)."""
    return Path(tempfile.gettempdir()) / "jetbridge-hil-kernel-workers.lock"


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


@dataclass
class KernelWorkers:
    """The workers a cell raised (their pids) and why the layout is what it is."""

    raised: list[int] = field(default_factory=list)
    note: str = ""
    _lock: IO[str] | None = field(default=None, repr=False)
    _before: dict[int, tuple[int, int]] = field(default_factory=dict, repr=False)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _scanner: threading.Thread | None = field(default=None, repr=False)
    _guard: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def as_record(self) -> dict[str, Any]:
        """What the cell's folder keeps (``cpu_layout.json``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")}

    def raise_new(self) -> int:
        """Put every unbound worker not yet raised under SCHED_FIFO; how many were raised now."""
        count = 0
        with self._guard:
            for pid in unbound_workers():
                if pid in self._before:
                    continue
                try:
                    before = os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority
                    if before[0] in (os.SCHED_FIFO, os.SCHED_RR):
                        continue  # already real-time: not ours to change
                    os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(KERNEL_WORKER_PRIORITY))
                except OSError:
                    continue
                self._before[pid] = before
                self.raised.append(pid)
                count += 1
            if count and self._lock is not None:
                _save(self._lock, self._before)
        return count

    def _scan(self) -> None:
        while not self._stop.wait(WORKER_SCAN_PERIOD_S):
            self.raise_new()

    def release(self) -> None:
        """Give every raised worker its own policy back and free the lock (idempotent)."""
        self._stop.set()
        if self._scanner is not None:
            self._scanner.join(5.0)
            self._scanner = None
        with self._guard:
            _restore(self._before)
            self._before.clear()
            if self._lock is not None:
                with contextlib.suppress(OSError):
                    _save(self._lock, {})
                fcntl.flock(self._lock, fcntl.LOCK_UN)
                self._lock.close()
                self._lock = None


def _save(lock: IO[str], before: dict[int, tuple[int, int]]) -> None:
    lock.seek(0)
    lock.truncate()
    if before:
        lock.write(json.dumps({str(pid): list(policy) for pid, policy in before.items()}))
    lock.flush()


def _restore(before: dict[int, tuple[int, int]]) -> int:
    restored = 0
    for pid, (policy, priority) in before.items():
        with contextlib.suppress(OSError):
            os.sched_setscheduler(pid, policy, os.sched_param(priority))
            restored += 1
    return restored


def _restore_left_behind(lock: IO[str]) -> int:
    """Restore the workers a killed holder left raised (those still alive and still workers)."""
    lock.seek(0)
    try:
        left = json.loads(lock.read() or "{}")
        before = {int(pid): (int(policy[0]), int(policy[1])) for pid, policy in left.items()}
    except (ValueError, TypeError, IndexError, AttributeError):
        return 0
    alive = set(unbound_workers())
    return _restore({pid: policy for pid, policy in before.items() if pid in alive})


def claim_kernel_workers(out_dir: Path | None = None) -> KernelWorkers:
    """Raise the kernel's unbound workers for one cell (see the module's text); :meth:`KernelWorkers.release`
    lowers them. Never raises for a machine that refuses: the returned record says what applied."""
    workers = KernelWorkers()
    try:
        _claim(workers)
    except BaseException:
        workers.release()
        raise
    if out_dir is not None:
        with contextlib.suppress(OSError):
            (Path(out_dir) / "cpu_layout.json").write_text(json.dumps(workers.as_record(), indent=2) + "\n")
    return workers


def _claim(workers: KernelWorkers) -> None:
    if os.environ.get(DISABLE_ENV, "").strip().lower() in ("0", "off", "no", "false"):
        workers.note = f"{DISABLE_ENV}={os.environ[DISABLE_ENV]}: the kernel's workers are left alone"
        return
    try:
        lock = open(lock_path(), "a+")  # noqa: SIM115 - held for the cell, closed in release()
        with contextlib.suppress(OSError):
            os.chmod(lock.name, 0o666)
    except OSError as exc:
        workers.note = f"no lock file ({exc}): the kernel's workers are left alone"
        return
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        workers.note = "another cell holds the kernel's workers: left as they are"
        return
    workers._lock = lock
    restored = _restore_left_behind(lock)
    note = f"restored {restored} worker(s) a stopped cell had left raised; " if restored else ""
    if workers.raise_new():
        workers.note = note + (f"{len(workers.raised)} unbound kernel worker(s) under SCHED_FIFO "
                               f"{KERNEL_WORKER_PRIORITY} for the cell")
        workers._scanner = threading.Thread(target=workers._scan, name="kernel-worker-scan", daemon=True)
        workers._scanner.start()
    else:
        workers.note = note + "no unbound kernel worker could be raised (not permitted or none visible)"
