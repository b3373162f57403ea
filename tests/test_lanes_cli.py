"""`jetbridge lanes` (images, folders, videos, eval), its errors, and the `lanes` daemon.

Real frames come from ../shared/data/lanes (read only; everything is written under tmp_path);
those tests skip where the data is absent. Videos are made in the test from frames with
cv2.VideoWriter. The SegNet method is run where its model is in the manifest; fake detectors
stand in where a test needs a detector whose answer is known.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.cli import main
from onboard.commands import lanes as lanes_command
from onboard.daemons import lanes as lanes_daemon
from onboard.perception.lanes import pipeline as pipeline_module
from onboard.perception.lanes import tusimple
from onboard.perception.lanes.calibration import Undistorter, load_camera
from onboard.perception.lanes.pipeline import LanePipeline, LanesConfig, LanesSetupError
from onboard.perception.lanes.smoothing import SmoothingConfig
from onboard.perception.lanes.topview import CAMERA_PROFILES, TopView
from onboard.perception.lanes.types import LaneBoundary, LaneFrame
from onboard.runtime.config import load_config
from onboard.runtime.models import Manifest
from onboard.runtime.telemetry import read_telemetry

ROOT = Path(__file__).resolve().parents[1]
LANES_DATA = ROOT.parent / "shared" / "data" / "lanes"
HIGHWAY = LANES_DATA / "highway_frames" / "test_images"
LABELLED = LANES_DATA / "tusimple_labelled"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"lane data not found at {path}")
    return path


def _lanes(*argv: str) -> int:
    return main(["lanes", *argv])


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _make_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    assert writer.isOpened()
    for bgr in frames:
        writer.write(bgr)
    writer.release()
    return path


def _video_frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


@pytest.fixture(scope="module")
def highway_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Eight frames: straight_lines1 shifted sideways by 0..14 px (a slow drift)."""
    bgr = cv2.imread(str(_need(HIGHWAY / "straight_lines1.jpg")))
    frames = [cv2.warpAffine(bgr, np.float32([[1, 0, 2 * k], [0, 1, 0]]), (bgr.shape[1], bgr.shape[0]),
                             borderMode=cv2.BORDER_REPLICATE) for k in range(8)]
    return _make_video(tmp_path_factory.mktemp("video") / "drive.mp4", frames)


# ------------------------------------------------------------------------------ images
def test_images_give_overlays_records_and_tusimple_predictions(tmp_path: Path) -> None:
    images = [str(_need(HIGHWAY / "straight_lines1.jpg")), str(HIGHWAY / "test3.jpg")]
    out = tmp_path / "out"
    assert _lanes(*images, "--method", "ransac", "--out", str(out), "--tusimple", str(out / "pred.json")) == 0
    for stem in ("straight_lines1", "test3"):
        overlay = cv2.imread(str(out / f"{stem}_lanes.png"))
        assert overlay is not None and overlay.shape == (720, 1280, 3)
    records = _records(out / lanes_command.JSONL_NAME)
    assert [Path(r["file"]).name for r in records] == ["straight_lines1.jpg", "test3.jpg"]
    for r in records:
        assert r["frame"] is None and r["method"] == "ransac" and r["found"]
        assert -1.0 < r["offset_m"] < 1.0  # a car driving in its lane
        assert r["radius_m"] is None or r["radius_m"] > 100.0
        assert r["left"]["top_view"][2] < r["right"]["top_view"][2]
        a, b, c = r["left"]["image"]
        y0, y1 = r["left"]["image_y_range"]
        assert 0 <= a * y1**2 + b * y1 + c < 640 <= np.polyval(r["right"]["image"], y1) < 1280
        assert y0 < y1 <= 720
        assert r["departure"] in ("none", "left", "right") and r["timings_ms"]["total"] > 0
    predictions = tusimple.read_records(out / "pred.json")
    assert len(predictions) == 2 and predictions[0].h_samples == tusimple.DEFAULT_H_SAMPLES
    for p in predictions:
        assert 2 <= len(p.lanes) <= 4 and p.run_time_ms is not None and p.run_time_ms > 0
        assert all(x == tusimple.ABSENT or 0 <= x < 1280 for lane in p.lanes for x in lane)
        assert any(x != tusimple.ABSENT for lane in p.lanes for x in lane[-10:])  # lanes near the car


def test_h_samples_from_a_label_file(tmp_path: Path) -> None:
    labels = tmp_path / "label_data.json"
    labels.write_text(json.dumps({"raw_file": "x.jpg", "lanes": [], "h_samples": list(range(240, 711, 10))}) + "\n")
    out = tmp_path / "out"
    assert _lanes(str(_need(HIGHWAY / "test1.jpg")), "--method", "ransac", "--out", str(out), "--tusimple",
                  str(out / "pred.json"), "--h-samples-from", str(labels)) == 0
    (record,) = tusimple.read_records(out / "pred.json")
    assert record.h_samples == tuple(range(240, 711, 10))


def test_a_video_gives_an_overlay_video_and_smoothed_frames(tmp_path: Path, highway_video: Path) -> None:
    out = tmp_path / "out"
    assert _lanes(str(highway_video), "--method", "ransac", "--out", str(out), "--tusimple",
                  str(out / "pred.json")) == 0
    assert _video_frame_count(out / "drive_lanes.mp4") == 8
    records = _records(out / lanes_command.JSONL_NAME)
    assert [r["frame"] for r in records] == list(range(8))
    assert [r["t_s"] for r in records] == pytest.approx([k / 10.0 for k in range(8)])
    assert all(r["found"] for r in records)
    assert {r["smoothing"] for r in records} == {"accepted"}  # a 2 px/frame drift is no jump
    # the image shifts right by 2 px a frame: the vehicle moves left in its lane, the offset falls
    offsets = [r["offset_m"] for r in records]
    assert offsets[-1] < offsets[0]
    assert [r.raw_file for r in tusimple.read_records(out / "pred.json")] == [f"{highway_video}#{k}" for k in range(8)]


def test_a_drift_to_the_left_line_raises_a_left_warning(tmp_path: Path) -> None:
    """The camera moves left by 12 top-view px (7 cm) a frame at 10 frames/s, as a lateral motion does:
    the road plane shifts in the top view and is mapped back (the sky stays). The warning comes
    from the time to line crossing while the offset is still inside the 0.6 m threshold."""
    bgr = Undistorter(load_camera("udacity"))(cv2.imread(str(_need(HIGHWAY / "straight_lines1.jpg"))))
    view = TopView(CAMERA_PROFILES["udacity"])
    frames = []
    for k in range(16):
        shift = np.array([[1.0, 0.0, 12.0 * k], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        road = cv2.warpPerspective(bgr, view.to_image_matrix @ shift @ view.to_top_matrix, (1280, 720),
                                   borderMode=cv2.BORDER_REPLICATE)
        frame = bgr.copy()
        frame[440:] = road[440:]
        frames.append(frame)
    video = _make_video(tmp_path / "drift.mp4", frames)
    out = tmp_path / "out"
    assert _lanes(str(video), "--method", "ransac", "--calibration", "none", "--out", str(out)) == 0
    records = _records(out / lanes_command.JSONL_NAME)
    assert all(r["found"] for r in records)
    offsets = [r["offset_m"] for r in records]
    assert offsets[-1] - offsets[0] < -0.6  # 15 × 7 cm = 1.04 m to the left (the smoothing lags a little)
    assert sum(b < a for a, b in itertools.pairwise(offsets)) >= 12
    assert records[0]["departure"] == "none" and records[-1]["departure"] == "left"
    first = next(r for r in records if r["departure"] != "none")
    assert first["departure"] == "left" and first["offset_m"] > -0.6 and first["ttlc_s"] < 1.0
    assert first["offset_rate_mps"] == pytest.approx(-0.7, abs=0.25)  # 0.07 m a frame × 10 frames/s


def test_segnet_method_on_a_real_frame_or_a_clear_error(tmp_path: Path, capsys) -> None:
    image = str(_need(HIGHWAY / "straight_lines2.jpg"))
    code = _lanes(image, "--method", "segnet", "--out", str(tmp_path / "out"), "--threads", "1")
    if "segnet_lanes" not in Manifest.load().names():
        assert code == 2 and "segnet_lanes" in capsys.readouterr().err
        return
    assert code == 0
    (record,) = _records(tmp_path / "out" / lanes_command.JSONL_NAME)
    assert record["method"] == "segnet" and record["found"] and -1.0 < record["offset_m"] < 1.0

    # The same model in OpenCV's DNN engine finds the same lane.
    assert _lanes(image, "--method", "segnet", "--engine", "opencv", "--out", str(tmp_path / "cv"),
                  "--threads", "1") == 0
    (on_opencv,) = _records(tmp_path / "cv" / lanes_command.JSONL_NAME)
    assert on_opencv["found"] and on_opencv["offset_m"] == pytest.approx(record["offset_m"], abs=0.01)


# ------------------------------------------------------------------------------ errors
@pytest.mark.parametrize(("argv", "message"), [
    (["missing.png", "--method", "ransac"], "not found"),
    (["{bad}", "--method", "ransac"], "cannot read image"),
    (["{good}", "--method", "hough"], "unknown method 'hough'"),
    (["{good}", "--method", "ransac", "--camera", "kitti"], "unknown camera 'kitti'"),
    (["{good}", "--method", "ransac", "--calibration", "nowhere.json"], "calibration file nowhere.json not found"),
    (["{good}", "--method", "ransac", "segnet"], "one --method"),
    (["{good}", "--method", "segnet", "--model", "nosuchnet"], "no model 'nosuchnet'"),
    (["{good}", "--method", "ransac", "--h-samples-from", "nolabels.json"], "label file"),
    (["{good}", "--method", "ransac", "--h-samples-from", "{bad}"], "not UTF-8"),
])
def test_bad_input_is_exit_2_with_a_reason(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch, argv: list[str],
                                           message: str) -> None:
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    good = tmp_path / "frame.png"
    cv2.imwrite(str(good), np.zeros((72, 128, 3), np.uint8))
    argv = [a.replace("{bad}", str(bad)).replace("{good}", str(good)) for a in argv]
    monkeypatch.chdir(tmp_path)
    assert _lanes(*argv, "--out", str(tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert err.startswith("jetbridge lanes: error:") and message in err, err


def test_out_that_is_a_file_and_overwriting_an_input_are_refused(tmp_path: Path, capsys) -> None:
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.zeros((72, 128, 3), np.uint8))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert _lanes(str(image), "--method", "ransac", "--out", str(blocker)) == 2
    assert "not a folder" in capsys.readouterr().err
    victim = tmp_path / "frame_lanes.png"
    cv2.imwrite(str(victim), np.zeros((72, 128, 3), np.uint8))
    assert _lanes(str(image), str(victim), "--method", "ransac", "--out", str(tmp_path)) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_a_frame_without_lanes_is_reported_not_an_error(tmp_path: Path) -> None:
    image = tmp_path / "grey.png"
    cv2.imwrite(str(image), np.full((720, 1280, 3), 90, np.uint8))
    out = tmp_path / "out"
    assert _lanes(str(image), "--method", "ransac", "--out", str(out), "--tusimple", str(out / "p.json")) == 0
    (record,) = _records(out / lanes_command.JSONL_NAME)
    assert not record["found"] and record["offset_m"] is None and record["departure"] == "none"


# ------------------------------------------------------------------------------ eval
class TableDetector:
    """Answers each frame with the boundaries of a table keyed by the frame's first pixel."""

    name = "table"

    def __init__(self, table: dict[int, list[np.ndarray]]) -> None:
        self.table = table

    def detect(self, image_rgb: np.ndarray) -> LaneFrame:
        boundaries = [LaneBoundary((0.0, 0.0, float(p[-1, 0])), p, len(p), 1.0)
                      for p in self.table[int(image_rgb[0, 0, 0])]]
        boundaries.sort(key=lambda b: b.image_points[-1, 0])
        ego = [b for b in boundaries if 300 < b.image_points[-1, 0] < 1000]
        left, right = (ego[0], ego[1]) if len(ego) == 2 else (None, None)
        rest = tuple(b for b in boundaries if b is not left and b is not right)
        return LaneFrame(left, right, math.inf, 0.0, 1.0, {"detect_stage": 0.1}, rest)

    def draw(self, image_rgb: np.ndarray, frame: LaneFrame) -> np.ndarray:
        return image_rgb.copy()


def test_evaluation_of_a_known_detector() -> None:
    """Frame 1: all four lanes exact. Frame 2: the ego lane exact, the neighbours missed."""
    h = tusimple.DEFAULT_H_SAMPLES
    ys = np.asarray(h, dtype=float)

    def lane(x_bottom: float, slope: float) -> list[float]:
        return [x_bottom + slope * (y - 710) for y in h]

    gt = [lane(-100, -2.0), lane(350, -0.8), lane(950, 0.8), lane(1400, 2.0)]
    for g in gt:  # labelled below y = 400 only, where the lanes stay more than 78 px apart
        for i, (x, y) in enumerate(zip(g, h, strict=True)):
            if not 0 <= x < 1280 or y < 400:
                g[i] = tusimple.ABSENT
    points = [np.column_stack([np.asarray(g), ys])[np.asarray(g) >= 0] for g in gt]
    frames = []
    for k in (1, 2):
        rgb = np.zeros((720, 1280, 3), np.uint8)
        rgb[0, 0, 0] = k
        frames.append((f"{k}.png", rgb, gt))
    detector = TableDetector({1: points, 2: points[1:3]})
    result = lanes_command.evaluate_method(LanePipeline(detector, SmoothingConfig(enabled=False)), frames, h)
    metric = result["metric"]
    assert metric["all"]["accuracy"] == pytest.approx(0.75) and metric["all"]["fn"] == pytest.approx(0.25)
    assert metric["all"]["fp"] == 0.0
    assert metric["ego"] == pytest.approx({"accuracy": 1.0, "fp": 0.0, "fn": 0.0, "images": 2, "gt_lanes": 4,
                                           "pred_lanes": 4, "found_lanes": 4})
    assert metric["neighbours"]["accuracy"] == pytest.approx(0.5) and metric["neighbours"]["fn"] == pytest.approx(0.5)
    assert set(result["latency_ms"]) >= {"detect_stage", "detect", "smooth", "departure", "total"}
    table = lanes_command.markdown_table([result])
    assert "| table | ego | 2 | 1.000 | 0.000 | 0.000 |" in table


def test_eval_on_the_labelled_frames(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _need(LABELLED)

    def no_model(config: LanesConfig, calibration: object) -> None:
        raise LanesSetupError("no model 'segnet_lanes' in the manifest")

    monkeypatch.setitem(pipeline_module.DETECTOR_FACTORIES, "segnet", no_model)
    out = tmp_path / "eval"
    assert _lanes("eval", "--method", "ransac", "segnet", "--out", str(out)) == 0
    document = json.loads((out / lanes_command.EVAL_JSON).read_text())
    assert document["unavailable"] == {"segnet": "no model 'segnet_lanes' in the manifest"}  # the others still run
    (result,) = document["results"]
    assert result["method"] == "ransac" and result["camera"] == "tusimple"
    for group in tusimple.GROUPS:
        m = result["metric"][group]
        assert m["images"] >= 1 and 0.0 <= m["accuracy"] <= 1.0 and 0.0 <= m["fp"] <= 1.0
    assert result["metric"]["all"]["images"] == 6 and result["metric"]["all"]["gt_lanes"] == 25
    assert result["metric"]["ego"]["accuracy"] > 0.5  # the method finds the ego lane's boundaries
    assert result["latency_ms"]["total"]["count"] == 6
    assert "| ransac | ego |" in (out / lanes_command.EVAL_MD).read_text()
    labels = tusimple.read_records(out / lanes_command.LABELS_NAME)
    assert [len(r.lanes) for r in labels] == [4, 4, 4, 5, 4, 4]
    assert len(tusimple.read_records(out / "ransac_predictions.json")) == 6


def test_eval_without_data_is_exit_2(tmp_path: Path, capsys) -> None:
    assert _lanes("eval", "--method", "ransac", "--data", str(tmp_path), "--out", str(tmp_path / "o")) == 2
    assert "gt_instance_image" in capsys.readouterr().err


# ------------------------------------------------------------------------------ daemon
def _daemon_config(tmp_path: Path, endpoint: str, **source: object) -> lanes_daemon.LanesDaemonConfig:
    out = tmp_path / "daemon"
    return lanes_daemon.LanesDaemonConfig(
        source=lanes_daemon.SourceConfig(endpoint=endpoint, **source),  # type: ignore[arg-type]
        lanes=LanesConfig(method="ransac", camera="udacity"),
        output=lanes_daemon.LanesOutputConfig(telemetry=out / "lanes.mcap", jsonl=out / "lanes.jsonl",
                                              overlay_video=out / "overlay.mp4", health=out / "health.json"),
    )


def test_daemon_runs_a_video_file_to_its_end(tmp_path: Path, highway_video: Path) -> None:
    config = _daemon_config(tmp_path, str(highway_video), file_pace="every_frame")
    assert lanes_daemon.run(config) == 0
    records = _records(config.output.jsonl)  # type: ignore[arg-type]
    assert [r["source_frame"] for r in records] == list(range(8))
    assert all(r["found"] and r["dropped"] == 0 for r in records)
    topics = [rec.topic for rec in read_telemetry(config.output.telemetry)]  # type: ignore[arg-type]
    assert topics.count("/lanes/frame") == 8 and "/lanes/summary" in topics
    health = json.loads(config.output.health.read_text())  # type: ignore[union-attr]
    assert health["state"] == "finalized" and health["frames"] == 8 and health["method"] == "ransac"
    assert _video_frame_count(config.output.overlay_video) == 8  # type: ignore[arg-type]


class SlowDetector:
    """A detector that takes ``delay_s`` per frame and finds nothing."""

    name = "slow"

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s

    def detect(self, image_rgb: np.ndarray) -> LaneFrame:
        time.sleep(self.delay_s)
        return LaneFrame(None, None, None, None, 0.0, {})

    def draw(self, image_rgb: np.ndarray, frame: LaneFrame) -> np.ndarray:
        return image_rgb.copy()


def test_daemon_drops_frames_rather_than_falling_behind(tmp_path: Path) -> None:
    frames = [np.full((72, 128, 3), k, np.uint8) for k in range(60)]
    video = _make_video(tmp_path / "fast.mp4", frames, fps=100.0)  # 0.6 s of video
    config = _daemon_config(tmp_path, str(video), file_pace="realtime")
    t0 = time.monotonic()
    assert lanes_daemon.run(config, pipeline=LanePipeline(SlowDetector(0.05))) == 0
    elapsed = time.monotonic() - t0
    records = _records(config.output.jsonl)  # type: ignore[arg-type]
    dropped = sum(r["dropped"] for r in records)
    assert dropped > 0 and len(records) + dropped <= 60
    assert len(records) < 30 and elapsed < 5.0  # 60 frames × 50 ms would take 3 s if none were dropped
    health = json.loads(config.output.health.read_text())  # type: ignore[union-attr]
    assert health["dropped"] == dropped


def test_daemon_exits_3_when_the_source_cannot_be_opened(tmp_path: Path, caplog) -> None:
    missing = _daemon_config(tmp_path, str(tmp_path / "none.mp4"))
    assert lanes_daemon.run(missing, pipeline=LanePipeline(SlowDetector(0.0))) == 3
    assert "not found" in caplog.text
    health = json.loads(missing.output.health.read_text())  # type: ignore[union-attr]
    assert health["state"] == "fault" and "not found" in health["last_error"]
    camera = _daemon_config(tmp_path, "/dev/video97")
    assert lanes_daemon.run(camera, pipeline=LanePipeline(SlowDetector(0.0))) == 3
    assert "cannot open camera /dev/video97" in caplog.text


def test_daemon_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    """As deployed: its own process, a video played in real time, stopped by SIGTERM."""
    frames = [cv2.imread(str(_need(HIGHWAY / "straight_lines1.jpg")))] * 20
    video = _make_video(tmp_path / "slow.mp4", frames, fps=4.0)  # 5 s of video
    out = tmp_path / "run"
    config = tmp_path / "lanes.toml"
    config.write_text(f'[source]\nendpoint = "{video}"\n\n[lanes]\nmethod = "ransac"\n\n'
                      f'[output]\njsonl = "{out}/lanes.jsonl"\nhealth = "{out}/health.json"\n'
                      f'telemetry = "{out}/lanes.mcap"\n')
    proc = subprocess.Popen([sys.executable, "-m", "onboard.daemons.lanes", "--config", str(config)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            jsonl = out / "lanes.jsonl"
            if jsonl.is_file() and jsonl.read_text().count("\n") >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "signal received" in err
    health = json.loads((out / "health.json").read_text())
    assert health["state"] == "finalized" and 2 <= health["frames"] < 20
    assert "/lanes/summary" in [r.topic for r in read_telemetry(out / "lanes.mcap")]


def test_example_config_loads_and_the_daemon_is_registered(capsys) -> None:
    config = load_config(ROOT / "docs" / "examples" / "lanes.toml", lanes_daemon.LanesDaemonConfig)
    assert config.lanes.method in ("ransac", "segnet") and config.source.live
    with pytest.raises(SystemExit) as exc:
        main(["daemon", "lanes", "--help"])
    assert exc.value.code == 0 and "--config" in capsys.readouterr().out


def test_bad_daemon_config_is_exit_2_naming_the_key(tmp_path: Path, capsys) -> None:
    config = tmp_path / "bad.toml"
    config.write_text('[lanes]\ncamera = "kitti"\n\n[source]\nendpoint = "0"\nfps = -3\n')
    assert lanes_daemon.main(config, log_format="text") == 2
    err = capsys.readouterr().err
    assert "unknown camera 'kitti'" in err and "source.fps" in err


def test_calibration_choices(tmp_path: Path) -> None:
    assert pipeline_module.resolve_calibration(LanesConfig(camera="udacity")) is not None  # the shipped one
    assert pipeline_module.resolve_calibration(LanesConfig(camera="tusimple")) is None  # none shipped
    assert pipeline_module.resolve_calibration(LanesConfig(camera="udacity", calibration="none")) is None
    broken = tmp_path / "cal.json"
    broken.write_text("{not json")
    with pytest.raises(LanesSetupError, match="cannot use calibration"):
        pipeline_module.resolve_calibration(LanesConfig(calibration=broken))
    with pytest.raises(LanesSetupError, match="not found"):
        pipeline_module.resolve_calibration(LanesConfig(calibration=tmp_path / "absent.json"))
    with pytest.raises(ValueError, match="unknown camera"):
        LanesConfig(camera="kitti")
