"""Telemetry messages in Foxglove's well-known schemas (JSON encoding, ``jsonschema`` schemas).

Foxglove recognises a channel by its schema name (``foxglove.PoseInFrame``, ...) and draws it
without a layout: poses and ``/tf`` in the 3D panel, laser scans and grids in the 3D panel,
compressed images in the Image panel. The builders here turn what a daemon has (a pose in m and
rad, a LiDAR revolution, the SLAM map's image, an RGB frame) into such messages; :func:`publish`
writes one to a :class:`~onboard.runtime.telemetry.TelemetryWriter`, registering its channel with
the schema on first use. These topics sit beside the daemons' own JSON topics and never replace them.

JSON encoding conventions (Foxglove's): times are ``{"sec", "nsec"}`` (UNIX time), bytes fields are
base64 strings, enums are their numbers. Frames: ``world`` (z up: the frame of the start pose for
the ground robots), ``base_link`` (x forward, y left, z up; the quadrotor's body FRD under
``ned``), ``laser``, ``camera``. See docs/telemetry.md, "Foxglove topics".
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from onboard.runtime.telemetry import TelemetryWriter

__all__ = ["FRAME_BASE", "FRAME_CAMERA", "FRAME_LASER", "FRAME_NED", "FRAME_WORLD", "NED_IN_WORLD", "SCHEMAS",
           "LogRates", "PosePublisher", "RateGate", "compressed_image", "frame_transform", "frame_transforms",
           "grid", "grid_from_map_image", "jpeg_image", "laser_scan", "log_rates", "map_image_cells", "pose",
           "pose_in_frame", "publish", "quaternion", "timestamp"]

FRAME_WORLD = "world"
FRAME_BASE = "base_link"
FRAME_LASER = "laser"
FRAME_CAMERA = "camera"
FRAME_NED = "ned"

#: Orientation of the NED frame in the z-up world frame (x east, y north): a half turn about (1, 1, 0)/√2.
NED_IN_WORLD: dict[str, float] = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}

#: The map_server value of an unknown cell (onboard.navigation.slam.mapio).
MAP_UNKNOWN = 205

_MESSAGE_RECORD = 31  # bytes of an MCAP Message record besides its data
_STATISTICS_ENTRY = 10  # bytes of a channel's message count in the Statistics record

# ------------------------------------------------------------------------------------------- schemas

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _object(title: str, description: str, properties: Mapping[str, Any]) -> dict[str, Any]:
    """A Foxglove record type: every property required, as in the published schemas."""
    return {"title": title, "description": description, "type": "object", "properties": dict(properties),
            "required": list(properties)}


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _time(description: str) -> dict[str, Any]:
    return {**_TIME, "description": description}


def _string(description: str) -> dict[str, Any]:
    return {"type": "string", "description": description}


def _bytes(description: str) -> dict[str, Any]:
    return {"type": "string", "contentEncoding": "base64", "description": description}


def _uint(description: str) -> dict[str, Any]:
    return {"type": "integer", "minimum": 0, "description": description}


def _vector3(description: str) -> dict[str, Any]:
    return _object("foxglove.Vector3", description,
                   {axis: _number(f"{axis} coordinate length") for axis in ("x", "y", "z")})


def _quaternion(description: str) -> dict[str, Any]:
    return _object("foxglove.Quaternion", description,
                   {axis: _number(f"{axis} value") for axis in ("x", "y", "z", "w")})


def _pose(description: str) -> dict[str, Any]:
    return _object("foxglove.Pose", description, {
        "position": _vector3("Point denoting position in 3D space"),
        "orientation": _quaternion("Quaternion denoting orientation in 3D space"),
    })


_NUMERIC_TYPES = ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64")
#: foxglove.NumericType values (the enum of PackedElementField.type).
NUMERIC_TYPE = {name: value for value, name in enumerate(_NUMERIC_TYPES)}


def _schema(name: str, description: str, properties: Mapping[str, Any]) -> dict[str, Any]:
    return {**_object(name, description, properties), "$schema": "https://json-schema.org/draft/2020-12/schema"}


_FRAME_TRANSFORM = _object("foxglove.FrameTransform", "A transform between two reference frames in 3D space", {
    "timestamp": _time("Timestamp of transform"),
    "parent_frame_id": _string("Name of the parent frame"),
    "child_frame_id": _string("Name of the child frame"),
    "translation": _vector3("Translation component of the transform"),
    "rotation": _quaternion("Rotation component of the transform"),
})

#: Schema name → jsonschema of each Foxglove schema the daemons write.
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _schema("foxglove.PoseInFrame", "A timestamped pose for an object or reference frame "
                                    "in 3D space", {
        "timestamp": _time("Timestamp of pose"),
        "frame_id": _string("Frame of reference for pose position and orientation"),
        "pose": _pose("Pose in 3D space"),
    }),
    "foxglove.FrameTransforms": _schema("foxglove.FrameTransforms", "An array of FrameTransform messages", {
        "transforms": {"type": "array", "items": _FRAME_TRANSFORM, "description": "Array of transforms"},
    }),
    "foxglove.LaserScan": _schema("foxglove.LaserScan", "A single scan from a planar laser range-finder", {
        "timestamp": _time("Timestamp of scan"),
        "frame_id": _string("Frame of reference"),
        "pose": _pose("Origin of scan relative to frame of reference"),
        "start_angle": _number("Bearing of first point, in radians"),
        "end_angle": _number("Bearing of last point, in radians"),
        "ranges": {"type": "array", "items": {"type": "number"},
                   "description": "Distance of detections from origin, at equally-spaced angles"},
        "intensities": {"type": "array", "items": {"type": "number"}, "description": "Intensity of detections"},
    }),
    "foxglove.Grid": _schema("foxglove.Grid", "A 2D grid of data", {
        "timestamp": _time("Timestamp of grid"),
        "frame_id": _string("Frame of reference"),
        "pose": _pose("Origin of grid's corner relative to frame of reference"),
        "column_count": _uint("Number of grid columns"),
        "cell_size": _object("foxglove.Vector2", "Size of single grid cell along x and y axes",
                             {"x": _number("x coordinate length"), "y": _number("y coordinate length")}),
        "row_stride": _uint("Number of bytes between rows in `data`"),
        "cell_stride": _uint("Number of bytes between cells within a row in `data`"),
        "fields": {"type": "array", "description": "Fields in `data`",
                   "items": _object("foxglove.PackedElementField",
                                    "A field present within each element in a byte array of packed elements", {
                                        "name": _string("Name of the field"),
                                        "offset": _uint("Byte offset from start of data buffer"),
                                        "type": {"title": "foxglove.NumericType", "description": "Type of data",
                                                 "oneOf": [{"title": n, "const": v}
                                                           for n, v in NUMERIC_TYPE.items()]},
                                    })},
        "data": _bytes("Grid cell data, interpreted using `fields`, in row-major (y-major) order"),
    }),
    "foxglove.CompressedImage": _schema("foxglove.CompressedImage", "A compressed image", {
        "timestamp": _time("Timestamp of image"),
        "frame_id": _string("Frame of reference for the image (optical centre; +x right, +y down, +z forward)"),
        "data": _bytes("Compressed image data"),
        "format": _string("Image format: jpeg, png, webp or avif"),
    }),
}


# ------------------------------------------------------------------------------------------- builders


def timestamp(t: float) -> dict[str, int]:
    """Foxglove time of a UNIX time ``t`` (s): ``{"sec", "nsec"}``, rounded to the nanosecond."""
    if not (math.isfinite(t) and t >= 0.0):
        raise ValueError(f"timestamp must be a finite, non-negative UNIX time (s), got {t!r}")
    sec = math.floor(t)
    nsec = round((t - sec) * 1e9)  # t - sec is exact: no loss at UNIX times of 10⁹ s
    if nsec == 1_000_000_000:
        sec, nsec = sec + 1, 0
    return {"sec": int(sec), "nsec": nsec}


def quaternion(roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> dict[str, float]:
    """Unit quaternion of the rotation yaw about z, then pitch about y, then roll about x (rad, ZYX)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return {"x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy,
            "z": cr * cp * sy - sr * sp * cy, "w": cr * cp * cy + sr * sp * sy}


#: Decimals kept in the log: positions to the µm, quaternion components to 1e-9 (shorter JSON).
POSITION_DECIMALS = 6
QUATERNION_DECIMALS = 9


def _vector(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": round(float(x), POSITION_DECIMALS), "y": round(float(y), POSITION_DECIMALS),
            "z": round(float(z), POSITION_DECIMALS)}


def _rounded(q: Mapping[str, float]) -> dict[str, float]:
    return {k: round(float(q[k]), QUATERNION_DECIMALS) for k in ("x", "y", "z", "w")}


def pose(x: float, y: float, z: float = 0.0, *, roll: float = 0.0, pitch: float = 0.0,
         yaw: float = 0.0) -> dict[str, Any]:
    """foxglove.Pose: position (m, to the µm) and orientation from roll, pitch, yaw (rad)."""
    return {"position": _vector(x, y, z), "orientation": _rounded(quaternion(float(roll), float(pitch), float(yaw)))}


def pose_in_frame(t: float, frame_id: str, x: float, y: float, z: float = 0.0, *, roll: float = 0.0,
                  pitch: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    """foxglove.PoseInFrame at UNIX time ``t`` (s): a pose (m, rad) in ``frame_id``."""
    return {"timestamp": timestamp(t), "frame_id": frame_id,
            "pose": pose(x, y, z, roll=roll, pitch=pitch, yaw=yaw)}


def frame_transform(t: float, parent: str, child: str, x: float = 0.0, y: float = 0.0, z: float = 0.0, *,
                    roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0,
                    rotation: Mapping[str, float] | None = None) -> dict[str, Any]:
    """foxglove.FrameTransform: where ``child`` sits in ``parent`` (translation m; rotation from roll,
    pitch, yaw in rad, or a quaternion ``rotation``) at UNIX time ``t`` (s)."""
    return {"timestamp": timestamp(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": _vector(x, y, z),
            "rotation": _rounded(rotation if rotation is not None else quaternion(roll, pitch, yaw))}


def frame_transforms(transforms: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """foxglove.FrameTransforms: the message of ``/tf``."""
    return {"transforms": [dict(tf) for tf in transforms]}


def laser_scan(t: float, frame_id: str, bearings: ArrayLike, ranges: ArrayLike, intensities: ArrayLike,
               *, bins: int = 360, decimals: int = 3) -> dict[str, Any]:
    """foxglove.LaserScan of one revolution whose points lie at any angles.

    ``bearings`` (rad, counter-clockwise from the sensor's +x), ``ranges`` (m; NaN or ≤ 0 = no return)
    and ``intensities`` (the RPLIDAR's qualities) per point are put into ``bins`` equal sectors around
    the full turn (LaserScan's points are equally spaced), centred on −π + i·2π/bins: each sector
    holds its nearest return and that return's intensity, or range 0 and intensity 0 where it has
    none. Ranges are rounded to ``decimals`` (mm by default) to keep the log small.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    b = np.asarray(bearings, dtype=np.float64).ravel()
    r = np.asarray(ranges, dtype=np.float64).ravel()
    q = np.asarray(intensities, dtype=np.float64).ravel()
    if not (b.size == r.size == q.size):
        raise ValueError(f"bearings, ranges and intensities differ in length ({b.size}, {r.size}, {q.size})")
    step = 2.0 * math.pi / bins
    ok = np.isfinite(r) & (r > 0.0) & np.isfinite(b)
    b, r, q = b[ok], r[ok], q[ok]
    sector = np.rint(np.mod(b + math.pi, 2.0 * math.pi) / step).astype(np.int64) % bins
    out_r = np.zeros(bins)
    out_q = np.zeros(bins)
    if r.size:
        order = np.lexsort((r, sector))  # by sector, nearest first
        s = sector[order]
        first = order[np.flatnonzero(np.r_[True, s[1:] != s[:-1]])]
        out_r[sector[first]] = r[first]
        out_q[sector[first]] = q[first]
    return {"timestamp": timestamp(t), "frame_id": frame_id, "pose": pose(0.0, 0.0),
            "start_angle": -math.pi, "end_angle": -math.pi + (bins - 1) * step,
            "ranges": np.round(out_r, decimals).tolist(),
            # integral intensities (the RPLIDAR's qualities) as JSON integers: shorter, faster to encode
            "intensities": out_q.astype(np.int64).tolist() if np.array_equal(out_q, np.round(out_q))
            else out_q.tolist()}


def _gray_rgba_table(unknown: int) -> np.ndarray:
    table = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 4, axis=1)
    table[:, 3] = 255
    table[unknown] = (128, 128, 128, 0)  # unknown: transparent
    return table


_RGBA_FIELDS = [{"name": name, "offset": i, "type": NUMERIC_TYPE["UINT8"]}
                for i, name in enumerate(("red", "green", "blue", "alpha"))]


def map_image_cells(image: np.ndarray, *, unknown: int = MAP_UNKNOWN) -> tuple[str, int]:
    """The cells of a map_server image (uint8, row 0 = top; 0 occupied, 254 free, ``unknown``) as a
    Grid's ``data`` (base64) and its column count: one RGBA cell per pixel, the image's gray value,
    opaque, the unknown cells transparent, rows from the bottom (the image flipped). The costly part
    of :func:`grid_from_map_image`, for a process other than the control loop's."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"the map image must be a 2-D uint8 array, got {img.dtype} of shape {img.shape}")
    table = _gray_rgba_table(unknown).view(np.uint32).ravel()  # one 4-byte cell per gray value
    return base64.b64encode(table[img[::-1]].tobytes()).decode("ascii"), int(img.shape[1])


def grid(t: float, frame_id: str, cells: str, columns: int, origin: Sequence[float],
         resolution: float) -> dict[str, Any]:
    """foxglove.Grid of RGBA ``cells`` (base64, :func:`map_image_cells`) in rows of ``columns``:
    ``origin`` is the world (x, y) of the lower-left cell's corner (m), ``resolution`` the cell size (m).
    The ``red``, ``green``, ``blue``, ``alpha`` fields let Foxglove's 3D panel colour the grid by them."""
    if not resolution > 0.0:
        raise ValueError(f"resolution must be > 0 m, got {resolution}")
    if columns < 1:
        raise ValueError(f"a grid needs at least one column, got {columns}")
    return {"timestamp": timestamp(t), "frame_id": frame_id, "pose": pose(float(origin[0]), float(origin[1])),
            "column_count": columns, "cell_size": {"x": float(resolution), "y": float(resolution)},
            "row_stride": 4 * columns, "cell_stride": 4, "fields": [dict(f) for f in _RGBA_FIELDS],
            "data": cells}


def grid_from_map_image(t: float, frame_id: str, image: np.ndarray, origin: Sequence[float], resolution: float,
                        *, unknown: int = MAP_UNKNOWN) -> dict[str, Any]:
    """foxglove.Grid of a map_server image (:func:`map_image_cells`, :func:`grid`)."""
    cells, columns = map_image_cells(image, unknown=unknown)
    return grid(t, frame_id, cells, columns, origin, resolution)


def compressed_image(t: float, frame_id: str, data: bytes, image_format: str = "jpeg") -> dict[str, Any]:
    """foxglove.CompressedImage of already compressed bytes (``jpeg``, ``png``, ``webp`` or ``avif``)."""
    if image_format not in ("jpeg", "png", "webp", "avif"):
        raise ValueError(f"image format must be jpeg, png, webp or avif, got {image_format!r}")
    return {"timestamp": timestamp(t), "frame_id": frame_id, "data": base64.b64encode(data).decode("ascii"),
            "format": image_format}


def jpeg_image(t: float, frame_id: str, rgb: np.ndarray, *, quality: int = 75,
               max_width: int | None = None) -> dict[str, Any]:
    """foxglove.CompressedImage of an RGB frame (uint8, H×W×3) as JPEG of ``quality`` (1–100), scaled
    down to ``max_width`` px first when it is wider (aspect kept)."""
    import cv2

    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H×W×3 RGB image, got shape {rgb.shape}")
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    img = rgb
    if max_width is not None and img.shape[1] > max_width:
        height = max(1, round(img.shape[0] * max_width / img.shape[1]))
        img = cv2.resize(img, (max_width, height), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return compressed_image(t, frame_id, buf.tobytes(), "jpeg")


# ------------------------------------------------------------------------------------------- writing


def publish(writer: TelemetryWriter, topic: str, schema_name: str, message: Mapping[str, Any], t: float) -> None:
    """Write ``message`` on ``topic`` at UNIX time ``t`` (s); the topic's channel is registered with
    Foxglove's schema ``schema_name`` (a key of :data:`SCHEMAS`) on its first message."""
    writer.add_topic(topic, SCHEMAS[schema_name], schema_name=schema_name)
    blob = message.get("data")
    encoded = _base64_bytes(blob) if isinstance(blob, str) and len(blob) > _SPLICE_MIN and len(message) > 1 else None
    if encoded is None:
        writer.log(topic, message, t=t)
        return
    # a Grid's or an image's base64 data, spliced in: json.dumps would scan it for escapes
    try:
        head = json.dumps({k: v for k, v in message.items() if k != "data"}, separators=(",", ":"), allow_nan=False)
    except ValueError:  # a non-finite number: the writer's own encoding writes it as null
        writer.log(topic, message, t=t)
        return
    writer.log_json(topic, b"".join((head[:-1].encode(), b',"data":"', encoded, b'"}')), t)


_SPLICE_MIN = 4096  # characters of a data string worth splicing in


_BASE64_ALPHABET = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/="


def _base64_bytes(text: str) -> bytes | None:
    """``text`` as bytes when it is base64 text (which a JSON string holds as it is), else None."""
    if not text.isascii():
        return None
    data = text.encode("ascii")
    return None if data.translate(None, _BASE64_ALPHABET) else data


class RateGate:
    """Lets a periodic publication through at most ``rate_hz`` times per second of the caller's clock:
    :meth:`due` is True on the first call and then once per period (a late call does not bunch up)."""

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate must be a finite number > 0 Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self._next = -math.inf

    def due(self, now: float) -> bool:
        """True when a publication is due at ``now`` (s); it then counts as made."""
        if now + 1e-9 < self._next:
            return False
        self._next = self._next + self.period if now - self._next < self.period else now + self.period
        return True


class PosePublisher:
    """A robot's pose for Foxglove at a bounded rate: ``topic`` (foxglove.PoseInFrame in ``frame_id``)
    and ``/tf`` (foxglove.FrameTransforms: ``frame_id`` → ``child_frame_id`` from the same pose, then
    the fixed ``static`` transforms, each ``(parent, child, (x, y, z) m, quaternion)``), so the 3D
    panel places the robot and its sensors. :meth:`update` costs one comparison when not due."""

    def __init__(self, writer: TelemetryWriter, topic: str, rate_hz: float, *, frame_id: str = FRAME_WORLD,
                 child_frame_id: str = FRAME_BASE,
                 static: Sequence[tuple[str, str, Sequence[float], Mapping[str, float]]] = ()) -> None:
        self.writer = writer
        self.topic = topic
        self.frame_id = frame_id
        self.child_frame_id = child_frame_id
        self.static = [(parent, child, tuple(float(v) for v in xyz), dict(q)) for parent, child, xyz, q in static]
        self.gate = RateGate(rate_hz)
        self.published = 0

    def update(self, now: float, wall: float, x: float, y: float, z: float = 0.0, *, roll: float = 0.0,
               pitch: float = 0.0, yaw: float = 0.0) -> bool:
        """Publish the pose (m, rad) at UNIX time ``wall`` (s) if due at ``now`` (s, the caller's
        clock); True when it did."""
        if not self.gate.due(now):
            return False
        self.publish(wall, x, y, z, roll=roll, pitch=pitch, yaw=yaw)
        return True

    def publish(self, wall: float, x: float, y: float, z: float = 0.0, *, roll: float = 0.0, pitch: float = 0.0,
                yaw: float = 0.0) -> None:
        """Publish the pose (m, rad) at UNIX time ``wall`` (s) now, whatever the rate (a caller that
        checks ``gate.due`` itself, before reading the pose)."""
        message = pose_in_frame(wall, self.frame_id, x, y, z, roll=roll, pitch=pitch, yaw=yaw)
        publish(self.writer, self.topic, "foxglove.PoseInFrame", message, wall)
        position = message["pose"]["position"]
        transforms = [frame_transform(wall, self.frame_id, self.child_frame_id, position["x"], position["y"],
                                      position["z"], rotation=message["pose"]["orientation"])]
        transforms += [frame_transform(wall, parent, child, *xyz, rotation=q) for parent, child, xyz, q in self.static]
        publish(self.writer, "/tf", "foxglove.FrameTransforms", frame_transforms(transforms), wall)
        self.published += 1


# ------------------------------------------------------------------------------------------- log sizes


@dataclass(frozen=True)
class LogRates:
    """What a closed telemetry file spends on the Foxglove topics: its duration (first to last
    message, s), its size (bytes), and the bytes of each Foxglove topic (messages, schema and channel
    records, in the data section and the summary). An unchunked file is a sum of records, so
    ``size_bytes - foxglove_bytes`` is the size the same run gives without the Foxglove topics."""

    duration_s: float
    size_bytes: int
    topic_bytes: dict[str, int]

    @property
    def foxglove_bytes(self) -> int:
        return sum(self.topic_bytes.values())

    def per_second(self, n: int) -> float:
        return n / self.duration_s if self.duration_s > 0.0 else math.nan


def log_rates(path: str | Path) -> LogRates:
    """Measure a closed telemetry file as the writer makes it (one schema per topic; :class:`LogRates`)."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, Message, Schema, Statistics
    from mcap.stream_reader import StreamReader

    def size(record: Any) -> int:
        builder = RecordBuilder()
        record.write(builder)
        return len(builder.end())

    schema_names: dict[int, str] = {}
    schema_bytes: dict[int, int] = {}  # every occurrence: the data section's and the summary's
    channels: dict[int, tuple[str, int]] = {}  # id → (topic, schema id)
    channel_bytes: dict[int, int] = {}
    message_bytes: dict[int, int] = {}
    in_statistics: set[int] = set()
    first, last = math.inf, -math.inf
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Schema):
                schema_names[record.id] = record.name
                schema_bytes[record.id] = schema_bytes.get(record.id, 0) + size(record)
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, record.schema_id)
                channel_bytes[record.id] = channel_bytes.get(record.id, 0) + size(record)
            elif isinstance(record, Message):
                first, last = min(first, record.log_time), max(last, record.log_time)
                message_bytes[record.channel_id] = message_bytes.get(record.channel_id, 0) \
                    + _MESSAGE_RECORD + len(record.data)
            elif isinstance(record, Statistics):
                in_statistics = set(record.channel_message_counts)
    topic_bytes = {topic: channel_bytes[cid] + schema_bytes.get(sid, 0) + message_bytes.get(cid, 0)
                   + (_STATISTICS_ENTRY if cid in in_statistics else 0)
                   for cid, (topic, sid) in channels.items() if schema_names.get(sid) in SCHEMAS}
    return LogRates((last - first) * 1e-9 if last >= first else 0.0, Path(path).stat().st_size, topic_bytes)


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.runtime.foxglove LOG...``: each closed telemetry file's bytes per second,
    with the Foxglove topics, theirs by topic, and without them."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m onboard.runtime.foxglove", description=main.__doc__)
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="closed telemetry MCAP files")
    args = parser.parse_args(argv)
    for log in args.logs:
        r = log_rates(log)
        topics = ", ".join(f"{t} {r.per_second(n):.0f}" for t, n in sorted(r.topic_bytes.items()))
        print(f"{log}: {r.duration_s:.1f} s, {r.size_bytes} bytes, {r.per_second(r.size_bytes):.0f} B/s; "
              f"Foxglove topics {r.per_second(r.foxglove_bytes):.0f} B/s ({topics or 'none'}); "
              f"without them {r.per_second(r.size_bytes - r.foxglove_bytes):.0f} B/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
