"""The tracker's numpy parts against hand-worked answers: RoIAlign on a ramp, the head's gradient
against finite differences, Adam's first steps with β₁ = 0, and the θ + ε(θ̃ − θ) blend."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.perception.tracking import head
from onboard.perception.tracking.roi_align import roi_align


def test_roi_align_of_a_ramp_is_the_bin_centres() -> None:
    """f(y, x) = x on a 16×16 map: each bin's mean is the x of its centre in feature coordinates
    (bilinear interpolation is exact on a linear function), and the rows repeat."""
    ramp = np.tile(np.arange(16, dtype=np.float64), (16, 1))[None]  # 1×16×16
    stride, pooled = 16.0, 4
    x1, y1, x2, y2 = 40.0, 56.0, 104.0, 120.0  # 64×64 px inside the map
    out = roi_align(ramp, np.array([[x1, y1, x2, y2]]), pooled, 1.0 / stride, 2)
    start = x1 / stride - 0.5  # half-pixel: 2.0
    bin_w = (x2 - x1) / stride / pooled  # 1.0 cell
    expected = start + (np.arange(pooled) + 0.5) * bin_w  # 2.5, 3.5, 4.5, 5.5
    np.testing.assert_allclose(out[0, 0], np.tile(expected, (pooled, 1)), atol=1e-6)


def test_roi_align_beyond_the_map_is_zero_and_at_the_border_clamped() -> None:
    ones = np.ones((2, 8, 8))
    far = roi_align(ones, np.array([[-200.0, -200.0, -100.0, -100.0]]), 2, 1.0 / 16, 2)
    assert np.all(far == 0.0)  # every sample more than a cell outside
    edge = roi_align(ones, np.array([[-8.0, -8.0, 8.0, 8.0]]), 1, 1.0 / 16, 2)
    assert np.allclose(edge, 1.0)  # within a cell of the border: clamped to it


def _float64(params: head.Params) -> head.Params:
    return {k: v.astype(np.float64) for k, v in params.items()}


def test_head_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    params = _float64(head.init_params(4, rng))
    params["mean5"] = rng.normal(0, 0.1, head.FILTERS)
    params["var5"] = rng.uniform(0.5, 2.0, head.FILTERS)
    params["g6"] = rng.uniform(0.5, 1.5, head.FILTERS)
    params["wf"] = rng.normal(0, 0.3, (head.FILTERS, 2))
    x = rng.normal(0, 1, (6, 4, head.POOLED, head.POOLED))
    labels = np.array([1, 0, 0, 1, 0, 0])
    _, grads = head.loss_and_grads(params, x, labels)
    assert set(grads) == set(head.TRAINED)
    eps = 1e-6
    for name in head.TRAINED:
        flat = params[name].reshape(-1)
        for index in rng.choice(flat.size, size=min(6, flat.size), replace=False):
            saved = flat[index]
            flat[index] = saved + eps
            up, _ = head.loss_and_grads(params, x, labels)
            flat[index] = saved - eps
            down, _ = head.loss_and_grads(params, x, labels)
            flat[index] = saved
            numeric = (up - down) / (2 * eps)
            assert grads[name].reshape(-1)[index] == pytest.approx(numeric, rel=1e-4, abs=1e-8), name


def test_adam_with_beta1_zero_steps_by_the_learning_rate_first() -> None:
    """t = 1: m̂ = g, v̂ = g², so the step is lr·g/(|g| + eps) = lr·sign(g); t = 2 with the same
    gradient: v̂ = g² again (bias-corrected), the same step."""
    params = {"w": np.array([1.0, -2.0, 0.5])}
    grads = {"w": np.array([0.3, -4.0, 0.0])}
    adam = head.Adam(head.AdamConfig(learning_rate=0.01))
    adam.step(params, grads)
    np.testing.assert_allclose(params["w"], [0.99, -1.99, 0.5], atol=1e-9)
    adam.step(params, grads)
    np.testing.assert_allclose(params["w"], [0.98, -1.98, 0.5], atol=1e-9)


def test_interpolate_blends_trained_parameters_only() -> None:
    rng = np.random.default_rng(1)
    base = head.init_params(2, rng)
    adapted = {k: v + 1.0 for k, v in base.items()}
    blended = head.interpolate(base, adapted, 0.1)
    np.testing.assert_allclose(blended["w5"], base["w5"] + 0.1, atol=1e-6)
    np.testing.assert_array_equal(blended["mean5"], base["mean5"])  # the BN statistics stay
    assert blended["w5"] is not base["w5"]


def test_a_few_adam_steps_separate_two_feature_clusters() -> None:
    rng = np.random.default_rng(2)
    params = head.init_params(8, rng)
    target = rng.normal(1.0, 0.3, (32, 8, 5, 5)).astype(np.float32)
    background = rng.normal(-1.0, 0.3, (96, 8, 5, 5)).astype(np.float32)
    x = np.concatenate([target, background])
    labels = np.r_[np.ones(32, int), np.zeros(96, int)]
    adam = head.Adam()
    first, _ = head.loss_and_grads(params, x, labels)
    for _ in range(30):
        _, grads = head.loss_and_grads(params, x, labels)
        adam.step(params, grads)
    last, _ = head.loss_and_grads(params, x, labels)
    s = head.scores(params, x)
    assert last < first * 0.5 and s[:32].min() > s[32:].max()


def test_pooled_features_of_the_wrong_shape_are_refused() -> None:
    params = head.init_params(4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="K×C×5×5"):
        head.forward(params, np.zeros((3, 4, 7, 7), np.float32))


def test_the_folded_scores_are_the_forward_passs_logit_difference() -> None:
    rng = np.random.default_rng(4)
    params = head.init_params(6, rng)
    params["mean5"] = rng.normal(0, 0.1, head.FILTERS).astype(np.float32)
    params["var6"] = rng.uniform(0.5, 2.0, head.FILTERS).astype(np.float32)
    params["be5"] = rng.normal(0, 0.2, head.FILTERS).astype(np.float32)
    params["wf"] = rng.normal(0, 0.3, (head.FILTERS, 2)).astype(np.float32)
    x = rng.normal(0, 1, (20, 6, head.POOLED, head.POOLED)).astype(np.float32)
    logits, _ = head.forward(params, x)
    np.testing.assert_allclose(head.scores(params, x), logits[:, 1] - logits[:, 0], atol=1e-4)
