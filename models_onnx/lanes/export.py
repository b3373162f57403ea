"""Export the lane-marking SegNet to ONNX, check parity, evaluate, time it, and record its manifest entry.

    python -m models_onnx.lanes.export --checkpoint runs/lanes/w0.125_d4_176x320/best.pt \
        --name segnet_lanes --overlays runs/lanes/overlays

Writes ``models_onnx/NAME.onnx`` (opset 18, batch norm folded), ``models_onnx/parity/NAME.npz``
and the manifest entry: preprocessing, classes, architecture, training record, the lane-class
metrics of the exported model run through the onboard ``Segmenter`` (the labelled TuSimple frames
at 1280×720 and the rendered validation set), and latency on this machine (the model alone, two
threads, and the whole SegNet lane method per stage on a 1280×720 highway frame).
``--overlays`` also writes the predicted masks and lanes on the real frames, to look at.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models_onnx.lanes.render import RenderSettings
from models_onnx.lanes.train import (
    CLASS_NAMES,
    LANE,
    PALETTE_RGB,
    default_tusimple_root,
    load_tusimple,
    render_validation_set,
    score_lane_probabilities,
)
from models_onnx.manifest_io import MANIFEST_PATH, write_entry
from models_onnx.segnet.export import (
    check_parity,
    export_onnx,
    load_checkpoint,
    save_parity_file,
    segnet_entry,
)
from models_onnx.segnet.model import SegNet
from onboard.perception.segmenter import Segmenter
from onboard.runtime.bench_models import BenchSettings, LatencyStats, bench_model, machine_info
from onboard.runtime.models import LoadedModel, Manifest, SessionConfig, load_model

DATA_LICENCE = ("trained only on roads rendered by models_onnx.lanes.render (no third-party data); validated on "
                "the six labelled TuSimple frames (research use), which were never trained on")


def highway_frames_root() -> Path:
    return default_tusimple_root().parent / "highway_frames"


def build_entry(name: str, model: SegNet, checkpoint: dict[str, Any], checkpoint_path: Path,
                parity: dict[str, float], file_name: str) -> dict[str, Any]:
    """The manifest entry of the lane-marking SegNet."""
    return segnet_entry(
        name, model, checkpoint, checkpoint_path, parity, file_name,
        postprocessing="pixel-wise softmax in the graph; the lane_marking probability resized bilinearly to "
                       "the 1280×720 working frame and thresholded (SegnetLaneConfig.threshold)",
        labels={"class_names": list(CLASS_NAMES), "palette_rgb": [list(c) for c in PALETTE_RGB]},
        training={
            "data": "procedurally rendered roads with exact lane-marking masks (models_onnx.lanes.render): straight "
                    "and curved, 2-4 lanes, dashed/solid/double/dotted, white and yellow, shadows, glare, night, "
                    "cars, barriers; a pool re-rendered in part every epoch",
            "classes": "background, lane_marking; cross-entropy with median-frequency weights to the power "
                       f"{checkpoint.get('train', {}).get('balance_power')}",
            "selection": "best rendered-val F1 of the lane class over the epochs (TuSimple not used for selection)",
        },
        data_licence=DATA_LICENCE)


def onnx_predictor(model: LoadedModel) -> Callable[[np.ndarray], np.ndarray]:
    """N×H×W×3 uint8 RGB → N×h×w lane probabilities at the model's input size, through the onboard runner."""
    segmenter = Segmenter(model)

    def predict(images: np.ndarray) -> np.ndarray:
        return np.stack([segmenter.infer(segmenter.preprocess(image))[LANE] for image in images])

    return predict


def evaluate(model: LoadedModel, val_renders: int, supersample: int) -> dict[str, Any]:
    """Lane-class scores of the exported model on TuSimple (when present) and the rendered val set."""
    spec = Segmenter(model).spec
    metrics: dict[str, Any] = {}
    predict = onnx_predictor(model)
    try:
        images, masks, names = load_tusimple()
        metrics["tusimple_labelled"] = {**score_lane_probabilities(predict, images, masks), "frames": len(names),
                                        "scored_at": "1280x720, probabilities resized bilinearly, threshold 0.5, "
                                                     "tolerance 2 px"}
    except FileNotFoundError as exc:
        print(f"TuSimple evaluation skipped: {exc}", file=sys.stderr)
    settings = RenderSettings(spec.input_height, spec.input_width, supersample)
    val_images, val_masks = render_validation_set(val_renders, settings)
    metrics["rendered_val"] = {**score_lane_probabilities(predict, val_images, val_masks), "renders": val_renders,
                               "scored_at": f"{spec.input_height}x{spec.input_width}, threshold 0.5, tolerance 2 px"}
    return metrics


def _stats(values_ms: list[float]) -> dict[str, float]:
    p50, p95, p99 = np.percentile(np.asarray(values_ms), [50, 95, 99])
    return {"p50_ms": round(float(p50), 2), "p95_ms": round(float(p95), 2), "p99_ms": round(float(p99), 2)}


def method_latency(model: LoadedModel, frame_rgb: np.ndarray, iterations: int, camera: str = "udacity"
                   ) -> dict[str, Any]:
    """Per-stage p50/p95/p99 (ms) of the SegNet lane method on one frame, repeated."""
    from onboard.perception.lanes.calibration import CAMERAS_DIR, CameraCalibration
    from onboard.perception.lanes.segnet_method import SegnetLaneDetector
    from onboard.perception.lanes.topview import CAMERA_PROFILES

    path = CAMERAS_DIR / f"{camera}.json"
    calibration = CameraCalibration.load(path) if path.is_file() else None
    detector = SegnetLaneDetector(model, None, CAMERA_PROFILES[camera], calibration)
    for _ in range(10):
        detector.detect(frame_rgb)
    stages: dict[str, list[float]] = {}
    totals: list[float] = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        frame = detector.detect(frame_rgb)
        totals.append(1e3 * (time.perf_counter() - t0))
        for stage, ms in frame.timings_ms.items():
            stages.setdefault(stage, []).append(ms)
    total = _stats(totals)
    return {"frame": f"{frame_rgb.shape[0]}x{frame_rgb.shape[1]}", "camera": camera, "iterations": iterations,
            "total": {**total, "fps": round(1e3 / float(np.mean(totals)), 1)},
            "stages": {k: _stats(v) for k, v in stages.items()}}


def latency(model_name: str, manifest: Manifest, iterations: int) -> dict[str, Any]:
    settings = BenchSettings(models=(model_name,), threads=(2,), warmup=10, iterations=iterations)
    model = load_model(model_name, SessionConfig(intra_op_threads=2), manifest)
    stats: LatencyStats = bench_model(model, settings)[0]
    info = machine_info()
    record: dict[str, Any] = {
        "machine": f"{info.get('cpu_model') or platform.processor()}, {info['cpu_usable']} usable cores, "
                   f"onnxruntime {info['onnxruntime']}",
        "command": f"python -m models_onnx.lanes.export (bench_model, 2 threads, {iterations} frames)",
        "model_threads_2": {"p50_ms": round(stats.p50_ms, 2), "p95_ms": round(stats.p95_ms, 2),
                            "p99_ms": round(stats.p99_ms, 2), "fps": round(stats.fps, 1)},
    }
    frame_path = highway_frames_root() / "test_images" / "test1.jpg"
    if frame_path.is_file():
        frame = cv2.cvtColor(cv2.imread(str(frame_path)), cv2.COLOR_BGR2RGB)
        record["segnet_lane_method_threads_2"] = {"image": frame_path.name, **method_latency(model, frame,
                                                                                              iterations)}
    return record


def write_overlays(model: LoadedModel, out: Path) -> int:
    """Mask and lane overlays of the real frames (TuSimple labelled and the highway frames)."""
    from onboard.perception.lanes.calibration import CAMERAS_DIR, CameraCalibration
    from onboard.perception.lanes.segnet_method import SegnetLaneDetector
    from onboard.perception.lanes.topview import CAMERA_PROFILES

    out.mkdir(parents=True, exist_ok=True)
    root = default_tusimple_root()
    sources = [(p, "tusimple") for p in sorted((root / "image").glob("*.png"))]
    sources += [(p, "udacity") for p in sorted((highway_frames_root() / "test_images").glob("*.jpg"))]
    sources += [(p, "tusimple") for p in sorted((highway_frames_root() / "unlabelled_tusimple").glob("*.jpg"))]
    detectors: dict[str, SegnetLaneDetector] = {}
    for path, camera in sources:
        if camera not in detectors:
            calibration_path = CAMERAS_DIR / f"{camera}.json"
            calibration = CameraCalibration.load(calibration_path) if calibration_path.is_file() else None
            detectors[camera] = SegnetLaneDetector(model, None, CAMERA_PROFILES[camera], calibration)
        detector = detectors[camera]
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        frame = detector.detect(image)
        masked = detector.draw_mask(image)
        lanes = detector.draw(image, frame)
        both = np.vstack([masked, lanes])
        cv2.imwrite(str(out / f"{path.parent.name}_{path.stem}.jpg"), cv2.cvtColor(both, cv2.COLOR_RGB2BGR))
    return len(sources)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="best.pt of a lane training run")
    parser.add_argument("--name", default="segnet_lanes", help="manifest name (default segnet_lanes)")
    parser.add_argument("--manifest", type=Path, default=MANIFEST_PATH)
    parser.add_argument("--val-renders", type=int, default=200, help="rendered validation samples")
    parser.add_argument("--iterations", type=int, default=200, help="timed frames for the latency figures")
    parser.add_argument("--overlays", type=Path, default=None, help="folder for overlays of the real frames")
    args = parser.parse_args(argv)

    model, checkpoint = load_checkpoint(args.checkpoint)
    if model.config.num_classes != len(CLASS_NAMES):
        raise SystemExit(f"{args.checkpoint} is not a {len(CLASS_NAMES)}-class lane model")
    file_name = f"{args.name}.onnx"
    onnx_path = args.manifest.parent / file_name
    export_onnx(model, onnx_path)
    size_mb = onnx_path.stat().st_size / 1e6
    if size_mb > 30:
        raise SystemExit(f"{onnx_path} is {size_mb:.1f} MB, over the 30 MB limit for a model file")
    parity = check_parity(model, onnx_path)
    save_parity_file(args.name, parity.pop("expected"))
    entry = build_entry(args.name, model, checkpoint, args.checkpoint, parity, file_name)
    write_entry(args.name, entry, args.manifest)

    manifest = Manifest.load(args.manifest)
    loaded = load_model(args.name, SessionConfig(intra_op_threads=2), manifest)
    supersample = int(checkpoint.get("train", {}).get("supersample", 2))
    entry["metrics"] = evaluate(loaded, args.val_renders, supersample)
    entry["metrics"]["latency_cpu"] = latency(args.name, manifest, args.iterations)
    write_entry(args.name, entry, args.manifest)
    if args.overlays:
        count = write_overlays(loaded, args.overlays)
        print(f"wrote {count} overlays to {args.overlays}", file=sys.stderr)
    summary = {"name": args.name, "file": str(onnx_path), "size_mb": round(size_mb, 2),
               "parity_max_abs": parity["max_abs_difference"], "metrics": entry["metrics"]}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
