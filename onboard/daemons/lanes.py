"""The ``lanes`` daemon: lane detection and departure warning on a camera or a video (system 1).

The source is one endpoint string: a camera (``/dev/video0``, or an index such as ``0``), a stream
URL (``rtsp://...``), or a video file. Every frame goes through the shared lane pipeline
(``onboard.perception.lanes.pipeline``: detect → smooth → departure warning).

Rate: a camera (or stream) is read by its own thread, which keeps only the newest frame; when a
frame takes longer to process than the camera's period, the frames that arrived meanwhile are
dropped (counted) rather than queued, so the output never falls behind the camera. A video file
is played at its own frame rate the same way (``source.file_pace = "realtime"``, a stand-in for
the camera), or every frame is processed in order as fast as it goes (``"every_frame"``), timed
by the video's clock.

Outputs per frame: ``/lanes/frame`` in the telemetry log (MCAP; geometry, offset, radius,
confidence, departure state, offset rate, TTLC, stage times, dropped-frame count), the same as a
JSON line in ``output.jsonl``, an overlay video (``output.overlay_video``), and ``/lanes/departure``
at every change of the warning. The health file carries frames, drops, the processing rate,
the latency (p50/p95 of the last frames) and the warning. SIGTERM/SIGINT stop it cleanly (outputs
closed, health "finalized"). Exit codes: 0 stopped by a signal or at the end of the video, 1 an
unexpected exception, 2 configuration, outputs or pipeline set-up, 3 the source cannot be opened
or stops delivering frames.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from core.logging import get_logger
from onboard.perception.lanes.departure import DepartureState
from onboard.perception.lanes.pipeline import LanePipeline, LaneResult, LanesConfig, LanesSetupError, frame_record
from onboard.runtime.config import bounded
from onboard.runtime.daemon import daemon_main, module_cli
from onboard.runtime.health import HealthReporter
from onboard.runtime.telemetry import TelemetryWriter

log = get_logger("jetbridge.lanes")

#: Frames whose latency the health file summarises.
LATENCY_WINDOW = 100


# ---------------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SourceConfig:
    """The video source. ``endpoint``: ``/dev/videoN``, a camera index (``"0"``), a URL, or a video
    file (relative to the working directory). Requested camera size (px) and rate (Hz), unset = the
    camera's own; how a file is paced; how long without a frame counts as a lost source (s); and an
    optional limit on the frames processed."""

    endpoint: str = "/dev/video0"
    width: int | None = bounded(None, gt=0, doc="requested camera frame width (px)")
    height: int | None = bounded(None, gt=0, doc="requested camera frame height (px)")
    fps: float | None = bounded(None, gt=0.0, le=1000.0, doc="requested camera rate (Hz)")
    file_pace: Literal["realtime", "every_frame"] = "realtime"
    frame_timeout_s: float = bounded(3.0, gt=0.0, le=60.0, doc="no frame for this long: source lost (s)")
    max_frames: int | None = bounded(None, gt=0, doc="stop after this many processed frames")

    def __post_init__(self) -> None:
        if not self.endpoint.strip():
            raise ValueError("endpoint must name a camera, a stream or a video file")

    @property
    def live(self) -> bool:
        """A camera or a stream (not a file)."""
        e = self.endpoint.strip()
        return e.isdigit() or e.startswith("/dev/") or "://" in e


@dataclass(frozen=True)
class LanesOutputConfig:
    """Where the telemetry log (MCAP), the frame records (JSON lines), the overlay video (mp4v, at
    ``overlay_fps`` or the source's rate) and the health file go; unset = not written."""

    telemetry: Path | None = None
    jsonl: Path | None = None
    overlay_video: Path | None = None
    overlay_fps: float | None = bounded(None, gt=0.0, le=1000.0, doc="overlay video rate (Hz)")
    health: Path | None = None
    health_period_s: float = bounded(1.0, gt=0.0, doc="health file period (s)")


@dataclass(frozen=True)
class LanesDaemonConfig:
    source: SourceConfig = field(default_factory=SourceConfig)
    lanes: LanesConfig = field(default_factory=LanesConfig)
    output: LanesOutputConfig = field(default_factory=LanesOutputConfig)


# ---------------------------------------------------------------------------------- the source
class SourceError(Exception):
    """The source cannot be opened, or stopped delivering frames."""


@dataclass(frozen=True)
class CapturedFrame:
    """One frame: its index in the source, its time (s: monotonic for a live or paced source, the
    video's own clock for ``every_frame``), frames dropped before it, and the RGB image."""

    index: int
    t_s: float
    dropped: int
    rgb: np.ndarray


def open_capture(config: SourceConfig) -> tuple[cv2.VideoCapture, float]:
    """The opened capture and its frame rate (Hz; 30 when it does not say). SourceError if it
    cannot be opened."""
    endpoint = config.endpoint.strip()
    if not config.live and not Path(endpoint).is_file():
        raise SourceError(f"video file {endpoint} not found")
    target: int | str = int(endpoint) if endpoint.isdigit() else endpoint
    capture = cv2.VideoCapture(target)
    if not capture.isOpened():
        capture.release()
        what = "camera" if config.live else "video file"
        raise SourceError(f"cannot open {what} {endpoint}")
    if config.live:
        if config.width:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
        if config.height:
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        if config.fps:
            capture.set(cv2.CAP_PROP_FPS, config.fps)
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    return capture, fps if math.isfinite(fps) and 0.5 < fps < 1000.0 else 30.0


class LatestFrameReader:
    """Reads a capture on its own thread and keeps only the newest frame (``pace_fps``: read a file
    no faster than this rate, as a camera would deliver it). ``next`` returns the newest frame not
    yet taken with the count of frames overwritten since the last one."""

    def __init__(self, capture: cv2.VideoCapture, pace_fps: float | None = None) -> None:
        self._capture = capture
        self._pace = pace_fps
        self._cond = threading.Condition()
        self._latest: tuple[int, float, np.ndarray] | None = None
        self._taken = -1
        self._ended = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, name="lanes-capture", daemon=True)
        self._thread.start()

    def _read_loop(self) -> None:
        index = 0
        start = time.monotonic()
        try:
            while not self._stop.is_set():
                if self._pace is not None:
                    delay = start + index / self._pace - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                ok, bgr = self._capture.read()
                if not ok or bgr is None:
                    break
                frame = (index, time.monotonic(), bgr)
                with self._cond:
                    self._latest = frame
                    self._cond.notify_all()
                index += 1
        finally:
            self._capture.release()  # here, so a read in progress never races a release
            with self._cond:
                self._ended = True
                self._cond.notify_all()

    def next(self, timeout_s: float) -> CapturedFrame | None:
        """The newest untaken frame; None at the end of the source or after ``timeout_s`` (see
        ``ended``)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest[0] <= self._taken:
                if self._ended:
                    return None
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(remaining)
            index, t, bgr = self._latest
            dropped = index - self._taken - 1
            self._taken = index
        return CapturedFrame(index, t, dropped, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))

    @property
    def ended(self) -> bool:
        with self._cond:
            return self._ended and (self._latest is None or self._latest[0] <= self._taken)

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=2.0)  # a camera stuck in read() is left to the daemon thread


class SequentialReader:
    """Every frame of a file in order, on the caller's thread, timed by the video's clock."""

    def __init__(self, capture: cv2.VideoCapture, fps: float) -> None:
        self._capture = capture
        self._fps = fps
        self._index = 0
        self._ended = False

    def next(self, timeout_s: float) -> CapturedFrame | None:
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            self._ended = True
            return None
        frame = CapturedFrame(self._index, self._index / self._fps, 0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        self._index += 1
        return frame

    @property
    def ended(self) -> bool:
        return self._ended

    def close(self) -> None:
        self._capture.release()


# -------------------------------------------------------------------------------------- daemon
class LanesDaemon:
    """Processes frames (``step``) and writes the outputs; the caller owns the source and the loop."""

    def __init__(self, config: LanesDaemonConfig, pipeline: LanePipeline, source_fps: float,
                 telemetry: TelemetryWriter | None = None, health: HealthReporter | None = None,
                 jsonl: TextIO | None = None) -> None:
        self.config = config
        self.pipeline = pipeline
        self.source_fps = source_fps
        self.telemetry = telemetry
        self.health = health
        self.jsonl = jsonl
        self.frames = 0
        self.dropped = 0
        self.found = 0
        self.warnings = {DepartureState.LEFT.value: 0, DepartureState.RIGHT.value: 0}
        self.last_error: str | None = None
        self.stop_requested = False
        self._latency: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._video: cv2.VideoWriter | None = None
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._last_result: LaneResult | None = None

    def step(self, frame: CapturedFrame) -> None:
        result = self.pipeline.process(frame.rgb, frame.t_s)
        self.frames += 1
        self.dropped += frame.dropped
        self.found += int(result.frame.found)
        self._latency.append(result.timings_ms["total"])
        self._last_result = result
        wall = time.time()
        record = {"seq": self.frames, "source_frame": frame.index, "t_s": frame.t_s, "dropped": frame.dropped,
                  **frame_record(result)}
        if self.telemetry is not None:
            self.telemetry.log("/lanes/frame", record, t=wall)
        if self.jsonl is not None:
            self.jsonl.write(json.dumps(to_jsonable({"time": round(wall, 6), **record}), allow_nan=False) + "\n")
        if result.departure.changed:
            self._departure_event(result, frame)
        if self.config.output.overlay_video is not None:
            self._write_overlay(frame.rgb, result)
        self._publish()

    def _departure_event(self, result: LaneResult, frame: CapturedFrame) -> None:
        status = result.departure
        if status.state is not DepartureState.NONE:
            self.warnings[status.state.value] += 1
            log.warning("lane departure", extra={"side": status.state.value, "offset_m": status.offset_m,
                                                 "ttlc_s": status.ttlc_s, "source_frame": frame.index})
        else:
            log.info("lane departure cleared", extra={"source_frame": frame.index})
        if self.telemetry is not None:
            self.telemetry.log("/lanes/departure", {"source_frame": frame.index, **status.as_dict()})

    def _write_overlay(self, rgb: np.ndarray, result: LaneResult) -> None:
        overlay = self.pipeline.draw(rgb, result)
        if self._video is None:
            path = self.config.output.overlay_video
            assert path is not None
            fps = self.config.output.overlay_fps or self.source_fps
            height, width = overlay.shape[:2]
            self._video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
            if not self._video.isOpened():
                raise OSError(f"cannot write the overlay video {path}")
        self._video.write(cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))

    def rate_fps(self) -> float | None:
        elapsed = time.monotonic() - self._t0
        return round(self.frames / elapsed, 2) if elapsed > 0 and self.frames else None

    def summary(self) -> dict[str, Any]:
        latency = np.asarray(self._latency, dtype=float)
        p50, p95 = (np.percentile(latency, [50.0, 95.0]) if latency.size else (None, None))
        wall = time.monotonic() - self._t0
        return {
            "method": self.pipeline.method,
            "frames": self.frames,
            "dropped": self.dropped,
            "found": self.found,
            "fps": self.rate_fps(),
            "latency_p50_ms": None if p50 is None else round(float(p50), 2),
            "latency_p95_ms": None if p95 is None else round(float(p95), 2),
            "warnings": dict(self.warnings),
            "departure": self._last_result.departure.state.value if self._last_result else "none",
            "cpu_percent": round(100.0 * (time.process_time() - self._cpu0) / wall, 1) if wall >= 1.0 else None,
            "last_error": self.last_error,
        }

    def _publish(self) -> None:
        if self.health is None:
            return
        self.health.update(state="active", **self.summary())
        line = self.health.maybe_publish()
        if line is not None:
            log.info(line)

    def close(self, state: Literal["finalized", "fault"]) -> dict[str, Any]:
        if self._video is not None:
            self._video.release()
            self._video = None
        summary = self.summary()
        log.info("lanes stopped", extra=summary)
        if self.telemetry is not None:
            self.telemetry.log("/lanes/event", {"event": "stopped", **summary})
            self.telemetry.log("/lanes/summary", summary)
        if self.health is not None:
            self.health.update(state=state, **summary)
            self.health.maybe_publish(force=True)
        return summary


def _open_outputs(config: LanesDaemonConfig) -> tuple[TelemetryWriter | None, TextIO | None]:
    out = config.output
    for path in (out.telemetry, out.jsonl, out.overlay_video, out.health):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    telemetry = TelemetryWriter(out.telemetry) if out.telemetry is not None else None
    try:
        jsonl = open(out.jsonl, "w", encoding="utf-8") if out.jsonl is not None else None  # noqa: SIM115
    except OSError:
        if telemetry is not None:
            telemetry.close()
        raise
    return telemetry, jsonl


def _warm_up(pipeline: LanePipeline, capture: cv2.VideoCapture) -> None:
    """Run one black frame of the source's size through the pipeline (then reset it), so the
    first real frame does not pay the detector's one-time set-up (undistortion maps, model
    session) while the camera's frames are dropped behind it."""
    width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
    height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if width > 0 and height > 0:
        pipeline.process(np.zeros((height, width, 3), np.uint8), 0.0)
        pipeline.reset()


def run(config: LanesDaemonConfig, pipeline: LanePipeline | None = None) -> int:
    """Run until SIGINT/SIGTERM, the end of a video file or ``source.max_frames``; the exit codes of
    the module docstring. ``pipeline``: use this one instead of building the configured one."""
    try:
        telemetry, jsonl = _open_outputs(config)
    except OSError as exc:
        log.error(f"cannot write the daemon's outputs: {exc}", extra={"error": str(exc)})
        return 2
    health = HealthReporter(config.output.health, period=config.output.health_period_s)
    health.update(state="configuring")
    health.maybe_publish(force=True)

    def finish(code: int, error: str | None = None) -> int:
        if error:
            health.update(state="fault", last_error=error)
            health.maybe_publish(force=True)
        if telemetry is not None:
            if error:
                telemetry.log("/lanes/event", {"event": "fault", "error": error})
            telemetry.close()
        if jsonl is not None:
            jsonl.close()
        return code

    try:
        pipeline = pipeline or LanePipeline.from_config(config.lanes)
    except LanesSetupError as exc:
        log.error(f"cannot set up the lane pipeline: {exc}", extra={"error": str(exc)})
        return finish(2, str(exc))
    try:
        capture, fps = open_capture(config.source)
    except SourceError as exc:
        log.error(f"video source unavailable: {exc}", extra={"endpoint": config.source.endpoint, "error": str(exc)})
        return finish(3, str(exc))
    src = config.source
    _warm_up(pipeline, capture)
    reader: LatestFrameReader | SequentialReader
    if src.live:
        reader = LatestFrameReader(capture)
    elif src.file_pace == "realtime":
        reader = LatestFrameReader(capture, pace_fps=fps)
    else:
        reader = SequentialReader(capture, fps)
    daemon = LanesDaemon(config, pipeline, fps, telemetry, health, jsonl)

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal received; stopping", extra={"signal": signal.Signals(signum).name})
        daemon.stop_requested = True

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    code, state = 0, "finalized"
    log.info("running", extra={"endpoint": src.endpoint, "live": src.live, "fps": fps,
                               "method": pipeline.method, "camera": config.lanes.camera})
    if telemetry is not None:
        telemetry.log("/lanes/event", {"event": "started", "endpoint": src.endpoint, "fps": fps,
                                       "method": pipeline.method})
    try:
        waited = 0.0
        while not daemon.stop_requested:
            if src.max_frames is not None and daemon.frames >= src.max_frames:
                log.info("frame limit reached", extra={"max_frames": src.max_frames})
                break
            frame = reader.next(0.1)
            if frame is None:
                if reader.ended:
                    if src.live:
                        raise SourceError(f"camera {src.endpoint} stopped delivering frames")
                    if daemon.frames == 0:
                        raise SourceError(f"no frame could be read from {src.endpoint}")
                    log.info("end of the video", extra={"endpoint": src.endpoint})
                    break
                waited += 0.1
                if waited >= src.frame_timeout_s:
                    raise SourceError(f"no frame from {src.endpoint} for {src.frame_timeout_s:g} s")
                continue
            waited = 0.0
            daemon.step(frame)
    except SourceError as exc:
        code, state = 3, "fault"
        daemon.last_error = str(exc)
        log.error(f"video source lost: {exc}", extra={"error": str(exc)})
    except OSError as exc:
        code, state = 2, "fault"
        daemon.last_error = f"{type(exc).__name__}: {exc}"
        log.error(f"cannot write the daemon's outputs: {daemon.last_error}", extra={"error": daemon.last_error})
    except Exception:
        code, state = 1, "fault"
        daemon.last_error = "unexpected exception (see the log)"
        log.exception("lane processing failed")
    finally:
        reader.close()
        daemon.close(state)  # type: ignore[arg-type]
        finish(code)
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon lanes --config FILE``."""
    return daemon_main(config_path, LanesDaemonConfig, run, "jetbridge.lanes", log_format=log_format,
                       log_level=log_level)


if __name__ == "__main__":
    import sys

    sys.exit(module_cli("onboard.daemons.lanes", __doc__.splitlines()[0], main))
