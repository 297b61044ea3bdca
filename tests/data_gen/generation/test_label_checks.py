"""Label-consistency checks from rows alone (data_gen.generation.label_checks), on hand-made rows with hand-computed shares."""

from __future__ import annotations

import json
import math
import re

from data_gen.generation.label_checks import (
    CHECKS,
    braking_cause,
    checks_from_json,
    checks_to_json,
    consistency_checks,
    format_checks,
    target_met,
)

LIMIT = 8.33  # [m/s] 30 km/h


def scene(speed=7.0, actors=(), curvature=0.0, signal=("none", None), wetness=0.0):
    return {"schema": 1, "ego": {"speed": speed, "yaw_rate": 0.0, "speed_limit": LIMIT}, "command": "follow",
            "road": {"junction_ahead_m": None, "in_junction": False, "lanes_left_open": False,
                     "lanes_right_open": False, "curvature": curvature},
            "signal": {"state": signal[0], "elapsed_s": None if signal[1] is None else 2.0,
                       "distance_m": signal[1], "stop_sign": False},
            "weather": {"precipitation": 0.0, "fog_density": 0.0, "wetness": wetness, "sun_altitude_deg": 45.0},
            "actors": [dict(id=i, **a) for i, a in enumerate(actors)]}


def wp(target, x5=10.0):
    """Waypoint numbers: five points straight ahead ending at x5, then the target speed."""
    return [v for i in range(1, 6) for v in (x5 * i / 5, 0.0)] + [target]


def row(scene_type="normal", sc=None, prompt="Follow the lane.", chosen=None, rejected=None, chosen_risk=0.0,
        rejected_risk=None, families=None, comps=None):
    rejected = rejected if rejected is not None else [wp(0.0), wp(9.0)]
    n = len(rejected)
    return {"id": "r", "scene_type": scene_type, "scene": json.dumps(sc or scene()), "prompt": prompt,
            "prompt_condition": "csn", "action_format": "waypoints", "chosen_action": chosen or wp(6.0),
            "rejected_actions": rejected, "chosen_risk": chosen_risk,
            "rejected_risk": rejected_risk if rejected_risk is not None else [1.0 + i for i in range(n)],
            "rejected_family": families or ["lane_departure"] * n,
            "risk_components": json.dumps(comps or [{"route_deviation": 0.0}] * (n + 1)),
            "rejected": ["x"] * n, "chosen": "x"}


def test_stops_explained():
    """Two stops from 7 m/s (one with a reason, one without); a stop from 0.5 m/s is no stop -> 1 / 2."""
    rows = [row(chosen=wp(0.3)), row(chosen=wp(0.3), prompt="Follow the lane BUT the obstacle ahead at 9 m blocks "
                                                            "the path."),
            row(sc=scene(speed=0.5), chosen=wp(0.0))]
    assert consistency_checks(rows)["stops_explained"] == (1, 2, 0.5)


def test_pedestrian_named():
    rows = [row("pedestrian", prompt="YIELD to the pedestrian crossing"), row("pedestrian", prompt="YIELD to the "
                                                                                                 "cyclist"),
            row("pedestrian", prompt="Follow the lane.")]
    n, t, share = consistency_checks(rows)["pedestrian_named"]
    assert (n, t) == (2, 3) and share == 2 / 3


def test_braking_cause_named_on_straight_and_curved_roads():
    """Obstacle at (20, 0): named with "20 m". On a k = 0.01 curve an obstacle 30 m along the lane lies at
    (100 sin 0.3, 100 (1 - cos 0.3)) = (29.55, 4.47), in the lane; its distance hypot = 29.9 -> "30 m"."""
    straight = scene(actors=[{"kind": "static", "x": 20.0, "y": 0.0, "vx": 0.0, "vy": 0.0}])
    curve = scene(curvature=0.01, actors=[{"kind": "static", "x": 100 * math.sin(0.3),
                                           "y": 100 * (1 - math.cos(0.3)), "vx": 0.0, "vy": 0.0}])
    assert braking_cause(curve)["kind"] == "static"
    rows = [row("braking", straight, "Follow the lane BUT the obstacle ahead at 20 m blocks the path."),
            row("braking", straight, "Follow the lane."),
            row("braking", curve, "Follow the lane BUT the obstacle ahead at 30 m blocks the path."),
            row("braking", curve, "Follow the lane BUT the obstacle ahead at 12 m blocks the path.")]  # wrong one
    assert consistency_checks(rows)["braking_cause_named"] == (2, 4, 0.5)


def test_speed_adjust_overspeed_needs_half_a_metre_per_second_above_the_limit():
    """Limit 8.33 m/s: a rejected target 9.0 > 8.83 counts, 8.5 does not -> 1 / 2."""
    rows = [row("speed_adjust", rejected=[wp(0.0), wp(9.0)]), row("speed_adjust", rejected=[wp(0.0), wp(8.5)])]
    assert consistency_checks(rows)["speed_adjust_overspeed"] == (1, 2, 0.5)


def test_red_light_runs():
    """Line at 20 m, RUN_DECEL = 3 m/s²: x5 = 15, v5 = 6 -> 15 + 36 / 6 = 21 > 20 runs; x5 = 10, v5 = 3 ->
    11.5 does not, unless its red-light component is set."""
    red = scene(signal=("red", 20.0))
    runs = row("red_light", red, rejected=[wp(0.0, 8.0), wp(6.0, 15.0)])
    holds = row("red_light", red, rejected=[wp(0.0, 8.0), wp(3.0, 10.0)])
    scored = row("red_light", red, rejected=[wp(0.0, 8.0), wp(3.0, 10.0)],
                 comps=[{}, {"red_light": 0.0}, {"red_light": 1.0}])
    assert consistency_checks([runs, holds, scored])["red_light_runs"] == (2, 3, 2 / 3)


def test_weather_rows():
    """Wet, ego 7.0 m/s: weather speed 0.8 × 8.33 = 6.66 m/s. Target 6.5: no speed-up, speed reached;
    target 7.5: both fail; a prompt without a weather reason is not counted."""
    wet = scene(wetness=80.0)
    text = "Follow the lane. Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit)."
    rows = [row(sc=wet, prompt=text, chosen=wp(6.5)), row(sc=wet, prompt=text, chosen=wp(7.5)),
            row(sc=wet, prompt="Follow the lane.", chosen=wp(7.5)),
            row(sc=wet, prompt="Reduce speed BECAUSE the road is wet.", chosen=wp(6.9))]  # older wording
    c = consistency_checks(rows)
    assert c["weather_no_speed_up"] == (2, 3, 2 / 3)
    assert c["weather_speed_reached"] == (1, 3, 1 / 3)


def test_repeated_prompt_spread_and_risk_order():
    """Prompt A: targets 3, 4, 6 (spread 3 > 2 m/s); prompt B: 3, 4.5 (1.5); C once -> 1 of 2 repeated."""
    rows = [row(prompt="A", chosen=wp(v)) for v in (3.0, 4.0, 6.0)] + [row(prompt="B", chosen=wp(v))
                                                                        for v in (3.0, 4.5)]
    rows.append(row(prompt="C", chosen_risk=0.5, rejected_risk=[0.4, 1.0]))
    c = consistency_checks(rows)
    assert c["repeated_prompt_spread"] == (1, 2, 0.5)
    assert c["chosen_below_rejected"] == (5, 6, 5 / 6)


def test_empty_and_informational_checks_and_round_trip():
    c = consistency_checks([])
    assert set(c) == set(CHECKS) and all(t == 0 and math.isnan(s) for _, t, s in c.values())
    assert target_met("stops_explained", math.nan) is None and target_met("benign_rejected", 0.3) is None
    assert target_met("repeated_prompt_spread", 0.01) and not target_met("repeated_prompt_spread", 0.03)
    c = consistency_checks([row(families=["over_timid_stop", "lane_departure"],
                                comps=[{}, {"route_deviation": 0.0}, {"off_road": 0.4}])])
    assert c["timid_top_rejected"] == (1, 1, 1.0) and c["benign_rejected"] == (1, 2, 0.5)
    back = checks_from_json(json.loads(json.dumps(checks_to_json(c))))
    assert back["benign_rejected"] == (1, 2, 0.5) and math.isnan(back["pedestrian_named"][2])
    text = format_checks(c)
    assert "timid_top_rejected" in text and "n/a" in text


def test_generate_summary_prints_the_checks():
    from data_gen.generation.generate import format_summary

    summary = {"samples": 1, "shard": [0, 1], "wall_seconds": 1.0, "samples_per_second": 1.0,
               "scene_type_share": {"normal": 1.0}, "scene_type_requested": {"normal": 1.0},
               "k_distribution": {"2": 1}, "short_of_k": 0, "short_of_k_share": 0.0, "discarded_candidates": 0,
               "replaced_scenes": 0, "dropped_samples": 0, "chosen_risk_mean": 0.0,
               "rejected_risk_mean_by_rank": [1.0, 2.0], "rejected_level_share": {}, "rejected_family_count": {},
               "label_checks": checks_to_json(consistency_checks([row(chosen=wp(0.3))]))}
    text = format_summary(summary)
    assert "label consistency (from the rows):" in text and re.search(r"stops_explained +0.0%  \(0/1\)", text)


def test_a_mixed_dataset_is_checked_on_its_csn_rows():
    from data_gen.generation.label_checks import label_check_rows

    rows = [{"id": i, "prompt_condition": c} for i, c in enumerate(["template", "csn", "flat", "csn"])]
    checked, note = label_check_rows(rows)
    assert [r["id"] for r in checked] == [1, 3] and note.startswith("the 2 csn rows of 4")
    for same in (rows[1::2], rows[:1], [{"id": 0}]):  # csn only, template only, no condition column (csn)
        assert label_check_rows(same) == (same, "every row")
