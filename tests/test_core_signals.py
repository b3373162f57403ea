"""Stopping on SIGTERM without a lock in the signal handler (``core.signals``): stop runs in the
watcher thread, the previous handlers come back, and a process whose shutdown hangs writes every
thread's stack before the supervisor's SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

from core.signals import StopSignals, stop_on_signals

ROOT = Path(__file__).resolve().parents[1]


def test_stop_runs_in_the_watcher_thread_once_per_signal() -> None:
    calls: list[tuple[int, str]] = []
    done = threading.Event()

    def stop(signum: int) -> None:
        calls.append((signum, threading.current_thread().name))
        if len(calls) == 2:
            done.set()

    previous = signal.getsignal(signal.SIGTERM)
    signals = StopSignals(stop, (signal.SIGTERM, signal.SIGUSR2), dump_after_s=None)
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGUSR2)
        assert done.wait(5.0)
    finally:
        signals.restore()
    assert calls == [(signal.SIGTERM, "stop-signal"), (signal.SIGUSR2, "stop-signal")]
    assert signal.getsignal(signal.SIGTERM) is previous
    assert not any(t.name == "stop-signal" for t in threading.enumerate())


def test_an_event_waited_on_in_a_tight_loop_is_set_by_sigterm() -> None:
    """The simulators' loop: ``Event.wait`` of a millisecond, over and over; SIGTERM ends it."""
    stop = threading.Event()
    signals = stop_on_signals(stop.set, dump_after_s=None)
    threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
    t0 = time.monotonic()
    try:
        while not stop.is_set() and time.monotonic() - t0 < 10.0:
            stop.wait(0.001)
    finally:
        signals.restore()
    assert stop.is_set() and time.monotonic() - t0 < 5.0


def test_a_hung_shutdown_writes_every_stack_before_it_is_killed() -> None:
    program = textwrap.dedent("""
        import sys, time
        from core.signals import stop_on_signals

        def stuck_in_shutdown():
            time.sleep(30)

        stop_on_signals(lambda: None, dump_after_s=0.5)
        print("ready", flush=True)
        stuck_in_shutdown()
    """)
    proc = subprocess.Popen([sys.executable, "-c", program], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        time.sleep(2.5)
        assert proc.poll() is None, "SIGTERM must leave the stopping to stop()"
    finally:
        proc.kill()
        _, stderr = proc.communicate(timeout=10)
    assert "most recent call first" in stderr and "stuck_in_shutdown" in stderr, stderr
    assert "in _watch" in stderr  # every thread: the watcher's stack too
