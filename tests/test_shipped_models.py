"""Every model shipped in models_onnx/: manifest complete, file small, ONNX Runtime output = torch's at export."""

from __future__ import annotations

import numpy as np
import pytest

from models_onnx.manifest_io import MODELS_DIR, parity_input
from onboard.runtime.models import Manifest, SessionConfig, load_model

MANIFEST = Manifest.load(MODELS_DIR)
NAMES = MANIFEST.names()
REQUIRED = ("file", "sha256", "opset", "inputs", "outputs", "preprocessing", "class_names", "training", "metrics",
            "data_licence", "task", "precision")


def test_manifest_lists_models() -> None:
    assert "segnet_camvid" in NAMES or "segnet_camvid_small" in NAMES


@pytest.mark.parametrize("name", NAMES)
def test_entry_is_complete_and_file_is_small(name: str) -> None:
    entry = MANIFEST.entry(name)
    missing = [key for key in REQUIRED if key not in entry.info]
    assert not missing, f"{name} lacks {missing}"
    assert entry.info["training"].get("commit"), "training commit not recorded"
    assert entry.path.stat().st_size < 30e6
    assert entry.info["size_bytes"] == entry.path.stat().st_size
    if entry.variant_of is not None:
        assert entry.variant_of in NAMES


@pytest.mark.parametrize("name", [n for n in NAMES if "parity" in MANIFEST.entry(n).info
                                  and MANIFEST.entry(n).info["task"] == "semantic_segmentation"])
def test_onnx_runtime_reproduces_the_torch_output_recorded_at_export(name: str) -> None:
    entry = MANIFEST.entry(name)
    parity = np.load(MODELS_DIR / entry.info["parity"]["file"])
    assert int(parity["seed"]) >= 0
    x = parity_input(tuple(parity["input_shape"]), int(parity["seed"]))
    model = load_model(entry, SessionConfig(intra_op_threads=1))
    probabilities = model.run({entry.inputs[0].name: x})[entry.outputs[0].name]
    stride = int(parity["stride"])
    np.testing.assert_allclose(probabilities[:, :, ::stride, ::stride], parity["probabilities"], atol=1e-4)
    assert (probabilities.argmax(1) == parity["classes"]).mean() > 0.999


@pytest.mark.parametrize("name", [n for n in NAMES if MANIFEST.entry(n).variant_of])
def test_reduced_precision_variant_agrees_with_its_base_on_a_camvid_frame(name: str) -> None:
    from models_onnx import camvid
    from onboard.perception.segmenter import Segmenter

    try:
        sample = camvid.list_split("val")[0]
    except FileNotFoundError as exc:
        pytest.skip(f"CamVid not available: {exc}")
    image = camvid.read_image_rgb(sample.image)
    entry = MANIFEST.entry(name)
    reduced = Segmenter(load_model(entry, SessionConfig(intra_op_threads=1))).segment(image).classes
    base = Segmenter(load_model(entry.variant_of, SessionConfig(intra_op_threads=1), MANIFEST)).segment(image).classes
    # Quantisation moves decisions only near class boundaries on a real frame.
    assert (reduced == base).mean() > 0.85


@pytest.mark.parametrize("name", [n for n in NAMES if MANIFEST.entry(n).info["task"] == "tracking_features"])
def test_tracker_features_pool_as_the_numpy_roi_align_on_the_published_backbone(name: str) -> None:
    """The graph's pooled features = the reference RoIAlign on its own feature map, and = the features
    recorded at build time from the original NanoTrack file."""
    from models_onnx.tracking.features import POOLED, SAMPLING_RATIO, STRIDE, parity_inputs
    from onboard.perception.tracking.roi_align import roi_align

    entry = MANIFEST.entry(name)
    parity = np.load(MODELS_DIR / entry.info["parity"]["file"])
    crop, rois = parity_inputs(int(parity["seed"]))
    np.testing.assert_array_equal(rois, parity["rois"])
    model = load_model(entry, SessionConfig(intra_op_threads=1))
    outputs = model.run({"crop": crop, "rois": rois})
    np.testing.assert_allclose(outputs["pooled"], parity["pooled_reference"], atol=1e-4)
    reference = roi_align(outputs["feature_map"][0], rois, POOLED, 1.0 / STRIDE, SAMPLING_RATIO)
    np.testing.assert_allclose(outputs["pooled"], reference, atol=1e-4)
    assert float(parity["pooled_max_abs_difference"]) < 1e-4
