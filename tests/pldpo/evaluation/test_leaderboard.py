"""Leaderboard scoring (DESIGN §8) and the bootstrap CI, with hand-computed numbers."""

from __future__ import annotations

import numpy as np
import pytest

from pldpo.evaluation.leaderboard import (
    PENALTIES,
    Infraction,
    bootstrap_ci,
    infraction_score,
    score_route,
    summarize,
)


def test_penalties_are_the_leaderboard_values():
    assert PENALTIES == {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65,
                         "red_light": 0.70, "stop_sign": 0.80}


def test_infraction_score_hand_computed():
    """0.60 (vehicle) · 0.70 (red light) · 0.70 (red light) · (1 − 0.1) = 0.2646."""
    assert infraction_score({"collision_vehicle": 1, "red_light": 2}, 0.1) == pytest.approx(0.6 * 0.49 * 0.9)
    assert infraction_score({}) == 1.0
    assert infraction_score({"collision_pedestrian": 1, "stop_sign": 1}) == pytest.approx(0.4)


def test_infraction_score_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown infraction"):
        infraction_score({"speeding": 1})
    with pytest.raises(ValueError, match="off_route_share"):
        infraction_score({}, 1.5)


def test_score_route_rc_is_ds():
    """150 of 200 m with one static collision: RC = 75, IS = 0.65, DS = 48.75."""
    r = score_route("town01-0", 3, 150.0, 200.0, [Infraction("collision_static", 40)], termination="blocked")
    assert r.rc == pytest.approx(75.0) and r.is_ == pytest.approx(0.65) and r.ds == pytest.approx(48.75)
    assert r.to_dict()["infractions"]["collision_static"] == 1
    over = score_route("x", 0, 230.0, 200.0, [])
    assert over.rc == 100.0 and over.ds == 100.0
    with pytest.raises(ValueError, match="termination"):
        score_route("x", 0, 1.0, 2.0, [], termination="crashed")
    with pytest.raises(ValueError, match="length"):
        score_route("x", 0, 1.0, 0.0, [])


def test_bootstrap_ci_contains_mean_and_is_seeded():
    rng = np.random.default_rng(0)
    x = rng.normal(50.0, 10.0, size=64)
    m, lo, hi = bootstrap_ci(x, seed=1)
    assert lo < m < hi and m == pytest.approx(x.mean())
    assert bootstrap_ci(x, seed=1) == (m, lo, hi)
    # the percentile CI of the mean ≈ mean ± 1.96 σ/√n for a normal sample
    half = 1.96 * x.std(ddof=0) / np.sqrt(x.size)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)


def test_bootstrap_ci_degenerate_cases():
    assert bootstrap_ci([7.0]) == (7.0, 7.0, 7.0)
    assert bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0, 3.0)
    with pytest.raises(ValueError):
        bootstrap_ci([])
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, float("nan")])


def test_bootstrap_two_values_hand_computed():
    """Values {0, 100}: resample means take 0, 50, 100 with prob 1/4, 1/2, 1/4 → 95 % CI = [0, 100]."""
    m, lo, hi = bootstrap_ci([0.0, 100.0], n_resamples=4000, seed=0)
    assert m == 50.0 and lo == 0.0 and hi == 100.0


def test_summarize_keys_and_totals():
    results = [
        score_route("a", 0, 100.0, 100.0, []),
        score_route("b", 0, 50.0, 100.0, [Infraction("red_light", 5)], termination="blocked"),
    ]
    s = summarize(results)
    assert s["n"] == 2
    assert s["ds_mean"] == pytest.approx((100.0 + 35.0) / 2)
    assert s["rc_mean"] == pytest.approx(75.0) and s["is_mean"] == pytest.approx(0.85)
    assert s["infractions"]["red_light"] == 1 and s["terminations"]["blocked"] == 1
    assert s["ds_ci_low"] <= s["ds_mean"] <= s["ds_ci_high"]
    with pytest.raises(ValueError):
        summarize([])
