"""Telemetry in Foxglove's well-known schemas: the builders' known answers, every message valid
against its schema, an MCAP read back with Foxglove's schema names, the daemons' wiring."""

from __future__ import annotations

import base64
import inspect
import json
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from onboard.runtime import foxglove
from onboard.runtime.daemon import OutputConfig
from onboard.runtime.telemetry import TelemetryWriter, read_telemetry

T0 = 1_700_000_000.25  # a UNIX time (s)

# ------------------------------------------------------------------------------------------- validation


def _check(value: Any, schema: dict[str, Any], where: str = "$") -> list[str]:
    """Problems of ``value`` against the jsonschema subset Foxglove's schemas use (type, properties,
    required, items, minimum, maximum, oneOf of const, contentEncoding base64); no extra keys."""
    problems: list[str] = []
    if "oneOf" in schema:
        hits = [alt for alt in schema["oneOf"] if alt.get("const") == value and type(value) is type(alt["const"])]
        return [] if len(hits) == 1 else [f"{where}: {value!r} matches {len(hits)} of oneOf"]
    kind = schema.get("type")
    types = {"object": dict, "array": list, "string": str, "boolean": bool}
    if kind in ("number", "integer"):
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if kind == "integer":
            ok = ok and isinstance(value, int)
        if not ok:
            return [f"{where}: {value!r} is not a finite {kind}"]
        if "minimum" in schema and value < schema["minimum"]:
            problems.append(f"{where}: {value} < {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            problems.append(f"{where}: {value} > {schema['maximum']}")
        return problems
    if kind in types and not isinstance(value, types[kind]):
        return [f"{where}: expected {kind}, got {type(value).__name__}"]
    if kind == "string" and schema.get("contentEncoding") == "base64":
        try:
            base64.b64decode(value, validate=True)
        except ValueError:
            problems.append(f"{where}: not base64")
    if kind == "object":
        props = schema.get("properties", {})
        problems += [f"{where}: missing {k!r}" for k in schema.get("required", []) if k not in value]
        problems += [f"{where}: unexpected {k!r}" for k in value if k not in props]
        for k, sub in props.items():
            if k in value:
                problems += _check(value[k], sub, f"{where}.{k}")
    if kind == "array":
        for i, item in enumerate(value):
            problems += _check(item, schema.get("items", {}), f"{where}[{i}]")
    return problems


def _validate(message: Any, schema: dict[str, Any]) -> None:
    problems = _check(message, schema)
    assert not problems, problems
    try:
        import jsonschema
    except ImportError:
        return
    jsonschema.validate(message, schema)


def _messages() -> dict[str, dict[str, Any]]:
    """One message of each schema, from hand-made inputs."""
    rng = np.random.default_rng(3)
    image = np.full((4, 5), 254, np.uint8)
    image[0, :] = 0
    image[3, 4] = foxglove.MAP_UNKNOWN
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return {
        "foxglove.PoseInFrame": foxglove.pose_in_frame(T0, "world", 1.0, -2.0, yaw=0.5),
        "foxglove.FrameTransforms": foxglove.frame_transforms([
            foxglove.frame_transform(T0, "world", "base_link", 1.0, 2.0, yaw=0.1),
            foxglove.frame_transform(T0, "world", "ned", rotation=foxglove.NED_IN_WORLD)]),
        "foxglove.LaserScan": foxglove.laser_scan(T0, "laser", np.linspace(-3.0, 3.0, 50), rng.uniform(0.2, 5, 50),
                                                  rng.integers(0, 63, 50)),
        "foxglove.Grid": foxglove.grid_from_map_image(T0, "world", image, (-1.0, 0.5), 0.05),
        "foxglove.CompressedImage": foxglove.jpeg_image(T0, "camera", rgb),
    }


# ------------------------------------------------------------------------------------------- builders


def test_timestamps_and_quaternions_have_known_values() -> None:
    assert foxglove.timestamp(1.5) == {"sec": 1, "nsec": 500_000_000}
    assert foxglove.timestamp(T0) == {"sec": 1_700_000_000, "nsec": 250_000_000}
    assert foxglove.timestamp(12.000000001) == {"sec": 12, "nsec": 1}
    assert foxglove.timestamp(3.9999999999) == {"sec": 4, "nsec": 0}
    with pytest.raises(ValueError, match="non-negative"):
        foxglove.timestamp(-1.0)
    q = foxglove.quaternion(yaw=math.pi / 2)
    assert q == pytest.approx({"x": 0.0, "y": 0.0, "z": math.sqrt(0.5), "w": math.sqrt(0.5)})
    # roll, pitch, yaw compose as R = Rz(yaw) Ry(pitch) Rx(roll): compare the rotated axes
    roll, pitch, yaw = 0.3, -0.4, 2.0
    q = foxglove.quaternion(roll, pitch, yaw)
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    from_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                       [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                       [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    assert np.allclose(from_q, rz @ ry @ rx)
    # NED in the z-up world: north is world +y, east world +x, down world -z
    n = foxglove.NED_IN_WORLD
    x, y, z, w = n["x"], n["y"], n["z"], n["w"]
    r_ned = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(r_ned @ [1, 0, 0], [0, 1, 0]) and np.allclose(r_ned @ [0, 0, 1], [0, 0, -1])


def test_pose_and_transform_messages() -> None:
    msg = foxglove.pose_in_frame(T0, "world", 1.0, -2.0, 0.5, yaw=math.pi)
    assert msg["timestamp"] == {"sec": 1_700_000_000, "nsec": 250_000_000}
    assert msg["frame_id"] == "world"
    assert msg["pose"]["position"] == {"x": 1.0, "y": -2.0, "z": 0.5}
    assert msg["pose"]["orientation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}, abs=1e-12)
    tf = foxglove.frame_transform(T0, "base_link", "laser", 0.1, 0.0, 0.2, yaw=-math.pi / 2)
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("base_link", "laser")
    assert tf["translation"] == {"x": 0.1, "y": 0.0, "z": 0.2}
    assert tf["rotation"]["z"] == pytest.approx(-math.sqrt(0.5))
    assert foxglove.frame_transforms([tf]) == {"transforms": [tf]}


def test_laser_scan_puts_each_return_in_its_sector_nearest_first() -> None:
    bearings = [0.0, 0.01, math.pi / 2, -math.pi / 2, math.pi, 0.02]
    ranges = [2.0, 1.23456, 3.0, float("nan"), 4.0, 0.0]  # NaN and 0: no return
    qualities = [10, 20, 30, 40, 50, 60]
    msg = foxglove.laser_scan(T0, "laser", bearings, ranges, qualities, bins=4)
    # sectors centred on -π, -π/2, 0, π/2: π joins -π, the two returns near 0 keep the nearer
    assert msg["start_angle"] == pytest.approx(-math.pi) and msg["end_angle"] == pytest.approx(math.pi / 2)
    assert msg["ranges"] == [4.0, 0.0, 1.235, 3.0]
    assert msg["intensities"] == [50.0, 0.0, 20.0, 30.0]
    assert msg["frame_id"] == "laser" and msg["pose"]["position"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    full = foxglove.laser_scan(T0, "laser", [], [], [])
    assert len(full["ranges"]) == 360 and not any(full["ranges"])
    with pytest.raises(ValueError, match="differ in length"):
        foxglove.laser_scan(T0, "laser", [0.0], [1.0, 2.0], [1])


def test_grid_of_a_map_image_is_rgba_from_the_lower_left_corner() -> None:
    image = np.array([[0, 254, 205],
                      [254, 0, 254]], np.uint8)  # row 0 = top (map_server)
    msg = foxglove.grid_from_map_image(T0, "world", image, (-1.0, 2.0), 0.05)
    assert msg["column_count"] == 3 and msg["cell_stride"] == 4 and msg["row_stride"] == 12
    assert msg["cell_size"] == {"x": 0.05, "y": 0.05}
    assert msg["pose"]["position"] == {"x": -1.0, "y": 2.0, "z": 0.0}
    assert [(f["name"], f["offset"], f["type"]) for f in msg["fields"]] == \
        [("red", 0, 1), ("green", 1, 1), ("blue", 2, 1), ("alpha", 3, 1)]
    cells = np.frombuffer(base64.b64decode(msg["data"]), np.uint8).reshape(2, 3, 4)
    assert cells[0].tolist() == [[254, 254, 254, 255], [0, 0, 0, 255], [254, 254, 254, 255]]  # the bottom row
    assert cells[1].tolist() == [[0, 0, 0, 255], [254, 254, 254, 255], [128, 128, 128, 0]]  # unknown: clear
    with pytest.raises(ValueError, match="2-D uint8"):
        foxglove.grid_from_map_image(T0, "world", image.astype(float), (0, 0), 0.05)


def test_jpeg_image_is_scaled_down_and_decodes_to_the_frame() -> None:
    yy, xx = np.mgrid[0:240, 0:1280]
    rgb = np.stack([(xx // 5) % 256, (yy * 2) % 256, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    msg = foxglove.jpeg_image(T0, "camera", rgb, quality=90, max_width=640)
    assert msg["format"] == "jpeg" and msg["frame_id"] == "camera"
    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB)
    assert decoded.shape == (120, 640, 3)
    expected = cv2.resize(rgb, (640, 120), interpolation=cv2.INTER_AREA)
    assert np.abs(decoded.astype(int) - expected).mean() < 4.0
    raw = foxglove.compressed_image(T0, "camera", b"\x89PNG", "png")
    assert base64.b64decode(raw["data"]) == b"\x89PNG" and raw["format"] == "png"
    with pytest.raises(ValueError, match="format"):
        foxglove.compressed_image(T0, "camera", b"", "bmp")


def test_rate_gate_lets_the_configured_rate_through() -> None:
    gate = foxglove.RateGate(20.0)
    ticks = [k * 0.01 for k in range(200)]  # a 100 Hz loop for 2 s
    due = [t for t in ticks if gate.due(t)]
    assert len(due) == 40 and np.allclose(np.diff(due), 0.05)
    late = foxglove.RateGate(10.0)
    assert late.due(0.0) and late.due(0.35) and not late.due(0.36) and late.due(0.45)  # no burst after a gap
    with pytest.raises(ValueError):
        foxglove.RateGate(0.0)


def test_every_message_validates_against_its_schema() -> None:
    messages = _messages()
    assert set(messages) == set(foxglove.SCHEMAS)
    for name, message in messages.items():
        schema = foxglove.SCHEMAS[name]
        assert schema["title"] == name and schema["required"] == list(schema["properties"])
        _validate(json.loads(json.dumps(message)), schema)
    # the check can fail: a missing field, a wrong type, a negative time
    broken = json.loads(json.dumps(messages["foxglove.PoseInFrame"]))
    del broken["pose"]["orientation"]["w"]
    assert _check(broken, foxglove.SCHEMAS["foxglove.PoseInFrame"]) == ["$.pose.orientation: missing 'w'"]
    scan = dict(messages["foxglove.LaserScan"], ranges=["1.0"])
    assert _check(scan, foxglove.SCHEMAS["foxglove.LaserScan"])
    grid = dict(messages["foxglove.Grid"], timestamp={"sec": -1, "nsec": 0})
    assert _check(grid, foxglove.SCHEMAS["foxglove.Grid"])


def test_an_mcap_holds_foxglove_channels_whose_messages_decode(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    messages = _messages()
    topics = {"foxglove.PoseInFrame": "/mwor/pose", "foxglove.FrameTransforms": "/tf",
              "foxglove.LaserScan": "/mwor/scan", "foxglove.Grid": "/mwor/grid",
              "foxglove.CompressedImage": "/lanes/image"}
    with TelemetryWriter(path) as writer:
        writer.log("/mwor/state", {"pose": [1.0, 2.0, 0.0]}, t=T0)
        for name, message in messages.items():
            foxglove.publish(writer, topics[name], name, message, T0 + 0.1)
        foxglove.publish(writer, "/mwor/pose", "foxglove.PoseInFrame", messages["foxglove.PoseInFrame"], T0 + 0.2)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert names == {"/mwor/state": "mwor.state", **{t: n for n, t in topics.items()}}
        count: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            decoded = json.loads(message.data)
            if schema.name.startswith("foxglove."):
                _validate(decoded, json.loads(schema.data))
                assert decoded == messages[schema.name]
                assert message.log_time in (round((T0 + 0.1) * 1e9), round((T0 + 0.2) * 1e9))
            count[channel.topic] = count.get(channel.topic, 0) + 1
    assert count == {"/mwor/state": 1, "/mwor/pose": 2, "/tf": 1, "/mwor/scan": 1, "/mwor/grid": 1,
                     "/lanes/image": 1}
    # the project's own reader sees them too (JSON channels)
    assert sum(1 for r in read_telemetry(path) if r.topic == "/mwor/pose") == 2


def test_pose_publisher_writes_pose_and_tf_at_its_rate(tmp_path: Path) -> None:
    path = tmp_path / "pose.mcap"
    with TelemetryWriter(path) as writer:
        publisher = foxglove.PosePublisher(writer, "/quad/pose", 10.0, frame_id="ned",
                                           static=[("world", "ned", (0.0, 0.0, 0.0), foxglove.NED_IN_WORLD)])
        for k in range(100):  # 1 s of a 100 Hz loop
            publisher.update(k * 0.01, T0 + k * 0.01, 1.0, 2.0, -3.0, yaw=0.25)
    recs = list(read_telemetry(path))
    poses = [r for r in recs if r.topic == "/quad/pose"]
    tfs = [r for r in recs if r.topic == "/tf"]
    assert len(poses) == len(tfs) == 10 == publisher.published
    assert poses[3].payload["frame_id"] == "ned" and poses[3].payload["pose"]["position"] == \
        {"x": 1.0, "y": 2.0, "z": -3.0}
    chain = [(t["parent_frame_id"], t["child_frame_id"]) for t in tfs[0].payload["transforms"]]
    assert chain == [("ned", "base_link"), ("world", "ned")]
    assert tfs[0].payload["transforms"][0]["rotation"] == poses[0].payload["pose"]["orientation"]


# ------------------------------------------------------------------------------------------- the SDK


def _signature_fields(cls: type) -> set[str]:
    """The keyword fields of an SDK message class (its constructor's parameters)."""
    return set(inspect.signature(cls).parameters)


def test_field_names_match_the_foxglove_sdk() -> None:
    messages = pytest.importorskip("foxglove.messages", reason="foxglove-sdk is not installed")

    def walk(schema: dict[str, Any], where: str) -> int:
        title = schema.get("title", "")
        checked = 0
        if schema.get("type") == "object":
            cls_name = "Timestamp" if title == "time" else title.removeprefix("foxglove.")
            cls = getattr(messages, cls_name)
            assert _signature_fields(cls) == set(schema["properties"]), (where, cls_name)
            checked += 1
            for key, sub in schema["properties"].items():
                checked += walk(sub, f"{where}.{key}")
        elif schema.get("type") == "array":
            checked += walk(schema["items"], f"{where}[]")
        return checked

    total = sum(walk(schema, name) for name, schema in foxglove.SCHEMAS.items())
    assert total >= 20  # every record type of the five schemas, nested ones included


# ------------------------------------------------------------------------------------------- the daemons


@pytest.fixture
def mwor_lockstep() -> Iterator[Any]:
    from core.clock import SimClock
    from sim_backends.mwor_sim import LockstepMworSimulator

    clock = SimClock()
    sim = LockstepMworSimulator(clock).start()
    try:
        yield clock, sim
    finally:
        sim.close()


def _run_mwor(clock: Any, sim: Any, path: Path, output: OutputConfig, seconds: float) -> None:
    from drivers.opencr import OpenCRClient
    from onboard.daemons.mwor import MworConfig, MworDaemon, OpenCRLinkConfig, TrajectoryConfig
    from onboard.runtime.loop import FixedRateLoop

    config = MworConfig(opencr=OpenCRLinkConfig(port=sim.serial_path), output=output,
                        trajectory=TrajectoryConfig(kind="line", duration=seconds, start_delay_s=0.2))
    daemon = MworDaemon(config, client=OpenCRClient(sim.serial_path, clock=clock.now), clock=clock)
    daemon.telemetry = TelemetryWriter(path, clock=clock)
    daemon.on_configure()
    daemon.on_activate()
    FixedRateLoop(daemon.loop_rate_hz(), clock, daemon.step).run(duration=seconds)
    daemon.on_deactivate()
    daemon.on_finalize()
    daemon.telemetry.close()


def test_mwor_daemon_publishes_its_pose_and_tf_at_the_configured_rate(mwor_lockstep, tmp_path: Path) -> None:
    clock, sim = mwor_lockstep
    _run_mwor(clock, sim, tmp_path / "fox.mcap", OutputConfig(foxglove_pose_hz=10.0), 2.0)
    recs = list(read_telemetry(tmp_path / "fox.mcap"))
    states = {round(r.t, 6): r.payload["pose"] for r in recs if r.topic == "/mwor/state"}
    poses = [r for r in recs if r.topic == "/mwor/pose"]
    assert 19 <= len(poses) <= 21 and len(states) >= 95  # 10 Hz of a 50 Hz loop, for 2 s
    assert sum(r.topic == "/tf" for r in recs) == len(poses)
    for r in poses:  # each pose is the daemon's estimate of that tick
        x, y, theta = states[round(r.t, 6)]
        p = r.payload["pose"]
        assert (p["position"]["x"], p["position"]["y"]) == pytest.approx((x, y), abs=1e-6)
        assert 2.0 * math.atan2(p["orientation"]["z"], p["orientation"]["w"]) == pytest.approx(theta, abs=1e-8)
    assert max(r.payload["pose"]["position"]["x"] for r in poses) > 0.05  # the robot moved
    with open(tmp_path / "fox.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {summary.schemas[c.schema_id].name for c in summary.channels.values() if c.topic in ("/mwor/pose", "/tf")} \
        == {"foxglove.PoseInFrame", "foxglove.FrameTransforms"}


def test_foxglove_topics_can_be_switched_off(mwor_lockstep, tmp_path: Path) -> None:
    clock, sim = mwor_lockstep
    _run_mwor(clock, sim, tmp_path / "plain.mcap", replace(OutputConfig(), foxglove_topics=False), 0.5)
    topics = {r.topic for r in read_telemetry(tmp_path / "plain.mcap")}
    assert "/mwor/state" in topics and not topics & {"/mwor/pose", "/tf"}


def test_log_rates_measure_what_the_foxglove_topics_add(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def write(path: Path, with_foxglove: bool) -> None:
        with TelemetryWriter(path, metadata={"robot": "mwor"}) as writer:
            publisher = foxglove.PosePublisher(writer, "/mwor/pose", 20.0)
            for k in range(200):  # 2 s at 100 Hz
                t = T0 + 0.01 * k
                writer.log("/mwor/state", {"k": k, "pose": [0.01 * k, 0.0, 0.1]}, t=t)
                if with_foxglove:
                    publisher.update(0.01 * k, t, 0.01 * k, 0.0, yaw=0.1)

    write(tmp_path / "with.mcap", True)
    write(tmp_path / "without.mcap", False)
    rates = foxglove.log_rates(tmp_path / "with.mcap")
    assert rates.duration_s == pytest.approx(1.99)
    assert set(rates.topic_bytes) == {"/mwor/pose", "/tf"}
    assert rates.size_bytes - rates.foxglove_bytes == (tmp_path / "without.mcap").stat().st_size
    assert foxglove.main([str(tmp_path / "with.mcap")]) == 0
    line = capsys.readouterr().out
    assert f"{rates.size_bytes} bytes" in line and "/tf" in line and "without them" in line


def test_large_base64_data_is_spliced_into_valid_json(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    image = rng.choice(np.array([0, 254, foxglove.MAP_UNKNOWN], np.uint8), size=(120, 90))
    grid = foxglove.grid_from_map_image(T0, "world", image, (0.5, -0.5), 0.05)
    assert len(grid["data"]) > 40_000  # the spliced path
    odd = dict(foxglove.compressed_image(T0, "camera", b"x" * 6000), data='"quoted" \\ ' * 1000)  # not base64
    with TelemetryWriter(tmp_path / "big.mcap") as writer:
        foxglove.publish(writer, "/mwor/grid", "foxglove.Grid", grid, T0)
        foxglove.publish(writer, "/lanes/image", "foxglove.CompressedImage", odd, T0)
        with pytest.raises(ValueError, match="add_topic"):
            writer.log_json("/unregistered", b"{}", T0)
    got = {r.topic: r.payload for r in read_telemetry(tmp_path / "big.mcap")}
    assert got["/mwor/grid"] == grid and got["/lanes/image"] == odd
    _validate(got["/mwor/grid"], foxglove.SCHEMAS["foxglove.Grid"])
    cells = np.frombuffer(base64.b64decode(got["/mwor/grid"]["data"]), np.uint8).reshape(120, 90, 4)
    known = image != foxglove.MAP_UNKNOWN
    assert np.array_equal(cells[::-1, :, 0][known], image[known])
    assert np.array_equal(cells[::-1, :, 3] == 0, ~known)
