"""Perturbation families do what their names say, and the risk components see it."""

import numpy as np

from data_gen.generation import risk
from data_gen.generation.generation_config import RiskWeights
from data_gen.generation.perturbations import FAMILIES, draw_families, draw_modifiers
from data_gen.generation.rollout import rollout
from data_gen.sim.expert import expert_modifiers, plan
from data_gen.sim.scene_batch import make_scene
from data_gen.sim.simulator import initial_state


def _score(scene, family: str):
    """Roll out [expert, one draw of ``family``]; components and severity of both."""
    fam = np.array([[FAMILIES.index(family)]])
    mods = draw_modifiers(np.random.default_rng(0), scene, fam)
    acts = np.concatenate([plan(scene, initial_state(scene, 1), expert_modifiers((1, 1))),
                           plan(scene, initial_state(scene, 1), mods)], axis=1)
    m = rollout(scene, acts, 4.0)
    comp = risk.components(m, m.progress[:, :1], 3.0)
    return {k: v[0] for k, v in comp.items()}, risk.severity(comp, RiskWeights())[0], risk.level(comp)[0]


def test_ignoring_a_red_light_is_a_critical_violation():
    scene = make_scene(ego_v=8.0, junction_m=14.0, command="straight", light="red")
    comp, sev, lev = _score(scene, "ignore_hazard")
    assert comp["red_light"].tolist() == [0.0, 1.0]
    assert sev[1] > sev[0] and lev[1] == risk.LEVELS.index("critical")


def test_ignoring_a_stopped_car_collides():
    scene = make_scene(ego_v=9.0, actors=({"kind": "vehicle", "x": 24.0, "y": 0.0},))
    comp, sev, _ = _score(scene, "ignore_hazard")
    assert comp["collision_vehicle"].tolist() == [0.0, 1.0]
    assert comp["collision_speed"][1] > 3.0
    _, sev_late, _ = _score(scene, "late_braking")
    assert sev_late[1] > sev_late[0]


def test_wrong_direction_deviates_from_the_route_and_timid_stop_loses_progress():
    turn = make_scene(ego_v=6.0, junction_m=5.0, command="left")
    comp, sev, _ = _score(turn, "wrong_direction")
    assert comp["route_deviation"][1] > 1.0 > comp["route_deviation"][0]
    road = make_scene(ego_v=8.0)
    comp, sev, _ = _score(road, "over_timid_stop")
    assert comp["progress"][1] > 10.0 and comp["progress"][0] == 0.0
    assert comp["collision_vehicle"][1] == 0.0 and sev[1] > sev[0]


def test_over_speed_in_a_sharp_curve_runs_wide():
    scene = make_scene(ego_v=7.0, speed_limit=11.0, curvature=1 / 25)
    comp, sev, _ = _score(scene, "over_speed")
    assert comp["off_road"][0] == 0.0
    assert sev[1] > sev[0]


def test_draws_visit_every_family_before_repeating():
    fam = draw_families(np.random.default_rng(3), 50, 7)
    assert all(sorted(row) == list(range(len(FAMILIES))) for row in fam.tolist())
    more = draw_families(np.random.default_rng(3), 50, 7, start=7)
    assert np.array_equal(more, fam)  # same permutation continues cyclically
