"""data_gen.generation.on_policy: a policy's actions ranked beside the expert's and the perturbations, at one state."""

from __future__ import annotations

import numpy as np
import pytest

from data_gen.generation.batches import draw_matching_scenes, scene_types_for
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.on_policy import EXPERT, POLICY, branches_of, rank_branch_points
from data_gen.generation.on_policy_report import on_policy_markdown, on_policy_section
from data_gen.schema.actions import round_action
from data_gen.sim.expert import expert_modifiers, plan
from data_gen.sim.scenario import classify
from data_gen.sim.simulator import DT
from data_gen.sim.world import ExpertDriver, World


@pytest.fixture(scope="module")
def points():
    """24 branch points off the expert's path (drives of the paper's scene mix continued 1.5 s by a driver
    blind to hazards, 30 % over the expert's speed), the expert's plan there, and a policy of three samples:
    the expert's action itself, the expert's action 40 % faster, and one that did not parse."""
    cfg = GenerateConfig(num_samples=24, batch_size=24)
    rng = np.random.default_rng(5)
    types = scene_types_for(np.arange(24), cfg.shares())
    start, _, _ = draw_matching_scenes(rng, types, cfg, rng.integers(0, cfg.num_routes, 24))
    mods = expert_modifiers((24, 1))
    mods.ignore_hazards[:], mods.speed_scale[:] = True, 1.3
    world = World(start.scenes, start.state)
    trace = world.drive(ExpertDriver(mods), 1.5)
    br = branches_of(world.scenes, world.state, (trace.yaw[:, -1] - trace.yaw[:, -2]) / DT, np.arange(24))
    label = classify(br.snap)
    expert = round_action(plan(br.scenes, br.state, expert_modifiers((24, 1))))[:, 0]
    faster = expert.copy()
    faster[:, :10] *= 1.4
    faster[:, 10] *= 1.4
    actions = np.stack([expert, faster, np.zeros_like(expert)], axis=1)
    ok = np.array([[True, True, False]] * 24)
    return cfg, br, label, expert, actions, ok


@pytest.mark.parametrize("rule", ["expert", "lowest_risk"])
def test_a_sample_equal_to_the_experts_action_is_the_experts_candidate(points, rule):
    cfg, br, label, expert, actions, ok = points
    ranked = rank_branch_points(np.random.default_rng(0), br, label, actions, ok, cfg, chosen=rule)
    kept = [r for r in ranked if r is not None]
    assert len(kept) >= 20
    for r in kept:
        assert r.policy_equal_expert == 1
        assert len(r.policy_risk) == 2 and r.policy_risk[0] == r.expert_risk  # the copy scores as the expert
        policy_rejected = [a for a in r.rejected if a.family == POLICY]
        assert not any(np.array_equal(a.action, expert[r.index]) for a in policy_rejected)
        assert len(policy_rejected) <= 1  # only the faster sample can be a policy candidate
        if rule == "expert":
            assert r.chosen_family == EXPERT and np.array_equal(r.chosen[0], expert[r.index])


def test_lowest_risk_chooses_the_least_risky_candidate_and_expert_rule_records_it(points):
    cfg, br, label, _, actions, ok = points
    margin = cfg.candidates.min_risk_margin
    by_rule = {rule: rank_branch_points(np.random.default_rng(0), br, label, actions, ok, cfg, chosen=rule)
               for rule in ("expert", "lowest_risk")}
    lowest = [r for r in by_rule["lowest_risk"] if r is not None]
    for r in lowest:
        sev = r.chosen[2]
        assert sev <= r.expert_risk and sev <= min(r.policy_risk)
        assert all(a.severity > sev + margin for a in r.rejected)
        assert [a.severity for a in r.rejected] == sorted(a.severity for a in r.rejected)
        assert r.chosen_family == r.lowest_family
    # the same random draws under both rules: the lowest-risk family is recorded whatever the rule
    for a, b in zip(by_rule["expert"], by_rule["lowest_risk"]):
        if a is not None and b is not None:
            assert a.lowest_family == b.lowest_family
    assert any(r.chosen_family != EXPERT for r in lowest), "no branch point where another candidate beats the expert"


def test_an_unknown_rule_is_refused(points):
    cfg, br, label, _, actions, ok = points
    with pytest.raises(ValueError, match="chosen must be one of"):
        rank_branch_points(np.random.default_rng(0), br, label, actions, ok, cfg, chosen="best")


def test_the_card_section_counts_policy_samples_per_scene_type():
    row = {"scene_type": "turn", "source": ["expert", "policy", "expert"], "lowest_family": "expert",
           "chosen_family": "expert", "chosen_rule": "expert", "policy_risk": [1.0, 3.0], "expert_risk": 0.5,
           "phase": "approach", "route_s": 120.0, "route_lateral_m": 0.2, "iteration": 1, "policy_run": "p@1"}
    first = dict(row, scene_type="braking", lowest_family="policy", policy_risk=[0.1], expert_risk=0.4,
                 source=["expert", "expert"], route_s=10.0, route_lateral_m=-2.5, phase="road")
    sec = on_policy_section([row, first, {"scene_type": "turn"}])  # the last: a generated row, not counted
    assert sec["rows"] == 2 and sec["off_route"] == 1
    turn, braking = sec["by_scene_type"]["turn"], sec["by_scene_type"]["braking"]
    assert turn["policy_first_share"] == 0.0 and braking["policy_first_share"] == 1.0
    assert turn["policy_risk_mean"] == 2.0 and turn["expert_risk_mean"] == 0.5 and turn["policy_rejected"] == 1
    assert sec["route_s_bins"][">= 100 m"] == 1 and sec["route_s_bins"][">= 0 m"] == 1
    assert sec["phase"] == {"approach": 1, "road": 1}
    assert "| braking | 1 | 100.0 % |" in on_policy_markdown(sec)
    assert on_policy_section([{"scene_type": "turn"}]) is None and on_policy_markdown(None) == ""
