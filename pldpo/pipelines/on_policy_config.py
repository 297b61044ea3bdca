"""Settings of ``pldpo iterate`` (``configs/experiments/on_policy.yaml``): the experiment's base policy and
off-policy objectives, the on-policy rounds, and how every policy is measured.

The ``data`` / ``model`` / ``pretrain`` / ``objectives`` sections are the experiment's
(:mod:`pldpo.pipelines.experiment_config`) with the same defaults, so their stages get the experiment's keys:
the base policy, SFT and off-policy PL-DPO-NLL of a finished ``pldpo experiment`` folder are the same stages here
(copy ``data``, ``tiny_model``, ``pretrain``, ``obj-sft``, ``obj-pl_nll`` into the output folder to reuse them).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from data_gen.schema.vocab import TEXT_CONDITIONS
from pldpo.collection.config import CollectConfig
from pldpo.pipelines.demo import DEMO_MODEL, DemoConfig, DemoStage, DemoVision
from pldpo.pipelines.experiment_config import (
    BASE,
    CLOSED_LOOP_OBJECTIVE,
    ExpData,
    ExperimentConfig,
    ExpNoise,
    ExpObjectives,
    ExpOffline,
)
from pldpo.pipelines.runner import threads_problems
from pldpo.training.tiny_model import TinyModelSpec

__all__ = ["OnPolicyConfig", "IterRounds", "IterClosedLoop", "QUICK", "SFT", "OFF_POLICY", "REFERENCES", "ROUND_DATA",
           "round_name", "policy_names", "policy_label", "comparisons"]

SFT = "sft"
OFF_POLICY = CLOSED_LOOP_OBJECTIVE  # pl_nll: PL-DPO-NLL on the expert-state (generated) data
#: round k's reference (and starting point): the previous round's policy (round 1: the base), or the base itself
REFERENCES = ("previous", "base")
#: round k's training rows: its own collection, every collection so far, or those plus the generated data
ROUND_DATA = ("round", "accumulated", "with_expert")


def round_name(k: int) -> str:
    """The policy id of round ``k``'s on-policy PL-DPO-NLL (``on_policy-1``, ...)."""
    return f"on_policy-{k}"


@dataclass
class IterRounds:
    # on-policy rounds: collect with the current policy, train PL-DPO-NLL on what it collected, repeat
    count: int = 3
    # on-policy rows collected per round (pldpo collect --num-samples)
    samples: int = 512
    # collection seed of round k = seed + k (each round drives other routes and traffic)
    seed: int = 0
    # rows per collection batch (the resume unit); each of collect.runs routes gives about batch_size / runs
    # branch points, so this against collect.runs sets how far along the routes they fall
    batch_size: int = 256
    # previous: round k trains a LoRA on the previous round's policy merged into its weights (round 1: on the base)
    # and that policy is its reference; base: every round trains from the base with the base as reference
    reference: str = "previous"
    # round: round k's own collection; accumulated: rounds 1..k; with_expert: rounds 1..k + the generated data
    data: str = "round"
    # each collected row trains with at most this many rejected candidates, its riskiest (null = all): a collected
    # row holds every riskier policy sample besides the perturbations (K up to 7, against 2-3 in generated rows)
    max_rejected: int | None = None

    def check(self) -> list[str]:
        problems = [f"{n} must be >= 1, got {getattr(self, n)}" for n in ("count", "samples", "batch_size")
                    if getattr(self, n) < 1]
        if self.reference not in REFERENCES:
            problems.append(f"reference must be one of {list(REFERENCES)}, got {self.reference!r}")
        if self.max_rejected is not None and self.max_rejected < 1:
            problems.append(f"max_rejected must be >= 1 or null, got {self.max_rejected}")
        if self.data not in ROUND_DATA:
            problems.append(f"data must be one of {list(ROUND_DATA)}, got {self.data!r}")
        return problems


@dataclass
class IterClosedLoop:
    # text conditions every policy drives under (one configuration per policy and condition)
    conditions: list[str] = field(default_factory=lambda: ["csn"])
    # routes of configs/eval/paper16.yaml (names; empty = all 16, the paper's protocol)
    routes: list[str] = field(default_factory=list)
    # route length [m]
    route_length_m: float = 100.0
    # repetitions with distinct seeds (the paper: 5, so 80 paired runs per configuration)
    repetitions: int = 5
    # a second run on route seeds + this offset (disjoint seeds), its verdicts beside the first's; 0 = none
    stability_seed_offset: int = 500
    # policy query period [s]
    policy_period_s: float = 0.5
    # false = skip the closed loop
    enabled: bool = True

    def check(self) -> list[str]:
        problems = [] if self.repetitions >= 1 else [f"repetitions must be >= 1, got {self.repetitions}"]
        problems += [f"conditions has unknown condition {c!r} (known: {', '.join(TEXT_CONDITIONS)})"
                     for c in self.conditions if c not in TEXT_CONDITIONS]
        if not self.conditions:
            problems.append("conditions must name at least one text condition")
        if not 0 <= self.stability_seed_offset < 1000 - 16:
            problems.append(f"stability_seed_offset must be in [0, 984), got {self.stability_seed_offset}")
        return problems


def _offline_default() -> ExpOffline:
    return ExpOffline(conditions=["csn"], ranking_rows=0)


@dataclass
class OnPolicyConfig:
    data: ExpData = field(default_factory=lambda: ExpData(num_samples=2000, test_samples=2400))
    model: TinyModelSpec = field(default_factory=lambda: replace(DEMO_MODEL))
    pretrain: DemoStage = field(default_factory=lambda: replace(DemoConfig().pretrain))
    # the off-policy objectives on the generated data (sft and pl_nll; their settings also train every round)
    objectives: ExpObjectives = field(default_factory=lambda: ExpObjectives(names=[SFT, OFF_POLICY]))
    rounds: IterRounds = field(default_factory=IterRounds)
    # how the policy collects (the settings of pldpo collect; collect.iteration is set by the round)
    collect: CollectConfig = field(default_factory=lambda: CollectConfig(runs=32))
    # the generated-action check of every policy on the test rows (risk rolled out at each row's branch point)
    offline: ExpOffline = field(default_factory=_offline_default)
    closed_loop: IterClosedLoop = field(default_factory=IterClosedLoop)
    # torch CPU threads of every stage (null = all cores); not part of any stage's key
    threads: int | None = None

    def check(self) -> list[str]:
        problems = threads_problems(self.threads)
        if sorted(self.objectives.names) != sorted([SFT, OFF_POLICY]):
            problems.append(f"objectives.names must be [{SFT}, {OFF_POLICY}] (the off-policy policies the rounds are "
                            f"compared with), got {self.objectives.names}")
        if self.collect.iteration != 1:
            problems.append("collect.iteration is set by each round; leave it at 1")
        return problems

    def experiment(self) -> ExperimentConfig:
        """The experiment config whose training stages (data, tiny model, pretrain, sft, pl_nll) this run shares,
        and whose check stage measures every policy here (no vision policy, no noise ablation)."""
        return ExperimentConfig(data=self.data, model=self.model, pretrain=self.pretrain, objectives=self.objectives,
                                offline=self.offline, noise=ExpNoise(policies=[]), vision=DemoVision(max_steps=0),
                                threads=self.threads)


def policy_names(cfg: OnPolicyConfig) -> list[str]:
    """Every policy measured: the base, SFT, off-policy PL-DPO-NLL and each round's on-policy PL-DPO-NLL."""
    return [BASE, SFT, OFF_POLICY] + [round_name(k) for k in range(1, cfg.rounds.count + 1)]


def policy_label(name: str) -> str:
    labels = {BASE: "base (pretrained)", SFT: "SFT", OFF_POLICY: "off-policy PL-DPO-NLL"}
    return labels.get(name) or f"on-policy PL-DPO-NLL, round {name.rsplit('-', 1)[1]}"


def comparisons(cfg: OnPolicyConfig) -> list[tuple[str, str, str]]:
    """The paired differences (A, B, label) the report makes: every round against SFT, off-policy PL-DPO-NLL and
    the base; the last round against the first; the off-policy policies against the base."""
    out = []
    for k in range(1, cfg.rounds.count + 1):
        r = round_name(k)
        out += [(r, SFT, f"round {k} − SFT"), (r, OFF_POLICY, f"round {k} − off-policy"), (r, BASE, f"round {k} − base")]
    if cfg.rounds.count > 1:
        out.append((round_name(cfg.rounds.count), round_name(1), f"round {cfg.rounds.count} − round 1"))
    return out + [(SFT, BASE, "SFT − base"), (OFF_POLICY, BASE, "off-policy − base"),
                  (OFF_POLICY, SFT, "off-policy − SFT")]


#: the reduced sizes of ``--quick`` (the test suite's): two rounds of a few rows, one short route, seconds
QUICK = [
    "data.num_samples=120", "data.test_samples=30", "data.pretrain_samples=60", "model.hidden_size=32",
    "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64", "model.vocab_size=512",
    "pretrain.max_steps=6", "pretrain.batch_size=8", "objectives.max_steps=4", "objectives.batch_size=4",
    "rounds.count=2", "rounds.samples=12", "rounds.batch_size=12", "collect.runs=4", "collect.policy_samples=2",
    "collect.max_new_tokens=48", "collect.route_length_m=40", "offline.action_rows=12", "offline.min_stop_rows=0",
    "offline.bootstrap_resamples=200", "closed_loop.routes=[r00-town01]", "closed_loop.route_length_m=20",
    "closed_loop.repetitions=1", "closed_loop.policy_period_s=1.0", "closed_loop.stability_seed_offset=0",
]
