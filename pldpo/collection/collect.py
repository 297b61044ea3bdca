"""On-policy collection: the policy drives routes in the one world; its branch points are ranked there.

    pldpo collect --policy runs/demo/pretrain/model --config configs/data/town01.yaml --num-samples 2000 \\
        --seed 0 --out runs/on-policy-1

**Drives.** A batch b (all randomness from ``SeedSequence([seed, b, COLLECT_STREAM])``) draws
``collect.runs`` routes of the town (route index among ``num_routes``, a weather preset, a traffic seed) and
lets the policy drive them closed loop in one ``data_gen.sim.route_drive.RouteDrive``: its greedy action text
from the observation rendered in ``collect.drive_condition``, re-queried every 0.5 s and tracked like any
action (``pldpo.evaluation.agents.PolicyAgent``, the closed-loop evaluation's agent). Routes that end
(completed, blocked, deviating) before the batch has its rows are replaced by fresh ones.

**Branch points.** At each policy query (every 0.5 s) a run's current world state is classified
(``scenario.classify``: the row's scene type) and becomes a branch point with probability 0.5 s / the mean
gap: ``collect.branch_every_s`` in a normal scene, ``collect.hazard_every_s`` in any other, wherever the policy
has taken it: off its lane, late at a stop line, standing.  With ``collect.scene_mix=data`` a picked state of
type t is taken only while the batch's branch points of type t number fewer than share_t · (all taken + 1),
share_t the data config's ``scene_mix`` over the types its drives have met (the runs in random order), so the
rows follow the generated data's mix where the drives offer enough states of each type; a batch takes at least
``collect.min_take_share`` of the picked states, so a type met too rarely does not stall it.
The state is copied (the drive goes on) and rendered in the row's text condition (``prompt_condition``,
``mixed`` by the row id as in ``generate``). The policy samples ``collect.policy_samples`` actions from that
prompt (temperature ``collect.temperature``); the samples, the expert's action from the same state and the
perturbation families are rolled out and ranked by ``data_gen.generation.on_policy`` (chosen:
``collect.chosen`` = expert | lowest_risk).

**Output.** The layout of ``generate`` (``data_gen.schema.dataset_io``: ``config.yaml``, per-batch chunks,
the saved dataset, ``summary.json``) plus ``collect.json`` (the collection settings and the policy's run
id); rows keep the dataset schema and add the on-policy columns. A killed run resumes from its finished
batches when rerun with the same arguments and policy; another run's folder, or a folder pldpo did not
make, is refused. Batches run one after another in this process (the policy is one model).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import datasets
import numpy as np
from tqdm import tqdm

from data_gen.generation.batches import make_row, prompt_condition_of
from data_gen.generation.generate import prepare_output_dir
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.label_checks import checks_to_json, consistency_checks, label_check_rows
from data_gen.generation.on_policy import (
    ON_POLICY_FAMILIES,
    POLICY,
    branches_of,
    parse_samples,
    rank_branch_points,
)
from data_gen.narration import render
from data_gen.output_dir import output_lock
from data_gen.schema import dataset_io
from data_gen.sim.route_drive import RouteDrive
from data_gen.sim.scenario import classify, snapshot
from data_gen.sim.scene_batch import PHASES, SCENE_TYPES
from data_gen.sim.simulator import DT
from data_gen.sim.world import REPLAN_STEPS
from pldpo.collection.config import CollectConfig
from pldpo.collection.policy_source import PolicySource, resolve_policy
from pldpo.evaluation.agents import LMGenerator, PolicyAgent
from pldpo.evaluation.closed_loop import RouteConfig
from pldpo.policy import generate_texts, load_policy
from pldpo_core.config import ConfigError, to_dict

__all__ = ["LMPolicy", "collect_batch", "collect_dataset", "format_summary", "COLLECT_STREAM"]

COLLECT_STREAM = 27  # third SeedSequence word of a collection batch: never one of generate's batch streams
MAX_WAVES = 50  # route waves a batch may drive before it stops short of its rows
QUERY_PERIOD_S = REPLAN_STEPS * DT  # [s] between two policy queries: the chance to take a branch point
NORMAL = SCENE_TYPES.index("normal")


class LMPolicy:
    """A causal-LM policy: greedy texts to drive, sampled texts at branch points (``pldpo.policy.generate_texts``).

    ``ccfg``: the settings it reads (``temperature``, ``top_p``, ``max_new_tokens``, ``batch_size``): a
    CollectConfig, or ``pldpo import-lmdrive``'s ``LMDrivePolicyConfig``, which samples the same way."""

    def __init__(self, src: PolicySource, ccfg: CollectConfig):
        self.model, self.tokenizer = load_policy(src.model, src.adapter)
        self.run_id, self.ccfg = src.run_id, ccfg
        self.greedy = LMGenerator(self.model, self.tokenizer, max_new_tokens=ccfg.max_new_tokens,
                                  batch_size=ccfg.batch_size)

    def sample(self, prompts: list[str], num: int, seed: int) -> list[list[str]]:
        c = self.ccfg
        texts = generate_texts(self.model, self.tokenizer, prompts, max_new_tokens=c.max_new_tokens,
                               batch_size=c.batch_size, temperature=c.temperature, top_p=c.top_p, num_samples=num,
                               seed=seed)
        return [texts[i * num:(i + 1) * num] for i in range(len(prompts))]


class _Batch:
    """The rows of one collection batch as its branch points are taken (``collect_batch``)."""

    def __init__(self, policy, cfg: GenerateConfig, ccfg: CollectConfig, index: int, wanted: int):
        seq = np.random.SeedSequence([cfg.seed, index, COLLECT_STREAM])
        self.rng, self.seed = np.random.default_rng(seq), int(seq.generate_state(1)[0])
        self.policy, self.cfg, self.ccfg, self.index, self.wanted = policy, cfg, ccfg, index, wanted
        self.rows: list[dict] = []
        self.stats: Counter = Counter()
        self.points = 0
        self.taken = np.zeros(len(SCENE_TYPES), int)  # scene_mix=data: branch points taken so far, by scene type
        self.met = np.zeros(len(SCENE_TYPES), bool)  # scene types the batch's drives have met at a query
        self.picked = 0  # states the rates picked so far (scene_mix=data takes some of them)

    def due(self, drive: RouteDrive) -> tuple[np.ndarray, np.ndarray]:
        """(runs whose state is a branch point now, their scene types): each active run with probability
        QUERY_PERIOD_S / its scene type's mean gap (``branch_every_s`` normal, ``hazard_every_s`` otherwise)."""
        c = self.ccfg
        label = classify(snapshot(drive.world.scenes, drive.world.state))
        every = np.where(label == NORMAL, c.branch_every_s, c.hazard_every_s)
        idx = picked = np.flatnonzero(drive.active & (self.rng.random(drive.B) < QUERY_PERIOD_S / every))
        if c.scene_mix == "data":
            self.met[label[drive.active]] = True
            idx = self._under_quota(self.rng.permutation(idx), label)
            self.picked += len(picked)
            np.add.at(self.taken, label[idx], 1)
        return idx, label[idx]

    def _under_quota(self, idx: np.ndarray, label: np.ndarray) -> np.ndarray:
        """The runs of ``idx`` (in this order) whose scene type t is under its quota when reached:
        taken_t < share_t · (taken + 1), share_t the data config's ``scene_mix`` renormalised over the types met so
        far (the shares of those sum to 1, so one of them is always under its quota).  Where a type under its
        quota is met too rarely to let the others in, a state over its quota is taken while the batch has taken
        fewer than ``collect.min_take_share`` of the states picked so far, so a batch never stalls."""
        share = np.where(self.met, self.cfg.shares(), 0.0)
        share, taken, keep = share / share.sum(), self.taken.copy(), []
        total = int(taken.sum())
        for n, b in enumerate(idx, start=self.picked + 1):
            t = label[b]
            if taken[t] < share[t] * (total + 1) or total < self.ccfg.min_take_share * n:
                taken[t] += 1
                total += 1
                keep.append(b)
        return np.sort(np.asarray(keep, int))

    def branch(self, drive: RouteDrive, idx: np.ndarray, label: np.ndarray) -> None:
        """Rank the branch points of runs ``idx`` (scene types ``label``) of ``drive`` now; append their rows."""
        cfg, ccfg = self.cfg, self.ccfg
        br = branches_of(drive.world.scenes, drive.world.state, drive.yaw_rate, idx)
        dicts = br.snap.to_dicts(yaw_rate=br.yaw_rate)
        ids = [f"{cfg.town}-r{drive.runs[b][0].index:03d}-it{ccfg.iteration}-{self.index:05d}.{self.points + k:04d}"
               for k, b in enumerate(idx)]
        self.points += len(idx)
        prompts = [render(d, prompt_condition_of(i, cfg.prompt_condition)).text for d, i in zip(dicts, ids)]
        texts = self.policy.sample(prompts, ccfg.policy_samples, self.seed + self.points)
        actions, ok = parse_samples(texts, ccfg.policy_samples)
        self.stats.update(branch_points=len(idx), policy_samples=ok.size, policy_unparsed=int((~ok).sum()))
        phase = br.snap.phase_at(br.snap.ego_s)
        for r in rank_branch_points(self.rng, br, label, actions, ok, cfg, ccfg.chosen):
            if r is None:
                self.stats["no_riskier_candidate"] += 1
                continue
            if len(self.rows) >= self.wanted:
                break
            b, t = int(idx[r.index]), SCENE_TYPES[int(label[r.index])]
            d = {"scene": dicts[r.index], "type": int(label[r.index]), "need": cfg.rejected_k[t],
                 "route": int(drive.runs[b][0].index), "chosen": r.chosen, "rejected": r.rejected,
                 "branch_time_s": round(float(drive.world.state.t), 2), "route_s": round(float(drive.route_s[b]), 1),
                 "phase": PHASES[int(phase[r.index])]}
            row = make_row(cfg, ids[r.index], self.seed, d, self.stats, ON_POLICY_FAMILIES)
            src = lambda fam: "policy" if fam == POLICY else "expert"  # noqa: E731
            row.update(source=[src(r.chosen_family)] + [src(a.family) for a in r.rejected], chosen_rule=ccfg.chosen,
                       chosen_family=ON_POLICY_FAMILIES[r.chosen_family],
                       lowest_family=ON_POLICY_FAMILIES[r.lowest_family], expert_risk=round(r.expert_risk, 6),
                       policy_risk=[round(v, 6) for v in r.policy_risk],
                       route_lateral_m=round(float(drive.ed[b]), 2), iteration=ccfg.iteration,
                       policy_run=self.policy.run_id)
            self.stats.update({f"chosen_family:{row['chosen_family']}": 1, "policy_equal_expert": r.policy_equal_expert})
            self.rows.append(row)

    def drive_wave(self) -> None:
        """One wave of ``collect.runs`` routes driven by the policy until they end or the batch is full."""
        cfg, ccfg, rng = self.cfg, self.ccfg, self.rng
        runs = [(RouteConfig(name=f"b{self.index}-{j}", town=cfg.town, index=int(rng.integers(cfg.num_routes)),
                             weather=ccfg.weathers[int(rng.integers(len(ccfg.weathers)))],
                             length_m=ccfg.route_length_m, seed=int(rng.integers(2**31))), 0)
                for j in range(ccfg.runs)]
        drive = RouteDrive(runs)
        agent = PolicyAgent(self.policy.greedy, ccfg.drive_condition, period=REPLAN_STEPS)
        agent.reset(drive)
        step = 0
        while not drive.done and len(self.rows) < self.wanted:
            if step % REPLAN_STEPS == 0:
                idx, label = self.due(drive)
                if len(idx):
                    self.branch(drive, idx, label)
            drive.step(agent.controls(drive))
            agent.after_step(drive)
            step += 1
        self.stats.update(drive_seconds=round(float(drive.world.state.t), 2), routes=drive.B)


def collect_batch(policy, cfg: GenerateConfig, ccfg: CollectConfig, batch_index: int) -> tuple[list[dict], dict]:
    """Rows and statistics of collection batch ``batch_index`` (module doc)."""
    wanted = min(cfg.batch_size, cfg.num_samples - batch_index * cfg.batch_size)
    if wanted <= 0:
        raise ValueError(f"batch {batch_index} is beyond num_samples={cfg.num_samples}")
    batch = _Batch(policy, cfg, ccfg, batch_index, wanted)
    for _ in range(MAX_WAVES):
        if len(batch.rows) >= wanted:
            break
        batch.drive_wave()
    batch.stats["samples"] = len(batch.rows)
    batch.stats["short_samples"] = wanted - len(batch.rows)
    return batch.rows, dict(batch.stats)


def collect_dataset(cfg: GenerateConfig, ccfg: CollectConfig, policy, out: str | Path, *, overwrite: bool = False,
                    progress: bool = True, inputs: tuple = ()) -> dict:
    """Collect (or resume) ``cfg.num_samples`` on-policy rows into ``out``; returns the summary.

    ``policy``: a folder (``policy_source.resolve_policy``, loaded as :class:`LMPolicy`), or an object with ``run_id``, ``greedy(prompts) -> texts`` and
    ``sample(prompts, num, seed) -> [texts per prompt]``."""
    if cfg.action_format != "waypoints":
        raise ConfigError([f"action_format {cfg.action_format!r}: collection rolls out the policy's waypoint "
                           "actions; use action_format=waypoints"])
    src = resolve_policy(str(policy)) if isinstance(policy, (str, Path)) else None
    out = Path(out)
    with output_lock(out, "pldpo collect", "--out"):  # one writer per folder (data_gen.output_dir)
        prepare_output_dir(out, cfg, {"collect": to_dict(ccfg), "policy_run": policy.run_id if src is None
                                      else src.run_id}, overwrite, inputs, run_file="collect.json")
        policy = policy if src is None else LMPolicy(src, ccfg)  # the model is loaded once the folder is accepted
        return _collect_into(out, cfg, ccfg, policy, progress)


def _collect_into(out: Path, cfg: GenerateConfig, ccfg: CollectConfig, policy, progress: bool) -> dict:
    """The batches not written yet, then the dataset and its summary, into the accepted (locked) ``out``."""
    batches = range(-(-cfg.num_samples // cfg.batch_size))
    todo = [b for b in batches if not dataset_io.chunk_done(out, b)]
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), unit="batch", desc="collect") if progress else None
    made = 0
    for b in todo:
        rows, stats = collect_batch(policy, cfg, ccfg, b)
        dataset_io.write_chunk(out, b, rows, stats)
        made += len(rows)
        bar and bar.update(1)
    bar and bar.close()
    seconds = time.perf_counter() - t0
    rows, stats = dataset_io.read_chunks(out, batches)
    if not rows:
        raise ValueError(f"collection into {out} made no rows: no branch point had a candidate riskier than the "
                         "chosen one")
    quiet = not progress and datasets.is_progress_bar_enabled()
    if quiet:
        datasets.disable_progress_bars()
    try:
        dataset_io.save_dataset(dataset_io.rows_to_dataset(rows), out)
    finally:
        if quiet:
            datasets.enable_progress_bars()
    summary = summarise(stats, rows, policy.run_id, resumed_batches=len(batches) - len(todo),
                        collected_samples=made, collect_seconds=round(seconds, 2))
    dataset_io.atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def summarise(stats: Counter, rows: list[dict], run_id: str, **extra) -> dict:
    """Run summary: counts, the chosen candidates' families, the policy's samples, the label checks."""
    n = max(len(rows), 1)
    secs = extra.get("collect_seconds", 0.0)
    checked, checked_rows = label_check_rows(rows)
    return {
        "samples": len(rows), "policy_run": run_id,
        "scene_type_share": {t: round(stats.get(f"type:{t}", 0) / n, 4) for t in SCENE_TYPES},
        "k_distribution": {k.split(":")[1]: v for k, v in sorted(stats.items()) if k.startswith("k:")},
        "chosen_family": {k.split(":")[1]: v for k, v in sorted(stats.items()) if k.startswith("chosen_family:")},
        **{k: stats.get(k, 0) for k in ("branch_points", "no_riskier_candidate", "policy_samples", "policy_unparsed",
                                        "policy_equal_expert", "short_samples", "routes")},
        "drive_seconds": round(stats.get("drive_seconds", 0.0), 1),
        "samples_per_second": round(extra.get("collected_samples", 0) / secs, 2) if secs > 0 else None,
        **extra, "label_checks": checks_to_json(consistency_checks(checked)), "label_checks_rows": checked_rows,
    }


def format_summary(s: dict) -> str:
    """Human-readable summary printed by ``pldpo collect``."""
    return "\n".join([
        f"samples: {s['samples']} from {s['branch_points']} branch points on {s['routes']} routes "
        f"({s['drive_seconds']} s driven; {s['collect_seconds']} s, {s['samples_per_second']} samples/s collecting)",
        f"policy {s['policy_run']}: {s['policy_samples']} samples, {s['policy_unparsed']} unparsable, "
        f"{s['policy_equal_expert']} equal to the expert's action; chosen families {s['chosen_family']}",
        f"scene types: {s['scene_type_share']}; K distribution {s['k_distribution']}; "
        f"branch points without a riskier candidate: {s['no_riskier_candidate']}; short of rows: {s['short_samples']}"])
