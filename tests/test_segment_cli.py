"""`jetbridge segment`: class maps and overlays of images, folders and videos, and its error cases.

The CamVid tests run the real model on a validation image copied into tmp_path (nothing is
written near the shared data); they skip when the data set is absent. The others use
synthetic images, so they run anywhere the model is.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from models_onnx import camvid
from onboard.cli import main
from onboard.runtime.models import Manifest

MODEL = "segnet_camvid_small"
NUM_CLASSES = 11
BASE = ["--model", MODEL, "--threads", "1"]


def _camvid_val_sample() -> camvid.Sample:
    root = camvid.default_root()
    if not (root / "val.txt").is_file():
        pytest.skip(f"CamVid not found at {root} (set JETBRIDGE_CAMVID to the CamVid folder)")
    first = (root / "val.txt").read_text().splitlines()[0].split()
    image, label = (root / p.removeprefix("/SegNet/CamVid/") for p in first)
    return camvid.Sample(image, label)


def _synthetic(height: int = 90, width: int = 120, seed: int = 0) -> np.ndarray:
    """A BGR street-like picture: grey sky band over a darker road band, plus noise."""
    rng = np.random.default_rng(seed)
    image = np.empty((height, width, 3), np.uint8)
    image[: height // 2] = (200, 180, 170)
    image[height // 2:] = (90, 80, 85)
    return np.clip(image + rng.integers(-20, 20, image.shape), 0, 255).astype(np.uint8)


def _segment(*argv: str) -> int:
    return main(["segment", *argv])


@pytest.fixture(scope="module")
def camvid_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, camvid.Sample]:
    """One run on the first CamVid val image: (input copy, output folder, the data set's sample)."""
    sample = _camvid_val_sample()
    folder = tmp_path_factory.mktemp("camvid")
    image = folder / "in" / sample.image.name
    image.parent.mkdir()
    shutil.copyfile(sample.image, image)
    out = folder / "out"
    assert _segment(str(image), *BASE, "--out", str(out)) == 0
    return image, out, sample


def test_class_map_of_a_camvid_image(camvid_run: tuple[Path, Path, camvid.Sample]) -> None:
    image, out, sample = camvid_run
    classes = cv2.imread(str(out / f"{image.stem}.png"), cv2.IMREAD_UNCHANGED)
    assert classes is not None and classes.dtype == np.uint8 and classes.ndim == 2  # 8-bit, one channel
    assert classes.shape == (360, 480)
    assert classes.max() < NUM_CLASSES
    present = np.unique(classes)
    assert len(present) >= 3, f"only classes {present}"
    label = camvid.read_label(sample.label)
    keep = label != camvid.VOID
    agreement = float((classes[keep] == label[keep]).mean())
    # A uniformly random map agrees on ~1/11 of the pixels; a constant map agrees exactly on the share of
    # its class, at most the share of the most frequent class (~0.3 on CamVid street scenes). The model
    # must beat both: this rules out a transposed, shifted or channel-swapped map as well.
    majority = np.bincount(label[keep], minlength=NUM_CLASSES).max() / keep.sum()
    assert agreement > 0.3 and agreement > majority, (agreement, majority)


def test_overlay_and_summary_of_a_camvid_image(camvid_run: tuple[Path, Path, camvid.Sample]) -> None:
    image, out, _ = camvid_run
    blended = cv2.imread(str(out / f"{image.stem}_overlay.png"), cv2.IMREAD_UNCHANGED)
    assert blended is not None and blended.shape == (360, 480, 3) and blended.dtype == np.uint8
    summary = json.loads((out / "segment_summary.json").read_text())
    assert summary["model"] == MODEL and summary["inputs"] == [str(image)] and summary["frames"] == 1
    (record,) = summary["images"]
    assert record["class_map"] == f"{image.stem}.png" and (record["height"], record["width"]) == (360, 480)
    fractions = record["class_fractions"]
    assert list(fractions) == list(camvid.CLASS_NAMES) and sum(fractions.values()) == pytest.approx(1.0)
    classes = cv2.imread(str(out / f"{image.stem}.png"), cv2.IMREAD_UNCHANGED)
    assert fractions["Road"] == pytest.approx((classes == 3).mean())
    assert summary["mean_latency_ms"]["total"] > 0 and summary["mean_latency_ms"]["infer"] > 0
    assert sorted(p.name for p in image.parent.iterdir()) == [image.name]  # nothing written beside the input


def test_overlay_is_saved_in_rgb_order(tmp_path: Path) -> None:
    """With alpha 1 the overlay is the palette colour (RGB in the manifest) of each pixel's class."""
    cv2.imwrite(str(tmp_path / "scene.png"), _synthetic())
    out = tmp_path / "out"
    assert _segment(str(tmp_path / "scene.png"), *BASE, "--out", str(out), "--alpha", "1") == 0
    classes = cv2.imread(str(out / "scene.png"), cv2.IMREAD_UNCHANGED)
    overlay_rgb = cv2.cvtColor(cv2.imread(str(out / "scene_overlay.png")), cv2.COLOR_BGR2RGB)
    palette = np.asarray(Manifest.load().entry(MODEL).info["palette_rgb"], np.uint8)
    np.testing.assert_array_equal(overlay_rgb, palette[classes])


def test_opencv_engine_gives_the_class_map_of_onnxruntime(tmp_path: Path) -> None:
    """--engine opencv runs the same file in OpenCV's DNN module: the same classes, the engine recorded."""
    cv2.imwrite(str(tmp_path / "scene.png"), _synthetic(seed=3))
    maps = {}
    for engine in ("onnxruntime", "opencv"):
        out = tmp_path / engine
        assert _segment(str(tmp_path / "scene.png"), *BASE, "--out", str(out), "--engine", engine) == 0
        assert json.loads((out / "segment_summary.json").read_text())["engine"] == engine
        maps[engine] = cv2.imread(str(out / "scene.png"), cv2.IMREAD_UNCHANGED)
    assert np.mean(maps["onnxruntime"] == maps["opencv"]) > 0.99  # float rounding may flip a boundary pixel


def test_folder_of_two_images(tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "b.jpg"), _synthetic(seed=1))
    cv2.imwrite(str(images / "a.png"), _synthetic(60, 80, seed=2))
    (images / "notes.txt").write_text("not an image")
    out = tmp_path / "out"
    assert _segment(str(images), *BASE, "--out", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "a_overlay.png", "b.png", "b_overlay.png",
                                                    "segment_summary.json"]
    assert cv2.imread(str(out / "a.png"), cv2.IMREAD_UNCHANGED).shape == (60, 80)
    assert cv2.imread(str(out / "b.png"), cv2.IMREAD_UNCHANGED).shape == (90, 120)
    summary = json.loads((out / "segment_summary.json").read_text())
    assert [r["source"] for r in summary["images"]] == [str(images / "a.png"), str(images / "b.jpg")]
    assert sorted(p.name for p in images.iterdir()) == ["a.png", "b.jpg", "notes.txt"]


def test_video_frames(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (120, 90))
    assert writer.isOpened()
    for i in range(3):
        writer.write(_synthetic(seed=i))
    writer.release()
    out = tmp_path / "out"
    assert _segment(str(video), *BASE, "--out", str(out)) == 0
    maps = sorted(p.name for p in out.glob("clip_??????.png"))
    assert maps == ["clip_000000.png", "clip_000001.png", "clip_000002.png"]
    assert all((out / f"clip_{i:06d}_overlay.png").is_file() for i in range(3))
    assert cv2.imread(str(out / maps[0]), cv2.IMREAD_UNCHANGED).shape == (90, 120)
    summary = json.loads((out / "segment_summary.json").read_text())
    assert [r["frame"] for r in summary["images"]] == [0, 1, 2] and summary["frames"] == 3


def test_progress_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("a", "b"):
        cv2.imwrite(str(tmp_path / f"{name}.png"), _synthetic(30, 40))
    assert _segment(str(tmp_path / "a.png"), str(tmp_path / "b.png"), *BASE, "--out", str(tmp_path / "o")) == 0
    err = capsys.readouterr().err
    assert "2/2 frames" in err and "frames/s" in err


# --- errors: exit status 2 and one clear line -------------------------------------------------

def _fails(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    assert _segment(*argv) == 2
    err = capsys.readouterr().err
    assert any(line.startswith("jetbridge segment: error: ") for line in err.splitlines()), err
    assert "Traceback" not in err
    return err


def test_unknown_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), _synthetic(30, 40))
    err = _fails(capsys, str(tmp_path / "a.png"), "--model", "segnet_camvid_smal", "--out", str(tmp_path / "o"))
    assert f"did you mean '{MODEL}'" in err
    assert not (tmp_path / "o").exists()


def test_missing_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _fails(capsys, str(tmp_path / "nope.png"), *BASE, "--out", str(tmp_path / "o"))
    assert "nope.png not found" in err


def test_unreadable_image_and_empty_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "broken.png").write_text("not a png")
    assert "cannot read image" in _fails(capsys, str(tmp_path / "broken.png"), *BASE, "--out", str(tmp_path / "o"))
    (tmp_path / "empty").mkdir()
    assert "no images" in _fails(capsys, str(tmp_path / "empty"), *BASE, "--out", str(tmp_path / "o"))


def test_refuses_to_overwrite_the_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), _synthetic(30, 40))
    before = image.read_bytes()
    err = _fails(capsys, str(image), *BASE, "--out", str(tmp_path))
    assert "refusing to overwrite the input" in err
    assert image.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_output_folder_not_creatable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), _synthetic(30, 40))
    (tmp_path / "file").write_text("")
    err = _fails(capsys, str(tmp_path / "a.png"), *BASE, "--out", str(tmp_path / "file"))
    assert "not a folder" in err
    err = _fails(capsys, str(tmp_path / "a.png"), *BASE, "--out", str(tmp_path / "file" / "sub"))
    assert "cannot create output folder" in err


def test_colliding_output_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), _synthetic(30, 40))
    cv2.imwrite(str(tmp_path / "a.jpg"), _synthetic(30, 40))
    err = _fails(capsys, str(tmp_path / "a.png"), str(tmp_path / "a.jpg"), *BASE, "--out", str(tmp_path / "o"))
    assert "would both write" in err


def test_help_and_console_script(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "onboard.cli", "segment", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0
    text = " ".join(run.stdout.split())
    assert all(w in text for w in ("class map", "8-bit", "_overlay.png", "segment_summary.json", "tensorrt"))
    run = subprocess.run([sys.executable, "-m", "onboard.cli", "segment", str(tmp_path / "x.png"), "--model", MODEL,
                          "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "not found" in run.stderr and "Traceback" not in run.stderr
