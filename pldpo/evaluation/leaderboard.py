"""CARLA-Leaderboard-style driving scores for closed-loop routes (DESIGN §8), pure numpy.

Per route:

    RC = 100 · (route length completed) / (route length)                 [%]
    IS = Π_k p_k^{n_k} · (1 − off_route_share)                           [0, 1]
    DS = RC · IS                                                          [%]

with the infraction penalties p_k (Leaderboard 1.0): pedestrian collision 0.50, vehicle
collision 0.60 (bicycles count as vehicles), static collision 0.65, red light 0.70, stop
sign 0.80; ``off_route_share`` is the share of driven distance spent off the route. A route
ends early when the agent is *blocked* (speed < 0.1 m/s for the blocked time), *deviates*
from the route, or times out; RC then stays where it was (no extra penalty).

Across routes × repetitions: the mean with a 95 % percentile bootstrap CI of the mean
(:func:`bootstrap_ci`, seeded, vectorised: one (B, n) index draw).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from data_gen.schema.vocab import COLLISION_INFRACTION, LEADERBOARD_PENALTIES

#: Multiplicative IS penalty per infraction (Leaderboard 1.0, DESIGN §8).
PENALTIES: dict[str, float] = LEADERBOARD_PENALTIES
#: Collisions by actor kind -> infraction name (bicycles are vehicles in the Leaderboard).
COLLISION_BY_KIND: dict[str, str] = COLLISION_INFRACTION
#: Why a route ended.
TERMINATIONS = ("completed", "blocked", "route_deviation", "timeout")

BOOTSTRAP_RESAMPLES = 1000  # [-] default number of bootstrap resamples
CONFIDENCE = 0.95  # [-] default CI level


def infraction_score(counts: Mapping[str, int], off_route_share: float = 0.0) -> float:
    """IS = Π_k p_k^{n_k} · (1 − off_route_share); unknown infraction names are an error.

    Example: one vehicle collision and one red light, 10 % off route:
    0.60 · 0.70 · 0.90 = 0.378.
    """
    score = 1.0
    for name, n in counts.items():
        if name not in PENALTIES:
            raise ValueError(f"unknown infraction {name!r} (known: {', '.join(PENALTIES)})")
        if n < 0:
            raise ValueError(f"infraction count for {name} must be >= 0, got {n}")
        score *= PENALTIES[name] ** n
    if not 0.0 <= off_route_share <= 1.0:
        raise ValueError(f"off_route_share must be in [0, 1], got {off_route_share}")
    return score * (1.0 - off_route_share)


@dataclass
class Infraction:
    """One infraction event: ``kind`` (a PENALTIES key), simulation ``step``, optional detail."""

    kind: str
    step: int
    detail: str = ""

    def to_dict(self) -> dict:
        return {"kind": self.kind, "step": self.step, "detail": self.detail}


@dataclass
class RouteResult:
    """Scores of one route run (one agent, one configuration, one repetition)."""

    route: str
    seed: int
    # route completion [%]
    rc: float
    # infraction score [0, 1]
    is_: float
    # termination reason, one of TERMINATIONS
    termination: str = "completed"
    infractions: list[Infraction] = field(default_factory=list)
    # share of driven distance off the route [0, 1]
    off_route_share: float = 0.0
    # simulation steps driven
    steps: int = 0
    # safety-supervisor interventions (takeover or emergency-brake episodes)
    interventions: int = 0
    # actions the agent produced that could not be parsed (the car braked instead)
    unparseable_actions: int = 0

    @property
    def ds(self) -> float:
        """Driving score DS = RC · IS [%]."""
        return self.rc * self.is_

    def infraction_counts(self) -> dict[str, int]:
        out = {k: 0 for k in PENALTIES}
        for inf in self.infractions:
            out[inf.kind] += 1
        return out

    def to_dict(self) -> dict:
        return {
            "route": self.route, "seed": self.seed, "ds": self.ds, "rc": self.rc, "is": self.is_,
            "termination": self.termination, "off_route_share": self.off_route_share, "steps": self.steps,
            "interventions": self.interventions, "unparseable_actions": self.unparseable_actions,
            "infractions": self.infraction_counts(), "infraction_events": [i.to_dict() for i in self.infractions],
        }


def score_route(
    route: str,
    seed: int,
    completed_m: float,
    length_m: float,
    infractions: Sequence[Infraction],
    off_route_share: float = 0.0,
    termination: str = "completed",
    **extra,
) -> RouteResult:
    """Build a :class:`RouteResult`: RC = 100 · min(completed, length) / length, IS from the infractions."""
    if length_m <= 0:
        raise ValueError(f"route {route}: length must be > 0, got {length_m}")
    if termination not in TERMINATIONS:
        raise ValueError(f"route {route}: termination must be one of {TERMINATIONS}, got {termination!r}")
    rc = 100.0 * min(max(completed_m, 0.0), length_m) / length_m
    counts: dict[str, int] = {}
    for inf in infractions:
        counts[inf.kind] = counts.get(inf.kind, 0) + 1
    is_ = infraction_score(counts, off_route_share)
    return RouteResult(route=route, seed=seed, rc=rc, is_=is_, termination=termination,
                       infractions=list(infractions), off_route_share=off_route_share, **extra)


def bootstrap_ci(
    values: Iterable[float],
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap CI of the mean, vectorised.

    Draws a (B, n) matrix of indices with replacement from a seeded Generator, takes the B
    resample means and returns their (1 − c)/2 and (1 + c)/2 quantiles. One value gives a
    zero-width interval; no values is an error.
    """
    x = np.asarray(list(values), dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap_ci values must be finite")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    mean = float(x.mean())
    if x.size == 1:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_resamples, x.size))  # (B, n)
    means = x[idx].mean(axis=1)  # (B,)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return mean, float(low), float(high)


def summarize(
    results: Sequence[RouteResult],
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> dict:
    """Aggregate route results: DS mean + bootstrap CI, RC / IS means, infraction totals.

    Keys: ``ds_mean, ds_ci_low, ds_ci_high, rc_mean, is_mean, n, interventions,
    unparseable_actions, infractions`` (totals per kind), ``terminations`` (counts).
    """
    if not results:
        raise ValueError("summarize needs at least one route result")
    ds_mean, lo, hi = bootstrap_ci([r.ds for r in results], n_resamples, confidence, seed)
    infractions = {k: 0 for k in PENALTIES}
    terminations = {k: 0 for k in TERMINATIONS}
    for r in results:
        for k, n in r.infraction_counts().items():
            infractions[k] += n
        terminations[r.termination] += 1
    return {
        "ds_mean": ds_mean,
        "ds_ci_low": lo,
        "ds_ci_high": hi,
        "rc_mean": float(np.mean([r.rc for r in results])),
        "is_mean": float(np.mean([r.is_ for r in results])),
        "n": len(results),
        "interventions": int(sum(r.interventions for r in results)),
        "unparseable_actions": int(sum(r.unparseable_actions for r in results)),
        "infractions": infractions,
        "terminations": terminations,
    }
