"""The tracker's head in numpy, forward and backward: conv5 – BN – ReLU – conv6 – BN – ReLU – max-pool
– FC(2), trained online with Adam (no torch on the robot).

Input: pooled features K×C×5×5 of K candidate boxes (``onboard.perception.tracking.features``).
conv5: 3×3, 128 filters, valid (5×5 → 3×3); conv6: 1×1, 128 filters; max-pool over the 3×3
positions; FC: 128 → 2 logits (background, target). BN uses fixed statistics (``mean``, ``var``)
with a learned scale and shift, so a batch of 256 candidates and one of 128 training samples see the
same function. The target score of a candidate is its logit difference (target − background),
the log-odds of "target"; > 0 means P(target) > 0.5.

Parameters are a dict of float32 arrays (:data:`TRAINED` are the ones Adam and Reptile move).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = ["TRAINED", "Adam", "AdamConfig", "Params", "forward", "init_params", "interpolate",
           "loss_and_grads", "scores"]

Params = dict[str, np.ndarray]

FILTERS = 128
POOLED = 5  # the pooled features' side (onboard.perception.tracking.features.POOLED)
KERNEL = 3
OUT = POOLED - KERNEL + 1  # conv5's output side (3)
BN_EPS = 1e-5
#: parameters learnt online and by Reptile (the BN statistics stay fixed)
TRAINED = ("w5", "b5", "g5", "be5", "w6", "b6", "g6", "be6", "wf", "bf")


def init_params(channels: int, rng: np.random.Generator) -> Params:
    """He-initialised weights for ``channels`` input channels, BN at identity, zero biases."""
    fan5 = channels * KERNEL * KERNEL
    return {
        "w5": (rng.standard_normal((fan5, FILTERS)) * np.sqrt(2.0 / fan5)).astype(np.float32),
        "b5": np.zeros(FILTERS, np.float32),
        "g5": np.ones(FILTERS, np.float32), "be5": np.zeros(FILTERS, np.float32),
        "mean5": np.zeros(FILTERS, np.float32), "var5": np.ones(FILTERS, np.float32),
        "w6": (rng.standard_normal((FILTERS, FILTERS)) * np.sqrt(2.0 / FILTERS)).astype(np.float32),
        "b6": np.zeros(FILTERS, np.float32),
        "g6": np.ones(FILTERS, np.float32), "be6": np.zeros(FILTERS, np.float32),
        "mean6": np.zeros(FILTERS, np.float32), "var6": np.ones(FILTERS, np.float32),
        "wf": (rng.standard_normal((FILTERS, 2)) * 0.01).astype(np.float32),
        "bf": np.zeros(2, np.float32),
    }


def _patches(x: np.ndarray) -> np.ndarray:
    """K×C×5×5 → K×9×(C·3·3): the 3×3 neighbourhood of each of conv5's 3×3 output positions."""
    k, c = x.shape[:2]
    windows = sliding_window_view(x, (KERNEL, KERNEL), axis=(2, 3))  # K×C×oy×ox×ky×kx
    return np.ascontiguousarray(windows.transpose(0, 2, 3, 1, 4, 5)).reshape(k, OUT * OUT, c * KERNEL * KERNEL)


@dataclass
class _Cache:
    patches: np.ndarray
    n5_hat: np.ndarray
    n5: np.ndarray
    a5: np.ndarray
    n6_hat: np.ndarray
    n6: np.ndarray
    pooled: np.ndarray
    argmax: np.ndarray


def forward(params: Params, x: np.ndarray) -> tuple[np.ndarray, _Cache]:
    """Logits K×2 of pooled features ``x`` (K×C×5×5), and what the backward pass needs."""
    if x.ndim != 4 or x.shape[2:] != (POOLED, POOLED):
        raise ValueError(f"pooled features must be K×C×{POOLED}×{POOLED}, got {x.shape}")
    patches = _patches(x)
    z5 = patches @ params["w5"] + params["b5"]
    n5_hat = (z5 - params["mean5"]) / np.sqrt(params["var5"] + BN_EPS)
    n5 = n5_hat * params["g5"] + params["be5"]
    a5 = np.maximum(n5, 0.0)
    z6 = a5 @ params["w6"] + params["b6"]
    n6_hat = (z6 - params["mean6"]) / np.sqrt(params["var6"] + BN_EPS)
    n6 = n6_hat * params["g6"] + params["be6"]
    a6 = np.maximum(n6, 0.0)
    argmax = a6.argmax(axis=1)  # K×128: the position each channel's maximum came from
    pooled = np.take_along_axis(a6, argmax[:, None, :], axis=1)[:, 0, :]
    logits = pooled @ params["wf"] + params["bf"]
    return logits, _Cache(patches, n5_hat, n5, a5, n6_hat, n6, pooled, argmax)


def scores(params: Params, x: np.ndarray) -> np.ndarray:
    """Target score (logit of target − logit of background) of each candidate: K. The same function
    as :func:`forward`, with each BN folded into its convolution and no record for a backward pass."""
    if x.ndim != 4 or x.shape[2:] != (POOLED, POOLED):
        raise ValueError(f"pooled features must be K×C×{POOLED}×{POOLED}, got {x.shape}")
    scale5 = params["g5"] / np.sqrt(params["var5"] + BN_EPS)
    scale6 = params["g6"] / np.sqrt(params["var6"] + BN_EPS)
    a5 = np.maximum(_patches(x) @ (params["w5"] * scale5) + ((params["b5"] - params["mean5"]) * scale5
                                                             + params["be5"]), 0.0)
    a6 = np.maximum(a5 @ (params["w6"] * scale6) + ((params["b6"] - params["mean6"]) * scale6 + params["be6"]), 0.0)
    difference = params["wf"][:, 1] - params["wf"][:, 0]
    return a6.max(axis=1) @ difference + (params["bf"][1] - params["bf"][0])


def loss_and_grads(params: Params, x: np.ndarray, labels: np.ndarray) -> tuple[float, Params]:
    """Mean cross-entropy of ``labels`` (K, 1 = target, 0 = background) and its gradient for every
    parameter in :data:`TRAINED`."""
    logits, c = forward(params, x)
    k = len(labels)
    shifted = logits - logits.max(axis=1, keepdims=True)
    log_p = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
    labels = np.asarray(labels, np.int64)
    loss = float(-log_p[np.arange(k), labels].mean())
    d_logits = np.exp(log_p)
    d_logits[np.arange(k), labels] -= 1.0
    d_logits /= k
    grads: Params = {"wf": c.pooled.T @ d_logits, "bf": d_logits.sum(axis=0)}
    d_pooled = d_logits @ params["wf"].T  # K×128
    d_a6 = np.zeros_like(c.n6)
    np.put_along_axis(d_a6, c.argmax[:, None, :], d_pooled[:, None, :], axis=1)
    d_n6 = d_a6 * (c.n6 > 0.0)
    grads["g6"] = (d_n6 * c.n6_hat).sum(axis=(0, 1))
    grads["be6"] = d_n6.sum(axis=(0, 1))
    d_z6 = d_n6 * (params["g6"] / np.sqrt(params["var6"] + BN_EPS))
    grads["w6"] = c.a5.reshape(-1, FILTERS).T @ d_z6.reshape(-1, FILTERS)
    grads["b6"] = d_z6.sum(axis=(0, 1))
    d_a5 = d_z6 @ params["w6"].T
    d_n5 = d_a5 * (c.n5 > 0.0)
    grads["g5"] = (d_n5 * c.n5_hat).sum(axis=(0, 1))
    grads["be5"] = d_n5.sum(axis=(0, 1))
    d_z5 = d_n5 * (params["g5"] / np.sqrt(params["var5"] + BN_EPS))
    grads["w5"] = c.patches.reshape(-1, c.patches.shape[-1]).T @ d_z5.reshape(-1, FILTERS)
    grads["b5"] = d_z5.sum(axis=(0, 1))
    return loss, {name: g.astype(params[name].dtype, copy=False) for name, g in grads.items()}


@dataclass(frozen=True)
class AdamConfig:
    """Adam as the paper's online updates use it: learning rate 0.001, β₁ = 0, β₂ = 0.999."""

    learning_rate: float = 1e-3
    beta1: float = 0.0
    beta2: float = 0.999
    eps: float = 1e-8


@dataclass
class Adam:
    """Adam over the :data:`TRAINED` parameters; its moments start at zero for each update run."""

    config: AdamConfig = field(default_factory=AdamConfig)
    step_count: int = 0
    m: Params = field(default_factory=dict)
    v: Params = field(default_factory=dict)

    def step(self, params: Params, grads: Params) -> None:
        """One step, in place."""
        cfg = self.config
        self.step_count += 1
        t = self.step_count
        for name, g in grads.items():
            m = self.m.get(name)
            v = self.v.get(name)
            m = (1.0 - cfg.beta1) * g if m is None else cfg.beta1 * m + (1.0 - cfg.beta1) * g
            v = (1.0 - cfg.beta2) * g * g if v is None else cfg.beta2 * v + (1.0 - cfg.beta2) * g * g
            self.m[name], self.v[name] = m, v
            m_hat = m / (1.0 - cfg.beta1 ** t)
            v_hat = v / (1.0 - cfg.beta2 ** t)
            params[name] -= (cfg.learning_rate * m_hat / (np.sqrt(v_hat) + cfg.eps)).astype(params[name].dtype)


def interpolate(base: Params, adapted: Params, fraction: float) -> Params:
    """θ + fraction·(θ̃ − θ) for the :data:`TRAINED` parameters (the others from ``base``): Reptile's
    outer step and the long-term update's 0.1 blend."""
    return {name: (value + fraction * (adapted[name] - value)).astype(value.dtype) if name in TRAINED
            else value.copy() for name, value in base.items()}
