"""`jetbridge track` and `jetbridge track eval`: OpenCV's trackers on a synthetic OTB sequence and on
Football1, the output files, the error cases and the help.

The synthetic data (a bright square moving over a textured background) is written into
tmp_path; the shared OTB data and the NanoTrack files are only read, and the tests that need
them skip where they are absent.
"""

from __future__ import annotations

import json
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.commands import track
from onboard.perception.tracking.opencv_trackers import default_nanotrack_dir, nanotrack_files
from onboard.perception.tracking.otb import read_boxes
from onboard.perception.tracking.types import TrackerError

ROOT = Path(__file__).resolve().parents[1]
FRAMES, WIDTH, HEIGHT, SIDE = 20, 160, 120, 24


def _nanotrack_present() -> bool:
    try:
        nanotrack_files(default_nanotrack_dir())
    except TrackerError:
        return False
    return True


NANO = _nanotrack_present()
needs_nano = pytest.mark.skipif(not NANO, reason=f"NanoTrack v2 files not found in {default_nanotrack_dir()}")


def _track(*argv: str) -> int:
    return track.main(list(argv))


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines, "nothing on stderr"
    return lines[-1]


def _square_frames() -> tuple[list[np.ndarray], np.ndarray]:
    """BGR frames of a bright square moving over a smooth random texture, and its 0-based boxes."""
    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (HEIGHT, WIDTH, 3)).astype(np.uint8), (0, 0), 2.0)
    background = (texture.astype(np.float32) * 0.5 + 40).astype(np.uint8)
    frames, boxes = [], []
    for i in range(FRAMES):
        x, y = 20 + 4 * i, 20 + 2 * i
        frame = background.copy()
        frame[y:y + SIDE, x:x + SIDE] = (40, 230, 250)
        frame[y + 8:y + 16, x + 8:x + 16] = (20, 20, 200)  # a mark inside, so it is not a flat patch
        frames.append(frame)
        boxes.append([x, y, SIDE, SIDE])
    return frames, np.array(boxes, np.float64)


@pytest.fixture(scope="module")
def synthetic_otb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An OTB folder with one sequence, `square` (tab-separated ground truth, 1-based)."""
    data = tmp_path_factory.mktemp("otb")
    img = data / "square" / "img"
    img.mkdir(parents=True)
    frames, boxes = _square_frames()
    for i, frame in enumerate(frames):
        assert cv2.imwrite(str(img / f"{i + 1:04d}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (data / "square" / "groundtruth_rect.txt").write_text(
        "".join(f"{x + 1:.0f}\t{y + 1:.0f}\t{w:.0f}\t{h:.0f}\n" for x, y, w, h in boxes))
    return data


@pytest.fixture(scope="module")
def synthetic_eval(synthetic_otb: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("eval")
    trackers = ["opencv-mil", "opencv-nano"] if NANO else ["opencv-mil"]
    assert _track("eval", "--data", str(synthetic_otb), "--out", str(out), "--tracker", *trackers,
                  "--threads", "1") == 0
    return out, json.loads((out / "eval.json").read_text())


def test_eval_writes_boxes_report_and_table(synthetic_eval: tuple[Path, dict]) -> None:
    out, report = synthetic_eval
    for name, entry in report["trackers"].items():
        boxes = read_boxes(out / name / "square.txt")
        assert boxes.shape == (FRAMES, 4) and boxes[0].tolist() == [20, 20, SIDE, SIDE]  # frame 1 = the given box
        row = entry["sequences"]["square"]
        assert row["frames"] == FRAMES and row["failures"] == 0
        assert 0.0 <= row["auc"] <= 1.0 and 0.0 <= row["precision_20"] <= 1.0 and row["fps"] > 0
        assert entry["mean"]["auc"] == pytest.approx(row["auc"])
        assert len(row["success_curve"]) == 21 and len(row["precision_curve"]) == 51
    assert report["versions"]["opencv"] == cv2.__version__ and report["machine"]["cores"] >= 1
    assert report["sequences"] == {"square": FRAMES}
    table = (out / "eval.md").read_text()
    assert "| opencv-mil | square | 20 |" in table and "**mean**" in table
    pytest.importorskip("matplotlib")
    assert all((out / name).stat().st_size > 0 for name in track.PLOT_NAMES)


def test_mil_follows_the_square(synthetic_eval: tuple[Path, dict]) -> None:
    row = synthetic_eval[1]["trackers"]["opencv-mil"]["sequences"]["square"]
    assert row["precision_20"] > 0.8, row


@needs_nano
def test_nano_tracks_the_square(synthetic_eval: tuple[Path, dict]) -> None:
    row = synthetic_eval[1]["trackers"]["opencv-nano"]["sequences"]["square"]
    assert row["auc"] > 0.5 and row["precision_20"] > 0.9, row


@needs_nano
def test_football1_with_nanotrack_in_its_regression_band(tmp_path: Path) -> None:
    data = track.default_data_dir()
    if not (data / "Football1" / "groundtruth_rect.txt").is_file():
        pytest.skip(f"OTB Football1 not found in {data} (set JETBRIDGE_OTB_DATA)")
    assert _track("eval", "--data", str(data), "--sequence", "Football1", "--tracker", "opencv-nano",
                  "--out", str(tmp_path)) == 0
    row = json.loads((tmp_path / "eval.json").read_text())["trackers"]["opencv-nano"]["sequences"]["Football1"]
    assert row["frames"] == 74  # the ground truth's 74 boxes, not the folder's 81 images
    # A regression band around the value measured when this test was written (AUC 0.736, P@20 1.0 with
    # OpenCV 5.1): it catches a changed metric or tracker, it is not a quality bar.
    assert row["auc"] == pytest.approx(0.736, abs=0.1)
    assert row["precision_20"] >= 0.9


def test_football1_with_the_reptile_tracker_in_its_regression_band(tmp_path: Path) -> None:
    data = track.default_data_dir()
    if not (data / "Football1" / "groundtruth_rect.txt").is_file():
        pytest.skip(f"OTB Football1 not found in {data} (set JETBRIDGE_OTB_DATA)")
    assert _track("eval", "--data", str(data), "--sequence", "Football1", "--tracker", "reptile",
                  "--out", str(tmp_path), "--threads", "2") == 0
    row = json.loads((tmp_path / "eval.json").read_text())["trackers"]["reptile"]["sequences"]["Football1"]
    # A regression band around the value measured when the head was shipped (AUC 0.660, P@20 0.932;
    # the tracker is seeded, so the figure moves only with the code, the models or the libraries).
    assert row["auc"] == pytest.approx(0.660, abs=0.08) and row["precision_20"] >= 0.8
    assert row["failures"] == 0 and np.isfinite(row["update_p50_ms"])


def test_an_unavailable_tracker_is_reported_and_the_others_run(synthetic_otb: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert _track("eval", "--data", str(synthetic_otb), "--out", str(tmp_path), "--tracker", "opencv-csrt",
                  "opencv-mil") == 0
    err = capsys.readouterr().err
    assert "opencv-csrt unavailable" in err or "opencv-csrt" not in err  # contrib builds do have CSRT
    report = json.loads((tmp_path / "eval.json").read_text())
    assert "opencv-mil" in report["trackers"]
    if "opencv-csrt" in report["unavailable"]:
        assert "opencv-contrib" in report["unavailable"]["opencv-csrt"]


def _eval_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    assert _track("eval", *argv) == 2
    line = _error_line(capsys)
    assert line.startswith("jetbridge track eval: error: ")
    return line


def test_eval_errors_are_exit_2_with_a_reason(synthetic_otb: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    out = str(tmp_path / "out")
    assert "no data folder" in _eval_error(capsys, "--data", str(tmp_path / "missing"), "--out", out)
    monkeypatch.setenv("JETBRIDGE_OTB_DATA", str(tmp_path / "also-missing"))
    assert "also-missing" in _eval_error(capsys, "--out", out)
    (tmp_path / "empty").mkdir()
    assert "no OTB sequences" in _eval_error(capsys, "--data", str(tmp_path / "empty"), "--out", out)
    line = _eval_error(capsys, "--data", str(synthetic_otb), "--tracker", "kcf", "--out", out)
    assert "'kcf'" in line and "opencv-mil" in line
    line = _eval_error(capsys, "--data", str(synthetic_otb), "--sequence", "Basketball", "--out", out)
    assert "'Basketball'" in line and "known: square" in line
    line = _eval_error(capsys, "--data", str(synthetic_otb), "--tracker", "opencv-csrt", "--out", out)
    assert "no tracker available" in line
    if NANO:
        line = _eval_error(capsys, "--data", str(synthetic_otb), "--tracker", "opencv-nano", "--nanotrack-dir",
                           str(tmp_path), "--out", out)
        assert "no tracker available" in line
    assert not (tmp_path / "out").exists()  # nothing written before the inputs are known good


def test_a_bad_sequence_file_is_exit_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "seq" / "img").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "seq" / "img" / "0001.jpg"), np.zeros((20, 20, 3), np.uint8))
    (tmp_path / "seq" / "groundtruth_rect.txt").write_text("1,1,5,5\n1;1;5;5\n")
    line = _eval_error(capsys, "--data", str(tmp_path), "--out", str(tmp_path / "out"), "--tracker", "opencv-mil")
    assert "groundtruth_rect.txt line 2" in line


def test_unreadable_sequence_image_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "seq" / "img").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "seq" / "img" / "0001.jpg"), np.zeros((20, 20, 3), np.uint8))
    (tmp_path / "seq" / "img" / "0002.jpg").write_bytes(b"garbage")
    (tmp_path / "seq" / "groundtruth_rect.txt").write_text("1,1,5,5\n1,1,5,5\n")
    line = _eval_error(capsys, "--data", str(tmp_path), "--out", str(tmp_path / "out"), "--tracker", "opencv-mil")
    assert "cannot read image" in line and "0002.jpg" in line


# ------------------------------------------------------------------------------------ track INPUT
@pytest.fixture(scope="module")
def square_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    for i, frame in enumerate(_square_frames()[0]):
        assert cv2.imwrite(str(folder / f"f{i:03d}.png"), frame)
    return folder


@pytest.fixture(scope="module")
def square_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("video") / "square.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for frame in _square_frames()[0]:
        writer.write(frame)
    writer.release()
    return path


def _check_run(out: Path, tracker: str) -> np.ndarray:
    boxes = read_boxes(out / track.BOXES_NAME)
    assert boxes.shape == (FRAMES, 4) and boxes[0].tolist() == [20, 20, SIDE, SIDE]
    assert (out / track.BOXES_NAME).read_text().startswith("21.00,21.00,24.00,24.00\n")  # 1-based on file
    summary = json.loads((out / track.SUMMARY_NAME).read_text())
    assert summary["tracker"] == tracker and summary["frames"] == FRAMES and summary["fps"] > 0
    capture = cv2.VideoCapture(str(out / track.OVERLAY_NAME))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    assert count == FRAMES
    return boxes


def test_track_a_folder_of_images(square_folder: Path, tmp_path: Path) -> None:
    # A seeded tracker: OpenCV's MIL draws from a process-wide random state, so its boxes here
    # depended on how many MIL trackers the process had run before (21–29 px off in some orders).
    assert _track(str(square_folder), "--init", "20,20,24,24", "--out", str(tmp_path), "--tracker",
                  "reptile-random-init") == 0
    boxes = _check_run(tmp_path, "reptile-random-init")
    truth = _square_frames()[1]
    centre = boxes[:, :2] + boxes[:, 2:] / 2 - truth[:, :2] - truth[:, 2:] / 2
    assert np.hypot(*centre.T).max() < 20


@needs_nano
def test_track_a_video_with_nanotrack(square_video: Path, tmp_path: Path) -> None:
    assert _track(str(square_video), "--init", "20,20,24,24", "--out", str(tmp_path)) == 0  # default tracker
    boxes = _check_run(tmp_path, "opencv-nano")
    assert abs(boxes[-1, 0] - (20 + 4 * (FRAMES - 1))) < 8


@pytest.mark.parametrize(("init", "reason"), [
    ("20,20,24", "expected four numbers"),
    ("a,b,c,d", "expected four numbers"),
    ("20,20,0,24", "width and height must be > 0"),
    ("20,20,24,-3", "width and height must be > 0"),
    ("150,20,24,24", "inside the first frame (160×120 px)"),
    ("-1,20,24,24", "inside the first frame"),
])
def test_bad_init_is_exit_2(square_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], init: str,
                            reason: str) -> None:
    assert _track(str(square_folder), "--init", init, "--out", str(tmp_path / "out"), "--tracker",
                  "opencv-mil") == 2
    line = _error_line(capsys)
    assert line.startswith("jetbridge track: error: --init") and reason in line
    assert not (tmp_path / "out").exists()


def test_bad_inputs_are_exit_2(square_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    init = ["--init", "20,20,24,24", "--out", str(tmp_path / "out")]
    assert _track(str(tmp_path / "nothing.mp4"), *init) == 2
    assert "not found" in _error_line(capsys)
    (tmp_path / "empty").mkdir()
    assert _track(str(tmp_path / "empty"), *init) == 2
    assert "no images" in _error_line(capsys)
    (tmp_path / "note.txt").write_text("x")
    assert _track(str(tmp_path / "note.txt"), *init) == 2
    assert "neither a folder of images nor a video" in _error_line(capsys)
    assert _track(str(square_folder), *init, "--tracker", "kcf") == 2
    assert "unknown tracker 'kcf'" in _error_line(capsys)
    broken = tmp_path / "broken"
    broken.mkdir()
    cv2.imwrite(str(broken / "0001.png"), _square_frames()[0][0])
    (broken / "0002.png").write_bytes(b"not a png")
    assert _track(str(broken), *init, "--tracker", "opencv-mil") == 2
    line = _error_line(capsys)
    assert line.startswith("jetbridge track: error: cannot read image") and "0002.png" in line


# ------------------------------------------------------------------------------------ help, plugin
@pytest.mark.parametrize(("argv", "phrases"), [
    ([], ["INPUT --init", "track eval", "IoU > t", "boxes.txt"]),
    (["eval"], ["--sequence", "IoU > t", "eval.json", "plots.png", "JETBRIDGE_OTB_DATA"]),
    (["video.mp4"], ["--init", "0-based", "overlay.mp4", "summary.json"]),
])
def test_help_at_each_level(capsys: pytest.CaptureFixture[str], argv: list[str], phrases: list[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _track(*argv, "--help")
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert all(p in text for p in phrases), text


def test_the_command_is_a_declared_plugin(capsys: pytest.CaptureFixture[str]) -> None:
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["jetbridge.commands"]
    assert declared["track"] == "onboard.commands.track:register"
    if "track" not in {ep.name for ep in entry_points(group="jetbridge.commands")}:
        pytest.skip("this install's metadata predates the track entry point (reinstall the project)")
    from onboard.cli import main

    with pytest.raises(SystemExit):
        main(["track", "--help"])
    assert "track eval" in capsys.readouterr().out


def test_track_train_is_the_models_plugin(capsys: pytest.CaptureFixture[str]) -> None:
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    assert declared["jetbridge.track_commands"]["train"] == "models_onnx.tracking.train:main"
    if "train" not in {ep.name for ep in entry_points(group=track.TRACK_PLUGINS)}:
        assert _track("train", "--help") == 2
        assert "not in this install" in capsys.readouterr().err
        return
    with pytest.raises(SystemExit) as exc:
        _track("train", "--help")
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("usage: jetbridge track train")


# ------------------------------------------------------------------------------------ registry, models
def test_registry_names_and_unknown_tracker() -> None:
    from onboard.perception.tracking.registry import TRACKERS, make_tracker

    assert set(TRACKERS) == {"reptile", "reptile-random-init", "reptile-no-long-term", "reptile-no-bbox-regression",
                             "opencv-nano", "opencv-mil", "opencv-csrt"}
    with pytest.raises(TrackerError, match=r"unknown tracker 'kcf'; known: reptile, reptile-random-init, "):
        make_tracker("kcf")
    assert make_tracker("opencv-mil").name == "opencv-mil"


def test_reptile_and_its_ablations_by_name() -> None:
    from onboard.perception.tracking.registry import TrackerOptions, make_tracker

    options = TrackerOptions(threads=1)
    assert make_tracker("reptile-random-init", options).name == "reptile-random-init"
    if not (ROOT / "models_onnx" / "tracker_head_reptile.npz").is_file():
        for name in ("reptile", "reptile-no-long-term", "reptile-no-bbox-regression"):
            with pytest.raises(TrackerError, match=r"meta-learned head .* is not there"):
                make_tracker(name, options)
        return
    ablation = make_tracker("reptile-no-long-term", options)
    assert ablation.name == "reptile-no-long-term" and not ablation.config.long_term_updates  # type: ignore[attr-defined]
    assert not make_tracker("reptile-no-bbox-regression", options).config.bbox_regression  # type: ignore[attr-defined]
    assert make_tracker("reptile", options).name == "reptile"


def test_csrt_needs_contrib() -> None:
    from onboard.perception.tracking.opencv_trackers import make_csrt

    if hasattr(cv2, "TrackerCSRT_create") or hasattr(cv2, "TrackerCSRT"):
        pytest.skip("this OpenCV has the contrib modules")
    with pytest.raises(TrackerError, match="opencv-contrib"):
        make_csrt()


def test_nanotrack_files_are_checked_by_hash(tmp_path: Path) -> None:
    with pytest.raises(TrackerError, match=r"nanotrack_backbone_sim_v2\.onnx not found"):
        nanotrack_files(tmp_path)
    for name in ("nanotrack_backbone_sim_v2.onnx", "nanotrack_head_sim_v2.onnx"):
        (tmp_path / name).write_bytes(b"not the network")
    with pytest.raises(TrackerError, match=r"SHA-256 .* expected 530bdd0cd00f19af"):
        nanotrack_files(tmp_path)


def test_plots_are_skipped_without_matplotlib(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if not installed
    curves = {"x": (np.zeros(21), np.zeros(51))}
    assert track._plots(tmp_path, curves, {"x": (0.0, 0.0)}) is False
    err = capsys.readouterr().err.strip()
    assert "`sim` extra" in err and len(err.splitlines()) == 1
    assert not any((tmp_path / name).exists() for name in track.PLOT_NAMES)
