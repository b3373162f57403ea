"""The runtime selection: agreement measures on known cases, the chooser, the OpenCV engine against
onnxruntime, `jetbridge bench --select` writing a lanes configuration, and `jetbridge deploy install`
selecting on the machine it installs on (shown by `jetbridge status`). Timings are never compared
with thresholds; the runs use the smallest model of the manifest (segnet_lanes) and few inferences."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from onboard.cli import main
from onboard.commands import deploy, status
from onboard.daemons.lanes import LanesDaemonConfig
from onboard.perception.lanes.pipeline import LanePipeline
from onboard.runtime import select_runtime as sr
from onboard.runtime.bench_models import LatencyStats
from onboard.runtime.config import load_config
from onboard.runtime.models import Manifest, ModelEntry, ModelError, SessionConfig, TensorSpec, load_model

ROOT = Path(__file__).resolve().parents[1]
SMALLEST = "segnet_lanes"


def _scores_with_flips(shape: tuple[int, int, int, int], flips: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Reference class scores N×C×H×W and a copy whose arg-max differs at exactly ``flips`` pixels."""
    rng = np.random.default_rng(seed)
    reference = rng.uniform(0.0, 1.0, size=shape).astype(np.float32)
    candidate = reference.copy()
    _, c, h, w = shape
    for index in rng.choice(h * w, size=flips, replace=False):
        y, x = divmod(int(index), w)
        top = int(np.argmax(reference[0, :, y, x]))
        candidate[0, (top + 1) % c, y, x] = reference[0, top, y, x] + 0.5  # another class now leads
    return candidate, reference


def _segmentation_entry(classes: int = 3) -> ModelEntry:
    return ModelEntry(name="seg", path=Path("seg.onnx"), sha256="0" * 64, opset=18,
                      inputs=(TensorSpec("image", (1, 3, 10, 10), "float32"),),
                      outputs=(TensorSpec("probabilities", (1, classes, 10, 10), "float32"),),
                      info={"task": "semantic_segmentation", "class_names": [f"c{i}" for i in range(classes)]})


def test_label_agreement_and_relative_error_known_answers() -> None:
    candidate, reference = _scores_with_flips((1, 3, 10, 10), flips=7)
    assert sr.label_agreement(candidate, reference) == pytest.approx(0.93)
    assert sr.label_agreement(reference, reference) == 1.0
    ref = np.array([0.0, 1.0, 2.0])  # range 2: an error of 0.01 is 0.005 of it
    assert sr.relative_error(ref + np.array([0.0, 0.01, 0.0]), ref) == pytest.approx(0.005)
    assert sr.relative_error(np.array([np.nan, 1.0, 2.0]), ref) == np.inf
    with pytest.raises(ValueError, match="shapes differ"):
        sr.label_agreement(candidate[:, :2], reference)


def test_judge_applies_the_thresholds_per_precision() -> None:
    entry, settings = _segmentation_entry(), sr.SelectSettings()
    few, reference = _scores_with_flips((1, 3, 10, 10), flips=1)  # 0.99 of the labels agree
    many, _ = _scores_with_flips((1, 3, 10, 10), flips=5)  # 0.95
    ref = [{"probabilities": reference}]
    fp32 = sr.judge(entry, "fp32", [{"probabilities": few}], ref, settings)
    assert fp32.label_agreement == pytest.approx(0.99) and not fp32.agrees  # the flipped scores moved by > 1e-3
    assert "relative error" in fp32.reason
    int8 = sr.judge(entry, "int8", [{"probabilities": few}], ref, settings)
    assert int8.agrees and int8.reason == ""  # int8: label agreement alone
    int8_many = sr.judge(entry, "int8", [{"probabilities": many}], ref, settings)
    assert not int8_many.agrees and "label agreement 0.9500 < 0.99" in int8_many.reason
    close = sr.judge(entry, "fp32", [{"probabilities": reference + 1e-5}], ref, settings)
    assert close.agrees and close.label_agreement == 1.0


def _result(engine: str, p50: float | None, agrees: bool, status: str = sr.OK) -> sr.CandidateResult:
    spec = sr.CandidateSpec("m", "m", "fp32", engine, "cpu", 1)
    latency = None if p50 is None else LatencyStats(10, p50, p50, p50, p50, p50, p50, 1000.0 / p50)
    return sr.CandidateResult(spec, status, "" if agrees else "label agreement 0.9 < 0.99", latency, 1.0, 0.0, agrees)


def test_the_fastest_agreeing_candidate_wins() -> None:
    slow, fast = _result("onnxruntime", 30.0, True), _result("opencv", 20.0, True)
    faster_but_wrong = _result("onnxruntime", 10.0, False)
    unsupported = _result("opencv", None, False, sr.NOT_SUPPORTED)
    assert sr.choose([slow, faster_but_wrong, fast, unsupported]) is fast
    assert sr.choose([slow, faster_but_wrong]) is slow
    with pytest.raises(sr.SelectionError, match="no candidate of m agrees with its fp32 reference"):
        sr.choose([faster_but_wrong, unsupported])


def test_candidates_cover_variants_providers_threads_and_engines() -> None:
    manifest = Manifest.load()
    [(reference, members)] = sr.model_groups(manifest, ["segnet_camvid_int8"])  # a variant stands for its base
    assert reference.name == "segnet_camvid" and [m.name for m in members] == ["segnet_camvid", "segnet_camvid_int8"]
    specs = sr.candidate_specs(members, sr.SelectSettings(threads=(1, 2, 4)),
                               ["CUDAExecutionProvider", "CPUExecutionProvider"])
    listed = [(s.model, s.engine, s.provider, s.threads, why is None) for s, why in specs]
    base = "segnet_camvid"
    assert listed[:6] == [(base, "onnxruntime", "cpu", 1, True), (base, "onnxruntime", "cpu", 2, True),
                          (base, "onnxruntime", "cpu", 4, True), (base, "onnxruntime", "cuda", 4, True),
                          (base, "onnxruntime", "tensorrt", 4, False), (base, "opencv", "cpu", 1, True)]
    assert len(specs) == 2 * 8 and specs[8][0].precision == "int8"
    assert specs[3][0].providers == ("cuda", "cpu") and specs[5][0].providers == ("cpu",)
    with pytest.raises(ModelError, match="no model 'segnet_nope'"):
        sr.model_groups(manifest, ["segnet_nope"])
    with pytest.raises(ValueError, match="engines"):
        sr.SelectSettings(engines=("tvm",))


def test_the_opencv_engine_gives_onnxruntimes_outputs() -> None:
    entry = Manifest.load().entry(SMALLEST)
    feeds = sr.fixed_inputs(entry, 1, seed=3)[0]
    ort_model = load_model(entry, SessionConfig(intra_op_threads=1))
    cv_model = load_model(entry, SessionConfig(intra_op_threads=1, engine="opencv"))
    assert cv_model.providers == ("OpenCVDNN-CPU",)
    want, got = ort_model.run(feeds)["probabilities"], cv_model.run(feeds)["probabilities"]
    assert got.shape == want.shape == (1, 2, 176, 320) and got.dtype == np.float32
    assert np.abs(got - want).max() < 1e-4
    assert sr.label_agreement(got, want) > 0.999
    with pytest.raises(ValueError, match="engine must be one of"):
        SessionConfig(engine="tvm")


def test_the_scene_frames_are_fixed_and_differ_by_seed() -> None:
    a, b = sr.scene_frame(90, 120, seed=1), sr.scene_frame(90, 120, seed=2)
    assert a.shape == (90, 120, 3) and a.dtype == np.uint8
    assert np.array_equal(a, sr.scene_frame(90, 120, seed=1)) and not np.array_equal(a, b)
    assert a[:10].mean() > a[-10:].mean()  # a bright sky over a dark road


def test_bench_select_writes_the_choice_into_a_lanes_config(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    example = (ROOT / "docs/examples/lanes.toml").read_text()
    config, choice = tmp_path / "lanes.toml", tmp_path / "choice.json"
    config.write_text(example)
    # one candidate (OpenCV, one thread), so the choice is known: what is checked is where it lands
    rc = main(["bench", "--select", "--quick", "--engines", "opencv", "--threads", "1", "--iterations", "3",
               "--write-config", str(config), "--choice-out", str(choice)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "segnet_lanes  opencv" in out and "choice segnet_lanes: segnet_lanes opencv fp32 cpu x1" in out
    assert "select: 1/1 segnet_lanes opencv fp32 cpu x1" in err  # progress on stderr
    loaded = load_config(config, LanesDaemonConfig)
    assert (loaded.lanes.engine, loaded.lanes.threads, loaded.lanes.providers) == ("opencv", 1, ("cpu",))
    assert loaded.metrics.runtime_choice == choice and loaded.source == load_config(
        ROOT / "docs/examples/lanes.toml", LanesDaemonConfig).source
    text = config.read_text()
    changed = {"model", "engine", "threads", "providers", "runtime_choice"}
    kept = [ln for ln in example.splitlines() if ln.split("=", 1)[0].strip() not in changed]
    assert all(ln in text.splitlines() for ln in kept)  # every other line and comment is still there
    assert "threads = 1  # inference threads of the segnet method (chosen by jetbridge bench --select)" in text
    doc = json.loads(choice.read_text())
    assert doc["summary"].startswith("opencv fp32 cpu x1 ")
    assert doc["machine"]["cpu"]["model_name"] and "avx2" in doc["machine"]["cpu"]
    assert doc["machine"]["onnxruntime"] and doc["machine"]["opencv"]
    model = doc["models"]["segnet_lanes"]
    assert model["choice"]["engine"] == "opencv" and model["choice"]["label_agreement"] == 1.0
    assert model["choice"]["latency"]["count"] == 3
    pipeline = LanePipeline.from_config(dataclasses.replace(loaded.lanes, method="segnet"))
    assert pipeline.method == "segnet"  # the daemon's pipeline runs what was chosen


def test_bench_select_writes_the_choice_into_a_track_config(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """The track daemon's [target] table takes the choice for its feature model, and the reptile
    tracker the daemon builds runs what was chosen."""
    from onboard.daemons.track import TrackDaemonConfig
    from onboard.perception.tracking.registry import TrackerOptions, make_tracker

    config, choice = tmp_path / "track.toml", tmp_path / "choice.json"
    config.write_text((ROOT / "docs/examples/track.toml").read_text())
    rc = main(["bench", "--select", "--quick", "--engines", "opencv", "--threads", "1", "--iterations", "3",
               "--write-config", str(config), "--choice-out", str(choice)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "choice tracker_features_v2: tracker_features_v2 opencv fp32 cpu x1" in out
    target = load_config(config, TrackDaemonConfig).target
    assert (target.model, target.engine, target.threads, target.providers) == \
        ("tracker_features_v2", "opencv", 1, ("cpu",))
    tracker = make_tracker("reptile-random-init", TrackerOptions(threads=target.threads, model=target.model,
                                                                 engine=target.engine, providers=target.providers))
    assert type(tracker.pooler.model.session).__name__ == "OpenCVSession"  # type: ignore[attr-defined]


def test_bench_select_refuses_options_that_do_not_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--quick"]) == 2
    assert "--quick only go with --select" in capsys.readouterr().err
    assert main(["bench", "--select", "--image", "x.png"]) == 2
    assert "--image do not go with --select" in capsys.readouterr().err
    mwor = tmp_path / "mwor.toml"
    mwor.write_text((ROOT / "docs/examples/mwor.toml").read_text())
    assert main(["bench", "--select", "--write-config", str(mwor)]) == 2
    assert "has no model table" in capsys.readouterr().err
    assert main(["bench", "--select", "--models", "segnet_nope"]) == 2
    assert "no model 'segnet_nope'" in capsys.readouterr().err


@pytest.fixture
def jetbridge_exe(tmp_path: Path) -> str:
    stub = tmp_path / "bin" / "jetbridge"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    return str(stub)


def test_deploy_install_selects_here_and_status_shows_it(tmp_path: Path, jetbridge_exe: str,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sr, "QUICK", {"warmup": 0, "iterations": 2, "agreement_frames": 1})  # fewer inferences
    root = tmp_path / "robot"
    root.mkdir()
    dry = io.StringIO()
    deploy.install("lanes", root, jetbridge=jetbridge_exe, dry_run=True, out=dry, select_runtime=True)
    assert "would run `jetbridge bench --select --quick --models segnet_lanes`" in dry.getvalue()
    assert list(root.iterdir()) == []

    out = io.StringIO()
    written = deploy.install("lanes", root, jetbridge=jetbridge_exe, out=out, select_runtime=True)
    assert "var/lib/jetbridge/runtime/lanes.json" in written
    doc = json.loads((root / "var/lib/jetbridge/runtime/lanes.json").read_text())
    chosen = doc["models"]["segnet_lanes"]["choice"]
    assert chosen["agrees"] and f"runtime: {doc['summary']}" in out.getvalue()
    config = tomllib.loads((root / "etc/jetbridge/lanes.toml").read_text())
    assert config["lanes"]["engine"] == chosen["engine"] and config["lanes"]["threads"] == chosen["threads"]
    assert config["metrics"]["runtime_choice"] == "/var/lib/jetbridge/runtime/lanes.json"

    parser = argparse.ArgumentParser(prog="jetbridge")
    status.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["status", "--root", str(root), "--json", "--timeout", "0.2"])
    args.func(args)
    [lanes] = json.loads(capsys.readouterr().out)["daemons"]
    assert lanes["runtime"]["choice"]["summary"] == doc["summary"]
    assert doc["summary"].startswith(f"{chosen['engine']} fp32 cpu x{chosen['threads']} ")

    removed, kept = deploy.uninstall(root, ["lanes"])
    assert "var/lib/jetbridge/runtime/lanes.json" in removed and kept == [] and list(root.iterdir()) == []
