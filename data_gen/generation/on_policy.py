"""Ranking at on-policy branch points: a policy's own actions beside the expert's and the perturbation families.

    points = branches_of(world.scenes, world.state, yaw_rate, runs)      # states a policy drove into
    ranked = rank_branch_points(rng, points, label, policy_actions, policy_ok, cfg, chosen="expert")

The world state is wherever the policy drove (``pldpo.collection`` drives it along routes); everything
after that is data generation's own code (``batches``): the expert's plan from that state
(``expert.plan``), one or more rounds of perturbation draws (``batches.draw_perturbations``), the policy's sampled
actions continued on the junction branch their last waypoint lies on (``action_risk.infer_turns``), all
rolled out side by side from the same state with the neighbours reacting and scored with the same risk
(``batches.scored``: progress measured against the expert's rollout).

Candidates of a branch point, in the order they are considered:

1. the expert's action (family ``expert``);
2. the policy's samples (family ``policy``) that parsed; a sample equal to the expert's action after the
   action text's rounding *is* the expert's candidate (counted, never a second candidate), and a sample
   equal to an earlier one is the same candidate;
3. the perturbation families, rounds of ``candidates.draws_per_round`` until ``rejected_k`` of them are
   accepted (the scene type's characteristic mistake first, as in generation).

The chosen action is the expert's (``chosen="expert"``) or the candidate with the lowest severity
(``"lowest_risk"``, ties to the earlier candidate: the expert before the policy before the perturbations).
Every other candidate whose severity exceeds the chosen one's by more than ``min_risk_margin`` (the dataset
contract) and whose rounded action is new is rejected: all such expert and policy candidates, and up to
``rejected_k`` perturbations; they are ranked by (severity, family, order). A branch point without any
rejected candidate yields no row.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from data_gen.generation.action_risk import infer_turns
from data_gen.generation.batches import (
    Accepted,
    Branches,
    accept_riskier,
    characteristic_family,
    concat_paths,
    draw_perturbations,
    scored,
    take_branches,
)
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.perturbations import FAMILIES
from data_gen.schema.actions import ACTION_SIZE, parse_action, round_action
from data_gen.sim.expert import candidate_paths, expert_modifiers, plan
from data_gen.sim.scenario import snapshot
from data_gen.sim.scene_batch import SCENE_TYPES

__all__ = ["ON_POLICY_FAMILIES", "EXPERT", "POLICY", "CHOSEN_RULES", "Ranked", "branches_of", "rank_branch_points",
           "sampling_problems", "parse_samples"]


#: family names of on-policy candidates: the perturbation families, then the expert and the policy
ON_POLICY_FAMILIES = (*FAMILIES, "expert", "policy")
EXPERT, POLICY = len(FAMILIES), len(FAMILIES) + 1
CHOSEN_RULES = ("expert", "lowest_risk")


def sampling_problems(cfg, prefix: str = "") -> list[str]:
    """The checks of a policy's sampling settings (``temperature`` > 0, ``top_p`` in (0, 1], and ``max_new_tokens``,
    ``batch_size``, ``iteration`` >= 1), each problem named ``prefix`` + the field: ``pldpo collect``'s and
    ``pldpo import-lmdrive --policy``'s settings share them."""
    problems = [f"{prefix}{n} must be >= 1, got {getattr(cfg, n)}" for n in ("max_new_tokens", "batch_size", "iteration")
                if getattr(cfg, n) < 1]
    if not cfg.temperature > 0:
        problems.append(f"{prefix}temperature must be > 0, got {cfg.temperature}")
    if not 0.0 < cfg.top_p <= 1.0:
        problems.append(f"{prefix}top_p must be in (0, 1], got {cfg.top_p}")
    return problems


def parse_samples(texts: list[list[str]], num: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, P, 11) waypoint numbers and (S, P) parsed flags of ``num`` sampled action texts per state; a text that
    does not parse is all zeros and False."""
    acts, ok = np.zeros((len(texts), num, ACTION_SIZE["waypoints"])), np.zeros((len(texts), num), bool)
    for i, row in enumerate(texts):
        for j, text in enumerate(row):
            try:
                acts[i, j], ok[i, j] = parse_action(text, "waypoints"), True
            except ValueError:
                pass
    return acts, ok


class Ranked(NamedTuple):
    """One branch point's ranking (``rejected`` sorted; ``Accepted.family`` indexes ON_POLICY_FAMILIES)."""

    index: int  # row of the branch points
    chosen: tuple  # (action numbers, components, severity), as batches.make_row reads it
    chosen_family: int
    rejected: list  # [Accepted], rank order
    lowest_family: int  # family of the lowest-severity candidate, whatever the rule
    expert_risk: float
    policy_risk: list  # severity of every parsed policy sample (a copy of the expert's action: the expert's)
    policy_equal_expert: int  # parsed samples equal to the expert's action


def branches_of(scenes, state, yaw_rate: np.ndarray, idx) -> Branches:
    """Branch points of runs ``idx`` of a world (scenes, (B, 1) state): copies, so the world may drive on."""
    idx = np.asarray(idx, dtype=int)
    sc, st = scenes.take(idx), state.take(idx)
    return Branches(sc, st, snapshot(sc, st), np.asarray(yaw_rate, dtype=float)[idx])


def rank_branch_points(rng, br: Branches, label: np.ndarray, policy_actions: np.ndarray, policy_ok: np.ndarray,
                       cfg: GenerateConfig, chosen: str = "expert") -> list[Ranked | None]:
    """Rank every branch point of ``br`` (module doc); ``label`` (S,) its scene types, ``policy_actions``
    (S, P, 11) the policy's sampled waypoint actions and ``policy_ok`` (S, P) which of them parsed.
    Returns one :class:`Ranked` per branch point, None where no candidate is rejected."""
    if chosen not in CHOSEN_RULES:
        raise ValueError(f"chosen must be one of {CHOSEN_RULES}, got {chosen!r}")
    n_s, n_p = policy_ok.shape
    expert_mods = expert_modifiers((n_s, 1))
    expert = round_action(plan(br.scenes, br.state, expert_mods))
    policy = round_action(np.where(policy_ok[..., None], policy_actions, expert))
    same = np.all(policy == expert, axis=-1) & policy_ok
    families, pert, pert_paths, _ = draw_perturbations(rng, br, cfg, 0)
    paths = concat_paths(concat_paths(candidate_paths(br.scenes, expert_mods),
                                      br.scenes.path_of(infer_turns(br.scenes, br.state, policy))), pert_paths)
    horizons = np.array([cfg.sim.horizon_of(SCENE_TYPES[t]) for t in label])
    actions, comp, sev, lev, progress, _ = scored(br, np.concatenate([expert, policy, pert], axis=1), cfg, None,
                                                  horizons, paths)
    fam = np.concatenate([np.full((n_s, 1), EXPERT), np.full((n_s, n_p), POLICY), families], axis=1)
    valid = np.concatenate([np.ones((n_s, 1), bool), policy_ok & ~same, np.ones(families.shape, bool)], axis=1)
    first = 1 + n_p  # first perturbation column
    margin = cfg.candidates.min_risk_margin
    picks = [_pick(sev[i], valid[i], chosen) for i in range(n_s)]
    seen = [{tuple(actions[i, c])} for i, (c, _) in enumerate(picks)]
    chosen_sev = np.array([sev[i, c] for i, (c, _) in enumerate(picks)])
    accepted: list[list] = [[] for _ in range(n_s)]
    for i, (c_chosen, _) in enumerate(picks):
        for c in range(first):  # the expert and the policy: every riskier new one
            key = tuple(actions[i, c])
            if valid[i, c] and c != c_chosen and sev[i, c] > chosen_sev[i] + margin and key not in seen[i]:
                seen[i].add(key)
                accepted[i].append(_accepted(actions, comp, sev, lev, i, c, int(fam[i, c]), c - 1000))
    rest = (actions[:, first:], {k: v[:, first:] for k, v in comp.items()}, sev[:, first:], lev[:, first:])
    perturbations = _perturbation_rounds(rng, br, label, cfg, families, rest, seen, chosen_sev, progress[:, :1],
                                         horizons)
    out: list[Ranked | None] = []
    for i, (c_chosen, c_lowest) in enumerate(picks):
        rejected = sorted(accepted[i] + perturbations[i], key=lambda a: a[:3])
        if not rejected:
            out.append(None)
            continue
        risk_of = np.where(same[i], sev[i, 0], sev[i, 1:first])
        out.append(Ranked(i, (actions[i, c_chosen], {k: float(v[i, c_chosen]) for k, v in comp.items()},
                              float(sev[i, c_chosen])), int(fam[i, c_chosen]), rejected, int(fam[i, c_lowest]),
                          float(sev[i, 0]), [float(v) for v, ok in zip(risk_of, policy_ok[i]) if ok],
                          int(same[i].sum())))
    return out


def _perturbation_rounds(rng, br: Branches, label, cfg: GenerateConfig, families, first_round, seen, chosen_sev,
                         expert_progress, horizons) -> list[list]:
    """Accepted perturbations per branch point: round 0's (``families``, ``first_round`` = its scored actions,
    components, severities, levels), then fresh rounds for those short of ``rejected_k`` (generation's step 3)."""
    need = np.array([cfg.rejected_k[SCENE_TYPES[t]] for t in label])
    char = [characteristic_family(int(t), int(c)) for t, c in zip(label, br.snap.command)]
    accepted: list[list] = [[] for _ in range(len(label))]
    todo, rest = np.arange(len(label)), first_round
    for r in range(cfg.candidates.max_rounds):
        if r > 0:
            if len(todo) == 0:
                break
            families, pert, paths, _ = draw_perturbations(rng, take_branches(br, todo), cfg, r)
            rest = scored(take_branches(br, todo), pert, cfg, expert_progress[todo], horizons[todo], paths)[:4]
        accept_riskier(todo, families, *rest, r, accepted, seen, need, chosen_sev[todo], cfg.candidates.min_risk_margin,
                       first_family=char)
        todo = np.array([i for i in todo if len(accepted[i]) < need[i]], dtype=int)
    return accepted


def _pick(sev: np.ndarray, valid: np.ndarray, rule: str) -> tuple[int, int]:
    """(chosen column, lowest-severity column) of one branch point; ties go to the earlier column."""
    lowest = int(np.argmin(np.where(valid, sev, np.inf)))
    return (0 if rule == "expert" else lowest), lowest


def _accepted(actions, comp, sev, lev, i: int, c: int, family: int, order: int) -> Accepted:
    return Accepted(float(sev[i, c]), family, order, actions[i, c], {k: float(v[i, c]) for k, v in comp.items()},
                    int(lev[i, c]))
