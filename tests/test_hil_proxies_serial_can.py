"""The serial and CAN (slcan) fault proxies against known byte and frame streams, through real ptys.

Rates are checked against a binomial 4-sigma band (seeded), delays are measured, the unplug window
is timed, and garbage never stops a relay. The slcan line handling is fuzzed with hypothesis.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import select
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from faults.plans import FaultPlan, FaultWindow
from hil.proxies.can_relay import (
    NON_HEX_LETTERS,
    SlcanLineSplitter,
    SlcanRelay,
    frame_of,
    garble_frame_line,
    is_frame_line,
)
from hil.proxies.pty_relay import TO_DEVICE, TO_HOST
from hil.proxies.serial_relay import SerialRelay
from sim_backends.canmotor.slcan import SlcanError, SlcanFrame, parse_line


class Device:
    """The simulator's side: a pty whose slave path the relay opens as its upstream."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def open_port(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd)
    return fd


def read_for(fd: int, seconds: float, want: int | None = None) -> bytes:
    """Everything readable on ``fd`` within ``seconds`` (or until ``want`` bytes came)."""
    out = bytearray()
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0 and (want is None or len(out) < want):
        ready, _, _ = select.select([fd], [], [], left)
        if not ready:
            break
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            continue
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    return bytes(out)


def pump(src: int, dst: int, data: bytes, chunk: int = 256, settle: float = 0.3) -> bytes:
    """Write ``data`` to ``src`` in chunks, reading ``dst`` in between; returns what ``dst`` got."""
    got = bytearray()
    for i in range(0, len(data), chunk):
        os.write(src, data[i:i + chunk])
        got += read_for(dst, 0.002)
    got += read_for(dst, settle)
    return bytes(got)


def band(n: int, p: float, sigmas: float = 4.0) -> tuple[float, float]:
    sd = math.sqrt(n * p * (1 - p))
    return n * p - sigmas * sd, n * p + sigmas * sd


def is_subsequence(short: bytes, long: bytes) -> bool:
    it = iter(long)
    return all(any(b == c for c in it) for b in short)


@pytest.fixture
def device() -> Iterator[Device]:
    dev = Device()
    yield dev
    dev.close()


def serial_relay(device: Device, *windows: FaultWindow, seed: int = 1, tmp: Path | None = None) -> SerialRelay:
    plan = FaultPlan("test", tuple(windows), seed)
    link = None if tmp is None else tmp / "ttyRELAY"
    return SerialRelay(device.path, plan, time.monotonic(), link=link).start()


# ------------------------------------------------------------------------------------- serial
def test_clean_relay_passes_every_byte_both_ways(device: Device) -> None:
    relay = serial_relay(device)
    host = open_port(relay.endpoint)
    try:
        data = bytes(range(256)) * 8
        assert pump(host, device.master, data) == data
        assert pump(device.master, host, data[::-1]) == data[::-1]
        stats = relay.stats
        assert stats["to_device"]["bytes_out"] == stats["to_host"]["bytes_out"] == len(data)
    finally:
        os.close(host)
        relay.stop()


def test_bit_errors_at_one_percent_per_byte_flip_exactly_one_bit(device: Device) -> None:
    relay = serial_relay(device, FaultWindow("bit_errors", 0.0, params={"rate": 0.01, "direction": TO_DEVICE}))
    host = open_port(relay.endpoint)
    try:
        rng = np.random.default_rng(7)
        data = rng.integers(0, 256, 10_000).astype(np.uint8).tobytes()
        got = pump(host, device.master, data)
        assert len(got) == len(data)
        diff = np.frombuffer(got, np.uint8) ^ np.frombuffer(data, np.uint8)
        hits = diff[diff != 0]
        lo, hi = band(len(data), 0.01)
        assert lo <= len(hits) <= hi
        assert all(bin(int(h)).count("1") == 1 for h in hits)  # one bit per hit byte
        assert relay.stats["to_device"]["flipped"] == len(hits)
        assert relay.windows_applied()[0]["flipped"] == len(hits)
        back = pump(device.master, host, data)  # the other direction is not in the window
        assert back == data
    finally:
        os.close(host)
        relay.stop()


def test_dropped_bytes_rate_and_order(device: Device) -> None:
    relay = serial_relay(device, FaultWindow("drop_bytes", 0.0, params={"rate": 0.01}))
    host = open_port(relay.endpoint)
    try:
        data = np.random.default_rng(3).integers(0, 256, 10_000).astype(np.uint8).tobytes()
        got = pump(device.master, host, data)
        lost = len(data) - len(got)
        lo, hi = band(len(data), 0.01)
        assert lo <= lost <= hi
        assert relay.stats["to_host"]["dropped"] == lost
        assert is_subsequence(got, data)
    finally:
        os.close(host)
        relay.stop()


def test_inserted_bytes_rate_keep_the_original_stream(device: Device) -> None:
    relay = serial_relay(device, FaultWindow("insert_bytes", 0.0, params={"rate": 0.01}))
    host = open_port(relay.endpoint)
    try:
        data = bytes(10_000)  # zeros: the stream must survive as a subsequence
        got = pump(host, device.master, data)
        extra = len(got) - len(data)
        lo, hi = band(len(data), 0.01)
        assert lo <= extra <= hi
        assert relay.stats["to_device"]["inserted"] == extra
        assert is_subsequence(data, got)
    finally:
        os.close(host)
        relay.stop()


def test_delay_is_measured_and_keeps_the_order(device: Device) -> None:
    relay = serial_relay(device, FaultWindow("delay", 0.0, params={"delay_ms": 20.0, "jitter_ms": 10.0}))
    host = open_port(relay.endpoint)
    try:
        latencies = []
        sent = bytearray()
        got = bytearray()
        for i in range(40):
            chunk = bytes([i]) * 10
            sent += chunk
            t = time.monotonic()
            os.write(host, chunk)
            part = read_for(device.master, 1.0, want=len(chunk))
            latencies.append(time.monotonic() - t)
            got += part
        assert bytes(got) == bytes(sent)
        lat = np.array(latencies) * 1e3
        assert lat.min() >= 19.5  # never earlier than the constant part
        assert np.percentile(lat, 50) <= 30.0 + 15.0  # 20 + U[0,10) ms, plus scheduling slack
        stats = relay.stats["to_device"]
        assert 20.0 <= stats["latency_ms_p50"] <= 45.0
    finally:
        os.close(host)
        relay.stop()


def test_unplug_blocks_exactly_its_window_and_replugs_at_the_same_path(device: Device, tmp_path: Path) -> None:
    start, duration = 0.4, 0.6
    relay = serial_relay(device, FaultWindow("unplug", start, duration), tmp=tmp_path)
    t0 = relay.t0
    assert t0 is not None
    path = relay.endpoint
    host = open_port(path)
    try:
        assert pump(device.master, host, b"before", settle=0.05) == b"before"
        # The daemon's port dies at the window's start: its read fails or hits end of file.
        deadline = t0 + start + 0.5
        failed_at = None
        while time.monotonic() < deadline:
            ready, _, _ = select.select([host], [], [], 0.01)
            if ready:
                try:
                    if os.read(host, 100) == b"":
                        failed_at = time.monotonic()
                        break
                except OSError:
                    failed_at = time.monotonic()
                    break
        assert failed_at is not None
        assert start - 0.01 <= failed_at - t0 <= start + 0.05
        assert not os.path.exists(path)
        os.write(device.master, b"lost while unplugged")
        with pytest.raises(OSError):
            open_port(path)
        while time.monotonic() < t0 + start + duration + 0.05:
            time.sleep(0.01)
        assert os.path.exists(path)
        host2 = open_port(path)
        try:
            assert pump(device.master, host2, b"after", settle=0.1) == b"after"
            assert pump(host2, device.master, b"up", settle=0.1) == b"up"
        finally:
            os.close(host2)
        window = relay.windows_applied()[0]
        assert window["start_s"] == pytest.approx(start, abs=0.03)
        assert window["end_s"] == pytest.approx(start + duration, abs=0.03)
        assert relay.stats["to_host"]["discarded_unplugged"] == len(b"lost while unplugged")
        assert [e["event"] for e in relay.events] == ["unplugged", "replugged"]
    finally:
        os.close(host)
        relay.stop()


def test_faults_wait_for_the_scenario_start(device: Device) -> None:
    plan = FaultPlan("late", (FaultWindow("drop_bytes", 0.0, params={"rate": 1.0}),))
    relay = SerialRelay(device.path, plan).start()  # t0 unknown: no fault yet
    host = open_port(relay.endpoint)
    try:
        assert pump(host, device.master, b"x" * 100, settle=0.05) == b"x" * 100
        relay.set_t0(time.monotonic())
        time.sleep(0.02)
        assert pump(host, device.master, b"y" * 100, settle=0.05) == b""
    finally:
        os.close(host)
        relay.stop()


def test_garbage_under_every_fault_never_stops_the_relay(device: Device) -> None:
    windows = (FaultWindow("bit_errors", 0.0, params={"rate": 0.3}),
               FaultWindow("drop_bytes", 0.0, params={"rate": 0.2}),
               FaultWindow("insert_bytes", 0.0, params={"rate": 0.2}),
               FaultWindow("delay", 0.0, params={"delay_ms": 1.0, "jitter_ms": 2.0}))
    relay = serial_relay(device, *windows)
    can_device = Device()
    can_relay = SlcanRelay(can_device.path, FaultPlan("g", (FaultWindow("error_frames", 0.0, params={"rate": 0.5}),
                                                        FaultWindow("frame_loss", 0.0, params={"rate": 0.2}))),
                           time.monotonic()).start()
    host, can_host = open_port(relay.endpoint), open_port(can_relay.endpoint)
    try:
        rng = np.random.default_rng(11)
        for _ in range(30):
            junk = rng.integers(0, 256, 300).astype(np.uint8).tobytes()
            os.write(host, junk)
            os.write(can_host, junk.replace(b"x", b"t"))
            os.write(device.master, junk)
            os.write(can_device.master, junk)
            for fd in (host, can_host, device.master, can_device.master):
                read_for(fd, 0.002)
        assert relay._thread is not None and relay._thread.is_alive()
        assert can_relay._thread is not None and can_relay._thread.is_alive()
        assert relay.stats["to_device"]["bytes_in"] == 30 * 300
        assert relay.stats["to_host"]["bytes_in"] == 30 * 300
        assert can_relay.stats["to_device"]["bytes_in"] == 30 * 300
        assert can_relay.stats["to_host"]["bytes_in"] == 30 * 300
    finally:
        os.close(host)
        os.close(can_host)
        relay.stop()
        can_relay.stop()
        can_device.close()


@pytest.mark.parametrize("window", [
    FaultWindow("bit_errors", 0.0, params={"rate": 1.5}),
    FaultWindow("drop_bytes", 0.0, params={"rate": 0.1, "direction": 3}),
])
def test_bad_parameters_are_refused(device: Device, window: FaultWindow) -> None:
    with pytest.raises(ValueError, match=window.kind):
        SerialRelay(device.path, FaultPlan("bad", (window,)))


# ---------------------------------------------------------------------------------------- CAN
def frame_lines(n: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    lines = []
    for i in range(n):
        data = rng.integers(0, 256, 8).astype(np.uint8).tobytes()
        lines.append(f"t{(i % 0x7FF):03X}8{data.hex().upper()}\r".encode())
    return lines


def received_frames(raw: bytes) -> list[bytes]:
    return [line for line in SlcanLineSplitter(b"\r\a").feed(raw) if is_frame_line(line)]


def test_frame_loss_rate_counts_only_frames(device: Device) -> None:
    relay = SlcanRelay(device.path, FaultPlan("loss", (FaultWindow("frame_loss", 0.0, params={"rate": 0.1}),), 5),
                       time.monotonic()).start()
    host = open_port(relay.endpoint)
    try:
        lines = frame_lines(2000)
        payload = b"".join(line + b"z\r" for line in lines)  # an acknowledgement after each frame
        got = pump(device.master, host, payload, chunk=500)
        frames = received_frames(got)
        lost = len(lines) - len(frames)
        lo, hi = band(len(lines), 0.1)
        assert lo <= lost <= hi
        assert got.count(b"z\r") == len(lines)  # answers are not frames: all pass
        assert is_subsequence(b"".join(frames), b"".join(lines))
        assert relay.stats["to_host"]["lost"] == lost
    finally:
        os.close(host)
        relay.stop()


def test_error_frames_never_deliver_a_wrong_frame_to_python_can(device: Device) -> None:
    plan = FaultPlan("err", (FaultWindow("error_frames", 0.0, params={"rate": 0.2, "direction": TO_HOST}),), 9)
    relay = SlcanRelay(device.path, plan, time.monotonic()).start()
    bus = can.Bus(interface="slcan", channel=relay.endpoint, bitrate=1_000_000, sleep_after_open=0)
    try:
        read_for(device.master, 0.2)  # python-can's set-up lines
        lines = frame_lines(300, seed=2)
        sent = {(int(line[1:4], 16), bytes.fromhex(line[5:21].decode())) for line in lines}
        for i in range(0, len(lines), 20):
            os.write(device.master, b"".join(lines[i:i + 20]))
        good = errors = 0
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                msg = bus.recv(timeout=0.2)
            except ValueError:  # python-can rejects the garbled line
                errors += 1
                continue
            if msg is None:
                break
            assert (msg.arbitration_id, bytes(msg.data)) in sent
            good += 1
        garbled = relay.stats["to_host"]["garbled"]
        assert good + garbled == len(lines)
        lo, hi = band(len(lines), 0.2)
        assert lo <= garbled <= hi
        assert errors == garbled
    finally:
        bus.shutdown()
        relay.stop()


def test_bus_off_window_blocks_frames_answers_bells_and_recovers(device: Device) -> None:
    start, duration = 0.3, 0.4
    relay = SlcanRelay(device.path, FaultPlan("off", (FaultWindow("bus_off", start, duration),)),
                       time.monotonic()).start()
    host = open_port(relay.endpoint)
    t0 = relay.t0
    assert t0 is not None
    try:
        assert pump(host, device.master, b"t1231AA\r", settle=0.05) == b"t1231AA\r"
        while time.monotonic() < t0 + start + 0.05:
            time.sleep(0.005)
        assert pump(host, device.master, b"t1231BB\r", settle=0.05) == b""
        assert read_for(host, 0.05) == b"\a"
        assert pump(device.master, host, b"t3211CC\rz\r", settle=0.05) == b"z\r"
        while time.monotonic() < t0 + start + duration + 0.05:
            time.sleep(0.005)
        assert pump(host, device.master, b"t1231DD\r", settle=0.05) == b"t1231DD\r"
        assert pump(device.master, host, b"t3211EE\r", settle=0.05) == b"t3211EE\r"
        window = relay.windows_applied()[0]
        assert window["start_s"] == pytest.approx(start, abs=0.03)
        assert window["end_s"] == pytest.approx(start + duration, abs=0.03)
        assert window["dropped"] == 2 and window["bells"] == 1
    finally:
        os.close(host)
        relay.stop()


def test_can_delay_is_measured(device: Device) -> None:
    relay = SlcanRelay(device.path, FaultPlan("d", (FaultWindow("delay", 0.0, params={"delay_ms": 15.0}),)),
                       time.monotonic()).start()
    host = open_port(relay.endpoint)
    try:
        for line in frame_lines(20):
            t = time.monotonic()
            os.write(host, line)
            assert read_for(device.master, 1.0, want=len(line)) == line
            assert time.monotonic() - t >= 0.0145
        assert relay.stats["to_device"]["latency_ms_p50"] >= 15.0
    finally:
        os.close(host)
        relay.stop()


# ------------------------------------------------------------------------------------ fuzzing
@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=12))
def test_splitter_loses_nothing_and_ends_lines_at_terminators(chunks: list[bytes]) -> None:
    splitter = SlcanLineSplitter(b"\r\a", max_pending=64)
    out: list[bytes] = []
    for chunk in chunks:
        out += splitter.feed(chunk)
    assert b"".join(out) + bytes(splitter.pending) == b"".join(chunks)
    assert len(splitter.pending) <= 64
    for line in out:
        inner = line[:-1]
        assert (line[-1:] in (b"\r", b"\a") and b"\r" not in inner and b"\a" not in inner) or len(line) > 64


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=100))
def test_frame_classification_never_raises(line: bytes) -> None:
    frame = frame_of(line)
    assert frame is None or isinstance(frame, SlcanFrame)
    if frame is not None:
        assert is_frame_line(line)


_frames = st.builds(
    lambda code, ident, data: (f"{code}{ident:08X}" if code in "TR" else f"{code}{ident & 0x7FF:03X}")
    + f"{len(data)}" + ("" if code in "rR" else data.hex().upper()),
    st.sampled_from("tTrR"), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))


@settings(max_examples=400, deadline=None)
@given(_frames, st.integers(0, 20), st.integers(0, len(NON_HEX_LETTERS) - 1), st.booleans())
def test_garbled_frames_are_invalid_for_both_parsers(text: str, position: int, letter: int, terminated: bool) -> None:
    line = text.encode() + (b"\r" if terminated else b"")
    assert isinstance(parse_line(text.encode()), SlcanFrame)
    garbled = garble_frame_line(line, position, letter)
    body = garbled.rstrip(b"\r")
    with pytest.raises(SlcanError):
        parse_line(body)
    width = 8 if text[0] in "TR" else 3
    with pytest.raises(ValueError):  # what python-can's slcan receiver does with the identifier
        int(body[1:1 + width].decode(), 16)
    assert frame_of(garbled) is None



# ------------------------------------------------------------------------------------- the wire taps
def test_the_slcan_tap_stamps_each_nodes_set_input_vel_as_it_leaves_the_host(device: Device) -> None:
    from hil.robots.sphere import SET_INPUT_VEL, TappedSlcanRelay

    relay = TappedSlcanRelay(device.path, FaultPlan("none", ()), time.monotonic()).start()
    host = open_port(relay.endpoint)
    try:
        lines = []
        for _ in range(30):  # per tick: node 0's and node 1's Set_Input_Vel, then another command of node 1
            lines += [b"t%03X8%s\r" % ((0 << 5) | SET_INPUT_VEL, b"00" * 8),
                      b"t%03X8%s\r" % ((1 << 5) | SET_INPUT_VEL, b"11" * 8),
                      b"t%03X1%s\r" % ((1 << 5) | 0x01, b"00")]
        t0 = time.monotonic()
        for i in range(0, len(lines), 3):
            os.write(host, b"".join(lines[i:i + 3]))
            time.sleep(0.005)
        got = read_for(device.master, 1.0, want=sum(map(len, lines)))
        assert got == b"".join(lines)  # a pass-through: every byte reaches the device unchanged
        arrivals = relay.input_vel_arrivals
        assert sorted(arrivals) == [0, 1] and len(arrivals[0]) == len(arrivals[1]) == 30
        assert all(t0 <= t <= time.monotonic() for t in arrivals[0])
        gaps = [b - a for a, b in itertools.pairwise(arrivals[0])]
        assert min(gaps) > 0.004  # one stamp per write of a tick, in order
        assert relay.scheduling.startswith(("fifo", "other"))
    finally:
        os.close(host)
        relay.stop()


def test_the_opencr_tap_stamps_each_read_instruction(device: Device) -> None:
    from hil.robots.mwor import TappedSerialRelay
    from sim_backends.opencr.protocol2 import build_packet

    relay = TappedSerialRelay(device.path, FaultPlan("none", ()), time.monotonic()).start()
    host = open_port(relay.endpoint)
    try:
        read = build_packet(200, 0x02, bytes([0x00, 0x02, 0x10, 0x00]))
        write = build_packet(200, 0x03, bytes([0x96, 0x00, 0, 0, 0, 0]))
        for _ in range(20):
            os.write(host, read + write)
            time.sleep(0.004)
        got = read_for(device.master, 1.0, want=20 * len(read + write))
        assert got == (read + write) * 20
        assert len(relay.read_arrivals) == 20  # the READs only, not the WRITEs
        os.write(host, read[:-1] + bytes([read[-1] ^ 0xFF]))  # a READ with a bad CRC is not a cycle
        read_for(device.master, 0.2)
        assert len(relay.read_arrivals) == 20
    finally:
        os.close(host)
        relay.stop()
