"""Paired bootstrap CIs of closed-loop differences, on hand-made numbers."""

from __future__ import annotations

import numpy as np
import pytest

from pldpo.evaluation.leaderboard import RouteResult
from pldpo.evaluation.paired_stats import (
    NOT_DISTINGUISHABLE,
    bootstrap_difference,
    match_pairs,
    minimum_detectable_effect,
    paired_difference,
    verdict,
)


def runs(ds_by_key: dict[tuple[str, int], float]) -> list[dict]:
    """Per-route rows as ``result_row`` stores them (only the keys the pairing reads, plus rc)."""
    return [{"route": r, "seed": s, "ds": v, "rc": 100.0} for (r, s), v in ds_by_key.items()]


KEYS = [("night_1", 7), ("night_1", 1007), ("rain_2", 3), ("rain_2", 1003)]


def test_constant_difference_has_a_zero_width_ci_at_that_value():
    """A = B + 5 on every pair: d_i = 5, so every resample mean is 5 → Δ = 5, CI [5, 5], A better."""
    b = {k: v for k, v in zip(KEYS, (20.0, 35.0, 50.0, 80.0))}
    a = {k: v + 5.0 for k, v in b.items()}
    d = paired_difference(runs(a), runs(b), n_boot=200, seed=1)
    assert (d["mean"], d["ci_low"], d["ci_high"]) == (5.0, 5.0, 5.0)
    assert d["n"] == 4 and d["verdict"] == "A better"
    assert d["a_mean"] == pytest.approx(51.25) and d["b_mean"] == pytest.approx(46.25)  # 185 / 4, 205 / 4
    d = paired_difference(runs(b), runs(a), names=("base", "pldpo"))
    assert (d["mean"], d["ci_low"], d["ci_high"]) == (-5.0, -5.0, -5.0) and d["verdict"] == "pldpo better"


def test_pairing_beats_the_route_spread():
    """Route spread 20 … 80 but d_i ∈ {4, 6}: Δ = 5 and the paired CI lies in [4, 6], far from 0.

    Unpaired, the two means' CIs (each about ±20 wide) would overlap; paired, the route
    difficulty cancels in d_i = a_i − b_i, so the CI only sees the ±1 spread of d.
    """
    b = {k: v for k, v in zip(KEYS, (20.0, 40.0, 60.0, 80.0))}
    a = {k: b[k] + dd for k, dd in zip(KEYS, (4.0, 6.0, 4.0, 6.0))}
    d = paired_difference(runs(a), runs(b), n_boot=500, seed=0)
    assert d["mean"] == pytest.approx(5.0)
    assert 4.0 <= d["ci_low"] < 5.0 < d["ci_high"] <= 6.0 and d["verdict"] == "A better"


def test_symmetric_difference_spans_zero():
    """d = (+10, −10, +10, −10): Δ = 0; a resample is all +10 with probability 1/16 = 6.25 % > 2.5 %
    (likewise all −10), so the 95 % CI is [−10, +10] → not distinguishable from 0."""
    b = {k: 50.0 for k in KEYS}
    a = {k: 50.0 + dd for k, dd in zip(KEYS, (10.0, -10.0, 10.0, -10.0))}
    d = paired_difference(runs(a), runs(b), n_boot=1000, seed=0)
    assert d["mean"] == 0.0
    assert d["ci_low"] == pytest.approx(-10.0) and d["ci_high"] == pytest.approx(10.0)
    assert d["verdict"] == NOT_DISTINGUISHABLE


def test_pairs_by_key_not_by_order():
    """A listed in reverse order: still d_i = +5 per key (by order it would be 80+5−20 = 65, …)."""
    b = {k: v for k, v in zip(KEYS, (20.0, 35.0, 50.0, 80.0))}
    a_rows = runs({k: v + 5.0 for k, v in b.items()})[::-1]
    keys, a, bb = match_pairs(a_rows, runs(b))
    assert keys == sorted(KEYS) and np.all(a - bb == 5.0)
    assert paired_difference(a_rows, runs(b))["ci_low"] == 5.0


def test_route_results_and_other_metrics():
    """RouteResults pair like their dicts; metric "is" reads RouteResult.is_: 1.0 − 0.6 = 0.4 on the one pair."""
    a = [RouteResult("r", 0, rc=100.0, is_=1.0)]
    b = [RouteResult("r", 0, rc=50.0, is_=0.6)]
    d = paired_difference(a, b, metric="is")
    assert d["mean"] == pytest.approx(0.4) and d["ci_low"] == d["ci_high"] and d["n"] == 1
    assert paired_difference(a, b, metric="ds")["mean"] == pytest.approx(100.0 - 30.0)
    assert paired_difference([r.to_dict() for r in a], [r.to_dict() for r in b], metric="rc")["mean"] == 50.0


def test_missing_and_duplicated_pairs_name_the_key():
    b = runs({k: 1.0 for k in KEYS})
    a = runs({k: 1.0 for k in KEYS[:3]})
    with pytest.raises(ValueError, match=r"route 'rain_2', seed 1003\) is in base but not in pldpo"):
        paired_difference(a, b, names=("pldpo", "base"))
    with pytest.raises(ValueError, match=r"route 'night_1', seed 7\) appears twice in A"):
        paired_difference(a + a[:1], a)
    with pytest.raises(ValueError, match="no metric 'steps'"):
        paired_difference(a, a, metric="steps")
    with pytest.raises(ValueError, match="at least one"):
        paired_difference([], [])
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_difference([1.0, 2.0], n_boot=0)


def test_verdict_and_seeded_bootstrap():
    """A CI touching 0 spans it; lower-is-better swaps the names; the same seed gives the same CI."""
    assert verdict(0.0, 3.0) == NOT_DISTINGUISHABLE and verdict(0.1, 3.0) == "A better"
    assert verdict(-3.0, -0.1) == "B better" and verdict(0.1, 3.0, higher_is_better=False) == "B better"
    d = [3.0, -1.0, 4.0, 1.0, -5.0, 9.0]
    assert bootstrap_difference(d, 300, seed=4) == bootstrap_difference(d, 300, seed=4)
    mean, lo, hi = bootstrap_difference(d, 300, seed=4)
    assert mean == pytest.approx(11.0 / 6.0) and lo < mean < hi


def test_minimum_detectable_effect_hand_computed():
    """MDE = (z_0.975 + z_0.8) s_d / √n with z_0.975 + z_0.8 = 1.959964 + 0.841621 = 2.801585.

    d = (1, 3): s_d = √2, n = 2 → 2.801585. d = (0, 1, 2, 3, 4): s_d = √(10 / 4) = 1.581139, √5 = 2.236068 →
    2.801585 · 0.707107 = 1.981020. Four times the pairs halve it: d repeated 4 times (n = 20) has
    s_d = √(40 / 19) = 1.450953, MDE = 2.801585 · 1.450953 / √20 = 0.908954. One pair: None.
    """
    assert minimum_detectable_effect([1.0, 3.0]) == pytest.approx(2.801585, abs=1e-6)
    assert minimum_detectable_effect([0, 1, 2, 3, 4]) == pytest.approx(1.981020, abs=1e-6)
    assert minimum_detectable_effect([0, 1, 2, 3, 4] * 4) == pytest.approx(0.908954, abs=1e-6)
    assert minimum_detectable_effect([5.0]) is None
    assert minimum_detectable_effect([2.0, 2.0, 2.0]) == 0.0
    with pytest.raises(ValueError, match="power"):
        minimum_detectable_effect([1.0, 2.0], power=1.0)
    d = paired_difference(runs(dict(zip(KEYS, [10.0, 20.0, 30.0, 40.0]))), runs(dict(zip(KEYS, [10.0, 19.0, 29.0,
                                                                                                   36.0]))))
    assert d["mde"] == pytest.approx(minimum_detectable_effect([0.0, 1.0, 1.0, 4.0]))
    assert d["half_width"] == pytest.approx((d["ci_high"] - d["ci_low"]) / 2)
