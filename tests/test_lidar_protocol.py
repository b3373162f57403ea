"""The RPLIDAR protocol layouts by hand (Slamtec's byte layouts), and the node-stream decoder fuzzed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.lidar.errors import LidarProtocolError
from drivers.lidar.protocol import (
    Command,
    DataType,
    DeviceHealth,
    HealthStatus,
    NodeStreamDecoder,
    ResponseDescriptor,
    ScanNode,
    build_request,
    checksum,
    decode_descriptor,
    decode_health,
    decode_info,
    decode_node,
    encode_descriptor,
    encode_health,
    encode_info,
    encode_node,
    encode_nodes,
    motor_pwm_payload,
)
from drivers.lidar.scan import ScanAssembler


# --- requests ----------------------------------------------------------------------------------------
def test_plain_requests_are_sync_and_command() -> None:
    assert build_request(Command.STOP) == bytes.fromhex("A5 25")
    assert build_request(Command.RESET) == bytes.fromhex("A5 40")
    assert build_request(Command.SCAN) == bytes.fromhex("A5 20")
    assert build_request(Command.FORCE_SCAN) == bytes.fromhex("A5 21")
    assert build_request(Command.GET_INFO) == bytes.fromhex("A5 50")
    assert build_request(Command.GET_HEALTH) == bytes.fromhex("A5 52")


def test_set_motor_pwm_660_by_hand() -> None:
    # 660 = 0x0294 → payload 94 02 (u16 LE); CHK = A5 ^ F0 ^ 02 ^ 94 ^ 02:
    # A5^F0 = 55, ^02 = 57, ^94 = C3, ^02 = C1.
    assert motor_pwm_payload(660) == bytes.fromhex("94 02")
    assert build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(660)) == bytes.fromhex("A5 F0 02 94 02 C1")
    # PWM 0: A5^F0^02^00^00 = 57.
    assert build_request(Command.SET_MOTOR_PWM, motor_pwm_payload(0)) == bytes.fromhex("A5 F0 02 00 00 57")


def test_express_scan_request_by_hand() -> None:
    # A5 ^ 82 = 27, ^ 05 = 22, zeros leave it: the well-known "A5 82 05 00 00 00 00 00 22".
    assert build_request(Command.EXPRESS_SCAN, bytes(5)) == bytes.fromhex("A5 82 05 00 00 00 00 00 22")
    assert checksum(bytes.fromhex("A5 82 05 00 00 00 00 00")) == 0x22


def test_request_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match=r"0\.\.1023"):
        motor_pwm_payload(1024)
    with pytest.raises(ValueError, match="255"):
        build_request(0x90, bytes(256))
    with pytest.raises(ValueError, match="command byte"):
        build_request(0x100)


# --- descriptors -----------------------------------------------------------------------------------------
@pytest.mark.parametrize(("raw", "length", "multiple", "data_type"), [
    # GET_INFO: u32 LE 0x00000014 → length 20, mode 0 (single); type 04.
    ("A5 5A 14 00 00 00 04", 20, False, DataType.INFO),
    # GET_HEALTH: length 3, single, type 06.
    ("A5 5A 03 00 00 00 06", 3, False, DataType.HEALTH),
    # SCAN: u32 LE 0x40000005 → length 5, top bits 01 (multiple); type 81.
    ("A5 5A 05 00 00 40 81", 5, True, DataType.SCAN),
])
def test_descriptors_by_hand(raw: str, length: int, multiple: bool, data_type: int) -> None:
    data = bytes.fromhex(raw)
    assert decode_descriptor(data) == ResponseDescriptor(length, multiple, data_type)
    assert encode_descriptor(length, multiple, data_type) == data


@pytest.mark.parametrize(("raw", "message"), [
    ("A5 5A 05 00 00 40", "7 bytes"),
    ("A5 A5 05 00 00 40 81", "A5 5A"),
    ("5A A5 05 00 00 40 81", "A5 5A"),
    ("A5 5A 05 00 00 80 81", "send mode 2"),
    ("A5 5A 05 00 00 C0 81", "send mode 3"),
])
def test_bad_descriptors_are_rejected(raw: str, message: str) -> None:
    with pytest.raises(LidarProtocolError, match=message):
        decode_descriptor(bytes.fromhex(raw))


# --- GET_INFO / GET_HEALTH -------------------------------------------------------------------------------
def test_info_payload_by_hand() -> None:
    # model 0x18, firmware minor 29 (0x1D) then major 1, hardware 7, then 16 serial bytes.
    raw = bytes.fromhex("18 1D 01 07") + bytes(range(16))
    info = decode_info(raw)
    assert (info.model, info.firmware_major, info.firmware_minor, info.hardware) == (0x18, 1, 29, 7)
    assert info.firmware == "1.29"
    assert info.serial_hex == "000102030405060708090A0B0C0D0E0F"
    assert encode_info(info) == raw
    with pytest.raises(LidarProtocolError, match="20 bytes"):
        decode_info(raw[:19])


def test_health_payload_by_hand() -> None:
    assert decode_health(bytes.fromhex("00 00 00")) == DeviceHealth(HealthStatus.GOOD, 0)
    # status 2 (error), code 0x8001 as u16 LE → 01 80.
    assert decode_health(bytes.fromhex("02 01 80")) == DeviceHealth(HealthStatus.ERROR, 0x8001)
    assert encode_health(DeviceHealth(HealthStatus.WARNING, 0x1234)) == bytes.fromhex("01 34 12")
    assert not DeviceHealth(HealthStatus.ERROR, 1).ok and DeviceHealth(HealthStatus.WARNING, 1).ok
    with pytest.raises(LidarProtocolError, match="status 3"):
        decode_health(bytes.fromhex("03 00 00"))
    with pytest.raises(LidarProtocolError, match="3 bytes"):
        decode_health(bytes.fromhex("00 00"))


# --- scan nodes ------------------------------------------------------------------------------------------
#: Nodes worked by hand:
#:  * start, quality 15, 90.0° (angle_q6 5760 = 0x1680), 1000.0 mm (distance_q2 4000 = 0x0FA0):
#:    byte0 = 15<<2 | 0<<1 | 1 = 0x3D; byte1 = (5760 & 0x7F)<<1 | 1 = 0x01; byte2 = 5760>>7 = 45 = 0x2D;
#:    bytes 3–4 = A0 0F.
#:  * not a start, quality 47, 359.984375° (23039 = 0x59FF), no return:
#:    byte0 = 47<<2 | 1<<1 | 0 = 0xBE; byte1 = 0x7F<<1 | 1 = 0xFF; byte2 = 23039>>7 = 179 = 0xB3; 00 00.
#:  * not a start, quality 1, 0.015625° (1), 0.25 mm (1): 06 03 00 01 00.
HAND_NODES = [
    ("3D 01 2D A0 0F", ScanNode(True, 15, 5760, 4000), 90.0, 1000.0),
    ("BE FF B3 00 00", ScanNode(False, 47, 23039, 0), 359.984375, 0.0),
    ("06 03 00 01 00", ScanNode(False, 1, 1, 1), 0.015625, 0.25),
]


@pytest.mark.parametrize(("raw", "node", "deg", "mm"), HAND_NODES)
def test_nodes_by_hand(raw: str, node: ScanNode, deg: float, mm: float) -> None:
    data = bytes.fromhex(raw)
    assert decode_node(data) == node
    assert encode_node(node) == data
    assert node.angle_deg == deg and node.distance_mm == mm
    arrays = encode_nodes(np.array([node.start]), np.array([node.quality]), np.array([node.angle_q6]),
                          np.array([node.distance_q2]))
    assert arrays == data


@pytest.mark.parametrize(("raw", "message"), [
    ("3F 01 2D A0 0F", "S and not-S are equal"),   # S = not-S = 1
    ("3C 01 2D A0 0F", "S and not-S are equal"),   # S = not-S = 0
    ("3D 00 2D A0 0F", "check bit C is 0"),
    ("3D 01 B4 00 00", "not below 360"),           # angle_q6 = 180<<7 = 23040 = 360.0°
])
def test_bad_nodes_are_rejected(raw: str, message: str) -> None:
    with pytest.raises(LidarProtocolError, match=message):
        decode_node(bytes.fromhex(raw))


# --- the node stream -------------------------------------------------------------------------------------
def _revolutions(n_rev: int, per_rev: int, seed: int = 0) -> tuple[bytes, list[ScanNode]]:
    """A realistic stream: angles climbing by about 360/per_rev degrees, S on each wrap, random distances."""
    rng = np.random.default_rng(seed)
    n = n_rev * per_rev
    deg = (17.0 + np.arange(n) * 360.0 / per_rev + rng.normal(0, 0.1, n)) % 360.0
    angle = np.minimum(np.rint(deg * 64).astype(np.int64), 23039)
    start = np.concatenate(([False], angle[1:] < angle[:-1]))
    dist = np.where(rng.random(n) < 0.05, 0, rng.integers(600, 48000, n))
    qual = np.where(dist > 0, rng.integers(5, 48, n), 0)
    nodes = [ScanNode(bool(s), int(q), int(a), int(d)) for s, q, a, d in zip(start, qual, angle, dist, strict=True)]
    return encode_nodes(start, qual, angle, dist), nodes


def test_decoder_drops_a_bad_node_and_resyncs() -> None:
    stream, nodes = _revolutions(1, 40)
    bad = bytearray(stream)
    bad[5 * 10 + 1] &= 0xFE  # node 10: check bit cleared
    dec = NodeStreamDecoder()
    got = dec.feed(bytes(bad)).nodes()
    assert dec.bad_nodes == 1
    assert got[:10] == nodes[:10]
    assert got[-25:] == nodes[-25:]  # back in sync well before the end
    assert dec.resyncs == 1 and dec.skipped_bytes >= 1


def test_decoder_resyncs_after_inserted_bytes() -> None:
    stream, nodes = _revolutions(1, 60)
    cut = 5 * 20
    dec = NodeStreamDecoder()
    got = dec.feed(stream[:cut] + b"\x55\x01\x02" + stream[cut:]).nodes()
    assert got[:20] == nodes[:20]
    assert got[-30:] == nodes[-30:]


def test_decoder_times_come_from_stream_offsets() -> None:
    stream, _ = _revolutions(1, 4)
    dec = NodeStreamDecoder()
    first = dec.feed(stream[:7])  # one node and two bytes
    second = dec.feed(stream[7:])
    assert first.end_offset.tolist() == [5]
    assert second.end_offset.tolist() == [10, 15, 20]
    assert dec.pending == 0


def test_assembler_cuts_revolutions_at_the_start_flags() -> None:
    stream, _ = _revolutions(4, 50)
    dec = NodeStreamDecoder()
    nodes = dec.feed(stream)
    times = np.arange(len(nodes)) * 0.002  # 500 nodes/s → 10 Hz
    asm = ScanAssembler()
    scans = asm.add(nodes, times)
    # The partial revolution before the first wrap is dropped; the last one is not finished yet.
    assert [len(s) for s in scans] == [50, 50, 50]
    for s in scans:
        assert s.rate_hz == pytest.approx(10.0, rel=1e-6)
        assert np.all(np.diff(s.angles) > 0)
        assert s.t_last - s.t_first == pytest.approx(49 * 0.002)
        assert np.array_equal(np.isnan(s.ranges), s.qualities == 0)
    assert [s.index for s in scans] == [0, 1, 2]


def test_assembler_ignores_a_start_flag_without_a_wrap() -> None:
    stream, _ = _revolutions(3, 50)
    raw = bytearray(stream)
    i = 5 * 75  # a mid-revolution node: set S, clear not-S (still passes the check bits)
    raw[i] = (raw[i] & 0xFC) | 0x01
    asm = ScanAssembler()
    nodes = NodeStreamDecoder().feed(bytes(raw))
    scans = asm.add(nodes, np.arange(len(nodes)) * 0.002)
    assert asm.false_starts == 1
    assert [len(s) for s in scans] == [50, 50]


def test_bearings_are_counter_clockwise() -> None:
    # A revolution of two nodes, 0° then 90° (device angles, clockwise), both 1000 mm; the next start ends it.
    # 0°: start, quality 15 → 3D 01 00 A0 0F; 90°: not a start → 3E 01 2D A0 0F.
    stream = bytes.fromhex("3D 01 00 A0 0F  3E 01 2D A0 0F  3D 01 00 A0 0F")
    asm = ScanAssembler(min_nodes=1)
    scans = asm.add(NodeStreamDecoder().feed(stream), np.array([0.0, 0.05, 0.1]))
    assert len(scans) == 1 and len(scans[0]) == 2
    scan = scans[0]
    assert scan.rate_hz == pytest.approx(10.0)
    assert scan.bearings == pytest.approx([0.0, -np.pi / 2])
    assert scan.points() == pytest.approx(np.array([[1.0, 0.0], [0.0, -1.0]]), abs=1e-12)  # 90° cw is the right


# --- fuzzing ---------------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.integers(1, 4), st.booleans())
def test_garbage_never_raises_and_every_node_passes_the_checks(data: bytes, confirm: int, synced: bool) -> None:
    dec = NodeStreamDecoder(synced=synced, confirm=confirm)
    out = dec.feed(data)
    for node in out.nodes():
        decode_node(encode_node(node))  # every emitted node is a valid layout
    assert dec.nodes_ok * 5 + dec.skipped_bytes + dec.pending == len(data)  # every byte accounted for
    assert dec.pending < 5 * confirm


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300), st.lists(st.integers(0, 300), max_size=12), st.integers(1, 4))
def test_any_split_decodes_identically(data: bytes, cuts: list[int], confirm: int) -> None:
    stream, _ = _revolutions(2, 30)
    whole = data + stream
    ref = NodeStreamDecoder(synced=False, confirm=confirm)
    expected = ref.feed(whole)
    dec = NodeStreamDecoder(synced=False, confirm=confirm)
    pieces = []
    points = sorted({c % (len(whole) + 1) for c in cuts})
    for lo, hi in zip([0, *points], [*points, len(whole)], strict=True):
        pieces.append(dec.feed(whole[lo:hi]))
    got = [n for p in pieces for n in p.nodes()]
    assert got == expected.nodes()
    assert np.concatenate([p.end_offset for p in pieces]).tolist() == expected.end_offset.tolist()
    assert (dec.bad_nodes, dec.skipped_bytes, dec.resyncs) == (ref.bad_nodes, ref.skipped_bytes, ref.resyncs)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(min_size=1, max_size=200), st.integers(0, 59), st.integers(0, 1000))
def test_a_valid_stream_is_recovered_after_garbage(garbage: bytes, at: int, seed: int) -> None:
    stream, nodes = _revolutions(1, 100, seed)
    cut = 5 * at
    dec = NodeStreamDecoder()
    got = dec.feed(stream[:cut] + garbage + stream[cut:]).nodes()
    assert got[:at] == nodes[:at]
    assert got[-20:] == nodes[-20:]
