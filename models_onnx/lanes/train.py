"""Train the lane-marking SegNet on rendered roads; validate on renders and on labelled TuSimple frames.

    python -m models_onnx.lanes.train --run-dir runs/lanes/w0.125_d4_176x320 \
        --width 0.125 --depth 4 --input-size 176x320 --epochs 12 --threads 2

Two classes: background (0) and lane marking (1). The training data is a pool of rendered
roads (``models_onnx.lanes.render``), kept in memory (and in the run folder, so a resumed run
does not render it again); slot j of the pool holds ``render_sample`` of a seed that changes
every ``refresh_every`` epochs, staggered over the slots, so a share of the pool is new in each
epoch. Loss: cross-entropy with median-frequency class weights raised to ``balance_power``
(1 = SegNet's balancing, 0 = none). Augmentation: horizontal flip, brightness, contrast and
saturation jitter.

Validation (never trained on): a fixed set of renders with seeds outside the training range,
and the six labelled TuSimple frames (``gt_binary_image``) scored at their 1280×720. Metrics of
the lane class: IoU, precision, recall, F1, and a tolerant F1 in which a predicted pixel within
``tolerance_px`` of a labelled one (and the reverse) counts as a hit. Model selection: the best
rendered-val F1; the TuSimple figures are reported beside it, not selected on.

The run folder holds ``config.json``, ``last.pt`` (every epoch, atomically), ``best.pt``,
``log.jsonl`` and the pool; starting again with the same folder resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional
from tqdm import tqdm

from models_onnx.lanes.render import RenderSettings, render_sample
from models_onnx.segnet.model import SegNet, SegNetConfig, parameter_count
from models_onnx.segnet.train import _check_same_run, _save_atomic, learning_rate, parse_size
from onboard.perception.segmentation import Preprocessing, preprocess_batch

CLASS_NAMES = ("background", "lane_marking")
PALETTE_RGB = ((0, 0, 0), (255, 0, 255))
LANE = 1
#: Seeds of the rendered validation set start here; training seeds stay below it.
VAL_SEED_BASE = 1_000_000_000


def default_tusimple_root() -> Path:
    """``$JETBRIDGE_TUSIMPLE`` or ``../shared/data/lanes/tusimple_labelled`` beside the project."""
    env = os.environ.get("JETBRIDGE_TUSIMPLE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "lanes" / "tusimple_labelled"


@dataclass(frozen=True)
class LaneTrainConfig:
    """Optimisation and data settings (AdamW, linear warm-up then polynomial decay).

    pool_size: rendered samples held for training; refresh_every: epochs between re-renders of
    one pool slot. val_renders: size of the fixed rendered validation set.
    """

    epochs: int = 12
    batch_size: int = 8
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    warmup_epochs: int = 1
    poly_power: float = 0.9
    pool_size: int = 4000
    refresh_every: int = 10
    val_renders: int = 200
    balance_power: float = 0.5
    supersample: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pool_size < self.batch_size or self.refresh_every < 1 or self.val_renders < 1:
            raise ValueError("pool_size >= batch_size, refresh_every >= 1 and val_renders >= 1 are required")


def pool_seeds(train: LaneTrainConfig, epoch: int) -> np.ndarray:
    """The render seed of every pool slot in ``epoch`` (1-based): slot j is new every refresh_every epochs."""
    slots = np.arange(train.pool_size, dtype=np.int64)
    generation = (epoch - 1 + slots % train.refresh_every) // train.refresh_every
    seeds = train.seed * 100_000_000 + generation * train.pool_size + slots
    if seeds.max() >= VAL_SEED_BASE:
        raise ValueError("training seeds would reach the validation range")
    return seeds


class RenderPool:
    """The training pool: images and masks for the current seeds, re-rendered slot by slot."""

    def __init__(self, settings: RenderSettings, size: int, folder: Path | None = None) -> None:
        self.settings = settings
        self.images = np.zeros((size, settings.height, settings.width, 3), np.uint8)
        self.masks = np.zeros((size, settings.height, settings.width), np.uint8)
        self.seeds = np.full(size, -1, np.int64)
        self.folder = folder
        if folder is not None and (folder / "pool_seeds.npy").exists():
            seeds = np.load(folder / "pool_seeds.npy")
            if len(seeds) == size:
                self.images[:] = np.load(folder / "pool_images.npy", mmap_mode="r")
                self.masks[:] = np.load(folder / "pool_masks.npy", mmap_mode="r")
                self.seeds[:] = seeds

    def update(self, seeds: np.ndarray, progress: bool = True) -> int:
        """Render the slots whose seed changed; returns how many were rendered."""
        stale = np.flatnonzero(self.seeds != seeds)
        for j in tqdm(stale, desc="rendering", unit="road", file=sys.stderr, mininterval=5.0,
                      disable=not progress or len(stale) == 0):
            self.images[j], self.masks[j] = render_sample(int(seeds[j]), self.settings)
            self.seeds[j] = seeds[j]
        if len(stale) and self.folder is not None:
            for name, array in (("pool_images", self.images), ("pool_masks", self.masks),
                                ("pool_seeds", self.seeds)):
                tmp = self.folder / f"{name}.tmp.npy"
                np.save(tmp, array)
                os.replace(tmp, self.folder / f"{name}.npy")
        return len(stale)


def class_weights(masks: np.ndarray, power: float) -> np.ndarray:
    """Median-frequency weights (median f / f_c) raised to ``power``."""
    lane = float(masks.mean())
    if not 0.0 < lane < 1.0:
        raise ValueError(f"lane-pixel fraction {lane} leaves a class empty")
    frequency = np.array([1.0 - lane, lane])
    return (np.median(frequency) / frequency) ** power


def augment(images: np.ndarray, masks: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal flip and photometric jitter (brightness, contrast, saturation) of uint8 batches."""
    out_images = np.empty_like(images)
    out_masks = np.empty_like(masks)
    for k in range(len(images)):
        image, mask = images[k], masks[k]
        if rng.random() < 0.5:
            image, mask = image[:, ::-1], mask[:, ::-1]
        x = image.astype(np.float32)
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * rng.uniform(0.5, 1.4)
        mean = float(x.mean())
        x = (x - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.75, 1.25) + rng.uniform(-15.0, 15.0)
        out_images[k] = np.clip(x, 0, 255).astype(np.uint8)
        out_masks[k] = mask
    return out_images, out_masks


@dataclass
class LaneCounts:
    """Pixel counts of the lane class, strict and with a tolerance, accumulated over images."""

    true_positive: int = 0
    false_positive: int = 0
    false_negative: int = 0
    tolerant_hit_predicted: int = 0
    predicted: int = 0
    tolerant_hit_labelled: int = 0
    labelled: int = 0

    def add(self, predicted: np.ndarray, labelled: np.ndarray, tolerance_px: int) -> None:
        predicted = predicted.astype(bool)
        labelled = labelled.astype(bool)
        self.true_positive += int((predicted & labelled).sum())
        self.false_positive += int((predicted & ~labelled).sum())
        self.false_negative += int((~predicted & labelled).sum())
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * tolerance_px + 1, 2 * tolerance_px + 1))
        near_labelled = cv2.dilate(labelled.astype(np.uint8), kernel).astype(bool)
        near_predicted = cv2.dilate(predicted.astype(np.uint8), kernel).astype(bool)
        self.tolerant_hit_predicted += int((predicted & near_labelled).sum())
        self.predicted += int(predicted.sum())
        self.tolerant_hit_labelled += int((labelled & near_predicted).sum())
        self.labelled += int(labelled.sum())

    def scores(self) -> dict[str, float]:
        tp, fp, fn = self.true_positive, self.false_positive, self.false_negative
        precision = tp / (tp + fp) if tp + fp else 0.0
        recall = tp / (tp + fn) if tp + fn else 0.0
        tolerant_p = self.tolerant_hit_predicted / self.predicted if self.predicted else 0.0
        tolerant_r = self.tolerant_hit_labelled / self.labelled if self.labelled else 0.0
        return {
            "iou": tp / (tp + fp + fn) if tp + fp + fn else 0.0,
            "precision": precision,
            "recall": recall,
            "f1": 2 * precision * recall / (precision + recall) if precision + recall else 0.0,
            "tolerant_precision": tolerant_p,
            "tolerant_recall": tolerant_r,
            "tolerant_f1": 2 * tolerant_p * tolerant_r / (tolerant_p + tolerant_r) if tolerant_p + tolerant_r else 0.0,
        }


def load_tusimple(root: Path | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The labelled TuSimple frames: N×720×1280×3 uint8 RGB, N×720×1280 uint8 lane masks (0/1), names."""
    root = root or default_tusimple_root()
    names = sorted(p.name for p in (root / "image").glob("*.png"))
    if not names:
        raise FileNotFoundError(f"no labelled TuSimple frames in {root / 'image'}")
    images, masks = [], []
    for name in names:
        bgr = cv2.imread(str(root / "image" / name), cv2.IMREAD_COLOR)
        label = cv2.imread(str(root / "gt_binary_image" / name), cv2.IMREAD_GRAYSCALE)
        if bgr is None or label is None:
            raise FileNotFoundError(f"unreadable TuSimple frame or label {name} in {root}")
        images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        masks.append((label > 127).astype(np.uint8))
    return np.stack(images), np.stack(masks), names


def score_lane_probabilities(predict: Callable[[np.ndarray], np.ndarray], images: np.ndarray, masks: np.ndarray,
                             threshold: float = 0.5, tolerance_px: int = 2, batch_size: int = 8
                             ) -> dict[str, float]:
    """Lane-class scores of ``predict`` (N×H×W×3 uint8 → N×h×w lane probability) at the masks' size."""
    counts = LaneCounts()
    for start in range(0, len(images), batch_size):
        probabilities = predict(images[start:start + batch_size])
        for p, mask in zip(probabilities, masks[start:start + batch_size], strict=True):
            if p.shape != mask.shape:
                p = cv2.resize(p.astype(np.float32), (mask.shape[1], mask.shape[0]), interpolation=cv2.INTER_LINEAR)
            counts.add(p > threshold, mask, tolerance_px)
    return counts.scores()


def torch_predictor(model: SegNet, spec: Preprocessing) -> Callable[[np.ndarray], np.ndarray]:
    """N×H×W×3 uint8 RGB → N×h×w lane probabilities at the model's input size."""

    @torch.no_grad()
    def predict(images: np.ndarray) -> np.ndarray:
        model.eval()
        return model.probabilities(torch.from_numpy(preprocess_batch(images, spec)))[:, LANE].numpy()

    return predict


def render_validation_set(count: int, settings: RenderSettings) -> tuple[np.ndarray, np.ndarray]:
    samples = [render_sample(VAL_SEED_BASE + i, settings) for i in range(count)]
    return np.stack([s[0] for s in samples]), np.stack([s[1] for s in samples])


def train_run(run_dir: Path, model_config: SegNetConfig, train: LaneTrainConfig, threads: int,
              tusimple_root: Path | None = None, stop_after_epochs: int | None = None,
              progress: bool = True) -> dict[str, object]:
    """Train (or resume) the run in ``run_dir``; returns the best validation figures so far."""
    if model_config.num_classes != len(CLASS_NAMES):
        raise ValueError(f"the lane SegNet has {len(CLASS_NAMES)} classes, config says {model_config.num_classes}")
    run_dir.mkdir(parents=True, exist_ok=True)
    _check_same_run(run_dir, {"model": model_config.as_dict(), "train": asdict(train)})
    torch.set_num_threads(threads)
    torch.manual_seed(train.seed)
    spec = Preprocessing(model_config.input_height, model_config.input_width)
    settings = RenderSettings(model_config.input_height, model_config.input_width, train.supersample)

    try:
        tusimple = load_tusimple(tusimple_root)
    except FileNotFoundError as exc:
        print(f"TuSimple validation skipped: {exc}", file=sys.stderr, flush=True)
        tusimple = None
    val_images, val_masks = render_validation_set(train.val_renders, settings)
    pool = RenderPool(settings, train.pool_size, run_dir)

    model = SegNet(model_config)
    optimiser = torch.optim.AdamW(model.parameters(), lr=train.learning_rate, weight_decay=train.weight_decay)
    state: dict[str, object] = {"epoch": 0, "step": 0, "train_wall_s": 0.0, "render_wall_s": 0.0,
                                "best_f1": -1.0, "best_epoch": None}
    last = run_dir / "last.pt"
    if last.exists():
        checkpoint = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(checkpoint["model"])
        optimiser.load_state_dict(checkpoint["optimiser"])
        torch.set_rng_state(checkpoint["torch_rng"])
        state = checkpoint["state"]
        print(f"resuming {run_dir} after epoch {state['epoch']} "
              f"({float(state['train_wall_s']) / 60:.1f} min trained so far)", file=sys.stderr, flush=True)
    else:
        print(f"new run {run_dir}: {model_config.tag}, {parameter_count(model):,} parameters", file=sys.stderr,
              flush=True)

    steps_per_epoch = math.ceil(train.pool_size / train.batch_size)
    log = (run_dir / "log.jsonl").open("a")
    weights: torch.Tensor | None = None
    stop_at = train.epochs if stop_after_epochs is None else min(train.epochs, int(state["epoch"]) + stop_after_epochs)
    while int(state["epoch"]) < stop_at:
        epoch = int(state["epoch"]) + 1
        started = time.perf_counter()
        rendered = pool.update(pool_seeds(train, epoch), progress)
        render_s = time.perf_counter() - started
        if weights is None:
            weights = torch.tensor(class_weights(pool.masks, train.balance_power), dtype=torch.float32)
            print(f"class weights {np.round(weights.numpy(), 3).tolist()} (lane pixels "
                  f"{100 * pool.masks.mean():.2f} %)", file=sys.stderr, flush=True)
        rng = np.random.default_rng([train.seed, epoch])
        order = rng.permutation(train.pool_size)
        model.train()
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch}/{train.epochs}", unit="step", file=sys.stderr,
                   dynamic_ncols=True, mininterval=5.0, disable=not progress)
        for b in bar:
            indices = np.sort(order[b * train.batch_size:(b + 1) * train.batch_size])
            images, masks = augment(pool.images[indices], pool.masks[indices], rng)
            inputs = torch.from_numpy(preprocess_batch(images, spec))
            targets = torch.from_numpy(masks.astype(np.int64))
            for group in optimiser.param_groups:
                group["lr"] = learning_rate(int(state["step"]), steps_per_epoch, train)  # type: ignore[arg-type]
            loss = functional.cross_entropy(model(inputs), targets, weight=weights)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            state["step"] = int(state["step"]) + 1
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{optimiser.param_groups[0]['lr']:.2e}")
        bar.close()
        state["train_wall_s"] = float(state["train_wall_s"]) + time.perf_counter() - started
        state["render_wall_s"] = float(state["render_wall_s"]) + render_s
        state["epoch"] = epoch
        predict = torch_predictor(model, spec)
        rendered_val = score_lane_probabilities(predict, val_images, val_masks)
        entry: dict[str, object] = {"epoch": epoch, "loss": float(np.mean(losses)), "rendered": rendered,
                                    "lr": optimiser.param_groups[0]["lr"], "train_wall_s": state["train_wall_s"],
                                    "rendered_val": rendered_val}
        if tusimple is not None:
            entry["tusimple_labelled"] = score_lane_probabilities(predict, tusimple[0], tusimple[1])
        if rendered_val["f1"] > float(state["best_f1"]):
            state["best_f1"] = rendered_val["f1"]
            state["best_epoch"] = epoch
            _save_atomic({"model": model.state_dict(), "config": model_config.as_dict(), "state": dict(state),
                          "val": {k: entry[k] for k in ("rendered_val", "tusimple_labelled") if k in entry},
                          "train": asdict(train)}, run_dir / "best.pt")
        tusimple_text = ""
        if "tusimple_labelled" in entry:
            t = entry["tusimple_labelled"]
            tusimple_text = f", TuSimple IoU {t['iou']:.3f} F1 {t['f1']:.3f} tolerant F1 {t['tolerant_f1']:.3f}"
        print(f"epoch {epoch}: loss {entry['loss']:.4f}, rendered val IoU {rendered_val['iou']:.3f} "
              f"F1 {rendered_val['f1']:.3f}{tusimple_text} (best rendered F1 {float(state['best_f1']):.3f} at epoch "
              f"{state['best_epoch']}); {float(state['train_wall_s']) / 60:.1f} min", file=sys.stderr, flush=True)
        _save_atomic({"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                      "torch_rng": torch.get_rng_state(), "state": state}, last)
        log.write(json.dumps(entry) + "\n")
        log.flush()
    log.close()
    result: dict[str, object] = {"epochs_done": state["epoch"], "epochs": train.epochs,
                                 "train_wall_s": state["train_wall_s"], "best_epoch": state["best_epoch"]}
    best_path = run_dir / "best.pt"
    if best_path.exists():
        result.update(torch.load(best_path, map_location="cpu", weights_only=False)["val"])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", type=Path, required=True, help="checkpoints, log and pool (resumed when present)")
    parser.add_argument("--width", type=float, default=0.125, help="channel multiplier on VGG16 (default 0.125)")
    parser.add_argument("--depth", type=int, default=4, help="encoder stages 1..5 (default 4)")
    parser.add_argument("--input-size", type=parse_size, default=(176, 320), metavar="HxW",
                        help="network input size (default 176x320)")
    defaults = LaneTrainConfig()
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.learning_rate, help="peak learning rate")
    parser.add_argument("--pool-size", type=int, default=defaults.pool_size, help="rendered roads held for training")
    parser.add_argument("--refresh-every", type=int, default=defaults.refresh_every,
                        help="epochs between re-renders of one pool slot")
    parser.add_argument("--val-renders", type=int, default=defaults.val_renders)
    parser.add_argument("--balance-power", type=float, default=defaults.balance_power,
                        help="exponent on the median-frequency class weights (default 0.5)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--tusimple", type=Path, default=None,
                        help="labelled TuSimple folder (default ../shared/data/lanes/tusimple_labelled)")
    parser.add_argument("--stop-after-epochs", type=int, default=None, metavar="N",
                        help="stop after N more epochs (run again to resume)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    model_config = SegNetConfig(num_classes=len(CLASS_NAMES), width=args.width, depth=args.depth,
                                input_height=args.input_size[0], input_width=args.input_size[1])
    train = LaneTrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr,
                            pool_size=args.pool_size, refresh_every=args.refresh_every, val_renders=args.val_renders,
                            balance_power=args.balance_power, seed=args.seed)
    result = train_run(args.run_dir, model_config, train, args.threads, args.tusimple, args.stop_after_epochs,
                       progress=not args.no_progress)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
