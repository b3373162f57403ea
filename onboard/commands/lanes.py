"""``jetbridge lanes``: lane detection on images, folders and videos, and its evaluation.

``jetbridge lanes INPUT... --method ransac|segnet --out DIR`` writes into DIR, and nowhere else:

* ``<stem>_lanes.png`` for every image: the frame with the lane area, the boundaries, the
  offset, the radius and any departure warning drawn (1280×720 working frame);
* ``<video stem>_lanes.mp4`` for every video: the same overlay for every frame (mp4v);
* ``lanes.jsonl``: one JSON object per image or frame (see ``onboard.perception.lanes.pipeline.
  frame_record``) with ``file`` and ``frame`` (the video frame index; null for an image);
* with ``--tusimple FILE``: the predictions in the TuSimple benchmark's format.

Images are independent (smoothing and the departure rate restart at each one); the frames of a
video run through the smoothing and the departure warning in order, timed by the video's frame
rate.

``jetbridge lanes eval`` runs the TuSimple metric over the labelled frames (lanes from their
instance masks) for each method and writes ``eval.json``, ``eval.md``, the labels it derived
(``labels.json``) and each method's predictions (``<method>_predictions.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from onboard.commands.segment import SegmentError, Source, collect_sources, iter_frames, prepare_out_dir
from onboard.perception.lanes import tusimple
from onboard.perception.lanes.pipeline import METHODS, LanePipeline, LanesConfig, LanesSetupError, frame_record
from onboard.perception.lanes.smoothing import SmoothingConfig
from onboard.perception.lanes.topview import CAMERA_PROFILES
from onboard.perception.lanes.types import WORK_HEIGHT, WORK_WIDTH
from onboard.runtime.models import ENGINES

EXIT_OK, EXIT_ERROR = 0, 2
JSONL_NAME = "lanes.jsonl"
EVAL_JSON, EVAL_MD, LABELS_NAME = "eval.json", "eval.md", "labels.json"
DEFAULT_VIDEO_FPS = 30.0
PROJECT_ROOT = Path(__file__).resolve().parents[2]


class LanesCommandError(Exception):
    """A problem with the command's inputs or outputs, reported as one line and exit status 2."""


def default_data_dir() -> Path:
    """``$JETBRIDGE_LANES_DATA`` or ``<project>/../shared/data/lanes/tusimple_labelled``."""
    env = os.environ.get("JETBRIDGE_LANES_DATA")
    if env:
        return Path(env)
    return PROJECT_ROOT.parent / "shared" / "data" / "lanes" / "tusimple_labelled"


# ------------------------------------------------------------------------------------ helpers
class Counter:
    """``lanes: done/total frames, rate`` on stderr: in place on a terminal, else a line at most
    every ``interval_s`` and always the last one."""

    def __init__(self, total: int | None, label: str = "lanes", stream: TextIO | None = None,
                 interval_s: float = 1.0) -> None:
        self.total, self.label = total, label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval_s = interval_s
        self.start = time.perf_counter()
        self.last = -math.inf
        self.done = 0
        self.shown = 0

    def update(self, name: str) -> None:
        self.done += 1
        now = time.perf_counter()
        if self.tty or now - self.last >= self.interval_s:
            self.last = now
            self._show(name)

    def _show(self, name: str) -> None:
        self.shown = self.done
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        total = "?" if self.total is None else str(max(self.total, self.done))
        line = f"{self.label}: {self.done}/{total} frames, {rate:.1f} frames/s  {name}"
        self.stream.write(("\r" + line[:150].ljust(150)) if self.tty else line + "\n")
        self.stream.flush()

    def finish(self, name: str) -> None:
        if self.done and self.shown != self.done:
            self._show(name)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _write_image(path: Path, image_rgb: np.ndarray) -> None:
    try:
        ok = cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    except cv2.error as exc:
        raise LanesCommandError(f"cannot write {path}: {exc}") from exc
    if not ok:
        raise LanesCommandError(f"cannot write {path}")


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise LanesCommandError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _video_fps(path: Path) -> float:
    capture = cv2.VideoCapture(str(path))
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS)) if capture.isOpened() else 0.0
    finally:
        capture.release()
    return fps if math.isfinite(fps) and 0.5 < fps < 1000.0 else DEFAULT_VIDEO_FPS


def overlay_name(source: Source) -> str:
    return f"{source.path.stem}_lanes.mp4" if source.kind == "video" else f"{source.path.stem}_lanes.png"


def check_outputs(sources: Sequence[Source], out_dir: Path, extra: Sequence[Path] = ()) -> None:
    """Refuse output names that collide with each other or would overwrite an input."""
    inputs = {s.path.resolve(): s.path for s in sources}
    writers: dict[Path, str] = {}
    targets = [(out_dir.resolve() / overlay_name(s), str(s.path)) for s in sources]
    targets += [(out_dir.resolve() / JSONL_NAME, "the frame records"), *((p.resolve(), str(p)) for p in extra)]
    for target, writer in targets:
        if target in inputs:
            raise LanesCommandError(f"refusing to overwrite the input {inputs[target]}; choose another --out folder")
        if target in writers:
            raise LanesCommandError(f"{writers[target]} and {writer} would both write {target}")
        writers[target] = writer


def _h_samples(args: argparse.Namespace) -> tuple[int, ...]:
    if args.h_samples_from is None:
        return tusimple.DEFAULT_H_SAMPLES
    path = Path(args.h_samples_from)
    if not path.is_file():
        raise LanesCommandError(f"label file {path} not found")
    return tusimple.h_samples_of_labels(path)


def _config(args: argparse.Namespace, method: str, camera: str) -> LanesConfig:
    if method not in METHODS:
        raise LanesCommandError(f"unknown method {method!r} (choose {' or '.join(METHODS)})")
    if camera not in CAMERA_PROFILES:
        raise LanesCommandError(f"unknown camera {camera!r} (known: {', '.join(sorted(CAMERA_PROFILES))})")
    calibration: Any = args.calibration
    if calibration not in ("auto", "none"):
        calibration = Path(calibration)
        if not calibration.is_file():
            raise LanesCommandError(f"calibration file {calibration} not found")
    return LanesConfig(method=method, camera=camera, calibration=calibration, threads=args.threads,
                       engine=args.engine, model=args.model)


def _pipeline(config: LanesConfig) -> LanePipeline:
    try:
        return LanePipeline.from_config(config)
    except LanesSetupError as exc:
        raise LanesCommandError(str(exc)) from exc


# ------------------------------------------------------------------------------------ run
def run(args: argparse.Namespace) -> dict[str, Any]:
    """Detect lanes in every input; returns a summary. Raises LanesCommandError."""
    methods = args.method or ["ransac"]
    if len(methods) != 1:
        raise LanesCommandError(f"give one --method to run on inputs, got {' '.join(methods)}")
    config = _config(args, methods[0], args.camera or "udacity")
    h_samples = _h_samples(args)
    sources = collect_sources(args.inputs)
    out_dir = Path(args.out)
    tusimple_path = Path(args.tusimple) if args.tusimple else None
    check_outputs(sources, out_dir, [tusimple_path] if tusimple_path else [])
    pipeline = _pipeline(config)
    prepare_out_dir(out_dir)
    if tusimple_path is not None and not tusimple_path.parent.is_dir():
        raise LanesCommandError(f"folder of --tusimple {tusimple_path} not found")

    totals = [s.frames for s in sources]
    counter = Counter(None if 0 in totals else sum(totals))
    predictions: list[tusimple.TusimpleRecord] = []
    totals_ms: list[float] = []
    found = 0
    last = ""
    jsonl_path = out_dir / JSONL_NAME
    try:
        jsonl = open(jsonl_path, "w", encoding="utf-8")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise LanesCommandError(f"cannot write {jsonl_path}: {exc.strerror or exc}") from exc
    try:
        for source in sources:
            pipeline.reset()
            fps = _video_fps(source.path) if source.kind == "video" else DEFAULT_VIDEO_FPS
            writer: cv2.VideoWriter | None = None
            try:
                for stem, index, rgb in iter_frames(source):
                    if source.kind == "image":
                        pipeline.reset()
                    t_s = 0.0 if index is None else index / fps
                    result = pipeline.process(rgb, t_s)
                    overlay = pipeline.draw(rgb, result)
                    if source.kind == "image":
                        _write_image(out_dir / overlay_name(source), overlay)
                    else:
                        if writer is None:
                            writer = _open_video_writer(out_dir / overlay_name(source), fps, overlay.shape)
                        writer.write(cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))
                    record = {"file": str(source.path), "frame": index, "method": pipeline.method,
                              "camera": config.camera, "t_s": t_s, **frame_record(result)}
                    jsonl.write(json.dumps(to_jsonable(record), allow_nan=False) + "\n")
                    if tusimple_path is not None:
                        height, width = rgb.shape[:2]
                        lanes = [tusimple.boundary_xs(b, h_samples, (width, height), (WORK_WIDTH, WORK_HEIGHT))
                                 for b in result.frame.boundaries()]
                        raw_file = str(source.path) if index is None else f"{source.path}#{index}"
                        predictions.append(tusimple.TusimpleRecord(
                            raw_file, tuple(tuple(float(x) for x in lane) for lane in lanes), h_samples,
                            result.timings_ms["total"]))
                    totals_ms.append(result.timings_ms["total"])
                    found += int(result.frame.found)
                    last = stem
                    counter.update(stem)
            finally:
                if writer is not None:
                    writer.release()
    except OSError as exc:
        raise LanesCommandError(f"cannot write {jsonl_path}: {exc.strerror or exc}") from exc
    finally:
        jsonl.close()
    counter.finish(last)
    if tusimple_path is not None:
        _write_text(tusimple_path, "".join(r.as_json() + "\n" for r in predictions))
    p50, p95 = (np.percentile(totals_ms, [50.0, 95.0]) if totals_ms else (math.nan, math.nan))
    return {"method": pipeline.method, "frames": len(totals_ms), "found": found, "out": str(out_dir),
            "p50_ms": float(p50), "p95_ms": float(p95), "tusimple": str(tusimple_path) if tusimple_path else None}


def _open_video_writer(path: Path, fps: float, shape: tuple[int, ...]) -> cv2.VideoWriter:
    height, width = shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise LanesCommandError(f"cannot write video {path} (OpenCV has no mp4v encoder here)")
    return writer


# ------------------------------------------------------------------------------------ eval
def labelled_frames(data_dir: Path) -> list[tuple[Path, Path]]:
    """(image, instance mask) pairs of a labelled folder: ``image/*.png`` with
    ``gt_instance_image/<same name>``."""
    images_dir, masks_dir = data_dir / "image", data_dir / "gt_instance_image"
    if not images_dir.is_dir() or not masks_dir.is_dir():
        raise LanesCommandError(f"{data_dir} has no image/ and gt_instance_image/ folders (the labelled TuSimple "
                                "frames; set --data or $JETBRIDGE_LANES_DATA)")
    pairs = [(p, masks_dir / p.name) for p in sorted(images_dir.iterdir())
             if p.suffix.lower() in (".png", ".jpg") and (masks_dir / p.name).is_file()]
    if not pairs:
        raise LanesCommandError(f"no image with an instance mask of the same name in {data_dir}")
    return pairs


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise LanesCommandError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _latency(samples: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for stage, values in samples.items():
        p50, p95 = np.percentile(values, [50.0, 95.0])
        out[stage] = {"p50_ms": float(p50), "p95_ms": float(p95), "mean_ms": float(np.mean(values)),
                      "count": len(values)}
    return out


def evaluate_method(pipeline: LanePipeline, frames: Sequence[tuple[str, np.ndarray, list[list[float]]]],
                    h_samples: Sequence[int], repeat: int = 1,
                    metric: tusimple.TusimpleMetricConfig | None = None) -> dict[str, Any]:
    """The metric of one method over labelled frames (name, RGB, labelled lanes) and its per-stage
    latency over ``repeat`` passes (after one untimed warm-up frame)."""
    official = replace(metric or tusimple.TusimpleMetricConfig(), absent_points="official")
    pipeline.reset()
    pipeline.process(frames[0][1], 0.0)  # warm-up: first-call costs are not a frame's latency
    stage_ms: dict[str, list[float]] = {}
    scores: dict[str, list[tusimple.ImageScore]] = {g: [] for g in tusimple.GROUPS}
    official_scores: list[tusimple.ImageScore] = []
    records: list[tusimple.TusimpleRecord] = []
    per_frame: list[dict[str, Any]] = []
    for n in range(repeat):
        for name, rgb, gt in frames:
            pipeline.reset()
            result = pipeline.process(rgb, 0.0)
            for stage, ms in result.timings_ms.items():
                stage_ms.setdefault(stage, []).append(float(ms))
            if n:
                continue
            height, width = rgb.shape[:2]
            pred = [tusimple.boundary_xs(b, h_samples, (width, height), (WORK_WIDTH, WORK_HEIGHT))
                    for b in result.frame.boundaries()]
            groups = tusimple.score_groups(pred, gt, h_samples, None, metric, image_width=width,
                                           bottom_y=height - 1)
            for group, score in groups.items():
                if score is not None:
                    scores[group].append(score)
            official_scores.append(tusimple.score_image(pred, gt, h_samples, None, official))
            records.append(tusimple.TusimpleRecord(name, tuple(tuple(float(x) for x in p) for p in pred),
                                                   tuple(h_samples), result.timings_ms["total"]))
            per_frame.append({"frame": name, "found": result.frame.found, "offset_m": result.frame.offset_m,
                              "radius_m": result.frame.radius_m, "predicted_lanes": len(pred),
                              **{g: None if s is None else {"accuracy": s.accuracy, "fp": s.fp, "fn": s.fn}
                                 for g, s in groups.items()}})
    summaries = {g: tusimple.summarize(s) for g, s in scores.items()}
    official_summary = tusimple.summarize(official_scores)
    return {
        "method": pipeline.method,
        "metric": {g: None if s is None else s.as_dict() for g, s in summaries.items()},
        "metric_official_counting": None if official_summary is None else official_summary.as_dict(),
        "latency_ms": _latency(stage_ms),
        "frames": per_frame,
        "predictions": records,
    }


def _f(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def markdown_table(results: Sequence[dict[str, Any]]) -> str:
    """Two markdown tables: the metric per method and group, and the per-stage latency."""
    lines = ["| method | lanes | images | accuracy | FP | FN |", "|---|---|---:|---:|---:|---:|"]
    for r in results:
        for group in tusimple.GROUPS:
            m = r["metric"][group]
            if m is None:
                lines.append(f"| {r['method']} | {group} | 0 | — | — | — |")
                continue
            lines.append(f"| {r['method']} | {group} | {m['images']} | {_f(m['accuracy'])} | {_f(m['fp'])} | "
                         f"{_f(m['fn'])} |")
        o = r["metric_official_counting"]
        if o is not None:
            lines.append(f"| {r['method']} | all, official counting | {o['images']} | {_f(o['accuracy'])} | "
                         f"{_f(o['fp'])} | {_f(o['fn'])} |")
    lines += ["", "| method | stage | p50 ms | p95 ms | mean ms | samples |", "|---|---|---:|---:|---:|---:|"]
    for r in results:
        for stage, lat in r["latency_ms"].items():
            lines.append(f"| {r['method']} | {stage} | {_f(lat['p50_ms'], 1)} | {_f(lat['p95_ms'], 1)} | "
                         f"{_f(lat['mean_ms'], 1)} | {lat['count']} |")
        total = r["latency_ms"].get("total")
        if total:
            lines.append(f"| {r['method']} | frames/s (1000 / mean total) | | | {_f(1e3 / total['mean_ms'], 1)} | |")
    return "\n".join(lines) + "\n"


def run_eval(args: argparse.Namespace) -> list[dict[str, Any]]:
    """``jetbridge lanes eval``: both methods (or those named) over the labelled frames."""
    if args.inputs[1:]:
        raise LanesCommandError(f"eval takes no inputs, got {' '.join(args.inputs[1:])} (use --data DIR)")
    methods = args.method or list(METHODS)
    camera = args.camera or "tusimple"
    configs = [_config(args, m, camera) for m in methods]
    configs = [replace(c, smoothing=SmoothingConfig(enabled=False)) for c in configs]  # independent frames
    data_dir = Path(args.data) if args.data else default_data_dir()
    h_samples = _h_samples(args)
    pairs = labelled_frames(data_dir)
    frames = []
    for image_path, mask_path in pairs:
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise LanesCommandError(f"cannot read instance mask {mask_path}")
        rgb = _read_rgb(image_path)
        if mask.shape != rgb.shape[:2]:
            raise LanesCommandError(f"{mask_path} is {mask.shape[1]}×{mask.shape[0]}, its image "
                                    f"{rgb.shape[1]}×{rgb.shape[0]}")
        try:
            gt = tusimple.lanes_from_instance_mask(mask, h_samples)
        except ValueError as exc:
            raise LanesCommandError(f"{mask_path}: {exc}") from exc
        frames.append((image_path.name, rgb, gt))
    out_dir = Path(args.out) if args.out else Path("lanes-eval")
    ready: list[tuple[LanesConfig, LanePipeline]] = []
    unavailable: dict[str, str] = {}
    for config in configs:
        try:
            ready.append((config, _pipeline(config)))
        except LanesCommandError as exc:  # one method missing (e.g. its model) must not hide the others
            unavailable[config.method] = str(exc)
            print(f"lanes eval: {config.method} unavailable: {exc}", file=sys.stderr)
    if not ready:
        raise LanesCommandError("no method could be set up: " + "; ".join(f"{m}: {r}" for m, r in unavailable.items()))
    prepare_out_dir(out_dir)
    labels = [tusimple.TusimpleRecord(name, tuple(tuple(x for x in lane) for lane in gt), tuple(h_samples))
              for name, _rgb, gt in frames]
    _write_text(out_dir / LABELS_NAME, "".join(r.as_json() + "\n" for r in labels))
    results = []
    for config, pipeline in ready:
        print(f"lanes eval: {config.method} on {len(frames)} frame(s) × {args.repeat}", file=sys.stderr)
        result = evaluate_method(pipeline, frames, h_samples, args.repeat)
        records = result.pop("predictions")
        _write_text(out_dir / f"{config.method}_predictions.json", "".join(r.as_json() + "\n" for r in records))
        result["camera"] = config.camera
        result["calibration"] = str(config.calibration)
        results.append(result)
    table = markdown_table(results)
    if unavailable:
        table += "\n" + "".join(f"{m}: not run ({reason})\n" for m, reason in unavailable.items())
    document = {"data": str(data_dir), "frames": [name for name, _, _ in frames], "h_samples": list(h_samples),
                "repeat": args.repeat, "cpu_count": os.cpu_count(), "results": results, "unavailable": unavailable}
    _write_text(out_dir / EVAL_JSON, json.dumps(to_jsonable(document), indent=2, allow_nan=False) + "\n")
    _write_text(out_dir / EVAL_MD, table)
    print(table)
    return results


# ------------------------------------------------------------------------------------ CLI
def _main(args: argparse.Namespace) -> int:
    try:
        if args.inputs and args.inputs[0] == "eval":
            results = run_eval(args)
            print(f"lanes eval: results in {args.out or 'lanes-eval'}", file=sys.stderr)
            return EXIT_OK if results else EXIT_ERROR
        if args.out is None:
            raise LanesCommandError("--out DIR is required")
        summary = run(args)
    except (LanesCommandError, SegmentError, tusimple.TusimpleFormatError) as exc:
        print(f"jetbridge lanes: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(f"lanes: {summary['frames']} frame(s) with {summary['method']}, both boundaries in {summary['found']}; "
          f"p50 {summary['p50_ms']:.1f} ms, p95 {summary['p95_ms']:.1f} ms per frame; results in {summary['out']}",
          file=sys.stderr)
    return EXIT_OK


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _threads(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge lanes INPUT... --method M --out DIR`` and ``jetbridge lanes eval``."""
    parser = subparsers.add_parser(
        "lanes",
        help="lane detection on images, folders and videos; `lanes eval` runs the TuSimple metric",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "jetbridge lanes INPUT... --method ransac|segnet --out DIR\n"
            "  Detect the ego lane (and its neighbours) in images, folders of images (.png/.jpg/.jpeg/.bmp,\n"
            "  sorted, not recursive) and videos (.mp4/.avi/.mkv/.mov). Writes into DIR: <stem>_lanes.png\n"
            "  per image, <stem>_lanes.mp4 per video (overlays), and lanes.jsonl, one JSON object per image\n"
            "  or frame: file, frame, polynomials in top-view and image coordinates, radius_m, offset_m,\n"
            "  confidence, smoothing, departure state, offset rate, TTLC, timings_ms. --tusimple FILE\n"
            "  also writes the TuSimple prediction file (raw_file, h_samples, lanes with -2 where absent,\n"
            "  run_time in ms).\n\n"
            "jetbridge lanes eval [--method ransac segnet] [--data DIR] [--out DIR]\n"
            "  The TuSimple metric (accuracy, FP, FN) over all labelled lanes, the ego lane's two\n"
            "  boundaries and the neighbouring lanes, and the per-stage latency (p50/p95), for each\n"
            "  method; writes eval.json, eval.md, labels.json and <method>_predictions.json.\n\n"
            "Exit status 0, or 2 with a one-line reason (missing or unreadable input, unknown method or\n"
            "camera, a missing calibration or model, an unusable output folder)."),
    )
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="image, folder of images or video; or the word eval")
    parser.add_argument("--method", nargs="+", metavar="METHOD",
                        help="ransac or segnet (default: ransac; eval: both, or those named); it takes several "
                        "values, so give the inputs before it")
    parser.add_argument("--out", metavar="DIR", help="output folder, created if absent (eval default: lanes-eval)")
    parser.add_argument("--camera", metavar="NAME",
                        help=f"camera profile: {', '.join(sorted(CAMERA_PROFILES))} (default: udacity; eval: tusimple)")
    parser.add_argument("--calibration", default="auto", metavar="FILE|none",
                        help="camera calibration JSON, or none (default: the camera's shipped calibration if any)")
    parser.add_argument("--tusimple", metavar="FILE", help="also write predictions in the TuSimple format")
    parser.add_argument("--h-samples-from", metavar="LABELS.json",
                        help="take the h_samples of a TuSimple label file (default: 160..710 step 10)")
    parser.add_argument("--data", metavar="DIR",
                        help="eval: labelled frames (image/, gt_instance_image/; default: $JETBRIDGE_LANES_DATA or "
                        "../shared/data/lanes/tusimple_labelled)")
    parser.add_argument("--repeat", type=_count, default=1, metavar="N",
                        help="eval: time every frame N times for the latency figures (default: 1)")
    parser.add_argument("--threads", type=_threads, default=2, metavar="N",
                        help="inference threads of the segnet method (default: 2)")
    parser.add_argument("--model", default=LanesConfig.model, metavar="NAME",
                        help="manifest model of the segnet method, e.g. a precision variant (default: "
                        f"{LanesConfig.model})")
    parser.add_argument("--engine", choices=ENGINES, default=LanesConfig.engine,
                        help="inference engine of the segnet method: onnxruntime, or opencv (OpenCV's DNN module "
                        f"on the same file) (default: {LanesConfig.engine})")
    parser.set_defaults(func=_main)
