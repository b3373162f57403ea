"""Offline Reptile meta-training of the tracker's head (papers.md, system 4), in numpy with the same
head and Adam the robot runs online.

    python -m models_onnx.tracking.train --out runs/reptile [--iterations 6000] [--resume] [--seed 0]

Per iteration one task: a synthetic sequence (``models_onnx.tracking.synthetic``, objects and
backgrounds of CamVid's train split and half the indoor photos; in 70 % of them an object of the
same kind moves near the target), 64 positives (IoU ≥ 0.7) and 192 negatives (IoU ≤ 0.5, a quarter
of them on that distractor when it is in view) pooled from two of its frames through the frozen
feature model, each frame's
search region centred on the box of the frame before (as tracking sees it); ``inner_steps`` Adam
steps on conv5–FC from θ give θ̃; then θ ← θ + ε(θ̃ − θ), ε annealed linearly. The BN statistics
follow the tasks' activations (a running mean, fixed within a task).

Development set (it selects the checkpoint, nothing else is looked at): tasks made the same way
from CamVid's val split and the other indoor photos. Each is scored as the tracker starts: 3 Adam
steps on the first frame's 32 positives / 96 negatives, then 256 candidates around the previous
box in each later frame; the score is the mean IoU of the 5 best candidates' mean box with the
truth. The OTB sequences are never used here.

Writes into --out: ``checkpoint.npz`` (resumable), ``curve.json`` and ``curve.png`` (the dev score
against iterations, and the random-initialisation baseline), ``head.npz`` (the best dev score's θ)
and, with ``--ship``, copies it to ``models_onnx/tracker_head_reptile.npz`` with its record
``tracker_head_reptile.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models_onnx.manifest_io import MODELS_DIR, source_commit
from models_onnx.tracking.synthetic import SyntheticConfig, SyntheticSource, make_sequence
from onboard.perception.tracking import head
from onboard.perception.tracking.features import FeaturePooler, search_region
from onboard.perception.tracking.reptile import FEATURE_MODEL, HEAD_INIT, ReptileTrackerConfig
from onboard.perception.tracking.samples import draw, draw_by_iou
from onboard.perception.tracking.types import Box, iou

_TRACKER = ReptileTrackerConfig()  # the online tracker's sampling, the same in meta-training
POSITIVE, NEGATIVE, CANDIDATES = _TRACKER.positive_spec, _TRACKER.negative_spec, _TRACKER.candidate_spec


@dataclass(frozen=True)
class ReptileConfig:
    """The meta-training's numbers."""

    iterations: int = 6000
    positives: int = 64
    negatives: int = 192
    positive_min_iou: float = 0.7
    negative_max_iou: float = 0.5
    inner_steps: int = 5
    inner_learning_rate: float = 1e-3
    outer_step_start: float = 1.0
    outer_step_end: float = 0.05
    bn_momentum: float = 0.05
    task_frames: int = 4
    dev_tasks: int = 30
    dev_frames: int = 4
    dev_every: int = 250
    checkpoint_every: int = 250
    tracking_dev_sequences: int = 10
    tracking_dev_frames: int = 60
    seed: int = 0


def _pool_task(pooler: FeaturePooler, frames: list[np.ndarray], boxes: np.ndarray, frame: int, n_pos: int,
               n_neg: int, neg_max_iou: float, rng: np.random.Generator, pos_min_iou: float = 0.7,
               distractors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positives and negatives of ``frame`` pooled from the search region of the box before it; where
    the sequence has a distractor in view, a quarter of the negatives are boxes on it (the object of
    the same kind the head must tell from the target)."""
    box = Box(*boxes[frame])
    previous = Box(*boxes[max(frame - 1, 0)])
    size = (frames[frame].shape[1], frames[frame].shape[0])
    pos = draw_by_iou(box, n_pos, POSITIVE, rng, min_iou=pos_min_iou, frame_size=size)
    other = None if distractors is None else distractors[frame]
    if other is not None and np.isfinite(other).all():
        on_other = draw(Box(*other), 4 * (n_neg // 4), POSITIVE, rng, size)
        on_other = on_other[iou(on_other, boxes[frame]) <= neg_max_iou][: n_neg // 4]
        rest = draw_by_iou(box, n_neg - len(on_other), NEGATIVE, rng, max_iou=neg_max_iou, frame_size=size)
        neg = np.concatenate([on_other, rest])
    else:
        neg = draw_by_iou(box, n_neg, NEGATIVE, rng, max_iou=neg_max_iou, frame_size=size)
    pooled = pooler.pool(frames[frame], search_region(previous), np.concatenate([pos, neg]))
    return pooled[:n_pos], pooled[n_pos:]


@dataclass
class DevTask:
    first: np.ndarray  # 128 pooled features of the first frame: 32 positives, then 96 negatives
    candidates: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # (features, boxes, truth) per later frame


def make_dev_tasks(pooler: FeaturePooler, source: SyntheticSource, config: ReptileConfig) -> list[DevTask]:
    rng = np.random.default_rng(10_000 + config.seed)
    tasks = []
    for _ in range(config.dev_tasks):
        sequence = make_sequence(source, rng)
        pos, neg = _pool_task(pooler, sequence.frames, sequence.boxes, 0, 32, 96, 0.5, rng)
        later = []
        for t in range(1, len(sequence.frames)):
            previous = Box(*sequence.boxes[t - 1])
            size = (sequence.frames[t].shape[1], sequence.frames[t].shape[0])
            boxes = draw(previous, 256, CANDIDATES, rng, size)
            later.append((pooler.pool(sequence.frames[t], search_region(previous), boxes), boxes,
                          sequence.boxes[t]))
        tasks.append(DevTask(np.concatenate([pos, neg]), later))
    return tasks


def dev_score(params: head.Params, tasks: list[DevTask], first_steps: int = 3) -> float:
    """Mean IoU of the top-5 mean box after the online first-frame training (see the module's text)."""
    labels = np.r_[np.ones(32, np.int64), np.zeros(96, np.int64)]
    overlaps = []
    for task in tasks:
        adapted = {k: v.copy() for k, v in params.items()}
        adam = head.Adam()
        for _ in range(first_steps):
            _, grads = head.loss_and_grads(adapted, task.first, labels)
            adam.step(adapted, grads)
        for features, boxes, truth in task.candidates:
            best = np.argsort(-head.scores(adapted, features))[:5]
            overlaps.append(float(iou(boxes[best].mean(axis=0), truth)[0]))
    return float(np.mean(overlaps))


def tracking_dev_auc(params: head.Params, pooler: FeaturePooler, sequences: list[Any]) -> float:
    """Mean success AUC (OTB one-pass) of the whole tracker started from ``params`` on synthetic
    development sequences: the selection that matters (the candidate score above does not see
    drift over a long sequence)."""
    from onboard.perception.tracking.otb import score_sequence, track_frames
    from onboard.perception.tracking.reptile import ReptileTracker

    aucs = []
    for sequence in sequences:
        tracker = ReptileTracker(pooler, {k: v.copy() for k, v in params.items()})
        result = track_frames(tracker, iter(sequence.frames), Box(*sequence.boxes[0]), len(sequence.frames), None)
        aucs.append(score_sequence(result.boxes, sequence.boxes).auc)
    return float(np.mean(aucs))


def _update_bn(params: head.Params, features: np.ndarray, momentum: float, first: bool) -> None:
    """Move the BN statistics towards this task's activations under the current θ (the first task's
    statistics are taken whole)."""
    blend = 1.0 if first else momentum

    def move(name: str, z: np.ndarray) -> None:
        params["mean" + name] += (blend * (z.mean(axis=(0, 1)) - params["mean" + name])).astype(np.float32)
        params["var" + name] += (blend * (z.var(axis=(0, 1)) - params["var" + name])).astype(np.float32)

    z5 = head._patches(features) @ params["w5"] + params["b5"]
    move("5", z5)
    n5 = (z5 - params["mean5"]) / np.sqrt(params["var5"] + head.BN_EPS) * params["g5"] + params["be5"]
    move("6", np.maximum(n5, 0.0) @ params["w6"] + params["b6"])


def _save(path: Path, arrays: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def outer_step(params: head.Params, adapted: head.Params, epsilon: float) -> head.Params:
    """Reptile's outer step θ ← θ + ε(θ̃ − θ) on the trained parameters."""
    return head.interpolate(params, adapted, epsilon)


def epsilon_at(iteration: int, config: ReptileConfig) -> float:
    """The outer step size, annealed linearly from ``outer_step_start`` to ``outer_step_end``."""
    fraction = iteration / max(1, config.iterations - 1)
    return config.outer_step_start + fraction * (config.outer_step_end - config.outer_step_start)


def train(out: Path, config: ReptileConfig, resume: bool, threads: int = 2,
          stop_after: int | None = None) -> dict[str, Any]:
    """Run (or go on with) the meta-training; ``stop_after``: leave after that many iterations of this
    call (the checkpoint keeps the rest for ``resume``)."""
    from onboard.runtime.models import SessionConfig, load_model

    out.mkdir(parents=True, exist_ok=True)
    pooler = FeaturePooler(load_model(FEATURE_MODEL, SessionConfig(intra_op_threads=threads)))
    synthetic = SyntheticConfig(frames=config.task_frames)
    train_source = SyntheticSource("train", synthetic)
    dev_source = SyntheticSource("val", SyntheticConfig(frames=config.dev_frames))
    print(f"reptile: {len(train_source.objects)} training objects, {len(train_source.backgrounds)} backgrounds; "
          f"dev: {config.dev_tasks} tasks from {len(dev_source.objects)} objects", file=sys.stderr)
    dev_tasks = make_dev_tasks(pooler, dev_source, config)
    checkpoint = out / "checkpoint.npz"
    rng = np.random.default_rng(config.seed)
    params = head.init_params(pooler.channels, np.random.default_rng(config.seed))
    curve: list[dict[str, float]] = []
    start = 0
    started_commit = "unknown"
    baseline = dev_score(params, dev_tasks)
    best = (baseline, 0, {k: v.copy() for k, v in params.items()})
    if resume and checkpoint.is_file():
        with np.load(checkpoint, allow_pickle=False) as data:
            params = {k.removeprefix("p_"): data[k] for k in data.files if k.startswith("p_")}
            best_params = {k.removeprefix("b_"): data[k] for k in data.files if k.startswith("b_")}
            start = int(data["iteration"])
            rng.bit_generator.state = json.loads(str(data["rng"]))
            curve = json.loads(str(data["curve"]))
            best = (float(data["best_score"]), int(data["best_iteration"]), best_params)
            started_commit = str(data["commit"]) if "commit" in data.files else "unknown"
        print(f"reptile: resumed at iteration {start}", file=sys.stderr)
    labels = np.r_[np.ones(config.positives, np.int64), np.zeros(config.negatives, np.int64)]
    training_commit = started_commit if resume and checkpoint.is_file() else source_commit()
    t0 = time.monotonic()
    done = start
    for iteration in range(start, config.iterations):
        sequence = make_sequence(train_source, rng)
        frame_b = int(rng.integers(1, len(sequence.frames)))
        half_p, half_n = config.positives // 2, config.negatives // 2
        pos_a, neg_a = _pool_task(pooler, sequence.frames, sequence.boxes, 0, half_p, half_n,
                                  config.negative_max_iou, rng, config.positive_min_iou, sequence.distractors)
        pos_b, neg_b = _pool_task(pooler, sequence.frames, sequence.boxes, frame_b, config.positives - half_p,
                                  config.negatives - half_n, config.negative_max_iou, rng, config.positive_min_iou,
                                  sequence.distractors)
        features = np.concatenate([pos_a, pos_b, neg_a, neg_b])
        _update_bn(params, features, config.bn_momentum, first=iteration == 0)
        adapted = {k: v.copy() for k, v in params.items()}
        adam = head.Adam(head.AdamConfig(learning_rate=config.inner_learning_rate))
        for _ in range(config.inner_steps):
            _, grads = head.loss_and_grads(adapted, features, labels)
            adam.step(adapted, grads)
        epsilon = epsilon_at(iteration, config)
        params = outer_step(params, adapted, epsilon)
        done = iteration + 1
        if done % config.dev_every == 0 or done == config.iterations:
            score = dev_score(params, dev_tasks)
            curve.append({"iteration": done, "dev_mean_iou": score, "epsilon": epsilon})
            if score > best[0]:
                best = (score, done, {k: v.copy() for k, v in params.items()})
            rate = (done - start) / (time.monotonic() - t0)
            print(f"reptile: {done}/{config.iterations}  dev mean IoU {score:.3f} (best {best[0]:.3f} at {best[1]}; "
                  f"random init {baseline:.3f})  {rate:.1f} it/s", file=sys.stderr, flush=True)
        leaving = stop_after is not None and done - start >= stop_after
        if done % config.checkpoint_every == 0 or done == config.iterations or leaving:
            _save(checkpoint, {**{f"p_{k}": v for k, v in params.items()},
                               **{f"b_{k}": v for k, v in best[2].items()},
                               "iteration": np.int64(done), "rng": json.dumps(rng.bit_generator.state),
                               "curve": json.dumps(curve), "best_score": np.float64(best[0]),
                               "best_iteration": np.int64(best[1]), "commit": training_commit})
        if leaving:
            break
    # The shipped head: of the final θ, the best candidate-score θ and a random initialisation, the one
    # whose whole tracker follows the development sequences best.
    tracking_source = SyntheticSource("val", SyntheticConfig(frames=config.tracking_dev_frames))
    tracking_rng = np.random.default_rng(20_000 + config.seed)
    sequences = [make_sequence(tracking_source, tracking_rng) for _ in range(config.tracking_dev_sequences)]
    random_init = head.init_params(pooler.channels, np.random.default_rng(config.seed))
    contenders = {"final": params, "best_candidate_score": best[2], "random_init": random_init}
    tracking = {name: tracking_dev_auc(p, pooler, sequences) for name, p in contenders.items()}
    chosen = max(("final", "best_candidate_score"), key=lambda n: tracking[n])
    print(f"reptile: tracker AUC on {len(sequences)} development sequences: "
          + ", ".join(f"{n} {v:.3f}" for n, v in tracking.items()) + f"; shipping {chosen}", file=sys.stderr)
    _save(out / "head.npz", contenders[chosen])
    record = {"config": asdict(config), "iterations_done": done, "chosen": chosen,
              "tracking_dev_auc": tracking,
              "dev_baseline_random_init": baseline, "dev_best": best[0],
              "best_iteration": best[1], "curve": curve, "commit": training_commit,
              "selection_commit": source_commit(),
              "feature_model": FEATURE_MODEL, "threads": threads}
    (out / "curve.json").write_text(json.dumps(record, indent=2) + "\n")
    _plot(out / "curve.png", curve, baseline)
    return record


def _plot(path: Path, curve: list[dict[str, float]], baseline: float) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("reptile: no matplotlib (the train extra): curve.png not drawn", file=sys.stderr)
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([c["iteration"] for c in curve], [c["dev_mean_iou"] for c in curve], marker="o", label="meta-learned")
    ax.axhline(baseline, color="grey", linestyle="--", label="random initialisation")
    ax.set_xlabel("Reptile iteration")
    ax.set_ylabel("dev mean IoU after 3 first-frame steps")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ship(out: Path) -> Path:
    """Copy the run's best head into models_onnx with its record (sha256, dev figures, settings)."""
    record = json.loads((out / "curve.json").read_text())
    target = MODELS_DIR / HEAD_INIT
    data = (out / "head.npz").read_bytes()
    target.write_bytes(data)
    record["sha256"] = hashlib.sha256(data).hexdigest()
    record["data"] = ("synthetic sequences from CamVid train objects and backgrounds (CC BY-NC 4.0) and half the "
                      "indoor_floor photos; dev: CamVid val and the other half; OTB never used")
    target.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    return target


def main(argv: list[str] | None = None, prog: str = "python -m models_onnx.tracking.train") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    parser.add_argument("--iterations", type=int, default=ReptileConfig.iterations)
    parser.add_argument("--inner-steps", type=int, default=ReptileConfig.inner_steps)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--resume", action="store_true", help="go on from --out's checkpoint")
    parser.add_argument("--stop-after", type=int, metavar="N", help="leave after N iterations (resume later)")
    parser.add_argument("--ship", action="store_true", help="copy the best head into models_onnx when done")
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.inner_steps < 1:
        parser.error("--iterations and --inner-steps must be >= 1")
    config = ReptileConfig(iterations=args.iterations, inner_steps=args.inner_steps, seed=args.seed)
    record = train(args.out, config, args.resume, args.threads, args.stop_after)
    print(f"reptile: best candidate score {record['dev_best']:.3f} at iteration {record['best_iteration']} "
          f"(random initialisation {record['dev_baseline_random_init']:.3f}); head ({record['chosen']} θ, tracker "
          f"AUC {record['tracking_dev_auc'][record['chosen']]:.3f} on the development sequences) in "
          f"{args.out / 'head.npz'}")
    if args.ship:
        print(f"shipped {ship(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
