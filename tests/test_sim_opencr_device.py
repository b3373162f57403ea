"""SimulatedOpenCR: Protocol 2.0 answers, error codes, firmware tick and the heartbeat rule."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from drivers.opencr import control_table as ct
from onboard.control.mecanum import MecanumGeometry, body_to_wheel_speeds
from sim_backends.opencr import protocol2 as p2
from sim_backends.opencr.device import HEARTBEAT_TIMEOUT_S, TICK_PERIOD_S, SimulatedOpenCR
from sim_backends.plant import ImuSample, Pose2D, WheelStates

ID = ct.DEVICE_ID


class FakePlant:
    """MecanumPlant stand-in: wheel states and IMU are whatever the test sets."""

    def __init__(self) -> None:
        self.time = 0.0
        self.goals = np.zeros(4)
        self.goal_calls = 0
        self.torque_calls: list[bool] = []
        self.position = np.zeros(4)
        self.velocity = np.zeros(4)
        self.current = np.zeros(4)
        self.gyro = np.zeros(3)
        self.accel = np.array([0.0, 0.0, 9.81])
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])

    def set_wheel_goals(self, wheel_speeds: np.ndarray) -> None:
        self.goals = np.asarray(wheel_speeds, dtype=float)
        self.goal_calls += 1

    def set_torque_enabled(self, enabled: bool) -> None:
        self.torque_calls.append(enabled)

    def step(self, dt: float) -> None:
        self.time += dt

    def wheel_states(self) -> WheelStates:
        return WheelStates(self.position.copy(), self.velocity.copy(), self.current.copy())

    def imu(self) -> ImuSample:
        return ImuSample(self.gyro.copy(), self.accel.copy(), self.quat.copy())

    def pose(self) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0)


def transact(dev: SimulatedOpenCR, packet: bytes, now: float = 0.0) -> list[tuple[int, bytes]]:
    """Send one packet; the (error, params) of every status packet the device answered."""
    events = p2.PacketParser().feed(dev.handle_bytes(packet, now))
    assert all(ev.crc_ok and ev.instruction == p2.INST_STATUS and ev.device_id == ID for ev in events)
    return [(ev.params[0], ev.params[1:]) for ev in events]


def read(addr: int, length: int, device_id: int = ID) -> bytes:
    return p2.build_packet(device_id, p2.INST_READ, struct.pack("<HH", addr, length))


def write(addr: int, data: bytes, device_id: int = ID) -> bytes:
    return p2.build_packet(device_id, p2.INST_WRITE, struct.pack("<H", addr) + data)


def write_item(name: str, value: float | int, device_id: int = ID) -> bytes:
    it = ct.item(name)
    return write(it.address, it.encode(value), device_id)


@pytest.fixture
def plant() -> FakePlant:
    return FakePlant()


@pytest.fixture
def dev(plant: FakePlant) -> SimulatedOpenCR:
    return SimulatedOpenCR(plant, MecanumGeometry())


# --------------------------------------------------------------------------- answers
def test_ping(dev: SimulatedOpenCR) -> None:
    expected = [(0, struct.pack("<HB", ct.MODEL_NUMBER, ct.FIRMWARE_VERSION))]
    assert transact(dev, p2.build_packet(ID, p2.INST_PING)) == expected
    assert transact(dev, p2.build_packet(p2.BROADCAST_ID, p2.INST_PING)) == expected
    assert transact(dev, p2.build_packet(1, p2.INST_PING)) == []  # another ID: silence
    assert dev.packets_ok == 2


def test_initial_memory(dev: SimulatedOpenCR) -> None:
    assert len(dev.memory) == ct.TABLE_SIZE
    values = {
        "model_number": 0x5000,
        "model_information": ct.MODEL_INFORMATION,
        "firmware_version": ct.FIRMWARE_VERSION,
        "id": 200,
        "baud_rate": 3,
        "motor_connect": 1,
        "motor_torque_enable": 1,
        "battery_voltage": 1200,
        "battery_percentage": 10000,
        "heartbeat": 0,
    }
    for name, value in values.items():
        assert dev.read_item(name) == value, name
    assert dev.read_item("imu_linear_acceleration_z") == pytest.approx(9.81)
    assert dev.read_item("imu_orientation_w") == 1.0
    for a in (24, 25, 51, 112, 144, 182, 183):  # unregistered bytes
        assert dev.memory[a] == 0


def test_read_tb3_block_and_table(dev: SimulatedOpenCR) -> None:
    [(err, data)] = transact(dev, read(ct.TB3_BLOCK_ADDRESS, ct.TB3_BLOCK_LENGTH))
    assert err == 0 and len(data) == 172
    assert data == bytes(dev.memory[10:182])
    [(err, data)] = transact(dev, read(0, ct.TABLE_SIZE))
    assert err == 0 and data == bytes(dev.memory)
    decoded = ct.decode_block(data, 0)
    assert decoded["model_information"] == ct.MODEL_INFORMATION and decoded["id"] == 200


def test_write_then_read_back(dev: SimulatedOpenCR) -> None:
    assert transact(dev, write_item("cmd_velocity_linear_x", -25), now=1.0) == [(0, b"")]
    assert dev.read_item("cmd_velocity_linear_x") == -25
    [(err, data)] = transact(dev, read(150, 4))
    assert err == 0 and struct.unpack("<i", data)[0] == -25
    assert dev.command_log[-1].time == 1.0
    assert dev.command_log[-1].values == {"cmd_velocity_linear_x": -25}


def test_broadcast_write_applied_silently_and_read_ignored(dev: SimulatedOpenCR) -> None:
    assert transact(dev, write_item("sound", 3, p2.BROADCAST_ID)) == []
    assert dev.read_item("sound") == 3
    assert transact(dev, read(0, 4, p2.BROADCAST_ID)) == []


def test_other_id_ignored(dev: SimulatedOpenCR) -> None:
    before = bytes(dev.memory)
    assert transact(dev, write_item("sound", 3, 1)) == []
    assert transact(dev, p2.build_packet(7, 0x77)) == []
    assert bytes(dev.memory) == before and dev.packets_ok == 0


def test_status_packets_ignored(dev: SimulatedOpenCR) -> None:
    assert transact(dev, p2.build_status(ID, 0, b"\x01\x02")) == []
    assert dev.instruction_errors == 0


def test_unregistered_bytes_accepted_and_discarded(dev: SimulatedOpenCR) -> None:
    # 50 sound (RW), 51..58 unregistered, 59 imu_re_calibration (RW).
    assert transact(dev, write(50, bytes([2, 9, 9, 9, 9, 9, 9, 9, 9, 1]))) == [(0, b"")]
    assert dev.read_item("sound") == 2 and dev.read_item("imu_re_calibration") == 1
    assert bytes(dev.memory[51:59]) == bytes(8)


def test_partial_multibyte_write(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    """A WRITE may cover part of an RW item; the tick uses the item as memory then holds it."""
    assert transact(dev, write(150, b"\x20"), now=0.0) == [(0, b"")]  # low byte only: 0x20 = 32
    assert dev.read_item("cmd_velocity_linear_x") == 32
    assert transact(dev, write(151, b"\x01"), now=0.0) == [(0, b"")]  # now 0x0120 = 288
    assert dev.read_item("cmd_velocity_linear_x") == 288
    assert transact(dev, write_item("heartbeat", 1), now=0.0) == [(0, b"")]
    dev.tick(0.02)
    raw = body_to_wheel_speeds(2.88, 0.0, 0.0, dev.geometry)
    limit = dev.geometry.max_wheel_speed
    scale = min(1.0, limit / np.max(np.abs(raw)))
    np.testing.assert_allclose(plant.goals, raw * scale)


# --------------------------------------------------------------------------- error codes
def test_instruction_error(dev: SimulatedOpenCR) -> None:
    for inst in (p2.INST_REBOOT, p2.INST_SYNC_READ, p2.INST_BULK_WRITE, 0x77):
        assert transact(dev, p2.build_packet(ID, inst, b"\x00")) == [(p2.ERR_INSTRUCTION, b"")]
    assert transact(dev, p2.build_packet(p2.BROADCAST_ID, 0x77)) == []
    assert dev.instruction_errors == 5  # the broadcast one is counted, not answered


def test_crc_error(dev: SimulatedOpenCR) -> None:
    pkt = bytearray(write_item("cmd_velocity_linear_x", 50))
    pkt[-2] ^= 0xFF
    assert transact(dev, bytes(pkt)) == [(p2.ERR_CRC, b"")]
    assert dev.read_item("cmd_velocity_linear_x") == 0 and dev.crc_errors == 1
    other = bytearray(write_item("sound", 1, device_id=5))
    other[-1] ^= 0x01
    assert transact(dev, bytes(other)) == []  # bad CRC for another ID: silence


def test_data_range_error(dev: SimulatedOpenCR) -> None:
    before = bytes(dev.memory)
    assert transact(dev, write_item("motor_torque_enable", 2)) == [(p2.ERR_DATA_RANGE, b"")]
    # The whole write is refused, including the valid cmd_velocity bytes after it.
    assert transact(dev, write(149, b"\x05" + struct.pack("<i", 10))) == [(p2.ERR_DATA_RANGE, b"")]
    assert bytes(dev.memory) == before and dev.range_errors == 2


@pytest.mark.parametrize(
    "packet",
    [
        p2.build_packet(ID, p2.INST_READ, b"\x0a\x00\xac"),  # READ params 3 bytes
        p2.build_packet(ID, p2.INST_READ, b"\x0a\x00\xac\x00\x00"),  # READ params 5 bytes
        read(0, 0),  # READ of nothing
        read(200, 33),  # READ past TABLE_SIZE
        read(0xFFFF, 0xFFFF),
        p2.build_packet(ID, p2.INST_WRITE, b"\x96\x00"),  # WRITE with no data
        p2.build_packet(ID, p2.INST_WRITE, b"\x96"),
        write(ct.TABLE_SIZE - 2, b"\x00\x00\x00"),  # WRITE past TABLE_SIZE
        write(0xFFFF, b"\x00"),
    ],
)
def test_data_length_error(dev: SimulatedOpenCR, packet: bytes) -> None:
    before = bytes(dev.memory)
    assert transact(dev, packet) == [(p2.ERR_DATA_LENGTH, b"")]
    assert bytes(dev.memory) == before


def test_read_to_last_byte_ok(dev: SimulatedOpenCR) -> None:
    [(err, data)] = transact(dev, read(ct.TABLE_SIZE - 4, 4))
    assert err == 0 and len(data) == 4


@pytest.mark.parametrize(
    ("addr", "data"),
    [
        (7, b"\x01"),  # id
        (0, b"\x00\x00"),  # model_number
        (18, b"\x00\x05"),  # device_status (R) + heartbeat (RW): whole write refused
        (140, bytes(12)),  # present_position_right .. cmd_velocity (R then RW)
        (181, b"\x00\x00\x00\x07"),  # profile_acceleration_right tail, gap, front_left current
        (60, struct.pack("<f", 1.0)),  # IMU
    ],
)
def test_access_error(dev: SimulatedOpenCR, addr: int, data: bytes) -> None:
    before = bytes(dev.memory)
    assert transact(dev, write(addr, data)) == [(p2.ERR_ACCESS, b"")]
    assert bytes(dev.memory) == before and dev.access_errors == 1 and not dev.command_log


def test_unresponsive_device_is_silent(dev: SimulatedOpenCR) -> None:
    dev.responsive = False
    assert transact(dev, p2.build_packet(ID, p2.INST_PING)) == []
    assert transact(dev, write_item("sound", 1)) == []
    assert dev.read_item("sound") == 0
    dev.responsive = True
    assert transact(dev, p2.build_packet(ID, p2.INST_PING))[0][0] == 0


def test_garbage_counted_and_packets_still_answered(dev: SimulatedOpenCR) -> None:
    junk = b"\x00\x13\xff\xfe\xfd"
    answers = transact(dev, junk + p2.build_packet(ID, p2.INST_PING) + junk)
    assert len(answers) == 1 and answers[0][0] == 0
    assert dev.garbage_bytes == 2 * len(junk)


# --------------------------------------------------------------------------- tick
def test_tick_refreshes_state_in_table_units(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    plant.velocity = np.array([2 * math.pi, -math.pi, 0.5, 0.0])  # rad/s
    plant.position = np.array([2 * math.pi, -math.pi / 2, 1e7, 0.0])  # rad (1e7 wraps int32)
    plant.current = np.array([0.25, -0.1, 0.0, 1.5])  # A
    plant.gyro = np.array([0.1, -0.2, 0.3])
    plant.accel = np.array([0.5, -0.5, 9.8])
    plant.quat = np.array([math.cos(0.25), 0.0, 0.0, math.sin(0.25)])
    dev.tick(0.0)
    dev.tick(1.2345)
    assert dev.read_item("millis") == 1234 and dev.read_item("micros") == 1234500
    assert dev.read_item("front_left_present_velocity") == round(60.0 / 0.229)
    assert dev.read_item("front_right_present_velocity") == round(-30.0 / 0.229)
    assert dev.read_item("front_left_present_position") == 4096
    assert dev.read_item("front_right_present_position") == -1024
    wrapped = ((round(1e7 * 4096 / (2 * math.pi)) + 2**31) % 2**32) - 2**31
    assert dev.read_item("rear_left_present_position") == wrapped
    assert dev.read_item("rear_right_present_current") == 1500
    assert dev.read_item("present_velocity_left") == dev.read_item("front_left_present_velocity")
    assert dev.read_item("present_position_right") == -1024
    assert dev.read_item("present_current_left") == 250
    assert dev.read_item("present_current_right") == -100
    assert dev.read_item("imu_angular_velocity_z") == pytest.approx(0.3)
    assert dev.read_item("imu_linear_acceleration_x") == pytest.approx(0.5)
    assert dev.read_item("imu_orientation_z") == pytest.approx(math.sin(0.25))


def test_tick_applies_kinematics(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    for name, value in (
        ("cmd_velocity_linear_x", 20),
        ("cmd_velocity_linear_y", -10),
        ("cmd_velocity_angular_z", 50),
    ):
        transact(dev, write_item(name, value), now=0.0)
    transact(dev, write_item("heartbeat", 1), now=0.0)
    dev.tick(0.02)
    np.testing.assert_allclose(plant.goals, body_to_wheel_speeds(0.2, -0.1, 0.5, dev.geometry))
    assert dev.goal_log[-1].reason == "command"
    assert plant.torque_calls == [True]
    transact(dev, write_item("cmd_velocity_linear_x", 1000), now=0.03)  # 10 m/s: saturates
    dev.tick(0.04)
    assert np.max(np.abs(plant.goals)) == pytest.approx(dev.geometry.max_wheel_speed)
    assert dev.goal_log[-1].reason == "saturated"


def test_torque_off_frees_wheels(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    transact(dev, write_item("cmd_velocity_linear_x", 20), now=0.0)
    transact(dev, write_item("heartbeat", 1), now=0.0)
    assert transact(dev, write_item("motor_torque_enable", 0), now=0.0) == [(0, b"")]
    dev.tick(0.02)
    assert plant.torque_calls == [False] and not plant.goals.any()
    assert dev.goal_log[-1].reason == "torque_off"
    transact(dev, write_item("motor_torque_enable", 1), now=0.03)
    dev.tick(0.04)
    assert plant.torque_calls == [False, True] and plant.goals.any()


def test_history_is_bounded(plant: FakePlant) -> None:
    dev = SimulatedOpenCR(plant, history=10)
    for i in range(25):
        dev.tick(0.02 * i)
        transact(dev, write_item("heartbeat", i % 256), now=0.02 * i)
    assert len(dev.goal_log) == 10 and len(dev.command_log) == 10


# --------------------------------------------------------------------------- heartbeat rule
def test_heartbeat_rule(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    """Goals zero within 500 ms + one 20 ms tick after the heartbeat stops changing; held at
    zero while cmd_vel writes continue; honoured again once the heartbeat changes."""
    counter = 0
    last_hb = 0.0
    t_stop, t_resume, t_end = 1.0, 2.0, 2.5
    expected = body_to_wheel_speeds(0.1, 0.05, 0.0, dev.geometry)
    for k in range(round(t_end / 0.01) + 1):
        now = k * 0.01  # host and firmware on a 10 ms grid
        beating = now < t_stop or now >= t_resume
        if beating and k % 10 == 0:  # heartbeat every 100 ms
            counter = (counter + 1) % 256
            assert transact(dev, write_item("heartbeat", counter), now) == [(0, b"")]
            last_hb = now
        if k % 2 == 1:  # cmd_vel every 20 ms, all the time
            transact(dev, write_item("cmd_velocity_linear_x", 10), now)
            transact(dev, write_item("cmd_velocity_linear_y", 5), now)
        if k % 2 == 0:
            dev.tick(now)
            stale = not beating and now - last_hb > HEARTBEAT_TIMEOUT_S
            if 0.05 < now < t_stop or now >= t_resume + 0.05:
                np.testing.assert_allclose(plant.goals, expected, err_msg=f"t={now}")
            if stale:
                assert not plant.goals.any(), f"t={now}"
                assert dev.goal_log[-1].reason == "heartbeat_stale"
                assert dev.read_item("cmd_velocity_linear_x") == 0
    stale_ticks = [g for g in dev.goal_log if g.reason == "heartbeat_stale"]
    first_zero = min(g.time for g in stale_ticks if g.time > t_stop)
    last_beat_before_stop = max(
        r.time for r in dev.command_log if "heartbeat" in r.values and r.time < t_stop
    )
    assert first_zero - last_beat_before_stop <= HEARTBEAT_TIMEOUT_S + TICK_PERIOD_S + 1e-9
    assert all(not any(g.wheel_goals) for g in stale_ticks)
    # cmd_vel writes kept arriving (and are recorded) while the goals stayed zero.
    during = [
        r for r in dev.command_log if first_zero < r.time < t_resume and "cmd_velocity_linear_x" in r.values
    ]
    assert len(during) >= 20


def test_stale_from_boot_without_heartbeat(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    dev.tick(0.0)
    transact(dev, write_item("cmd_velocity_linear_x", 10), now=0.01)
    dev.tick(0.02)
    assert plant.goals.any()  # fresh boot: not yet stale
    for k in range(2, 30):
        transact(dev, write_item("cmd_velocity_linear_x", 10), now=0.02 * k)
        dev.tick(0.02 * k)
    assert not plant.goals.any() and dev.goal_log[-1].reason == "heartbeat_stale"


def test_same_heartbeat_value_is_not_a_change(dev: SimulatedOpenCR, plant: FakePlant) -> None:
    for k in range(40):
        now = 0.02 * k
        transact(dev, write_item("heartbeat", 7), now)
        transact(dev, write_item("cmd_velocity_linear_x", 10), now)
        dev.tick(now)
    assert not plant.goals.any() and dev.heartbeat_stale(0.8)
