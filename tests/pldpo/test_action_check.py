"""Generated-action metrics on hand-made actions (pldpo.action_check.action_metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from data_gen.actions import format_action, parse_action
from pldpo.action_check import action_metrics, constant_action


def wp(last_y: float, speed: float, step: float = 2.0) -> list[float]:
    """Five waypoints ``step`` m apart in x, lateral offset growing linearly to ``last_y``, then the speed."""
    pts = [(step * (k + 1), last_y * (k + 1) / 5) for k in range(5)]
    return [c for p in pts for c in p] + [speed]


def test_hand_computed_metrics():
    """Four rows, ego moving at 5 m/s:

    0 turn left  (expert y5 = +2.0), generated y5 = +1.0, same x       -> turn hit; ADE = mean(0.2,0.4,..,1.0)=0.6
    1 turn right (expert y5 = −2.0), generated y5 = +0.2               -> turn miss
    2 straight, expert stops (v 0.0), generated stops (v 0.3)           -> stop recalled
    3 straight, expert goes (v 6.0), generated text unparsable          -> go missed, parse 3/4
    turn_acc = 1/2; go rows are 0, 1, 3: rows 0 and 1 generate v 5 (go), row 3 does not parse, so
    recall_go = 2/3 and recall_stop = 1/1 -> bal = ½ (1 + 2/3) = 5/6.
    """
    expert = [wp(2.0, 5.0), wp(-2.0, 5.0), wp(0.0, 0.0, step=0.5), wp(0.0, 6.0)]
    texts = [format_action(wp(1.0, 5.0)), format_action(wp(0.2, 5.0)), format_action(wp(0.0, 0.3, step=0.5)),
             "waypoints: nonsense"]
    m = action_metrics(texts, expert, ["turn", "turn", "braking", "normal"], [5.0] * 4,
                       prompts=["Turn left.", "Turn right.", "Stop BUT a car.", "Follow the lane."])["all"]
    assert m["n"] == 4 and m["parse_rate"] == pytest.approx(0.75)
    assert m["turn_n"] == 2 and m["turn_acc"] == pytest.approx(0.5)
    # ADE: row 0 errors 0.2·k (k = 1..5) -> 0.6; row 1 errors 0.44·k -> 1.32; row 2 zero -> mean 0.64
    assert m["ade"] == pytest.approx((0.6 + 1.32 + 0.0) / 3, abs=1e-9)
    assert m["fde"] == pytest.approx((1.0 + 2.2 + 0.0) / 3, abs=1e-9)
    assert m["speed_mae"] == pytest.approx(0.3 / 3)
    assert m["stop_n"] == 1 and m["go_n"] == 3
    assert m["stop_go_bal_acc"] == pytest.approx(0.5 * (1.0 + 2.0 / 3.0))
    # reasoned subset: only row 2 names a reason; it has no go row -> undefined
    assert m["stop_n_reasoned"] == 1 and m["go_n_reasoned"] == 0 and m["stop_go_bal_acc_reasoned"] is None


def test_per_scene_type_groups_and_stationary_rows():
    expert = [wp(0.0, 0.0, step=0.0), wp(0.0, 6.0)]
    texts = [format_action(wp(0.0, 0.0, step=0.0)), format_action(wp(0.0, 6.0))]
    report = action_metrics(texts, expert, ["red_light", "normal"], [0.0, 6.0])
    assert set(report) == {"all", "red_light", "normal"}
    assert report["red_light"]["ade"] == 0.0
    # the stationary ego (0 m/s) is not a stop-vs-go row
    assert report["all"]["stop_n"] == 0 and report["all"]["stop_go_bal_acc"] is None
    assert report["all"]["turn_n"] == 0 and report["all"]["turn_acc"] is None


def test_constant_baseline_never_turns():
    c = constant_action(8.0)
    a = parse_action(c)
    assert np.allclose(a[:10].reshape(5, 2)[:, 0], [4.0, 8.0, 12.0, 16.0, 20.0]) and a[-1] == 8.0
    m = action_metrics([c, c], [wp(3.0, 5.0), wp(-3.0, 5.0)], ["turn", "turn"], [5.0, 5.0])["all"]
    assert m["turn_acc"] == 0.0 and math.isfinite(m["ade"])
