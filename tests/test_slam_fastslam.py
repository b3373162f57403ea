"""FastSLAM 2.0 on a synthetic world with known point landmarks: the error falls as the particles
rise; association, new landmarks and the existence counter; resampling on N_eff."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from onboard.navigation.slam.ekf import predict_observation
from onboard.navigation.slam.fastslam import FastSlam, FastSlamConfig, MotionConfig
from onboard.navigation.slam.geometry import compose, ominus
from onboard.navigation.slam.metrics import align_se2, ate_rms
from onboard.runtime.config import ConfigError, config_from_dict

LANDMARKS = np.random.default_rng(5).uniform([-12, -12], [12, 12], (60, 2))
STEPS = 160
_th = np.linspace(0, 4 * np.pi, STEPS)
TRUTH = np.column_stack((8 * np.cos(_th), 8 * np.sin(_th), _th + np.pi / 2))  # two laps of an 8 m circle


def observe(pose: np.ndarray, rng: np.random.Generator, landmarks: np.ndarray = LANDMARKS) -> np.ndarray:
    z = predict_observation(np.broadcast_to(pose, (len(landmarks), 3)), landmarks)
    vis = (z[:, 0] < 8.0) & (np.abs(z[:, 1]) < np.pi / 2 - 0.1)
    return z[vis] + rng.standard_normal((int(vis.sum()), 2)) * [0.05, math.radians(1.0)]


@functools.cache
def run(particles: int, seed: int) -> tuple[float, FastSlam]:
    rng = np.random.default_rng(100 + seed)
    u = ominus(TRUTH[:-1], TRUTH[1:])
    d = np.hypot(u[:, 0], u[:, 1])
    un = u.copy()  # 5 % random noise and 1°/m drift
    un[:, :2] += rng.standard_normal((len(u), 2)) * 0.05 * d[:, None]
    un[:, 2] += rng.standard_normal(len(u)) * 0.05 * np.abs(u[:, 2]) + math.radians(1.0) * d
    cfg = FastSlamConfig(particles=particles, seed=seed, scan_matching=False,
                         motion=MotionConfig(trans_noise=0.08, rot_noise=0.08, rot_per_m_deg=1.5))
    slam = FastSlam(cfg, start=TRUTH[0])
    for k in range(STEPS):
        slam.update_observations(None if k == 0 else un[k - 1], observe(TRUTH[k], rng))
    return ate_rms(slam.path(), TRUTH), slam


def test_error_falls_as_particles_rise() -> None:
    one = np.mean([run(1, s)[0] for s in range(3)])
    many = np.mean([run(30, s)[0] for s in range(3)])
    assert many < 0.6 * one and many < 0.12


def test_filter_maps_the_landmarks_it_saw() -> None:
    _ate, slam = run(30, 0)
    t = align_se2(slam.path(), TRUTH)  # the landmarks in the frame the trajectory is scored in
    est = compose(np.broadcast_to(t, (len(slam.landmarks()), 3)),
                  np.column_stack((slam.landmarks(), np.zeros(len(slam.landmarks())))))[:, :2]
    seen = LANDMARKS[np.min(np.hypot(*(LANDMARKS[:, None] - TRUTH[None, :, :2]).transpose(2, 0, 1)), axis=1) < 7.5]
    d = np.hypot(*(seen[:, None] - est[None]).transpose(2, 0, 1)).min(axis=1)
    assert np.median(d) < 0.2 and len(est) < 2 * len(seen)
    assert slam.resamplings > 0 and slam.steps == STEPS and slam.path().shape == (STEPS, 3)


def test_association_new_landmarks_and_existence_counter() -> None:
    cfg = FastSlamConfig(particles=5, scan_matching=False)
    slam = FastSlam(cfg)
    one = np.array([[3.0, 0.0]])  # a landmark 3 m ahead
    slam.update_observations(None, one)
    assert len(slam.landmarks()) == 1
    slam.update_observations(np.zeros(3), one)  # the same one again: associated, not duplicated
    assert len(slam.landmarks()) == 1 and int(slam.lm_count[0, 0]) == 2
    slam.update_observations(np.zeros(3), np.array([[3.0, 0.0], [3.0, 1.0]]))  # 3 m to the side: new
    assert len(slam.landmarks()) == 2
    for _ in range(2):  # the second one is not seen again while in view: it loses existence and goes
        slam.update_observations(np.zeros(3), one)
    assert len(slam.landmarks()) == 1 and np.allclose(slam.landmarks()[0], [3.0, 0.0], atol=0.05)


def test_resampling_happens_when_n_eff_drops() -> None:
    cfg = FastSlamConfig(particles=50, scan_matching=False, resample_threshold=0.5)
    slam = FastSlam(cfg)
    rng = np.random.default_rng(0)
    lms = np.array([[4.0, 0.0], [3.0, 2.0], [3.0, -2.0]])
    for _ in range(3):
        slam.update_observations(np.zeros(3) if slam.steps else None, observe(np.zeros(3), rng, lms))
    info = slam.update_observations(np.array([1.0, 0.0, 0.0]), observe(np.array([1.0, 0.0, 0.0]), rng, lms))
    assert info.associated == 3
    assert slam.resamplings >= 1 or info.n_eff >= 25


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="particles"):
        config_from_dict({"particles": 0}, FastSlamConfig)
    with pytest.raises(ConfigError, match="new_gate"):
        config_from_dict({"gate": 20.0, "new_gate": 10.0}, FastSlamConfig)
    cfg = config_from_dict({"particles": 7, "motion": {"trans_noise": 0.2}, "grid": {"resolution": 0.1}},
                           FastSlamConfig)
    assert cfg.particles == 7 and cfg.motion.trans_noise == 0.2 and cfg.grid.resolution == 0.1
