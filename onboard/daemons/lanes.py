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
at every change of the warning; ``/lanes/image`` (the frame as JPEG, Foxglove CompressedImage) at
``output.foxglove_image_hz``. The health file carries frames, drops, the processing rate,
the latency (p50/p95 of the last frames) and the warning. It runs on the one daemon lifecycle
(``onboard.runtime.lifecycle``: configuring → inactive → active → deactivating → finalized, or
fault), paced by its source. SIGTERM/SIGINT stop it cleanly (outputs closed, health
"finalized"). Exit codes: 0 stopped by a signal or at the end of the video, 1 an
unexpected exception, 2 configuration, outputs or pipeline set-up, 3 the source cannot be opened
or stops delivering frames.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from core.logging import get_logger
from onboard.perception.lanes.departure import DepartureState
from onboard.perception.lanes.pipeline import LanePipeline, LaneResult, LanesConfig, LanesSetupError, frame_record
from onboard.runtime import foxglove
from onboard.runtime.config import bounded
from onboard.runtime.daemon import OutputConfig, module_cli
from onboard.runtime.lifecycle import LifecycleDaemon, Phase
from onboard.runtime.loop import LoopTick
from onboard.runtime.metrics import MetricsConfig, MetricsSample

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
class LanesOutputConfig(OutputConfig):
    """Where the telemetry log (MCAP), the health file, the frame records (JSON lines) and the
    overlay video (mp4v, at ``overlay_fps`` or the source's rate) go; unset = not written. The camera
    frames on ``/lanes/image`` (Foxglove CompressedImage, JPEG): at most ``foxglove_image_hz`` of the
    source's time, scaled down to ``foxglove_image_width`` px, at JPEG ``foxglove_image_quality``."""

    jsonl: Path | None = None
    overlay_video: Path | None = None
    overlay_fps: float | None = bounded(None, gt=0.0, le=1000.0, doc="overlay video rate (Hz)")
    foxglove_image_hz: float = bounded(2.0, gt=0.0, le=1000.0, doc="camera frames on /lanes/image (Hz)")
    foxglove_image_width: int = bounded(640, ge=16, le=8192, doc="/lanes/image frames wider are scaled down (px)")
    foxglove_image_quality: int = bounded(70, ge=1, le=100, doc="/lanes/image JPEG quality")


@dataclass(frozen=True)
class LanesDaemonConfig:
    source: SourceConfig = field(default_factory=SourceConfig)
    lanes: LanesConfig = field(default_factory=LanesConfig)
    output: LanesOutputConfig = field(default_factory=LanesOutputConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)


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


class FrameFeed:
    """A camera daemon's source as its steps take frames: opened at configuration (``capture``, its
    ``fps``), read by the reader its kind asks for once started (a camera's or a paced file's newest
    frame on a thread of its own, or every frame of a file in order), closed at the end. ``take``
    gives the next frame or None; after None, ``done`` says whether the source has ended (or
    ``max_frames`` were processed) so the daemon stops. SourceError when a camera stops delivering,
    a file gives no frame at all, or no frame comes for ``frame_timeout_s``."""

    def __init__(self, config: SourceConfig) -> None:
        self.config = config
        self.capture: cv2.VideoCapture | None
        self.capture, self.fps = open_capture(config)
        self.reader: LatestFrameReader | SequentialReader | None = None
        self.done = False
        self._waited = 0.0

    @property
    def started(self) -> bool:
        return self.reader is not None

    def start(self) -> None:
        src, capture = self.config, self.capture
        assert capture is not None
        if src.live:
            self.reader = LatestFrameReader(capture)
        elif src.file_pace == "realtime":
            self.reader = LatestFrameReader(capture, pace_fps=self.fps)
        else:
            self.reader = SequentialReader(capture, self.fps)
        self.capture = None  # the reader owns (and releases) it now

    def take(self, processed: int) -> CapturedFrame | None:
        """The next frame (waiting up to 0.1 s for one), ``processed`` frames having been handled."""
        src, reader = self.config, self.reader
        assert reader is not None
        if src.max_frames is not None and processed >= src.max_frames:
            log.info("frame limit reached", extra={"max_frames": src.max_frames})
            self.done = True
            return None
        frame = reader.next(0.1)
        if frame is None:
            if reader.ended:
                if src.live:
                    raise SourceError(f"camera {src.endpoint} stopped delivering frames")
                if processed == 0:
                    raise SourceError(f"no frame could be read from {src.endpoint}")
                log.info("end of the video", extra={"endpoint": src.endpoint})
                self.done = True
                return None
            self._waited += 0.1
            if self._waited >= src.frame_timeout_s:
                raise SourceError(f"no frame from {src.endpoint} for {src.frame_timeout_s:g} s")
            return None
        self._waited = 0.0
        return frame

    def stop(self) -> None:
        """Stop reading (deactivation)."""
        if self.reader is not None:
            self.reader.close()

    def release(self) -> None:
        """Release a capture that was never started (finalisation)."""
        if self.capture is not None:
            self.capture.release()
            self.capture = None


# -------------------------------------------------------------------------------------- daemon
class LanesDaemon(LifecycleDaemon[LanesDaemonConfig]):
    """The lanes daemon on the one lifecycle (``onboard.runtime.lifecycle``): configure opens the
    outputs, the pipeline and the source; activate starts the reader; each step processes the
    newest frame; deactivate stops the reader; finalize closes the outputs. ``pipeline``: use this
    one instead of building the configured one."""

    name = "lanes"
    config_type = LanesDaemonConfig

    def __init__(self, config: LanesDaemonConfig, pipeline: LanePipeline | None = None) -> None:
        super().__init__(config)
        self._given_pipeline = pipeline
        self.pipeline: LanePipeline | None = None
        self.source_fps = 30.0
        self.feed: FrameFeed | None = None
        self.jsonl: TextIO | None = None
        self.frames = 0
        self.dropped = 0
        self.found = 0
        self.warnings = {DepartureState.LEFT.value: 0, DepartureState.RIGHT.value: 0}
        self._latency: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._video: cv2.VideoWriter | None = None
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._last_result: LaneResult | None = None
        self._last_frame_at: float | None = None  # monotonic s
        self._image_gate = foxglove.RateGate(config.output.foxglove_image_hz)

    # ------------------------------------------------------------------------------ lifecycle
    def on_configure(self) -> None:
        out = self.config.output
        for path in (out.jsonl, out.overlay_video):
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
        self.jsonl = open(out.jsonl, "w", encoding="utf-8") if out.jsonl is not None else None  # noqa: SIM115
        self.pipeline = self._given_pipeline or LanePipeline.from_config(self.config.lanes)
        self.feed = FrameFeed(self.config.source)
        self.source_fps = self.feed.fps
        assert self.feed.capture is not None
        _warm_up(self.pipeline, self.feed.capture)

    def on_activate(self) -> None:
        src, feed = self.config.source, self.feed
        assert feed is not None and self.pipeline is not None
        feed.start()
        self._t0, self._cpu0 = time.monotonic(), time.process_time()
        log.info("running", extra={"endpoint": src.endpoint, "live": src.live, "fps": self.source_fps,
                                   "method": self.pipeline.method, "camera": self.config.lanes.camera})
        if self.telemetry is not None:
            self.telemetry.log("/lanes/event", {"event": "started", "endpoint": src.endpoint, "fps": self.source_fps,
                                                "method": self.pipeline.method})

    def step(self, tick: LoopTick | None) -> bool | None:
        """Process the newest frame (waiting up to 0.1 s for one); False at the end of the source."""
        assert self.feed is not None
        frame = self.feed.take(self.frames)
        if frame is None:
            return False if self.feed.done else None
        self.process(frame)
        return None

    def on_deactivate(self) -> None:
        if self.feed is not None:
            self.feed.stop()

    def on_finalize(self) -> None:
        try:
            if self._video is not None:
                self._video.release()
                self._video = None
            if self.feed is not None:
                self.feed.release()
            if self.feed is not None and self.feed.started:
                summary = self.summary()
                log.info("lanes stopped", extra=summary)
                if self.telemetry is not None:
                    self.telemetry.log("/lanes/event", {"event": "stopped", **summary})
                    self.telemetry.log("/lanes/summary", summary)
        finally:
            if self.jsonl is not None:
                self.jsonl.close()
                self.jsonl = None

    def health_fields(self) -> dict[str, Any]:
        return self.summary() if self.feed is not None and self.feed.started else {}

    def metrics_sample(self, sample: MetricsSample) -> None:
        """At a scrape: frames processed and dropped, warnings raised, the age (s) of the last
        frame processed."""
        sample.counter("frames_processed", "Frames run through the lane pipeline.", self.frames)
        sample.counter("frames_dropped", "Frames dropped behind a slower pipeline.", self.dropped)
        sample.counter("departure_warnings", "Lane departure warnings raised.", sum(self.warnings.values()))
        last = self._last_frame_at
        sample.sensor_age("camera", None if last is None else time.monotonic() - last)

    def on_error(self, exc: Exception, phase: Phase) -> int:
        if isinstance(exc, LanesSetupError):
            self.last_error = str(exc)
            log.error(f"cannot set up the lane pipeline: {exc}", extra={"error": str(exc)})
            return 2
        if isinstance(exc, SourceError):
            self.last_error = str(exc)
            if phase == "configure":
                log.error(f"video source unavailable: {exc}",
                          extra={"endpoint": self.config.source.endpoint, "error": str(exc)})
            else:
                log.error(f"video source lost: {exc}", extra={"error": str(exc)})
            return 3
        if isinstance(exc, OSError):
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.error(f"cannot write the daemon's outputs: {self.last_error}", extra={"error": self.last_error})
            return 2
        self.last_error = "unexpected exception (see the log)"
        log.exception("lane processing failed")
        return 1

    # ------------------------------------------------------------------------------ frames
    def process(self, frame: CapturedFrame) -> None:
        """Run one frame through the pipeline and write its outputs."""
        assert self.pipeline is not None
        result = self.pipeline.process(frame.rgb, frame.t_s)
        self.frames += 1
        self.dropped += frame.dropped
        self.found += int(result.frame.found)
        self._latency.append(result.timings_ms["total"])
        self._last_result = result
        self._last_frame_at = time.monotonic()
        metrics = self.metrics
        if metrics is not None:
            metrics.observe_latency("pipeline", 1e-3 * result.timings_ms["total"])
            model_ms = result.timings_ms.get("inference")
            if model_ms is not None:
                metrics.observe_latency("model", 1e-3 * model_ms)
        wall = time.time()
        record = {"seq": self.frames, "source_frame": frame.index, "t_s": frame.t_s, "dropped": frame.dropped,
                  **frame_record(result)}
        if self.telemetry is not None:
            self.telemetry.log("/lanes/frame", record, t=wall)
            if self.config.output.foxglove_topics and self._image_gate.due(frame.t_s):
                self._publish_image(frame, wall)
        if self.jsonl is not None:
            self.jsonl.write(json.dumps(to_jsonable({"time": round(wall, 6), **record}), allow_nan=False) + "\n")
        if result.departure.changed:
            self._departure_event(result, frame)
        if self.config.output.overlay_video is not None:
            self._write_overlay(frame.rgb, result)

    def _publish_image(self, frame: CapturedFrame, wall: float) -> None:
        """``/lanes/image``: the camera frame as a Foxglove CompressedImage (JPEG) in the camera frame."""
        assert self.telemetry is not None
        out = self.config.output
        foxglove.publish(self.telemetry, "/lanes/image", "foxglove.CompressedImage",
                         foxglove.jpeg_image(wall, foxglove.FRAME_CAMERA, frame.rgb, quality=out.foxglove_image_quality,
                                             max_width=out.foxglove_image_width), wall)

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
        assert self.pipeline is not None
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
            "method": self.pipeline.method if self.pipeline is not None else None,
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
    return LanesDaemon(config, pipeline).run()


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon lanes --config FILE``."""
    return LanesDaemon.main(config_path, log_format=log_format, log_level=log_level)


if __name__ == "__main__":
    import sys

    sys.exit(module_cli("onboard.daemons.lanes", __doc__.splitlines()[0], main))
