"""Real-time scheduling of a daemon's control loop: SCHED_FIFO and locked memory, with a fallback.

A daemon's 100 Hz loop must keep its period while the robot computer's perception (SegNet, the
lane pipeline) keeps every core busy. Under the default scheduler (SCHED_OTHER, CFS) the loop
shares the cores fairly with those processes and wakes late by up to a scheduler slice (several
ms). Under SCHED_FIFO a runnable loop thread preempts every SCHED_OTHER task at once, so its
wake-up latency is the kernel's, not the load's. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` keeps its
pages resident, so a page fault never stalls a period.

The choice, ``[realtime]`` in a daemon's TOML configuration (:class:`RealtimeConfig`):

    [realtime]
    policy = "fifo"      # "fifo" (SCHED_FIFO) or "other" (leave the default scheduler)
    priority = 50        # SCHED_FIFO priority, 1..99; below the kernel's IRQ threads (50 is their default)
    lock_memory = true   # mlockall(MCL_CURRENT | MCL_FUTURE)
    fallback_nice = -10  # nice value tried when SCHED_FIFO is refused (0: do not change)
    switch_interval_s = 0.0005  # sys.setswitchinterval: a thread waits at most this for the GIL

:func:`apply_realtime` applies it to every thread of the process, those already running included
(threads made afterwards inherit the policy; children of a fork do not, as ``SCHED_RESET_ON_FORK``
is set): a thread left on SCHED_OTHER that holds the GIL while the load preempts it would stall the
loop (priority inversion through the interpreter lock). It never raises for lack of permission:
when SCHED_FIFO is refused (EPERM: no CAP_SYS_NICE and RLIMIT_RTPRIO below the priority, or a
container or cgroup without a real-time budget) the threads stay on SCHED_OTHER, a negative nice value is tried
(``fallback_nice``; needs CAP_SYS_NICE or RLIMIT_NICE), and :class:`RealtimeStatus` says what was
applied and why not the rest (``fallback_reason``). A refused ``mlockall`` (EPERM, or ENOMEM under
a small RLIMIT_MEMLOCK) leaves memory unlocked and is named the same way. The daemon logs the status
and writes it to its health file, so a loop that runs without real-time scheduling is visible.

The kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 950 ms of every
second by default) still leaves SCHED_OTHER tasks 5 % of the CPU, so a runaway loop cannot lock
the computer up.

Deployment: give the service the rights rather than running it as root, in its systemd unit::

    [Service]
    LimitRTPRIO=60              # allows SCHED_FIFO priorities up to 60 without CAP_SYS_NICE
    LimitMEMLOCK=infinity       # allows mlockall
    # or let systemd set the policy itself (then use policy = "other" here):
    # CPUSchedulingPolicy=fifo
    # CPUSchedulingPriority=50

Without a unit, ``ulimit -r 60 -l unlimited`` in the shell that starts the daemon, or
``chrt -f 50 CMD``, do the same.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import errno
import logging
import math
import os
import resource
import sys
import threading
from typing import Any, Literal

from onboard.runtime.config import bounded

__all__ = ["RealtimeConfig", "RealtimeStatus", "apply_realtime", "current_policy"]

_log = logging.getLogger(__name__)

#: ``mlockall`` flags of Linux (the same on x86-64 and aarch64).
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """Scheduling of a daemon's loop (TOML table ``[realtime]``)."""

    policy: Literal["fifo", "other"] = dataclasses.field(
        default="fifo", metadata={"doc": "fifo: SCHED_FIFO; other: leave the default scheduler"})
    priority: int = bounded(50, ge=1, le=99, doc="SCHED_FIFO priority (1..99)")
    lock_memory: bool = dataclasses.field(
        default=True, metadata={"doc": "mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the loop"})
    fallback_nice: int = bounded(-10, ge=-20, le=0, doc="nice value tried when SCHED_FIFO is refused (0: none)")
    switch_interval_s: float = bounded(
        0.0005, gt=0.0, le=0.1,
        doc="interpreter switch interval (s): the longest a thread waits for the GIL another holds")

    def __post_init__(self) -> None:
        if self.policy not in ("fifo", "other"):
            raise ValueError(f"policy must be 'fifo' or 'other', got {self.policy!r}")
        if isinstance(self.priority, bool) or not isinstance(self.priority, int) or not 1 <= self.priority <= 99:
            raise ValueError(f"priority must be an integer in 1..99, got {self.priority!r}")
        if isinstance(self.fallback_nice, bool) or not isinstance(self.fallback_nice, int) \
                or not -20 <= self.fallback_nice <= 0:
            raise ValueError(f"fallback_nice must be an integer in -20..0, got {self.fallback_nice!r}")
        if isinstance(self.switch_interval_s, bool) or not isinstance(self.switch_interval_s, int | float) \
                or not math.isfinite(self.switch_interval_s) or not 0.0 < self.switch_interval_s <= 0.1:
            raise ValueError(f"switch_interval_s must be in (0, 0.1] s, got {self.switch_interval_s!r}")


@dataclasses.dataclass(frozen=True)
class RealtimeStatus:
    """What :func:`apply_realtime` achieved.

    ``policy``/``priority``: the calling thread's scheduling now ("other" has priority 0);
    ``memory_locked``: whether ``mlockall`` succeeded; ``nice``: the process's nice value;
    ``fallback_reason``: why something asked for was not applied (None: everything was).
    """

    policy: Literal["fifo", "other"]
    priority: int
    memory_locked: bool
    fallback_reason: str | None = None
    nice: int = 0

    @property
    def realtime(self) -> bool:
        """True when the thread runs under SCHED_FIFO."""
        return self.policy == "fifo"

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields (for the health file and logs)."""
        return dataclasses.asdict(self)

    def summary(self) -> str:
        """One human line, e.g. ``fifo/50 mlock=yes`` or ``other nice=-10 mlock=no (fallback: ...)``."""
        sched = f"fifo/{self.priority}" if self.realtime else f"other nice={self.nice}"
        text = f"{sched} mlock={'yes' if self.memory_locked else 'no'}"
        return text if self.fallback_reason is None else f"{text} (fallback: {self.fallback_reason})"


def current_policy() -> tuple[Literal["fifo", "other"], int]:
    """The calling thread's policy ("fifo" for SCHED_FIFO, "other" for anything else) and priority."""
    pol = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    if pol == os.SCHED_FIFO:
        return "fifo", os.sched_getparam(0).sched_priority
    return "other", 0


def _os_error_text(exc: OSError) -> str:
    code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    return f"{code} ({exc.strerror or exc})"


def _rtprio_hint() -> str:
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (AttributeError, OSError, ValueError):
        return ""
    lim = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    return f"; RLIMIT_RTPRIO={lim}, set LimitRTPRIO= in the systemd unit or run with CAP_SYS_NICE"


def _process_threads() -> list[int]:
    """Kernel thread ids of this process's other threads (``/proc/self/task``; [] without procfs)."""
    own = threading.get_native_id()
    try:
        return [tid for tid in (int(name) for name in os.listdir("/proc/self/task")) if tid != own]
    except (OSError, ValueError):
        return []


def _set_fifo_on(tid: int, priority: int) -> None:
    """SCHED_FIFO at ``priority`` for thread ``tid`` (0: the calling one); raises OSError when refused."""
    flags = getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO | flags, os.sched_param(priority))
    except OSError as exc:
        if flags and exc.errno == errno.EINVAL:  # a kernel without SCHED_RESET_ON_FORK
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        else:
            raise


def _set_fifo(priority: int) -> None:
    """SCHED_FIFO at ``priority`` for the calling thread and every thread already running in the
    process (raises OSError when the calling thread's is refused).

    Every thread that can hold the interpreter lock must share the policy: a thread of the default
    policy that holds the GIL when the load preempts it stalls the real-time loop until the
    scheduler runs it again (priority inversion through the GIL), which on a busy computer is
    milliseconds. A thread that has exited in the meantime (ESRCH) is skipped.
    """
    _set_fifo_on(0, priority)
    for tid in _process_threads():
        with contextlib.suppress(ProcessLookupError):
            _set_fifo_on(tid, priority)


def _mlockall(flags: int) -> None:
    """``mlockall(flags)`` through libc (raises OSError when refused)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(ctypes.c_int(flags)) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _memlock_hint() -> str:
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    except (AttributeError, OSError, ValueError):
        return ""
    lim = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft} B"
    return f"; RLIMIT_MEMLOCK={lim}, set LimitMEMLOCK=infinity in the systemd unit"


def apply_realtime(cfg: RealtimeConfig) -> RealtimeStatus:
    """Apply ``cfg`` to every thread of the process; never raises for lack of permission.

    Returns the achieved :class:`RealtimeStatus`; every part refused is named in
    ``fallback_reason`` (and logged as a warning).
    """
    reasons: list[str] = []
    # A loop thread that wakes while another thread runs Python waits for the interpreter lock until
    # the holder is asked to drop it, after the switch interval (5 ms by default): a period error
    # the device sees. It is set whatever the policy.
    sys.setswitchinterval(cfg.switch_interval_s)
    if cfg.policy == "fifo":
        try:
            _set_fifo(cfg.priority)
        except (OSError, AttributeError) as exc:  # AttributeError: a platform without sched_setscheduler
            text = _os_error_text(exc) if isinstance(exc, OSError) else "not supported on this platform"
            reasons.append(f"SCHED_FIFO refused: {text}{_rtprio_hint() if isinstance(exc, PermissionError) else ''}")
            if cfg.fallback_nice < 0:
                try:
                    os.setpriority(os.PRIO_PROCESS, 0, cfg.fallback_nice)
                except OSError as nexc:
                    reasons.append(f"nice {cfg.fallback_nice} refused: {_os_error_text(nexc)}")
    memory_locked = False
    if cfg.lock_memory:
        try:
            _mlockall(MCL_CURRENT | MCL_FUTURE)
            memory_locked = True
        except (OSError, AttributeError) as exc:
            text = _os_error_text(exc) if isinstance(exc, OSError) else "not supported on this platform"
            reasons.append(f"mlockall refused: {text}{_memlock_hint()}")
    try:
        policy, priority = current_policy()
    except (OSError, AttributeError):
        policy, priority = "other", 0
    try:
        nice = os.getpriority(os.PRIO_PROCESS, 0)
    except (OSError, AttributeError):
        nice = 0
    status = RealtimeStatus(policy=policy, priority=priority, memory_locked=memory_locked,
                            fallback_reason="; ".join(reasons) or None, nice=nice)
    if status.fallback_reason is not None:
        _log.warning("real-time scheduling: %s", status.summary())
    else:
        _log.info("real-time scheduling: %s", status.summary())
    return status
