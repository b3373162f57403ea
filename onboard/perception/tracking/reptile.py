"""The Reptile meta-tracker (papers.md, system 4): a frozen backbone with one shared feature map per
frame, the meta-learned head, and MDNet's online schedule, all in numpy and onnxruntime.

First frame: 32 positives (IoU ≥ 0.7) and 96 negatives (IoU ≤ 0.5) around the given box, 3 Adam
steps (lr 0.001, β₁ = 0, β₂ = 0.999) from the meta-learned initialisation; the bounding-box
regressor fitted on boxes with IoU ≥ 0.6. Each next frame: 256 candidates around the last box
(σ = 0.3·r in translation, 1.05^(0.5·N(0,1)) in scale), scored by the head; the target is the
mean of the 5 best, its score their mean score; on success (score > 0) the regressor refines
it and up to 32 positives / 96 negatives (IoU ≥ 0.7 / ≤ 0.3 with it) join the memory: the
positives from the candidates, the negatives from 192 wider boxes pooled in the same call (one
backbone run and one RoiAlign a frame, where MDNet draws fresh samples around the result); then the
schedule of ``onboard.perception.tracking.online`` (short-term on failure, long-term every 10th
frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.perception.tracking import head
from onboard.perception.tracking.bbox_regression import BoxRegressor, BoxRegressorConfig
from onboard.perception.tracking.features import FeaturePooler, search_region
from onboard.perception.tracking.online import OnlineConfig, SampleMemory, Update, next_update
from onboard.perception.tracking.samples import SampleSpec, draw, draw_by_iou
from onboard.perception.tracking.types import Box, TrackerError, iou

__all__ = ["FEATURE_MODEL", "HEAD_INIT", "ReptileTracker", "ReptileTrackerConfig", "load_head"]

FEATURE_MODEL = "tracker_features_v2"
#: the meta-learned head's parameters, beside the feature model in models_onnx/
HEAD_INIT = "tracker_head_reptile.npz"


@dataclass(frozen=True)
class ReptileTrackerConfig:
    """Every number of the online tracker; the defaults are the paper's (MDNet's where it is silent)."""

    candidates: int = 256
    candidate_spec: SampleSpec = field(default_factory=lambda: SampleSpec("gaussian", 0.6, 1.05, 1.0))
    top_k: int = 5
    first_positives: int = 32
    first_negatives: int = 96
    first_steps: int = 3
    first_negative_max_iou: float = 0.5
    update_positives: int = 32
    update_negatives: int = 96
    negative_proposals: int = 192  # boxes pooled beside the candidates, for the frame's negatives
    positive_min_iou: float = 0.7
    negative_max_iou: float = 0.3
    positive_spec: SampleSpec = field(default_factory=lambda: SampleSpec("gaussian", 0.1, 1.3, 1.0))
    negative_spec: SampleSpec = field(default_factory=lambda: SampleSpec("uniform", 1.0, 1.6, 1.0))
    adam: head.AdamConfig = field(default_factory=head.AdamConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    bbox_regression: bool = True
    regressor: BoxRegressorConfig = field(default_factory=BoxRegressorConfig)
    regressor_spec: SampleSpec = field(default_factory=lambda: SampleSpec("uniform", 0.3, 1.6, 1.0, 1.1))
    long_term_updates: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if self.candidates < self.top_k or self.top_k < 1:
            raise ValueError("need candidates >= top_k >= 1")
        if self.first_steps < 0:
            raise ValueError("first_steps must be >= 0")


def load_head(path: Path) -> head.Params:
    """The head's parameters from an ``.npz`` of arrays named as :func:`head.init_params` names them."""
    try:
        with np.load(path) as data:
            params = {k: data[k].astype(np.float32) for k in data.files}
    except (OSError, ValueError) as exc:
        raise TrackerError(f"cannot read the head's parameters {path}: {exc}") from exc
    missing = set(head.init_params(1, np.random.default_rng(0))) - set(params)
    if missing:
        raise TrackerError(f"{path} lacks {sorted(missing)}")
    return params


class ReptileTracker:
    """The tracker (:class:`onboard.perception.tracking.types.Tracker`)."""

    name = "reptile"

    def __init__(self, pooler: FeaturePooler, initial: head.Params,
                 config: ReptileTrackerConfig = ReptileTrackerConfig()) -> None:
        if initial["w5"].shape[0] != pooler.channels * head.KERNEL * head.KERNEL:
            raise TrackerError(f"the head takes {initial['w5'].shape[0] // 9} channels, the features have "
                               f"{pooler.channels}")
        self.pooler = pooler
        self.initial = initial
        self.config = config
        self.params: head.Params = {}
        self.box: Box | None = None
        self.frame_index = 0
        self.memory = SampleMemory(config.online)
        self.regressor = BoxRegressor(config.regressor)
        self.rng = np.random.default_rng(config.seed)
        self.last_score = float("nan")
        self.updates: list[tuple[int, Update]] = []

    @classmethod
    def from_options(cls, options: Any, config: ReptileTrackerConfig | None = None,
                     head_init: str | Path | None = None) -> ReptileTracker:
        """The shipped feature model (manifest-verified) and head; ``head_init="random"`` starts from a
        He initialisation instead (the no-meta-learning ablation)."""
        from onboard.runtime.models import Manifest, ModelError, SessionConfig, load_model

        threads = int(getattr(options, "threads", 2))
        seed = int(getattr(options, "seed", 0))
        session = SessionConfig(providers=tuple(getattr(options, "providers", ("cpu",))), intra_op_threads=threads,
                                engine=str(getattr(options, "engine", "onnxruntime")))
        try:
            manifest = Manifest.load(getattr(options, "manifest", None))
            model = load_model(str(getattr(options, "model", FEATURE_MODEL)), session, manifest)
        except ModelError as exc:
            raise TrackerError(f"the reptile tracker's feature model: {exc}") from exc
        pooler = FeaturePooler(model)
        if head_init == "random":
            initial = head.init_params(pooler.channels, np.random.default_rng(seed))
        else:
            path = Path(head_init) if head_init is not None else manifest.path.parent / HEAD_INIT
            if not path.is_file():
                raise TrackerError(f"the meta-learned head {path} is not there (jetbridge track train makes it)")
            initial = load_head(path)
        cfg = config or ReptileTrackerConfig(seed=seed)
        return cls(pooler, initial, cfg)

    # ------------------------------------------------------------------------------------ steps
    def _train(self, features: np.ndarray, labels: np.ndarray, steps: int, params: head.Params) -> None:
        adam = head.Adam(self.config.adam)
        for _ in range(steps):
            _, grads = head.loss_and_grads(params, features, labels)
            adam.step(params, grads)

    def _update(self, update: Update) -> None:
        cfg = self.config.online
        adapted = {k: v.copy() for k, v in self.params.items()}
        adam = head.Adam(self.config.adam)
        steps = cfg.short_term_steps if update == "short_term" else cfg.long_term_steps
        for _ in range(steps):
            features, labels = self.memory.batch(update, self.rng)
            _, grads = head.loss_and_grads(adapted, features, labels)
            adam.step(adapted, grads)
        self.params = adapted if update == "short_term" else head.interpolate(self.params, adapted,
                                                                               cfg.long_term_blend)
        self.updates.append((self.frame_index, update))

    def _collect(self, box: Box, frame_size: tuple[int, int], max_negative_iou: float, n_pos: int,
                 n_neg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.config
        pos_boxes = draw_by_iou(box, n_pos, cfg.positive_spec, self.rng, min_iou=cfg.positive_min_iou,
                                frame_size=frame_size)
        neg_boxes = draw_by_iou(box, n_neg, cfg.negative_spec, self.rng, max_iou=max_negative_iou,
                                frame_size=frame_size)
        return pos_boxes, neg_boxes, self.pooler.pool_more(pos_boxes), self.pooler.pool_more(neg_boxes)

    # ------------------------------------------------------------------------------------ Tracker
    def init(self, frame: np.ndarray, box: Box) -> None:
        if not (box.w > 1 and box.h > 1 and np.isfinite(box.as_tuple()).all()):
            raise TrackerError(f"the initial box must have a width and height > 1 px, got {box}")
        cfg = self.config
        height, width = frame.shape[:2]
        size = (width, height)
        self.rng = np.random.default_rng(cfg.seed)
        self.params = {k: v.copy() for k, v in self.initial.items()}
        self.memory = SampleMemory(cfg.online)
        self.updates = []
        self.frame_index = 0
        region = search_region(box)
        target = np.array(box.as_tuple())
        self.pooler.pool(frame, region, target[None])
        _, _, pos, neg = self._collect(box, size, cfg.first_negative_max_iou, cfg.first_positives,
                                       cfg.first_negatives)
        features = np.concatenate([pos, neg])
        labels = np.r_[np.ones(len(pos), np.int64), np.zeros(len(neg), np.int64)]
        self._train(features, labels, cfg.first_steps, self.params)
        if cfg.bbox_regression:
            reg_boxes = draw_by_iou(box, cfg.regressor.samples, cfg.regressor_spec, self.rng,
                                    min_iou=cfg.regressor.min_iou, frame_size=size)
            self.regressor = BoxRegressor(cfg.regressor)
            self.regressor.fit(self.pooler.pool_more(reg_boxes), reg_boxes, target)
        _, _, pos, neg = self._collect(box, size, cfg.negative_max_iou, cfg.update_positives, cfg.update_negatives)
        self.memory.add(0, pos, neg)
        self.box = box
        self.last_score = float("inf")

    def update(self, frame: np.ndarray) -> Box:
        if self.box is None:
            raise TrackerError("update before init")
        cfg = self.config
        height, width = frame.shape[:2]
        self.frame_index += 1
        candidates = draw(self.box, cfg.candidates, cfg.candidate_spec, self.rng, (width, height))
        proposals = draw(self.box, cfg.negative_proposals, cfg.negative_spec, self.rng, (width, height))
        pooled = self.pooler.pool(frame, search_region(self.box), np.concatenate([candidates, proposals]))
        features, proposal_features = pooled[: len(candidates)], pooled[len(candidates):]
        score = head.scores(self.params, features)
        best = np.argsort(-score)[: cfg.top_k]
        target = candidates[best].mean(axis=0)
        self.last_score = float(score[best].mean())
        success = self.last_score > 0.0
        if success and cfg.bbox_regression:
            refined = self.regressor.predict(features[best], candidates[best]).mean(axis=0)
        else:
            refined = target
        found = Box(*(float(v) for v in refined)).clipped(width, height)
        if success:  # this frame's samples, from the one pooling call: candidates and proposals by IoU
            pos_ok = iou(candidates, target) >= cfg.positive_min_iou
            neg_ok = iou(proposals, target) <= cfg.negative_max_iou
            pos = features[pos_ok][self.rng.permutation(int(pos_ok.sum()))[: cfg.update_positives]]
            neg = proposal_features[neg_ok][self.rng.permutation(int(neg_ok.sum()))[: cfg.update_negatives]]
            if len(pos) and len(neg):
                self.memory.add(self.frame_index, pos, neg)
        update = next_update(self.frame_index, self.last_score, cfg.online)
        if update == "long_term" and not cfg.long_term_updates:
            update = None
        if update is not None:
            self._update(update)
        self.box = Box(*(float(v) for v in target)).clipped(width, height)
        return found
