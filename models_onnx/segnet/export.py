"""Export a trained SegNet checkpoint to ONNX, check parity with torch, evaluate on val, record it.

    python -m models_onnx.segnet.export --checkpoint runs/segnet/w0.25_d5_180x240/best.pt \
        --name segnet_camvid --plot docs/figures/segnet_camvid_confusion.png

Writes ``models_onnx/NAME.onnx`` (one file, opset 18), ``models_onnx/parity/NAME.npz`` (a
fixed input's torch output, which the tests compare ONNX Runtime against) and the model's
manifest entry with its val metrics and training record.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models_onnx import camvid
from models_onnx.manifest_io import MANIFEST_PATH, MODELS_DIR, PARITY_SEED, parity_input, source_commit, write_entry
from models_onnx.segnet.model import SegNet, SegNetConfig, SegNetForExport, parameter_count
from onboard.perception.segmentation import Preprocessing
from onboard.runtime.models import Manifest, SessionConfig, load_model, make_session

OPSET = 18
INPUT_NAME = "image"
OUTPUT_NAME = "probabilities"
#: Output pixels kept in the parity file: every PARITY_STRIDE-th row and column.
PARITY_STRIDE = 6

def load_checkpoint(path: Path) -> tuple[SegNet, dict[str, Any]]:
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    model = SegNet(SegNetConfig(**checkpoint["config"]))
    model.load_state_dict(checkpoint["model"])
    return model.eval(), checkpoint


def export_onnx(model: SegNet, path: Path) -> None:
    """Write the probabilities graph for a batch of one at the model's input size."""
    config = model.config
    example = torch.zeros(1, 3, config.input_height, config.input_width)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(SegNetForExport(model).eval(), (example,), str(path), dynamo=True, opset_version=OPSET,
                      input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], external_data=False, verbose=False)


def check_parity(model: SegNet, onnx_path: Path, tolerance: float = 1e-4) -> dict[str, float]:
    """Torch vs ONNX Runtime on the fixed input; raises when they differ beyond ``tolerance``."""
    config = model.config
    x = parity_input((1, 3, config.input_height, config.input_width))
    with torch.no_grad():
        expected = SegNetForExport(model)(torch.from_numpy(x)).numpy()
    session = make_session(onnx_path, SessionConfig(intra_op_threads=2))
    actual = session.run(None, {INPUT_NAME: x})[0]
    max_abs = float(np.abs(actual - expected).max())
    agreement = float((actual.argmax(1) == expected.argmax(1)).mean())
    if max_abs > tolerance:
        raise RuntimeError(f"ONNX output differs from torch by {max_abs:.3g} (> {tolerance})")
    return {"max_abs_difference": max_abs, "argmax_agreement": agreement, "expected": expected}


def save_parity_file(name: str, expected: np.ndarray) -> Path:
    path = MODELS_DIR / "parity" / f"{name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, seed=np.int64(PARITY_SEED), stride=np.int64(PARITY_STRIDE),
                        input_shape=np.asarray((1, 3, *expected.shape[2:]), dtype=np.int64),
                        probabilities=expected[:, :, ::PARITY_STRIDE, ::PARITY_STRIDE].astype(np.float32),
                        classes=expected.argmax(1).astype(np.uint8))
    return path


def run_dir_record(checkpoint_path: Path) -> dict[str, Any]:
    """Training wall time and epochs from the run's last checkpoint and log."""
    record: dict[str, Any] = {}
    last = checkpoint_path.parent / "last.pt"
    if last.exists():
        state = torch.load(last, map_location="cpu", weights_only=False)["state"]
        record.update(epochs_trained=state["epoch"], train_wall_s=round(state["train_wall_s"], 1))
    return record


def segnet_entry(name: str, model: SegNet, checkpoint: dict[str, Any], checkpoint_path: Path,
                 parity: dict[str, float], file_name: str, *, postprocessing: str,
                 labels: dict[str, Any], training: dict[str, Any], data_licence: str) -> dict[str, Any]:
    """The manifest entry of an exported SegNet: graph signature, preprocessing, architecture,
    training record (``training``: data, selection… in front of the run's own record), parity.
    ``labels``: class names, palette and the like, placed after the postprocessing."""
    config = model.config
    spec = Preprocessing(config.input_height, config.input_width)
    return {
        "file": file_name,
        "opset": OPSET,
        "task": "semantic_segmentation",
        "precision": "fp32",
        "inputs": [{"name": INPUT_NAME, "shape": [1, 3, config.input_height, config.input_width],
                    "dtype": "float32"}],
        "outputs": [{"name": OUTPUT_NAME, "shape": [1, config.num_classes, config.input_height,
                                                    config.input_width], "dtype": "float32"}],
        "preprocessing": spec.as_dict(),
        "postprocessing": postprocessing,
        **labels,
        "architecture": {"family": "SegNet (max-pooling indices carried to the decoder's unpooling)",
                         **config.as_dict(), "channels": list(config.channels), "convs_per_stage": list(config.convs),
                         "parameters": parameter_count(model)},
        "training": {
            **training,
            "best_epoch": checkpoint["state"]["best_epoch"],
            **run_dir_record(checkpoint_path),
            "settings": checkpoint.get("train", {}),
            "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}",
            "commit": source_commit(),
        },
        "parity": {"max_abs_difference": parity["max_abs_difference"],
                   "argmax_agreement": parity["argmax_agreement"], "file": f"parity/{name}.npz"},
        "data_licence": data_licence,
    }


def build_entry(name: str, model: SegNet, checkpoint: dict[str, Any], checkpoint_path: Path,
                parity: dict[str, float], file_name: str) -> dict[str, Any]:
    """The manifest entry of a CamVid SegNet."""
    return segnet_entry(
        name, model, checkpoint, checkpoint_path, parity, file_name,
        postprocessing="pixel-wise softmax in the graph; probabilities resized bilinearly to the image, arg-max",
        labels={"class_names": list(camvid.CLASS_NAMES), "palette_rgb": [list(c) for c in camvid.PALETTE_RGB],
                "ignore_label": camvid.VOID},
        training={"data": "CamVid train (367 images), 11 classes, void ignored; median-frequency class weights",
                  "selection": "best val mIoU over the run's val passes"},
        data_licence=camvid.LICENCE)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="best.pt of a training run")
    parser.add_argument("--name", required=True, help="manifest name, e.g. segnet_camvid")
    parser.add_argument("--manifest", type=Path, default=MANIFEST_PATH)
    parser.add_argument("--plot", type=Path, default=None, help="confusion-matrix plot (PNG) of the val evaluation")
    parser.add_argument("--skip-eval", action="store_true", help="do not evaluate on val (no metrics recorded)")
    args = parser.parse_args(argv)

    from models_onnx.segnet.evaluate import evaluate_model, plot_confusion

    model, checkpoint = load_checkpoint(args.checkpoint)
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
    if not args.skip_eval:
        loaded = load_model(args.name, SessionConfig(intra_op_threads=2), Manifest.load(args.manifest))
        metrics = evaluate_model(loaded, "val")
        entry["metrics"] = {"camvid_val": {k: v for k, v in metrics.items() if k != "confusion"}}
        entry["metrics"]["camvid_val"]["confusion"] = metrics["confusion"]
        write_entry(args.name, entry, args.manifest)
        if args.plot:
            plot_confusion(np.asarray(metrics["confusion"]), camvid.CLASS_NAMES,
                           f"{args.name} ({model.config.tag})\nCamVid val: mIoU {100 * metrics['mean_iou']:.1f}, "
                           f"global {100 * metrics['global_accuracy']:.1f}", args.plot)
    summary = {"name": args.name, "file": str(onnx_path), "size_mb": round(size_mb, 2),
               "parity_max_abs": parity["max_abs_difference"],
               **{k: entry.get("metrics", {}).get("camvid_val", {}).get(k)
                  for k in ("global_accuracy", "class_average_accuracy", "mean_iou")}}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
