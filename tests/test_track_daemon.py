"""The track daemon: it follows a moving object through a video file (its boxes against the truth
the video was drawn with), re-initialises on a new target file, declares the target lost and found
again from the tracker's score, and refuses a configuration without a target."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.daemons.track import SourceConfig, TargetConfig, TrackDaemon, TrackDaemonConfig, TrackOutputConfig
from onboard.perception.tracking.types import Box, iou
from onboard.runtime import lifecycle
from onboard.runtime.config import ConfigError, config_from_dict, load_config
from onboard.runtime.realtime import RealtimeStatus
from onboard.runtime.telemetry import read_telemetry

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _no_realtime(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lifecycle, "apply_realtime", lambda _cfg: RealtimeStatus("other", 0, False, "test"))


def _video(path: Path, frames: int = 40) -> np.ndarray:
    """A textured 40×56 object moving over a textured 320×240 background; its boxes (frames×4)."""
    rng = np.random.default_rng(0)
    background = cv2.resize(rng.uniform(0, 255, (30, 40, 3)).astype(np.uint8), (320, 240),
                            interpolation=cv2.INTER_CUBIC)
    target = cv2.resize(rng.uniform(0, 255, (7, 5, 3)).astype(np.uint8), (40, 56), interpolation=cv2.INTER_NEAREST)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 240))
    boxes = []
    for t in range(frames):
        x, y = int(100 + 60 * np.sin(t / 10)), int(80 + 30 * np.cos(t / 8))
        frame = background.copy()
        frame[y:y + 56, x:x + 40] = target
        writer.write(frame)
        boxes.append((x, y, 40, 56))
    writer.release()
    return np.array(boxes, float)


def _config(tmp_path: Path, video: Path, target: TargetConfig) -> TrackDaemonConfig:
    return TrackDaemonConfig(
        source=SourceConfig(endpoint=str(video), file_pace="every_frame"), target=target,
        output=TrackOutputConfig(telemetry=tmp_path / "track.mcap", jsonl=tmp_path / "track.jsonl",
                                 health=tmp_path / "health.json", foxglove_image_hz=5.0))


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_the_daemon_follows_a_moving_object_through_a_video(tmp_path: Path) -> None:
    video = tmp_path / "target.mp4"
    truth = _video(video)
    target = TargetConfig(tracker="reptile-random-init", init_box=tuple(truth[0]), threads=1)
    daemon = TrackDaemon(_config(tmp_path, video, target))
    assert daemon.run() == 0, daemon.last_error
    records = _records(tmp_path / "track.jsonl")
    assert len(records) == len(truth)
    boxes = np.array([r["box"] for r in records])
    overlaps = iou(boxes, truth)  # the video's frames decode to the drawn frames, so the truth holds
    assert overlaps.mean() > 0.6, overlaps
    topics = [r.topic for r in read_telemetry(tmp_path / "track.mcap")]
    assert topics.count("/track/box") == len(truth) and topics.count("/track/image") >= 10
    events = [r.payload["event"] for r in read_telemetry(tmp_path / "track.mcap") if r.topic == "/track/event"]
    assert events[:2] == ["started", "target"] and events[-1] == "stopped"
    health = json.loads((tmp_path / "health.json").read_text())
    assert health["state"] == "finalized" and health["frames"] == len(truth) and health["tracker"]


@dataclass
class ScriptedTracker:
    """Returns the truth, with a scripted score per update; writes a new target file at one frame."""

    truth: np.ndarray
    scores: dict[int, float]
    target_file: Path | None = None
    rewrite_at: int = -1
    name: str = "scripted"
    frame: int = 0
    inits: int = 0
    last_score: float = 1.0

    def init(self, frame: np.ndarray, box: Box) -> None:
        self.inits += 1

    def update(self, frame: np.ndarray) -> Box:
        self.frame += 1
        self.last_score = self.scores.get(self.frame, 1.0)
        if self.frame == self.rewrite_at and self.target_file is not None:
            self.target_file.write_text(json.dumps({"box": [5.0, 6.0, 30.0, 40.0]}))
        return Box(*self.truth[min(self.frame, len(self.truth) - 1)])


def test_lost_after_the_configured_misses_and_found_again(tmp_path: Path) -> None:
    video = tmp_path / "target.mp4"
    truth = _video(video, 30)
    scores = {f: -1.0 for f in range(5, 15)}  # frames 5..14 miss: lost at the 4th miss, found at 15
    tracker = ScriptedTracker(truth, scores)
    target = TargetConfig(tracker="opencv-mil", init_box=tuple(truth[0]), lost_after_frames=4)
    daemon = TrackDaemon(_config(tmp_path, video, target), tracker=tracker)  # type: ignore[arg-type]
    assert daemon.run() == 0, daemon.last_error
    events = [(r.payload["event"], r.payload.get("source_frame")) for r in read_telemetry(tmp_path / "track.mcap")
              if r.topic == "/track/event"]
    assert ("lost", 8) in events and ("found", 15) in events
    lost = [r["lost"] for r in _records(tmp_path / "track.jsonl")]
    assert lost[8:15] == [True] * 7 and not any(lost[:8]) and not any(lost[15:])


def test_a_new_target_file_reinitialises_the_tracker(tmp_path: Path) -> None:
    video = tmp_path / "target.mp4"
    truth = _video(video, 20)
    target_file = tmp_path / "target.json"
    target_file.write_text(json.dumps({"box": list(truth[0])}))
    tracker = ScriptedTracker(truth, {}, target_file=target_file, rewrite_at=6)
    target = TargetConfig(tracker="opencv-mil", target_file=target_file)
    daemon = TrackDaemon(_config(tmp_path, video, target), tracker=tracker)  # type: ignore[arg-type]
    assert daemon.run() == 0, daemon.last_error
    targets = [r.payload for r in read_telemetry(tmp_path / "track.mcap")
               if r.topic == "/track/event" and r.payload["event"] == "target"]
    assert tracker.inits == 2 and [t["box"] for t in targets] == [list(truth[0]), [5.0, 6.0, 30.0, 40.0]]


@pytest.mark.parametrize(("target", "message"), [
    ({}, "needs init_box"),
    ({"init_box": [1, 2, 0, 5]}, "init_box must be"),
    ({"init_box": [1, 2, 3]}, "init_box must be"),
    ({"init_box": [1, 2, 30, 40], "tracker": "kcf"}, "unknown tracker 'kcf'"),
])
def test_bad_target_configuration_is_a_config_error(target: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_dict({"source": {"endpoint": "v.mp4"}, "target": target}, TrackDaemonConfig)


def test_the_example_configuration_loads_and_the_daemon_is_registered() -> None:
    from onboard.cli import DAEMONS

    config = load_config(ROOT / "docs" / "examples" / "track.toml", TrackDaemonConfig)
    assert config.target.target_file is not None and "track" in DAEMONS
    assert (ROOT / "docs/examples/track.toml").read_text() == \
        (ROOT / "onboard/deploy/examples/track.toml").read_text()


def test_a_missing_video_is_exit_3(tmp_path: Path) -> None:
    target = TargetConfig(tracker="reptile-random-init", init_box=(1.0, 1.0, 10.0, 10.0), threads=1)
    daemon = TrackDaemon(_config(tmp_path, tmp_path / "none.mp4", target))
    assert daemon.run() == 3 and "not found" in (daemon.last_error or "")
