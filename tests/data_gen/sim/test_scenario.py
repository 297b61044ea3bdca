"""Scene sampling, classification, the scene JSON, and the scene-type mix."""

import json
import math

import numpy as np
import pytest

from data_gen.generation.batches import routes_of, scene_types_for
from data_gen.generation.generation_config import PAPER_SCENE_MIX, GenerateConfig
from data_gen.sim.scenario import classify, sample_scenes
from data_gen.sim.scene_batch import SCENE_TYPES, SceneBatch, make_scene
from data_gen.sim.towns import TOWNS, build_route, get_town

CASES = {
    "red_light": make_scene(ego_v=7.0, junction_m=25.0, command="left", light="red"),
    "pedestrian": make_scene(ego_v=7.0, actors=({"kind": "pedestrian", "x": 20.0, "y": -4.0, "yaw": np.pi / 2,
                                                 "v": 1.4},)),
    "braking": make_scene(ego_v=8.0, actors=({"kind": "vehicle", "x": 20.0, "y": 0.0, "v": 1.0},)),
    "turn": make_scene(ego_v=6.0, junction_m=15.0, command="right", light="green"),
    "junction": make_scene(ego_v=6.0, junction_m=15.0, command="straight"),
    "speed_adjust": make_scene(ego_v=11.0, speed_limit=8.33),
    "normal": make_scene(ego_v=8.0, actors=({"kind": "vehicle", "x": 30.0, "y": 3.5, "yaw": np.pi, "v": 8.0},
                                            {"kind": "pedestrian", "x": 10.0, "y": 7.0, "v": 1.2},
                                            {"kind": "vehicle", "x": 25.0, "y": 0.0, "v": 8.0})),
}


@pytest.mark.parametrize("expected", list(CASES))
def test_classify_hand_scenes(expected):
    assert SCENE_TYPES[int(classify(CASES[expected])[0])] == expected


def test_classification_priority_red_light_over_braking():
    scene = make_scene(ego_v=7.0, junction_m=25.0, command="straight", light="red",
                       actors=({"kind": "vehicle", "x": 20.0, "y": 0.0, "v": 0.0},))
    assert SCENE_TYPES[int(classify(scene)[0])] == "red_light"


def test_pedestrian_walking_away_is_not_a_crossing():
    scene = make_scene(ego_v=7.0, actors=({"kind": "pedestrian", "x": 20.0, "y": -4.0, "yaw": -np.pi / 2, "v": 1.4},))
    assert SCENE_TYPES[int(classify(scene)[0])] == "normal"


@pytest.mark.parametrize("town", sorted(TOWNS))
def test_sampled_scenes_mostly_match_their_type(town):
    """Every town can make every scene type; redraws are rare (< 15 %), on 120 scenes per type."""
    family = get_town(town)
    routes = [build_route(family, i) for i in range(8)]
    rng = np.random.default_rng(1)
    types = np.repeat(np.arange(len(SCENE_TYPES)), 120)
    scenes = sample_scenes(rng, types, family, routes, rng.integers(0, 8, len(types)))
    label = classify(scenes)
    for t in range(len(SCENE_TYPES)):
        assert np.mean(label[types == t] == t) > 0.85, SCENE_TYPES[t]


def test_scene_json_is_schema_1_and_finite():
    rng = np.random.default_rng(0)
    town = get_town("town01")
    types = np.arange(len(SCENE_TYPES)).repeat(5)
    scenes = sample_scenes(rng, types, town, list(routes_of("town01", 67)), rng.integers(0, 67, len(types)))
    for d in scenes.to_dicts():
        d = json.loads(json.dumps(d))
        assert d["schema"] == 1
        assert set(d) == {"schema", "ego", "command", "road", "signal", "weather", "actors"}
        assert d["command"] in ("follow", "straight", "left", "right", "change_left", "change_right")
        assert d["signal"]["state"] in ("none", "green", "yellow", "red")
        numbers = [d["ego"]["speed"], d["ego"]["speed_limit"], d["road"]["curvature"], *d["weather"].values()]
        for a in d["actors"]:
            assert a["kind"] in ("vehicle", "pedestrian", "bicycle", "static")
            assert -30.0 <= a["x"] <= 50.0 and abs(a["y"]) <= 15.0  # perception box
            numbers += [a["x"], a["y"], a["vx"], a["vy"]]
        assert all(math.isfinite(v) for v in numbers)


def test_fog_shrinks_what_is_perceived():
    actor = ({"kind": "vehicle", "x": 40.0, "y": 0.0, "v": 5.0},)
    clear, foggy = make_scene(ego_v=5.0, actors=actor), make_scene(ego_v=5.0, fog=90.0, actors=actor)
    assert len(clear.to_dicts()[0]["actors"]) == 1
    assert len(foggy.to_dicts()[0]["actors"]) == 0
    assert SceneBatch.concat([clear, foggy]).friction.tolist() == [1.0, 1.0]


def test_scene_type_shares_at_10k_match_the_mix():
    """The low-discrepancy assignment gets every share within 0.1 pp at 10k (bound asked: 1 pp)."""
    types = scene_types_for(np.arange(10_000), GenerateConfig().shares())
    got = np.bincount(types, minlength=len(SCENE_TYPES)) / 10_000
    for t, share in PAPER_SCENE_MIX.items():
        assert abs(got[SCENE_TYPES.index(t)] - share) < 0.001, t
    # any shard of it keeps the mix too
    shard = scene_types_for(np.arange(3, 10_000, 4), GenerateConfig().shares())
    got = np.bincount(shard, minlength=len(SCENE_TYPES)) / len(shard)
    assert max(abs(got[SCENE_TYPES.index(t)] - s) for t, s in PAPER_SCENE_MIX.items()) < 0.01


def test_routes_are_deterministic_and_hold_every_segment_kind():
    family = get_town("town03")
    a, b = build_route(family, 5), build_route(family, 5)
    assert np.array_equal(a.kind, b.kind) and np.array_equal(a.speed_limit, b.speed_limit)
    assert set(a.kind.tolist()) == {0, 1, 2, 3}
    line = a.centreline()
    steps = np.hypot(np.diff(line[:, 0]), np.diff(line[:, 1]))
    assert steps.max() < 1.0 + 1e-6  # one continuous centre line, no jumps between segments


def test_unknown_town_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown town family 'atlantis'"):
        get_town("atlantis")
