"""The experiment's settings and its pure parts: the objectives and comparisons it makes, the config sections
(``configs/experiments/miniature.yaml``), and the per-row records and paired statistics the report is built from.
The stages are in :mod:`pldpo.pipelines.experiment`, the report in :mod:`pldpo.pipelines.experiment_report`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from data_gen.narration import NoiseConfig
from data_gen.schema.actions import MOVING_SPEED, NUM_WAYPOINTS, STOP_SPEED, parse_action
from data_gen.schema.vocab import TEXT_CONDITIONS, VISION_ONLY
from data_gen.sim.towns import TOWNS
from pldpo.evaluation.action_check import TURN_HIT_M, TURN_LATERAL_M, waypoint_errors
from pldpo.evaluation.paired_stats import paired_summary
from pldpo.pipelines.demo import DEMO_MODEL, DemoConfig, DemoData, DemoStage, DemoVision
from pldpo.pipelines.runner import threads_problems
from pldpo.training.config import PAPER_BETA_BY_SCENE
from pldpo.training.tiny_model import TinyModelSpec
from pldpo_core.config import to_dict

__all__ = ["ExperimentConfig", "OBJECTIVES", "QUICK", "row_records", "paired_rows", "offline_paired",
           "risk_metrics", "objective_overrides", "fmt_num", "policy_label"]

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

    def shared(self) -> dict:
        """The settings every objective's stage key holds (all but which objectives run and the negatives' filter)."""
        return {k: v for k, v in to_dict(self).items() if k not in ("names", "negatives_conditions")}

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
    # generation batch (null = the decoder's default, pldpo.policy.generate_texts)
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

        sigma, pct, miss = self.levels[name]
        noise = NoiseConfig(distance_sigma_m=sigma, speed_noise_pct=pct, miss_rate=miss, seed=self.seed)
        return None if noise.is_identity else noise


@dataclass
class ExpClosedLoop:
    # configurations (pldpo.evaluation.comparisons ids; "pldpo*" = the PL-DPO-NLL adapter, "base*" = the base policy)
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
    # on the preference data. 12,000 as in the demo: its base policy meets the targets of docs/base_policy.md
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


def fmt_num(v, fmt: str = ".2f") -> str:
    """``v`` formatted, or "–" for None / NaN."""
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def policy_label(policy: str) -> str:
    """The report's name of a policy id (``base``, ``vision`` or an objective)."""
    return {BASE: "base (pretrained)", VISION: VISION_LABEL}.get(policy) or OBJECTIVES[policy][0]


