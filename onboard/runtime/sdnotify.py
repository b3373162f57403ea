"""The systemd notification protocol (``sd_notify``), written out: no libsystemd, no dependency.

A service of ``Type=notify`` tells its manager how it stands by datagrams of ``KEY=VALUE`` lines sent
to the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a file system path, or an abstract socket when it
starts with ``@``; the kernel attaches the sender's credentials, so ``NotifyAccess=main`` can check
them)::

    READY=1              start-up done: the unit becomes "active", its watchdog starts
    STATUS=active        one line shown by `systemctl status`
    WATCHDOG=1           alive; with WatchdogSec=, a missing ping for that long kills the service
    STOPPING=1           stopping: the unit becomes "deactivating", the watchdog stops

The watchdog's period comes from ``$WATCHDOG_USEC`` (µs), meant for the process ``$WATCHDOG_PID``
when that is set; a service pings at least every half period (:class:`Watchdog`). Without
``$NOTIFY_SOCKET`` (a daemon started by hand, by the HIL harness, in a test) everything here is a
no-op that costs nothing. A send never blocks (a manager that does not read its socket must not
stall a control loop: the datagram is dropped instead), and a failed send is never an error of
the daemon: it returns False and is logged once.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping

__all__ = ["Notifier", "Watchdog", "notify", "watchdog_interval"]

_log = logging.getLogger(__name__)


def _address(value: str) -> str | bytes | None:
    """The socket address of a ``$NOTIFY_SOCKET`` value (None: unusable)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()  # the abstract namespace
    if value.startswith("/"):
        return value
    return None  # e.g. vsock:, which the daemons do not need


class Notifier:
    """Sends notifications to ``address`` (a ``$NOTIFY_SOCKET`` value; None: read from ``env``,
    default ``os.environ``). ``enabled`` is False when there is no usable socket; then
    :meth:`notify` does nothing. The socket is made on the first send and kept."""

    def __init__(self, address: str | None = None, *, env: Mapping[str, str] | None = None) -> None:
        environ = os.environ if env is None else env
        self.address_text = address if address is not None else environ.get("NOTIFY_SOCKET", "")
        self._address = _address(self.address_text) if self.address_text else None
        if self.address_text and self._address is None:
            _log.warning("NOTIFY_SOCKET=%s is not a path or an abstract socket; notifications off", self.address_text)
        self._sock: socket.socket | None = None
        self._failed = False

    @property
    def enabled(self) -> bool:
        """True when notifications are sent somewhere."""
        return self._address is not None

    def notify(self, *fields: str) -> bool:
        """Send ``fields`` (``"READY=1"``, ``"STATUS=..."``, ...) as one datagram; True when sent.
        A value's newlines are replaced by spaces (one line per field)."""
        if self._address is None:
            return False
        message = "\n".join(f.replace("\r", " ").replace("\n", " ") for f in fields).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(message, socket.MSG_DONTWAIT, self._address)
        except OSError as exc:
            if not self._failed:  # the manager went away or the socket is wrong: say it once
                _log.warning("cannot notify the service manager at %s: %s", self.address_text, exc)
                self._failed = True
            return False
        return True

    def close(self) -> None:
        """Close the socket (a later notify makes a new one)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog period (s) asked of this process by ``$WATCHDOG_USEC`` (None: no watchdog, or
    one meant for another process by ``$WATCHDOG_PID``, or a value that is not a positive integer)."""
    environ = os.environ if env is None else env
    usec_text = environ.get("WATCHDOG_USEC", "")
    if not usec_text:
        return None
    pid_text = environ.get("WATCHDOG_PID", "")
    if pid_text:
        try:
            if int(pid_text) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    return usec / 1e6 if usec > 0 else None


class Watchdog:
    """Watchdog pings at most every ``period_s`` (half the manager's timeout ``timeout_s``, s) through
    ``notifier``. :meth:`alive` costs one monotonic clock read when no ping is due."""

    def __init__(self, notifier: Notifier, timeout_s: float) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"timeout_s must be > 0 s, got {timeout_s}")
        self.notifier = notifier
        self.timeout_s = timeout_s
        self.period_s = timeout_s / 2.0
        self.pings = 0
        self._next = time.monotonic()

    @classmethod
    def from_environment(cls, notifier: Notifier, env: Mapping[str, str] | None = None) -> Watchdog | None:
        """The watchdog the environment asks for (None: none, or notifications off)."""
        timeout = watchdog_interval(env)
        if timeout is None or not notifier.enabled:
            return None
        return cls(notifier, timeout)

    def alive(self) -> bool:
        """Ping if half a period has passed since the last one; True when a ping was sent."""
        now = time.monotonic()
        if now < self._next:
            return False
        sent = self.notifier.notify("WATCHDOG=1")
        # a dropped ping is tried again soon, not at every step
        self._next = now + (self.period_s if sent else self.period_s / 8.0)
        self.pings += sent
        return sent

    def restart(self) -> None:
        """Count the period from now (after a ping sent with another message, e.g. READY=1)."""
        self._next = time.monotonic() + self.period_s


_default: Notifier | None = None


def notify(*fields: str) -> bool:
    """Send ``fields`` to ``$NOTIFY_SOCKET`` (its socket kept while the variable stays the same); True when sent."""
    global _default
    if _default is None or _default.address_text != os.environ.get("NOTIFY_SOCKET", ""):
        if _default is not None:
            _default.close()
        _default = Notifier()
    return _default.notify(*fields)
