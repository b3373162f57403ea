"""The ``track`` daemon: one object followed through a camera or a video (system 4).

The source is the lanes daemon's (``[source]``: a camera, a stream URL or a video file; a camera is
read on its own thread keeping only the newest frame, so a slow tracker drops frames instead of
falling behind). The target: ``[target] init_box`` (x, y, w, h in px of the first frame) and/or
``target_file``, a JSON file ``{"box": [x, y, w, h]}`` that a ground station or a detector writes;
each new version of it (its modification time) re-initialises the tracker on the next frame.
Without a target the daemon reads frames and waits.

Outputs per frame: ``/track/box`` (box, score where the tracker gives one, latency, dropped
frames), ``/track/event`` (started, target set, lost, found again, stopped), ``/track/image`` (the
frame with the box drawn, Foxglove CompressedImage, at ``output.foxglove_image_hz``), the same
records as JSON lines (``output.jsonl``) and an overlay video. The target counts as lost after
``lost_after_frames`` frames in a row with a score ≤ 0 (the reptile tracker's) or a box OpenCV
reports lost. Exit codes as the lanes daemon: 0 stopped or end of the video, 1 unexpected, 2
configuration or tracker set-up, 3 the source cannot be opened or stops delivering frames.
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from core.logging import get_logger
from onboard.daemons.lanes import CapturedFrame, FrameFeed, LanesOutputConfig, SourceConfig, SourceError
from onboard.perception.tracking.registry import TRACKERS, TrackerOptions, make_tracker
from onboard.perception.tracking.types import Box, Tracker, TrackerError
from onboard.runtime import foxglove
from onboard.runtime.config import bounded
from onboard.runtime.daemon import module_cli
from onboard.runtime.lifecycle import LifecycleDaemon, Phase
from onboard.runtime.loop import LoopTick
from onboard.runtime.metrics import MetricsConfig, MetricsSample

log = get_logger("jetbridge.track")

LATENCY_WINDOW = 100


@dataclass(frozen=True)
class TargetConfig:
    """The tracker (a name of ``onboard.perception.tracking.registry``) and where the target comes from;
    the reptile trackers' feature model runs as ``model``, ``engine``, ``threads``, ``providers`` say
    (``jetbridge bench --select`` and ``deploy install`` write the fastest that agrees here)."""

    tracker: str = "reptile"
    init_box: tuple[float, ...] | None = None
    target_file: Path | None = None
    threads: int = bounded(2, ge=0, le=64, doc="tracker threads (0 = one per core)")
    seed: int = 0
    lost_after_frames: int = bounded(10, ge=1, le=10_000, doc="frames in a row without the target: lost")
    nanotrack_dir: Path | None = None
    model: str = "tracker_features_v2"
    engine: str = "onnxruntime"
    providers: tuple[str, ...] = ("cpu",)

    def __post_init__(self) -> None:
        from onboard.runtime.models import ENGINES

        if self.tracker not in TRACKERS:
            raise ValueError(f"unknown tracker {self.tracker!r}; known: {', '.join(TRACKERS)}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if not self.providers:
            raise ValueError("providers must name at least one execution provider")
        if self.init_box is not None and (len(self.init_box) != 4 or min(self.init_box[2:]) <= 1.0
                                          or not np.isfinite(self.init_box).all()):
            raise ValueError(f"init_box must be [x, y, w, h] with w, h > 1 px, got {list(self.init_box)}")


@dataclass(frozen=True)
class TrackOutputConfig(LanesOutputConfig):
    """The lanes daemon's outputs (telemetry, health, JSON lines, overlay video, the camera image on
    Foxglove), here for the tracker's records and ``/track/image``."""


@dataclass(frozen=True)
class TrackDaemonConfig:
    source: SourceConfig = field(default_factory=SourceConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    output: TrackOutputConfig = field(default_factory=TrackOutputConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self) -> None:
        if self.target.init_box is None and self.target.target_file is None:
            raise ValueError("[target] needs init_box (the first frame's box) and/or target_file")


def read_target_file(path: Path) -> Box:
    """The box of a target file (``{"box": [x, y, w, h]}``, px); ValueError naming what is wrong."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        x, y, w, h = (float(v) for v in data["box"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"target file {path}: expected {{\"box\": [x, y, w, h]}} ({exc})") from exc
    if not (w > 1 and h > 1 and np.isfinite([x, y, w, h]).all()):
        raise ValueError(f"target file {path}: w and h must be > 1 px, got {[x, y, w, h]}")
    return Box(x, y, w, h)


class TrackDaemon(LifecycleDaemon[TrackDaemonConfig]):
    """The tracker on the one lifecycle: configure builds the tracker and opens the source; each step
    takes the newest frame, (re)initialises on a new target, updates and writes the outputs."""

    name = "track"
    config_type = TrackDaemonConfig

    def __init__(self, config: TrackDaemonConfig, tracker: Tracker | None = None) -> None:
        super().__init__(config)
        self._given_tracker = tracker
        self.tracker: Tracker | None = None
        self.source_fps = 30.0
        self.frames = 0
        self.dropped = 0
        self.tracked = 0
        self.lost_events = 0
        self.box: Box | None = None
        self.lost = False
        self._misses = 0
        self._pending: Box | None = Box(*config.target.init_box) if config.target.init_box else None
        self._target_mtime: float | None = None
        self.feed: FrameFeed | None = None
        self._latency: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._jsonl: TextIO | None = None
        self._video: cv2.VideoWriter | None = None
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._last_frame_at: float | None = None
        self._image_gate = foxglove.RateGate(config.output.foxglove_image_hz)

    # ------------------------------------------------------------------------------ lifecycle
    def on_configure(self) -> None:
        out, target = self.config.output, self.config.target
        for path in (out.jsonl, out.overlay_video):
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(out.jsonl, "w", encoding="utf-8") if out.jsonl is not None else None  # noqa: SIM115
        self.tracker = self._given_tracker or make_tracker(
            target.tracker, TrackerOptions(threads=target.threads, nanotrack_dir=target.nanotrack_dir,
                                           seed=target.seed, model=target.model, engine=target.engine,
                                           providers=target.providers))
        self.feed = FrameFeed(self.config.source)
        self.source_fps = self.feed.fps

    def on_activate(self) -> None:
        src, feed = self.config.source, self.feed
        assert feed is not None and self.tracker is not None
        feed.start()
        self._t0, self._cpu0 = time.monotonic(), time.process_time()
        log.info("running", extra={"endpoint": src.endpoint, "live": src.live, "fps": self.source_fps,
                                   "tracker": self.tracker.name})
        self._event("started", endpoint=src.endpoint, tracker=self.tracker.name, fps=self.source_fps)

    def step(self, tick: LoopTick | None) -> bool | None:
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
                log.info("tracker stopped", extra=summary)
                self._event("stopped", **summary)
                if self.telemetry is not None:
                    self.telemetry.log("/track/summary", summary)
        finally:
            if self._jsonl is not None:
                self._jsonl.close()
                self._jsonl = None

    def health_fields(self) -> dict[str, Any]:
        return self.summary() if self.feed is not None and self.feed.started else {}

    def metrics_sample(self, sample: MetricsSample) -> None:
        sample.counter("frames_processed", "Frames run through the tracker.", self.frames)
        sample.counter("frames_dropped", "Frames dropped behind a slower tracker.", self.dropped)
        sample.counter("target_lost", "Times the target was lost.", self.lost_events)
        last = self._last_frame_at
        sample.sensor_age("camera", None if last is None else time.monotonic() - last)

    def on_error(self, exc: Exception, phase: Phase) -> int:
        if isinstance(exc, TrackerError):
            self.last_error = str(exc)
            log.error(f"cannot set up the tracker: {exc}", extra={"error": str(exc)})
            return 2
        if isinstance(exc, SourceError):
            self.last_error = str(exc)
            log.error(f"video source {'unavailable' if phase == 'configure' else 'lost'}: {exc}",
                      extra={"endpoint": self.config.source.endpoint, "error": str(exc)})
            return 3
        if isinstance(exc, OSError):
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.error(f"cannot write the daemon's outputs: {self.last_error}", extra={"error": self.last_error})
            return 2
        self.last_error = "unexpected exception (see the log)"
        log.exception("tracking failed")
        return 1

    # ------------------------------------------------------------------------------ frames
    def _poll_target_file(self) -> None:
        path = self.config.target.target_file
        if path is None:
            return
        try:
            mtime = path.stat().st_mtime
        except OSError:
            return  # not written yet
        if mtime == self._target_mtime:
            return
        self._target_mtime = mtime
        try:
            self._pending = read_target_file(path)
        except ValueError as exc:
            log.warning(str(exc), extra={"target_file": str(path)})

    def process(self, frame: CapturedFrame) -> None:
        """Initialise on a new target or follow it in ``frame``; write the frame's outputs."""
        assert self.tracker is not None
        self._poll_target_file()
        self.frames += 1
        self.dropped += frame.dropped
        self._last_frame_at = time.monotonic()
        started = time.perf_counter()
        score: float | None = None
        if self._pending is not None:
            height, width = frame.rgb.shape[:2]
            box = self._pending.clipped(width, height)
            self._pending = None
            self.tracker.init(frame.rgb, box)
            self.box, self.lost, self._misses = box, False, 0
            self._event("target", box=list(box.as_tuple()), source_frame=frame.index)
        elif self.box is not None:
            lost_before = getattr(self.tracker, "lost", None)
            self.box = self.tracker.update(frame.rgb)
            score = getattr(self.tracker, "last_score", None)
            missed = (score is not None and not score > 0.0) or (
                lost_before is not None and getattr(self.tracker, "lost", lost_before) > lost_before)
            self._misses = self._misses + 1 if missed else 0
            if not self.lost and self._misses >= self.config.target.lost_after_frames:
                self.lost = True
                self.lost_events += 1
                log.warning("target lost", extra={"source_frame": frame.index})
                self._event("lost", source_frame=frame.index)
            elif self.lost and self._misses == 0:
                self.lost = False
                log.info("target found again", extra={"source_frame": frame.index})
                self._event("found", source_frame=frame.index)
            self.tracked += int(not self.lost)
        latency_ms = 1e3 * (time.perf_counter() - started)
        self._latency.append(latency_ms)
        if self.metrics is not None:
            self.metrics.observe_latency("tracker", 1e-3 * latency_ms)
        wall = time.time()
        record = {"seq": self.frames, "source_frame": frame.index, "t_s": frame.t_s, "dropped": frame.dropped,
                  "box": None if self.box is None else [round(v, 2) for v in self.box.as_tuple()],
                  "score": None if score is None or not np.isfinite(score) else round(float(score), 4),
                  "lost": self.lost, "latency_ms": round(latency_ms, 3)}
        if self.telemetry is not None:
            self.telemetry.log("/track/box", record, t=wall)
            if self.config.output.foxglove_topics and self._image_gate.due(frame.t_s):
                out = self.config.output
                foxglove.publish(self.telemetry, "/track/image", "foxglove.CompressedImage",
                                 foxglove.jpeg_image(wall, foxglove.FRAME_CAMERA, self._drawn(frame.rgb),
                                                     quality=out.foxglove_image_quality,
                                                     max_width=out.foxglove_image_width), wall)
        if self._jsonl is not None:
            self._jsonl.write(json.dumps(to_jsonable({"time": round(wall, 6), **record}), allow_nan=False) + "\n")
        if self.config.output.overlay_video is not None:
            self._write_overlay(frame.rgb)

    def _drawn(self, rgb: np.ndarray) -> np.ndarray:
        if self.box is None:
            return rgb
        out = rgb.copy()
        x, y, w, h = (round(v) for v in self.box.as_tuple())
        cv2.rectangle(out, (x, y), (x + w, y + h), (255, 64, 64) if self.lost else (64, 255, 64), 2)
        return out

    def _write_overlay(self, rgb: np.ndarray) -> None:
        overlay = self._drawn(rgb)
        if self._video is None:
            path = self.config.output.overlay_video
            assert path is not None
            height, width = overlay.shape[:2]
            self._video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"),
                                          self.config.output.overlay_fps or self.source_fps, (width, height))
            if not self._video.isOpened():
                raise OSError(f"cannot write the overlay video {path}")
        self._video.write(cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))

    def _event(self, event: str, **fields: Any) -> None:
        if self.telemetry is not None:
            self.telemetry.log("/track/event", {"event": event, **fields})

    def summary(self) -> dict[str, Any]:
        latency = np.asarray(self._latency, dtype=float)
        p50, p95 = (np.percentile(latency, [50.0, 95.0]) if latency.size else (None, None))
        wall = time.monotonic() - self._t0
        return {
            "tracker": self.tracker.name if self.tracker is not None else None,
            "frames": self.frames, "dropped": self.dropped, "tracked": self.tracked, "lost": self.lost,
            "lost_events": self.lost_events,
            "fps": round(self.frames / wall, 2) if wall > 0 and self.frames else None,
            "latency_p50_ms": None if p50 is None else round(float(p50), 2),
            "latency_p95_ms": None if p95 is None else round(float(p95), 2),
            "box": None if self.box is None else [round(v, 2) for v in self.box.as_tuple()],
            "cpu_percent": round(100.0 * (time.process_time() - self._cpu0) / wall, 1) if wall >= 1.0 else None,
            "last_error": self.last_error,
        }


def main(config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Entry point of ``jetbridge daemon track --config FILE``."""
    return TrackDaemon.main(config_path, log_format=log_format, log_level=log_level)


if __name__ == "__main__":
    import sys

    sys.exit(module_cli("onboard.daemons.track", __doc__.splitlines()[0], main))
