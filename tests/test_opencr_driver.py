"""drivers.opencr against a test-local fake OpenCR on a pty (independent CRC and packet bytes).

Backend-agnostic tests take the ``opencr_endpoint`` fixture (a serial path; add backends to
``_BACKENDS``); tests that place values in device memory or inspect what was written take
``fake_device``.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import struct
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.opencr import (
    CommError,
    DeviceError,
    IdentityError,
    OpenCRClient,
    OpenCRError,
    PortLostError,
    decode_state,
)
from drivers.opencr import control_table as ct
from drivers.opencr.bench import format_result, run_bench

ID = ct.DEVICE_ID
INST_PING, INST_READ, INST_WRITE, INST_STATUS = 0x01, 0x02, 0x03, 0x55
FAST = 0.03  # response timeout (s) for tests that expect failures


# --- independent Protocol 2.0 helpers --------------------------------------------------------
def crc16(data: bytes) -> int:
    """CRC-16 (poly 0x8005, init 0, not reflected), bit by bit."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    out = bytearray()
    for b in body:
        out.append(b)
        if out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if out[-3:] == b"\xff\xff\xfd" and body[i + 1 : i + 2] == b"\xfd":
            i += 1
        i += 1
    return bytes(out)


def packet(dev_id: int, instruction: int, params: bytes) -> bytes:
    body = stuff(bytes([instruction]) + params)
    head = b"\xff\xff\xfd\x00" + bytes([dev_id]) + (len(body) + 2).to_bytes(2, "little") + body
    return head + crc16(head).to_bytes(2, "little")


def status(error: int, params: bytes = b"", dev_id: int = ID) -> bytes:
    return packet(dev_id, INST_STATUS, bytes([error]) + params)


def test_crc_helper_matches_the_design_check_vector() -> None:
    assert packet(1, INST_PING, b"") == bytes.fromhex("FFFFFD0001030001194E")


# --- the fake device -------------------------------------------------------------------------
Responder = Callable[[int, bytes], bytes | None]


class FakeOpenCR:
    """Answers PING/READ/WRITE on a pty from a 232-byte memory; records what it received."""

    def __init__(self) -> None:
        self.memory = bytearray(ct.TABLE_SIZE)
        for name, value in (
            ("model_number", ct.MODEL_NUMBER),
            ("model_information", ct.MODEL_INFORMATION),
            ("firmware_version", ct.FIRMWARE_VERSION),
            ("id", ID),
        ):
            self.put(name, value)
        self.writes: list[tuple[int, bytes]] = []
        self.raw: list[bytes] = []
        self.silent = False
        self.error_byte = 0
        #: (instruction, correct answer) → bytes to send instead (None: send nothing).
        self.responder: Responder | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self._stop_r, self._stop_w = os.pipe()
        self._buffer = bytearray()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def put(self, name: str, value: float) -> None:
        it = ct.item(name)
        self.memory[it.address : it.address + it.size] = it.encode(value)

    def vanish(self) -> None:
        """Unplug: stop answering and close both pty ends (the host's fd gets hung up)."""
        if not self._thread.is_alive():
            return
        os.write(self._stop_w, b"x")
        self._thread.join(2.0)
        for fd in (self._master, self._slave, self._stop_r, self._stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _run(self) -> None:
        while True:
            ready, _, _ = select.select([self._master, self._stop_r], [], [], 1.0)
            if self._stop_r in ready:
                return
            if ready:
                try:
                    self._buffer += os.read(self._master, 4096)
                except OSError:
                    return
                self._parse()

    def _parse(self) -> None:
        buf = self._buffer
        while True:
            start = buf.find(b"\xff\xff\xfd\x00")
            if start < 0:
                del buf[: max(0, len(buf) - 3)]
                return
            del buf[:start]
            if len(buf) < 7:
                return
            length = int.from_bytes(buf[5:7], "little")
            if len(buf) < 7 + length:
                return
            raw = bytes(buf[: 7 + length])
            del buf[: 7 + length]
            if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "little") or raw[4] != ID:
                continue
            self.raw.append(raw)
            body = unstuff(raw[7:-2])
            self._answer(body[0], body[1:])

    def _answer(self, instruction: int, params: bytes) -> None:
        mem = self.memory
        if instruction == INST_PING:
            answer = status(self.error_byte, bytes(mem[0:2]) + bytes(mem[6:7]))
        elif instruction == INST_READ:
            address, length = struct.unpack("<HH", params[:4])
            data = bytes(mem[address : address + length]).ljust(length, b"\0")
            answer = status(self.error_byte, data)
        elif instruction == INST_WRITE:
            address, data = int.from_bytes(params[:2], "little"), params[2:]
            self.writes.append((address, data))
            mem[address : address + len(data)] = data
            answer = status(self.error_byte)
        else:
            answer = status(0x02)
        if self.responder is not None:
            answer = self.responder(instruction, answer)
        if not self.silent and answer:
            os.write(self._master, answer)


def _fake_endpoint() -> Iterator[str]:
    device = FakeOpenCR()
    try:
        yield device.path
    finally:
        device.vanish()


def _sim_endpoint() -> Iterator[str]:
    """The simulated OpenCR in this process: pybullet world, firmware and pty, in real time."""
    from sim_backends.mwor_sim import MworSimulator

    sim = MworSimulator()
    sim.start()
    runner = threading.Thread(target=sim.run, name="mwor-sim", daemon=True)
    runner.start()
    try:
        yield sim.serial_path
    finally:
        sim.stop()
        runner.join(5.0)
        sim.close()


def _wait_until_answering(path: str, timeout_s: float) -> None:
    """Ping ``path`` until the device answers, as the daemon's start does: a simulator process
    that has just written its endpoints may still be warming up its world on a loaded machine."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with OpenCRClient(path, response_timeout_s=0.2) as probe:
                probe.identify()
            return
        except OpenCRError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.1)


def _sim_process_endpoint() -> Iterator[str]:
    """The simulator as its own process, started as deployed (``jetbridge sim mwor``)."""
    from hil.engine import jetbridge_command
    from hil.process import ManagedProcess, wait_for_endpoints

    with tempfile.TemporaryDirectory() as tmp:
        endpoints = Path(tmp) / "endpoints.json"
        proc = ManagedProcess("simulator", [*jetbridge_command(), "sim", "mwor", "--endpoints", str(endpoints)],
                              Path(tmp) / "sim.log")
        try:
            path = wait_for_endpoints(endpoints, proc, 60.0)["opencr"]
            _wait_until_answering(path, 20.0)
            yield path
        finally:
            assert proc.terminate(10.0) == 0, proc.log_tail()


#: Backends for ``opencr_endpoint``: name → generator yielding a serial path of a healthy device.
_BACKENDS: dict[str, Callable[[], Iterator[str]]] = {
    "fake": _fake_endpoint, "sim": _sim_endpoint, "sim-process": _sim_process_endpoint,
}


@pytest.fixture(params=["fake", "sim", pytest.param("sim-process", marks=pytest.mark.hil)])
def opencr_endpoint(request: pytest.FixtureRequest) -> Iterator[str]:
    yield from _BACKENDS[request.param]()


@pytest.fixture
def fake_device() -> Iterator[FakeOpenCR]:
    device = FakeOpenCR()
    try:
        yield device
    finally:
        device.vanish()


@pytest.fixture
def client(fake_device: FakeOpenCR) -> Iterator[OpenCRClient]:
    with OpenCRClient(fake_device.path, response_timeout_s=FAST) as c:
        yield c


# --- backend-agnostic tests -------------------------------------------------------------------
def test_identify(opencr_endpoint: str) -> None:
    with OpenCRClient(opencr_endpoint) as client:
        identity = client.identify()
    assert identity.model_number == ct.MODEL_NUMBER
    assert identity.model_information == ct.MODEL_INFORMATION
    assert identity.firmware_version == ct.FIRMWARE_VERSION


def test_control_cycle_and_stats(opencr_endpoint: str) -> None:
    with OpenCRClient(opencr_endpoint) as client:
        client.identify()
        for _ in range(20):
            state = client.read_state()
            assert len(state.wheels) == 4
            client.set_body_velocity(0.1, 0.0, 0.0)
            client.send_heartbeat()
        client.stop()
        stats = client.stats()
    assert stats["read_state"].count == 20 and stats["read_state"].failures == 0
    assert stats["velocity"].count == 21 and stats["heartbeat"].count == 20
    assert 0 < stats["read_state"].p50_s <= stats["read_state"].p99_s
    print(f"read_state round trip p50 {stats['read_state'].p50_s * 1e3:.3f} ms")


@pytest.mark.parametrize("vx, vy, wz", [(0.25, -0.1, 0.5), (-0.01, -0.03, 0.0), (0.0, 0.0, -1.27)])
def test_velocity_command_reads_back(opencr_endpoint: str, vx: float, vy: float, wz: float) -> None:
    # (-0.01, -0.03) puts FF FF FD into the packet body: the write only lands if it was stuffed.
    with OpenCRClient(opencr_endpoint) as client:
        client.identify()
        client.send_heartbeat()
        client.set_body_velocity(vx, vy, wz)
        goal = client.read_state().cmd_velocity
        client.stop()
        stopped = client.read_state().cmd_velocity
    assert goal == pytest.approx((vx, vy, wz))
    assert stopped == pytest.approx((0.0, 0.0, 0.0))


def test_torque_and_heartbeat_read_back(opencr_endpoint: str) -> None:
    with OpenCRClient(opencr_endpoint) as client:
        client.identify()
        client.set_torque(False)
        assert client.read_state().torque_enabled is False
        client.set_torque(True)
        beat = client.send_heartbeat()
        state = client.read_state()
    assert state.torque_enabled is True and state.heartbeat == beat


# --- decoding and commands (fake device) ------------------------------------------------------
def test_read_state_decodes_si_units(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    put = fake_device.put
    put("front_left_present_velocity", 100)
    put("front_right_present_velocity", -100)
    put("front_left_present_position", 2048)
    put("rear_right_present_position", -4096)
    put("rear_left_present_current", 1500)
    put("battery_voltage", 1200)
    put("battery_percentage", 8550)
    put("millis", 123456)
    put("heartbeat", 42)
    put("motor_torque_enable", 1)
    put("cmd_velocity_linear_y", -25)
    for axis, value in zip("xyz", (0.1, -0.2, 0.3), strict=True):
        put(f"imu_angular_velocity_{axis}", value)
    for axis, value in zip("xyz", (1.5, 0.0, 9.81), strict=True):
        put(f"imu_linear_acceleration_{axis}", value)
    for axis, value in zip("wxyz", (0.5, 0.5, -0.5, 0.5), strict=True):
        put(f"imu_orientation_{axis}", value)

    before = time.monotonic()
    state = client.read_state()
    fl, fr, rl, rr = state.wheels
    assert fl.velocity == pytest.approx(2.398, abs=5e-4)
    assert fl.velocity == pytest.approx(100 * 0.229 * 2 * math.pi / 60)
    assert fr.velocity == pytest.approx(-fl.velocity)
    assert fl.position == pytest.approx(math.pi)
    assert rr.position == pytest.approx(-2 * math.pi)
    assert rl.current == pytest.approx(1.5)
    assert state.battery.voltage == pytest.approx(12.0)
    assert state.battery.percentage == pytest.approx(85.5)
    assert state.millis == 123456 and state.heartbeat == 42 and state.torque_enabled
    assert state.cmd_velocity == (0.0, -0.25, 0.0)
    assert state.imu.angular_velocity.tolist() == pytest.approx([0.1, -0.2, 0.3], rel=1e-6)
    assert state.imu.linear_acceleration.tolist() == pytest.approx([1.5, 0.0, 9.81], rel=1e-6)
    assert state.imu.orientation_wxyz.tolist() == [0.5, 0.5, -0.5, 0.5]
    assert state.imu.angular_velocity.shape == (3,) and not state.imu.angular_velocity.flags.writeable
    assert before <= state.received_at <= time.monotonic()
    # exactly one READ of the whole block
    reads = [r for r in fake_device.raw if r[7] == INST_READ]
    assert len(reads) == 1
    assert struct.unpack("<HH", reads[0][8:12]) == (ct.MWOR_BLOCK_ADDRESS, ct.MWOR_BLOCK_LENGTH)


def test_set_body_velocity_writes_24_bytes(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    assert client.set_body_velocity(0.25, -0.5, 1.0) == (0.25, -0.5, 1.0)
    assert fake_device.writes == [(150, struct.pack("<6i", 25, -50, 0, 0, 0, 100))]


def test_set_body_velocity_rejects_non_finite(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    for bad in ((math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf)):
        with pytest.raises(ValueError):
            client.set_body_velocity(*bad)
    assert fake_device.raw == [] and fake_device.writes == []


def test_set_body_velocity_clamps(fake_device: FakeOpenCR, caplog: pytest.LogCaptureFixture) -> None:
    with OpenCRClient(fake_device.path, max_linear_mps=0.5, max_angular_radps=2.0) as client:
        assert client.set_body_velocity(3.0, -1e300, 7.0) == (0.5, -0.5, 2.0)
    assert fake_device.writes == [(150, struct.pack("<6i", 50, -50, 0, 0, 0, 200))]
    assert "clamped" in caplog.text


def test_write_is_byte_stuffed(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    # -1, -3 as int32: FF FF FF FF FD FF FF FF holds FF FF FD, which must go out as FF FF FD FD.
    client.set_body_velocity(-0.01, -0.03, 0.0)
    assert b"\xff\xff\xfd\xfd" in fake_device.raw[-1][7:]
    assert fake_device.writes == [(150, struct.pack("<6i", -1, -3, 0, 0, 0, 0))]


def test_heartbeat_increments_and_wraps(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    sent = [client.send_heartbeat() for _ in range(300)]
    assert sent[:3] == [1, 2, 3] and sent[254:257] == [255, 0, 1]
    assert [d for a, d in fake_device.writes] == [bytes([v]) for v in sent]
    assert {a for a, _ in fake_device.writes} == {19}
    assert fake_device.memory[19] == sent[-1]


def test_heartbeat_service_every_100_ms(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    sent = [client.service(now) for now in (10.0, 10.05, 10.099, 10.1, 10.15, 10.2)]
    assert sent == [True, False, False, True, False, True]
    assert len(fake_device.writes) == 3
    # a 50 Hz caller with jitter still beats every 100 ms on average
    rng = random.Random(1)
    beats = sum(client.service(20.0 + 0.02 * k + rng.uniform(0, 0.004)) for k in range(250))
    assert beats == 50


def test_set_torque(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    client.set_torque(True)
    assert client.read_state().torque_enabled
    client.set_torque(False)
    assert fake_device.writes == [(149, b"\x01"), (149, b"\x00")]


def test_identity_error(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    fake_device.put("model_information", 0x4D570002)
    with pytest.raises(IdentityError, match="model_information"):
        client.identify()
    fake_device.put("model_information", ct.MODEL_INFORMATION)
    fake_device.put("model_number", 0x0406)
    with pytest.raises(IdentityError, match="model number"):
        client.identify()


# --- failures -----------------------------------------------------------------------------------
def test_silent_device_times_out_bounded(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    fake_device.silent = True
    start = time.monotonic()
    with pytest.raises(CommError) as info:
        client.read_state()
    elapsed = time.monotonic() - start
    assert info.value.is_timeout and "timeout" in str(info.value)
    assert elapsed < 0.3
    assert client.stats()["read_state"].failures == 1


def test_device_error_byte(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    fake_device.error_byte = 0x04
    with pytest.raises(DeviceError, match="data range") as info:
        client.read_state()
    assert info.value.error_number == 4 and not info.value.hardware_alert
    fake_device.error_byte = 0x87
    with pytest.raises(DeviceError, match=r"access error.*hardware alert"):
        client.set_body_velocity(0, 0, 0)
    fake_device.error_byte = 0x80  # alert only: the instruction was processed
    assert client.read_state().hardware_alert


@pytest.mark.parametrize("seed", range(8))
def test_garbage_answer_is_comm_error(fake_device: FakeOpenCR, client: OpenCRClient, seed: int) -> None:
    rng = random.Random(seed)
    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
    if seed % 2:
        junk = b"\xff\xff\xfd\x00\xc8" + junk  # a plausible header, then nonsense
    fake_device.responder = lambda _inst, _answer: junk
    for operation in (client.read_state, client.identify, client.send_heartbeat):
        with pytest.raises(CommError):
            operation()


def test_well_formed_but_short_answer_is_comm_error(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    # valid CRC, too few parameters: the SDK would index past the end or slice short
    fake_device.responder = lambda _inst, _answer: status(0, b"\x00")
    for operation in (client.read_state, client.identify):
        with pytest.raises(CommError, match="CORRUPT"):
            operation()
    fake_device.responder = lambda _inst, _answer: packet(ID, INST_STATUS, b"")  # no error byte
    with pytest.raises(CommError):
        client.identify()


def _mutations() -> st.SearchStrategy[Callable[[bytes], bytes]]:
    def apply(edits: list[tuple[int, int]], cut: int | None, prefix: bytes, suffix: bytes) -> Callable:
        def mutate(answer: bytes) -> bytes:
            data = bytearray(answer)
            for index, value in edits:
                data[index % len(data)] = value
            if cut is not None:
                data = data[: cut % (len(data) + 1)]
            return prefix + bytes(data) + suffix

        return mutate

    edits = st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=3)
    return st.builds(
        apply,
        edits,
        st.none() | st.integers(0, 10_000),
        st.binary(max_size=12) | st.just(b"\xff\xff\xfd\x00"),
        st.binary(max_size=12),
    )


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    mutate=_mutations() | st.binary(max_size=300).map(lambda b: lambda _answer: b),
    operation=st.sampled_from(["read_state", "identify"]),
)
def test_fuzz_status_parsing(
    fake_device: FakeOpenCR, client: OpenCRClient, mutate: Callable[[bytes], bytes], operation: str
) -> None:
    for i in range(ct.MWOR_BLOCK_LENGTH):
        fake_device.memory[ct.MWOR_BLOCK_ADDRESS + i] = (i * 37 + 11) & 0xFF
    expected = decode_state(bytes(fake_device.memory[ct.MWOR_BLOCK_ADDRESS :]), 0.0)
    fake_device.responder = lambda inst, answer: mutate(answer) if inst != INST_WRITE else answer
    try:
        if operation == "read_state":
            state = client.read_state()
            assert state.wheels == expected.wheels and state.millis == expected.millis
            assert state.battery == expected.battery
        else:
            assert client.identify().model_information == ct.MODEL_INFORMATION
    except OpenCRError:
        pass
    fake_device.responder = None
    assert client.read_state().millis == expected.millis  # the client still works afterwards


# --- lost port, reopen ---------------------------------------------------------------------------
def test_port_lost_then_reopen(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    client.identify()
    fake_device.vanish()
    start = time.monotonic()
    with pytest.raises(PortLostError):
        client.read_state()
    assert time.monotonic() - start < 0.5
    with pytest.raises(PortLostError):
        client.send_heartbeat()
    replacement = FakeOpenCR()
    try:
        identity = client.reopen(replacement.path)
        assert identity.model_number == ct.MODEL_NUMBER
        replacement.put("millis", 777)
        assert client.read_state().millis == 777
        assert client.port == replacement.path
    finally:
        client.close()
        replacement.vanish()


def test_reopen_gives_up_bounded(tmp_path: os.PathLike[str]) -> None:
    client = OpenCRClient(os.path.join(tmp_path, "ttyACM9"), response_timeout_s=FAST)
    start = time.monotonic()
    with pytest.raises(PortLostError, match="3 attempts"):
        client.reopen(attempts=3, backoff_s=0.01)
    assert time.monotonic() - start < 1.0
    with pytest.raises(PortLostError):
        client.open()


def test_not_open_is_an_error(fake_device: FakeOpenCR) -> None:
    with pytest.raises(OpenCRError, match="not open"):
        OpenCRClient(fake_device.path).read_state()


# --- threads and CPU ------------------------------------------------------------------------------
def test_thread_safe(fake_device: FakeOpenCR, client: OpenCRClient) -> None:
    failures: list[BaseException] = []

    def work() -> None:
        try:
            for _ in range(40):
                client.read_state()
                client.send_heartbeat()
        except BaseException as exc:  # recorded for the assertion below
            failures.append(exc)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert failures == []
    assert client.stats()["read_state"].count == 160
    assert len({d for _, d in fake_device.writes}) == 160 and client.heartbeat_value == 160


def test_waiting_does_not_spin(fake_device: FakeOpenCR) -> None:
    fake_device.silent = True
    with OpenCRClient(fake_device.path, response_timeout_s=0.5) as client:
        wall0, cpu0 = time.monotonic(), time.process_time()
        with pytest.raises(CommError):
            client.read_state()
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
    print(
        f"timed-out read: wall {wall * 1e3:.1f} ms, process CPU {cpu * 1e3:.2f} ms ({100 * cpu / wall:.2f} %)"
    )
    assert 0.45 < wall < 1.2
    assert cpu < 0.5 * wall


def test_bench_runs(fake_device: FakeOpenCR) -> None:
    result = run_bench(fake_device.path, 1.0, response_timeout_s=0.2)  # tolerant of a loaded machine
    print(format_result(result))
    assert result.errors == 0 and result.cycles > 0 and result.p50_s <= result.p99_s
    assert result.transactions["heartbeat"].count >= 9
