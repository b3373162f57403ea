"""The spherical robot's daemon and its IMU transport.

* The IMU node's DBC (``drivers/canmotor/sphere_imu.dbc``) against hand-packed vectors, its
  refusals, hypothesis fuzzing of the decoder, the receiver's counters and the tap that takes the
  IMU's frames out of the motor client's stream.
* Bits on the wire (``sim_backends.sphere_sim.can_frame_bits``).
* The reference paths and the dead reckoning.
* The daemon in lock step with the simulated robot (``LockstepSphereSimulator`` on a SimClock,
  python-can ``virtual`` bus): axes brought up, velocities streamed with the motors' signs, IDLE
  on stop, on an axis dropping out, on a silent axis and on a silent IMU; the configuration's
  refusals and exit codes.
"""

from __future__ import annotations

import math
import struct
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.clock import SimClock
from drivers.canmotor import imu
from drivers.canmotor import protocol as cansimple
from drivers.canmotor.errors import ProtocolError
from drivers.canmotor.imu import ImuReceiver, ImuStatus, ImuTap
from drivers.canmotor.protocol import AxisError, AxisState
from onboard.control.sphere_paths import make_path
from onboard.daemons import sphere
from onboard.daemons.sphere import (
    CanLinkConfig,
    ControlConfig,
    ImuConfig,
    ImuLostError,
    OdometryConfig,
    SafetyConfig,
    SphereConfig,
    SphereDaemon,
    TrajectoryConfig,
    open_client,
)
from onboard.navigation.sphere_odometry import SphereOdometry
from onboard.runtime.config import ConfigError, config_from_dict, dump_config, load_config
from onboard.runtime.loop import FixedRateLoop
from sim_backends.sphere_sim import LockstepSphereSimulator, SphereSimConfig, can_frame_bits, euler_zyx

ROOT = Path(__file__).resolve().parents[1]
VALID = int(ImuStatus.VALID)


def _msg(arbitration_id: int, data: bytes = b"", **kwargs: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kwargs)


# ------------------------------------------------------------------------------- IMU codec
def test_imu_dbc_layouts_against_hand_packed_vectors() -> None:
    assert imu.message_names() == ("Imu_Orientation", "Imu_Rates", "Fan_Tilt")
    assert [imu.frame_id(n) for n in imu.message_names()] == [0x700, 0x701, 0x702]
    assert all(imu.cycle_time_s(n) == 0.01 for n in imu.message_names())
    frame_id, data = imu.encode("Imu_Orientation", Roll=0.1, Pitch=-0.2, Yaw=math.pi, Counter=5, Status=VALID)
    assert frame_id == 0x700 and data == struct.pack("<hhhBB", 1000, -2000, 31416, 5, 1)
    frame_id, data = imu.encode("Imu_Rates", Rate_X=-1.5, Rate_Y=0.0, Rate_Z=32.767, Counter=255, Status=VALID)
    assert frame_id == 0x701 and data == struct.pack("<hhhBB", -1500, 0, 32767, 255, 1)
    frame_id, data = imu.encode("Fan_Tilt", Tilt=-0.05, Tilt_Rate=0.25, Hinge_Angle=0.0321, Counter=0, Status=3)
    assert frame_id == 0x702 and data == struct.pack("<hhhBB", -500, 250, 321, 0, 3)
    frame = imu.decode(0x701, struct.pack("<hhhBB", 1234, -4321, 7, 9, 1))
    assert frame.name == "Imu_Rates" and frame.counter == 9 and frame.status == ImuStatus.VALID and frame.usable
    assert frame.signals["Rate_X"] == pytest.approx(1.234) and frame.signals["Rate_Y"] == pytest.approx(-4.321)


def test_imu_block_moves_with_the_base_id() -> None:
    assert imu.frame_id("Fan_Tilt", base_id=0x6E0) == 0x6E2
    frame = imu.decode(0x6E0, struct.pack("<hhhBB", 0, 0, 0, 1, 1), base_id=0x6E0)
    assert frame.name == "Imu_Orientation"
    for bad in (0x701, -0x20, 0x800, True):
        with pytest.raises(ProtocolError, match="multiple of 0x20"):
            imu.check_base_id(bad)  # type: ignore[arg-type]
    assert imu.is_imu_id(0x71F) and not imu.is_imu_id(0x720) and not imu.is_imu_id(0x700, is_extended_id=True)


@pytest.mark.parametrize(
    ("frame_id", "data", "kwargs", "reason"),
    [
        (0x700, bytes(8), {"is_extended_id": True}, "extended"),
        (0x6FF, bytes(8), {}, "outside"),
        (0x703, bytes(8), {}, "no IMU message"),
        (0x700, b"", {"is_remote": True}, "RTR"),
        (0x700, bytes(7), {}, "7 data bytes"),
        (0x701, bytes(9), {}, "9 data bytes"),
        (0x700, struct.pack("<hhhBB", -32768, 0, 0, 0, 1), {}, "not available"),
        (0x700, struct.pack("<hhhBB", 0, 0, 32000, 0, 1), {}, "out of range"),
        (0x700, struct.pack("<hhhBB", 0, 16000, 0, 0, 1), {}, "Pitch"),
        (0x702, struct.pack("<hhhBB", 0, 0, 0, 0, 0x09), {}, "reserved status"),
    ],
)
def test_imu_decoder_refuses_garbage(frame_id: int, data: bytes, kwargs: dict, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        imu.decode(frame_id, data, **kwargs)


def test_imu_encoder_refuses_bad_values() -> None:
    good = {"Roll": 0.0, "Pitch": 0.0, "Yaw": 0.0, "Counter": 0, "Status": VALID}
    with pytest.raises(ProtocolError, match="missing"):
        imu.encode("Imu_Orientation", Roll=0.0)
    with pytest.raises(ProtocolError, match="unknown"):
        imu.encode("Imu_Orientation", **good, Extra=1.0)
    with pytest.raises(ProtocolError, match="finite"):
        imu.encode("Imu_Orientation", **{**good, "Yaw": math.nan})
    with pytest.raises(ProtocolError, match="cannot encode"):
        imu.encode("Imu_Orientation", **{**good, "Yaw": 4.0})
    with pytest.raises(ProtocolError, match="no IMU message"):
        imu.encode("Imu_Accel")
    with pytest.raises(ProtocolError, match="error frame"):
        imu.from_message(can.Message(arbitration_id=0x700, is_error_frame=True))
    with pytest.raises(ProtocolError, match="CAN FD"):
        imu.from_message(can.Message(arbitration_id=0x700, data=bytes(8), is_fd=True, is_extended_id=False))


@settings(max_examples=400, deadline=None)
@given(
    frame_id=st.integers(0x6F0, 0x72F),
    data=st.binary(min_size=0, max_size=9),
    remote=st.booleans(),
    extended=st.booleans(),
)
def test_fuzz_imu_decoding_refuses_or_round_trips(frame_id: int, data: bytes, remote: bool, extended: bool) -> None:
    try:
        frame = imu.decode(frame_id, data, remote, is_extended_id=extended)
    except ProtocolError:
        return
    assert not remote and not extended and len(data) == 8 and imu.is_imu_id(frame_id)
    message = imu.database().get_message_by_name(frame.name)
    for signal in message.signals:
        assert signal.minimum - 1e-9 <= frame.signals[signal.name] <= signal.maximum + 1e-9
    assert int(frame.status) & ~7 == 0
    assert imu.encode(frame.name, **frame.signals) == (frame_id, data)


_angle = st.floats(-3.14, 3.14, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(roll=_angle, pitch=st.floats(-1.57, 1.57), yaw=_angle, counter=st.integers(0, 255),
       status=st.integers(0, 7))
def test_fuzz_imu_round_trip_within_resolution(roll: float, pitch: float, yaw: float, counter: int,
                                               status: int) -> None:
    frame = imu.from_message(imu.to_message("Imu_Orientation", Roll=roll, Pitch=pitch, Yaw=yaw, Counter=counter,
                                            Status=status))
    for name, value in (("Roll", roll), ("Pitch", pitch), ("Yaw", yaw)):
        assert frame.signals[name] == pytest.approx(value, abs=0.5e-4 + 1e-12)
    assert frame.counter == counter and int(frame.status) == status


@settings(max_examples=300, deadline=None)
@given(frame_id=st.integers(0, 0x7FF), data=st.binary(max_size=8), remote=st.booleans())
def test_fuzz_receiver_never_raises_and_takes_only_its_block(frame_id: int, data: bytes, remote: bool) -> None:
    receiver = ImuReceiver(SimClock())
    msg = can.Message(arbitration_id=frame_id, data=b"" if remote else data, is_remote_frame=remote,
                      is_extended_id=False, dlc=len(data))
    assert receiver.handle(msg) == imu.is_imu_id(frame_id)


def _orientation(counter: int, yaw: float = 0.2, status: int = VALID) -> can.Message:
    return imu.to_message("Imu_Orientation", Roll=0.0, Pitch=0.01, Yaw=yaw, Counter=counter, Status=status)


def test_receiver_counts_lost_repeated_invalid_and_rejected_frames() -> None:
    clock = SimClock()
    receiver = ImuReceiver(clock)
    assert receiver.snapshot().orientation is None and receiver.snapshot().age_s(imu.ORIENTATION) == math.inf
    for counter in (254, 255, 0, 3, 3):  # wraps, then loses 1 and 2, then repeats 3
        assert receiver.handle(_orientation(counter))
        clock.advance(0.01)
    assert receiver.handle(_orientation(4, yaw=1.0, status=int(ImuStatus.VALID | ImuStatus.CALIBRATING)))
    assert receiver.handle(_msg(0x700, bytes(5)))
    assert receiver.handle(_msg(0x705, bytes(8)))
    assert not receiver.handle(_msg(0x009, bytes(8)))  # a motor controller's frame: not the IMU's
    c = receiver.counters()
    assert c.received["Imu_Orientation"] == 5 and c.lost["Imu_Orientation"] == 2
    assert c.repeated["Imu_Orientation"] == 1 and c.not_valid["Imu_Orientation"] == 1
    assert c.rejected == 2 and c.rejections == {"malformed": 1, "unknown message": 1}
    snap = receiver.snapshot()
    assert snap.orientation is not None and snap.orientation.yaw == pytest.approx(0.2)  # the calibrating one unused
    assert snap.age_s(imu.ORIENTATION) == pytest.approx(0.01)
    assert snap.fresh([imu.ORIENTATION], 0.02) and not snap.fresh([imu.ORIENTATION, imu.FAN_TILT], 1.0)


def test_tap_takes_the_imu_frames_out_and_passes_the_rest() -> None:
    channel = f"tap-{uuid.uuid4().hex}"
    other = can.Bus(interface="virtual", channel=channel)
    inner = can.Bus(interface="virtual", channel=channel)
    receiver = ImuReceiver(SimClock())
    tap = ImuTap(inner, receiver)
    try:
        heartbeat = cansimple.to_message(1, "Heartbeat", Axis_Error=0, Axis_State=1, Procedure_Result=0,
                                         Trajectory_Done_Flag=0)
        for msg in (_orientation(0), _orientation(1), heartbeat, _orientation(2), _msg(0x7FF, bytes(8))):
            other.send(msg)
        assert tap.recv(timeout=0.0).arbitration_id == heartbeat.arbitration_id
        assert tap.recv(timeout=0.0).arbitration_id == 0x7FF
        assert tap.recv(timeout=0.0) is None
        assert tap.imu_frames == 3 and receiver.counters().received["Imu_Orientation"] == 3
        tap.send(_msg(0x00D, bytes(8)))
        assert other.recv(timeout=1.0).arbitration_id == 0x00D
    finally:
        tap.shutdown()
        other.shutdown()


# ----------------------------------------------------------------------------- bits on the wire
def test_can_frame_bits() -> None:
    # id 0, no data: 34 zero bits from SOF to the CRC end (the CRC of zeros is 0), a stuff bit after
    # every 5 of them (6), then 13 bits of delimiters, ACK, EOF and IFS.
    assert can_frame_bits(_msg(0x000)) == 34 + 6 + 13
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(0, 9))
        msg = _msg(int(rng.integers(0, 0x800)), bytes(rng.integers(0, 256, n).tolist()))
        bits = can_frame_bits(msg)
        assert 47 + 8 * n <= bits <= 47 + 8 * n + (34 + 8 * n - 1) // 4
    extended = can.Message(arbitration_id=0x1ABCDEF, data=bytes(8), is_extended_id=True)
    assert 67 + 64 <= can_frame_bits(extended) <= 67 + 64 + (54 + 64 - 1) // 4


def test_euler_of_a_quaternion() -> None:
    half = math.radians(30.0) / 2.0
    assert euler_zyx(math.cos(half), 0.0, 0.0, math.sin(half)) == pytest.approx((0.0, 0.0, math.radians(30.0)))
    assert euler_zyx(math.cos(half), 0.0, math.sin(half), 0.0) == pytest.approx((0.0, math.radians(30.0), 0.0))


# ------------------------------------------------------------------------------ paths, odometry
def test_paths_and_projection() -> None:
    line = make_path(TrajectoryConfig(kind="line", start=(1.0, 2.0), direction_deg=90.0, length=3.0))
    assert line.length == pytest.approx(3.0)
    assert line.point_at(1.0) == pytest.approx((1.0, 3.0))
    s, cross = line.project(0.5, 3.5)
    assert s == pytest.approx(1.5) and cross == pytest.approx(0.5)  # left of a path heading +y is −x
    assert line.project(1.0, 1.0)[0] == pytest.approx(-1.0) and line.project(1.0, 6.0)[0] == pytest.approx(4.0)
    assert line.point_at(4.0) == pytest.approx((1.0, 6.0))
    arc = make_path(TrajectoryConfig(kind="arc", radius=2.0, sweep_deg=90.0))
    assert arc.length == pytest.approx(math.pi, rel=1e-4) and arc.point_at(arc.length) == pytest.approx((2.0, 2.0))
    assert arc.direction_at(arc.length - 1e-3) == pytest.approx(math.pi / 2.0, abs=1e-2)
    sine = make_path(TrajectoryConfig(kind="sine", length=4.0, amplitude=0.5, wavelength=4.0))
    s, _ = sine.project(1.0, 0.5, s_hint=1.0)
    assert sine.point_at(s) == pytest.approx((1.0, 0.5), abs=1e-3)
    slope = 0.5 * 2.0 * math.pi / 4.0  # |dy/dx| where the sine crosses y = 0 at x = 2
    expected = [0.1, 0.2 / math.hypot(1.0, slope)]
    assert sine.distance(np.array([1.0, 2.0]), np.array([0.6, 0.2])) == pytest.approx(expected, abs=2e-3)
    with pytest.raises(ValueError):
        TrajectoryConfig(kind="arc", sweep_deg=0.0)


def test_odometry_removes_the_pendulum_swing() -> None:
    odo = SphereOdometry((0.0, 0.0), speed_ratio=1.2202, wheel_radius=0.1, shell_radius=0.2)
    odo.update(0.0, 0.0, 0.0, 0.0)
    # the car swings forward by 0.1 rad: the wheels turn back relative to it by h/r_w·0.1 rad, the ball stays put
    back = -0.1 * 0.1639 / 0.1 / (2.0 * math.pi)
    assert odo.update(back, back, 0.0, 0.1) == pytest.approx((0.0, 0.0), abs=2e-4)
    x, y = odo.update(back + 1.0, back + 1.0, math.pi / 2.0, 0.1)  # one wheel turn heading +y (mean heading 45°)
    step = 1.2202 * 0.1 * 2.0 * math.pi
    assert (x, y) == pytest.approx((step / math.sqrt(2), step / math.sqrt(2)), abs=2e-4)


# ------------------------------------------------------------------------- configuration
def test_example_configuration_loads() -> None:
    config = load_config(ROOT / "docs" / "examples" / "sphere.toml", SphereConfig)
    assert config.can.interface == "socketcan" and config.can.nodes == (0, 1)
    assert config.drive.motor_direction == (1, -1) and config.imu.base_id == 0x700
    assert load_config_text(dump_config(config)) == config


def load_config_text(text: str) -> SphereConfig:
    import tomllib

    return config_from_dict(tomllib.loads(text), SphereConfig)


@pytest.mark.parametrize(
    ("table", "key", "value", "message"),
    [
        ("can", "nodes", [0, 0], "nodes must differ"),
        ("can", "nodes", [0, 64], "out of range"),
        ("can", "bitrate", 0, "out of range"),
        ("axes", "watchdog_timeout_s", 1.5, "out of range"),
        ("axes", "stream_period_s", 0.2, "out of range"),
        ("drive", "motor_direction", [1, 2], "motor_direction"),
        ("imu", "base_id", 0x701, "multiple of 0x20"),
        ("control", "rate_hz", 5.0, "out of range"),
        ("trajectory", "kind", "spiral", "expected one of"),
        ("trajectory", "speed", -0.1, "out of range"),
        ("combine", "combination", "fast", "expected one of"),
        ("geometry", "max_wheel_speed", 100.0, "beyond axes.vel_limit"),
        ("motion", "z_deg", [-45.0, 0.0], "3 elements"),
        ("safety", "when_don", "hold", "did you mean"),
    ],
)
def test_configuration_errors_name_the_key(table: str, key: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_dict({table: {key: value}}, SphereConfig)


def test_main_exit_codes(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[trajectory]\nkind = "spiral"\n')
    assert sphere.main(bad, log_format="text") == 2
    absent = tmp_path / "absent.toml"
    absent.write_text(f'[can]\ninterface = "slcan"\nchannel = "{tmp_path / "no-such-adapter"}"\n'
                      f'sleep_after_open = 0.0\n[output]\nhealth = "{tmp_path / "health.json"}"\n')
    assert sphere.main(absent, log_format="text") == 3
    assert '"fault"' in (tmp_path / "health.json").read_text()


# ------------------------------------------------------------------------------ lock step
@contextmanager
def lockstep(*, fan: bool = False, start: tuple[float, float] = (0.0, 0.0), heading_deg: float = 0.0,
             **changes: object) -> Iterator[tuple[SimClock, LockstepSphereSimulator, SphereDaemon]]:
    """The simulated robot and the daemon on one virtual bus, in lock step on a SimClock."""
    clock = SimClock()
    sim = LockstepSphereSimulator(clock, SphereSimConfig.for_run(fan=fan, start=start, heading_deg=heading_deg))
    base = SphereConfig(can=CanLinkConfig(interface="virtual", channel=sim.channel),
                        trajectory=TrajectoryConfig(kind="line", length=1.5), odometry=OdometryConfig(start=start))
    try:
        config = replace(base, **changes)  # type: ignore[arg-type]
        config = replace(config, can=replace(config.can, channel=sim.channel))
        client, receiver = open_client(config, clock, background=False)
    except BaseException:
        sim.close()
        raise
    daemon = SphereDaemon(config, client, receiver, clock)
    try:
        yield clock, sim, daemon
    finally:
        daemon.shutdown()
        sim.close()


def _run(daemon: SphereDaemon, clock: SimClock, seconds: float) -> FixedRateLoop:
    """The control loop as the lifecycle runs it, for ``seconds`` of sim time (the caller owns it)."""
    loop = FixedRateLoop(daemon.config.control.rate_hz, clock, daemon.control_step)
    daemon.loop = loop
    loop.run(seconds)
    return loop


def _inputs(sim: LockstepSphereSimulator, node: int) -> list[float]:
    return [float(c.signals["Input_Vel"]) for c in sim.controllers[node].command_log if c.name == "Set_Input_Vel"]


def test_brings_up_streams_and_idles_on_stop() -> None:
    with lockstep(heading_deg=5.0) as (clock, sim, daemon):
        daemon.start()
        assert all(sim.controllers[n].axis_state == AxisState.CLOSED_LOOP_CONTROL for n in (0, 1))
        _run(daemon, clock, 9.0)
        assert daemon.fault is None and daemon.phase == "done, holding"
        left, right = _inputs(sim, 0), _inputs(sim, 1)
        assert max(left) > 0.3 and min(right) < -0.3  # forward: the mirrored right motor turns backward
        assert len(left) >= 800  # the 100 Hz stream
        x, y = sim.trace[-1][1:3]
        assert x == pytest.approx(1.5, abs=0.05) and abs(y) < 0.02  # on the line despite the 5° start
        assert math.hypot(daemon.odometry.x - x, daemon.odometry.y - y) < 0.02
        assert sim.monitor.summary()["frames_per_s"] > 500
        daemon.shutdown()
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
        assert not sim.controllers[0].active_errors


def test_without_the_motion_controller_the_heading_offset_drifts() -> None:
    with lockstep(heading_deg=5.0, control=ControlConfig(motion=False)) as (clock, sim, daemon):
        daemon.start()
        _run(daemon, clock, 9.0)
        assert sim.trace[-1][2] == pytest.approx(1.5 * math.tan(math.radians(5.0)), rel=0.25)


def test_done_with_exit_idles_the_axes() -> None:
    with lockstep(safety=SafetyConfig(when_done="exit")) as (clock, sim, daemon):
        daemon.start()
        loop = _run(daemon, clock, 20.0)
        assert daemon.phase == "done, axes idle" and loop.stats.ticks < 1500
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))


def test_axis_dropping_out_idles_both() -> None:
    with lockstep(trajectory=TrajectoryConfig(kind="line", length=5.0)) as (clock, sim, daemon):
        daemon.start()
        _run(daemon, clock, 3.0)
        other = can.Bus(interface="virtual", channel=sim.channel)
        try:
            other.send(cansimple.to_message(1, "Estop"))  # node 1 disarms by itself (ESTOP_REQUESTED)
            assert not _run(daemon, clock, 1.0).running
        finally:
            other.shutdown()
        assert daemon.fault is not None and "node 1" in daemon.fault and "CLOSED_LOOP_CONTROL" in daemon.fault
        assert daemon.phase == "fault: axes idle"
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
        assert sim.controllers[1].active_errors & AxisError.ESTOP_REQUESTED
        assert not sim.controllers[0].active_errors  # node 0 was brought to IDLE, not disarmed by its watchdog


def test_silent_axis_idles_both() -> None:
    with lockstep(trajectory=TrajectoryConfig(kind="line", length=5.0)) as (clock, sim, daemon):
        daemon.start()
        _run(daemon, clock, 3.0)
        other = can.Bus(interface="virtual", channel=sim.channel)
        try:
            other.send(cansimple.to_message(0, "Reboot", Action=0))  # node 0 goes silent for 0.5 s
            t0 = clock.now()
            _run(daemon, clock, 2.0)
        finally:
            other.shutdown()
        assert daemon.fault is not None and "node 0" in daemon.fault
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
        events = [e for e in sim.axis_events if e["node"] == 1 and e["axis_state"] == int(AxisState.IDLE)]
        assert events and events[-1]["axis_error"] == 0  # node 1 idled by the daemon
        assert clock.now() - t0 < 2.05


def test_silent_imu_idles_both(monkeypatch: pytest.MonkeyPatch) -> None:
    with lockstep(trajectory=TrajectoryConfig(kind="line", length=5.0)) as (clock, sim, daemon):
        daemon.start()
        _run(daemon, clock, 3.0)
        monkeypatch.setattr(sim, "_publish_imu", lambda t: None)
        t0 = clock.now()
        _run(daemon, clock, 1.0)
        assert daemon.fault is not None and daemon.fault.startswith("IMU silent")
        assert all(sim.controllers[n].axis_state == AxisState.IDLE for n in (0, 1))
        idle_at = min(e["t"] for e in sim.axis_events if e["axis_state"] == int(AxisState.IDLE))
        assert idle_at - sim.wall_of(t0) < daemon.config.imu.max_age_s + 0.05


def test_imu_age_limit_is_missed_periods_plus_transport() -> None:
    imu = ImuConfig()
    assert imu.max_age_s == pytest.approx(8 / 100.0 + 0.07)
    assert ImuConfig(timeout_s=0.2).max_age_s == 0.2
    assert ImuConfig(rate_hz=200.0, missed_periods=4.0, transport_allowance_s=0.0).max_age_s == pytest.approx(0.02)


def test_frozen_imu_idles_both() -> None:
    """The IMU keeps sending (fresh frames, counters advancing) but repeats one reading: after
    ``frozen_after_s`` the daemon declares the IMU frozen and idles both axes."""
    with lockstep(trajectory=TrajectoryConfig(kind="line", length=5.0)) as (clock, sim, daemon):
        daemon.start()
        _run(daemon, clock, 3.0)
        assert daemon.fault is None  # the gyroscope's noise: a live IMU never counts as frozen
        sim.imu.stuck = True
        t0 = clock.now()
        _run(daemon, clock, 1.0)
        assert daemon.fault is not None and daemon.fault.startswith("IMU frozen"), daemon.fault
        idle_at = min(e["t"] for e in sim.axis_events if e["axis_state"] == int(AxisState.IDLE))
        frozen_after = daemon.config.imu.frozen_after_s
        assert frozen_after is not None
        assert idle_at - sim.wall_of(t0) < frozen_after + 0.05


def test_resting_imu_with_noise_is_not_frozen() -> None:
    """Holding the start for 2 s (orientation constant): the rates' noise keeps the IMU alive."""
    with lockstep(control=ControlConfig(start_delay_s=2.0)) as (clock, _sim, daemon):
        daemon.start()
        _run(daemon, clock, 2.0)
        assert daemon.fault is None


def test_absent_imu_and_absent_nodes_are_clear_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with lockstep(imu=ImuConfig(startup_timeout_s=0.3)) as (_clock, sim, daemon):
        monkeypatch.setattr(sim, "_publish_imu", lambda t: None)
        with pytest.raises(ImuLostError, match="no usable IMU reading"):
            daemon.start()
    fast = replace(sphere.AxesConfig(), heartbeat_wait_s=0.3)
    with lockstep(axes=fast, can=CanLinkConfig(interface="virtual", nodes=(2, 3))) as (_clock, sim, daemon):
        from drivers.canmotor.client import NodeNotFoundError

        with pytest.raises(NodeNotFoundError, match="node 2 not on the bus"):
            daemon.start()


def test_balance_needs_the_fan_tilt(monkeypatch: pytest.MonkeyPatch) -> None:
    without_fan = lockstep(fan=False, control=ControlConfig(balance=True), imu=ImuConfig(startup_timeout_s=0.3))
    with without_fan as (_clock, _sim, daemon), pytest.raises(ImuLostError, match="Fan_Tilt"):
        daemon.start()
    with lockstep(fan=True, control=ControlConfig(balance=True),
                  trajectory=TrajectoryConfig(kind="sine", length=2.0, amplitude=0.3)) as (clock, _sim, daemon):
        daemon.start()
        _run(daemon, clock, 4.0)
        assert daemon.fault is None and daemon.last_command is not None
        assert daemon.last_command.e_phi_deg is not None


def test_a_held_shell_stays_put_while_the_wheels_turn() -> None:
    """body_stuck: the shell's centre held by a constraint; the wheels turn (the torque-limited motors
    swing the car up inside the held shell), the encoders count."""
    from sim_backends.sphere_world import SphereWorld, SphereWorldConfig

    with SphereWorld(SphereWorldConfig()) as world:
        world.set_wheel_speeds(1.0, 1.0)
        world.step(1.0)
        world.hold_shell(True)
        assert world.shell_held
        held = world.pose()
        turns = world.wheel_state("left").position
        world.step(2.0)
        assert math.hypot(world.pose().x - held.x, world.pose().y - held.y) < 0.01
        assert world.wheel_state("left").position - turns > 0.05  # the wheels turn, swinging the car up
        assert abs(world.ball_state().car_pitch) > 0.2
        world.hold_shell(False)
        world.step(1.0)
        assert world.pose().x - held.x > 0.1  # released: it rolls again


def test_the_simulator_records_the_scenario_start(tmp_path: Path) -> None:
    from onboard.runtime.telemetry import read_telemetry

    clock = SimClock()
    sim = LockstepSphereSimulator(clock, SphereSimConfig.for_run(), record=tmp_path / "sim.mcap")
    try:
        clock.advance(0.1)
        sim.faults.start_at(clock.now())
        clock.advance(0.1)
    finally:
        sim.close()
    starts = [r.payload for r in read_telemetry(tmp_path / "sim.mcap") if r.topic == "/sim/scenario"]
    assert len(starts) == 1 and starts[0]["t_wall"] == pytest.approx(sim.wall_of(0.1))


def test_the_receiver_measures_how_long_readings_repeat() -> None:
    clock = SimClock()
    receiver = ImuReceiver(clock)

    def rates(x: float, counter: int) -> None:
        receiver.handle(imu.to_message(imu.RATES, Counter=counter % 256, Status=VALID, Rate_X=x, Rate_Y=0.0,
                                       Rate_Z=0.0))
        clock.advance(0.01)

    rates(0.001, 0)
    for k in range(1, 31):  # the same values, fresh frames (the counter advances)
        rates(0.002, k)
    assert receiver.snapshot().unchanged_s(imu.RATES) == pytest.approx(0.29, abs=1e-6)
    assert receiver.snapshot().unchanged_s(imu.ORIENTATION) == 0.0  # none received
    rates(0.003, 31)
    assert receiver.snapshot().unchanged_s(imu.RATES) == 0.0
