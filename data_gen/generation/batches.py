"""Batches: one batch of scenes -> ranked Plackett-Luce samples.

For batch b (samples b·B … b·B + B − 1, B = ``batch_size``), all randomness comes from
``numpy.random.default_rng(SeedSequence([seed, b]))``, so a batch is the same whichever
process, shard or run makes it.

1. Scene types follow the requested mix by global sample index: sample i gets the type whose
   cumulative-share interval holds frac(i·φ) (φ = golden ratio conjugate, a low-discrepancy
   sequence), so shares are exact to O(log N / N) for any N, shard or prefix.
2. Drives are started for their type (``scenario.sample_scenes``: a leg of the sample's
   route, an ego start about W s before the branch point, the key actor and background
   traffic), the expert drives them W s (W drawn per batch, WARMUP_S) in the one world
   (``world.World``), and the state there, the *branch point*, is classified
   (``scenario.classify`` of ``scenario.snapshot``); a drive whose label differs is redrawn.
   Branch points lie anywhere along a route: on straight and curved roads, following a
   leader, approaching, inside and leaving a junction, standing at a light.
3. The expert plan and D perturbations per scene are rolled out side by side from the
   branch state (``rollout``, neighbours reacting), scored (``risk``); in draw order, a perturbation is accepted when its
   severity exceeds the expert's by more than ``min_risk_margin`` (and its action text is new),
   otherwise discarded, until K are accepted; scenes still short draw another round.
   A scene without any accepted candidate after every round is replaced by a fresh scene.
   Rollouts last ``SimulationConfig.horizon_of`` the scene type (long enough to reach the stop
   line of a red light); the scene type's characteristic mistake (``characteristic_family``) is
   considered first, and rows without it are counted: ``characteristic_impossible`` where the
   mistake's action equals the expert's (nothing to ignore), ``characteristic_missing`` otherwise.
4. Accepted candidates are ranked by (severity, family, draw order): ties break
   deterministically.
"""

from __future__ import annotations

import json
import zlib
from collections import Counter
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from data_gen.generation import risk
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.perturbations import (
    FAMILIES,
    IGNORE_HAZARD,
    OVER_SPEED,
    draw_families,
    draw_modifiers,
)
from data_gen.generation.rollout import rollout
from data_gen.narration import CONDITIONS, render
from data_gen.schema.actions import format_action, round_action
from data_gen.sim import road
from data_gen.sim.expert import candidate_paths, expert_modifiers, plan
from data_gen.sim.scenario import classify, sample_scenes, snapshot
from data_gen.sim.scene_batch import COMMANDS, PHASES, SCENE_TYPES, SceneBatch
from data_gen.sim.simulator import DT, WorldState, initial_state
from data_gen.sim.towns import Route, build_route, get_town
from data_gen.sim.world import ExpertDriver, World

GOLDEN = 0.6180339887498949  # frac(φ), φ = (1 + √5) / 2
MAX_REPLACEMENTS = 5  # fresh scenes tried for a slot whose scene yields no riskier candidate
DATASET_SCHEMA_VERSION = 1
WARMUP_S = (0.5, 2.0)  # [s] range of the expert drive before the branch point (one draw per batch)
HARD_DECEL = 3.5  # [m/s^2] an expert rollout decelerating harder is an emergency stop (counted in the summary)


def scene_types_for(indices: np.ndarray, shares: list[float]) -> np.ndarray:
    """Requested scene type of each global sample index (step 1 of the module doc)."""
    u = np.mod(np.asarray(indices, dtype=np.float64) * GOLDEN, 1.0)
    edges = np.cumsum(shares)
    edges[-1] = 1.0 + 1e-12
    return np.minimum(np.searchsorted(edges, u, side="right"), len(shares) - 1)


@lru_cache(maxsize=8)
def routes_of(town: str, num_routes: int) -> tuple[Route, ...]:
    family = get_town(town)
    return tuple(build_route(family, i) for i in range(num_routes))


def prompt_condition_of(sample_id: str, prompt_condition: str) -> str:
    """The text condition of a sample's prompt; ``mixed`` picks template / flat / csn from the id's CRC32.

    A mixed training set teaches a model to read every condition, so it can be evaluated under each.
    """
    if prompt_condition != "mixed":
        return prompt_condition
    return CONDITIONS[zlib.crc32(sample_id.encode()) % len(CONDITIONS)]


class Branches(NamedTuple):
    """Branch points: the drives' scenes (world frame), their state there, and the scene as it stands."""

    scenes: SceneBatch  # what the world is made of (road window, lights, actors' parameters)
    state: WorldState  # (S, 1) the expert's drive at the branch time
    snap: SceneBatch  # the scene at the branch time (``scenario.snapshot``): JSON, classification
    yaw_rate: np.ndarray  # (S,) [rad/s] the ego's yaw rate over the drive's last step


def warmup_modifiers(scenes: SceneBatch, types: np.ndarray):
    """(S, 1) plan modifiers of the drive before the branch point: the expert, except that a
    speed_adjust drive is driven at its (over) speed, as a car that enters a lower speed zone
    or a curve too fast, and a drive that starts at rest (``scenes.ego_v`` 0) stays at rest, so
    its branch point is a standstill."""
    mods = expert_modifiers((len(scenes), 1))
    fast = (np.asarray(types) == SCENE_TYPES.index("speed_adjust"))[:, None]
    mods.speed_scale = np.where(fast, np.maximum(scenes.ego_v / scenes.speed_limit, 1.0)[:, None], 1.0)
    mods.stop_decel = np.where((scenes.ego_v <= 0.0)[:, None], 2.0, 0.0)  # [m/s²] held at rest
    mods.ignore_turn_speed = fast
    return mods


def _drive_to_branch(rng, types, cfg: GenerateConfig, route_ids, warmup: float) -> Branches:
    town = get_town(cfg.town)
    routes = list(routes_of(cfg.town, cfg.num_routes))
    scenes = sample_scenes(rng, types, town, routes, route_ids, warmup_s=warmup)
    world = World(scenes, initial_state(scenes, 1))
    trace = world.drive(ExpertDriver(warmup_modifiers(scenes, types)), warmup)
    yaw_rate = (trace.yaw[:, -1] - trace.yaw[:, -2]) / DT
    return Branches(scenes, world.state, snapshot(scenes, world.state), yaw_rate)


def draw_matching_scenes(rng, types: np.ndarray, cfg: GenerateConfig, route_ids: np.ndarray,
                         warmup: float | None = None):
    """Branch points whose classified type equals the requested one (redrawn up to max_scene_redraws).

    Returns (Branches, label, redraws); ``warmup`` [s] (default: drawn from WARMUP_S).
    """
    warmup = float(rng.uniform(*WARMUP_S)) if warmup is None else warmup
    warmup = max(round(warmup / DT), 2) * DT
    br = _drive_to_branch(rng, types, cfg, route_ids, warmup)
    label = classify(br.snap)
    redraws = 0
    for _ in range(cfg.max_scene_redraws):
        bad = np.flatnonzero(label != types)
        if len(bad) == 0:
            break
        redraws += len(bad)
        fresh = _drive_to_branch(rng, types[bad], cfg, route_ids[bad], warmup)
        br.scenes.put(bad, fresh.scenes)
        br.snap.put(bad, fresh.snap)
        br.yaw_rate[bad] = fresh.yaw_rate
        for name in WorldState.__dataclass_fields__:
            if name not in ("t", "n"):
                getattr(br.state, name)[bad] = getattr(fresh.state, name)
        label[bad] = classify(fresh.snap)
    return br, label, redraws


def scored(br: Branches, actions: np.ndarray, cfg: GenerateConfig, expert_progress: np.ndarray | None,
            horizons: np.ndarray, paths: road.Path):
    """Roll ``actions`` (S, C, 11) out from the branch state and score them; ``expert_progress``
    (S, 1) is the progress reference (None: column 0 is the expert), ``horizons`` (S,) [s] each
    scene's rollout horizon (``SimulationConfig.horizon_of`` its type; scenes of one horizon are
    rolled out together), ``paths`` (S, C) the lane each candidate drives on after its last waypoint.  Returns the actions in the configured format, components, severity,
    level, the progress and the largest deceleration [m/s²] of each candidate."""
    actions = round_action(actions, "waypoints")
    n_s, n_c = actions.shape[:2]
    comp: dict[str, np.ndarray] = {}
    progress, first, max_decel = np.zeros((n_s, n_c)), np.zeros((n_s, n_c, 3)), np.zeros((n_s, n_c))
    for h in np.unique(horizons):
        idx = np.flatnonzero(horizons == h)
        sub = take_branches(br, idx)
        m = rollout(sub.scenes, actions[idx], float(h), start=sub.state.repeat(n_c), paths=paths[idx])
        reference = m.progress[:, :1] if expert_progress is None else expert_progress[idx]
        for name, v in risk.components(m, reference, cfg.risk.comfort_accel).items():
            comp.setdefault(name, np.zeros((n_s, n_c)))[idx] = v
        progress[idx], first[idx], max_decel[idx] = m.progress, m.first_controls, m.max_decel
    if cfg.action_format == "controls":
        actions = round_action(first, "controls")
    return actions, comp, risk.severity(comp, cfg.risk), risk.level(comp), progress, max_decel


def draw_perturbations(rng, br: Branches, cfg: GenerateConfig, round_index: int):
    """(S, D) family indices, (S, D, 11) actions, (S, D) paths and (S, D) junction turns (road.STRAIGHT /
    LEFT / RIGHT: the branch each path takes) of one round of perturbation draws."""
    d = cfg.candidates.draws_per_round
    families = draw_families(rng, len(br.scenes), d, start=round_index * d)
    mods = draw_modifiers(rng, br.snap, families)
    turns = np.where(mods.turn >= 0, mods.turn, br.scenes.turn[:, None])
    return families, plan(br.scenes, br.state.repeat(d), mods), candidate_paths(br.scenes, mods), turns


def concat_paths(a: road.Path, b: road.Path) -> road.Path:
    """(S, C1) and (S, C2) paths side by side: (S, C1 + C2)."""
    return road.Path(*(np.concatenate([getattr(a, f), getattr(b, f)], axis=1) for f in road._PATH_FIELDS))


def take_branches(br: Branches, idx) -> Branches:
    return Branches(br.scenes.take(idx), br.state.take(idx), br.snap.take(idx), br.yaw_rate[idx])


class BranchPoint(NamedTuple):
    """What ``generate_batch(..., branch_points=d)`` records per row: the world at its branch point.

    ``branches`` is the (shared) batch of drives the row's scene is row ``index`` of; ``horizon`` [s]
    its rollout horizon, ``expert_progress`` [m] the expert rollout's progress (the reference of the
    progress component), ``turns`` the junction branch (road.STRAIGHT / LEFT / RIGHT) of the chosen
    action and of each rejected one in rank order (the lane it is continued on).
    """

    branches: Branches
    index: int
    horizon: float
    expert_progress: float
    turns: tuple[int, ...]


class Accepted(NamedTuple):
    """A rejected candidate that passed: sorting these gives the rank order (step 4)."""

    severity: float
    family: int  # index into perturbations.FAMILIES
    order: int  # draw order: round · 1000 + column
    action: np.ndarray  # numbers of the action
    components: dict  # risk component -> raw value
    level: int  # index into risk.LEVELS


def characteristic_family(scene_type: int, command: int) -> int:
    """Index into FAMILIES of a scene type's characteristic mistake, or -1 (none).

    over_speed for speed_adjust; ignore_hazard (run the light, do not yield) for red_light,
    pedestrian and left turns."""
    name = SCENE_TYPES[scene_type]
    if name == "speed_adjust":
        return OVER_SPEED
    if name in ("red_light", "pedestrian") or (name == "turn" and COMMANDS[command] == "left"):
        return IGNORE_HAZARD
    return -1


def accept_riskier(todo, families, actions, comp, sev, lev, round_index: int, accepted: list[list], seen: list[set],
                   need, base_severity, margin: float, first_family=None) -> int:
    """One round of step 3: for scene ``todo[j]`` (row j of the round's (n, D) candidate arrays),
    accept in draw order each candidate whose severity exceeds ``base_severity[j] + margin``
    and whose action numbers are new, until ``need[i]`` are accepted; appends ``Accepted`` to
    ``accepted[i]`` and returns how many candidates were discarded.  ``first_family[i]`` (a
    FAMILIES index, −1 none) is considered before the other draws: the scene type's
    characteristic mistake is in the rejected set whenever it is riskier."""
    discarded = 0
    for j, i in enumerate(todo):
        cols = list(range(actions.shape[1]))
        if first_family is not None and first_family[i] >= 0:
            cols.sort(key=lambda c: families[j, c] != first_family[i])
        for c in cols:
            if len(accepted[i]) >= need[i]:
                break
            key = tuple(actions[j, c])
            if sev[j, c] > base_severity[j] + margin and key not in seen[i]:
                seen[i].add(key)
                accepted[i].append(Accepted(float(sev[j, c]), int(families[j, c]), round_index * 1000 + c,
                                            actions[j, c], {k: float(v[j, c]) for k, v in comp.items()},
                                            int(lev[j, c])))
            else:
                discarded += 1
    return discarded


@dataclass
class _Attempt:
    """One attempt at a batch's pending slots: their branch points, the expert's scores, the draws."""

    br: Branches
    label: np.ndarray  # (n,) classified scene type
    need: np.ndarray  # (n,) rejected candidates wanted (``rejected_k`` of the type)
    horizons: np.ndarray  # (n,) [s] rollout horizon
    char: list[int]  # (n,) characteristic family (FAMILIES index, -1 none)
    chosen: list[tuple]  # (n,) the expert's (action, components, severity)
    expert_progress: np.ndarray  # (n, 1) [m] the expert rollout's progress
    hard: np.ndarray  # (n,) the expert rollout decelerates harder than HARD_DECEL
    first_families: np.ndarray  # (n, D) round 0's families (every family drawn once)
    first_actions: np.ndarray  # (n, D, ·) round 0's actions in the configured format
    round_turns: dict  # round -> (scenes drawn for, (m, D) junction turns)
    accepted: list[list[Accepted]]  # (n,) the rejected candidates accepted so far


def _expert_round(rng, cfg: GenerateConfig, types, route_ids, k_of, stats: Counter):
    """Branch points for ``types`` and round 0: the expert rolled out beside the first draws.

    Returns the attempt and round 0's scored (n, D) draws (actions, components, severity, level) for
    ``accept_riskier``; later rounds reuse the expert's scores."""
    br, label, redraws = draw_matching_scenes(rng, types, cfg, route_ids)
    stats["scene_redraws"] += redraws
    stats["type_mismatch_kept"] += int(np.sum(label != types))
    scenes = br.snap
    families, perturbed, paths, turns = draw_perturbations(rng, br, cfg, 0)
    expert_mods = expert_modifiers((len(scenes), 1))
    expert = plan(br.scenes, br.state, expert_mods)
    paths = concat_paths(candidate_paths(br.scenes, expert_mods), paths)
    horizons = np.array([cfg.sim.horizon_of(SCENE_TYPES[t]) for t in label])
    actions, comp, sev, lev, progress, decel = scored(br, np.concatenate([expert, perturbed], axis=1), cfg,
                                                       None, horizons, paths)
    att = _Attempt(
        br=br, label=label, need=k_of[label], horizons=horizons,
        char=[characteristic_family(int(t), int(c)) for t, c in zip(label, scenes.command)],
        chosen=[(actions[i, 0], {c: float(v[i, 0]) for c, v in comp.items()}, float(sev[i, 0]))
                for i in range(len(scenes))],
        expert_progress=progress[:, :1], hard=decel[:, 0] > HARD_DECEL, first_families=families,
        first_actions=actions[:, 1:], round_turns={0: (np.arange(len(scenes)), turns)},
        accepted=[[] for _ in range(len(scenes))])
    rest = (actions[:, 1:], {c: v[:, 1:] for c, v in comp.items()}, sev[:, 1:], lev[:, 1:])
    return att, rest


def _accept_rounds(rng, cfg: GenerateConfig, att: _Attempt, rest, stats: Counter) -> None:
    """Step 3's rounds: accept riskier candidates into ``att.accepted``; scenes short of their K
    draw another round (scored against the expert's progress), up to ``max_rounds``."""
    families = att.first_families
    seen = [{tuple(c[0])} for c in att.chosen]
    todo = np.arange(len(att.label))
    for r in range(cfg.candidates.max_rounds):
        if r > 0:
            if len(todo) == 0:
                break
            sub = take_branches(att.br, todo)
            families, perturbed, paths, turns = draw_perturbations(rng, sub, cfg, r)
            att.round_turns[r] = (todo, turns)
            rest = scored(sub, perturbed, cfg, att.expert_progress[todo], att.horizons[todo], paths)[:4]
        stats["discarded_candidates"] += accept_riskier(
            todo, families, *rest, r, att.accepted, seen, att.need, [att.chosen[i][2] for i in todo],
            cfg.candidates.min_risk_margin, first_family=att.char)
        todo = np.array([i for i in todo if len(att.accepted[i]) < att.need[i]], dtype=int)


def _characteristic_outcome(att: _Attempt, i: int) -> str | None:
    """Why scene ``i``'s rejected set lacks its type's characteristic mistake, or None (it has it, or
    the type has none): impossible where the mistake's action is the expert's (nothing to ignore,
    e.g. a left turn without oncoming traffic), missing where it differs but is not riskier."""
    c = att.char[i]
    if c < 0 or any(a.family == c for a in att.accepted[i]):
        return None
    same = any(att.first_families[i, k] == c and np.array_equal(att.first_actions[i, k], att.chosen[i][0])
               for k in range(att.first_families.shape[1]))
    return "characteristic_impossible" if same else "characteristic_missing"


def _branch_point(att: _Attempt, i: int, rejected: list[Accepted]) -> BranchPoint:
    """Scene ``i``'s :class:`BranchPoint`; the expert drives the route's branch, each rejected
    candidate the junction turn it was drawn with (found by its draw order)."""
    turns = [int(att.br.snap.turn[i])]
    for a in rejected:
        drawn_for, t = att.round_turns[a.order // 1000]
        turns.append(int(t[int(np.flatnonzero(drawn_for == i)[0]), a.order % 1000]))
    return BranchPoint(att.br, i, float(att.horizons[i]), float(att.expert_progress[i, 0]), tuple(turns))


def _collect(att: _Attempt, pending, route_ids, done: dict, stats: Counter, record: bool) -> np.ndarray:
    """The attempt's finished slots into ``done`` (slot -> what ``_rows`` needs); returns the slots
    without any accepted candidate, to be replaced by fresh scenes."""
    scenes = att.br.snap
    dicts = scenes.to_dicts(yaw_rate=att.br.yaw_rate)
    s_ego = scenes.ego_s
    phase = scenes.phase_at(s_ego)
    still = []
    for i, slot in enumerate(pending):
        if not att.accepted[i]:
            still.append(slot)
            stats["replaced_scenes"] += 1
            continue
        outcome = _characteristic_outcome(att, i)
        if outcome is not None:
            stats[f"{outcome}:{SCENE_TYPES[int(att.label[i])]}"] += 1
        stats["expert_hard_brakes"] += bool(att.hard[i])
        rejected = sorted(att.accepted[i], key=lambda a: a[:3])
        done[int(slot)] = {"scene": dicts[i], "type": int(att.label[i]), "need": int(att.need[i]),
                           "route": int(route_ids[slot]), "chosen": att.chosen[i], "rejected": rejected,
                           "branch_time_s": round(float(att.br.state.t), 2),
                           "route_s": round(float(scenes.route_s[i] + s_ego[i]), 1),
                           "phase": PHASES[int(phase[i])]}
        if record:
            done[int(slot)]["branch_point"] = _branch_point(att, i, rejected)
    return np.array(still, dtype=int)


def generate_batch(cfg: GenerateConfig, batch_index: int,
                   branch_points: dict | None = None) -> tuple[list[dict], dict]:
    """Rows (dataset schema v1) and statistics of batch ``batch_index``.

    ``branch_points`` (a dict) receives a :class:`BranchPoint` per row id: the world state every
    candidate of the row was rolled out from (``data_gen.generation.action_risk`` scores other actions there).
    Recording changes nothing in the rows."""
    start = batch_index * cfg.batch_size
    n = min(cfg.batch_size, cfg.num_samples - start)
    if n <= 0:
        raise ValueError(f"batch {batch_index} is beyond num_samples={cfg.num_samples}")
    seq = np.random.SeedSequence([cfg.seed, batch_index])
    batch_seed = int(seq.generate_state(1)[0])
    rng = np.random.default_rng(seq)
    types = scene_types_for(start + np.arange(n), cfg.shares())
    route_ids = rng.integers(0, cfg.num_routes, n)
    k_of = np.array([cfg.rejected_k[t] for t in SCENE_TYPES])
    stats = Counter()
    done: dict[int, dict] = {}
    pending = np.arange(n)
    for _ in range(MAX_REPLACEMENTS + 1):
        if len(pending) == 0:
            break
        att, rest = _expert_round(rng, cfg, types[pending], route_ids[pending], k_of, stats)
        _accept_rounds(rng, cfg, att, rest, stats)
        pending = _collect(att, pending, route_ids, done, stats, branch_points is not None)
    stats["dropped_samples"] += len(pending)
    rows = _rows(cfg, start, batch_seed, done, stats)
    if branch_points is not None:
        for row, slot in zip(rows, sorted(done)):
            branch_points[row["id"]] = done[slot]["branch_point"]
    return rows, dict(stats)


def _rows(cfg: GenerateConfig, start: int, batch_seed: int, done: dict, stats: Counter) -> list[dict]:
    rows = [make_row(cfg, f"{cfg.town}-r{done[slot]['route']:03d}-{start + slot:06d}", batch_seed, done[slot], stats)
            for slot in sorted(done)]
    stats["samples"] += len(rows)
    return rows


def make_row(cfg: GenerateConfig, sample_id: str, batch_seed: int, d: dict, stats: Counter,
             family_names: tuple[str, ...] = FAMILIES) -> dict:
    """One dataset row (schema v1) of a ranked branch point ``d`` (``scene``, ``type``, ``need``, ``route``,
    ``chosen`` = (action, components, severity), ``rejected`` = sorted :class:`Accepted`, ``branch_time_s``,
    ``route_s``, ``phase``); counts it in ``stats``. ``family_names[a.family]`` names a rejected action's
    family (on-policy collection adds the policy and the expert as families)."""
    fmt = cfg.action_format
    scene_type = SCENE_TYPES[d["type"]]
    chosen_action, chosen_comp, chosen_sev = d["chosen"]
    rej = d["rejected"]
    stats[f"type:{scene_type}"] += 1
    stats[f"phase:{d['phase']}"] += 1
    stats["in_junction"] += bool(d["scene"]["road"]["in_junction"])
    stats[f"k:{len(rej)}"] += 1
    stats["short_of_k"] += len(rej) < d["need"]
    stats["chosen_risk_sum"] += chosen_sev
    for rank, r in enumerate(rej):
        stats[f"rejected_risk_sum:{rank}"] += r.severity
        stats[f"rejected_count:{rank}"] += 1
        stats[f"level:{risk.LEVELS[r.level]}"] += 1
        stats[f"family:{family_names[r.family]}"] += 1
    condition = prompt_condition_of(sample_id, cfg.prompt_condition)
    return {
        "id": sample_id,
        "schema_version": DATASET_SCHEMA_VERSION,
        "town": cfg.town,
        "route": d["route"],
        "route_s": d["route_s"],
        "branch_time_s": d["branch_time_s"],
        "phase": d["phase"],
        "seed": batch_seed,
        "scene_type": scene_type,
        "beta": float(cfg.beta_by_scene[scene_type]),
        "scene": json.dumps(d["scene"]),
        "prompt": render(d["scene"], condition).text,
        "prompt_condition": condition,
        "chosen": format_action(chosen_action, fmt),
        "rejected": [format_action(r.action, fmt) for r in rej],
        "chosen_risk": round(chosen_sev, 6),
        "rejected_risk": [round(r.severity, 6) for r in rej],
        "rejected_level": [risk.LEVELS[r.level] for r in rej],
        "rejected_family": [family_names[r.family] for r in rej],
        "risk_components": json.dumps([_rounded(chosen_comp)] + [_rounded(r.components) for r in rej]),
        "action_format": fmt,
        "chosen_action": [float(v) for v in chosen_action],
        "rejected_actions": [[float(v) for v in r.action] for r in rej],
    }


def _rounded(comp: dict) -> dict:
    return {k: round(v, 4) for k, v in comp.items()}
