"""The sd_notify protocol and the lifecycle's watchdog: messages received on a socket the test binds
(abstract and path), READY/STATUS/STOPPING from the scaffold, and a stalled step caught by a test
playing systemd's watchdog (``NOTIFY_SOCKET`` + ``WATCHDOG_USEC``, the process killed when a ping is
late)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from onboard.runtime.lifecycle import LifecycleDaemon
from onboard.runtime.loop import LoopTick
from onboard.runtime.sdnotify import Notifier, Watchdog, notify, watchdog_interval

ROOT = Path(__file__).resolve().parents[1]


def _receiver(kind: str, tmp_path: Path) -> tuple[socket.socket, str]:
    """A datagram socket bound as systemd's notify socket: (socket, the NOTIFY_SOCKET value)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if kind == "abstract":
        name = f"jetbridge-test-{uuid.uuid4().hex}"
        sock.bind(b"\0" + name.encode())
        value = "@" + name
    else:
        path = tmp_path / "notify.sock"
        sock.bind(str(path))
        value = str(path)
    sock.settimeout(2.0)
    return sock, value


def _drain(sock: socket.socket) -> list[str]:
    out: list[str] = []
    sock.settimeout(0.0)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except BlockingIOError:
        pass
    return out


@pytest.fixture(params=["abstract", "path"])
def receiver(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    sock, value = _receiver(request.param, tmp_path)
    yield sock, value
    sock.close()


def test_notifier_sends_each_message(receiver: tuple[socket.socket, str]) -> None:
    sock, value = receiver
    n = Notifier(value)
    assert n.enabled
    for msg in ("READY=1", "WATCHDOG=1", "STATUS=safe: link lost", "STOPPING=1"):
        assert n.notify(msg)
        assert sock.recv(4096).decode() == msg
    assert n.notify("READY=1", "STATUS=two\nlines")  # one datagram, one line per field
    assert sock.recv(4096).decode() == "READY=1\nSTATUS=two lines"
    n.close()


def test_module_notify_reads_the_environment(receiver: tuple[socket.socket, str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    sock, value = receiver
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    assert notify("STATUS=hello")
    assert sock.recv(4096) == b"STATUS=hello"
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert notify("STATUS=nobody") is False


def test_no_socket_is_a_no_op(tmp_path: Path) -> None:
    assert not Notifier(env={}).enabled and Notifier(env={}).notify("READY=1") is False
    assert not Notifier("vsock:2:1234").enabled
    gone = Notifier(str(tmp_path / "absent.sock"))  # a manager that went away: False, not an error
    assert gone.enabled and gone.notify("READY=1") is False


def test_watchdog_interval() -> None:
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}) == 0.5
    assert watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    for bad in ("0", "-5", "soon"):
        assert watchdog_interval({"WATCHDOG_USEC": bad}) is None


def test_watchdog_pings_at_most_every_half_period(receiver: tuple[socket.socket, str]) -> None:
    sock, value = receiver
    wd = Watchdog(Notifier(value), 0.2)
    sent = 0
    t_end = time.monotonic() + 0.35
    while time.monotonic() < t_end:
        sent += wd.alive()
    assert sent == wd.pings and 2 <= sent <= 4  # at 0, 0.1, 0.2, 0.3 s
    assert set(_drain(sock)) == {"WATCHDOG=1"}
    assert Watchdog.from_environment(Notifier(env={}), {"WATCHDOG_USEC": "1000"}) is None


@dataclass(frozen=True)
class _Cfg:
    ticks: int = 20
    safe_at: int = 5


class _Toy(LifecycleDaemon[_Cfg]):
    name = "toy"
    config_type = _Cfg

    def __init__(self, config: _Cfg) -> None:
        super().__init__(config)
        self.n = 0

    def loop_rate_hz(self) -> float:
        return 200.0

    def step(self, tick: LoopTick | None) -> bool:
        self.n += 1
        if self.n == self.config.safe_at:
            self.set_safe("sensor stale")
        if self.n == self.config.safe_at + 2:
            self.set_active()
        return self.n < self.config.ticks


class _Collector:
    """Receives on ``sock`` in a thread, as the service manager does (its queue never fills)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.msgs, self._stop = sock, [], threading.Event()
        sock.settimeout(0.02)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                self.msgs.append(self.sock.recv(4096).decode())

    def stop(self) -> list[str]:
        time.sleep(0.05)
        self._stop.set()
        self._thread.join()
        return self.msgs + _drain(self.sock)


def test_a_full_socket_never_blocks_the_sender(receiver: tuple[socket.socket, str]) -> None:
    _sock, value = receiver
    n = Notifier(value)
    t0 = time.monotonic()
    results = [n.notify("WATCHDOG=1") for _ in range(200)]  # nobody reads: the queue fills
    assert time.monotonic() - t0 < 1.0
    assert results[0] and not all(results)


def test_scaffold_reports_ready_status_and_stopping(receiver: tuple[socket.socket, str],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    sock, value = receiver
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    monkeypatch.setenv("WATCHDOG_USEC", "10000")  # 10 ms: a ping every 5 ms of a 5 ms loop
    collector = _Collector(sock)
    assert _Toy(_Cfg()).run() == 0
    msgs = collector.stop()
    pings = [m for m in msgs if m == "WATCHDOG=1"]
    others = [m for m in msgs if m != "WATCHDOG=1"]
    assert others == ["STATUS=configuring", "STATUS=inactive", "READY=1\nSTATUS=active\nWATCHDOG=1",
                      "STATUS=safe: sensor stale", "STATUS=active", "STATUS=deactivating", "STOPPING=1",
                      "STATUS=finalized"]
    assert len(pings) >= 5  # 20 steps of 5 ms, one ping due at least every other step


class _Failing(_Toy):
    def step(self, tick: LoopTick | None) -> bool:
        raise RuntimeError("wheel encoder mad")


def test_a_fault_says_why_and_stops(receiver: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch) -> None:
    sock, value = receiver
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    collector = _Collector(sock)
    assert _Failing(_Cfg()).run() == 1
    msgs = collector.stop()
    assert "STATUS=fault: RuntimeError: wheel encoder mad" in msgs
    assert msgs.index("STOPPING=1") > msgs.index("READY=1\nSTATUS=active")
    assert not any("WATCHDOG" in m for m in msgs)  # no WATCHDOG_USEC: no pings


# ---------------------------------------------------------------------- systemd's watchdog, played
_STALLING_DAEMON = textwrap.dedent("""
    import sys, threading, time
    from dataclasses import dataclass
    from onboard.runtime.lifecycle import LifecycleDaemon
    from onboard.runtime.sdnotify import notify

    @dataclass(frozen=True)
    class Cfg:
        pass

    class Stalling(LifecycleDaemon[Cfg]):
        name = "stalling"
        config_type = Cfg
        n = 0

        def loop_rate_hz(self):
            return 100.0

        def on_activate(self):
            # a thread that stays alive and busy: the process lives while its loop is stuck
            threading.Thread(target=lambda: [time.sleep(0.01) for _ in iter(int, 1)], daemon=True).start()

        def step(self, tick):
            self.n += 1
            if self.n == int(sys.argv[1]):
                notify("STATUS=stalling")  # the test's reference time
                threading.Event().wait()   # blocked for ever: a read that never returns
            return True

    sys.exit(Stalling(Cfg()).run())
""")


def _play_systemd_watchdog(sock: socket.socket, proc: subprocess.Popen, timeout_s: float,
                           limit_s: float) -> dict[str, float | int | None]:
    """What systemd does with WatchdogSec=: after READY=1, a WATCHDOG=1 missing for ``timeout_s``
    kills the process (SIGABRT, WatchdogSignal's default). Returns the times of READY, of the
    daemon's "stalling" status, of the last ping and of the kill (monotonic s), and the ping count."""
    t0 = time.monotonic()
    ready = stalled = last_ping = killed = None
    pings = 0
    while time.monotonic() - t0 < limit_s and proc.poll() is None:
        deadline = (last_ping if last_ping is not None else ready) if ready is not None else None
        wait = 0.05 if deadline is None else max(0.0, deadline + timeout_s - time.monotonic())
        sock.settimeout(max(wait, 1e-4))
        try:
            fields = sock.recv(4096).decode().split("\n")
        except TimeoutError:
            fields = []
        now = time.monotonic()
        if "READY=1" in fields:
            ready = last_ping = now
        if "WATCHDOG=1" in fields:
            pings, last_ping = pings + 1, now
        if "STATUS=stalling" in fields:
            stalled = now
        if last_ping is not None and now - last_ping >= timeout_s:
            proc.send_signal(signal.SIGABRT)
            killed = now
            break
    return {"ready": ready, "stalled": stalled, "last_ping": last_ping, "killed": killed, "pings": pings}


@pytest.mark.parametrize("kind", ["abstract"])
def test_a_stalled_step_is_killed_within_one_watchdog_period(kind: str, tmp_path: Path) -> None:
    timeout_s = 0.3
    sock, value = _receiver(kind, tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": value, "WATCHDOG_USEC": str(int(timeout_s * 1e6)),
           "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _STALLING_DAEMON, "80"], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        seen = _play_systemd_watchdog(sock, proc, timeout_s, limit_s=15.0)
        assert proc.wait(5.0) == -signal.SIGABRT, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    ready, stalled, last_ping, killed = seen["ready"], seen["stalled"], seen["last_ping"], seen["killed"]
    assert ready is not None and stalled is not None and last_ping is not None and killed is not None, seen
    # 80 steps of 10 ms before the stall: the loop kept the watchdog fed (a ping every 0.15 s)
    assert seen["pings"] >= 3, seen
    assert stalled - ready >= 0.6
    # the pings stopped with the stall: the last came within half a period before it, none after
    assert stalled - last_ping <= timeout_s / 2 + 0.05, seen
    # and the kill came within one watchdog period of the stall
    assert killed - stalled <= timeout_s + 0.05, seen


def test_a_healthy_loop_is_never_killed(tmp_path: Path) -> None:
    timeout_s = 0.3
    sock, value = _receiver("path", tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": value, "WATCHDOG_USEC": str(int(timeout_s * 1e6)),
           "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _STALLING_DAEMON, "100000"], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        seen = _play_systemd_watchdog(sock, proc, timeout_s, limit_s=2.0)
        assert seen["ready"] is not None and seen["killed"] is None, seen
        assert proc.poll() is None
        assert seen["pings"] >= 2.0 / (timeout_s / 2) * 0.7, seen
    finally:
        proc.terminate()
        assert proc.wait(5.0) == 0
        sock.close()
