"""The paper's experiment in miniature: objectives side by side, text conditions, supervisor and noise.

    pldpo experiment --config configs/experiments/miniature.yaml --out runs/experiment   # ~25 min on 2 idle cores
    pldpo experiment --config configs/experiments/miniature.yaml --out runs/exp-quick --quick   # seconds
    pldpo experiment --config configs/experiments/miniature.yaml --out runs/experiment \\
        objectives.max_steps=300 closed_loop.repetitions=3

Every objective is trained on the same data, for the same steps, with the same seed, as a
LoRA run on top of one shared full-parameter pretrained base policy, and measured on the
same fresh scenes (a test dataset of another seed), so every difference can be taken per
row and bootstrapped over rows (``pldpo.evaluation.paired_stats``). Stages, each under ``OUT/<stage>/``
and skipped when its ``stage.json`` key (a hash of its settings and of every stage it
reads; ``pldpo.demo.Stage``) matches:

1. ``data``            — town01 preference data (one seed), a test dataset (seed + 1000) and the base
                         policy's own driving data (``data.pretrain_samples`` rows of seed + 2000)
2. ``tiny_model``      — digit tokenizer + small Llama (``pldpo.training.tiny_model``)
3. ``pretrain``        — full-parameter NLL pretraining on the driving data, the demo's recipe (the
                         stand-in for LMDrive's own training): the base policy shared by all objectives
4. ``obj-<name>``      — one LoRA run per objective (:data:`OBJECTIVES`): SFT only; pairwise DPO
                         (``loss.type=dpo_pairs``, λ = 0); PL-DPO (λ = 0); PL-DPO + λ·NLL with the
                         scene-adaptive β table; PL-DPO + λ·NLL with one fixed β for every scene type;
                         the preference objectives share one reference log-prob cache (``OUT/ref_cache``)
5. ``closed_loop``     — the ten configurations of ``pldpo.evaluation.experiments`` for the PL-DPO-NLL adapter
                         vs the base policy on the same routes, seeds and repetitions (the paper's protocol),
                         a second run on disjoint seeds, route pictures; run before the checks
6. ``check-<name>``    — per policy (``base`` = the pretrained model, and every objective): greedy
                         generated actions on the test rows under each text condition and each
                         perception-noise level (``pldpo.evaluation.action_check``; per-row records kept for
                         the paired statistics), and the implicit-reward ranking metrics on the
                         training data's held-out split (``pldpo.evaluation.offline_eval``)
7. ``report.md``       — tables, paired differences with 95 % CIs, plots (rebuilt every run)

Generated-action *risk*: every generated action is rolled out in the world from its test row's
branch point and scored exactly like the data's candidates (``data_gen.generation.action_risk``: the row's
batch is re-generated from the test dataset's config and the row checked against it); per policy
× condition × noise level × scene type the report gives mean risk, collision / red-light /
off-road rates (over the actions that parse) and the parse failures (not scored), the expert's
chosen action as the reference, and paired CIs of the risk differences.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from data_gen.schema.vocab import TEXT_CONDITIONS, VISION_ONLY
from data_gen.sim.towns import TOWNS
from pldpo import CONFIGS
from pldpo.demo import (
    DEMO_MODEL,
    TEST_SEED_OFFSET,
    DemoConfig,
    DemoData,
    DemoStage,
    DemoVision,
    Stage,
    _final_metrics,
    _key,
    _stage_tiny_model,
    _train,
    threads_problems,
    train_vision_policy,
    use_threads,
)
from pldpo.evaluation.action_check import TABLE_COLUMNS, metric_cells
from pldpo.evaluation.paired_stats import NOT_DISTINGUISHABLE, paired_summary
from pldpo.training.config import PAPER_BETA_BY_SCENE
from pldpo.training.tiny_model import TinyModelSpec
from pldpo_core.config import load_config, save_config, to_dict
from pldpo_core.plots import pyplot, save_figure

__all__ = ["ExperimentConfig", "OBJECTIVES", "QUICK", "run_experiment", "row_records", "paired_rows",
           "offline_paired"]

#: objective id -> (label, training stage, loss.type, uses λ, fixed β). "base" is the pretrained model itself.
OBJECTIVES: dict[str, tuple[str, str, str, bool, bool]] = {
    "sft": ("SFT only", "sft", "pl", False, False),
    "dpo_pairs": ("pairwise DPO", "pldpo", "dpo_pairs", False, False),
    "pl": ("PL-DPO", "pldpo", "pl", False, False),
    "pl_nll": ("PL-DPO-NLL (scene-adaptive β)", "pldpo", "pl", True, False),
    "pl_nll_fixed_beta": ("PL-DPO-NLL, fixed β", "pldpo", "pl", True, True),
    "pl_nll_negatives": ("PL-DPO-NLL + policy negatives", "pldpo", "pl", True, False),
}
#: objectives trained on the dataset with the base policy's own riskier greedy actions added as rejected
#: candidates (``pldpo.training.policy_negatives``: the "negatives" stage), the others on the generated dataset
POLICY_NEGATIVE_OBJECTIVES = ("pl_nll_negatives",)
BASE = "base"
#: the vision policy (``vision`` section): LoRA SFT + a BEV encoder, checked under ``vision.conditions``
VISION = "vision"
VISION_LABEL = "vision SFT (LoRA + BEV encoder)"
#: the objective whose adapter drives the closed-loop configurations ("pldpo*")
CLOSED_LOOP_OBJECTIVE = "pl_nll"

#: offline paired comparisons (A, B, condition, label): A − B per test row under one text condition
#: (condition None = the first of ``conditions_compare``)
OBJECTIVE_COMPARISONS: tuple[tuple[str, str, str], ...] = (
    ("pl_nll", "sft", "PL-DPO-NLL − SFT"),
    ("pl", "dpo_pairs", "PL − pairwise DPO"),
    ("pl_nll", "pl", "+NLL − without (PL)"),
    ("pl_nll", "pl_nll_fixed_beta", "scene-adaptive β − fixed β"),
    ("pl_nll_negatives", "sft", "PL-DPO-NLL + policy negatives − SFT"),
    ("pl_nll_negatives", "pl_nll", "policy negatives − without (PL-DPO-NLL)"),
    ("sft", BASE, "SFT − base"),
    ("pl_nll", BASE, "PL-DPO-NLL − base"),
    (VISION, "sft", "vision + csn − SFT (text only)"),
)
#: text-condition comparisons (A, B) made for every policy
CONDITION_COMPARISONS: tuple[tuple[str, str], ...] = (("csn", "flat"), ("csn", "template"), ("flat", "template"),
                                                      ("csn", VISION_ONLY))
#: per-row metrics compared: name -> higher is better
ROW_METRICS: dict[str, bool] = {"ade": False, "turn_hit": True, "stop_go_correct": True, "risk": False}
#: per-row outcomes of a generated action's rollout kept in the records (``data_gen.generation.action_risk`` names)
RISK_FIELDS = ("risk", "collision", "red_light", "off_road")
#: the expert's chosen action of each test row, scored like a policy's (the reference row of the risk tables)
EXPERT = "expert"
#: changes when the check stage measures something new, so that older check stages are redone
CHECK_VERSION = "risk-1"


@dataclass
class ExpObjectives:
    # objectives trained side by side (OBJECTIVES ids: sft, dpo_pairs, pl, pl_nll, pl_nll_fixed_beta,
    # pl_nll_negatives = pl_nll on the data with the base policy's own risky actions added as rejected)
    names: list[str] = field(default_factory=lambda: list(OBJECTIVES))
    # optimiser steps of every objective (the same for all)
    max_steps: int = 120
    # peak learning rate of every objective
    lr: float = 1.0e-3
    # samples per step
    batch_size: int = 8
    # training seed (data order, dropout, adapter init) of every objective
    seed: int = 0
    # λ of the "+NLL" objectives
    nll_weight: float = 0.1
    # reduction of their chosen-action NLL (loss.nll_reduction): mean over its tokens, or their sum. Sum: with the
    # mean, λ = 0.1 weighs each of the ~60 action tokens λ/60 and PL-DPO-NLL trained the same adapter as PL-DPO
    nll_reduction: str = "sum"
    # scene-adaptive β table (DESIGN §3)
    beta_by_scene: dict[str, float] = field(default_factory=lambda: dict(PAPER_BETA_BY_SCENE))
    # the fixed β of pl_nll_fixed_beta for every scene type (null = the mean of beta_by_scene)
    fixed_beta: float | None = None
    # policy negatives (pl_nll_negatives): only rows whose prompt_condition is listed get one (empty = every row)
    negatives_conditions: list[str] = field(default_factory=list)
    # the preference objectives read one reference log-prob cache (OUT/ref_cache, train.precompute_ref): the
    # reference is the same pretrained base for all of them, so its forward passes are made once, not per objective
    share_reference: bool = True

    def check(self) -> list[str]:
        problems = [f"names has unknown objective {n!r} (known: {', '.join(OBJECTIVES)})"
                    for n in self.names if n not in OBJECTIVES]
        if len(set(self.names)) != len(self.names):
            problems.append(f"names repeats an objective: {self.names}")
        problems += [f"{n} must be > 0" for n in ("max_steps", "lr", "batch_size") if getattr(self, n) <= 0]
        if self.nll_weight < 0:
            problems.append(f"nll_weight must be >= 0, got {self.nll_weight}")
        if self.nll_reduction not in ("mean", "sum"):
            problems.append(f"nll_reduction must be mean or sum, got {self.nll_reduction!r}")
        if self.fixed_beta is not None and not self.fixed_beta > 0:
            problems.append(f"fixed_beta must be > 0 or null, got {self.fixed_beta}")
        problems += [f"negatives_conditions has unknown condition {c!r} (known: {', '.join(TEXT_CONDITIONS)})"
                     for c in self.negatives_conditions if c not in TEXT_CONDITIONS]
        return problems

    def beta_fixed(self) -> float:
        return float(self.fixed_beta if self.fixed_beta is not None else np.mean(list(self.beta_by_scene.values())))


@dataclass
class ExpOffline:
    # text conditions of the generated-action check (template | flat | csn)
    conditions: list[str] = field(default_factory=lambda: ["template", "flat", "csn"])
    # the condition of the objective comparisons (PL-DPO-NLL − SFT, PL − DPO, ...)
    compare_condition: str = "csn"
    # test-dataset rows whose greedy action is generated per policy, condition and noise level (at most
    # data.test_samples); 2,400 fresh rows hold about 75 where the expert stops (3 % of rows)
    action_rows: int = 2400
    # the check refuses to run on fewer rows where the expert stops: stop/go needs them to decide
    min_stop_rows: int = 60
    # held-out training rows scored for the implicit-reward ranking metrics per condition (0 = skip them)
    ranking_rows: int = 100
    # generation batch (null = the decoder's default, pldpo.evaluation.action_check.generate_texts)
    batch_size: int | None = None
    # bootstrap resamples and seed of the paired CIs over rows
    bootstrap_resamples: int = 1000
    bootstrap_seed: int = 0

    def check(self) -> list[str]:
        problems = [] if self.compare_condition in self.conditions else [
            f"compare_condition {self.compare_condition!r} must be one of conditions {self.conditions}"]
        if self.action_rows < 2:
            problems.append(f"action_rows must be >= 2, got {self.action_rows}")
        if self.min_stop_rows < 0:
            problems.append(f"min_stop_rows must be >= 0, got {self.min_stop_rows}")
        return problems


@dataclass
class ExpNoise:
    # perception-noise levels: name -> [distance σ [m], speed ± [%], actor miss rate]; one must be clean [0, 0, 0]
    levels: dict[str, list[float]] = field(default_factory=lambda: {
        "clean": [0.0, 0.0, 0.0], "moderate": [1.0, 10.0, 0.1], "extreme": [3.0, 30.0, 0.3]})
    # text conditions checked under every noise level (the noise changes only the perceived actors)
    conditions: list[str] = field(default_factory=lambda: ["csn"])
    # policies in the ablation (base and OBJECTIVES ids; ones not trained are left out)
    policies: list[str] = field(default_factory=lambda: [BASE, "sft", "dpo_pairs", "pl_nll"])
    # noise seed (combined with each row's id)
    seed: int = 0

    def check(self) -> list[str]:
        problems = []
        for name, v in self.levels.items():
            if len(v) != 3:
                problems.append(f"levels.{name} must be [distance σ m, speed %, miss rate], got {v}")
            elif v[0] < 0 or not 0 <= v[1] <= 100 or not 0 <= v[2] <= 1:
                problems.append(f"levels.{name} out of range (σ >= 0, 0 <= % <= 100, 0 <= miss <= 1): {v}")
        if not any(len(v) == 3 and not any(v) for v in self.levels.values()):
            problems.append("levels must include a clean level [0, 0, 0] (the reference of the ablation)")
        return problems

    def ordered(self) -> list[str]:
        """Level names from the clean one (all zeros) to the noisiest (by σ, then speed %, then miss rate)."""
        return sorted(self.levels, key=lambda n: tuple(self.levels[n]))

    def config(self, name: str):
        from data_gen.narration import NoiseConfig

        sigma, pct, miss = self.levels[name]
        noise = NoiseConfig(distance_sigma_m=sigma, speed_noise_pct=pct, miss_rate=miss, seed=self.seed)
        return None if noise.is_identity else noise


@dataclass
class ExpClosedLoop:
    # configurations (pldpo.evaluation.experiments ids; "pldpo*" = the PL-DPO-NLL adapter, "base*" = the base policy)
    configurations: list[str] = field(default_factory=lambda: [
        "base", "base+csn", "base+flat", "base+semantic", "pldpo", "pldpo+ttc", "pldpo+semantic", "pldpo+csn",
        "pldpo+csn+semantic", "pldpo+flat"])
    # also drive the expert (upper reference) and a do-nothing agent (lower reference)
    references: bool = True
    # routes of configs/eval/paper16.yaml (names; empty = all 16, the paper's protocol)
    routes: list[str] = field(default_factory=list)
    # route length [m]
    route_length_m: float = 100.0
    # repetitions with distinct seeds (the paper: 5, so 80 paired runs per configuration)
    repetitions: int = 5
    # a second run of the configurations on route seeds + this offset (disjoint from the first set for offsets
    # in (0, 1000 − routes)), whose verdicts the report sets beside the first run's; 0 = no second run
    stability_seed_offset: int = 500
    # configurations whose runs in plot_towns are drawn as route pictures under closed_loop/routes/ (driven again
    # on those routes only, same seeds)
    plot_routes: list[str] = field(default_factory=lambda: ["base+csn", "pldpo+csn"])
    # the town families drawn (town05: where the base policy leaves the route on every drive)
    plot_towns: list[str] = field(default_factory=lambda: ["town05"])
    # policy query period [s]
    policy_period_s: float = 0.5
    # perception-noise level (ExpNoise.levels name) of the csn+noise condition
    noise_level: str = "moderate"
    # false = skip the closed loop
    enabled: bool = True

    def check(self) -> list[str]:
        problems = [] if self.repetitions >= 1 else [f"repetitions must be >= 1, got {self.repetitions}"]
        if not 0 <= self.stability_seed_offset < 1000 - 16:
            problems.append(f"stability_seed_offset must be in [0, 984) so the two seed sets are disjoint, "
                            f"got {self.stability_seed_offset}")
        unknown = [n for n in self.plot_routes if n not in self.configurations]
        if unknown:
            problems.append(f"plot_routes {unknown} are not in configurations {self.configurations}")
        towns = [t for t in self.plot_towns if t not in TOWNS]
        if towns:
            problems.append(f"plot_towns {towns} are not town families (known: {', '.join(TOWNS)})")
        return problems


@dataclass
class ExpData(DemoData):
    # rows of the base policy's own driving data (seed + PRETRAIN_SEED_OFFSET), which the pretrain stage and the
    # tokenizer learn from, apart from the preference data (num_samples rows) the objectives train on; 0 = pretrain
    # on the preference data. 12,000 as in the demo: its base policy meets the targets of "The base policy" (README)
    pretrain_samples: int = 12000

    def check(self) -> list[str]:
        return super().check() + ([] if self.pretrain_samples == 0 or self.pretrain_samples >= 50 else
                                  [f"pretrain_samples must be 0 or >= 50, got {self.pretrain_samples}"])


PRETRAIN_SEED_OFFSET = 2000  # the driving data's seed = data.seed + this (the test dataset's is + 1000)


@dataclass
class ExperimentConfig:
    data: ExpData = field(default_factory=lambda: ExpData(num_samples=2000, test_samples=2400))
    model: TinyModelSpec = field(default_factory=lambda: replace(DEMO_MODEL))
    # the demo's pretraining (steps, lr, batch, stop rows repeated)
    pretrain: DemoStage = field(default_factory=lambda: replace(DemoConfig().pretrain))
    objectives: ExpObjectives = field(default_factory=ExpObjectives)
    offline: ExpOffline = field(default_factory=ExpOffline)
    noise: ExpNoise = field(default_factory=ExpNoise)
    closed_loop: ExpClosedLoop = field(default_factory=ExpClosedLoop)
    # the vision policy: LoRA SFT + a BEV encoder from the base, checked under vision.conditions (csn text with the
    # prefix, and vision_only: the prefix alone); vision.max_steps=0 leaves it out
    vision: DemoVision = field(default_factory=DemoVision)
    # torch CPU threads of every stage, as the demo's ``threads`` (null = all cores; 1 on a machine shared with other
    # jobs, where OpenMP spin-waiting makes extra threads slower). Not part of any stage's key
    threads: int | None = None

    def check(self) -> list[str]:
        problems = threads_problems(self.threads)
        if self.closed_loop.noise_level not in self.noise.levels:
            problems.append(f"closed_loop.noise_level {self.closed_loop.noise_level!r} is not a noise.levels name")
        return problems


#: the reduced sizes of ``--quick`` (and of the test that runs the experiment): two objectives, seconds
QUICK = [
    "data.num_samples=120", "data.test_samples=30", "data.pretrain_samples=60", "model.hidden_size=32",
    "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64", "model.vocab_size=512", "pretrain.max_steps=6",
    "pretrain.batch_size=8", "objectives.names=[sft,pl_nll,pl_nll_negatives]", "objectives.max_steps=4",
    "objectives.batch_size=4", "offline.action_rows=12", "offline.min_stop_rows=0", "offline.ranking_rows=8", "offline.conditions=[flat,csn]",
    "noise.levels={clean: [0, 0, 0], extreme: [3.0, 30, 0.3]}", "noise.policies=[base,pl_nll]",
    "offline.bootstrap_resamples=200", "closed_loop.configurations=[base,pldpo]", "closed_loop.routes=[r00-town01]",
    "closed_loop.route_length_m=20", "closed_loop.repetitions=1", "closed_loop.policy_period_s=1.0",
    "closed_loop.references=false", "closed_loop.noise_level=extreme", "closed_loop.plot_routes=[pldpo]",
    "closed_loop.plot_towns=[town01]", "vision.max_steps=3", "vision.batch_size=4",
]


# --------------------------------------------------------------------------- #
# per-row records and paired statistics (pure)
# --------------------------------------------------------------------------- #
def row_records(texts, expert_actions, ego_speeds) -> list[dict]:
    """Per-row scores of generated action ``texts`` against the expert's numbers (``pldpo.evaluation.action_check`` rules).

    Each record: ``ok`` (parsed), ``ade`` / ``fde`` [m] (None when unparsed), ``turn_row`` and
    ``turn_hit`` (None off turn rows; an unparsed text on a turn row is a miss), ``stop_go_correct``
    (None when the ego does not move; an unparsed text is wrong).
    """
    from data_gen.schema.actions import NUM_WAYPOINTS, parse_action
    from pldpo.evaluation.action_check import (
        MOVING_SPEED,
        STOP_SPEED,
        TURN_HIT_M,
        TURN_LATERAL_M,
        waypoint_errors,
    )

    out = []
    for text, exp, ego in zip(texts, expert_actions, ego_speeds):
        exp = np.asarray(exp, dtype=float)
        try:
            gen = parse_action(text)
        except ValueError:
            gen = None
        w_exp = exp[:2 * NUM_WAYPOINTS].reshape(NUM_WAYPOINTS, 2)
        rec: dict = {"ok": gen is not None, "ade": None, "fde": None}
        if gen is not None:
            d = waypoint_errors(gen, exp)
            rec["ade"], rec["fde"] = float(d.mean()), float(d[-1])
        y_exp = w_exp[-1, 1]
        turn = abs(y_exp) > TURN_LATERAL_M
        rec["turn_row"] = bool(turn)
        y_gen = float(gen[2 * NUM_WAYPOINTS - 1]) if gen is not None else 0.0
        rec["turn_hit"] = (float(gen is not None and np.sign(y_gen) == np.sign(y_exp) and abs(y_gen) >= TURN_HIT_M)
                           if turn else None)
        if ego > MOVING_SPEED:
            stop_exp = exp[-1] <= STOP_SPEED
            rec["stop_go_correct"] = float(gen is not None and (gen[-1] <= STOP_SPEED) == stop_exp)
        else:
            rec["stop_go_correct"] = None
        out.append(rec)
    return out


def paired_rows(a: list[dict], b: list[dict], metric: str, *, higher_is_better: bool,
                names: tuple[str, str] = ("A", "B"), n_boot: int = 1000, seed: int = 0) -> dict | None:
    """Paired A − B of a per-row ``metric`` over the rows where both have a value; bootstrap over rows.

    ``a`` / ``b``: per-row records of the same rows in the same order (``row_records``). Returns
    ``pldpo.evaluation.paired_stats.paired_summary`` (mean, CI, half-width, MDE at 80 % power, verdict, means,
    n) or None without a common row.
    """
    if len(a) != len(b):
        raise ValueError(f"paired rows need the same rows on both sides, got {len(a)} and {len(b)}")
    pairs = [(x[metric], y[metric]) for x, y in zip(a, b) if x.get(metric) is not None and y.get(metric) is not None]
    if not pairs:
        return None
    va, vb = np.array(pairs, dtype=float).T
    return paired_summary(va, vb, metric, n_boot, seed, names=names, higher_is_better=higher_is_better)


def offline_paired(records: dict[str, dict[str, list[dict]]], compare_condition: str, n_boot: int = 1000,
                   seed: int = 0) -> list[dict]:
    """The offline paired differences of every :data:`OBJECTIVE_COMPARISONS` (under ``compare_condition``)
    and :data:`CONDITION_COMPARISONS` (for every policy) present in ``records[policy][condition]``."""
    out = []
    todo = [(a, b, compare_condition, compare_condition, label) for a, b, label in OBJECTIVE_COMPARISONS]
    todo += [(p, p, ca, cb, f"{ca} − {cb}") for p in records for ca, cb in CONDITION_COMPARISONS]
    for pa, pb, ca, cb, label in todo:
        if ca not in records.get(pa, {}) or cb not in records.get(pb, {}):
            continue
        names = (pa, pb) if pa != pb else (ca, cb)
        for metric, higher in ROW_METRICS.items():
            d = paired_rows(records[pa][ca], records[pb][cb], metric, higher_is_better=higher, names=names,
                            n_boot=n_boot, seed=seed)
            if d is not None:
                out.append({"label": label, "a": pa, "b": pb, "a_condition": ca, "b_condition": cb, **d})
    return out


# --------------------------------------------------------------------------- #
# the stages
# --------------------------------------------------------------------------- #
def _stage_data(cfg: ExperimentConfig, stage: Stage) -> None:
    from data_gen.generation.generate import format_summary, generate_dataset
    from data_gen.generation.generation_config import GenerateConfig

    d = cfg.data
    for name, n, seed in (("dataset", d.num_samples, d.seed), ("test", d.test_samples, d.seed + TEST_SEED_OFFSET),
                          ("pretrain", d.pretrain_samples, d.seed + PRETRAIN_SEED_OFFSET)):
        if not n:
            continue
        gen = load_config(GenerateConfig, CONFIGS / "data" / "town01.yaml",
                          [f"num_samples={n}", f"seed={seed}", "batch_size=128",
                           f"prompt_condition={cfg.data.prompt_condition}"])
        summary = generate_dataset(gen, stage.dir / name, overwrite=True, progress=name != "test")
        if name != "test":
            print(format_summary(summary))
    stage.finish()


def _stage_pretrain(cfg: ExperimentConfig, model_dir: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    st = cfg.pretrain
    summary = _train("pretrain_tiny_cpu.yaml", [
        f"model.name_or_path={model_dir}", f"data.path={data_dir}", f"train.output_dir={stage.dir}",
        *st.train_overrides(), "train.save_every=0", "train.eval_every=0", "eval.action_check_samples=0",
        f"train.cpu_threads={threads}"])
    stage.finish(summary=_final_metrics(summary))


def objective_overrides(name: str, o: ExpObjectives) -> tuple[str, list[str]]:
    """(train config file, overrides) of one objective; the shared settings are the caller's."""
    _, stage, loss_type, uses_nll, fixed = OBJECTIVES[name]
    beta = {s: o.beta_fixed() for s in o.beta_by_scene} if fixed else o.beta_by_scene
    flow = "{" + ", ".join(f"{s}: {b}" for s, b in beta.items()) + "}"
    overrides = [f"loss.type={loss_type}", f"loss.nll_weight={o.nll_weight if uses_nll else 0.0}",
                 f"loss.beta_by_scene={flow}"] + ([f"loss.nll_reduction={o.nll_reduction}"] if uses_nll else [])
    if stage == "sft":
        return "sft_tiny_cpu.yaml", overrides + ["train.merge_adapter=false"]
    return "tiny_cpu.yaml", overrides


def _stage_objective(name: str, cfg: ExperimentConfig, base: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    o = cfg.objectives
    config_file, overrides = objective_overrides(name, o)
    if o.share_reference and OBJECTIVES[name][1] == "pldpo":
        # the cache validates its own key (samples, base weights, numerics): a changed base recomputes it
        cache = "ref_cache-negatives" if name in POLICY_NEGATIVE_OBJECTIVES else "ref_cache"  # one per dataset
        overrides = overrides + ["train.precompute_ref=true", f"train.ref_cache_dir={stage.dir.parent / cache}"]
    summary = _train(config_file, overrides + [
        f"model.name_or_path={base}", f"data.path={data_dir}", f"train.output_dir={stage.dir}",
        f"train.max_steps={o.max_steps}", f"train.lr={o.lr}", f"train.per_device_batch_size={o.batch_size}",
        f"train.seed={o.seed}", "train.save_every=0", "train.eval_every=0", "eval.action_check_samples=0",
        f"train.cpu_threads={threads}"])
    stage.finish(summary=_final_metrics(summary), overrides=overrides)


def _stage_negatives(base: Path, data_dir: Path, conditions: list[str], stage: Stage) -> None:
    """The training dataset with the base policy's riskier greedy actions added (``policy_negatives``)."""
    from pldpo.training.policy_negatives import add_policy_negatives

    summary = add_policy_negatives(base, data_dir, stage.dir / "dataset", conditions=conditions or None)
    print(f"  policy negatives: {summary['added']} of {summary['asked']} rows asked ({summary['rows']} rows) got one "
          f"({summary['added_by_scene_type']}), {summary['unparsed']} unparsable; base policy's mean risk "
          f"{_num(summary['policy_mean_risk'], '.3f')}, expert's {summary['chosen_mean_risk']:.3f}", flush=True)
    stage.finish(**{k: v for k, v in summary.items() if k not in ("policy", "adapter", "source")})


def _stage_vision(cfg: ExperimentConfig, base: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    """The vision policy (``pldpo.demo.train_vision_policy``); its adapter is ``stage.dir/train/adapter``."""
    summary, changed, seconds = train_vision_policy(cfg.vision, base, data_dir, stage.dir, threads=threads)
    stage.finish(summary=_final_metrics(summary), vision_only_rows=changed, train_seconds=round(seconds, 1))


def _stage_check(policy: str, cfg: ExperimentConfig, base: Path, adapter: Path | None, data_dir: Path,
                 test_dir: Path, stage: Stage) -> None:
    """Generated actions (clean conditions + noise levels) and ranking metrics of one policy; a vision policy
    (``vision.json`` beside its adapter) gets each row's visual prefix and is checked under ``vision.conditions``."""
    from data_gen.generation.action_risk import BranchPointScorer
    from pldpo.evaluation.action_check import CHECK_COLUMNS, action_metrics, expert_stops, generate_texts
    from pldpo.training.data import load_rows
    from pldpo.training.vision import condition_prompts, load_vision_policy, row_prefix

    model, tok, encoder, ref_encoder = load_vision_policy(base, adapter)
    # the generation columns too: the risk scorer checks each row against its re-generated batch
    rows = load_rows(test_dir, (*CHECK_COLUMNS, "town", "seed", "chosen_risk", "rejected_risk", "rejected_actions"),
                     why=" (the generated-action check rolls actions out at the rows' branch points)")
    rows = rows[:cfg.offline.action_rows]
    stops = sum(expert_stops(r) for r in rows)
    if stops < cfg.offline.min_stop_rows:
        raise ValueError(f"the generated-action check reads {len(rows)} test rows of {test_dir} with {stops} rows "
                         f"where the expert stops, fewer than offline.min_stop_rows={cfg.offline.min_stop_rows}: raise "
                         f"data.test_samples and offline.action_rows (about 3 % of rows are stops)")
    scorer = BranchPointScorer(test_dir)
    try:
        scorer.branch_point(rows[0])
    except ValueError as err:
        raise ValueError(f"{err}. The test dataset {test_dir} cannot be re-generated by this code: delete "
                         f"{test_dir.parent} (the data stage) to make it again with the current generator") from err
    scenes = [r["scene"] for r in rows]
    ids = [r["id"] for r in rows]
    expert = [r["chosen_action"] for r in rows]
    types = [r["scene_type"] for r in rows]
    ego = [json.loads(s)["ego"]["speed"] for s in scenes]
    levels = cfg.noise.ordered()
    prefix = None if encoder is None else row_prefix(encoder, rows)  # (N, L, H), once per row
    todo = [(c, levels[0]) for c in (cfg.offline.conditions if encoder is None else cfg.vision.conditions)]
    if policy in cfg.noise.policies and encoder is None:
        todo += [(c, lv) for lv in levels[1:] for c in cfg.noise.conditions]
        todo += [(c, levels[0]) for c in cfg.noise.conditions if c not in cfg.offline.conditions]
    result: dict = {"policy": policy, "rows": len(rows), "ids": ids, "scene_types": types, "actions": {},
                    "records": {}, "texts": {}, "risk": {}}
    risk_seconds = 0.0
    if policy == BASE:  # the reference: the expert's chosen action, rolled out the same way
        t = time.perf_counter()
        records = [{k: r[k] for k in RISK_FIELDS} for r in scorer.score(rows, expert)]
        result["expert_records"], result["expert_risk"] = records, risk_metrics(records, types)
        risk_seconds += time.perf_counter() - t
    for cond, level in todo:
        key = cond if level == levels[0] else f"{cond}@{level}"
        prompts = condition_prompts(rows, cond, cfg.noise.config(level))
        texts = generate_texts(model, tok, prompts, batch_size=cfg.offline.batch_size, prefix_embeds=prefix)
        result["actions"][key] = action_metrics(texts, expert, types, ego, prompts)
        t = time.perf_counter()
        scored = scorer.score(rows, texts)  # an unparsable text is not rolled out: its risk fields are None
        risk_seconds += time.perf_counter() - t
        result["records"][key] = [{**rec, **{k: sc[k] for k in RISK_FIELDS}}
                                  for rec, sc in zip(row_records(texts, expert, ego), scored)]
        result["risk"][key] = risk_metrics(result["records"][key], types)
        result["texts"][key] = texts
        a, r = result["actions"][key]["all"], result["risk"][key]["all"]
        print(f"  {policy:>18} {key:>16}: parse {a['parse_rate']:.2f}  ADE {_num(a['ade'])}  "
              f"turn {_num(a['turn_acc'])}  stop/go {_num(a['stop_go_bal_acc'])}  risk {_num(r['risk'])}  "
              f"collision {_num(r['collision'])}", flush=True)
    result["risk_seconds"] = round(risk_seconds, 1)
    if adapter is not None and cfg.offline.ranking_rows > 0:
        from pldpo.evaluation.offline_eval import OfflineEvalSpec, evaluate_offline, load_eval_rows

        eval_rows = load_eval_rows(data_dir, eval_fraction=0.1, max_rows=cfg.offline.ranking_rows)
        spec = OfflineEvalSpec(conditions=list(cfg.offline.conditions), max_length=512, batch_size=16,
                               beta_by_scene=dict(cfg.objectives.beta_by_scene))
        result["ranking"] = evaluate_offline(model, tok, eval_rows, spec, encoder=encoder, ref_encoder=ref_encoder)
    (stage.dir / "check.json").write_text(json.dumps(result) + "\n")
    stage.finish()


def _stage_closed_loop(cfg: ExperimentConfig, base: Path, adapter: Path, stage: Stage) -> None:
    from pldpo.evaluation.agents import ExpertAgent, LMGenerator, NoopAgent
    from pldpo.evaluation.closed_loop import cut_routes, load_suite, run_suite
    from pldpo.evaluation.experiments import (
        result_row,
        run_configurations,
        select_configurations,
        stability,
        stability_table,
        write_experiment_outputs,
    )
    from pldpo.training.model import load_policy

    c = cfg.closed_loop
    suite = load_suite(str(CONFIGS / "eval" / "paper16.yaml"),
                       [f"policy_period_s={c.policy_period_s}", f"repetitions={c.repetitions}"])
    suite = cut_routes(suite, c.route_length_m)
    save_config(suite, stage.dir / "suite.yaml")
    configs = select_configurations(",".join(c.configurations))
    model, tok = load_policy(str(base), adapter_dir=str(adapter), dtype="float32")
    log: dict = {}
    routes = list(c.routes) or None
    def factory(use: bool):
        return LMGenerator(model, tok, use_adapter=use)

    rows = run_configurations(suite, configs, factory, routes=routes, noise=cfg.noise.config(c.noise_level),
                              progress=True, log=log)
    if c.references:
        for name, agent in (("expert", ExpertAgent()), ("noop", NoopAgent())):
            results = run_suite(suite, agent, routes=routes, progress=True)
            rows.append(result_row(name, results, suite, label=f"{name} (reference)"))
    title = f"Closed loop ({suite.name}, {c.route_length_m:.0f} m routes, {c.repetitions} repetitions)"
    first = write_experiment_outputs(rows, stage.dir, title=title)
    (stage.dir / "interventions.json").write_text(json.dumps(log, indent=1) + "\n")
    if c.stability_seed_offset:  # the same configurations on a disjoint seed set: do the verdicts hold?
        second = replace(suite, routes=[replace(r, seed=r.seed + c.stability_seed_offset) for r in suite.routes])
        rows2 = run_configurations(second, configs, factory, routes=routes, noise=cfg.noise.config(c.noise_level),
                                   progress=True)
        again = write_experiment_outputs(rows2, stage.dir / "second_seeds",
                                         title=f"{title}, route seeds + {c.stability_seed_offset}")
        table = stability(*(json.loads(paths["paired_json"].read_text()) for paths in (first, again)))
        (stage.dir / "stability.json").write_text(json.dumps(table, indent=1) + "\n")
        (stage.dir / "stability.md").write_text("\n".join(stability_table(table)) + "\n")
    drawn = [r.name for r in suite.routes if r.town in c.plot_towns and (routes is None or r.name in routes)]
    plotted = [x for x in configs if x.id in c.plot_routes]
    if drawn and plotted:  # route pictures: the same runs driven again with their record kept
        from pldpo.evaluation.route_plot import write_route_plots

        drives: dict = {}
        drawn_rows = run_configurations(suite, plotted, factory, routes=drawn, noise=cfg.noise.config(c.noise_level),
                                        drives=drives)
        for name, recorded in drives.items():
            write_route_plots(recorded, stage.dir / "routes", prefix=name)
        # the drawn runs' own scores (driven in a smaller batch, they may differ from the main run's by rounding)
        (stage.dir / "routes" / "results.json").write_text(json.dumps(drawn_rows, indent=1) + "\n")
    stage.finish()


# --------------------------------------------------------------------------- #
# report
# --------------------------------------------------------------------------- #
def risk_metrics(records: list[dict], scene_types: list[str]) -> dict[str, dict]:
    """Risk summary of per-row records (``row_records`` + ``RISK_FIELDS``), overall and per scene type:
    ``n`` rows, ``parse_failures`` (not rolled out, not in the means), ``risk`` (mean severity) and
    ``collision`` / ``red_light`` / ``off_road`` rates over the rows whose action parsed."""
    def group(recs):
        ok = [r for r in recs if r.get("risk") is not None]
        out = {"n": len(recs), "parse_failures": len(recs) - len(ok), "scored": len(ok)}
        out["risk"] = float(np.mean([r["risk"] for r in ok])) if ok else None
        for k in RISK_FIELDS[1:]:
            out[k] = float(np.mean([bool(r[k]) for r in ok])) if ok else None
        return out

    out = {"all": group(records)}
    for t in sorted(set(scene_types)):
        out[t] = group([r for r, s in zip(records, scene_types) if s == t])
    return out


def _num(v, fmt: str = ".2f") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _label(policy: str) -> str:
    return {BASE: "base (pretrained)", VISION: VISION_LABEL}.get(policy) or OBJECTIVES[policy][0]


def _plot_actions(checks: dict, conditions: list[str], out: Path) -> Path:
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / max(len(conditions), 1)
    x = np.arange(len(checks))
    for j, cond in enumerate(conditions):
        for ax, metric, name in ((axes[0], "ade", "ADE [m] (lower is better)"),
                                 (axes[1], "turn_acc", "turn accuracy (higher is better)")):
            vals = [(c["actions"].get(cond, {}).get("all", {}).get(metric) or np.nan) for c in checks.values()]
            ax.bar(x + (j - (len(conditions) - 1) / 2) * width, vals, width, label=cond)
            ax.set_ylabel(name)
    for ax in axes:
        ax.set_xticks(x, list(checks), rotation=30, ha="right", fontsize=8)
        ax.legend(fontsize=8)
    fig.suptitle("Generated actions on fresh scenes, per objective and text condition")
    path = save_figure(fig, out / "actions.png", dpi=110, tight_layout=True)
    return path


def _plot_scene_types(checks: dict, cond: str, out: Path) -> Path:
    plt = pyplot()

    groups = sorted({g for c in checks.values() for g in c["actions"].get(cond, {}) if g != "all"})
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(groups) + 2), 3.6))
    width = 0.8 / max(len(checks), 1)
    for j, (policy, c) in enumerate(checks.items()):
        vals = [(c["actions"].get(cond, {}).get(g, {}).get("ade") or np.nan) for g in groups]
        ax.bar(np.arange(len(groups)) + (j - (len(checks) - 1) / 2) * width, vals, width, label=policy)
    ax.set_xticks(np.arange(len(groups)), groups, fontsize=8)
    ax.set_ylabel("ADE [m]")
    ax.legend(fontsize=7)
    ax.set_title(f"Generated-action ADE per scene type ({cond} text)")
    path = save_figure(fig, out / "actions_by_scene_type.png", dpi=110, tight_layout=True)
    return path


def _plot_paired(paired: list[dict], metric: str, out: Path) -> Path | None:
    sel = [p for p in paired if p["metric"] == metric]
    if not sel:
        return None
    plt = pyplot()

    higher = ROW_METRICS[metric]
    y = np.arange(len(sel))[::-1]
    fig, ax = plt.subplots(figsize=(7, 0.32 * len(sel) + 1.4))
    ax.axvline(0.0, color="black", lw=0.8)
    for yi, p in zip(y, sel):
        good = p["ci_low"] > 0 if higher else p["ci_high"] < 0
        bad = p["ci_high"] < 0 if higher else p["ci_low"] > 0
        col = "#55A868" if good else "#C44E52" if bad else "#8C8C8C"
        ax.errorbar(p["mean"], yi, xerr=[[max(p["mean"] - p["ci_low"], 0)], [max(p["ci_high"] - p["mean"], 0)]],
                    fmt="o", color=col, capsize=3)
    ax.set_yticks(y, [f"{p['label']} ({_pair_name(p)})" for p in sel], fontsize=7)
    ax.set_xlabel(f"Δ {metric} (A − B), 95 % paired bootstrap CI over test rows; green = A better")
    path = save_figure(fig, out / f"paired_{metric}.png", dpi=110, tight_layout=True)
    return path


def _plot_noise(checks: dict, cfg: ExperimentConfig, out: Path) -> Path | None:
    cond = cfg.noise.conditions[0] if cfg.noise.conditions else None
    levels = cfg.noise.ordered()
    policies = [p for p in checks if p in cfg.noise.policies]
    if cond is None or not policies or len(levels) < 2:
        return None
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for policy in policies:
        acts = checks[policy]["actions"]
        keys = [cond if i == 0 else f"{cond}@{lv}" for i, lv in enumerate(levels)]
        for ax, metric in ((axes[0], "ade"), (axes[1], "stop_go_bal_acc")):
            ax.plot(levels, [(acts.get(k, {}).get("all", {}).get(metric) or np.nan) for k in keys], "o-",
                    label=policy)
            ax.set_ylabel(metric)
    for ax in axes:
        ax.set_xlabel("perception noise")
        ax.legend(fontsize=7)
    fig.suptitle(f"Noise ablation ({cond} text)")
    path = save_figure(fig, out / "noise.png", dpi=110, tight_layout=True)
    return path


def _pair_name(p: dict) -> str:
    if p["a"] == p["b"]:
        return f"{p['a']}: {p['a_condition']} − {p['b_condition']}"
    return f"{p['a']} − {p['b']}, {p['a_condition']}"


def _paired_table(paired: list[dict]) -> list[str]:
    lines = ["| difference | A − B | metric | mean A | mean B | Δ | 95 % CI | half-width | MDE (80 %) | rows | "
             "verdict |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for p in paired:
        mde = "–" if p.get("mde") is None else f"{p['mde']:.3f}"
        lines.append(f"| {p['label']} | {_pair_name(p)} | {p['metric']} | {p['a_mean']:.3f} | {p['b_mean']:.3f} | "
                     f"{p['mean']:+.3f} | [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] | {p['half_width']:.3f} | {mde} | "
                     f"{p['n']} | {p['verdict']} |")
    return lines


def _risk_section(cfg: ExperimentConfig, checks: dict, out: Path) -> list[str]:
    """The generated-action risk tables and plot (check stages' ``risk``; the base stage's expert reference)."""
    expert = checks.get(BASE, {}).get("expert_risk")
    lines = ["## Generated-action risk (rolled out in the world)", "",
             "Each generated action is rolled out from its test row's branch point (the row's batch re-generated "
             "from the test dataset's config, `data_gen.generation.action_risk`) for the scene type's horizon with the "
             "traffic reacting, and scored like the data's candidates (severity with the data's risk weights; "
             "after its last waypoint it follows the junction branch it ends on). Mean risk and the collision, "
             "red-light and off-road (> 0.5 m outside the drivable area) rates are over the actions that parse; "
             "the parse failures are not rolled out and are counted on their own. `expert` = the test rows' "
             "chosen action, scored the same way.", "",
             "| policy | condition | rows | parse failures | mean risk | collision | red light | off road |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]

    def cells(m):
        return (f"{m['n']} | {m['parse_failures']} | {_num(m['risk'], '.3f')} | {_num(m['collision'])} | "
                f"{_num(m['red_light'])} | {_num(m['off_road'])}")

    if expert:
        lines.append(f"| {EXPERT} | (chosen action) | {cells(expert['all'])} |")
    for policy, c in checks.items():
        for key, groups in c.get("risk", {}).items():
            lines.append(f"| {policy} | {key} | {cells(groups['all'])} |")
    groups = sorted({g for c in checks.values() for r in c.get("risk", {}).values() for g in r if g != "all"})
    lines += ["", "Per scene type: mean risk / collision rate (scored actions; parse failures in brackets when "
              "any)", "", "| policy | condition | " + " | ".join(groups) + " |", "|---|---|" + "---|" * len(groups)]

    def cell(m):
        if m is None:
            return "–"
        fail = f" [{m['parse_failures']} unparsed]" if m["parse_failures"] else ""
        return f"{_num(m['risk'], '.2f')} / {_num(m['collision'])} (n={m['n']}){fail}"

    if expert:
        lines.append(f"| {EXPERT} | (chosen action) | " + " | ".join(cell(expert.get(g)) for g in groups) + " |")
    for policy, c in checks.items():
        for key, r in c.get("risk", {}).items():
            lines.append(f"| {policy} | {key} | " + " | ".join(cell(r.get(g)) for g in groups) + " |")
    path = _plot_risk(checks, cfg.offline.conditions, out)
    if path is not None:
        lines += ["", f"![generated-action risk]({path.name})"]
    return lines + [""]


def _plot_risk(checks: dict, conditions: list[str], out: Path) -> Path | None:
    """Mean generated-action risk per scene type, one panel per text condition, one bar per policy (+ expert)."""
    expert = checks.get(BASE, {}).get("expert_risk")
    conds = [c for c in conditions if any(c in ch.get("risk", {}) for ch in checks.values())]
    if not conds:
        return None
    plt = pyplot()

    groups = ["all"] + sorted({g for ch in checks.values() for r in ch.get("risk", {}).values() for g in r
                               if g != "all"})
    series = [(p, {c: ch["risk"].get(c) for c in conds}) for p, ch in checks.items() if ch.get("risk")]
    if expert:
        series.append((EXPERT, {c: expert for c in conds}))
    fig, axes = plt.subplots(len(conds), 1, figsize=(max(7, 1.2 * len(groups) + 2), 2.8 * len(conds)), squeeze=False)
    width = 0.8 / max(len(series), 1)
    for ax, cond in zip(axes[:, 0], conds):
        for j, (name, by_cond) in enumerate(series):
            r = by_cond.get(cond) or {}
            vals = [(r.get(g) or {}).get("risk") for g in groups]
            ax.bar(np.arange(len(groups)) + (j - (len(series) - 1) / 2) * width,
                   [np.nan if v is None else v for v in vals], width, label=name,
                   color="black" if name == EXPERT else None)
        ax.set_xticks(np.arange(len(groups)), groups, fontsize=8)
        ax.set_ylabel("mean risk")
        ax.set_title(f"{cond} text", fontsize=9)
    axes[0, 0].legend(fontsize=7, ncol=min(len(series), 4))
    fig.suptitle("Generated-action risk per scene type (rolled out at the test rows' branch points; lower is safer)",
                 fontsize=10)
    path = save_figure(fig, out / "risk.png", dpi=110, tight_layout=True)
    return path


def _report(cfg: ExperimentConfig, out: Path, stages: dict[str, Stage], checks: dict, seconds: float) -> Path:
    o, off = cfg.objectives, cfg.offline
    lines = ["# pldpo experiment report", "",
             f"Every objective: LoRA on the same pretrained base, {o.max_steps} steps × {o.batch_size} samples at lr "
             f"{o.lr:g}, seed {o.seed}, λ = {o.nll_weight:g} for the +NLL objectives (their NLL: the {o.nll_reduction} "
             f"over the chosen action's tokens), fixed β = {o.beta_fixed():.3f}. "
             f"Generated actions on {checks[next(iter(checks))]['rows']} rows of a test dataset of seed "
             f"{cfg.data.seed + TEST_SEED_OFFSET} (no training scene). Wall time of this run: {seconds:.0f} s "
             f"(stages reused from an earlier run count 0); the stages' own times add up to "
             f"{sum(st.info().get('seconds', 0) for st in stages.values()):.0f} s.", ""]
    ds = json.loads((stages["data"].dir / "dataset" / "summary.json").read_text())
    shares = ", ".join(f"{t} {v:.1%}" for t, v in ds["scene_type_share"].items())
    lines += ["## Data", "", f"- {ds['samples']} town01 samples (seed {cfg.data.seed}); scene types: {shares}",
              f"- rejected per sample (K): {ds['k_distribution']}; mean chosen risk {ds['chosen_risk_mean']:.3f}",
              f"- test dataset: {cfg.data.test_samples} samples",
              "- the base policy's driving data (pretraining and tokenizer): " + (
                  f"{cfg.data.pretrain_samples} samples of seed {cfg.data.seed + PRETRAIN_SEED_OFFSET}, no scene "
                  f"of the preference data" if cfg.data.pretrain_samples else "the preference data")]
    if "negatives" in stages:
        ng = stages["negatives"].info()
        which = "every training row" if not o.negatives_conditions else (
            f"the training rows with {' / '.join(o.negatives_conditions)} prompts ({ng.get('asked')} of {ng.get('rows')})")
        lines.append(f"- policy negatives (`{', '.join(POLICY_NEGATIVE_OBJECTIVES)}`): the base policy's greedy action "
                     f"on {which}, rolled out at its branch point, is added as a rejected candidate where its risk "
                     f"exceeds the chosen one's by more than {ng.get('margin')}: {ng.get('added')} rows "
                     f"({ng.get('added_by_scene_type')}); the base policy's mean risk on those rows "
                     f"{_num(ng.get('policy_mean_risk'), '.3f')} against the expert's "
                     f"{_num(ng.get('chosen_mean_risk'), '.3f')}; {ng.get('unparsed')} unparsable actions")
    lines.append("")

    lines += ["## Training", "", "| stage | objective | steps | seconds | final held-out metrics |",
              "|---|---|---:|---:|---|"]
    for name, st in stages.items():
        if name != "pretrain" and not name.startswith("obj-"):
            continue
        info = st.info()
        s = info.get("summary", {})
        metrics = ", ".join(f"{k.split('/', 1)[1]}={v:.3g}" for k, v in s.items()
                            if k.count("/") == 1 and not k.endswith("/n"))
        label = "full-parameter NLL (base policy)" if name == "pretrain" else _label(name[4:])
        lines.append(f"| {name} | {label} | {s.get('steps', '?')} | {info.get('seconds')} | {metrics} |")

    lines += ["", "## Generated actions per objective × condition (fresh scenes, greedy)", "",
              "ADE / FDE [m] and speed MAE [m/s] against the expert (parsed rows), turn accuracy on rows whose "
              "expert turns, stop-vs-go balanced accuracy (also on rows whose prompt names a reason), each with its "
              "95 % interval; `cond@level` = under that perception-noise level.", "",
              "| policy | condition | " + " | ".join(TABLE_COLUMNS) + " |", "|---|---|" + "---:|" * len(TABLE_COLUMNS)]
    for policy, c in checks.items():
        for key, groups in c["actions"].items():
            lines.append(f"| {policy} | {key} | {metric_cells(groups['all'])} |")
    cc = off.compare_condition
    groups = sorted({g for c in checks.values() for g in c["actions"].get(cc, {}) if g != "all"})
    lines += ["", f"Per scene type ({cc} text): ADE [m] / turn accuracy / stop-go balanced accuracy", "",
              "| policy | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for policy, c in checks.items():
        cells = []
        for g in groups:
            m = c["actions"].get(cc, {}).get(g)
            cells.append("–" if m is None else f"{_num(m['ade'])} / {_num(m['turn_acc'])} / "
                                               f"{_num(m['stop_go_bal_acc'])} (n={m['n']})")
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    lines += ["", f"![actions]({_plot_actions(checks, off.conditions, out).name})",
              f"![actions by scene type]({_plot_scene_types(checks, cc, out).name})", ""]

    lines += _risk_section(cfg, checks, out)

    lines += ["## Ranking metrics of the implicit reward (held-out training rows)", "",
              "r_i = β_s (log πθ − log πref), reference = the pretrained base (adapter off); "
              "for SFT the rewards measure what SFT moved.", "",
              "| objective | condition | n | top-1 | full order | Kendall τ | margin | expert NLL |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for policy, c in checks.items():
        for cond, g in (c.get("ranking") or {}).get("conditions", {}).items():
            m = g["all"]
            lines.append(f"| {policy} | {cond} | {int(m['n'])} | {m['top1']:.3f} | {m['full_order']:.3f} | "
                         f"{m['kendall_tau']:.3f} | {m['margin']:.3f} | {m['expert_nll']:.3f} |")

    records = {p: c["records"] for p, c in checks.items()}
    paired = offline_paired(records, cc, off.bootstrap_resamples, off.bootstrap_seed)
    (out / "paired_offline.json").write_text(json.dumps(paired, indent=2) + "\n")
    main = [p for p in paired if p["label"] in ("PL-DPO-NLL − SFT", "PL − pairwise DPO")
            or (p["a"] == p["b"] == CLOSED_LOOP_OBJECTIVE and p["label"] in ("csn − flat", "csn − template"))]
    summary = ["## Summary (paired 95 % CIs; see the sections below)", ""]
    for q in main:
        summary.append(f"- {q['label']} ({_pair_name(q)}), {q['metric']}: Δ {q['mean']:+.3f} "
                       f"[{q['ci_low']:+.3f}, {q['ci_high']:+.3f}] over {q['n']} rows — {q['verdict']}")
    if "closed_loop" in stages:
        for q in json.loads((stages["closed_loop"].dir / "paired.json").read_text()):
            if q["label"] in ("PL-DPO-NLL − base", "csn − template", "csn − flat", "+supervisor − without (csn)",
                              "+TTC − without"):
                summary.append(f"- closed loop {q['label']} ({q['a']} − {q['b']}): ΔDS {q['mean']:+.1f} "
                               f"[{q['ci_low']:+.1f}, {q['ci_high']:+.1f}] over {q['n']} pairs — {q['verdict']}")
    lines[2:2] = summary + [""]
    lines += ["", "## Paired differences offline (same test rows, 95 % bootstrap CI over rows)", "",
              f"Per-row metrics: generated-action risk, ADE [m] (lower is better; rows where both parse), turn hit (turn rows), stop/go "
              f"correct (rows where the ego moves; a plain share, dominated by the go rows, unlike the balanced "
              f"accuracy above). Objective differences under {cc} text; condition differences "
              f"per policy. A CI that touches 0 is \"{NOT_DISTINGUISHABLE}\".", "",
              "Risk: the generated action's severity rolled out at the row's branch point (lower is better; rows "
              "where both actions parse).", "", "### The differences that matter", ""]
    lines += _paired_table(main) + ["", "### All paired differences", ""] + _paired_table(paired) + [""]
    for metric in ROW_METRICS:
        path = _plot_paired(paired, metric, out)
        if path is not None:
            lines.append(f"![paired {metric}]({path.name})")

    lines += ["", "## Closed loop", ""]
    if "closed_loop" in stages:
        from pldpo.evaluation.experiments import results_markdown

        loop = stages["closed_loop"].dir
        rows = json.loads((loop / "results.json").read_text())
        paired_cl = json.loads((loop / "paired.json").read_text())
        c = cfg.closed_loop
        lines += [f"`pldpo*` = base + the {OBJECTIVES[CLOSED_LOOP_OBJECTIVE][0]} adapter, `base*` = the pretrained "
                  f"base policy; {len(c.routes) or 16} routes × {c.repetitions} repetitions, {c.route_length_m:.0f} m; "
                  f"csn+noise at the '{c.noise_level}' level.", "",
                  results_markdown(rows, "Driving score per configuration", paired=paired_cl)
                  .replace("# ", "### ", 1).replace("\n## ", "\n### ")]
        for png in sorted(loop.glob("*.png")):
            lines.append(f"![{png.stem}]({png.relative_to(out)})")
        if (loop / "routes" / "results.json").exists():  # the drawn runs, with their own scores
            drawn = json.loads((loop / "routes" / "results.json").read_text())
            runs = {(r["config"], x["route"], x["seed"]): x for r in drawn for x in r["routes"]}
            lines += ["", f"### Route pictures ({', '.join(c.plot_towns)}): `{(loop / 'routes').relative_to(out)}/`", "",
                      "| configuration | route | seed | DS | RC | termination | picture |", "|---|---|---:|---:|---:|---|---|"]
            for (config, route, seed), run in sorted(runs.items()):
                png = loop / "routes" / f"{config}-{route}-s{seed}.png"
                if png.exists():
                    lines.append(f"| {config} | {route} | {seed} | {run['ds']:.1f} | {run['rc']:.1f} | "
                                 f"{run.get('termination', '')} | [png]({png.relative_to(out)}) |")
        if (loop / "stability.md").exists():
            table = json.loads((loop / "stability.json").read_text())
            agree = sum(r["same_verdict"] for r in table)
            lines += ["", f"### Stability: the same configurations on route seeds + {c.stability_seed_offset} "
                          f"(disjoint), `{(loop / 'second_seeds').relative_to(out)}/results.md`", "",
                      f"{agree} of {len(table)} verdicts agree; "
                      f"{sum(r['same_sign'] for r in table)} of {len(table)} differences keep their sign.", "",
                      (loop / "stability.md").read_text()]
    else:
        lines.append("closed loop disabled (`closed_loop.enabled=false`)")

    levels = cfg.noise.ordered()
    lines += ["", "## Noise ablation (perception noise on the offline generated-action check)", "",
              "Levels (distance σ [m], speed ± [%], actor miss rate): "
              + "; ".join(f"{k} {tuple(cfg.noise.levels[k])}" for k in levels), "",
              "| policy | condition | level | parse | ADE | turn acc | stop/go bal acc | Δ ADE vs clean [95 % CI] |",
              "|---|---|---|---:|---:|---:|---:|---|"]
    for policy, c in checks.items():
        if policy not in cfg.noise.policies:
            continue
        for cond in cfg.noise.conditions:
            for i, lv in enumerate(levels):
                key = cond if i == 0 else f"{cond}@{lv}"
                m = c["actions"].get(key, {}).get("all")
                if m is None:
                    continue
                d = "–"
                if i > 0:
                    p = paired_rows(c["records"][key], c["records"][cond], "ade", higher_is_better=False,
                                    names=(lv, levels[0]), n_boot=off.bootstrap_resamples, seed=off.bootstrap_seed)
                    d = "–" if p is None else f"{p['mean']:+.3f} [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] {p['verdict']}"
                lines.append(f"| {policy} | {cond} | {lv} | {_num(m['parse_rate'])} | {_num(m['ade'])} | "
                             f"{_num(m['turn_acc'])} | {_num(m['stop_go_bal_acc'])} | {d} |")
    path = _plot_noise(checks, cfg, out)
    if path is not None:
        lines += ["", f"![noise]({path.name})"]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


# --------------------------------------------------------------------------- #
# entry point
# --------------------------------------------------------------------------- #
def run_experiment(out: str | Path, config: str | Path | None = None, overrides=()) -> Path:
    """Run (or resume) every stage into ``out``; returns the report path."""
    cfg = load_config(ExperimentConfig, None if config is None else str(config), list(overrides))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "experiment_config.yaml")
    threads = use_threads(cfg.threads)
    t0 = time.perf_counter()

    data = Stage(out, "data", _key("experiment", to_dict(cfg.data)))
    tiny = Stage(out, "tiny_model", _key(to_dict(cfg.model), data.key))
    pre = Stage(out, "pretrain", _key(to_dict(cfg.pretrain), tiny.key))
    data_dir, test_dir, base = data.dir / "dataset", data.dir / "test", pre.dir / "model"
    drive_dir = data.dir / "pretrain" if cfg.data.pretrain_samples else data_dir  # the base policy's driving data
    o = cfg.objectives
    shared = {k: v for k, v in to_dict(o).items() if k not in ("names", "negatives_conditions")}
    steps = [(data, "generate the town01 data, the test dataset and the driving data", lambda: _stage_data(cfg, data)),
             (tiny, "build the tiny Llama and its digit tokenizer", lambda: _stage_tiny_model(cfg, drive_dir, tiny)),
             (pre, f"full-parameter pretraining, {cfg.pretrain.max_steps} steps (the base policy)",
              lambda: _stage_pretrain(cfg, tiny.dir / "model", drive_dir, pre, threads))]
    neg_settings = ("policy-negatives-1", *([o.negatives_conditions] if o.negatives_conditions else []))
    neg = Stage(out, "negatives", _key(*neg_settings, pre.key, data.key))
    if any(n in POLICY_NEGATIVE_OBJECTIVES for n in o.names):
        steps.append((neg, "add the base policy's own risky actions to the training data as rejected candidates",
                      lambda: _stage_negatives(base, data_dir, o.negatives_conditions, neg)))
    obj_stages = {}
    for name in o.names:
        negatives = name in POLICY_NEGATIVE_OBJECTIVES
        st = Stage(out, f"obj-{name}", _key(name, shared, neg.key if negatives else pre.key))
        obj_stages[name] = st
        steps.append((st, f"LoRA {OBJECTIVES[name][0]}, {o.max_steps} steps",
                      lambda n=name, s=st, d=neg.dir / "dataset" if negatives else data_dir:
                      _stage_objective(n, cfg, base, d, s, threads)))
    adapters = {n: s.dir / "adapter" for n, s in obj_stages.items()}
    if cfg.vision.max_steps > 0:
        vis = Stage(out, f"obj-{VISION}", _key(to_dict(cfg.vision), pre.key))
        obj_stages[VISION], adapters[VISION] = vis, vis.dir / "train" / "adapter"
        steps.append((vis, f"LoRA SFT + BEV encoder (the vision policy), {cfg.vision.max_steps} steps",
                      lambda: _stage_vision(cfg, base, data_dir, vis, threads)))
    # the closed loop right after training: its paired verdicts are the run's instrument, the checks follow
    if cfg.closed_loop.enabled:
        if CLOSED_LOOP_OBJECTIVE not in obj_stages:
            raise ValueError(f"the closed loop drives the {CLOSED_LOOP_OBJECTIVE} adapter: add it to objectives.names "
                             "or set closed_loop.enabled=false")
        cl_obj = obj_stages[CLOSED_LOOP_OBJECTIVE]
        loop = Stage(out, "closed_loop", _key(to_dict(cfg.closed_loop), cfg.noise.levels[cfg.closed_loop.noise_level],
                                              cfg.noise.seed, cl_obj.key))
        steps.append((loop, "closed loop: " + ", ".join(cfg.closed_loop.configurations),
                      lambda: _stage_closed_loop(cfg, base, cl_obj.dir / "adapter", loop)))
    check_settings = (to_dict(cfg.offline), to_dict(cfg.noise), to_dict(cfg.vision), CHECK_VERSION)
    checks = {BASE: Stage(out, f"check-{BASE}", _key(check_settings, pre.key, data.key))}
    checks.update({n: Stage(out, f"check-{n}", _key(check_settings, s.key, data.key)) for n, s in obj_stages.items()})
    for name, st in checks.items():
        adapter = adapters.get(name)
        steps.append((st, f"offline checks of {_label(name)}",
                      lambda n=name, s=st, a=adapter: _stage_check(n, cfg, base, a, data_dir, test_dir, s)))
    for i, (stage, what, fn) in enumerate(steps, 1):
        skipped = stage.done()
        print(f"\n[{i}/{len(steps)}] {stage.name}: {what} ({'up to date, skipped' if skipped else 'running'})",
              flush=True)
        if not skipped:
            stage.start()
            fn()
    stages = {s.name: s for s, _, _ in steps}
    results = {n: json.loads((st.dir / "check.json").read_text()) for n, st in checks.items()}
    report = _report(cfg, out, stages, results, time.perf_counter() - t0)
    print(f"experiment finished in {time.perf_counter() - t0:.0f} s; report: {report}")
    return report
