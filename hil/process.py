"""Child processes of a HIL run: started in their own process group, logs kept, always reaped.

Every process a run starts is registered; ``terminate_all`` (also run at interpreter exit and
from the runner's signal handlers) sends SIGTERM to each group, waits, and SIGKILLs what is
left, so an interrupted run leaves nothing behind.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

_LIVE: list[ManagedProcess] = []


class ProcessFailedError(RuntimeError):
    """A child exited early or did not produce what it promised; the message says which."""


class ManagedProcess:
    """One child process with stdout+stderr going to ``log_path``."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path, env: dict[str, str] | None = None,
                 cwd: Path | None = None) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log: IO[bytes] = open(log_path, "wb")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(
            self.argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, **(env or {})}, cwd=cwd, start_new_session=True,
        )
        _LIVE.append(self)
        #: User + system CPU time (s) of the whole process, from the kernel's rusage when it was reaped.
        self.cpu_at_exit_s: float | None = None
        #: When the harness saw the process gone (monotonic s), None while it runs.
        self.exited_at: float | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _poll(self) -> int | None:
        """The exit code once the process has ended, else None. Reaps it with ``wait4`` so its CPU
        time survives it (``/proc`` forgets a reaped process)."""
        if self.proc.returncode is not None:
            return self.proc.returncode
        try:
            pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere
            return self.proc.poll()
        if pid == 0:
            return None
        self.cpu_at_exit_s = usage.ru_utime + usage.ru_stime
        self.exited_at = time.monotonic()
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        return self.proc.returncode

    def alive(self) -> bool:
        return self._poll() is None

    def returncode(self) -> int | None:
        return self._poll()

    def cpu_seconds(self) -> float | None:
        """User + system CPU time (s) of the process so far: from ``/proc`` while it runs, from its
        rusage once it has exited; None when neither is available."""
        if self._poll() is None:
            value = process_cpu_seconds(self.proc.pid)
            if value is not None or self._poll() is None:
                return value
        return self.cpu_at_exit_s

    def log_tail(self, lines: int = 30) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def _signal_group(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)

    def terminate(self, timeout: float = 10.0) -> int:
        """SIGTERM the process group, wait up to ``timeout`` s, then SIGKILL; returns the exit code
        (negative = killed by that signal)."""
        if self.alive():
            self._signal_group(signal.SIGTERM)
            try:
                self._wait_code(timeout)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self._wait_code(5.0)
        # Whatever the leader left in its group goes too.
        self._signal_group(signal.SIGKILL)
        return self.wait(0.0)

    def _wait_code(self, timeout: float | None) -> int:
        """Wait up to ``timeout`` s (None: for ever) for the exit; its code (``TimeoutExpired`` if still running)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self._poll()) is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.argv, timeout or 0.0)
            time.sleep(0.01)
        return code

    def wait(self, timeout: float | None) -> int:
        """Wait as :meth:`_wait_code`, then close the log and forget the process."""
        code = self._wait_code(timeout)
        if not self._log.closed:
            self._log.close()
        if self in _LIVE:
            _LIVE.remove(self)
        return code


def terminate_all(timeout: float = 5.0) -> None:
    """Terminate every process this interpreter started and has not reaped."""
    for proc in list(_LIVE):
        proc.terminate(timeout)


atexit.register(terminate_all)


def wait_for_endpoints(path: Path, proc: ManagedProcess, timeout: float) -> dict:
    """Wait until the simulator has written its endpoints file (JSON) and return it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not proc.alive():
            raise ProcessFailedError(f"{proc.name} exited with {proc.returncode()} before writing {path.name}:\n"
                                f"{proc.log_tail()}")
        if path.exists():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError:
                pass  # being written
        time.sleep(0.05)
    raise ProcessFailedError(f"{proc.name} wrote no endpoints within {timeout:.0f} s:\n{proc.log_tail()}")


def process_cpu_seconds(pid: int | None) -> float | None:
    """User + system CPU time (s) of process ``pid`` (all its threads), from ``/proc``; None when
    it is gone or there is no procfs."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def read_json(path: Path) -> dict:
    """The JSON object in ``path``, or {} while it is absent or being replaced."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def check_alive(*procs: ManagedProcess) -> None:
    """Raise ProcessFailedError naming the first of ``procs`` that has exited."""
    for proc in procs:
        if not proc.alive():
            raise ProcessFailedError(f"{proc.name} exited early with {proc.returncode()}:\n{proc.log_tail()}")


def wait_for_health_state(health_path: Path, state: str, procs: Sequence[ManagedProcess], timeout: float) -> dict:
    """Wait until a daemon's health file reports ``state``; returns the health document.

    Raises ProcessFailedError when one of ``procs`` exits first or ``timeout`` (s) passes.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        check_alive(*procs)
        health = read_json(health_path)
        if health.get("state") == state:
            return health
        time.sleep(0.05)
    raise ProcessFailedError(f"{health_path.name} never reported state {state!r} within {timeout:.0f} s:\n"
                             + "\n".join(p.log_tail() for p in procs))



def stop_all(procs: Sequence[ManagedProcess | None], logs: dict[str, str], tail_lines: int = 15) -> None:
    """Terminate ``procs`` (given in start order) last-started first, and keep each log's tail in ``logs``."""
    for proc in reversed(procs):
        if proc is not None:
            proc.terminate(5.0)
    for proc in procs:
        if proc is not None:
            logs[f"{proc.name} log (tail)"] = proc.log_tail(tail_lines)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now (bound and released)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
