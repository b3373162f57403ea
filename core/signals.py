"""Stopping a process on SIGTERM/SIGINT without taking a lock inside the signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread
holds a lock: ``threading.Event.set()`` called there (it takes the event's condition lock) deadlocks
the process if the main thread was inside ``Event.wait()`` holding the same lock. The handler here
only writes the signal's number into a pipe (async-signal-safe, no Python lock); a thread of its own
reads it and calls ``stop``.

A process that was asked to stop and is still alive ``dump_after_s`` later writes every thread's
stack to stderr (``faulthandler``, from a C thread: it works even if every Python thread is stuck),
so a shutdown that hangs leaves the reason in the log before the supervisor's SIGKILL.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import threading
from collections.abc import Callable, Sequence
from types import FrameType

__all__ = ["StopSignals", "stop_on_signals"]


class StopSignals:
    """``stop(signum)`` runs in the thread ``stop-signal`` once per signal of ``signals`` received.

    Install from the main thread; :meth:`restore` puts the previous handlers back.
    """

    def __init__(self, stop: Callable[[int], None], signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
                 *, dump_after_s: float | None = 8.0) -> None:
        self._stop = stop
        self._dump_after_s = dump_after_s
        self._armed = False
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)  # a full pipe drops a repeated signal instead of blocking
        self._thread = threading.Thread(target=self._watch, name="stop-signal", daemon=True)
        self._thread.start()
        self._previous = {sig: signal.signal(sig, self._handler) for sig in signals}

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        if not self._armed and self._dump_after_s is not None:
            self._armed = True
            faulthandler.dump_traceback_later(self._dump_after_s, exit=False)
        with contextlib.suppress(OSError):  # full (a burst of signals) or closed: nothing to add
            os.write(self._write_fd, bytes([signum & 0xFF]))

    def _watch(self) -> None:
        while True:
            try:
                data = os.read(self._read_fd, 64)
            except OSError:
                return
            if not data:  # restore() closed the pipe
                return
            for signum in data:
                self._stop(signum)

    def restore(self) -> None:
        """The previous handlers back, the watcher thread ended, a pending stack dump cancelled."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}
        if self._armed:
            faulthandler.cancel_dump_traceback_later()
        with contextlib.suppress(OSError):
            os.close(self._write_fd)
        self._thread.join(timeout=1.0)
        with contextlib.suppress(OSError):
            os.close(self._read_fd)


def stop_on_signals(stop: Callable[[], None], signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
                    *, dump_after_s: float | None = 8.0) -> StopSignals:
    """Call ``stop()`` (from a thread of its own) on SIGTERM/SIGINT; see :class:`StopSignals`."""
    return StopSignals(lambda _signum: stop(), signals, dump_after_s=dump_after_s)
