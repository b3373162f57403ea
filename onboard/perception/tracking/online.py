"""The online schedule of the paper's tracker (MDNet's), apart from any network so it can be checked
on a scripted sequence of scores.

Per frame t ≥ 1 the tracker reports its target score. Score ≤ 0 (a failure) → a short-term update:
``short_term_steps`` Adam steps on the samples of the last ``short_term_frames`` frames, the result
overwrites θ. Otherwise, every ``long_term_interval``-th frame → a long-term update:
``long_term_steps`` steps on the positives of the last ``long_term_positive_frames`` frames and the
negatives of the last ``long_term_negative_frames``, then θ ← θ + ``long_term_blend``·(θ̃ − θ).
Samples are collected on successful frames only (and on the first frame).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["OnlineConfig", "SampleMemory", "Update", "next_update"]

Update = Literal["short_term", "long_term"]


@dataclass(frozen=True)
class OnlineConfig:
    """The paper's numbers (papers.md, system 4)."""

    short_term_steps: int = 5
    short_term_frames: int = 20
    long_term_steps: int = 5
    long_term_interval: int = 10
    long_term_positive_frames: int = 100
    long_term_negative_frames: int = 20
    long_term_blend: float = 0.1
    batch_positives: int = 32
    batch_negatives: int = 96

    def __post_init__(self) -> None:
        for name in ("short_term_steps", "short_term_frames", "long_term_steps", "long_term_interval",
                     "long_term_positive_frames", "long_term_negative_frames", "batch_positives", "batch_negatives"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not 0.0 < self.long_term_blend <= 1.0:
            raise ValueError("long_term_blend must be in (0, 1]")


def next_update(frame: int, score: float, config: OnlineConfig) -> Update | None:
    """The update frame ``frame`` (≥ 1) triggers after the tracker scored ``score``."""
    if score <= 0.0:
        return "short_term"
    if frame % config.long_term_interval == 0:
        return "long_term"
    return None


class SampleMemory:
    """Positive and negative features of the recent frames, by frame index."""

    def __init__(self, config: OnlineConfig) -> None:
        self.config = config
        keep = max(config.long_term_positive_frames, config.long_term_negative_frames, config.short_term_frames)
        self._frames: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=keep)

    def add(self, frame: int, positives: np.ndarray, negatives: np.ndarray) -> None:
        self._frames.append((frame, positives, negatives))

    @property
    def frames(self) -> list[int]:
        return [f for f, _, _ in self._frames]

    def window(self, update: Update) -> tuple[np.ndarray, np.ndarray]:
        """(positives, negatives) an update trains on."""
        cfg = self.config
        if update == "short_term":
            pos_n = neg_n = cfg.short_term_frames
        else:
            pos_n, neg_n = cfg.long_term_positive_frames, cfg.long_term_negative_frames
        entries = list(self._frames)
        positives = [p for _, p, _ in entries[-pos_n:]]
        negatives = [n for _, _, n in entries[-neg_n:]]
        return np.concatenate(positives), np.concatenate(negatives)

    def batch(self, update: Update, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One minibatch of the update's window: ``batch_positives`` + ``batch_negatives`` features
        (drawn without replacement where the window has enough) and their labels (1, 0)."""
        positives, negatives = self.window(update)
        cfg = self.config
        pos = positives[rng.choice(len(positives), cfg.batch_positives, replace=len(positives) < cfg.batch_positives)]
        neg = negatives[rng.choice(len(negatives), cfg.batch_negatives, replace=len(negatives) < cfg.batch_negatives)]
        labels = np.r_[np.ones(len(pos), np.int64), np.zeros(len(neg), np.int64)]
        return np.concatenate([pos, neg]), labels
