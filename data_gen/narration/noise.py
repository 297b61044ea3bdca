"""Perception noise applied to a scene before rendering (robustness checks, DESIGN §7).

For each actor, in file order, with ``rng = random.Random(f"{seed}/{key}")``:

* miss:     dropped with probability ``miss_rate`` (u ~ U[0, 1) < q);
* distance: the range d = |(x, y)| becomes d' = max(d + N(0, σ²), 0) along the same bearing,
  i.e. (x, y) *= d' / d  (σ = ``distance_sigma_m`` [m]);
* speed:    (vx, vy) *= 1 + U[-p, p] / 100  (p = ``speed_noise_pct`` [%]).

Only perceived actors are noised (ego state, road, signal and weather are not). Three draws
are taken per actor whatever the settings, so the same seed gives the same misses whether or
not σ or p change. ``key`` (a dataset row id, say) decorrelates scenes under one seed.
Zero noise returns the scene unchanged (the identity).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

__all__ = ["NoiseConfig", "apply_noise"]


@dataclass
class NoiseConfig:
    """Perception-noise settings."""

    # Gaussian range noise standard deviation σ [m]
    distance_sigma_m: float = 0.0
    # multiplicative speed noise bound p [%]: factor uniform in [1 - p/100, 1 + p/100]
    speed_noise_pct: float = 0.0
    # probability q that an actor is missed (dropped)
    miss_rate: float = 0.0
    # RNG seed; combined with a per-scene key
    seed: int = 0

    def check(self) -> list[str]:
        problems = []
        if not (math.isfinite(self.distance_sigma_m) and self.distance_sigma_m >= 0):
            problems.append("distance_sigma_m must be a finite number >= 0")
        if not (math.isfinite(self.speed_noise_pct) and 0 <= self.speed_noise_pct <= 100):
            problems.append("speed_noise_pct must be in [0, 100]")
        if not (math.isfinite(self.miss_rate) and 0 <= self.miss_rate <= 1):
            problems.append("miss_rate must be in [0, 1]")
        return problems

    @property
    def is_identity(self) -> bool:
        return self.distance_sigma_m == 0 and self.speed_noise_pct == 0 and self.miss_rate == 0


def apply_noise(scene: dict, noise: NoiseConfig, key: int | str = 0) -> dict:
    """A noisy copy of a validated scene dict (the input is never modified); see module docstring."""
    problems = noise.check()
    if problems:
        raise ValueError("invalid noise: " + "; ".join(problems))
    if noise.is_identity:
        return scene
    rng = random.Random(f"{noise.seed}/{key}")
    sigma, p, q = noise.distance_sigma_m, noise.speed_noise_pct / 100.0, noise.miss_rate
    actors = []
    for a in scene["actors"]:
        u, g, s = rng.random(), rng.gauss(0.0, 1.0), rng.uniform(-1.0, 1.0)
        if u < q:
            continue
        a = dict(a)
        if sigma > 0:
            d = math.hypot(a["x"], a["y"])
            if d > 0:
                r = max(d + sigma * g, 0.0) / d
                a["x"] *= r
                a["y"] *= r
        if p > 0:
            m = 1.0 + p * s
            a["vx"] *= m
            a["vy"] *= m
        actors.append(a)
    out = dict(scene)
    out["actors"] = actors
    return out
