"""The TuSimple lane benchmark: its metric, its file formats, and lanes from instance masks.

A lane is a list of image x positions (px) at the rows ``h_samples`` (px, top to bottom), with
``ABSENT`` (-2) where the lane is not there.

The metric follows the benchmark's definition (its LaneEval ``bench``):

* each ground-truth lane gets a threshold of ``pixel_threshold / cos(angle)``, the angle being
  that of a straight line x = k·y + b fitted to its points (angle = atan k; a vertical lane has
  angle 0 and the plain 20 px, a slanted one a wider threshold, since a horizontal shift of a
  slanted line is a smaller perpendicular distance);
* a predicted point matches when |x_pred − x_gt| < threshold; the accuracy of a prediction
  against a lane is matched points / the lane's points;
* every ground-truth lane takes its best accuracy over the predictions; it counts as found
  when that reaches ``accuracy_threshold`` (0.85);
* per image: accuracy = sum of every ground-truth lane's best accuracy / max(min(4, lanes), 1);
  with more than 4 labelled lanes the worst one is dropped (and one missed lane forgiven);
  FP = predictions that are no lane's best match at or above the threshold / predictions;
  FN = lanes not found / max(min(4, lanes), 1);
* more than ``max_extra_predictions`` (2) predictions beyond the labelled lanes scores the image
  (0, 0, 1), as does a run time above ``max_run_time_ms`` when one is set.

Points where the ground truth is absent: ``absent_points = "ignore"`` (the default) leaves them
out, so a lane's accuracy is matched / its labelled points and a prediction is not judged beyond
the label; ``"official"`` scores every h-sample as the benchmark's code does (a row where both
are absent counts as a match, a predicted point where the lane is absent as a miss, divided by
all h-samples). A predicted ``ABSENT`` where the lane is labelled is a miss in both.

FP here counts distinct predictions; the benchmark's code subtracts the number of found lanes
from the number of predictions, which differs only when one prediction is the best match of two
labelled lanes (lanes closer together than the threshold).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from onboard.runtime.config import bounded

ABSENT = -2
#: The benchmark's rows: 160, 170, ..., 710 (px) of the 1280×720 frame.
DEFAULT_H_SAMPLES: tuple[int, ...] = tuple(range(160, 711, 10))
#: Lanes the per-image normalisation counts at most.
MAX_COUNTED_LANES = 4

Lane = Sequence[float]


class TusimpleFormatError(ValueError):
    """A TuSimple label or prediction file (or one of its lines) that does not follow the format."""


@dataclass(frozen=True)
class TusimpleMetricConfig:
    """The metric's parameters (the benchmark's values by default)."""

    pixel_threshold: float = bounded(20.0, gt=0.0, doc="point match threshold of a vertical lane (px)")
    accuracy_threshold: float = bounded(0.85, gt=0.0, le=1.0, doc="lane found at this accuracy")
    absent_points: Literal["ignore", "official"] = "ignore"
    max_extra_predictions: int = bounded(2, ge=0, doc="predictions beyond the labelled lanes before (0, 0, 1)")
    max_run_time_ms: float | None = bounded(None, gt=0.0, doc="slower frames score (0, 0, 1); unset: no limit")


@dataclass(frozen=True)
class ImageScore:
    """The metric of one image. ``lane_accuracy[i]``: labelled lane i's best accuracy;
    ``best_prediction[i]``: the index of that prediction (None without predictions)."""

    accuracy: float
    fp: float
    fn: float
    gt_lanes: int
    pred_lanes: int
    found_lanes: int
    lane_accuracy: tuple[float, ...] = ()
    best_prediction: tuple[int | None, ...] = ()
    capped: bool = False


def _valid(xs: np.ndarray) -> np.ndarray:
    return np.isfinite(xs) & (xs >= 0)


def lane_angle(xs: Lane, h_samples: Sequence[float]) -> float:
    """Angle (rad) of the straight line x = k·y + b through the lane's points: atan(k); 0 with
    fewer than two points."""
    x = np.asarray(xs, dtype=float)
    y = np.asarray(h_samples, dtype=float)
    keep = _valid(x)
    if keep.sum() < 2 or np.ptp(y[keep]) == 0:
        return 0.0
    k = np.polyfit(y[keep], x[keep], 1)[0]
    return float(math.atan(k))


def lane_threshold(xs: Lane, h_samples: Sequence[float], pixel_threshold: float = 20.0) -> float:
    """The lane's match threshold (px): ``pixel_threshold / cos(lane_angle)``."""
    return pixel_threshold / math.cos(lane_angle(xs, h_samples))


def line_accuracy(pred: Lane, gt: Lane, threshold: float,
                  absent_points: Literal["ignore", "official"] = "ignore") -> float:
    """Share of the labelled lane's points that the prediction matches (see the module docstring
    for ``absent_points``). Lanes of different lengths raise TusimpleFormatError."""
    p = np.asarray(pred, dtype=float)
    g = np.asarray(gt, dtype=float)
    if p.shape != g.shape:
        raise TusimpleFormatError(f"a predicted lane has {p.size} points, the labelled lane {g.size}")
    p_ok, g_ok = _valid(p), _valid(g)
    hits = p_ok & g_ok & (np.abs(np.where(p_ok, p, 0.0) - np.where(g_ok, g, 0.0)) < threshold)
    if absent_points == "official":
        return float((hits | (~p_ok & ~g_ok)).sum()) / max(g.size, 1)
    labelled = int(g_ok.sum())
    return float(hits.sum()) / labelled if labelled else 0.0


def score_image(pred_lanes: Sequence[Lane], gt_lanes: Sequence[Lane], h_samples: Sequence[float],
                run_time_ms: float | None = None, config: TusimpleMetricConfig | None = None) -> ImageScore:
    """The metric of one image: predictions against labelled lanes, all at ``h_samples``."""
    config = config or TusimpleMetricConfig()
    n_samples = len(h_samples)
    for what, lanes in (("predicted", pred_lanes), ("labelled", gt_lanes)):
        for i, lane in enumerate(lanes):
            if len(lane) != n_samples:
                raise TusimpleFormatError(f"{what} lane {i} has {len(lane)} points for {n_samples} h_samples")
    n_gt, n_pred = len(gt_lanes), len(pred_lanes)
    too_slow = config.max_run_time_ms is not None and run_time_ms is not None and run_time_ms > config.max_run_time_ms
    if too_slow or n_pred > n_gt + config.max_extra_predictions:
        return ImageScore(0.0, 0.0, 1.0, n_gt, n_pred, 0, capped=True)
    accuracies: list[float] = []
    best: list[int | None] = []
    found_by: set[int] = set()
    fn = 0
    for gt in gt_lanes:
        threshold = lane_threshold(gt, h_samples, config.pixel_threshold)
        accs = [line_accuracy(p, gt, threshold, config.absent_points) for p in pred_lanes]
        if accs:
            j = int(np.argmax(accs))
            accuracies.append(accs[j])
            best.append(j)
        else:
            accuracies.append(0.0)
            best.append(None)
        if accuracies[-1] >= config.accuracy_threshold and best[-1] is not None:
            found_by.add(int(best[-1]))
        else:
            fn += 1
    found = n_gt - fn
    total = sum(accuracies)
    if n_gt > MAX_COUNTED_LANES:
        total -= min(accuracies)
        fn = max(fn - 1, 0)
    denominator = max(min(MAX_COUNTED_LANES, n_gt), 1)
    fp = (n_pred - len(found_by)) / n_pred if n_pred else 0.0
    return ImageScore(total / denominator, fp, fn / denominator, n_gt, n_pred, found,
                      tuple(accuracies), tuple(best))


@dataclass(frozen=True)
class MetricSummary:
    """Mean of the per-image figures over ``images`` images (the benchmark's totals)."""

    accuracy: float
    fp: float
    fn: float
    images: int
    gt_lanes: int
    pred_lanes: int
    found_lanes: int

    def as_dict(self) -> dict[str, float | int]:
        return {"accuracy": self.accuracy, "fp": self.fp, "fn": self.fn, "images": self.images,
                "gt_lanes": self.gt_lanes, "pred_lanes": self.pred_lanes, "found_lanes": self.found_lanes}


def summarize(scores: Iterable[ImageScore]) -> MetricSummary | None:
    """The benchmark's result over images: mean accuracy, FP and FN (None for no images)."""
    items = list(scores)
    if not items:
        return None
    return MetricSummary(
        accuracy=float(np.mean([s.accuracy for s in items])),
        fp=float(np.mean([s.fp for s in items])),
        fn=float(np.mean([s.fn for s in items])),
        images=len(items),
        gt_lanes=sum(s.gt_lanes for s in items),
        pred_lanes=sum(s.pred_lanes for s in items),
        found_lanes=sum(s.found_lanes for s in items),
    )


# ------------------------------------------------------------------------- ego lane and neighbours
@dataclass(frozen=True)
class LaneRoles:
    """Indices into a frame's lanes: the ego lane's left and right boundaries and the next ones
    outward (None where there is none)."""

    ego_left: int | None
    ego_right: int | None
    left_neighbour: int | None
    right_neighbour: int | None

    @property
    def ego(self) -> list[int]:
        return [i for i in (self.ego_left, self.ego_right) if i is not None]

    @property
    def neighbours(self) -> list[int]:
        return [i for i in (self.left_neighbour, self.right_neighbour) if i is not None]


def bottom_x(xs: Lane, h_samples: Sequence[float], bottom_y: float = 719.0, fit_points: int = 8) -> float | None:
    """The lane's x (px) on row ``bottom_y``, extrapolated by a straight line through its lowest
    ``fit_points`` points (its lowest point's x when it has one point; None when it has none)."""
    x = np.asarray(xs, dtype=float)
    y = np.asarray(h_samples, dtype=float)
    keep = _valid(x)
    if not keep.any():
        return None
    order = np.argsort(y[keep])[::-1][:fit_points]
    yk, xk = y[keep][order], x[keep][order]
    if len(yk) < 2 or np.ptp(yk) == 0:
        return float(xk[0])
    k, b = np.polyfit(yk, xk, 1)
    return float(k * bottom_y + b)


def lane_roles(lanes: Sequence[Lane], h_samples: Sequence[float], image_width: float = 1280.0,
               bottom_y: float = 719.0) -> LaneRoles:
    """Which lanes bound the ego lane: on the bottom row, the nearest left and right of the image
    centre (a lane exactly at the centre counts as right); the neighbours are the next ones
    outward on either side."""
    centre = image_width / 2.0
    at_bottom = [(bottom_x(lane, h_samples, bottom_y), i) for i, lane in enumerate(lanes)]
    left = sorted(((x, i) for x, i in at_bottom if x is not None and x < centre), reverse=True)
    right = sorted((x, i) for x, i in at_bottom if x is not None and x >= centre)

    def pick(side: list[tuple[float, int]], k: int) -> int | None:
        return side[k][1] if len(side) > k else None

    return LaneRoles(pick(left, 0), pick(right, 0), pick(left, 1), pick(right, 1))


#: The groups of lanes the evaluation reports.
GROUPS = ("all", "ego", "neighbours")


def score_groups(pred_lanes: Sequence[Lane], gt_lanes: Sequence[Lane], h_samples: Sequence[float],
                 run_time_ms: float | None = None, config: TusimpleMetricConfig | None = None,
                 image_width: float = 1280.0, bottom_y: float = 719.0) -> dict[str, ImageScore | None]:
    """The metric of one image over every labelled lane (``all``), over the ego lane's two boundaries
    (``ego``) and over the neighbouring boundaries (``neighbours``; None where none is labelled).

    The ego and neighbour roles of both the labelled and the predicted lanes come from the same
    rule (``lane_roles``), so each group compares like with like: the predicted ego boundaries
    against the labelled ones, the predicted neighbours against the labelled neighbours.
    """
    gt_roles = lane_roles(gt_lanes, h_samples, image_width, bottom_y)
    pred_roles = lane_roles(pred_lanes, h_samples, image_width, bottom_y)
    scores: dict[str, ImageScore | None] = {"all": score_image(pred_lanes, gt_lanes, h_samples, run_time_ms, config)}
    scores["ego"] = score_image([pred_lanes[i] for i in pred_roles.ego], [gt_lanes[i] for i in gt_roles.ego],
                                h_samples, run_time_ms, config)
    scores["neighbours"] = (score_image([pred_lanes[i] for i in pred_roles.neighbours],
                                        [gt_lanes[i] for i in gt_roles.neighbours], h_samples, run_time_ms, config)
                            if gt_roles.neighbours else None)
    return scores


# ----------------------------------------------------------------------------- ground truth
def lanes_from_instance_mask(mask: np.ndarray, h_samples: Sequence[int] = DEFAULT_H_SAMPLES,
                             min_pixels: int = 1) -> list[list[float]]:
    """Labelled lanes of an instance mask (one grey level per lane, 0 = background): for each
    level, in increasing order, the mean x (px) of its pixels on every h-sample row, ABSENT where
    it has fewer than ``min_pixels`` there. Levels that touch no h-sample row are left out."""
    if mask.ndim != 2:
        raise ValueError(f"an instance mask has one channel, got shape {mask.shape}")
    height = mask.shape[0]
    rows = [int(h) for h in h_samples]
    if any(not 0 <= r < height for r in rows):
        raise ValueError(f"h_samples reach outside the mask's {height} rows")
    levels = [int(v) for v in np.unique(mask) if v != 0]
    columns = np.arange(mask.shape[1], dtype=float)
    lanes: list[list[float]] = []
    for level in levels:
        lane: list[float] = []
        for r in rows:
            hit = mask[r] == level
            count = int(hit.sum())
            lane.append(float(columns[hit].mean()) if count >= min_pixels else float(ABSENT))
        if any(x != ABSENT for x in lane):
            lanes.append(lane)
    return lanes


# ----------------------------------------------------------------------------- predictions
def boundary_xs(boundary: Any, h_samples: Sequence[float], image_size: tuple[int, int] = (1280, 720),
                work_size: tuple[int, int] = (1280, 720)) -> list[int]:
    """A lane boundary's x (px, rounded) at ``h_samples`` of an image of ``image_size`` (w, h);
    ``boundary.image_x_at`` works in the ``work_size`` frame. ABSENT outside the boundary's
    extent or outside the image."""
    sx = image_size[0] / work_size[0]
    sy = image_size[1] / work_size[1]
    ys = np.asarray(h_samples, dtype=float) / sy
    xs = np.asarray(boundary.image_x_at(ys), dtype=float) * sx
    out: list[int] = []
    for x in xs:
        out.append(int(np.rint(x)) if np.isfinite(x) and 0 <= x < image_size[0] else ABSENT)
    return out


@dataclass(frozen=True)
class TusimpleRecord:
    """One line of a label or prediction file. ``run_time_ms`` is None in label files."""

    raw_file: str
    lanes: tuple[tuple[float, ...], ...]
    h_samples: tuple[int, ...]
    run_time_ms: float | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def as_json(self) -> str:
        """The record as one JSON line (no newline): raw_file, lanes, h_samples, run_time."""
        data: dict[str, Any] = {"raw_file": self.raw_file,
                                "lanes": [[_json_number(x) for x in lane] for lane in self.lanes],
                                "h_samples": list(self.h_samples)}
        if self.run_time_ms is not None:
            data["run_time"] = round(float(self.run_time_ms), 3)
        return json.dumps(data, separators=(",", ":"), allow_nan=False)


def _json_number(x: float) -> int | float:
    return int(x) if float(x).is_integer() else float(x)


def parse_record(line: str, where: str = "<line>") -> TusimpleRecord:
    """One JSON line of a label or prediction file; TusimpleFormatError naming ``where``."""
    try:
        data = json.loads(line)
    except ValueError as exc:
        raise TusimpleFormatError(f"{where}: not JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise TusimpleFormatError(f"{where}: expected a JSON object")
    for key in ("raw_file", "lanes", "h_samples"):
        if key not in data:
            raise TusimpleFormatError(f"{where}: no '{key}'")
    raw_file, lanes, h_samples = data["raw_file"], data["lanes"], data["h_samples"]
    if not isinstance(raw_file, str):
        raise TusimpleFormatError(f"{where}: 'raw_file' must be a string")
    if not isinstance(h_samples, list) or not all(_is_number(h) for h in h_samples):
        raise TusimpleFormatError(f"{where}: 'h_samples' must be a list of numbers")
    if not isinstance(lanes, list) or not all(isinstance(lane, list) for lane in lanes):
        raise TusimpleFormatError(f"{where}: 'lanes' must be a list of lists")
    for i, lane in enumerate(lanes):
        if len(lane) != len(h_samples) or not all(_is_number(x) for x in lane):
            raise TusimpleFormatError(f"{where}: lane {i} must hold {len(h_samples)} numbers, one per h_sample")
    run_time = data.get("run_time")
    if run_time is not None and not _is_number(run_time):
        raise TusimpleFormatError(f"{where}: 'run_time' must be a number")
    extra = {k: v for k, v in data.items() if k not in ("raw_file", "lanes", "h_samples", "run_time")}
    return TusimpleRecord(raw_file, tuple(tuple(float(x) for x in lane) for lane in lanes),
                          tuple(int(h) for h in h_samples), None if run_time is None else float(run_time), extra)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def read_records(path: str | Path) -> list[TusimpleRecord]:
    """Every record of a JSON-lines label or prediction file (blank lines skipped)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TusimpleFormatError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise TusimpleFormatError(f"{path}: not UTF-8 text") from exc
    records = [parse_record(line, f"{path}:{n}") for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not records:
        raise TusimpleFormatError(f"{path}: no records")
    return records


def write_records(path: str | Path, records: Iterable[TusimpleRecord]) -> int:
    """Write records as JSON lines; returns how many."""
    lines = [r.as_json() for r in records]
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return len(lines)


def h_samples_of_labels(path: str | Path) -> tuple[int, ...]:
    """The h_samples of a label file; every record must share them (TusimpleFormatError if not)."""
    records = read_records(path)
    first = records[0].h_samples
    for r in records[1:]:
        if r.h_samples != first:
            raise TusimpleFormatError(f"{path}: records have different h_samples ({r.raw_file}); "
                                      "give a label file of one h_samples set")
    if not first:
        raise TusimpleFormatError(f"{path}: empty h_samples")
    return first
