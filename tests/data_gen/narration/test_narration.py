"""Narration rules (DESIGN §7): connectives per conflict type, priority, relevance, number parity, noise."""

from __future__ import annotations

import copy
import json
import math
import random
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from data_gen.narration import (
    CONDITIONS,
    NoiseConfig,
    apply_noise,
    extract_facts,
    render,
    rerender_dataset,
    rerender_prompts,
)
from data_gen.narration import facts as facts_mod
from data_gen.narration.facts import turn_stretch
from data_gen.narration.template import NOTICES, PARAPHRASES
from data_gen.schema.scene import ACTOR_KINDS, COMMANDS, SceneError, load_scene
from data_gen.sim.conflict import path_frame, path_velocity

NUMBER = re.compile(r"\d+(?:\.\d+)?")
CONNECTIVES = re.compile(r"\b(BUT|YIELD|BEFORE|BECAUSE)\b", re.IGNORECASE)
VAGUE = re.compile(r"\b(near|nearby|far|close|fast|slow|soon|shortly|several|few)\b", re.IGNORECASE)
ZONE = re.compile(r"\b(ahead-left|ahead-right|ahead|behind|left|right)\b")


def base(command="straight", actors=(), **edits):
    """A calm scene: 25 km/h in a 30 km/h zone, junction in 15 m, no light, dry, daylight."""
    s = {
        "schema": 1,
        "ego": {"speed": 25 / 3.6, "yaw_rate": 0.0, "speed_limit": 30 / 3.6},
        "command": command,
        "road": {"junction_ahead_m": 15.0, "in_junction": False, "lanes_left_open": True,
                 "lanes_right_open": True, "curvature": 0.0},
        "signal": {"state": "none", "elapsed_s": None, "distance_m": None, "stop_sign": False},
        "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
        "actors": [dict(id=i, **a) for i, a in enumerate(actors)],
    }
    for path, value in edits.items():
        group, key = path.split(".")
        s[group][key] = value
    return s


def actor(kind="vehicle", x=10.0, y=0.0, vx=0.0, vy=0.0):
    return {"kind": kind, "x": x, "y": y, "vx": vx, "vy": vy}


def csn(scene):
    return render(scene, "csn").instruction


def sample_scene(rng: random.Random) -> dict:
    """A random valid scene covering every command, kind, light state and weather flag."""
    state = rng.choice(("red", "yellow", "green", "none"))
    stop = state == "none" and rng.random() < 0.3
    sig = state != "none" or stop
    actors = []
    for _ in range(rng.randint(0, 8)):
        kind = rng.choice(ACTOR_KINDS)
        v = 0.0 if kind == "static" else rng.choice((0.0, rng.uniform(0, 12)))
        h = rng.uniform(-math.pi, math.pi)
        actors.append(actor(kind, rng.uniform(-20, 55), rng.uniform(-17, 17), v * math.cos(h), v * math.sin(h)))
    s = base(rng.choice(COMMANDS), actors)
    s["ego"].update(speed=rng.uniform(0, 18), speed_limit=rng.choice((8.3, 13.9)))
    s["road"].update(junction_ahead_m=rng.choice((None, rng.uniform(0, 50))), in_junction=rng.random() < 0.1,
                     lanes_left_open=rng.random() < 0.5, lanes_right_open=rng.random() < 0.5,
                     curvature=rng.choice((0.0, rng.uniform(-0.05, 0.05))))
    s["signal"] = {"state": state, "elapsed_s": rng.uniform(0, 9) if sig else None,
                   "distance_m": rng.uniform(0, 45) if sig else None, "stop_sign": stop}
    s["weather"].update(wetness=rng.choice((0, 60)), fog_density=rng.choice((0, 50)),
                        sun_altitude_deg=rng.choice((30, -10)))
    ahead = rng.random()  # what the lane ahead does: not told, no change within the range, or a change
    if ahead < 0.6:
        change = None if ahead < 0.2 else rng.uniform(0, 50)
        s["road"].update(curvature_change_m=change,
                         next_curvature=None if change is None else rng.choice((0.0, rng.uniform(-0.2, 0.2))))
    return s


# --------------------------------------------------------------------------- #
# one connective per conflict type
# --------------------------------------------------------------------------- #
def test_blocking_gives_but():
    """A stopped vehicle 12 m ahead in the ego corridor blocks a straight intent."""
    ins = csn(base("straight", [actor("vehicle", 12.0, 0.5)]))
    assert ins == ("Go straight through the junction in 15 m BUT the stopped vehicle ahead at 12 m "
                   "blocks the path.")


def test_temporal_gives_yield_before():
    """Pedestrian at (8, -3) walking left at 1.4 m/s crosses the corridor (|y| <= 1.75) at t = 0.9 s.

    closing = ((v_ego - vx) x - vy y) / d = (6.944·8 + 1.4·3) / 8.544 = 7.01 m/s -> ttc = 8.544 / 7.01 = 1.2 s.
    """
    ins = csn(base("straight", [actor("pedestrian", 8.0, -3.0, 0.0, 1.4)]))
    assert ins == ("Go straight through the junction in 15 m, YIELD to the pedestrian crossing from the right, "
                   "ahead-right at 9 m (5 km/h, 1.2 s to conflict) BEFORE entering the junction.")


def test_explanatory_gives_because():
    ins = csn(base("follow", **{"weather.wetness": 80}))  # 25 km/h > 0.8 · 30 = 24 km/h
    assert ins == "Follow the lane. Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit)."
    ins = csn(base("follow", **{"ego.speed": 50 / 3.6}))
    assert ins == "Follow the lane. Reduce speed to 30 km/h BECAUSE the speed 50 km/h is above the limit 30 km/h."
    ins = csn(base("straight", [actor("vehicle", 1.0, 3.5, 7.0, 0.0)]))  # alongside, adjacent lane
    assert "BECAUSE the vehicle driving in the lane, left at 4 m (25 km/h) is beside the path" in ins
    assert "BUT" not in ins and "YIELD" not in ins


def test_signals():
    red = csn(base("straight", **{"signal.state": "red", "signal.distance_m": 18.0, "signal.elapsed_s": 3.2}))
    assert red == "Go straight through the junction in 15 m BUT the red light at 18 m requires a stop."
    yellow = csn(base("straight", **{"signal.state": "yellow", "signal.distance_m": 18.0, "signal.elapsed_s": 1.0}))
    assert yellow.endswith("Prepare to stop BECAUSE the light at 18 m is yellow for 1.0 s.")
    text = render(base("straight", **{"signal.state": "red", "signal.distance_m": 18.0,
                                      "signal.elapsed_s": 3.2}), "csn").text
    assert "[SIGNAL] red light at 18 m, red for 3.2 s." in text
    closed = csn(base("change_left", **{"road.lanes_left_open": False}))
    assert closed == "Change to the left lane BUT the left lane is closed."


def test_design_example_right_turn():
    """DESIGN §7: right turn, cyclist crossing from the left at 9 m, wet road."""
    s = base("right", [actor("bicycle", 8.0, 4.0, 0.0, -4.0)], **{"weather.wetness": 70})
    ins = csn(s)
    assert ins.startswith("Turn right at the junction in 15 m, YIELD to the cyclist crossing from the left")
    assert "at 9 m" in ins
    assert ins.endswith("BEFORE turning. Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit).")


# --------------------------------------------------------------------------- #
# priority, ranking, relevance
# --------------------------------------------------------------------------- #
def test_priority_blocking_then_temporal_then_explanatory():
    s = base("straight", [actor("pedestrian", 6.0, -4.0, 0.0, 1.5),  # temporal, nearer
                          actor("static", 20.0, 0.0)],  # blocking, farther
             **{"weather.fog_density": 60})
    ins = csn(s)
    assert ins.index("BUT the obstacle ahead at 20 m") < ins.index("YIELD to the pedestrian") < ins.index("BECAUSE")
    assert ins.startswith("Go straight through the junction in 15 m BUT")
    assert extract_facts(s).blocking[0][1].kind == "static"


def test_urgency_ranks_by_time_to_conflict():
    """Cyclist at 20 m closing fast (ttc ~1.1 s) outranks a pedestrian at 7 m closing slowly (ttc ~1.0 s?).

    Ego stopped (v = 0) so closing comes only from the actors: pedestrian (7, -3), vy = 0.6 ->
    closing = 0.6·3 / 7.62 = 0.24 m/s, ttc = 32 s (not stated, > 20 s); cyclist (20, 2) oncoming vx = -8 ->
    closing = 8·20 / 20.1 = 7.96 m/s, ttc = 2.5 s. The cyclist is yielded to first although farther.
    """
    s = base("left", [actor("pedestrian", 7.0, -3.0, 0.0, 0.6), actor("bicycle", 20.0, 2.0, -8.0, 0.0)],
             **{"ego.speed": 0.0})
    ins = csn(s)
    assert ins.index("cyclist") < ins.index("pedestrian")
    assert "(29 km/h, 2.5 s to conflict)" in ins
    assert "pedestrian crossing from the right, ahead-right at 8 m (2 km/h)" in ins  # no ttc > 20 s


def test_blocking_ranked_by_distance():
    s = base("follow", [actor("static", 30.0, 0.0), actor("vehicle", 8.0, 0.3)])
    ins = csn(s)
    assert ins.index("stopped vehicle ahead at 8 m") < ins.index("obstacle ahead at 30 m")


def test_actor_behind_not_linked_during_left_turn():
    """A faster car 8 m behind would 'enter' the ahead zone in 3 s, but behind actors are never linked."""
    s = base("left", [actor("vehicle", -8.0, 0.0, 9.0, 0.0)])
    assert csn(s) == "Turn left at the junction in 15 m."
    assert NUMBER.findall(render(s, "flat").text) == ["25", "30", "15"]


def test_relevance_filter_follows_the_turn_side():
    """A stopped car at (12, -5) is in ahead-right: blocks a right turn, is not linked to a left turn."""
    parked = [actor("vehicle", 12.0, -5.0)]
    assert "BUT the stopped vehicle ahead-right at 13 m blocks the path" in csn(base("right", parked))
    assert csn(base("left", parked)) == "Turn left at the junction in 15 m."
    assert csn(base("straight", parked)) == "Go straight through the junction in 15 m."
    mirrored = [actor("vehicle", 12.0, 5.0)]
    assert "ahead-left at 13 m blocks" in csn(base("left", mirrored))
    assert csn(base("right", mirrored)) == "Turn right at the junction in 15 m."


def test_turn_stretch_hand_computed():
    """x_min = max(2.5, j - 5), x_max = min(50, j + radius + 3.5 / 2): left reach 12.25 m, right 8.25 m."""
    assert turn_stretch("right", 15.0, False) == (10.0, 23.25)
    assert turn_stretch("left", 15.0, False) == (10.0, 27.25)
    assert turn_stretch("left", 44.0, False) == (39.0, 50.0)  # clipped to the perception range
    assert turn_stretch("right", 3.0, False) == (2.5, 11.25)  # never starts alongside the ego
    assert turn_stretch("right", 30.0, True) == (2.5, 8.25)  # inside the junction: j = 0
    assert turn_stretch("left", None, False) == (45.0, 50.0)  # no junction reported: assumed at 50 m
    x0, x1 = turn_stretch("right", 60.0, False)
    assert x0 > x1  # a junction beyond the range leaves no side stretch


def test_turn_geometry_mirrors_the_road_model():
    from data_gen.sim import road

    assert facts_mod.LANE_WIDTH_M == road.LANE_WIDTH
    assert facts_mod.LEFT_TURN_RADIUS_M == road.LEFT_TURN_RADIUS
    assert facts_mod.RIGHT_TURN_RADIUS_M == road.RIGHT_TURN_RADIUS


def test_turn_side_zone_is_limited_to_the_junction_stretch():
    """Right turn, junction in 15 m: ahead-right conflicts only for 10 <= x <= 23.25 m."""
    def right(x, y=-5.0, **edits):
        return csn(base("right", [actor("vehicle", x, y)], **edits))

    assert right(23.0) == "Turn right at the junction in 15 m BUT the stopped vehicle ahead-right at 24 m blocks the path."
    assert right(24.0) == right(30.0) == "Turn right at the junction in 15 m."
    # the reported case: a car parked 49 m away, far beyond a 20 m junction, no longer blocks the turn
    assert right(48.7, **{"road.junction_ahead_m": 20.0}) == "Turn right at the junction in 20 m."
    # before the stretch and near (d = 9.4 m < 10 m): explanatory, as any near side actor
    assert right(8.0) == ("Turn right at the junction in 15 m. Keep the lateral gap BECAUSE the stopped vehicle "
                          "ahead-right at 9 m is beside the path.")
    # the left turn reaches farther (radius 10.5 m): x <= 27.25 m
    assert "ahead-left at 27 m blocks" in csn(base("left", [actor("static", 26.5, 5.0)]))
    assert csn(base("left", [actor("static", 28.0, 5.0)])) == "Turn left at the junction in 15 m."
    # the straight approach (ahead) keeps the full range
    assert "BUT the stopped vehicle ahead at 40 m blocks the path" in csn(base("right", [actor("vehicle", 40.0)]))


def test_turn_stretch_without_junction_and_inside_one():
    """Null junction: the stretch is (45, 50] m; inside a junction: (2.5, 8.25] m for a right turn."""
    parked, edge = [actor("vehicle", 12.0, -5.0)], [actor("vehicle", 47.0, -5.0)]
    assert csn(base("right", parked, **{"road.junction_ahead_m": None})) == "Turn right at the next junction."
    assert "ahead-right at 47 m blocks" in csn(base("right", edge, **{"road.junction_ahead_m": None}))
    inside = {"road.in_junction": True, "road.junction_ahead_m": 0.0}
    # a scene that does not say what the lane ahead does (no road.curvature_change_m): the plain turn intent
    assert csn(base("right", parked, **inside)) == "Turn right through the junction."
    assert "ahead-right at 7 m blocks" in csn(base("right", [actor("vehicle", 6.0, -4.0)], **inside))


def test_actor_moving_into_the_turn_stretch_is_temporal():
    """Car at (30, -4), out of the stretch [10, 23.25], moving at vx = -5 m/s: x = 23.25 at t = 1.35 s < 3 s.

    Ego stopped: closing = 5·30 / 30.27 = 4.96 m/s, ttc = 30.27 / 4.96 = 6.1 s. At vx = -1 m/s it needs 6.75 s
    and is not linked.
    """
    s = base("right", [actor("vehicle", 30.0, -4.0, -5.0, 0.0)], **{"ego.speed": 0.0})
    assert csn(s) == ("Turn right at the junction in 15 m, YIELD to the vehicle oncoming, ahead-right at 30 m "
                      "(18 km/h, 6.1 s to conflict) BEFORE turning.")
    slow = base("right", [actor("vehicle", 30.0, -4.0, -1.0, 0.0)], **{"ego.speed": 0.0})
    assert csn(slow) == "Turn right at the junction in 15 m."


def test_lead_pulling_away_is_explanatory_not_blocking():
    """Ego 25 km/h; lead at 20 m doing 35 km/h opens the gap (closing = -2.78 m/s, no time to conflict)."""
    faster = base("straight", [actor("vehicle", 20.0, 0.0, 35 / 3.6)])
    assert csn(faster) == ("Go straight through the junction in 15 m. Keep the gap BECAUSE the vehicle driving "
                           "in the lane, ahead at 20 m (35 km/h) is pulling away.")
    f = extract_facts(faster)
    assert f.blocking == [] and f.temporal == [] and f.explanatory[0][0] == "lead"
    same = base("follow", [actor("vehicle", 20.0, 0.0, 25 / 3.6)])
    assert csn(same) == ("Follow the lane. Keep the gap BECAUSE the vehicle driving in the lane, ahead at 20 m "
                         "(25 km/h) holds its distance.")
    # other context keeps its action first; the lead joins the reasons
    wet = base("follow", [actor("bicycle", 15.0, 0.3, 30 / 3.6)], **{"weather.wetness": 70})
    assert csn(wet) == ("Follow the lane. Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit) and "
                        "the cyclist moving ahead, ahead at 15 m (30 km/h) is pulling away.")


def test_slower_or_stopped_lead_still_blocks():
    """Lead at 20 m doing 15 km/h, ego 25 km/h: closing = 10 / 3.6 = 2.78 m/s, ttc = 20 / 2.78 = 7.2 s."""
    slower = base("follow", [actor("vehicle", 20.0, 0.0, 15 / 3.6)])
    assert csn(slower) == ("Follow the lane BUT the vehicle driving in the lane, ahead at 20 m (15 km/h, 7.2 s to "
                           "conflict) is in the path.")
    stopped = base("follow", [actor("vehicle", 20.0, 0.0, 0.2)])  # below STATIONARY_SPEED
    assert csn(stopped) == "Follow the lane BUT the stopped vehicle ahead at 20 m blocks the path."


def test_only_the_nearest_lead_is_stated_and_flat_template_agree():
    s = base("follow", [actor("vehicle", 35.0, 0.0, 14.0), actor("vehicle", 18.0, 0.5, 12.0)])
    ins = csn(s)
    assert "ahead at 18 m (43 km/h) is pulling away" in ins and "35 m" not in ins
    flat = render(s, "flat").text
    assert "vehicle driving in the lane ahead 18 m 43 km/h;" in flat and "35 m" not in flat
    assert render(s, "template").notice == "Vehicle ahead."


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_linked_actors_respect_turn_stretch_and_lead_rule(seed):
    """Property: a stopped actor in a turn's side zone blocks only inside the turn stretch; a moving actor
    blocks only when the ego closes on it; a stated lead is in the corridor with no time to conflict.
    Positions and velocities are measured in the lane frame (``conflict.path_frame``: the road's curve)."""
    s = sample_scene(random.Random(seed))
    f = extract_facts(s)
    by_id = {a["id"]: a for a in s["actors"]}
    rd, v = s["road"], s["ego"]["speed"]
    k = rd["curvature"]
    side = {"left": "ahead-left", "right": "ahead-right"}.get(s["command"])
    for item in f.blocking:
        if item[0] != "actor":
            continue
        fa, a = item[1], by_id[item[1].id]
        x, y = path_frame(a["x"], a["y"], k)
        vx, vy = path_velocity(a["vx"], a["vy"], x, k)
        if fa.zone == side:
            x0, x1 = turn_stretch(s["command"], rd["junction_ahead_m"], rd["in_junction"])
            assert x0 <= x <= x1
        if fa.moving:
            closing = ((v - vx) * x - vy * y) / math.hypot(x, y)
            assert fa.zone == "ahead" and closing > facts_mod.CLOSING_EPS
    leads = [e for e in f.explanatory if e[0] == "lead"]
    assert len(leads) <= facts_mod.MAX_LEAD
    assert all(e[1].zone == "ahead" and e[1].ttc is None for e in leads)


def test_far_side_pedestrian_walking_towards_path_counts():
    """Pedestrian at (15, -6) on the far right: walking left at 1.5 m/s it reaches |y| = 1.75 at t = 2.8 s
    (inside the 3 s horizon); walking right, or too slowly (0.6 m/s -> 7 s), it is not linked."""
    towards = base("straight", [actor("pedestrian", 15.0, -6.0, 0.0, 1.5)])
    away = base("straight", [actor("pedestrian", 15.0, -6.0, 0.0, -1.5)])
    slow = base("straight", [actor("pedestrian", 15.0, -6.0, 0.0, 0.6)])
    assert "YIELD to the pedestrian crossing from the right, ahead-right at 16 m" in csn(towards)
    assert csn(away) == csn(slow) == "Go straight through the junction in 15 m."


def test_fast_crosser_cannot_jump_over_the_path():
    """A car at (20, -10) with vy = 20 m/s is inside |y| <= 1.75 only for t in [0.41, 0.59] s."""
    ins = csn(base("straight", [actor("vehicle", 20.0, -10.0, 0.0, 20.0)]))
    assert "YIELD to the vehicle crossing from the right" in ins


def test_out_of_perception_range_ignored():
    s = base("straight", [actor("static", 51.0, 0.0), actor("vehicle", 20.0, 15.5, 0.0, -5.0)])
    assert csn(s) == "Go straight through the junction in 15 m."


def test_no_vague_qualifiers_and_all_quantities_have_units():
    rng = random.Random(5)
    for _ in range(300):
        text = render(sample_scene(rng), "csn").text
        assert not VAGUE.search(text), text
        for m in re.finditer(r"(?<![\d.])\d+(?:\.\d+)?(?![\d.])(?! (m\b|km/h|s\b|%))", text):
            raise AssertionError(f"number without unit {m.group()!r} in {text}")


# --------------------------------------------------------------------------- #
# flat vs csn, template, shape of the text
# --------------------------------------------------------------------------- #
@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_flat_states_the_same_numbers_and_zones_as_csn(seed):
    s = sample_scene(random.Random(seed))
    flat, full = render(s, "flat").text, render(s, "csn").text
    assert set(NUMBER.findall(flat)) == set(NUMBER.findall(full))
    assert set(ZONE.findall(flat)) <= set(ZONE.findall(full))
    assert not CONNECTIVES.search(flat)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_template_has_no_digits_and_at_most_one_notice(seed):
    s = sample_scene(random.Random(seed))
    n = render(s, "template")
    assert not re.search(r"\d", n.text)
    assert n.notice in ("", *NOTICES.values())
    assert n.instruction in PARAPHRASES[s["command"]]


def test_template_paraphrases_seeded_or_fixed_by_scene():
    assert all(len(v) >= 4 for v in PARAPHRASES.values()) and set(PARAPHRASES) == set(COMMANDS)
    s = base("left")
    assert render(s, "template").text == render(copy.deepcopy(s), "template").text
    assert render(s, "template", seed=3).text == render(s, "template", seed=3).text
    assert len({render(s, "template", seed=k).instruction for k in range(40)}) >= 4
    by_id = {render(dict(s, id=f"scene-{k}"), "template").instruction for k in range(40)}
    assert len(by_id) >= 4
    assert render(base("left", [actor("pedestrian", 6.0, 0.0)]), "template").notice == "Pedestrians ahead."
    assert render(s, "template").notice == ""


@pytest.mark.parametrize("condition", CONDITIONS)
def test_text_ends_with_instruction(condition):
    s = base("right", [actor("bicycle", 8.0, 4.0, 0.0, -4.0)], **{"weather.wetness": 70})
    n = render(s, condition)
    assert n.condition == condition
    assert n.text.endswith(n.instruction) and n.text == f"{n.notice} {n.instruction}".strip()
    if condition == "csn":
        assert re.match(r"\[EGO\] .* \[ROAD\] .* \[SIGNAL\] .*", n.notice)


def test_render_accepts_loaded_scene_and_rejects_bad_input():
    s = base("left", [actor("vehicle", 12.0, 0.0)])
    assert render(load_scene(s), "csn") == render(s, "csn")
    with pytest.raises(ValueError, match="unknown narration condition 'fancy'"):
        render(s, "fancy")
    bad = copy.deepcopy(s)
    bad["actors"][0]["x"] = math.nan
    with pytest.raises(SceneError, match=r"scene\.actors\[0\]\.x: not a finite number"):
        render(bad, "csn")


# --------------------------------------------------------------------------- #
# perception noise
# --------------------------------------------------------------------------- #
NOISY = NoiseConfig(distance_sigma_m=2.0, speed_noise_pct=20.0, miss_rate=0.3, seed=11)


def test_noise_is_deterministic_under_a_seed_and_varies_with_it():
    s = sample_scene(random.Random(1))
    s["actors"] = [dict(actor("vehicle", 5.0 + 3 * i, -4.0 + i, 1.0, 2.0), id=i) for i in range(8)]
    before = copy.deepcopy(s)
    a, b = apply_noise(s, NOISY, key="row-1"), apply_noise(s, NOISY, key="row-1")
    assert a == b and s == before  # deterministic, input untouched
    assert apply_noise(s, NoiseConfig(2.0, 20.0, 0.3, seed=12), key="row-1") != a
    assert apply_noise(s, NOISY, key="row-2") != a
    assert render(s, "csn", noise=NOISY, seed=4) == render(s, "csn", noise=NOISY, seed=4)


def test_zero_noise_is_identity():
    rng = random.Random(2)
    for _ in range(50):
        s = sample_scene(rng)
        assert apply_noise(s, NoiseConfig(seed=9), key=3) == s
        for c in CONDITIONS:
            assert render(s, c, noise=NoiseConfig(seed=9), seed=1) == render(s, c, seed=1)


def test_noise_components():
    """σ moves actors along their bearing; speed factor within 1 ± p; q = 1 misses everyone."""
    s = base("straight", [actor("vehicle", 12.0, 5.0, 3.0, -4.0)] * 20)
    moved = apply_noise(s, NoiseConfig(distance_sigma_m=3.0, seed=1))["actors"]
    assert all(math.isclose(a["y"] * 12.0, a["x"] * 5.0, abs_tol=1e-9) for a in moved)  # same bearing
    assert all(a["vx"] == 3.0 and a["vy"] == -4.0 for a in moved)
    assert len({round(a["x"], 6) for a in moved}) > 10
    sped = apply_noise(s, NoiseConfig(speed_noise_pct=10.0, seed=1))["actors"]
    factors = [math.hypot(a["vx"], a["vy"]) / 5.0 for a in sped]
    assert all(0.9 - 1e-12 <= f <= 1.1 + 1e-12 for f in factors) and max(factors) - min(factors) > 0.05
    assert all(a["x"] == 12.0 for a in sped)
    assert apply_noise(s, NoiseConfig(miss_rate=1.0, seed=1))["actors"] == []
    kept = apply_noise(base("straight", [actor()] * 2000), NoiseConfig(miss_rate=0.25, seed=1))["actors"]
    assert 1400 < len(kept) < 1600  # 1500 ± 5 σ (σ = sqrt(2000·0.25·0.75) = 19)
    with pytest.raises(ValueError, match="miss_rate must be in"):
        apply_noise(s, NoiseConfig(miss_rate=1.5))


# --------------------------------------------------------------------------- #
# dataset hook and CLI
# --------------------------------------------------------------------------- #
def _dataset(n=4):
    from datasets import Dataset

    rng = random.Random(3)
    scenes = [sample_scene(rng) for _ in range(n)]
    return Dataset.from_dict({"id": [f"t-{i}" for i in range(n)], "scene": [json.dumps(s) for s in scenes],
                              "prompt": ["old"] * n, "chosen": ["c"] * n})


def test_rerender_dataset_replaces_prompt_only():
    ds = _dataset()
    new = rerender_dataset(ds, "flat")
    assert new.column_names == ds.column_names
    assert ds["prompt"] == ["old"] * 4
    assert new["prompt"] == [render(json.loads(s), "flat", seed=i).text for s, i in zip(ds["scene"], ds["id"])]
    assert new["chosen"] == ds["chosen"] and new["scene"] == ds["scene"]
    noisy = rerender_dataset(ds, "csn", NOISY)
    assert noisy["prompt"] == rerender_dataset(ds, "csn", NOISY)["prompt"]


def test_rerender_errors_name_the_row():
    bad = json.loads(_dataset(1)["scene"][0])
    del bad["ego"]["speed"]
    with pytest.raises(SceneError, match=r"row 1 \(id 'b'\): scene\.ego\.speed: missing field"):
        rerender_prompts([json.dumps(base()), json.dumps(bad)], "csn", ids=["a", "b"])
    with pytest.raises(SceneError, match="row 0: scene column is not valid JSON"):
        rerender_prompts(["{nope"], "csn")
    from datasets import Dataset

    with pytest.raises(ValueError, match="no 'scene' column"):
        rerender_dataset(Dataset.from_dict({"prompt": ["x"]}), "csn")


def test_cli_prints_one_rendering(tmp_path, capsys):
    from pldpo.cli import main

    p = tmp_path / "scene.json"
    p.write_text(json.dumps(base("right", [actor("bicycle", 8.0, 4.0, 0.0, -4.0)])))
    assert main(["narrate", str(p), "--condition", "csn"]) == 0
    assert capsys.readouterr().out.strip() == render(json.loads(p.read_text()), "csn", seed=0).text
    assert main(["narrate", str(p), "--condition", "flat", "--noise-sigma", "1", "--miss-rate", "0.5"]) == 0
    assert "command turn right." in capsys.readouterr().out
    p.write_text(json.dumps({"schema": 2}))
    assert main(["narrate", str(p)]) == 2
    assert "unknown scene schema version 2" in capsys.readouterr().err


def test_cli_rerenders_a_dataset_atomically(tmp_path, capsys):
    from datasets import load_from_disk

    from pldpo.cli import main

    src, out = tmp_path / "data", tmp_path / "data_csn"
    _dataset().save_to_disk(str(src))
    (src / "summary.json").write_text('{"rows": 4}')
    assert main(["narrate", "--data", str(src), "--condition", "csn", "--out", str(out), "--noise-sigma", "0.5",
                 "--seed", "2"]) == 0
    new, old = load_from_disk(str(out)), load_from_disk(str(src))
    assert old["prompt"] == ["old"] * 4
    noise = NoiseConfig(distance_sigma_m=0.5, seed=2)
    assert new["prompt"] == [render(json.loads(s), "csn", noise=noise, seed=i).text
                             for s, i in zip(old["scene"], old["id"])]
    assert json.loads((out / "narration.json").read_text())["condition"] == "csn"
    assert (out / "summary.json").read_text() == '{"rows": 4}'
    capsys.readouterr()
    assert main(["narrate", "--data", str(src), "--out", str(src)]) == 2
    assert "must not be --data" in capsys.readouterr().err
    assert main(["narrate", "--data", str(src), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["narrate", "--data", str(src), "--out", str(out), "--condition", "flat", "--overwrite"]) == 0
    assert load_from_disk(str(out))["prompt"][0].endswith(".") and "command" in load_from_disk(str(out))["prompt"][0]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


# --------------------------------------------------------------------------- #
# one notion of conflict with the expert (data_gen.sim.conflict): curves, horizon, left turns, weather
# --------------------------------------------------------------------------- #
def _on_curve(k, s, lat):
    """Ego-frame point s [m] along a k [1/m] arc, lat [m] to its left (the simulator's placement)."""
    th = k * s
    return (math.sin(th) / k - lat * math.sin(th), (1 - math.cos(th)) / k + lat * math.cos(th), th)


def test_obstacle_in_the_lane_on_a_curve_is_narrated():
    """k = 0.01: an obstacle 30 m along the lane lies at (29.55, 4.47), ahead-left in the ego frame, but in the
    lane (lat = 0): it blocks. d = hypot(29.55, 4.47) = 29.9 -> "30 m"."""
    x, y, _ = _on_curve(0.01, 30.0, 0.0)
    s = base("follow", [actor("static", x, y)], **{"road.curvature": 0.01, "road.junction_ahead_m": None})
    assert csn(s) == "Follow the lane BUT the obstacle ahead at 30 m blocks the path."
    assert "obstacle ahead 30 m" in render(s, "flat").text
    right = base("follow", [actor("static", *_on_curve(-0.02, 25.0, 0.0)[:2])],
                 **{"road.curvature": -0.02, "road.junction_ahead_m": None})
    assert "BUT the obstacle ahead at 25 m blocks the path" in csn(right)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_every_obstacle_in_the_lane_of_a_curve_blocks(seed):
    """Property: on any curve (radius 25 m to 200 m, either side), a static obstacle or stopped car anywhere in
    the ego lane (|lat| < 1.5 m, 3 to 45 m along it) inside the perception box blocks the lane-following
    intent, and no oncoming car that follows the curve in the opposite lane is told as crossing."""
    rng = random.Random(seed)
    k = rng.choice((-1, 1)) * rng.uniform(0.005, 0.04)
    along, lat = rng.uniform(3.0, 45.0), rng.uniform(-1.5, 1.5)
    x, y, th = _on_curve(k, along, lat)
    if not (x <= 50.0 and abs(y) <= 15.0):
        return
    kind = rng.choice(("static", "vehicle"))
    s = base("follow", [actor(kind, x, y)], **{"road.curvature": k, "road.junction_ahead_m": None})
    noun = "obstacle" if kind == "static" else "stopped vehicle"
    assert f"BUT the {noun} ahead at" in csn(s), csn(s)
    ox, oy, oth = _on_curve(k, along, 3.5)
    v = rng.uniform(2.0, 12.0)
    car = actor("vehicle", ox, oy, -v * math.cos(oth), -v * math.sin(oth))
    if ox <= 50.0 and abs(oy) <= 15.0:
        assert "crossing" not in csn(base("follow", [car], **{"road.curvature": k, "road.junction_ahead_m": None}))


def test_oncoming_car_on_a_curve_is_not_crossing():
    """k = 0.01: a car in the opposite lane (lat = 3.5 m) at s = 30 m heading 0.3 + pi at 8 m/s has
    (vx, vy) = (-7.64, -2.36) in the ego frame, which a straight frame reads as crossing from the left;
    in the lane frame its lateral speed is 0: no conflict, not stated."""
    x, y, th = _on_curve(0.01, 30.0, 3.5)
    car = actor("vehicle", x, y, -8 * math.cos(th), -8 * math.sin(th))
    s = base("follow", [car], **{"road.curvature": 0.01, "road.junction_ahead_m": None})
    assert csn(s) == "Follow the lane."
    assert "crossing" not in render(s, "flat").text


def test_horizon_is_six_seconds():
    """Pedestrian at (15, -6) walking left at 0.8 m/s reaches |y| = 1.75 at 4.25 / 0.8 = 5.3 s <= 6 s: linked;
    at 0.6 m/s it needs 7.1 s: not linked."""
    assert facts_mod.CONFLICT_HORIZON_S == 6.0
    assert "YIELD to the pedestrian crossing from the right" in csn(
        base("straight", [actor("pedestrian", 15.0, -6.0, 0.0, 0.8)]))
    assert csn(base("straight", [actor("pedestrian", 15.0, -6.0, 0.0, 0.6)])) == \
        "Go straight through the junction in 15 m."


def test_left_turn_yield_names_the_oncoming_car():
    """Junction in 15 m: an oncoming car at (40, 3.5) doing 8 m/s reaches the box's far side (29 m) in
    (40 - 29) / 8 = 1.4 s < 5 s, so the expert waits for it and the text names it. Closing speed
    ((6.94 + 8)·40) / 40.15 = 14.89 m/s -> 2.7 s to conflict.

    A slow oncoming cyclist at (33.5, 3.5) doing 1 m/s: the expert's gap rule (33.5 - 29) / 1 = 4.5 s < 5 s
    yields although its own motion only reaches the turn stretch (27.25 m) after 6.25 s > 6 s."""
    s = base("left", [actor("vehicle", 40.0, 3.5, -8.0, 0.0)])
    assert csn(s) == ("Turn left at the junction in 15 m, YIELD to the vehicle oncoming, ahead-left at 40 m "
                      "(29 km/h, 2.7 s to conflict) BEFORE turning.")
    slow = base("left", [actor("bicycle", 33.5, 3.5, -1.0, 0.0)])
    assert "YIELD to the cyclist oncoming, ahead-left at 34 m" in csn(slow)
    assert csn(base("right", [actor("bicycle", 33.5, 3.5, -1.0, 0.0)])) == "Turn right at the junction in 15 m."


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_every_oncoming_car_a_left_turn_waits_for_is_named(seed):
    """Property: left turn before a junction, one oncoming car or cyclist: whenever the expert's gap rule
    (conflict.oncoming_yield) holds, the csn instruction yields to it."""
    from data_gen.sim.conflict import oncoming_yield

    rng = random.Random(seed)
    kind = rng.choice(("vehicle", "bicycle"))
    x, y, v = rng.uniform(3, 50), rng.uniform(2, 12), rng.uniform(0.6, 14)
    j = rng.uniform(3, 40)
    s = base("left", [actor(kind, x, y, -v, 0.0)], **{"road.junction_ahead_m": j, "ego.speed": rng.uniform(0, 12)})
    if oncoming_yield(kind, x, -v, 0.0, j, False):
        noun = "vehicle" if kind == "vehicle" else "cyclist"
        assert f"YIELD to the {noun} oncoming" in csn(s)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_weather_slow_down_only_where_the_factor_applies(seed):
    """Property: the instruction gives a weather reason exactly when a condition holds and the ego is faster
    than round(factor × limit) km/h, and then it names that speed; the [ROAD] part states the conditions."""
    from data_gen.sim.conflict import weather_conditions, weather_speed_factor

    s = sample_scene(random.Random(seed))
    n = render(s, "csn")
    conds = weather_conditions(s["weather"])
    factor = weather_speed_factor(conds)
    target = round(factor * s["ego"]["speed_limit"] * 3.6)
    applies = bool(conds) and round(s["ego"]["speed"] * 3.6) > target
    assert ("% of the limit" in n.instruction) == applies, n.text
    weather_words = ("the road is wet", "fog limits visibility", "it is night")
    assert any(w in n.instruction for w in weather_words) == applies
    if applies:
        assert f"{100 * factor:.0f} % of the limit" in n.instruction
        assert f"{target} km/h" in n.instruction
        assert f"weather speed {target} km/h" in render(s, "flat").text
    for c, word in (("wet", "wet road"), ("fog", "fog"), ("night", "night")):
        assert (word in n.notice) == (c in conds)


def test_weather_speed_hand_computed():
    """Limit 30 km/h. Wet: 0.8 × 30 = 24 km/h; wet + fog: 0.7 × 30 = 21 km/h. At 25 km/h both apply; at
    20 km/h neither does, and the wet road stays in [ROAD] only."""
    wet = base("follow", **{"weather.wetness": 80})
    assert csn(wet).endswith("Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit).")
    both = base("follow", **{"weather.wetness": 80, "weather.fog_density": 50})
    assert csn(both) == ("Follow the lane. Reduce speed to 21 km/h BECAUSE the road is wet and fog limits "
                         "visibility (70 % of the limit).")
    slow = base("follow", **{"weather.wetness": 80, "ego.speed": 20 / 3.6})
    assert csn(slow) == "Follow the lane."
    assert "wet road" in render(slow, "csn").notice
    over = base("follow", **{"weather.wetness": 80, "ego.speed": 50 / 3.6})
    assert csn(over) == ("Follow the lane. Reduce speed to 24 km/h BECAUSE the speed 50 km/h is above the limit "
                         "30 km/h and the road is wet (80 % of the limit).")
    yellow = base("straight", **{"weather.wetness": 80, "signal.state": "yellow", "signal.distance_m": 18.0,
                                 "signal.elapsed_s": 1.0})
    assert csn(yellow).endswith("Prepare to stop BECAUSE the light at 18 m is yellow for 1.0 s and the road is wet "
                                "(80 % of the limit: 24 km/h).")
    assert render(wet, "template").notice == "The road is slippery."
