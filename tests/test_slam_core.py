"""Known answers of the FastSLAM pieces: landmark EKF, the 2.0 proposal step, N_eff, resampling,
SE(2) helpers, the odometry noise model and the trajectory metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.navigation.slam.ekf import (
    ekf_update,
    gauss_loglik,
    init_landmark,
    jacobians,
    n_eff,
    predict_observation,
    proposal_update,
    systematic_resample,
)
from onboard.navigation.slam.geometry import compose, ominus, wrap
from onboard.navigation.slam.metrics import align_se2, ate_rms, relation_error
from onboard.navigation.slam.noise import OdometryNoiseConfig, accumulate, noisy_increments, relative_motions
from onboard.runtime.config import ConfigError, config_from_dict

Q = np.diag([0.1 ** 2, 0.02 ** 2])  # σ_r = 0.1 m, σ_φ = 0.02 rad


def test_ekf_update_by_hand() -> None:
    # robot at the origin facing +x, landmark believed at (2, 0) with σ = 0.2 m per axis.
    # ẑ = (2, 0); G_m = [[1, 0], [0, 1/2]]; Z = diag(0.04 + 0.01, 0.01 + 0.0004) = diag(0.05, 0.0104);
    # K = diag(0.04/0.05, 0.02/0.0104) = diag(0.8, 1.923077); ν = (0.1, 0.01).
    mu, cov = ekf_update(np.array([2.0, 0.0]), np.diag([0.04, 0.04]), np.zeros(3), np.array([2.1, 0.01]), Q)
    assert np.allclose(mu, [2.08, 0.02 * 0.04 / 0.0416])
    assert np.allclose(cov, np.diag([0.2 * 0.04, 1 / (1 / 0.04 + 1 / 0.0016)]))


def test_jacobians_match_finite_differences() -> None:
    pose, m = np.array([0.3, -0.2, 0.7]), np.array([2.5, 1.5])
    gx, gm = jacobians(pose, m)
    eps = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        num = wrap(predict_observation(pose + d, m) - predict_observation(pose - d, m)) / (2 * eps)
        assert np.allclose(gx[:, i], num, atol=1e-6)
    for i in range(2):
        d = np.zeros(2)
        d[i] = eps
        num = wrap(predict_observation(pose, m + d) - predict_observation(pose, m - d)) / (2 * eps)
        assert np.allclose(gm[:, i], num, atol=1e-6)


def test_init_landmark_inverts_the_observation() -> None:
    pose = np.array([1.0, 2.0, math.pi / 2])
    m, cov = init_landmark(pose, np.array([2.0, -math.pi / 2]), Q)
    assert np.allclose(m, [3.0, 2.0])  # 2 m straight ahead of a robot facing +y, turned right
    # range error along x, bearing error (2 m × 0.02 rad) along y
    assert np.allclose(cov, np.diag([0.01, (2 * 0.02) ** 2]), atol=1e-12)


def test_proposal_step_by_hand() -> None:
    # prior x ~ N(0, 0.01); a perfectly known landmark at (2, 0) measured 1.9 away (σ_r 0.1):
    # the measurement says x = 0.1 with variance 0.01 → posterior x = 0.05, variance 0.005.
    mu, sigma = proposal_update(np.zeros(3), np.diag([0.01, 0.01, 0.001]), np.array([2.0, 0.0]),
                                np.eye(2) * 1e-12, np.array([1.9, 0.0]), Q)
    assert np.allclose(mu, [0.05, 0.0, 0.0], atol=1e-9)
    assert math.isclose(sigma[0, 0], 0.005, rel_tol=1e-6)
    assert sigma[1, 1] < 0.01 and sigma[2, 2] < 0.001  # the bearing informs y and θ jointly


def test_gauss_loglik() -> None:
    assert math.isclose(float(gauss_loglik(np.zeros(2), np.eye(2))), -math.log(2 * math.pi))
    assert math.isclose(float(gauss_loglik(np.array([1.0, 0.0]), np.eye(2))), -0.5 - math.log(2 * math.pi))


def test_n_eff() -> None:
    assert n_eff(np.ones(4)) == pytest.approx(4.0)
    assert n_eff(np.array([1.0, 0, 0, 0])) == pytest.approx(1.0)
    assert n_eff(np.array([0.5, 0.25, 0.25])) == pytest.approx(1 / 0.375)
    with pytest.raises(ValueError):
        n_eff(np.zeros(3))


def test_systematic_resampling() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):  # c = [0.5, 1, 1, 1] and the comb (u + k)/4, u ∈ [0, 1/4): two of each
        assert systematic_resample(np.array([0.5, 0.5, 0.0, 0.0]), rng).tolist() == [0, 0, 1, 1]
    # low variance: every particle is copied floor(N·w) or ceil(N·w) times, in order
    w = np.array([0.05, 0.15, 0.3, 0.5])
    for seed in range(20):
        idx = systematic_resample(np.repeat(w, 5) / 5, np.random.default_rng(seed))
        assert len(idx) == 20 and idx.tolist() == sorted(idx.tolist())
        per_class = np.bincount(idx, minlength=20).reshape(4, 5).sum(axis=1)
        assert np.all(np.abs(per_class - 20 * w) <= 1)
    assert systematic_resample(np.array([0.0, 3.0, 0.0]), rng).tolist() == [1, 1, 1]


def test_se2_compose_and_ominus_are_inverse() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-3, 3, (50, 3)), rng.uniform(-3, 3, (50, 3))
    assert np.allclose(compose(a, ominus(a, b))[:, :2], b[:, :2])
    assert np.allclose(wrap(compose(a, ominus(a, b))[:, 2] - b[:, 2]), 0)
    assert np.allclose(compose([1, 0, math.pi / 2], [1, 0, 0]), [1, 1, math.pi / 2])


def test_noise_model_zero_noise_and_systematic_terms() -> None:
    truth = np.column_stack((np.arange(11.0), np.zeros(11), np.zeros(11)))  # 10 m straight, 1 m steps
    zero = OdometryNoiseConfig(trans_noise=0, rot_noise=0, scale=0, drift_deg_per_m=0)
    assert np.allclose(accumulate(truth[0], noisy_increments(truth, zero)), truth)
    scale = noisy_increments(truth, OdometryNoiseConfig(trans_noise=0, rot_noise=0, scale=0.01, drift_deg_per_m=0))
    assert np.allclose(scale[:, 0], 1.01) and np.allclose(scale[:, 1:], 0)
    drift = noisy_increments(truth, OdometryNoiseConfig(trans_noise=0, rot_noise=0, scale=0, drift_deg_per_m=0.5))
    assert np.allclose(np.degrees(accumulate(truth[0], drift)[-1, 2]), 5.0)
    a = noisy_increments(truth, OdometryNoiseConfig(seed=4))
    assert np.array_equal(a, noisy_increments(truth, OdometryNoiseConfig(seed=4)))
    assert not np.array_equal(a, noisy_increments(truth, OdometryNoiseConfig(seed=5)))
    assert np.allclose(relative_motions(truth), [[1, 0, 0]] * 10)


def test_noise_model_random_part_has_the_documented_sigma() -> None:
    truth = np.column_stack((np.arange(20001.0) * 0.5, np.zeros(20001), np.zeros(20001)))
    inc = noisy_increments(truth, OdometryNoiseConfig(scale=0, drift_deg_per_m=0, seed=1))
    assert np.std(inc[:, 0] - 0.5) == pytest.approx(0.05 * 0.5, rel=0.03)
    assert np.std(inc[:, 1]) == pytest.approx(0.05 * 0.5, rel=0.03)


def test_noise_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="trans_noise"):
        config_from_dict({"trans_noise": -0.1}, OdometryNoiseConfig)


def test_ate_after_alignment_and_relation_error() -> None:
    rng = np.random.default_rng(1)
    ref = np.column_stack((rng.uniform(-5, 5, (40, 2)), rng.uniform(-3, 3, 40)))
    t = np.array([3.0, -2.0, 0.7])
    moved = compose(np.broadcast_to(ominus(t, np.zeros(3)), ref.shape), ref)
    assert np.allclose(align_se2(moved, ref), t, atol=1e-9)
    assert ate_rms(moved, ref) < 1e-9
    off = ref.copy()
    off[0, 0] += 1.0
    assert 0.0 < ate_rms(off, ref) <= 1.0 / math.sqrt(40) + 1e-9
    line = np.column_stack((np.arange(21.0), np.zeros(21), np.zeros(21)))
    stretched = line * [1.1, 1, 1]
    r1, r10 = relation_error(stretched, line, 1), relation_error(stretched, line, 10)
    assert r1.pairs == 20 and r1.trans_mean == pytest.approx(0.1) and r1.rot_mean_deg == 0
    assert r10.pairs == 11 and r10.trans_mean == pytest.approx(1.0)
    assert math.isnan(relation_error(line[:5], line[:5], 10).trans_mean)
