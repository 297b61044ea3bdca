"""Paired bootstrap CIs for differences between two closed-loop configurations, pure numpy.

    from pldpo.evaluation.paired_stats import paired_difference
    d = paired_difference(a_row["routes"], b_row["routes"], metric="ds", names=("pldpo", "base"))
    d["mean"], d["ci_low"], d["ci_high"], d["n"], d["verdict"]

Every configuration drives the same routes with the same seeds and repetitions, so the two
runs of one (route, seed) key met the same traffic, lights and pedestrians. The difference
is therefore taken per pair and the bootstrap resamples pairs, not the two configurations
independently (which would add the route-to-route spread twice and hide real differences):

    d_i    = m(A, k_i) − m(B, k_i)                     for the n keys k_i = (route, seed)
    Δ      = (1/n) Σ_i d_i                             (= mean(A) − mean(B))
    Δ*_b   = (1/n) Σ_j d_{I_bj},  I_bj ~ U{1..n}       b = 1..B (seeded numpy Generator, one (B, n) draw)
    CI     = [q_{(1−c)/2}(Δ*), q_{(1+c)/2}(Δ*)]        (percentile bootstrap, c = 0.95)

Power: the minimum detectable effect at 80 % power (two-sided test at 1 − c) from the observed
spread of the pair differences, s_d = √(Σ_i (d_i − Δ)² / (n − 1)):

    MDE    = (z_{(1+c)/2} + z_{power}) · s_d / √n     (= 2.80 s_d / √n at c = 0.95, power 0.8)

An effect at least MDE in size would give a CI excluding 0 in 80 % of runs of this size; a smaller one
mostly would not, so a "not distinguishable" verdict says nothing about effects below MDE.

Verdict: "A better" when the CI lies above 0, "B better" when below, otherwise "not
distinguishable from 0" (a CI that touches 0 counts as spanning it); for a metric where
lower is better the two names swap. One pair gives a zero-width CI at its difference.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from statistics import NormalDist

import numpy as np

from pldpo.evaluation.leaderboard import bootstrap_ci

__all__ = ["NOT_DISTINGUISHABLE", "share_cells", "pair_key", "match_pairs", "bootstrap_difference", "verdict",
           "minimum_detectable_effect", "paired_difference", "paired_summary"]

NOT_DISTINGUISHABLE = "not distinguishable from 0"
N_BOOT = 1000  # [-] default bootstrap resamples
CONFIDENCE = 0.95  # [-] default CI level
POWER = 0.8  # [-] power of the minimum detectable effect


def pair_key(run) -> tuple[str, int]:
    """The key (route name, seed) of one run: a ``RouteResult.to_dict()`` mapping or a RouteResult.

    The seed identifies the repetition (repetition r of a route runs with seed + 1000 r).
    """
    if isinstance(run, Mapping):
        if "route" not in run or "seed" not in run:
            raise ValueError(f"run {dict(run)!r:.120} has no 'route' / 'seed' to pair it by")
        return str(run["route"]), int(run["seed"])
    return str(run.route), int(run.seed)


def _value(run, metric: str) -> float:
    if isinstance(run, Mapping):
        if metric not in run:
            raise ValueError(f"run {pair_key(run)} has no metric {metric!r}")
        return float(run[metric])
    return float(getattr(run, "is_" if metric == "is" else metric))


def _by_key(runs: Sequence, side: str) -> dict[tuple[str, int], object]:
    out: dict[tuple[str, int], object] = {}
    for run in runs:
        key = pair_key(run)
        if key in out:
            raise ValueError(f"pair (route {key[0]!r}, seed {key[1]}) appears twice in {side}")
        out[key] = run
    return out


def match_pairs(a_runs: Sequence, b_runs: Sequence, metric: str = "ds",
                names: tuple[str, str] = ("A", "B")) -> tuple[list[tuple[str, int]], np.ndarray, np.ndarray]:
    """(keys, a, b): the metric of both sides matched by (route, seed), keys sorted.

    Order does not matter; a key present on one side only, or twice on one side, is a
    ValueError naming the key.
    """
    a_by, b_by = _by_key(a_runs, names[0]), _by_key(b_runs, names[1])
    for here, there, h, t in ((a_by, b_by, names[0], names[1]), (b_by, a_by, names[1], names[0])):
        missing = sorted(k for k in here if k not in there)
        if missing:
            k = missing[0]
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise ValueError(f"pair (route {k[0]!r}, seed {k[1]}) is in {h} but not in {t}{more}: "
                             f"a paired difference needs the same routes, seeds and repetitions on both sides")
    keys = sorted(a_by)
    if not keys:
        raise ValueError("a paired difference needs at least one (route, seed) pair")
    a = np.array([_value(a_by[k], metric) for k in keys], dtype=np.float64)
    b = np.array([_value(b_by[k], metric) for k in keys], dtype=np.float64)
    return keys, a, b


def bootstrap_difference(diffs: Sequence[float], n_boot: int = N_BOOT, confidence: float = CONFIDENCE,
                         seed: int = 0) -> tuple[float, float, float]:
    """(Δ, low, high): mean of the per-pair differences and its percentile bootstrap CI (module docstring).

    Example: d = (5, 5, 5) → (5, 5, 5) (every resample mean is 5); d = (10, −10, 10, −10) →
    Δ = 0 and, since a resample is all +10 (or all −10) with probability 1/16 > 2.5 %,
    CI = [−10, 10].
    """

    if n_boot < 1:  # named as the caller passed it (bootstrap_ci calls it n_resamples)
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if d.size > 1 and np.all(d == d[0]) and np.isfinite(d[0]):
        mean = float(d.mean())
        return mean, mean, mean  # every resample mean is the same value: an exact zero-width interval
    return bootstrap_ci(d, n_resamples=n_boot, confidence=confidence, seed=seed)


def minimum_detectable_effect(diffs: Sequence[float], power: float = POWER,
                              confidence: float = CONFIDENCE) -> float | None:
    """MDE = (z_{(1+c)/2} + z_power) · s_d / √n of paired differences (module docstring); None for n < 2.

    Example: d = (1, 3) → s_d = √2, n = 2, MDE = 2.8016 · √2 / √2 = 2.8016 (c = 0.95, power 0.8).
    """

    if not (0.0 < power < 1.0 and 0.0 < confidence < 1.0):
        raise ValueError(f"power and confidence must be in (0, 1), got {power}, {confidence}")
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if d.size < 2:
        return None
    z = NormalDist().inv_cdf((1.0 + confidence) / 2.0) + NormalDist().inv_cdf(power)
    return float(z * d.std(ddof=1) / np.sqrt(d.size))


def verdict(ci_low: float, ci_high: float, names: tuple[str, str] = ("A", "B"),
            higher_is_better: bool = True) -> str:
    """The verdict of a CI of A − B: A better (CI > 0), B better (CI < 0), else not distinguishable from 0."""
    if ci_low > 0.0:
        return f"{names[0 if higher_is_better else 1]} better"
    if ci_high < 0.0:
        return f"{names[1 if higher_is_better else 0]} better"
    return NOT_DISTINGUISHABLE


def paired_difference(a_rows: Sequence, b_rows: Sequence, metric: str = "ds", n_boot: int = N_BOOT,
                      seed: int = 0, confidence: float = CONFIDENCE, names: tuple[str, str] = ("A", "B"),
                      higher_is_better: bool = True) -> dict:
    """Paired difference A − B of ``metric`` over (route, seed) pairs, with its bootstrap CI.

    ``a_rows`` / ``b_rows``: the per-run rows of two configurations (a results row's
    ``"routes"`` list, or RouteResults). Returns ``{"metric", "mean", "ci_low", "ci_high",
    "n", "verdict", "a_mean", "b_mean", "confidence"}`` with ``mean`` = Δ = mean(A) − mean(B)
    and ``n`` the number of pairs, plus ``half_width`` = (high − low) / 2 and ``mde`` (80 % power, None for
    one pair).
    """
    _, a, b = match_pairs(a_rows, b_rows, metric, names)
    return paired_summary(a, b, metric, n_boot, seed, confidence, names, higher_is_better)


def paired_summary(a: np.ndarray, b: np.ndarray, metric: str, n_boot: int = N_BOOT, seed: int = 0,
                   confidence: float = CONFIDENCE, names: tuple[str, str] = ("A", "B"),
                   higher_is_better: bool = True) -> dict:
    """The summary of matched values ``a`` / ``b`` (one per pair) that :func:`paired_difference` returns:
    Δ with its bootstrap CI and half-width, the MDE, the verdict, both means and ``n``."""
    mean, low, high = bootstrap_difference(a - b, n_boot, confidence, seed)
    return {"metric": metric, "mean": mean, "ci_low": low, "ci_high": high, "n": int(a.size),
            "verdict": verdict(low, high, names, higher_is_better), "a_mean": float(a.mean()),
            "b_mean": float(b.mean()), "confidence": confidence, "half_width": (high - low) / 2.0,
            "mde": minimum_detectable_effect(a - b, confidence=confidence)}


def share_cells(d: dict) -> tuple[str, str]:
    """The two share cells of a decomposition row (``share_info``, ``share_struct``, ``total_verdict``):
    shares only when the total gain's paired CI excludes 0, else "not distinguishable from 0"."""
    if d.get("total_verdict") is None:
        return "no paired CI", "–"
    if d["total_verdict"] == NOT_DISTINGUISHABLE or d["share_info"] is None:
        return NOT_DISTINGUISHABLE, "–"
    return f"{round(100 * d['share_info'])} %", f"{round(100 * d['share_struct'])} %"
