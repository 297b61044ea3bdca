"""Labels a model can learn from its prompt (#13): one observation, one conflict notion, a
weather-aware and comfortable expert, risk that scores each scene type's mistake."""

import numpy as np

from data_gen.generation.batches import draw_matching_scenes, generate_batch, scene_types_for
from data_gen.generation.generation_config import GenerateConfig, RiskWeights, SimulationConfig
from data_gen.generation.perturbations import IGNORE_HAZARD, OVER_SPEED, draw_modifiers
from data_gen.generation.risk import components, severity
from data_gen.generation.rollout import rollout
from data_gen.narration.facts import extract_facts
from data_gen.schema.actions import round_action
from data_gen.sim.conflict import weather_speed_factor
from data_gen.sim.expert import COMFORT_DECEL, expert_modifiers, plan
from data_gen.sim.scene_batch import NONE, SceneBatch, make_scene
from data_gen.sim.simulator import initial_state


def _expert(scene: SceneBatch) -> np.ndarray:
    return plan(scene, initial_state(scene, 1), expert_modifiers((len(scene), 1)))


def _car(x, y=0.0, v=0.0, yaw=0.0):
    return {"kind": "vehicle", "x": x, "y": y, "v": v, "yaw": yaw}


def test_an_unperceived_actor_does_not_change_the_expert_action():
    """A stopped car 55 m ahead (range 50 m) or 35 m ahead in thick fog (range 25 m) is not in the
    scene JSON, so the expert does not brake for it; the same car at 35 m on a clear day is."""
    empty = _expert(make_scene(ego_v=8.0))
    far = make_scene(ego_v=8.0, actors=(_car(55.0),))
    assert far.perceived.sum() == 0
    assert np.array_equal(_expert(far), empty)
    foggy = make_scene(ego_v=8.0, fog=100.0, actors=(_car(35.0),))
    assert foggy.perceived.sum() == 0
    assert np.array_equal(_expert(foggy), _expert(make_scene(ego_v=8.0, fog=100.0)))
    clear = make_scene(ego_v=8.0, actors=(_car(35.0),))
    assert clear.perceived.sum() == 1
    assert _expert(clear)[0, 0, -1] < empty[0, 0, -1] - 1.0


def _mentioned_ids(scene: dict) -> set[int]:
    f = extract_facts(scene)
    ids = set()
    for item in list(f.blocking) + list(f.temporal) + list(f.explanatory):
        for part in item[1:]:
            if hasattr(part, "id"):
                ids.add(int(part.id))
    return ids


def test_removing_actors_the_narration_does_not_mention_keeps_the_chosen_action():
    """At real branch points, the expert action with only the narrated actors equals the one with
    every actor (<= 1 % of rows may differ, at the print precision of the action text)."""
    cfg = GenerateConfig(num_samples=512, batch_size=512)
    rng = np.random.default_rng(3)
    types = scene_types_for(np.arange(512), cfg.shares())
    br, _, _ = draw_matching_scenes(rng, types, cfg, rng.integers(0, cfg.num_routes, 512))
    full = round_action(plan(br.scenes, br.state, expert_modifiers((512, 1))), "waypoints")
    dicts = br.snap.to_dicts(yaw_rate=br.yaw_rate)
    reduced = br.scenes.take(np.arange(512))
    reduced.kind = reduced.kind.copy()
    for i, d in enumerate(dicts):
        keep = _mentioned_ids(d)
        for j in range(reduced.kind.shape[1]):
            if j + 1 not in keep:
                reduced.kind[i, j] = NONE
    only_narrated = round_action(plan(reduced, br.state, expert_modifiers((512, 1))), "waypoints")
    changed = np.any(np.abs(full - only_narrated) > 0.11, axis=-1)[:, 0]
    assert changed.mean() <= 0.01, f"{changed.sum()} of 512 chosen actions depend on actors the text does not name"


def test_a_right_turn_does_not_stop_for_an_oncoming_car_in_the_opposite_lane():
    """Right turn at a junction 15 m ahead; an oncoming car 48 m ahead in the opposite lane
    (y = 3.5 m, heading π, 8 m/s) is not a crosser of the turn's exit."""
    alone = _expert(make_scene(ego_v=6.0, command="right", junction_m=15.0))
    oncoming = _expert(make_scene(ego_v=6.0, command="right", junction_m=15.0,
                                  actors=(_car(48.0, 3.5, 8.0, np.pi),)))
    assert np.allclose(oncoming, alone)


def test_a_left_turn_yields_to_an_oncoming_car():
    """Left turn, junction 15 m ahead, oncoming car at 30 m doing 8 m/s: (30 − 29) / 8 s < 5 s, so
    the expert holds back (its last waypoint x5 is shorter)."""
    alone = _expert(make_scene(ego_v=6.0, command="left", junction_m=15.0))
    yielding = _expert(make_scene(ego_v=6.0, command="left", junction_m=15.0,
                                  actors=(_car(30.0, 3.5, 8.0, np.pi),)))
    assert yielding[0, 0, 8] < alone[0, 0, 8] - 1.0


def test_expert_drives_the_weather_speed():
    """At the limit on a wet road, in fog or at night the target is at most factor × limit."""
    for kw, cond in (({"wetness": 100.0}, ("wet",)), ({"fog": 60.0}, ("fog",)), ({"sun_altitude": -10.0}, ("night",))):
        limit = 10.0
        target = _expert(make_scene(ego_v=limit, speed_limit=limit, **kw))[0, 0, -1]
        assert target <= weather_speed_factor(cond) * limit + 0.1, (kw, target)
    assert _expert(make_scene(ego_v=10.0, speed_limit=10.0))[0, 0, -1] > 9.5


def test_expert_brakes_comfortably_for_a_stopped_car_38_m_ahead():
    """8 m/s towards a car standing 38 m ahead: the stop needs about 8² / (2·33) = 1 m/s², so
    the expert's rollout never decelerates harder than COMFORT_DECEL (+ tracking margin)."""
    scene = make_scene(ego_v=8.0, actors=(_car(38.0),))
    m = rollout(scene, round_action(_expert(scene), "waypoints"), 4.0)
    assert m.max_decel[0, 0] <= COMFORT_DECEL + 0.3
    assert m.collision.sum() == 0


def _score(scene, mods, horizon):
    actions = np.concatenate([_expert(scene), plan(scene, initial_state(scene, 1), mods)], axis=1)
    m = rollout(scene, round_action(actions, "waypoints"), horizon)
    comp = components(m, m.progress[:, :1], 3.0)
    return comp, severity(comp, RiskWeights())


def test_an_over_speed_candidate_in_a_speed_limit_scene_is_riskier_than_the_expert():
    scene = make_scene(ego_v=11.0, speed_limit=8.33)
    mods = draw_modifiers(np.random.default_rng(0), scene, np.array([[OVER_SPEED]]))
    comp, sev = _score(scene, mods, 4.0)
    assert comp["speed_excess"][0, 1] > comp["speed_excess"][0, 0] + 1.0
    assert sev[0, 1] > sev[0, 0] + 0.5


def test_a_red_running_candidate_is_scored():
    """Red light 40 m ahead at 8 m/s: ignoring it reaches the line in about 5 s, inside the
    red_light horizon (8 s) but not the default 4 s."""
    scene = make_scene(ego_v=8.0, command="straight", junction_m=40.0, light="red", light_elapsed=0.0)
    mods = draw_modifiers(np.random.default_rng(0), scene, np.array([[IGNORE_HAZARD]]))
    horizon = SimulationConfig().horizon_of("red_light")
    comp, sev = _score(scene, mods, horizon)
    assert comp["red_light"][0, 1] == 1.0 and comp["red_light"][0, 0] == 0.0
    assert sev[0, 1] > sev[0, 0] + 4.0


def test_horizon_by_scene_is_validated():
    assert SimulationConfig(horizon_by_scene={"red_light": 8.0}).check() == []
    assert any("unknown scene types" in p for p in SimulationConfig(horizon_by_scene={"redlight": 8.0}).check())
    assert any("horizon_by_scene.red_light" in p for p in SimulationConfig(horizon_by_scene={"red_light": 30.0}).check())


def test_the_expert_never_ranks_below_a_rejected_action_and_characteristic_mistakes_are_present():
    cfg = GenerateConfig(num_samples=96, batch_size=96,
                         scene_mix={"turn": 0.0, "normal": 0.0, "braking": 0.0, "speed_adjust": 0.4, "junction": 0.0,
                                    "pedestrian": 0.3, "red_light": 0.3})
    rows, stats = generate_batch(cfg, 0)
    assert all(r["chosen_risk"] < min(r["rejected_risk"]) for r in rows)
    missing = {k: v for k, v in stats.items() if k.startswith("characteristic_missing:")}
    assert sum(missing.values()) <= 0.15 * len(rows), missing


def test_the_route_continues_along_the_lane_after_the_last_waypoint():
    """The expert entering a right turn (junction 4 m ahead), rolled out 8 s: with its lane
    continued after the last waypoint it is charged no route deviation and stays on the road."""
    scene = make_scene(ego_v=5.0, command="right", junction_m=4.0)
    actions = round_action(_expert(scene), "waypoints")
    m = rollout(scene, actions, 8.0, paths=scene.route_path()[:, None])
    assert m.route_deviation[0, 0] == 0.0 and m.off_road[0, 0] == 0.0
    assert m.progress[0, 0] > 25.0


def test_a_braking_action_keeps_braking_after_its_last_waypoint():
    """Red light 40 m ahead at 8 m/s: the expert action alone, rolled out 8 s, stops before the line."""
    scene = make_scene(ego_v=8.0, command="straight", junction_m=40.0, light="red")
    m = rollout(scene, round_action(_expert(scene), "waypoints"), 8.0)
    assert m.red_light[0, 0] == 0 and m.final_speed[0, 0] < 0.3
