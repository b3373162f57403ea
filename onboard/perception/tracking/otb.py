"""OTB sequences, OTB box files and the one-pass evaluation (OPE) of a tracker.

A sequence is a folder holding ``groundtruth_rect.txt`` (one ``x,y,w,h`` box per frame, 1-based
pixels, separated by commas, tabs or spaces) and ``img/`` (the frames). It has as many frames as
it has ground-truth boxes: the first ``len(ground truth)`` images of ``img/`` in sorted name order
(some published sequences, e.g. Football1, ship more images than boxes).

The scores follow the OTB toolkit (Wu, Lim and Yang, "Object Tracking Benchmark", TPAMI 2015):

* success curve: at each IoU threshold t in 0, 0.05, …, 1.0 (21 thresholds), the fraction of
  frames whose IoU with the ground truth is *greater than* t; the AUC is the mean of the 21 rates;
* precision curve: at each centre-error threshold 0, 1, …, 50 px, the fraction of frames whose
  centre error is *at most* the threshold; precision at 20 px is its value at 20.

Frame 1 is the initialisation frame and is scored like the others (the tracker's box there is the
given one). Ground-truth rows that are not boxes (w or h <= 0, or NaN) are left out of both the
numerators and the denominators.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from onboard.perception.tracking.types import Box, Tracker, centre_distance, iou

__all__ = [
    "PRECISION_AT_PX",
    "PRECISION_THRESHOLDS_PX",
    "SUCCESS_THRESHOLDS",
    "FrameFailure",
    "OtbFormatError",
    "OtbSequence",
    "SequenceScore",
    "TrackResult",
    "find_sequences",
    "load_sequence",
    "mean_score",
    "precision_curve",
    "read_boxes",
    "run_one_pass",
    "score_sequence",
    "success_curve",
    "track_frames",
    "valid_rows",
    "write_boxes",
]

GROUND_TRUTH_NAME = "groundtruth_rect.txt"
IMAGE_FOLDER = "img"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
#: IoU thresholds of the success curve: 0, 0.05, …, 1.0.
SUCCESS_THRESHOLDS = np.linspace(0.0, 1.0, 21)
#: Centre-error thresholds of the precision curve, px: 0, 1, …, 50.
PRECISION_THRESHOLDS_PX = np.arange(0, 51, dtype=np.float64)
#: The centre error (px) at which the precision is reported.
PRECISION_AT_PX = 20

_SEPARATORS = re.compile(r"[,\s]+")

ProgressFn = Callable[[int, int | None], None]


class OtbFormatError(Exception):
    """A sequence folder or box file that does not follow the OTB layout (names the file)."""


@dataclass(frozen=True, eq=False)
class OtbSequence:
    """One OTB sequence: its frames (image paths, in order) and ground truth, an N×4 float array of
    0-based boxes ``x, y, w, h`` in pixels (NaN rows where the file says NaN)."""

    name: str
    frames: tuple[Path, ...]
    ground_truth: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def init_box(self) -> Box:
        """The first frame's ground-truth box, where the tracker starts."""
        return Box(*(float(v) for v in self.ground_truth[0]))


# ------------------------------------------------------------------------------------ box files
def _parse_boxes(text: str, source: str) -> np.ndarray:
    rows: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        fields = [f for f in _SEPARATORS.split(stripped) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise OtbFormatError(f"{source} line {number}: {stripped!r} is not four numbers x,y,w,h") from None
        if len(values) != 4:
            raise OtbFormatError(f"{source} line {number}: {len(values)} numbers, expected four (x,y,w,h)")
        rows.append(values)
    return np.asarray(rows, np.float64).reshape(-1, 4)


def read_boxes(path: str | Path) -> np.ndarray:
    """The boxes of an OTB file (1-based ``x,y,w,h`` per line; commas, tabs or spaces) as an N×4
    array of 0-based boxes in pixels. Blank lines are skipped."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise OtbFormatError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from exc
    boxes = _parse_boxes(text, str(path))
    boxes[:, :2] -= 1.0
    return boxes


def write_boxes(path: str | Path, boxes: np.ndarray) -> None:
    """Write N×4 0-based boxes (px) as an OTB file: 1-based ``x,y,w,h`` per line, 2 decimals."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    lines = [f"{x + 1:.2f},{y + 1:.2f},{w:.2f},{h:.2f}" for x, y, w, h in boxes]
    Path(path).write_text("".join(line + "\n" for line in lines))


# ------------------------------------------------------------------------------------ sequences
def _images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                  key=lambda p: p.name)


def valid_rows(boxes: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows of an N×4 box array that are boxes: finite, w > 0 and h > 0."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.all(np.isfinite(boxes), axis=1) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)


def load_sequence(folder: str | Path) -> OtbSequence:
    """The sequence in ``folder`` (``groundtruth_rect.txt`` + ``img/``): the first len(ground
    truth) images in sorted name order. Raises OtbFormatError naming the problem."""
    folder = Path(folder)
    gt_path = folder / GROUND_TRUTH_NAME
    img_dir = folder / IMAGE_FOLDER
    if not gt_path.is_file():
        raise OtbFormatError(f"{folder}: no {GROUND_TRUTH_NAME}")
    if not img_dir.is_dir():
        raise OtbFormatError(f"{folder}: no {IMAGE_FOLDER}/ folder")
    ground_truth = read_boxes(gt_path)
    if len(ground_truth) == 0:
        raise OtbFormatError(f"{gt_path}: no boxes")
    if not valid_rows(ground_truth[:1])[0]:
        raise OtbFormatError(f"{gt_path} line 1: the first frame's box {ground_truth[0].tolist()} is not a box "
                             "(w and h must be > 0); the tracker cannot start from it")
    images = _images(img_dir)
    if len(images) < len(ground_truth):
        raise OtbFormatError(f"{img_dir}: {len(images)} images ({', '.join(IMAGE_SUFFIXES)}) for "
                             f"{len(ground_truth)} ground-truth boxes in {gt_path.name}")
    ground_truth.setflags(write=False)
    return OtbSequence(folder.name, tuple(images[: len(ground_truth)]), ground_truth)


def find_sequences(data_dir: str | Path) -> list[OtbSequence]:
    """Every subfolder of ``data_dir`` holding ``groundtruth_rect.txt`` and ``img/``, loaded, sorted
    by name. Raises OtbFormatError when ``data_dir`` is not a folder or a sequence is malformed."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise OtbFormatError(f"{data_dir} is not a folder")
    folders = sorted((p for p in data_dir.iterdir()
                      if p.is_dir() and (p / GROUND_TRUTH_NAME).is_file() and (p / IMAGE_FOLDER).is_dir()),
                     key=lambda p: p.name)
    return [load_sequence(p) for p in folders]


# ------------------------------------------------------------------------------------ metrics
def success_curve(ious: np.ndarray, thresholds: np.ndarray = SUCCESS_THRESHOLDS) -> np.ndarray:
    """Fraction of the frames with IoU > t for each threshold t (NaN when there are no frames)."""
    ious = np.asarray(ious, np.float64).ravel()
    if len(ious) == 0:
        return np.full(len(thresholds), math.nan)
    return (ious[None, :] > np.asarray(thresholds)[:, None]).mean(axis=1)


def precision_curve(errors: np.ndarray, thresholds: np.ndarray = PRECISION_THRESHOLDS_PX) -> np.ndarray:
    """Fraction of the frames with centre error <= t (px) for each threshold t (NaN when none)."""
    errors = np.asarray(errors, np.float64).ravel()
    if len(errors) == 0:
        return np.full(len(thresholds), math.nan)
    return (errors[None, :] <= np.asarray(thresholds)[:, None]).mean(axis=1)


@dataclass(frozen=True, eq=False)
class SequenceScore:
    """The OPE scores of one tracker on one sequence.

    ``iou`` and ``centre_error`` (px) hold one value per frame, NaN where the ground truth is not a
    box; ``frames`` counts the frames scored (the valid ones). ``auc`` is the mean of ``success``
    (the 21 success rates), ``precision_20`` the precision at 20 px; both are fractions 0..1.
    """

    iou: np.ndarray
    centre_error: np.ndarray
    success: np.ndarray
    precision: np.ndarray
    frames: int

    @property
    def auc(self) -> float:
        return float(np.mean(self.success))

    @property
    def precision_20(self) -> float:
        return float(self.precision[list(PRECISION_THRESHOLDS_PX).index(PRECISION_AT_PX)])


def score_sequence(boxes: np.ndarray, ground_truth: np.ndarray) -> SequenceScore:
    """Score N×4 0-based tracker boxes against the N×4 ground truth (px). A tracker box that is not
    finite scores IoU 0 and an infinite centre error."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    ground_truth = np.asarray(ground_truth, np.float64).reshape(-1, 4)
    if boxes.shape != ground_truth.shape:
        raise ValueError(f"{len(boxes)} tracker boxes for {len(ground_truth)} ground-truth boxes")
    valid = valid_rows(ground_truth)
    finite = np.all(np.isfinite(boxes), axis=1)
    overlap = np.full(len(boxes), math.nan)
    error = np.full(len(boxes), math.nan)
    if len(boxes):
        with np.errstate(invalid="ignore"):
            overlap[valid] = np.where(finite[valid], iou(boxes[valid], ground_truth[valid]), 0.0)
            error[valid] = np.where(finite[valid], centre_distance(boxes[valid], ground_truth[valid]), math.inf)
    return SequenceScore(overlap, error, success_curve(overlap[valid]), precision_curve(error[valid]),
                         int(valid.sum()))


def mean_score(scores: Iterable[SequenceScore]) -> tuple[float, float]:
    """(AUC, precision at 20 px) averaged over sequences, each sequence weighing the same."""
    scores = list(scores)
    if not scores:
        return math.nan, math.nan
    return float(np.mean([s.auc for s in scores])), float(np.mean([s.precision_20 for s in scores]))


# ------------------------------------------------------------------------------------ running
@dataclass(frozen=True)
class FrameFailure:
    """The tracker raised or gave a non-finite box on ``frame`` (0-based); the boxes from there on
    repeat the last good one."""

    frame: int
    error: str


@dataclass(frozen=True, eq=False)
class TrackResult:
    """One tracker's pass over a sequence.

    ``boxes``: N×4 0-based boxes (px), row 0 the initial box. ``update_s``: seconds spent in
    ``update()`` for each frame after the first (N-1 values, frames the tracker was not called on
    left out). ``init_s``: seconds in ``init()``. ``failure``: where the tracker broke, if it did.
    """

    tracker: str
    boxes: np.ndarray
    update_s: np.ndarray
    init_s: float
    failure: FrameFailure | None = None

    @property
    def frames(self) -> int:
        return len(self.boxes)

    @property
    def failures(self) -> int:
        return 0 if self.failure is None else 1

    @property
    def fps(self) -> float:
        """Frames after the first per second of their total update time (NaN with none)."""
        total = float(np.sum(self.update_s))
        return len(self.update_s) / total if len(self.update_s) and total > 0 else math.nan


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[-1] if text else ''}".rstrip(": ")


def track_frames(tracker: Tracker, frames: Iterable[np.ndarray], init: Box, total: int | None = None,
                 progress: ProgressFn | None = None,
                 on_frame: Callable[[int, np.ndarray, Box], None] | None = None) -> TrackResult:
    """Run ``tracker`` over RGB ``frames`` (H×W×3 uint8), starting from ``init`` on the first.

    A tracker that raises, or returns a box that is not finite, is recorded as a failure and not
    called again: the last good box stands for the rest of the frames. Errors of the frame source
    itself propagate. ``progress(done, total)`` is called after every frame, ``on_frame(index,
    frame, box)`` with each frame's box.
    """
    boxes: list[tuple[float, float, float, float]] = []
    update_s: list[float] = []
    init_s = 0.0
    failure: FrameFailure | None = None
    last = init
    for index, frame in enumerate(frames):
        if index == 0:
            t0 = time.perf_counter()
            try:
                tracker.init(frame, init)
            except Exception as exc:  # a tracker's bug must not end the evaluation of the others
                failure = FrameFailure(0, _describe(exc))
            init_s = time.perf_counter() - t0
        elif failure is None:
            t0 = time.perf_counter()
            try:
                box = tracker.update(frame)
                values = np.asarray(box.as_tuple(), np.float64)
                if not np.all(np.isfinite(values)):
                    raise ValueError(f"non-finite box {tuple(values.tolist())}")
            except Exception as exc:
                failure = FrameFailure(index, _describe(exc))
            else:
                last = Box(*(float(v) for v in values))
            update_s.append(time.perf_counter() - t0)
        boxes.append(last.as_tuple())
        if on_frame is not None:
            on_frame(index, frame, last)
        if progress is not None:
            progress(index + 1, total)
    return TrackResult(getattr(tracker, "name", type(tracker).__name__), np.asarray(boxes, np.float64).reshape(-1, 4),
                       np.asarray(update_s, np.float64), init_s, failure)


def _read_rgb(paths: Iterable[Path]) -> Iterable[np.ndarray]:
    for path in paths:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OtbFormatError(f"cannot read image {path}")
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run_one_pass(tracker: Tracker, sequence: OtbSequence, progress: ProgressFn | None = None) -> TrackResult:
    """The one-pass evaluation's run: ``tracker`` starts on frame 1 at the ground-truth box and is
    updated on every later frame (images read with OpenCV, given as RGB). Raises OtbFormatError for
    an unreadable image."""
    return track_frames(tracker, _read_rgb(sequence.frames), sequence.init_box, len(sequence), progress)
