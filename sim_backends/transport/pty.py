"""A pseudo-terminal that looks like a serial device's port to an unmodified host.

The host opens :attr:`PtySerialEndpoint.path` as its serial port, as it would a USB serial
device (``/dev/ttyACM0``): dynamixel-sdk at 1,000,000 baud for the simulated OpenCR, python-can's
``slcan`` interface at 115200 baud for the simulated USB-CAN adapter; the pty ignores the baud
rate and has no modem lines (DTR/RTS calls fail with ENOTTY). A daemon thread blocks in
``poll()`` on the master side (no busy waiting, stopped through a pipe), hands each chunk of
received bytes to the device callback under :attr:`PtySerialEndpoint.lock`, and writes the
answer back; a device that speaks unprompted uses :meth:`PtySerialEndpoint.send`.

The endpoint keeps its own descriptor of the slave open, so the master never reads EIO when a
host closes the port and opens it again. Nothing here knows a protocol: the device callback does.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from types import TracebackType

log = logging.getLogger(__name__)

#: Device callback: received bytes and the receive time (s, the endpoint's clock) → reply bytes.
Handler = Callable[[bytes, float], bytes]


class PtySerialEndpoint:
    """Serial device emulated on a pty; ``handle(data, now) -> bytes`` runs on its thread."""

    def __init__(
        self,
        handle: Handler,
        *,
        lock: threading.Lock | threading.RLock | None = None,
        clock: Callable[[], float] = time.monotonic,
        read_size: int = 4096,
        name: str = "pty-serial",
    ) -> None:
        """``clock`` gives the ``now`` (s) passed to ``handle``; ``read_size`` in bytes."""
        self._handle = handle
        #: Held around every ``handle`` call; tick the device under the same lock.
        self.lock = lock if lock is not None else threading.Lock()
        self._clock = clock
        self._read_size = int(read_size)
        self._name = name
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, 8-bit clean
        os.set_blocking(self._master, False)
        #: The slave device name the host opens as its serial port.
        self.path: str = os.ttyname(self._slave)
        self._stop_r, self._stop_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._closed = False
        #: Counters: bytes received / sent, reply bytes dropped (host not reading),
        #: exceptions raised by ``handle`` (logged, the thread carries on).
        self.rx_bytes = 0
        self.tx_bytes = 0
        self.tx_dropped = 0
        self.handler_errors = 0

    @property
    def thread(self) -> threading.Thread | None:
        """The I/O thread once started (e.g. to measure its CPU time)."""
        return self._thread

    @property
    def running(self) -> bool:
        """True while the I/O thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> PtySerialEndpoint:
        """Start the I/O thread (once); returns self."""
        if self._closed:
            raise RuntimeError("PtySerialEndpoint is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread (waits up to ``timeout`` s) and close every descriptor; idempotent."""
        if self._closed:
            return
        if self._thread is not None:
            os.write(self._stop_w, b"x")
            self._thread.join(timeout)
        self._closed = True
        for fd in (self._master, self._slave, self._stop_r, self._stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def send(self, data: bytes) -> None:
        """Write raw bytes towards the host (unsolicited; e.g. injected line noise)."""
        with self.lock:
            self._send(data)

    def __enter__(self) -> PtySerialEndpoint:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _send(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                written = os.write(self._master, view)
            except BlockingIOError:
                # The host is not reading and the pty buffer is full: drop, like a serial line.
                self.tx_dropped += len(view)
                return
            except OSError as exc:
                log.warning("%s: write failed: %s", self._name, exc)
                self.tx_dropped += len(view)
                return
            self.tx_bytes += written
            view = view[written:]

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self._master, select.POLLIN)
        poller.register(self._stop_r, select.POLLIN)
        while True:
            ready = {fd for fd, _ in poller.poll()}
            if self._stop_r in ready:
                return
            if self._master not in ready:
                continue
            try:
                data = os.read(self._master, self._read_size)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno != errno.EIO:
                    log.error("%s: read failed: %s", self._name, exc)
                    return
                # EIO: no slave open (cannot happen while we hold ours); back off, no spinning.
                if self._wait_stop(0.01):
                    return
                continue
            if not data:
                continue
            now = self._clock()
            self.rx_bytes += len(data)
            with self.lock:
                try:
                    reply = self._handle(data, now)
                except Exception:
                    self.handler_errors += 1
                    log.exception("%s: device handler raised", self._name)
                    continue
                if reply:
                    self._send(reply)

    def _wait_stop(self, timeout: float) -> bool:
        ready, _, _ = select.select([self._stop_r], [], [], timeout)
        return bool(ready)
