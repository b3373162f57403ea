"""The UDP fault relay against known datagram streams on loopback: every fault model, counted by
sequence numbers, rates within a binomial tolerance of the seeded draws."""

from __future__ import annotations

import itertools
import math
import socket
import struct
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from faults.plans import NO_FAULT, FaultPlan, FaultWindow
from hil.proxies.udp_relay import MAX_DATAGRAM, UdpRelay, windows_on_axis

HEADER = struct.Struct("<Id")  # sequence number, send time (monotonic s)


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    sock.bind(("127.0.0.1", 0))
    return sock


class Collector:
    """Receives on a socket in a thread: (sequence, send time, arrival time) of each datagram."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.sock.settimeout(0.05)
        self.got: list[tuple[int, float, float]] = []
        self.raw: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            now = time.monotonic()
            self.raw.append(data)
            if len(data) >= HEADER.size:
                seq, sent = HEADER.unpack_from(data)
                self.got.append((seq, sent, now))

    def wait_for(self, count: int, timeout: float = 5.0, quiet: float = 0.3) -> None:
        """Until ``count`` datagrams arrived, then until nothing more comes for ``quiet`` s."""
        deadline = time.monotonic() + timeout
        while len(self.raw) < count and time.monotonic() < deadline:
            time.sleep(0.01)
        seen = -1
        while seen != len(self.raw) and time.monotonic() < deadline:
            seen = len(self.raw)
            time.sleep(quiet)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)

    @property
    def sequence(self) -> list[int]:
        return [seq for seq, _, _ in self.got]


class Rig:
    """source socket → relay → target socket, and back."""

    def __init__(self, plan: FaultPlan) -> None:
        self.target = _socket()
        self.source = _socket()
        self.relay = UdpRelay(plan, self.target.getsockname()[1], scenario_started=True).start()
        self.at_target = Collector(self.target)
        self.at_source = Collector(self.source)

    def send(self, count: int, direction: str = "forward", period_s: float = 0.001, size: int = 32,
             burst: int = 1) -> list[float]:
        """``count`` numbered datagrams, ``burst`` at a time every ``period_s``; returns their plan times."""
        if direction == "forward":
            sock, address = self.source, self.relay.listen_address
        else:
            sock, address = self.target, self.relay._target_sock.getsockname()
        times = []
        next_tick = time.monotonic()
        for seq in range(count):
            now = time.monotonic()
            sock.sendto(HEADER.pack(seq, now) + b"x" * max(0, size - HEADER.size), address)
            times.append(self.relay.plan_time(now))
            if (seq + 1) % burst == 0:
                next_tick += period_s
                time.sleep(max(0.0, next_tick - time.monotonic()))
        return times

    def introduce_source(self) -> None:
        """One datagram forward, so the relay knows where to send the back direction."""
        self.source.sendto(b"hello", self.relay.listen_address)
        self.at_target.wait_for(1, quiet=0.05)
        self.at_target.raw.clear()
        self.at_target.got.clear()

    def close(self) -> None:
        self.relay.stop()
        self.at_target.close()
        self.at_source.close()
        self.source.close()
        self.target.close()


@pytest.fixture
def rig_factory():
    rigs: list[Rig] = []

    def make(*windows: FaultWindow, seed: int = 7) -> Rig:
        rigs.append(Rig(FaultPlan("test", windows, seed)))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


def _binomial_ok(count: int, n: int, p: float, sigmas: float = 4.5) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def test_no_fault_passes_everything_in_order_both_ways(rig_factory) -> None:
    rig = rig_factory()
    rig.introduce_source()
    rig.send(300)
    rig.send(300, "back")
    rig.at_target.wait_for(300)
    rig.at_source.wait_for(300)
    assert rig.at_target.sequence == list(range(300))
    assert rig.at_source.sequence == list(range(300))
    stats = rig.relay.counters()
    assert stats["forward"]["sent"] == 301 and stats["back"]["sent"] == 300
    assert not stats["forward"].get("lost") and not stats["back"].get("lost")


def test_loss_rate_within_binomial_tolerance_and_counted_exactly(rig_factory) -> None:
    n, rate = 2000, 0.2
    rig = rig_factory(FaultWindow("loss", 0.0, params={"rate": rate, "back": 0}))
    rig.introduce_source()
    rig.send(n, burst=10, period_s=0.002)
    rig.send(300, "back", burst=10, period_s=0.002)
    rig.at_target.wait_for(int(n * (1 - rate) * 0.9))
    rig.at_source.wait_for(300)
    stats = rig.relay.counters()
    assert stats["forward"]["received"] == n + 1, "the kernel dropped datagrams before the relay: test invalid"
    missing = n - len(set(rig.at_target.sequence))
    assert missing == stats["forward"]["lost"]
    assert _binomial_ok(missing, n, rate), missing
    assert rig.at_target.sequence == sorted(rig.at_target.sequence)
    assert rig.at_source.sequence == list(range(300)), "back direction excluded from the window"
    record = rig.relay.window_records()[0]
    assert record["forward_lost"] == missing and record["started_wall"] is not None


def test_loss_is_repeatable_with_the_same_seed(rig_factory) -> None:
    sequences = []
    for _ in range(2):
        rig = rig_factory(FaultWindow("loss", 0.0, params={"rate": 0.3}), seed=11)
        rig.send(400, burst=10, period_s=0.002)
        rig.at_target.wait_for(250)
        sequences.append(rig.at_target.sequence)
    assert sequences[0] == sequences[1]
    other = rig_factory(FaultWindow("loss", 0.0, params={"rate": 0.3}), seed=12)
    other.send(400, burst=10, period_s=0.002)
    other.at_target.wait_for(250)
    assert other.at_target.sequence != sequences[0]


def test_delay_is_measured_and_keeps_order(rig_factory) -> None:
    rig = rig_factory(FaultWindow("delay", 0.0, params={"delay_ms": 60.0}))
    rig.send(100, period_s=0.004)
    rig.at_target.wait_for(100)
    delays_ms = sorted((arrived - sent) * 1e3 for _, sent, arrived in rig.at_target.got)
    assert rig.at_target.sequence == list(range(100))
    assert delays_ms[0] >= 59.0, delays_ms[:3]
    median = delays_ms[len(delays_ms) // 2]
    assert 59.0 <= median <= 90.0, median  # the upper margin is for a loaded machine
    assert rig.relay.counters()["forward"]["delayed"] == 100


def test_jitter_reorders_unless_order_is_kept(rig_factory) -> None:
    free = rig_factory(FaultWindow("delay", 0.0, params={"delay_ms": 50.0, "jitter_ms": 30.0, "keep_order": 0}))
    kept = rig_factory(FaultWindow("delay", 0.0, params={"delay_ms": 50.0, "jitter_ms": 30.0, "keep_order": 1}))
    for rig in (free, kept):
        rig.send(200, period_s=0.002)
    for rig in (free, kept):
        rig.at_target.wait_for(200)
        assert sorted(rig.at_target.sequence) == list(range(200))
        delays_ms = [(arrived - sent) * 1e3 for _, sent, arrived in rig.at_target.got]
        assert min(delays_ms) >= 19.0
    seq = free.at_target.sequence
    inversions = sum(1 for a, b in itertools.pairwise(seq) if b < a)
    assert inversions > 10, "30 ms of jitter on 2 ms spacing must reorder"
    assert kept.at_target.sequence == list(range(200))
    spread = [(arrived - sent) * 1e3 for _, sent, arrived in free.at_target.got]
    assert max(spread) - min(spread) >= 30.0, "the jitter spreads the delays"


def test_duplication_counted_exactly_by_sequence(rig_factory) -> None:
    n, rate = 1500, 0.25
    rig = rig_factory(FaultWindow("duplicate", 0.0, params={"rate": rate, "copies": 1}))
    rig.send(n, burst=10, period_s=0.002)
    rig.at_target.wait_for(n)
    counts: dict[int, int] = {}
    for seq in rig.at_target.sequence:
        counts[seq] = counts.get(seq, 0) + 1
    assert set(counts) == set(range(n)), "duplication loses nothing"
    extra = sum(c - 1 for c in counts.values())
    assert extra == rig.relay.counters()["forward"]["duplicated"]
    assert max(counts.values()) == 2
    assert _binomial_ok(extra, n, rate), extra
    seq = rig.at_target.sequence
    assert all(b >= a for a, b in itertools.pairwise(seq)), "a copy follows its original"


def test_reorder_releases_each_held_datagram_after_the_next_k(rig_factory) -> None:
    n, rate, after = 1000, 0.15, 2
    rig = rig_factory(FaultWindow("reorder", 0.0, params={"rate": rate, "after": after}))
    rig.send(n, period_s=0.001)
    rig.at_target.wait_for(n, quiet=0.7)  # the last one may wait out max_hold_ms
    seq = rig.at_target.sequence
    assert sorted(seq) == list(range(n)), "reordering loses nothing"
    position = {s: i for i, s in enumerate(seq)}
    late = [s for s in range(n - 1) if position[s] > position[s + 1]]
    stats = rig.relay.counters()["forward"]
    assert len(late) + stats.get("hold_timeouts", 0) >= stats["reordered"] >= len(late)
    for s in late:
        if s + after < n:
            assert seq[position[s] - after:position[s]] == list(range(s + 1, s + 1 + after)), s
    assert _binomial_ok(stats["reordered"], n * (1 - rate * after / (1 + rate * after)), rate, sigmas=6)


def test_partition_blocks_exactly_its_window_both_ways(rig_factory) -> None:
    start, duration, margin = 0.4, 0.5, 0.03
    rig = rig_factory(FaultWindow("partition", start, duration))
    rig.introduce_source()
    n, period = 300, 0.004  # 1.2 s of traffic at 250 Hz each way
    done = {}

    def back() -> None:
        done["back"] = rig.send(n, "back", period_s=period)

    thread = threading.Thread(target=back)
    thread.start()
    forward_times = rig.send(n, period_s=period)
    thread.join()
    rig.at_target.wait_for(n // 2)
    rig.at_source.wait_for(n // 2)
    for times, collector, direction in ((forward_times, rig.at_target, "forward"),
                                        (done["back"], rig.at_source, "back")):
        got = set(collector.sequence)
        inside = [i for i, t in enumerate(times) if start + margin < t < start + duration - margin]
        outside = [i for i, t in enumerate(times) if t < start - margin or t > start + duration + margin]
        assert inside and outside
        assert not got & set(inside), f"{direction}: datagrams passed the partition"
        assert set(outside) <= got, f"{direction}: datagrams outside the window were blocked"
        blocked = n - len(got)
        assert blocked == rig.relay.counters()[direction]["partitioned"]
        record = rig.relay.window_records()[0]
        assert record[f"{direction}_blocked"] == blocked
    record = rig.relay.window_records()[0]
    measured = record["ended_wall"] - record["started_wall"]
    assert abs(measured - duration) < 1e-6  # the planned window, placed on the wall clock
    entry = windows_on_axis([record], record["started_wall"] - start, "udp-relay")[0]
    assert entry["kind"] == "partition" and abs(entry["start_s"] - start) < 1e-3
    assert abs(entry["end_s"] - (start + duration)) < 1e-3


def test_nothing_acts_before_the_scenario_starts() -> None:
    target = _socket()
    source = _socket()
    relay = UdpRelay(FaultPlan("p", (FaultWindow("partition", 0.0),)), target.getsockname()[1]).start()
    collector = Collector(target)
    try:
        source.sendto(HEADER.pack(1, time.monotonic()), relay.listen_address)
        collector.wait_for(1, quiet=0.1)
        assert collector.sequence == [1]
        relay.start_scenario()
        source.sendto(HEADER.pack(2, time.monotonic()), relay.listen_address)
        time.sleep(0.2)
        assert collector.sequence == [1]
        assert relay.counters()["forward"]["partitioned"] == 1
    finally:
        relay.stop()
        collector.close()
        source.close()
        target.close()


@pytest.mark.parametrize("window", [
    FaultWindow("loss", 0.0, params={"rate": 1.5}),
    FaultWindow("delay", 0.0, params={"delay_ms": -1.0}),
    FaultWindow("reorder", 0.0, params={"hold": 1.0}),
])
def test_bad_parameters_are_refused(window: FaultWindow) -> None:
    with pytest.raises(ValueError, match=window.kind):
        UdpRelay(FaultPlan("bad", (window,)), 9)


def test_bad_ports_are_refused() -> None:
    with pytest.raises(ValueError, match="target_port"):
        UdpRelay(NO_FAULT, 0)


_FUZZ_PLAN = FaultPlan("fuzz", (
    FaultWindow("loss", 0.0, params={"rate": 0.2}),
    FaultWindow("duplicate", 0.0, params={"rate": 0.2}),
    FaultWindow("delay", 0.0, params={"delay_ms": 2.0, "jitter_ms": 2.0, "keep_order": 0}),
    FaultWindow("reorder", 0.0, params={"rate": 0.2, "max_hold_ms": 20.0}),
), seed=3)


@pytest.fixture(scope="module")
def fuzz_rig():
    rig = Rig(_FUZZ_PLAN)
    yield rig
    rig.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.one_of(st.binary(max_size=256),
                      st.tuples(st.integers(0, MAX_DATAGRAM), st.integers(0, 255)).map(lambda t: bytes([t[1]]) * t[0]),
                      st.sampled_from([b"", b"\0" * MAX_DATAGRAM])))
def test_fuzzed_datagrams_pass_or_drop_but_never_crash(fuzz_rig: Rig, data: bytes) -> None:
    before = fuzz_rig.relay.counters()["forward"]
    fuzz_rig.source.sendto(data, fuzz_rig.relay.listen_address)
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        now = fuzz_rig.relay.counters()["forward"]
        if now.get("received", 0) > before.get("received", 0):
            break
        time.sleep(0.002)
    assert fuzz_rig.relay.alive
    assert fuzz_rig.relay.counters()["forward"]["received"] == before.get("received", 0) + 1
    time.sleep(0.03)  # past the delay and max hold
    assert all(len(raw) <= MAX_DATAGRAM for raw in fuzz_rig.at_target.raw)
    if data in fuzz_rig.at_target.raw:
        fuzz_rig.at_target.raw.clear()
    assert not fuzz_rig.relay.errors, fuzz_rig.relay.errors
