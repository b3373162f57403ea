"""DYNAMIXEL Protocol 2.0 codec (sim_backends.opencr.protocol2) and fuzzing of the simulated OpenCR."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.opencr import control_table as ct
from sim_backends.opencr import protocol2 as p2
from sim_backends.opencr.device import SimulatedOpenCR
from sim_backends.plant import ImuSample, Pose2D, WheelStates

PING_ID1 = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")


class FakePlant:
    """Minimal MecanumPlant: remembers the goals, wheels and IMU at rest."""

    def __init__(self) -> None:
        self.time = 0.0
        self.goals = np.zeros(4)
        self.torque = True

    def set_wheel_goals(self, wheel_speeds: np.ndarray) -> None:
        self.goals = np.asarray(wheel_speeds, dtype=float)

    def set_torque_enabled(self, enabled: bool) -> None:
        self.torque = enabled

    def step(self, dt: float) -> None:
        self.time += dt

    def wheel_states(self) -> WheelStates:
        return WheelStates(np.zeros(4), self.goals.copy(), np.zeros(4))

    def imu(self) -> ImuSample:
        return ImuSample(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([1.0, 0.0, 0.0, 0.0]))

    def pose(self) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- CRC
def test_crc_known_answers() -> None:
    assert p2.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value
    assert p2.crc16(b"") == 0
    assert p2.crc16(PING_ID1[:-2]) == 0x4E19


def test_ping_vector() -> None:
    assert p2.build_packet(1, p2.INST_PING) == PING_ID1


def test_crc_incremental() -> None:
    data = bytes(range(200))
    assert p2.crc16(data[100:], p2.crc16(data[:100])) == p2.crc16(data)


# --------------------------------------------------------------------------- stuffing
@pytest.mark.parametrize(
    ("raw", "stuffed"),
    [
        (b"", b""),
        (b"\xff\xff\xfd", b"\xff\xff\xfd\xfd"),
        (b"\xff\xff\xfd\xfd", b"\xff\xff\xfd\xfd\xfd"),
        (b"\xff\xff\xff\xfd\x00", b"\xff\xff\xff\xfd\xfd\x00"),
        (b"\x01\xff\xff\xfd\x02\xff\xff\xfd", b"\x01\xff\xff\xfd\xfd\x02\xff\xff\xfd\xfd"),
        (b"\xff\xfd\xff\xff", b"\xff\xfd\xff\xff"),
    ],
)
def test_stuffing_examples(raw: bytes, stuffed: bytes) -> None:
    assert p2.add_stuffing(raw) == stuffed
    assert p2.remove_stuffing(stuffed) == raw


_stuffy = st.lists(st.sampled_from([0x00, 0xFD, 0xFF, 0x01]), max_size=64).map(bytes)


@given(st.one_of(st.binary(max_size=64), _stuffy))
def test_stuffing_round_trip(raw: bytes) -> None:
    stuffed = p2.add_stuffing(raw)
    assert p2.remove_stuffing(stuffed) == raw
    assert b"\xff\xff\xfd\x00" not in stuffed
    assert len(stuffed) == len(raw) + raw.count(b"\xff\xff\xfd")


@given(st.binary(max_size=64))
def test_remove_stuffing_never_raises(data: bytes) -> None:
    p2.remove_stuffing(data)


# --------------------------------------------------------------------------- build / parse
def test_build_status_layout() -> None:
    pkt = p2.build_status(200, p2.ERR_ACCESS)
    assert pkt[:8] == bytes([0xFF, 0xFF, 0xFD, 0x00, 200, 4, 0, 0x55])
    assert pkt[8] == p2.ERR_ACCESS
    assert p2.crc16(pkt[:-2]) == struct.unpack("<H", pkt[-2:])[0]


def test_build_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        p2.build_packet(256, 1)
    with pytest.raises(ValueError):
        p2.build_packet(1, 3, bytes(2000))


@given(
    device_id=st.integers(0, 0xFD),
    instruction=st.integers(0, 0xFF),
    params=st.one_of(st.binary(max_size=300), _stuffy),
)
def test_build_parse_round_trip(device_id: int, instruction: int, params: bytes) -> None:
    pkt = p2.build_packet(device_id, instruction, params)
    events = p2.PacketParser().feed(pkt)
    assert len(events) == 1
    ev = events[0]
    assert (ev.device_id, ev.instruction, ev.params, ev.crc_ok, ev.raw) == (
        device_id,
        instruction,
        params,
        True,
        pkt,
    )


def test_parser_byte_by_byte_and_concatenated() -> None:
    pkts = [p2.build_packet(200, p2.INST_READ, b"\x0a\x00\xac\x00"), PING_ID1, p2.build_status(200, 0)]
    stream = b"".join(pkts)
    parser = p2.PacketParser()
    events = [ev for b in stream for ev in parser.feed(bytes([b]))]
    assert [ev.raw for ev in events] == pkts
    assert [ev.raw for ev in p2.PacketParser().feed(stream)] == pkts
    assert parser.garbage_bytes == 0


def test_parser_reports_bad_crc_then_resyncs() -> None:
    bad = bytearray(PING_ID1)
    bad[-1] ^= 0x01
    parser = p2.PacketParser()
    events = parser.feed(bytes(bad) + PING_ID1)
    assert [ev.crc_ok for ev in events] == [False, True]
    assert events[0].device_id == 1 and events[1].raw == PING_ID1
    assert parser.crc_errors == 1


def test_parser_rejects_oversized_length() -> None:
    parser = p2.PacketParser(max_length=1024)
    huge = b"\xff\xff\xfd\x00\x01\xff\xff"  # LEN 65535 would otherwise swallow everything
    assert [ev.raw for ev in parser.feed(huge + PING_ID1)] == [PING_ID1]
    assert parser.bad_lengths == 1 and parser.pending == 0


def test_parser_abandons_truncated_packet_on_new_header() -> None:
    parser = p2.PacketParser()
    truncated = p2.build_packet(200, p2.INST_WRITE, bytes(100))[:30]
    assert parser.feed(truncated) == []
    assert [ev.raw for ev in parser.feed(PING_ID1)] == [PING_ID1]
    assert parser.abandoned == 1


def test_parser_timeout_drops_partial_packet() -> None:
    parser = p2.PacketParser(timeout=0.05)
    # A header with a large (valid) LEN and no further bytes: without a timeout it would wait.
    assert parser.feed(b"\xff\xff\xfd\x00\x05\x00\x04\x03", now=0.0) == []
    assert parser.feed(b"", now=0.04) == [] and parser.pending == 8
    assert parser.feed(b"", now=0.1) == [] and parser.pending == 0
    assert parser.timeouts == 1
    # PING split in two with a short gap is still one packet.
    assert parser.feed(PING_ID1[:5], now=1.0) == []
    assert [ev.raw for ev in parser.feed(PING_ID1[5:], now=1.03)] == [PING_ID1]


@settings(suppress_health_check=[HealthCheck.too_slow], max_examples=300)
@given(
    st.lists(
        st.one_of(st.binary(max_size=80), st.sampled_from([b"\xff\xff\xfd\x00", b"\xff", PING_ID1])),
        max_size=8,
    )
)
def test_parser_never_raises_and_recovers(chunks: list[bytes]) -> None:
    parser = p2.PacketParser()
    for chunk in chunks:
        for ev in parser.feed(chunk, now=0.0):
            assert isinstance(ev, p2.ParseEvent)
    assert parser.pending <= 7 + parser.max_length
    # After a silence longer than the timeout the next valid packet is always found.
    target = p2.build_packet(200, p2.INST_WRITE, b"\x96\x00\x10\x00\x00\x00")
    events = parser.feed(target, now=1.0)
    assert events and events[-1].raw == target and events[-1].crc_ok


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_parser_finds_packet_right_after_garbage(garbage: bytes) -> None:
    parser = p2.PacketParser()
    parser.feed(garbage)
    events = parser.feed(PING_ID1 + PING_ID1)
    assert any(ev.raw == PING_ID1 and ev.crc_ok for ev in events)


# --------------------------------------------------------------------------- device fuzzing
def _ro_bytes(dev: SimulatedOpenCR) -> bytes:
    return bytes(b for b, ro in zip(dev.memory, dev.read_only_mask, strict=True) if ro)


def _unregistered_bytes(dev: SimulatedOpenCR) -> bytes:
    owners = {a for it in ct.ITEMS for a in range(it.address, it.address + it.size)}
    return bytes(dev.memory[a] for a in range(ct.TABLE_SIZE) if a not in owners)


@settings(suppress_health_check=[HealthCheck.too_slow], max_examples=300)
@given(st.lists(st.binary(max_size=120), max_size=6))
def test_device_fuzz_arbitrary_bytes(chunks: list[bytes]) -> None:
    dev = SimulatedOpenCR(FakePlant())
    ro, unreg = _ro_bytes(dev), _unregistered_bytes(dev)
    for i, chunk in enumerate(chunks):
        reply = dev.handle_bytes(chunk, now=0.01 * i)
        for ev in p2.PacketParser().feed(reply):
            assert ev.crc_ok and ev.device_id == ct.DEVICE_ID and ev.instruction == p2.INST_STATUS
    assert _ro_bytes(dev) == ro and _unregistered_bytes(dev) == unreg


_write_cmd = p2.build_packet(ct.DEVICE_ID, p2.INST_WRITE, b"\x96\x00" + struct.pack("<i", 37))
_write_multi = p2.build_packet(
    ct.DEVICE_ID, p2.INST_WRITE, b"\x96\x00" + struct.pack("<iii", 50, -20, 0) + b"\xff\xff\xfd\x01"
)


@pytest.mark.parametrize("packet", [_write_cmd, _write_multi], ids=["cmd_x", "cmd_xyz_stuffed"])
def test_device_every_single_byte_corruption_is_refused(packet: bytes) -> None:
    """Every position, every xor mask: answered with CRC error or ignored, memory unchanged."""
    reference = bytes(SimulatedOpenCR(FakePlant()).memory)
    for pos in range(len(packet)):
        for mask in range(1, 256):
            bad = bytearray(packet)
            bad[pos] ^= mask
            dev = SimulatedOpenCR(FakePlant())
            reply = dev.handle_bytes(bytes(bad), now=0.0)
            # Also flush the parser: a partial packet dropped by the timeout must stay unapplied.
            reply += dev.handle_bytes(b"", now=1.0)
            assert bytes(dev.memory) == reference, (pos, mask)
            assert reply in (b"", p2.build_status(ct.DEVICE_ID, p2.ERR_CRC)), (pos, mask, reply.hex())
            assert dev.packets_ok == 0 and not dev.command_log


@settings(suppress_health_check=[HealthCheck.too_slow], max_examples=300)
@given(
    packet=st.sampled_from([_write_cmd, _write_multi]),
    edits=st.lists(st.tuples(st.integers(0, 40), st.integers(1, 255)), min_size=1, max_size=4),
)
def test_device_fuzz_mutated_packets(packet: bytes, edits: list[tuple[int, int]]) -> None:
    dev = SimulatedOpenCR(FakePlant())
    ro, unreg = _ro_bytes(dev), _unregistered_bytes(dev)
    bad = bytearray(packet)
    for pos, mask in edits:
        bad[pos % len(bad)] ^= mask
    reply = dev.handle_bytes(bytes(bad), now=0.0) + dev.handle_bytes(b"", now=1.0)
    assert _ro_bytes(dev) == ro and _unregistered_bytes(dev) == unreg
    framed_ok = [ev for ev in p2.PacketParser().feed(bytes(bad)) if ev.crc_ok]
    if not framed_ok:
        # No CRC-valid packet in the bytes: nothing may have been applied.
        assert bytes(dev.memory) == bytes(SimulatedOpenCR(FakePlant()).memory)
        assert dev.packets_ok == 0 and not dev.command_log
    for ev in p2.PacketParser().feed(reply):
        assert ev.crc_ok and ev.instruction == p2.INST_STATUS
