"""Build the tracker's feature model: NanoTrack's published backbone (frozen, Apache-2.0) with an
ONNX RoiAlign after it, so one crop runs through the backbone once and every candidate box is pooled
from that one feature map inside the same graph (as RT-MDNet does).

    python -m models_onnx.tracking.features [--nanotrack-dir DIR] [--variant v2|v3]

writes ``models_onnx/tracker_features_<variant>.onnx``, its parity case and its manifest entry.
Graph: ``crop`` 1×3×255×255 float32 (BGR, 0..255, the search crop NanoTrack was trained on) and
``rois`` K×4 float32 (x1, y1, x2, y2 in crop pixels) → ``feature_map`` 1×C×16×16 (stride 16) and
``pooled`` K×C×5×5 (RoiAlign, half-pixel coordinates, average of 2×2 samples a bin).
The parity case: the pooled features of the graph against the numpy reference RoIAlign
(``onboard.perception.tracking.roi_align``) on the original backbone file's output.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from models_onnx.manifest_io import MODELS_DIR, PARITY_SEED, source_commit, write_entry
from onboard.perception.tracking.features import CROP_SIZE, POOLED, SAMPLING_RATIO, STRIDE

# the geometry the onboard pooler feeds and reads (one definition, onboard.perception.tracking.features)
OPSET = 16  # RoiAlign's coordinate_transformation_mode
#: the published files and the first 16 hex digits of their SHA-256 (../shared/models/nanotrack/README.md)
BACKBONES = {"v2": ("nanotrack_backbone_sim_v2.onnx", "530bdd0cd00f19af", 48),
             "v3": ("nanotrack_backbone_v3.onnx", "50be1320abf93848", 96)}
DEFAULT_NANOTRACK_DIR = MODELS_DIR.parent.parent / "shared" / "models" / "nanotrack"

if TYPE_CHECKING:
    import onnx


def model_name(variant: str) -> str:
    return f"tracker_features_{variant}"


def backbone_path(nanotrack_dir: Path, variant: str) -> Path:
    """The published backbone file, its hash checked."""
    file, sha_prefix, _ = BACKBONES[variant]
    path = nanotrack_dir / file
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (the published NanoTrack files; --nanotrack-dir)")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if not digest.startswith(sha_prefix):
        raise ValueError(f"{path}: SHA-256 {digest[:16]}…, expected {sha_prefix}… (not the published file)")
    return path


def build(backbone: Path, out: Path) -> onnx.ModelProto:
    """The backbone graph with RoiAlign appended; written to ``out``."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(str(backbone))
    graph = model.graph
    (image_input,) = graph.input
    (map_output,) = graph.output
    channels = map_output.type.tensor_type.shape.dim[1].dim_value
    old_in, old_out = image_input.name, map_output.name
    for node in graph.node:  # the public names: crop → … → feature_map
        node.input[:] = ["crop" if n == old_in else "feature_map" if n == old_out else n for n in node.input]
        node.output[:] = ["feature_map" if n == old_out else n for n in node.output]
    image_input.name, map_output.name = "crop", "feature_map"
    rois = helper.make_tensor_value_info("rois", TensorProto.FLOAT, ["candidates", 4])
    pooled = helper.make_tensor_value_info("pooled", TensorProto.FLOAT, ["candidates", channels, POOLED, POOLED])
    graph.input.append(rois)
    graph.node.extend([
        helper.make_node("Shape", ["rois"], ["rois_shape"], start=0, end=1),
        helper.make_node("ConstantOfShape", ["rois_shape"], ["roi_batch_indices"],
                         value=helper.make_tensor("zero", TensorProto.INT64, [1], [0])),
        helper.make_node("RoiAlign", ["feature_map", "rois", "roi_batch_indices"], ["pooled"], mode="avg",
                         output_height=POOLED, output_width=POOLED, sampling_ratio=SAMPLING_RATIO,
                         spatial_scale=1.0 / STRIDE, coordinate_transformation_mode="half_pixel"),
    ])
    graph.output.append(pooled)
    graph.name = "tracker_features"
    del model.opset_import[:]
    model.opset_import.append(helper.make_opsetid("", OPSET))
    model.producer_name = "jetbridge models_onnx.tracking.features"
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(out))
    return model


def parity_inputs(seed: int = PARITY_SEED) -> tuple[np.ndarray, np.ndarray]:
    """The parity case's crop (1×3×255×255, 0..255) and 16 boxes, one past the crop's corner."""
    rng = np.random.default_rng(seed)
    crop = rng.uniform(0.0, 255.0, (1, 3, CROP_SIZE, CROP_SIZE)).astype(np.float32)
    centres = rng.uniform(40.0, 215.0, (16, 2))
    sizes = rng.uniform(20.0, 120.0, (16, 2))
    rois = np.concatenate([centres - sizes / 2, centres + sizes / 2], axis=1).astype(np.float32)
    rois[0] = (-30.0, -30.0, 60.0, 50.0)  # past the crop's corner: the border rule
    return crop, rois


def parity_case(backbone: Path, built: Path, seed: int = PARITY_SEED) -> dict[str, np.ndarray]:
    """Fixed crop and boxes; the graph's pooled features against the reference on the original file."""
    import onnxruntime as ort

    from onboard.perception.tracking.roi_align import roi_align

    crop, rois = parity_inputs(seed)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    original = ort.InferenceSession(str(backbone), options, providers=["CPUExecutionProvider"])
    feature_map = original.run(None, {original.get_inputs()[0].name: crop})[0]
    session = ort.InferenceSession(str(built), options, providers=["CPUExecutionProvider"])
    graph_map, graph_pooled = session.run(["feature_map", "pooled"], {"crop": crop, "rois": rois})
    reference = roi_align(feature_map[0], rois, POOLED, 1.0 / STRIDE, SAMPLING_RATIO)
    return {"seed": np.int64(seed), "rois": rois,
            "feature_map_max_abs_difference": np.abs(graph_map - feature_map).max(),
            "pooled_reference": reference, "pooled_max_abs_difference": np.abs(graph_pooled - reference).max()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models_onnx.tracking.features", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nanotrack-dir", type=Path, default=DEFAULT_NANOTRACK_DIR, metavar="DIR",
                        help="folder of the published NanoTrack ONNX files")
    parser.add_argument("--variant", choices=sorted(BACKBONES), default="v2",
                        help="NanoTrack backbone: v2 (48 channels, the pair OpenCV's TrackerNano runs) or v3 (96)")
    args = parser.parse_args(argv)
    backbone = backbone_path(args.nanotrack_dir, args.variant)
    name = model_name(args.variant)
    out = MODELS_DIR / f"{name}.onnx"
    model = build(backbone, out)
    parity = parity_case(backbone, out)
    parity_file = f"parity/{name}.npz"
    np.savez_compressed(MODELS_DIR / parity_file, **parity)
    channels = BACKBONES[args.variant][2]
    write_entry(name, {
        "file": out.name,
        "opset": OPSET,
        "task": "tracking_features",
        "precision": "fp32",
        "inputs": [{"name": "crop", "shape": [1, 3, CROP_SIZE, CROP_SIZE], "dtype": "float32"},
                   {"name": "rois", "shape": ["candidates", 4], "dtype": "float32"}],
        "outputs": [{"name": "feature_map", "shape": [1, channels, CROP_SIZE // STRIDE + 1, CROP_SIZE // STRIDE + 1],
                     "dtype": "float32"},
                    {"name": "pooled", "shape": ["candidates", channels, POOLED, POOLED], "dtype": "float32"}],
        "preprocessing": {"color_order": "BGR", "scale": "none (0..255)", "input_height": CROP_SIZE,
                          "input_width": CROP_SIZE, "layout": "NCHW float32",
                          "crop": "square search region around the last box, side sqrt((w+p)(h+p))·255/127 with "
                                  "p = (w+h)/2 (NanoTrack's), padded with the frame's mean colour"},
        "postprocessing": f"pooled: RoiAlign of every candidate (x1, y1, x2, y2 in crop pixels) to {POOLED}×{POOLED} "
                          f"bins, spatial scale 1/{STRIDE}, half-pixel coordinates, {SAMPLING_RATIO}×{SAMPLING_RATIO} "
                          "samples a bin, average",
        "class_names": [],
        "architecture": {"family": f"NanoTrack backbone {args.variant} (MobileNetV3-style), frozen, + ONNX RoiAlign",
                         "channels": channels, "stride": STRIDE, "pooled": POOLED, "nodes": len(model.graph.node)},
        "training": {"data": "none here: NanoTrack's published backbone, trained for tracking by its authors; "
                             "this graph adds RoiAlign and changes no weight",
                     "source": f"HonglinChu/SiamTrackers NanoTrack/models/{BACKBONES[args.variant][0]} "
                               f"(SHA-256 {BACKBONES[args.variant][1]}…)",
                     "commit": source_commit()},
        "parity": {"file": parity_file, "reference": "numpy RoIAlign (onboard.perception.tracking.roi_align) on the "
                                                     "original backbone file's feature map",
                   "pooled_max_abs_difference": float(parity["pooled_max_abs_difference"]),
                   "feature_map_max_abs_difference": float(parity["feature_map_max_abs_difference"])},
        "metrics": {},
        "data_licence": "weights: Apache License 2.0, NanoTrack (HonglinChu); licence text in "
                        "models_onnx/LICENSE.nanotrack",
    })
    print(f"wrote {out} ({out.stat().st_size} bytes); pooled max |graph - reference| = "
          f"{float(parity['pooled_max_abs_difference']):.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
