"""``jetbridge segment``: run a segmentation model of the manifest over images, folders and videos.

For every image (or video frame) it writes into the output folder, and nowhere else:

* ``<stem>.png``: the class map, an 8-bit single-channel PNG of class indices at the input's size;
* ``<stem>_overlay.png``: the image blended with its class colours;

and, at the end, ``segment_summary.json`` (model, inputs, per-image class pixel fractions,
latencies). Video frames are named ``<video stem>_<frame index, 6 digits>``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TextIO

import cv2
import numpy as np

from onboard.perception.segmenter import Segmenter
from onboard.runtime.models import ENGINES, Manifest, ModelError, SessionConfig, load_model

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")
SUMMARY_NAME = "segment_summary.json"
PROVIDERS = ("cpu", "cuda", "tensorrt")
EXIT_OK, EXIT_ERROR = 0, 2


class SegmentError(Exception):
    """A problem with the command's inputs or outputs, reported as one line and exit status 2."""


@dataclass(frozen=True)
class Source:
    """One image file or video file to segment; frames: 1 for an image, the container's count for
    a video (0 when it does not say)."""

    path: Path
    kind: Literal["image", "video"]
    frames: int = 1


def _video_frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise SegmentError(f"cannot open video {path}")
        return max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        capture.release()


def _image_source(path: Path) -> Source:
    if not cv2.haveImageReader(str(path)):
        raise SegmentError(f"cannot read image {path}: not an image OpenCV can decode")
    return Source(path, "image")


def collect_sources(inputs: list[str]) -> list[Source]:
    """The images and videos named on the command line (a folder: its images, sorted by name)."""
    sources: list[Source] = []
    for text in inputs:
        path = Path(text)
        if path.is_dir():
            images = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                            key=lambda p: p.name)
            if not images:
                raise SegmentError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}")
            sources.extend(_image_source(p) for p in images)
        elif path.is_file():
            if path.suffix.lower() in VIDEO_SUFFIXES:
                sources.append(Source(path, "video", _video_frame_count(path)))
            else:
                sources.append(_image_source(path))
        elif path.exists():
            raise SegmentError(f"input {path} is neither a file nor a folder")
        else:
            raise SegmentError(f"input {path} not found")
    return sources


def output_names(stem: str) -> tuple[str, str]:
    """(class map, overlay) file names of one image or frame."""
    return f"{stem}.png", f"{stem}_overlay.png"


def frame_stem(video_stem: str, index: int) -> str:
    return f"{video_stem}_{index:06d}"


def check_outputs(sources: list[Source], out_dir: Path) -> None:
    """Refuse output names that collide with each other or would overwrite an input file."""
    out_dir = out_dir.resolve()
    inputs = {s.path.resolve(): s.path for s in sources}
    writers: dict[str, Path] = {}
    for source in sources:
        if source.kind != "image":
            continue
        for name, what in zip(output_names(source.path.stem), ("class map", "overlay"), strict=True):
            target = out_dir / name
            if target in inputs:
                whose = f"its own {what}" if target == source.path.resolve() else f"the {what} of {source.path}"
                raise SegmentError(f"refusing to overwrite the input {inputs[target]} with {whose}; "
                                   "choose another --out folder")
            if name in writers:
                raise SegmentError(f"inputs {writers[name]} and {source.path} would both write {target}")
            writers[name] = source.path
    videos: dict[str, Path] = {}
    for source in sources:
        if source.kind != "video":
            continue
        stem = source.path.stem
        if stem in videos:
            raise SegmentError(f"videos {videos[stem]} and {source.path} would both write {out_dir / stem}_*.png")
        videos[stem] = source.path
        pattern = re.compile(re.escape(stem) + r"_\d{6}(_overlay)?\.png")
        for resolved, given in inputs.items():
            if resolved.parent == out_dir and pattern.fullmatch(resolved.name):
                raise SegmentError(f"refusing to overwrite the input {given} with a frame of {source.path}; "
                                   "choose another --out folder")
        for name, writer in writers.items():
            if pattern.fullmatch(name):
                raise SegmentError(f"{writer} and frames of {source.path} would both write {out_dir / name}")


def prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise SegmentError(f"output folder {out_dir} exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SegmentError(f"cannot create output folder {out_dir}: {exc.strerror or exc}") from exc
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise SegmentError(f"output folder {out_dir} is not writable")


def iter_frames(source: Source) -> Iterator[tuple[str, int | None, np.ndarray]]:
    """(output stem, frame index or None for an image, H×W×3 uint8 RGB) of every frame of a source."""
    if source.kind == "image":
        bgr = cv2.imread(str(source.path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SegmentError(f"cannot read image {source.path}")
        yield source.path.stem, None, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return
    capture = cv2.VideoCapture(str(source.path))
    if not capture.isOpened():
        raise SegmentError(f"cannot open video {source.path}")
    try:
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok or bgr is None:
                break
            yield frame_stem(source.path.stem, index), index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise SegmentError(f"no frames could be read from video {source.path}")


class Progress:
    """``done/total`` and frames/s on a stream: rewritten in place on a terminal, else one line at
    most every ``interval_s`` seconds (and always the last)."""

    def __init__(self, total: int | None, stream: TextIO | None = None, interval_s: float = 1.0) -> None:
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self.last = -math.inf
        self.done = 0
        self.written = 0

    def rate(self) -> float:
        """Frames per second since the start."""
        elapsed = time.perf_counter() - self.start
        return self.done / elapsed if elapsed > 0 else 0.0

    def update(self, name: str) -> None:
        self.done += 1
        now = time.perf_counter()
        if not self.tty and now - self.last < self.interval_s:
            return
        self.last = now
        self._write(name)

    def _write(self, name: str) -> None:
        self.written = self.done
        total = "?" if self.total is None else str(max(self.total, self.done))
        line = f"segment: {self.done}/{total} frames, {self.rate():.1f} frames/s  {name}"
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(150))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self, name: str) -> None:
        if self.done and self.written != self.done:
            self._write(name)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _write_png(path: Path, image: np.ndarray) -> None:
    try:
        ok = cv2.imwrite(str(path), image)
    except cv2.error as exc:
        raise SegmentError(f"cannot write {path}: {exc}") from exc
    if not ok:
        raise SegmentError(f"cannot write {path}")


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise SegmentError(f"cannot write {path}: {exc.strerror or exc}") from exc


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Segment every input; returns the summary it writes. Raises SegmentError or ModelError."""
    sources = collect_sources(args.inputs)
    out_dir = Path(args.out)
    check_outputs(sources, out_dir)
    providers = tuple(args.providers or ("cpu",))
    config = SessionConfig(providers=providers, intra_op_threads=args.threads, engine=args.engine)
    manifest = Manifest.load(args.manifest)
    model = load_model(args.model, config, manifest)
    segmenter = Segmenter(model)
    prepare_out_dir(out_dir)

    totals = [s.frames for s in sources]
    progress = Progress(None if 0 in totals else sum(totals))
    records: list[dict[str, Any]] = []
    last = ""
    for source in sources:
        for stem, frame, rgb in iter_frames(source):
            height, width = rgb.shape[:2]
            t0 = time.perf_counter()
            network_input = segmenter.preprocess(rgb)
            t1 = time.perf_counter()
            probabilities = segmenter.infer(network_input)
            t2 = time.perf_counter()
            classes = segmenter.postprocess(probabilities, height, width)
            t3 = time.perf_counter()
            blended = segmenter.overlay(rgb, classes, args.alpha)
            map_name, overlay_name = output_names(stem)
            _write_png(out_dir / map_name, classes)
            _write_png(out_dir / overlay_name, cv2.cvtColor(blended, cv2.COLOR_RGB2BGR))
            num_classes = int(probabilities.shape[0])
            names = (segmenter.class_names if len(segmenter.class_names) == num_classes
                     else tuple(str(i) for i in range(num_classes)))
            counts = np.bincount(classes.ravel(), minlength=num_classes)[:num_classes]
            records.append({
                "source": str(source.path),
                "frame": frame,
                "class_map": map_name,
                "overlay": overlay_name,
                "height": height,
                "width": width,
                "class_fractions": {n: float(c) / classes.size for n, c in zip(names, counts, strict=True)},
                "latency_ms": {"preprocess": 1e3 * (t1 - t0), "infer": 1e3 * (t2 - t1),
                               "postprocess": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)},
            })
            last = stem
            progress.update(stem)
    progress.finish(last)
    wall_s = time.perf_counter() - progress.start
    stages = ("preprocess", "infer", "postprocess", "total")
    summary = {
        "model": model.entry.name,
        "sha256": model.entry.sha256,
        "engine": args.engine,
        "providers": list(model.providers),
        "intra_op_threads": args.threads,
        "alpha": args.alpha,
        "inputs": [str(s.path) for s in sources],
        "out": str(out_dir),
        "frames": len(records),
        "wall_s": wall_s,
        "frames_per_s": len(records) / wall_s if wall_s > 0 else None,
        "mean_latency_ms": {k: float(np.mean([r["latency_ms"][k] for r in records])) for k in stages},
        "images": records,
    }
    _write_json(out_dir / SUMMARY_NAME, summary)
    return summary


def _main(args: argparse.Namespace) -> int:
    try:
        summary = run(args)
    except (SegmentError, ModelError) as exc:
        print(f"jetbridge segment: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    latency = summary["mean_latency_ms"]
    print(f"segmented {summary['frames']} frame(s) with {summary['model']} "
          f"({', '.join(summary['providers'])}): mean {latency['total']:.1f} ms per frame "
          f"(inference {latency['infer']:.1f} ms); results in {summary['out']}", file=sys.stderr)
    return EXIT_OK


def _alpha(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"alpha must lie in 0..1, got {text}")
    return value


def _threads(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"threads must be >= 0, got {text}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge segment INPUT ... --model NAME --out DIR``."""
    parser = subparsers.add_parser(
        "segment",
        help="segment images, image folders or videos with a manifest model",
        description="Run a semantic-segmentation model of the manifest (verified by SHA-256 and graph "
        "signature before use) over images, folders of images (.png/.jpg/.jpeg/.bmp, sorted by "
        "name, not recursive) and videos (.mp4/.avi/.mkv/.mov). For each image or frame it writes "
        "into DIR, and nowhere else: <stem>.png, the class map (8-bit single-channel PNG of class "
        "indices at the input's size), and <stem>_overlay.png, the image blended with its class "
        "colours. Video frames are named <video stem>_<frame index, 6 digits>. DIR/"
        f"{SUMMARY_NAME} records the model, the inputs, each image's class pixel fractions and the "
        "latencies. Exit status 0, or 2 with a one-line reason (unknown model, missing or unreadable "
        "input, unusable DIR, an output that would overwrite an input).",
    )
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image file, folder of images, or video file")
    parser.add_argument("--model", required=True, metavar="NAME", help="model name in the manifest")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if absent)")
    parser.add_argument("--manifest", metavar="PATH",
                        help="manifest file, or folder holding manifest.json (default: $JETBRIDGE_MODELS, "
                        "else the models_onnx folder of this install)")
    parser.add_argument("--threads", type=_threads, default=SessionConfig.intra_op_threads, metavar="N",
                        help="onnxruntime threads inside one operator; 0 = one per core (default: "
                        f"{SessionConfig.intra_op_threads})")
    parser.add_argument("--provider", dest="providers", action="append", choices=PROVIDERS, metavar="PROVIDER",
                        help="execution provider, best first; repeat for a fallback order, e.g. --provider "
                        "tensorrt --provider cuda. One this onnxruntime lacks is skipped with a warning; CPU "
                        "is always the last resort (choices: cpu, cuda, tensorrt; default: cpu)")
    parser.add_argument("--engine", choices=ENGINES, default=SessionConfig.engine,
                        help="inference engine: onnxruntime, or opencv (OpenCV's DNN module on the same file, CPU "
                        "only; --provider does not apply). `jetbridge bench --select` says which is faster "
                        f"here (default: {SessionConfig.engine})")
    parser.add_argument("--alpha", type=_alpha, default=0.5,
                        help="weight of the class colours in the overlay, 0..1 (default: 0.5)")
    parser.set_defaults(func=_main)
