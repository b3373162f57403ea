"""A stock TurtleBot3-style host (the real dynamixel_sdk) against SimulatedOpenCR over a pty."""

from __future__ import annotations

import statistics
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from drivers.opencr import control_table as ct
from sim_backends.opencr.device import HEARTBEAT_TIMEOUT_S, TICK_PERIOD_S, SimulatedOpenCR
from sim_backends.plant import ImuSample, Pose2D, WheelStates
from sim_backends.transport.pty import PtySerialEndpoint

dxl = pytest.importorskip("dynamixel_sdk")

ID = ct.DEVICE_ID
#: Allowance for the ticking thread's own scheduling jitter (s) on a loaded CI machine.
JITTER_S = 0.015


class FakePlant:
    """Wheels follow their goals at once; IMU at rest."""

    def __init__(self) -> None:
        self.time = 0.0
        self.goals = np.zeros(4)
        self.position = np.zeros(4)

    def set_wheel_goals(self, wheel_speeds: np.ndarray) -> None:
        self.goals = np.asarray(wheel_speeds, dtype=float)

    def set_torque_enabled(self, enabled: bool) -> None:
        pass

    def step(self, dt: float) -> None:
        self.position = self.position + self.goals * dt
        self.time += dt

    def wheel_states(self) -> WheelStates:
        return WheelStates(self.position.copy(), self.goals.copy(), np.zeros(4))

    def imu(self) -> ImuSample:
        return ImuSample(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([1.0, 0.0, 0.0, 0.0]))

    def pose(self) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0)


class Rig:
    """Device + pty endpoint + a real-time 20 ms ticking thread."""

    def __init__(self) -> None:
        self.plant = FakePlant()
        self.device = SimulatedOpenCR(self.plant)
        self.endpoint = PtySerialEndpoint(self.device.handle_bytes, name="opencr-test")
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick_loop, daemon=True)

    def _tick_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self.endpoint.lock:
                self.plant.step(TICK_PERIOD_S)
                self.device.tick(time.monotonic())
            next_t += TICK_PERIOD_S
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self) -> None:
        self.endpoint.start()
        self._ticker.start()

    def stop(self) -> None:
        self._stop.set()
        self._ticker.join(2.0)
        self.endpoint.stop()


@pytest.fixture(autouse=True)
def _quick_gil_handoff() -> Iterator[None]:
    """dynamixel_sdk busy-polls while holding the GIL; hand it over sooner than every 5 ms so
    the endpoint thread answers within the SDK's ~34 ms timeout even on a loaded machine."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    yield
    sys.setswitchinterval(previous)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    r.start()
    yield r
    r.stop()


def open_port(path: str) -> object:
    port = dxl.PortHandler(path)
    assert port.openPort() and port.setBaudRate(ct.BAUDRATE)
    return port


def ok(result: tuple, what: str) -> None:
    comm, err = result[-2], result[-1]
    assert comm == dxl.COMM_SUCCESS and err == 0, f"{what}: comm={comm} error={err}"


def run_host(port: object, ph: object, seconds: float, heartbeat: bool, counter: int, cmd_cm_s: int) -> int:
    """TurtleBot3 host loop: block read every 50 ms, cmd_vel every 50 ms, heartbeat every 100 ms."""
    t0 = time.monotonic()
    k = 0
    while time.monotonic() < t0 + seconds:
        data, comm, err = ph.readTxRx(port, ID, ct.TB3_BLOCK_ADDRESS, ct.TB3_BLOCK_LENGTH)
        ok((comm, err), "readTxRx")
        assert len(data) == ct.TB3_BLOCK_LENGTH
        ok(ph.write4ByteTxRx(port, ID, 150, cmd_cm_s & 0xFFFFFFFF), "write cmd_velocity_linear_x")
        if heartbeat and k % 2 == 0:
            counter = (counter + 1) % 256
            ok(ph.write1ByteTxRx(port, ID, 19, counter), "write heartbeat")
        k += 1
        time.sleep(max(0.0, t0 + 0.05 * k - time.monotonic()))
    return counter


def test_turtlebot3_host_and_heartbeat_loss(rig: Rig) -> None:
    port = open_port(rig.endpoint.path)
    ph = dxl.PacketHandler(2.0)
    model, comm, err = ph.ping(port, ID)
    ok((model, comm, err), "ping")
    assert model == ct.MODEL_NUMBER

    counter = run_host(port, ph, 1.5, heartbeat=True, counter=0, cmd_cm_s=10)
    assert rig.plant.goals.any(), "commands honoured while the heartbeat beats"
    with rig.endpoint.lock:
        block = ct.decode_block(bytes(rig.device.memory[10:182]), 10)
    assert block["present_velocity_left"] != 0

    # Heartbeat lost, cmd_vel writes keep coming.
    run_host(port, ph, 0.8, heartbeat=False, counter=counter, cmd_cm_s=10)
    with rig.endpoint.lock:
        commands = list(rig.device.command_log)
        goals = list(rig.device.goal_log)
    last_beat = max(r.time for r in commands if "heartbeat" in r.values)
    after = [g for g in goals if g.time > last_beat + HEARTBEAT_TIMEOUT_S]
    assert after, "ran long enough to go stale"
    assert all(g.reason == "heartbeat_stale" and not any(g.wheel_goals) for g in after)
    first_zero = min(g.time for g in goals if g.time > last_beat and g.reason == "heartbeat_stale")
    print(f"goals zero {(first_zero - last_beat) * 1e3:.1f} ms after the last heartbeat change")
    assert first_zero - last_beat <= HEARTBEAT_TIMEOUT_S + TICK_PERIOD_S + JITTER_S, first_zero - last_beat
    assert sum(1 for r in commands if r.time > first_zero and "cmd_velocity_linear_x" in r.values) >= 5
    assert not rig.plant.goals.any()

    # Heartbeat back: commands honoured again.
    run_host(port, ph, 0.3, heartbeat=True, counter=counter, cmd_cm_s=10)
    assert rig.plant.goals.any()
    assert rig.device.crc_errors == 0 and rig.device.garbage_bytes == 0
    port.closePort()


def test_round_trip_times_and_reopen(rig: Rig) -> None:
    ph = dxl.PacketHandler(2.0)
    port = open_port(rig.endpoint.path)
    timings: dict[str, float] = {}
    for name, call in (
        ("ping", lambda: ph.ping(port, ID)),
        ("read172", lambda: ph.readTxRx(port, ID, ct.TB3_BLOCK_ADDRESS, ct.TB3_BLOCK_LENGTH)),
    ):
        samples = []
        for _ in range(200):
            t = time.perf_counter()
            result = call()
            samples.append(time.perf_counter() - t)
            ok(result, name)
        timings[name] = statistics.median(samples)
    print(
        f"median round trip: ping {timings['ping'] * 1e3:.3f} ms, read172 {timings['read172'] * 1e3:.3f} ms"
    )
    assert timings["ping"] > 0 and timings["read172"] > 0  # figures are printed, not judged
    # A host closing and reopening the port finds the device still there (no EIO on the master).
    port.closePort()
    port = open_port(rig.endpoint.path)
    ok(ph.ping(port, ID), "ping after reopen")
    port.closePort()


def test_endpoint_idle_cpu_is_zero() -> None:
    with PtySerialEndpoint(lambda data, now: b"") as endpoint:
        thread = endpoint.thread
        assert thread is not None and thread.ident is not None
        clock = time.pthread_getcpuclockid(thread.ident)
        c0, t0 = time.clock_gettime(clock), time.monotonic()
        time.sleep(0.5)
        cpu, wall = time.clock_gettime(clock) - c0, time.monotonic() - t0
    print(f"endpoint thread idle CPU: {cpu * 1e3:.3f} ms over {wall:.2f} s")
    assert cpu < 0.005
    assert not endpoint.running


def test_handler_exception_does_not_kill_endpoint() -> None:
    calls = []

    def handle(data: bytes, now: float) -> bytes:
        calls.append(data)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return data.upper()

    with PtySerialEndpoint(handle) as endpoint:
        ser = serial.Serial(endpoint.path, 1_000_000, timeout=1.0)
        ser.write(b"a")
        time.sleep(0.05)
        ser.write(b"b")
        assert ser.read(1) == b"B"
        ser.close()
        assert endpoint.handler_errors == 1 and endpoint.running
