"""The simulated RPLIDAR A1's measurement model: range limits, Gaussian noise, dropouts, dark-surface misses.

For a beam whose ray test hit a surface at the true distance r (m) of reflectivity ρ ∈ [0, 1]:

* no return (reported as distance 0) when r < ``range_min_m`` (0.15 m) or r > ``range_max_m``
  (12 m), or the ray hit nothing;
* a random dropout with probability ``dropout_probability`` on any surface;
* on a *dark* surface (ρ < ``dark_reflectivity``) a miss with probability growing linearly from
  ``dark_miss_min`` (at ρ = ``dark_reflectivity``) to ``dark_miss_max`` (at ρ = 0): 2–8 % by default;
* otherwise the measured range r + ε, ε ~ N(0, σ(r)²) with σ(r) = ``sigma_m`` + ``sigma_fraction``·r
  (a constant part plus one proportional to range; the A1's data sheet gives ≤ 1 % of the range as
  its accuracy below 3 m), clipped to the range limits;
* quality (6 bits) = round(10 + 37·ρ·(1 − r / (2·range_max_m))), in 1..47, 0 for no return.

Randomness comes from the generator passed in, so a seeded device repeats its noise exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["LidarNoiseConfig", "miss_probability", "noisy_ranges"]


@dataclass(frozen=True)
class LidarNoiseConfig:
    """Range limits (m), Gaussian noise σ = sigma_m + sigma_fraction·r, dropout and dark-surface miss
    probabilities (0..1), the reflectivity below which a surface is dark."""

    range_min_m: float = 0.15
    range_max_m: float = 12.0
    sigma_m: float = 0.005
    sigma_fraction: float = 0.005
    dropout_probability: float = 0.005
    dark_reflectivity: float = 0.3
    dark_miss_min: float = 0.02
    dark_miss_max: float = 0.08

    def __post_init__(self) -> None:
        if not 0.0 < self.range_min_m < self.range_max_m:
            raise ValueError(f"LidarNoiseConfig: need 0 < range_min_m < range_max_m, got {self.range_min_m}, "
                             f"{self.range_max_m}")
        for name in ("sigma_m", "sigma_fraction"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"LidarNoiseConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("dropout_probability", "dark_reflectivity", "dark_miss_min", "dark_miss_max"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"LidarNoiseConfig.{name} must be in 0..1, got {getattr(self, name)!r}")
        if self.dark_miss_min > self.dark_miss_max:
            raise ValueError("LidarNoiseConfig: dark_miss_min must not exceed dark_miss_max")


NOISELESS = LidarNoiseConfig(sigma_m=0.0, sigma_fraction=0.0, dropout_probability=0.0, dark_miss_min=0.0,
                             dark_miss_max=0.0)


def miss_probability(reflectivity: NDArray[np.float64], cfg: LidarNoiseConfig) -> NDArray[np.float64]:
    """Probability that a beam on a surface of reflectivity ρ gives no return (dropout + dark miss)."""
    rho = np.clip(np.asarray(reflectivity, dtype=np.float64), 0.0, 1.0)
    dark = rho < cfg.dark_reflectivity
    frac = np.where(dark, 1.0 - rho / cfg.dark_reflectivity if cfg.dark_reflectivity > 0 else 0.0, 0.0)
    dark_p = np.where(dark, cfg.dark_miss_min + (cfg.dark_miss_max - cfg.dark_miss_min) * frac, 0.0)
    return 1.0 - (1.0 - cfg.dropout_probability) * (1.0 - dark_p)


def noisy_ranges(true_m: NDArray[np.float64], reflectivity: NDArray[np.float64], rng: np.random.Generator,
                 cfg: LidarNoiseConfig) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Measured ranges (m, NaN = no return) and qualities for true distances (NaN = no hit)."""
    r = np.asarray(true_m, dtype=np.float64)
    rho = np.clip(np.asarray(reflectivity, dtype=np.float64), 0.0, 1.0)
    n = r.size
    hit = np.isfinite(r) & (r >= cfg.range_min_m) & (r <= cfg.range_max_m)
    missed = rng.random(n) < miss_probability(rho, cfg)
    sigma = cfg.sigma_m + cfg.sigma_fraction * np.where(hit, r, 0.0)
    measured = r + rng.standard_normal(n) * sigma
    ok = hit & ~missed
    out = np.where(ok, np.clip(measured, cfg.range_min_m, cfg.range_max_m), np.nan)
    quality = np.rint(10.0 + 37.0 * rho * (1.0 - np.where(ok, r, 0.0) / (2.0 * cfg.range_max_m)))
    quality = np.where(ok, np.clip(quality, 1, 47), 0).astype(np.uint8)
    return out, quality
