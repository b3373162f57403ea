"""``jetbridge track``: single-object tracking of a video or image folder, and the OTB evaluation.

``jetbridge track INPUT --init x,y,w,h --out DIR`` follows one target through a video file or a
folder of images (sorted by name) and writes into DIR:

* ``boxes.txt`` — one box per frame in OTB format (1-based ``x,y,w,h``, px, 2 decimals);
* ``overlay.mp4`` — the frames with the box drawn (mp4v);
* ``summary.json`` — tracker, input, initial box, frames, frames/s of the tracker's updates.

``jetbridge track eval`` runs the OTB one-pass evaluation (``onboard.perception.tracking.otb``)
of each tracker on each sequence of a data folder and writes ``OUT/<tracker>/<sequence>.txt``,
``eval.json``, ``eval.md`` and, where matplotlib is installed, ``success.png``, ``precision.png``
and ``plots.png`` (both side by side). See docs/tracking.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from onboard.commands.segment import VIDEO_SUFFIXES, SegmentError, collect_sources, iter_frames, prepare_out_dir
from onboard.perception.tracking.otb import (
    PRECISION_AT_PX,
    PRECISION_THRESHOLDS_PX,
    SUCCESS_THRESHOLDS,
    OtbFormatError,
    OtbSequence,
    SequenceScore,
    find_sequences,
    mean_score,
    run_one_pass,
    score_sequence,
    track_frames,
    write_boxes,
)
from onboard.perception.tracking.registry import DEFAULT_EVAL_TRACKERS, TRACKERS, TrackerOptions, make_tracker
from onboard.perception.tracking.types import Box, TrackerError

EXIT_OK, EXIT_ERROR = 0, 2
PROJECT_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_RUN_TRACKER = "opencv-nano"
DEFAULT_EVAL_OUT = "track-eval"
DEFAULT_VIDEO_FPS = 30.0
BOXES_NAME, OVERLAY_NAME, SUMMARY_NAME = "boxes.txt", "overlay.mp4", "summary.json"
EVAL_JSON, EVAL_MD = "eval.json", "eval.md"
PLOT_NAMES = ("success.png", "precision.png", "plots.png")
BOX_COLOUR = (0, 220, 0)  # BGR


class TrackCommandError(Exception):
    """A problem with the command's inputs or outputs, reported as one line and exit status 2."""


def default_data_dir() -> Path:
    """``$JETBRIDGE_OTB_DATA`` or ``<project>/../shared/data/tracking/otb``."""
    env = os.environ.get("JETBRIDGE_OTB_DATA")
    if env:
        return Path(env)
    return PROJECT_ROOT.parent / "shared" / "data" / "tracking" / "otb"


# ------------------------------------------------------------------------------------ helpers
class Progress:
    """``track: <label> done/total frames, rate`` on stderr: in place on a terminal, else a line at
    most every ``interval_s`` (math.inf: only the last) and always the one ``finish`` writes."""

    def __init__(self, label: str, stream: TextIO | None = None, interval_s: float = 1.0) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval_s = interval_s
        self.start = time.perf_counter()
        self.last = -math.inf
        self.done, self.total = 0, None

    def __call__(self, done: int, total: int | None) -> None:
        self.done, self.total = done, total
        now = time.perf_counter()
        interval = 0.1 if self.tty else self.interval_s
        if math.isinf(interval) or now - self.last < interval:
            return
        self.last = now
        self._write(f"{self.rate():.1f} frames/s")

    def rate(self) -> float:
        """Frames per second of wall time since the start (reading and drawing included)."""
        elapsed = time.perf_counter() - self.start
        return self.done / elapsed if elapsed > 0 else 0.0

    def _write(self, tail: str) -> None:
        total = "?" if self.total is None else str(self.total)
        line = f"{self.label} {self.done}/{total} frames, {tail}"
        self.stream.write("\r" + line[:150].ljust(150) if self.tty else line + "\n")
        self.stream.flush()

    def finish(self, tail: str) -> None:
        self._write(tail)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise TrackCommandError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _write_json(path: Path, data: dict[str, Any]) -> None:
    _write_text(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


def _write_boxes(path: Path, boxes: np.ndarray) -> None:
    try:
        write_boxes(path, boxes)
    except OSError as exc:
        raise TrackCommandError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _options(args: argparse.Namespace) -> TrackerOptions:
    return TrackerOptions(threads=args.threads, nanotrack_dir=Path(args.nanotrack_dir) if args.nanotrack_dir else None)


def _unique(names: list[str]) -> list[str]:
    return list(dict.fromkeys(names))


def _check_known(names: list[str]) -> None:
    unknown = [n for n in names if n not in TRACKERS]
    if unknown:
        raise TrackCommandError(f"unknown tracker {', '.join(map(repr, unknown))}; known: {', '.join(TRACKERS)}")


def parse_init(text: str) -> Box:
    """``x,y,w,h`` (0-based px, numbers) as a Box; TrackCommandError unless w and h are > 0."""
    fields = [f.strip() for f in text.split(",")]
    try:
        values = [float(f) for f in fields]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise TrackCommandError(f"--init {text!r}: expected four numbers x,y,w,h (0-based pixels of the first frame)")
    box = Box(*values)
    if box.w <= 0 or box.h <= 0:
        raise TrackCommandError(f"--init {text!r}: width and height must be > 0")
    return box


def _check_inside(box: Box, frame: np.ndarray, text: str) -> None:
    height, width = frame.shape[:2]
    if box.x < 0 or box.y < 0 or box.x + box.w > width or box.y + box.h > height:
        raise TrackCommandError(f"--init {text!r}: the box must lie inside the first frame ({width}×{height} px)")


# ------------------------------------------------------------------------------------ track INPUT
def _input_frames(path: Path) -> tuple[Iterator[np.ndarray], int | None, float]:
    """(RGB frames of a video or image folder, their number if known, frames/s for the overlay video)."""
    if not path.exists():
        raise TrackCommandError(f"input {path} not found")
    if not (path.is_dir() or (path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES)):
        raise TrackCommandError(f"input {path} is neither a folder of images nor a video ({', '.join(VIDEO_SUFFIXES)})")
    sources = collect_sources([str(path)])
    fps = DEFAULT_VIDEO_FPS
    if sources[0].kind == "video":
        capture = cv2.VideoCapture(str(path))
        rate = capture.get(cv2.CAP_PROP_FPS)
        capture.release()
        if math.isfinite(rate) and rate > 0:
            fps = float(rate)

    def frames() -> Iterator[np.ndarray]:
        size: tuple[int, ...] | None = None
        for source in sources:
            for _stem, _index, rgb in iter_frames(source):
                if size is None:
                    size = rgb.shape
                elif rgb.shape != size:
                    raise TrackCommandError(f"{source.path} is {rgb.shape[1]}×{rgb.shape[0]} px, the first frame "
                                            f"{size[1]}×{size[0]}: all frames must have one size")
                yield rgb

    counts = [s.frames for s in sources]
    return frames(), (None if 0 in counts else sum(counts)), fps


class _Overlay:
    """Writes each frame with its box drawn into an mp4v video, opened on the first frame."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.writer: cv2.VideoWriter | None = None

    def __call__(self, index: int, frame: np.ndarray, box: Box) -> None:
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        if self.writer is None:
            height, width = bgr.shape[:2]
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height))
            if not self.writer.isOpened():
                raise TrackCommandError(f"cannot write video {self.path}")
        x0, y0 = round(box.x), round(box.y)
        x1, y1 = round(box.x + box.w) - 1, round(box.y + box.h) - 1
        cv2.rectangle(bgr, (x0, y0), (x1, y1), BOX_COLOUR, 2)
        cv2.putText(bgr, str(index + 1), (5, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, BOX_COLOUR, 1, cv2.LINE_AA)
        self.writer.write(bgr)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def run_track(args: argparse.Namespace) -> int:
    """``jetbridge track INPUT --init x,y,w,h --out DIR``."""
    init = parse_init(args.init)
    source = Path(args.input)
    frames, total, fps = _input_frames(source)
    out = Path(args.out)
    if source.is_file() and source.resolve() == (out / OVERLAY_NAME).resolve():
        raise TrackCommandError(f"refusing to overwrite the input {source} with the overlay; choose another --out")
    _check_known([args.tracker])
    tracker = make_tracker(args.tracker, _options(args))
    first = next(frames, None)
    if first is None:
        raise TrackCommandError(f"no frames in {source}")
    _check_inside(init, first, args.init)
    prepare_out_dir(out)
    overlay = _Overlay(out / OVERLAY_NAME, fps)
    progress = Progress(f"track: {args.tracker}")
    try:
        result = track_frames(tracker, itertools.chain([first], frames), init, total, progress, overlay)
    finally:
        overlay.close()
    wall_s = time.perf_counter() - progress.start
    progress.finish(f"{result.fps:.1f} frames/s")
    _write_boxes(out / BOXES_NAME, result.boxes)
    summary = {
        "tracker": result.tracker,
        "input": str(source),
        "init": list(init.as_tuple()),
        "frames": result.frames,
        "fps": result.fps,
        "wall_s": wall_s,
        "threads": args.threads,
        "failure": None if result.failure is None else {"frame": result.failure.frame + 1,
                                                        "error": result.failure.error},
        "lost_frames": getattr(tracker, "lost", None),
        "outputs": {"boxes": BOXES_NAME, "overlay": OVERLAY_NAME},
    }
    _write_json(out / SUMMARY_NAME, summary)
    note = "" if result.failure is None else f" (tracker failed at frame {result.failure.frame + 1}: " \
        f"{result.failure.error}; the last box stands from there)"
    print(f"tracked {result.frames} frame(s) with {result.tracker}, {result.fps:.1f} frames/s{note}; results in "
          f"{out}", file=sys.stderr)
    return EXIT_OK


# ------------------------------------------------------------------------------------ track eval
def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                return value.strip()
    except OSError:
        pass
    return None


def machine_info() -> dict[str, Any]:
    """Processor, CPU model, cores, and the versions of the libraries that set the speed."""
    try:
        import onnxruntime
        ort_version: str | None = onnxruntime.__version__
    except ImportError:
        ort_version = None
    return {
        "machine": {"processor": platform.processor(), "cpu_model": _cpu_model(), "cores": os.cpu_count(),
                    "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                    "platform": platform.platform()},
        "versions": {"opencv": cv2.__version__, "onnxruntime": ort_version, "numpy": np.__version__,
                     "python": platform.python_version()},
    }


def _select_sequences(data: Path, names: list[str] | None) -> list[OtbSequence]:
    if not data.is_dir():
        raise TrackCommandError(f"no data folder {data} (set --data or JETBRIDGE_OTB_DATA)")
    sequences = find_sequences(data)
    if not sequences:
        raise TrackCommandError(f"no OTB sequences in {data} (subfolders with groundtruth_rect.txt and img/)")
    if not names:
        return sequences
    by_name = {s.name: s for s in sequences}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise TrackCommandError(f"unknown sequence {', '.join(map(repr, unknown))} in {data}; known: "
                                f"{', '.join(by_name)}")
    return [by_name[n] for n in _unique(names)]


def _available(names: list[str], options: TrackerOptions) -> tuple[list[str], dict[str, str]]:
    available: list[str] = []
    unavailable: dict[str, str] = {}
    for name in names:
        try:
            make_tracker(name, options)
        except TrackerError as exc:
            unavailable[name] = str(exc)
        else:
            available.append(name)
    return available, unavailable


def _pct(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{100 * value:.1f}"


def _num(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.1f}"


def eval_markdown(report: dict[str, Any]) -> str:
    """eval.md: one row per tracker × sequence and one mean row per tracker."""
    lines = ["OTB one-pass evaluation: success AUC (IoU thresholds 0…1 step 0.05, a frame succeeds at t when "
             "IoU > t) and precision at 20 px (centre error <= 20 px), in %; frames/s of the tracker's update "
             "alone, and of the whole pass (image reading included). Mean: AUC and P@20 averaged over sequences, "
             "frames/s pooled over all frames.", "",
             "| tracker | sequence | frames | AUC % | P@20 % | frames/s (update) | frames/s (whole pass) | "
             "update p50 / p95 / p99 ms | failures |",
             "|---|---|---|---|---|---|---|---|---|"]

    def latency(row: dict[str, Any]) -> str:
        return " / ".join(_num(row.get(f"update_{q}_ms")) for q in ("p50", "p95", "p99"))

    for name, entry in report["trackers"].items():
        for seq, row in entry["sequences"].items():
            lines.append(f"| {name} | {seq} | {row['frames']} | {_pct(row['auc'])} | {_pct(row['precision_20'])} | "
                         f"{_num(row['fps'])} | {_num(row['wall_fps'])} | {latency(row)} | {row['failures']} |")
        mean = entry["mean"]
        lines.append(f"| **{name}** | **mean** | {mean['frames']} | **{_pct(mean['auc'])}** | "
                     f"**{_pct(mean['precision_20'])}** | {_num(mean['fps'])} | {_num(mean['wall_fps'])} | "
                     f"{latency(mean)} | {mean['failures']} |")
    if report["unavailable"]:
        lines += ["", "Unavailable here: " + "; ".join(f"{n} ({r})" for n, r in report["unavailable"].items())]
    return "\n".join(lines) + "\n"


def _plots(out: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], means: dict[str, tuple[float, float]]) -> bool:
    """success.png, precision.png and plots.png (both side by side); False without matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        print("jetbridge track eval: matplotlib is not installed (it comes with the `sim` extra); plots skipped",
              file=sys.stderr)
        return False

    def draw(ax: Any, which: int) -> None:
        for name, pair in curves.items():
            auc, p20 = means[name]
            if which == 0:
                ax.plot(SUCCESS_THRESHOLDS, pair[0], label=f"{name} [{_pct(auc)}]")
            else:
                ax.plot(PRECISION_THRESHOLDS_PX, pair[1], label=f"{name} [{_pct(p20)}]")
        if which == 0:
            ax.set(title="Success plot of OPE (legend: AUC %)", xlabel="overlap threshold (IoU)",
                   ylabel="success rate", xlim=(0, 1), ylim=(0, 1.02))
        else:
            ax.set(title=f"Precision plot of OPE (legend: at {PRECISION_AT_PX} px, %)",
                   xlabel="location error threshold (px)", ylabel="precision", xlim=(0, 50), ylim=(0, 1.02))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left" if which == 0 else "lower right", fontsize="small")

    for name, which in (("success.png", 0), ("precision.png", 1)):
        fig = Figure(figsize=(5, 4.2), dpi=100)
        FigureCanvasAgg(fig)
        draw(fig.add_subplot(1, 1, 1), which)
        fig.tight_layout()
        fig.savefig(out / name)
    fig = Figure(figsize=(10, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    draw(fig.add_subplot(1, 2, 1), 0)
    draw(fig.add_subplot(1, 2, 2), 1)
    fig.tight_layout()
    fig.savefig(out / "plots.png")
    return True


def run_eval(args: argparse.Namespace) -> int:
    """``jetbridge track eval``: every tracker on every sequence, scored; writes the report."""
    data = Path(args.data) if args.data else default_data_dir()
    sequences = _select_sequences(data, args.sequences)
    requested = _unique(args.trackers) if args.trackers else list(DEFAULT_EVAL_TRACKERS)
    _check_known(requested)
    options = _options(args)
    names, unavailable = _available(requested, options)
    for name, reason in unavailable.items():
        print(f"jetbridge track eval: {name} unavailable, left out: {reason}", file=sys.stderr)
    if not names:
        raise TrackCommandError(f"no tracker available among {', '.join(requested)}")
    out = Path(args.out)
    prepare_out_dir(out)

    trackers: dict[str, Any] = {}
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    means: dict[str, tuple[float, float]] = {}
    for name in names:
        folder = out / name
        prepare_out_dir(folder)
        rows: dict[str, Any] = {}
        scores: list[SequenceScore] = []
        updates = update_s = frames = wall = 0.0
        all_updates: list[np.ndarray] = []
        for sequence in sequences:
            tracker = make_tracker(name, options)
            progress = Progress(f"track eval: {name} {sequence.name}", interval_s=math.inf)
            start = time.perf_counter()
            result = run_one_pass(tracker, sequence, progress)
            wall_s = time.perf_counter() - start
            score = score_sequence(result.boxes, sequence.ground_truth)
            scores.append(score)
            updates += len(result.update_s)
            update_s += float(np.sum(result.update_s))
            all_updates.append(np.asarray(result.update_s, float))
            frames += result.frames
            wall += wall_s
            _write_boxes(folder / f"{sequence.name}.txt", result.boxes)
            failed = "" if result.failure is None else \
                f", FAILED at frame {result.failure.frame + 1}: {result.failure.error}"
            progress.finish(f"{result.fps:.1f} frames/s, AUC {_pct(score.auc)} %, P@20 {_pct(score.precision_20)} %"
                            f"{failed}")
            rows[sequence.name] = {
                "auc": score.auc, "precision_20": score.precision_20, "fps": result.fps,
                "wall_fps": result.frames / wall_s if wall_s > 0 else math.nan, "frames": result.frames,
                "scored_frames": score.frames, "failures": result.failures,
                "failure": None if result.failure is None else {"frame": result.failure.frame + 1,
                                                                "error": result.failure.error},
                "lost_frames": getattr(tracker, "lost", None), "init_s": result.init_s,
                **_latency_ms(result.update_s),
                "success_curve": score.success, "precision_curve": score.precision,
            }
        auc, p20 = mean_score(scores)
        means[name] = (auc, p20)
        curves[name] = (np.mean([s.success for s in scores], axis=0), np.mean([s.precision for s in scores], axis=0))
        trackers[name] = {"sequences": rows, "mean": {
            "auc": auc, "precision_20": p20, "fps": updates / update_s if update_s > 0 else math.nan,
            "wall_fps": frames / wall if wall > 0 else math.nan,
            **_latency_ms(np.concatenate(all_updates) if all_updates else np.zeros(0)),
            "peak_rss_mib": _peak_rss_mib(),
            "frames": sum(r["frames"] for r in rows.values()), "failures": sum(r["failures"] for r in rows.values()),
            "success_curve": curves[name][0], "precision_curve": curves[name][1]}}

    report: dict[str, Any] = {
        "protocol": {
            "name": "OTB one-pass evaluation (OPE)",
            "success": "fraction of frames with IoU > t, t in success_thresholds; auc = mean of those rates",
            "success_thresholds": SUCCESS_THRESHOLDS,
            "precision": "fraction of frames with centre error <= t px, t in precision_thresholds_px",
            "precision_thresholds_px": PRECISION_THRESHOLDS_PX,
            "precision_at_px": PRECISION_AT_PX,
            "first_frame": "scored; the tracker's box there is the ground truth it starts from",
            "invalid_ground_truth": "rows with w or h <= 0 or NaN are left out of numerators and denominators",
            "fps": "frames after the first per second of the tracker's update() alone",
            "wall_fps": "frames per second of the whole pass: reading and converting the images, init and updates",
            "mean": "auc and precision_20: mean over sequences; fps and wall_fps: pooled over all frames",
            "failure": "the tracker raised or gave a non-finite box at failure.frame (1-based) and was not called "
                       "again; its last good box was scored for the rest of the sequence",
        },
        "data": str(data),
        "sequences": {s.name: len(s) for s in sequences},
        "threads": args.threads,
        "trackers": trackers,
        "unavailable": unavailable,
        **machine_info(),
    }
    _write_json(out / EVAL_JSON, report)
    markdown = eval_markdown(report)
    _write_text(out / EVAL_MD, markdown)
    _plots(out, curves, means)
    print(markdown, end="")
    return EXIT_OK


# ------------------------------------------------------------------------------------ parsers
def _threads(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"threads must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"threads must be >= 0, got {text}")
    return value


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_threads, default=TrackerOptions.threads, metavar="N",
                   help=f"OpenCV threads (cv2.setNumThreads); 0 = OpenCV's choice (default: {TrackerOptions.threads})")
    p.add_argument("--nanotrack-dir", metavar="DIR",
                   help="folder of the NanoTrack v2 ONNX files, checked by SHA-256 (default: $JETBRIDGE_NANOTRACK_DIR, "
                   "else ../shared/models/nanotrack from the project)")


METRIC = ("The score is the OTB one-pass evaluation: the tracker starts from the first frame's ground truth and runs "
          "to the end; success AUC is the mean, over IoU thresholds t = 0, 0.05, ..., 1, of the fraction of frames "
          "with IoU > t, and precision is the fraction with centre error <= 20 px.")


def _latency_ms(update_s: np.ndarray) -> dict[str, float]:
    """p50/p95/p99 of the per-frame update times (ms; NaN with none)."""
    values = np.asarray(update_s, float)
    if values.size == 0:
        return {"update_p50_ms": math.nan, "update_p95_ms": math.nan, "update_p99_ms": math.nan}
    p50, p95, p99 = np.percentile(values * 1e3, [50.0, 95.0, 99.0])
    return {"update_p50_ms": float(p50), "update_p95_ms": float(p95), "update_p99_ms": float(p99)}


def _peak_rss_mib() -> float:
    """The process's peak resident memory so far (MiB; it never decreases, so it covers every
    tracker run before it)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _eval_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Run each tracker over each OTB sequence of the data folder (a subfolder with "
        "groundtruth_rect.txt and img/; a sequence has as many frames as ground-truth boxes) and score it. "
        f"{METRIC} Writes OUT/<tracker>/<sequence>.txt (the boxes, OTB format, 1-based), OUT/{EVAL_JSON} "
        f"(per tracker and sequence: auc, precision_20, fps, frames, failures; the means; the machine and "
        f"library versions), OUT/{EVAL_MD} (the table) and, with matplotlib, OUT/success.png, OUT/precision.png "
        "and OUT/plots.png. A tracker that cannot run here is named on stderr and left out. Exit status 0, or 2 "
        "with a one-line reason (missing data folder, no sequences, unknown tracker or sequence).")
    parser.add_argument("--data", metavar="DIR", help="folder of OTB sequences (default: $JETBRIDGE_OTB_DATA, else "
                        "../shared/data/tracking/otb from the project)")
    parser.add_argument("--out", default=DEFAULT_EVAL_OUT, metavar="DIR",
                        help=f"output folder, created if absent (default: {DEFAULT_EVAL_OUT})")
    parser.add_argument("--tracker", dest="trackers", nargs="+", metavar="NAME",
                        help=f"trackers to run, of {', '.join(TRACKERS)} (default: those of "
                        f"{' '.join(DEFAULT_EVAL_TRACKERS)} available here)")
    parser.add_argument("--sequence", dest="sequences", nargs="+", metavar="NAME",
                        help="sequences (subfolder names) to run (default: all)")
    _common(parser)
    parser.set_defaults(handler=run_eval)
    return parser


def _run_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Follow one target through a video file or a folder of images (sorted by name), starting "
        f"from the box --init on the first frame. Writes DIR/{BOXES_NAME} (one box per frame, OTB format: 1-based "
        f"x,y,w,h in px), DIR/{OVERLAY_NAME} (the frames with the box drawn, mp4v, at the video's frame rate or "
        f"{DEFAULT_VIDEO_FPS:g} frames/s for a folder) and DIR/{SUMMARY_NAME} (tracker, frames, frames/s of the "
        "tracker's updates). Exit status 0, or 2 with a one-line reason (missing or unreadable input, bad --init, "
        "unknown tracker).")
    parser.add_argument("input", metavar="INPUT", help="video file or folder of images")
    parser.add_argument("--init", required=True, metavar="x,y,w,h",
                        help="the target's box in the first frame: 0-based pixels, top-left corner, width, height")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder, created if absent")
    parser.add_argument("--tracker", default=DEFAULT_RUN_TRACKER, metavar="NAME",
                        help=f"tracker, of {', '.join(TRACKERS)} (default: {DEFAULT_RUN_TRACKER})")
    _common(parser)
    parser.set_defaults(handler=run_track)
    return parser


def _join_negative_init(argv: list[str]) -> list[str]:
    """``--init -1,2,3,4`` as ``--init=-1,2,3,4``: argparse takes a value starting with '-' and a digit
    that is not a plain number for an option."""
    out: list[str] = []
    items = iter(argv)
    for item in items:
        if item == "--init":
            value = next(items, None)
            if value is None:
                out.append(item)
            elif value[:1] == "-" and (value[1:2].isdigit() or value[1:2] == "."):
                out.append(f"--init={value}")
            else:
                out += [item, value]
        else:
            out.append(item)
    return out


#: Entry-point group of ``jetbridge track`` subcommands that live above onboard (``train``).
TRACK_PLUGINS = "jetbridge.track_commands"


def _run_train(prog: str, argv: list[str]) -> int:
    """``jetbridge track train``: the meta-training registered under :data:`TRACK_PLUGINS` (it needs the
    project's models_onnx package and CamVid, which a robot's base install may lack)."""
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=TRACK_PLUGINS) if ep.name == "train"]
    if not found:
        print(f"{prog} train: error: the meta-training is not in this install (it comes with the project's "
              "models_onnx package: pip install -e . from the source tree)", file=sys.stderr)
        return EXIT_ERROR
    try:
        train_main = found[0].load()
    except ImportError as exc:
        print(f"{prog} train: error: the meta-training cannot load here: {exc}", file=sys.stderr)
        return EXIT_ERROR
    return int(train_main(argv, prog=f"{prog} train"))


def _dispatch(args: argparse.Namespace) -> int:
    prog = args.track_prog
    if args.target == "train":  # the head's offline meta-training, a plugin of the PC side (models_onnx)
        return _run_train(prog, args.rest)
    if args.target == "eval":
        prog, sub = f"{prog} eval", _eval_parser(f"{prog} eval")
        parsed = sub.parse_args(args.rest)
    else:
        parsed = _run_parser(prog).parse_args(_join_negative_init([args.target, *args.rest]))
    try:
        return int(parsed.handler(parsed))
    except (TrackCommandError, TrackerError, OtbFormatError, SegmentError) as exc:
        message = " ".join(str(exc).split())
        print(f"{prog}: error: {message}", file=sys.stderr)
        return EXIT_ERROR


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge track INPUT --init x,y,w,h --out DIR`` and ``jetbridge track eval``."""
    parser = subparsers.add_parser(
        "track", help="follow one object through a video or image folder; `track eval` scores trackers on OTB",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "jetbridge track INPUT --init x,y,w,h --out DIR [--tracker NAME]\n"
            f"  Follow one target through a video or a folder of images from the box --init (0-based px) on the\n"
            f"  first frame. Writes {BOXES_NAME} (OTB format, 1-based), {OVERLAY_NAME} (box drawn) and "
            f"{SUMMARY_NAME}.\n"
            f"  Default tracker: {DEFAULT_RUN_TRACKER}. `jetbridge track INPUT --help` for the options.\n\n"
            "jetbridge track eval [--data DIR] [--out DIR] [--tracker NAME ...] [--sequence NAME ...]\n"
            "  The OTB one-pass evaluation: each tracker starts from the first frame's ground truth and runs to\n"
            "  the end of each sequence; success AUC = mean over IoU thresholds 0, 0.05, ..., 1 of the fraction\n"
            "  of frames with IoU > t; precision = fraction of frames with centre error <= 20 px. Writes\n"
            f"  OUT/<tracker>/<sequence>.txt, {EVAL_JSON}, {EVAL_MD} and plots (with matplotlib).\n"
            "  `jetbridge track eval --help` for the options.\n\n"
            "jetbridge track train --out DIR [--iterations N] [--resume] [--ship]\n"
            "  Reptile meta-training of the reptile tracker's head on synthetic sequences made from CamVid\n"
            "  objects (never the OTB sequences); resumable; `jetbridge track train --help` for the rest.\n\n"
            f"Trackers: {', '.join(TRACKERS)}.\n"
            "Exit status 0, or 2 with a one-line reason on a bad input."))
    parser.add_argument("target", metavar="INPUT|eval|train",
                        help="a video file or folder of images, or `eval`, or `train`")
    rest = parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    rest.required = False  # may be empty; without this a missing INPUT is reported as two missing arguments
    parser.set_defaults(func=_dispatch, track_prog=parser.prog)


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.commands.track ...``: the command without an installed entry point."""
    parser = argparse.ArgumentParser(prog="jetbridge")
    register(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(["track", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
