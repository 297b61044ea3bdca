"""Risk of any action at a dataset row's branch point, scored exactly as data generation scores candidates.

    from data_gen.generation.action_risk import BranchPointScorer
    scorer = BranchPointScorer("runs/data")            # a generated dataset folder (its config.yaml)
    scores = scorer.score(rows, ["waypoints: (1.9,0.0) ... speed: 4.0", ...])
    scores[0]["risk"], scores[0]["collision"], scores[0]["components"]["min_ttc"]

A row stores the *perceived* scene (JSON), not the world it was cut from: the actors' hidden
parameters, the traffic's state, the light cycle, the road window. That world is deterministic
from the generation config and the row's batch (``batches`` module doc: batch b draws all its
randomness from ``SeedSequence([seed, b])``), so the scorer **re-generates the row's batch**
(``batches.generate_batch(cfg, b, branch_points=...)``, once per batch, cached) and keeps the
world state at every branch point. It then checks that the re-generated world is the stored
row's: the same chosen and rejected actions with the same risks (every candidate's rollout is a
fingerprint of the state it started from). The scene JSON is not compared: it is the perception's
rendering of that world, which can change (a narrower perception box) without the world changing.
A row that does not match — another config, a generator whose world or expert changed, a row
imported from elsewhere (its id does not name a batch index) — raises :class:`BranchPointError`
naming the row and the reason, never a guessed score.

Scoring is ``batches.scored``, the function generation ranks candidates with: the action
(rounded to the printed precision) is rolled out from the branch state for the row's scene-type
horizon with the traffic reacting, and its risk components (``risk.components``, progress against
the expert's rollout from the same state), severity (``risk.severity`` with the config's weights)
and level are computed. What an arbitrary action does not carry is the lane it is continued on after
its last waypoint (generation knows each candidate's plan): :func:`infer_turns` takes the branch of
the junction its last waypoint lies on (the route's own branch unless another one is nearer by more
than ``TURN_MARGIN_M``; before the junction all branches coincide, so the route's). The row's own
candidates can be scored with the branch they were generated with (``score_candidates``), which
reproduces the stored ``chosen_risk`` / ``rejected_risk``.

An action text that does not parse is not scored: its record has ``ok`` False, ``error`` the
parser's message and every measure None, and callers count it as a parse failure.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from data_gen.generation import batches, risk
from data_gen.generation.generation_config import GenerateConfig
from data_gen.schema.actions import ACTION_SIZE, parse_action, round_action
from data_gen.sim import road
from pldpo_core.config import load_config

__all__ = ["BranchPointError", "BranchPointScorer", "score_actions", "infer_turns", "batch_of", "TURN_MARGIN_M",
           "OFF_ROAD_M"]

TURN_MARGIN_M = 0.5  # [m] another junction branch must be this much nearer the last waypoint than the route's
OFF_ROAD_M = risk.HIGH_OFF_ROAD  # [m] an action counts as off road beyond this distance outside the drivable area
COLLISION_KINDS = ("vehicle", "pedestrian", "bicycle", "static")
#: row fields the re-generated row must match (module doc): they depend on the world state at the branch point
WORLD_FINGERPRINT = ("chosen_action", "rejected_actions", "chosen_risk", "rejected_risk")


class BranchPointError(ValueError):
    """A row whose world state cannot be rebuilt; the message names the row and why."""


def batch_of(row_id: str, batch_size: int) -> tuple[int, int]:
    """(batch index, global sample index) of a generated row id ``<town>-r<route>-<index>``."""
    try:
        index = int(str(row_id).rsplit("-", 1)[1])
    except (IndexError, ValueError):
        raise BranchPointError(f"row {row_id!r}: its id does not end in a sample index (<town>-r<route>-<index>), "
                               "so it was not made by data_gen's generator and its world state cannot be "
                               "rebuilt") from None
    return index // batch_size, index


def infer_turns(scenes, state, actions: np.ndarray, margin: float = TURN_MARGIN_M) -> np.ndarray:
    """(S, C) junction branch of each action (S, C, 11): the existing branch nearest its last waypoint,
    the route's unless another is nearer by more than ``margin`` [m] (module doc)."""
    n_s, n_c = actions.shape[:2]
    route = np.broadcast_to(scenes.turn[:, None], (n_s, n_c)).copy()
    if not np.any(scenes.junction):
        return route
    c, s = np.cos(state.eyaw[:, :1]), np.sin(state.eyaw[:, :1])
    wx, wy = actions[..., 2 * 4], actions[..., 2 * 4 + 1]  # the 5th (last) waypoint, ego frame
    gx, gy = state.ex[:, :1] + wx * c - wy * s, state.ey[:, :1] + wx * s + wy * c
    dist = np.full((n_s, n_c, 3), np.inf)
    for t in (road.STRAIGHT, road.LEFT, road.RIGHT):
        _, lat = scenes.path_of(np.full((n_s, n_c), t)).project(gx, gy)
        ok = scenes.branches[:, t][:, None] & scenes.junction[:, None]
        dist[..., t] = np.where(ok, np.abs(lat), np.inf)
    best = np.argmin(dist, axis=-1)
    d_route = np.take_along_axis(dist, route[..., None], -1)[..., 0]
    d_best = np.take_along_axis(dist, best[..., None], -1)[..., 0]
    return np.where(d_best < d_route - margin, best, route)


class BranchPointScorer:
    """Scores actions at the branch points of rows generated with ``config`` (module doc).

    ``config``: a :class:`GenerateConfig` or a generated dataset folder (its ``config.yaml``).
    Re-generated batches are cached on the instance.
    """

    def __init__(self, config: GenerateConfig | str | os.PathLike):
        if not isinstance(config, GenerateConfig):
            path = Path(config)
            path = path / "config.yaml" if path.is_dir() else path
            if not path.is_file():
                raise BranchPointError(f"{config}: no generation config.yaml there (the dataset's world is rebuilt "
                                       "from the config it was generated with)")
            config = load_config(GenerateConfig, str(path))
        if config.action_format != "waypoints":
            raise BranchPointError(f"action_format {config.action_format!r}: only waypoint actions can be rolled "
                                   "out (a controls row stores the first control, not the plan)")
        self.cfg = config
        self._batches: dict[int, tuple[dict, dict]] = {}  # batch -> (rows by id, BranchPoint by id)

    def _batch(self, b: int) -> tuple[dict, dict]:
        if b not in self._batches:
            points: dict = {}
            rows, _ = batches.generate_batch(self.cfg, b, branch_points=points)
            self._batches[b] = ({r["id"]: r for r in rows}, points)
        return self._batches[b]

    def branch_point(self, row: dict) -> batches.BranchPoint:
        """The re-generated branch point of ``row``, after checking the row is the one re-generated."""
        rid = row.get("id")
        cfg = self.cfg
        b, index = batch_of(rid, cfg.batch_size)
        if row.get("town", cfg.town) != cfg.town:
            raise BranchPointError(f"row {rid!r}: town {row.get('town')!r}, but the config generates {cfg.town!r}")
        if index >= cfg.num_samples:
            raise BranchPointError(f"row {rid!r}: sample index {index} is beyond the config's num_samples "
                                   f"{cfg.num_samples}")
        seed = int(np.random.SeedSequence([cfg.seed, b]).generate_state(1)[0])
        if "seed" in row and int(row["seed"]) != seed:
            raise BranchPointError(f"row {rid!r}: batch seed {row['seed']} is not batch {b}'s seed {seed} under the "
                                   f"config (seed {cfg.seed}, batch_size {cfg.batch_size}): another generation "
                                   "config made it")
        made, points = self._batch(b)
        if rid not in made:
            raise BranchPointError(f"row {rid!r}: re-generating batch {b} does not make this row (the config or "
                                   "the generator changed since it was written)")
        mine = made[rid]
        for key in WORLD_FINGERPRINT:
            if key in row and _differs(row[key], mine[key]):
                raise BranchPointError(f"row {rid!r}: its {key} differs from the re-generated row of batch {b} "
                                       "(the config or the generator changed since it was written)")
        return points[rid]

    def score(self, rows: Sequence[dict], actions: Sequence) -> list[dict]:
        """One record per row: ``actions[i]`` (a text, or 11 waypoint numbers) at row i's branch point,
        continued on its inferred junction branch (:func:`infer_turns`).

        Record: ``ok``, ``error`` (the parser's message when ``ok`` is False, every measure None
        then), ``risk`` (severity), ``level`` (risk.LEVELS), ``components`` (raw values),
        ``collision`` (any kind), ``collision_kind``, ``red_light``, ``stop_sign``, ``off_road``
        (beyond OFF_ROAD_M), ``min_ttc`` [s], ``turn`` (the branch it was continued on).
        """
        if len(rows) != len(actions):
            raise ValueError(f"score needs one action per row, got {len(rows)} rows and {len(actions)} actions")
        return [r[0] for r in self._score(rows, [[a] for a in actions], [[None] for _ in rows])]

    def score_candidates(self, rows: Sequence[dict], generated_turns: bool = True) -> list[list[dict]]:
        """Records of each row's own ``[chosen, *rejected]`` actions, continued on the branches generation
        used (``generated_turns``; False: inferred like any other action)."""
        acts = [[row["chosen_action"], *row["rejected_actions"]] for row in rows]
        turns = [list(self.branch_point(r).turns) if generated_turns else [None] * len(a) for r, a in zip(rows, acts)]
        return self._score(rows, acts, turns)

    def _score(self, rows, per_row: list[list], turn_rows: list[list]) -> list[list[dict]]:
        out: list[list[dict | None]] = [[None] * len(a) for a in per_row]
        groups: dict[tuple[int, float], list] = {}
        for i, (row, acts) in enumerate(zip(rows, per_row)):
            point = self.branch_point(row)
            for j, act in enumerate(acts):
                numbers, error = _numbers(act)
                if numbers is None:
                    out[i][j] = _unscored(error)
                    continue
                groups.setdefault((id(point.branches), point.horizon), []).append((i, j, numbers, turn_rows[i][j]))
        for items in groups.values():
            self._score_group(rows, items, out)
        return out

    def _score_group(self, rows, items, out) -> None:
        points = [self.branch_point(rows[i]) for i, _, _, _ in items]
        br = points[0].branches
        sub = batches.take_branches(br, np.array([p.index for p in points]))
        acts = round_action(np.stack([n for _, _, n, _ in items])[:, None, :], "waypoints")
        inferred = infer_turns(sub.scenes, sub.state, acts)
        turn = np.array([[inferred[k, 0] if t is None else int(t)] for k, (_, _, _, t) in enumerate(items)])
        paths = sub.scenes.path_of(turn)
        ref = np.array([[p.expert_progress] for p in points])
        horizons = np.array([p.horizon for p in points])
        _, comp, sev, lev, _, _ = batches.scored(sub, acts, self.cfg, ref, horizons, paths)
        for k, (i, j, _, _) in enumerate(items):
            c = {name: float(v[k, 0]) for name, v in comp.items()}
            hit = [kind for kind in COLLISION_KINDS if c[f"collision_{kind}"] > 0]
            out[i][j] = {"ok": True, "error": None, "risk": float(sev[k, 0]), "level": risk.LEVELS[int(lev[k, 0])],
                         "components": c, "collision": bool(hit), "collision_kind": hit[0] if hit else None,
                         "red_light": c["red_light"] > 0, "stop_sign": c["stop_sign"] > 0,
                         "off_road": c["off_road"] > OFF_ROAD_M, "min_ttc": c["min_ttc"], "turn": int(turn[k, 0])}


def score_actions(rows: Sequence[dict], actions: Sequence, config: GenerateConfig | str | os.PathLike) -> list[dict]:
    """:meth:`BranchPointScorer.score` with a scorer for ``config`` (a GenerateConfig or dataset folder)."""
    return BranchPointScorer(config).score(rows, actions)


def _numbers(action) -> tuple[np.ndarray | None, str | None]:
    if isinstance(action, str) or action is None:
        try:
            return parse_action(action or ""), None
        except ValueError as err:
            return None, str(err)
    a = np.asarray(action, dtype=float).reshape(-1)
    if a.shape != (ACTION_SIZE["waypoints"],) or not np.all(np.isfinite(a)):
        return None, f"an action has {ACTION_SIZE['waypoints']} finite numbers, got {a.tolist()}"
    return a, None


def _unscored(error: str) -> dict:
    return {"ok": False, "error": error, "risk": None, "level": None, "components": None, "collision": None,
            "collision_kind": None, "red_light": None, "stop_sign": None, "off_road": None, "min_ttc": None,
            "turn": None}


def _differs(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return a != b
    try:
        return not np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0.0, atol=1e-9)
    except (TypeError, ValueError):
        return a != b
