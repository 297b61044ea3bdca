"""The whole pipeline end to end on the embedded default (CPU, no download).

    pldpo demo --out runs/demo                # full demo, < 15 min on 2 CPU cores
    pldpo demo --out runs/quick --quick       # reduced sizes (a couple of minutes)
    pldpo demo --out runs/demo pretrain.max_steps=400 closed_loop.repetitions=3

Stages, each under ``OUT/<stage>/`` and skipped when its output exists and its
``stage.json`` key (a hash of the stage's settings and of every stage it reads)
matches, so re-running the demo is fast and changing one knob redoes only
what depends on it:

1. ``data``        — ``pldpo generate``: a town01 preference dataset (prompts mixed template / flat / csn),
                     and a smaller test dataset of another seed (fresh scenes for the action check)
2. ``tiny_model``  — ``pldpo build-tiny-model``: number-aware BPE tokenizer + a small Llama
3. ``pretrain``    — full-parameter pretraining on prompt + chosen action, every row as flat and csn
                     text, a quarter as template: the base policy, a stand-in for the VLA's own driving
                     training (``pretrain/model``)
4. ``pldpo``       — LoRA PL-DPO + λ·NLL (r = 32 on all projections) on the pretrained model,
                     reference = adapter disabled (= the pretrained model)
   ``vision``      — the vision row: LoRA SFT + a fresh BEV encoder (``model.vision=bev``) on the
                     pretrained model, a share of its rows with the text-free ``vision_only`` prompt;
                     its generated actions on the test dataset under csn and vision_only
5. ``offline``     — generated actions (greedy) of base and PL-DPO on the test dataset against the
                     expert and a prompt-blind "straight at cruise speed" baseline, and held-out
                     ranking metrics, under template / flat / csn text
6. ``closed_loop`` — short route suite: base vs +PL-DPO-NLL vs +Flat / +CSN, the supervisor on
                     +CSN, and the expert / do-nothing agents as upper / lower references
7. ``report.md``   — tables and plots under OUT
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from data_gen.schema.vocab import VISION_ONLY
from pldpo.evaluation.action_check import (
    TABLE_COLUMNS,
    check_actions,
    compare_policies,
    format_comparison,
    load_check_rows,
    metric_cells,
)
from pldpo.evaluation.comparisons import (
    results_markdown,
    run_configurations,
    select_configurations,
    write_experiment_outputs,
)
from pldpo.evaluation.offline_eval import (
    OfflineEvalSpec,
    evaluate_offline,
    format_offline_markdown,
    load_eval_rows,
)
from pldpo.evaluation.route_plot import write_route_plots
from pldpo.pipelines.common_stages import (
    TEST_SEED_OFFSET,
    TRAIN_EVAL_ROWS,
    build_tiny_model_stage,
    closed_loop_suite,
    drive_references,
    final_metrics,
    generate_datasets,
    policy_generators,
    run_training,
    train_vision_policy,
)
from pldpo.pipelines.runner import Stage, Step, open_run, run_stages, stage_key, threads_problems
from pldpo.policy import load_policy, load_vision_policy
from pldpo.training.tiny_model import TinyModelSpec
from pldpo_core.config import to_dict

#: the demo's model and pretraining budget, chosen by the measured sweeps in docs/base_policy.md
#: ("The base policy"): 0.93 M parameters, 2,400 steps of 16 samples at lr 1.2e-3 on all CPU cores (what fits
#: the 15 min beside the other stages on 2 cores: the turn target needs the samples, 1,200 steps turn the right
#: way on 0.83–0.86 of the fresh turn rows, 2,400 on 0.96; `pldpo demo pretrain.max_steps=4000` gives a longer run)
DEMO_MODEL = TinyModelSpec(hidden_size=128, num_layers=4, num_heads=4, intermediate_size=384)
PRETRAIN_STEPS = 2400


@dataclass
class DemoData:
    # samples generated in town01 (scene mix and K as in the paper). 12,000 rather than 6,000: at 1,300 pretraining
    # steps, 2 runs of each on the same fresh rows gave csn turn 0.86 / 0.88 against 0.80 / 0.74 (docs/base_policy.md, "The base
    # policy"); generating them takes about 30 s
    num_samples: int = 12000
    # generation seed
    seed: int = 0
    # prompt text of the training data: mixed = template / flat / csn per sample, so the model reads
    # all three and the offline and closed-loop comparisons measure what each condition's text adds
    prompt_condition: str = "mixed"
    # samples of the test dataset (generated with seed + 1000: scenes no training row shares)
    test_samples: int = 600

    def check(self) -> list[str]:
        problems = [] if self.num_samples >= 50 else [f"num_samples must be >= 50, got {self.num_samples}"]
        return problems + ([] if self.test_samples >= 10 else [f"test_samples must be >= 10, got {self.test_samples}"])


@dataclass
class DemoStage:
    # optimiser steps of this training stage
    max_steps: int = 300
    # peak learning rate
    lr: float = 2.0e-3
    # samples per step
    batch_size: int = 8
    # reduction of the chosen action's NLL (loss.nll_reduction): mean over its tokens, or their sum
    nll_reduction: str = "mean"
    # each training row whose expert stops while the ego moves, this many times per epoch (data.stop_repeat)
    stop_repeat: int = 1

    def check(self) -> list[str]:
        problems = [f"{n} must be > 0" for n in ("max_steps", "lr", "batch_size", "stop_repeat")
                    if getattr(self, n) <= 0]
        return problems + ([] if self.nll_reduction in ("mean", "sum") else
                           [f"nll_reduction must be mean or sum, got {self.nll_reduction!r}"])

    def train_overrides(self) -> list[str]:
        """The stage's settings as ``pldpo train`` overrides."""
        return [f"train.max_steps={self.max_steps}", f"train.lr={self.lr}",
                f"train.per_device_batch_size={self.batch_size}", f"loss.nll_reduction={self.nll_reduction}",
                f"data.stop_repeat={self.stop_repeat}"]


@dataclass
class DemoOffline:
    # text conditions compared offline
    conditions: list[str] = field(default_factory=lambda: ["template", "flat", "csn"])
    # held-out samples scored per condition (at most)
    max_samples: int = 300
    # test-dataset rows whose greedy action is generated per condition (base and PL-DPO)
    action_rows: int = 300


@dataclass
class DemoClosedLoop:
    # configurations (pldpo.evaluation.comparisons ids) driven in closed loop: base = the pretrained (SFT) policy
    # under template text, pldpo* = + the PL-DPO-NLL adapter (the experiment also drives base+csn, base+flat, ...)
    configurations: list[str] = field(
        default_factory=lambda: ["base", "pldpo", "pldpo+flat", "pldpo+csn", "pldpo+csn+semantic"])
    # also drive the rule-based expert (upper reference) and a do-nothing agent (lower reference)
    references: bool = True
    # routes of configs/eval/paper16.yaml driven (their names; empty = all 16): night, rain, clear, fog
    routes: list[str] = field(default_factory=lambda: ["r00-town01", "r01-town01", "r02-town02", "r03-town02"])
    # route length [m] (the paper suite's routes are longer)
    route_length_m: float = 120.0
    # repetitions with distinct seeds
    repetitions: int = 2
    # policy query period [s]
    policy_period_s: float = 0.5
    # configurations (and references) whose drives are drawn as route pictures under closed_loop/routes/
    plot_routes: list[str] = field(default_factory=lambda: ["base", "pldpo+csn+semantic", "expert"])

    def check(self) -> list[str]:
        return [] if self.repetitions >= 1 else [f"repetitions must be >= 1, got {self.repetitions}"]


@dataclass
class DemoVision:
    # optimiser steps of the vision stage (LoRA SFT + BEV encoder from the pretrained model); 0 = no vision row.
    # Sized to add about 90 s to the demo on 2 shared cores (training ~50 s, its action check ~30 s)
    max_steps: int = 100
    # peak learning rate (LoRA and encoder)
    lr: float = 3.0e-3
    # samples per step
    batch_size: int = 8
    # visual prefix tokens L (a square; 4 = the raster pooled to 2 × 2 cells)
    tokens: int = 4
    # share of the training rows whose prompt is pldpo.training.vision.VISION_ONLY_PROMPT (no scene text), so the
    # vision_only condition is one the policy was trained on (chosen by a hash of the row id)
    vision_only_share: float = 0.5
    # conditions of the vision row's generated-action check (test dataset, offline.action_rows rows)
    conditions: list[str] = field(default_factory=lambda: ["csn", VISION_ONLY])

    def check(self) -> list[str]:
        problems = [f"{n} must be >= 0" for n in ("max_steps", "lr", "batch_size") if getattr(self, n) < 0]
        if not 0.0 <= self.vision_only_share < 1.0:
            problems.append(f"vision_only_share must be in [0, 1), got {self.vision_only_share}")
        return problems


@dataclass
class DemoConfig:
    data: DemoData = field(default_factory=DemoData)
    model: TinyModelSpec = field(default_factory=lambda: replace(DEMO_MODEL))
    # stop rows 3 times per epoch: at 2,400 steps csn stop/go 0.89 / 0.89 over two seeds against 0.82 / 0.82, the
    # missed stops that collide or run a line when rolled out 2 / 2 against 5 / 4; turn 0.93 / 0.93 against 0.96 / 0.98
    pretrain: DemoStage = field(default_factory=lambda: DemoStage(max_steps=PRETRAIN_STEPS, lr=1.2e-3, batch_size=16,
                                                                  stop_repeat=3))
    # lr 5e-4: at 1e-3 the PL-DPO-NLL adapter on this base wrote unparsable actions on 10 % of fresh rows
    # ("speed: (3.9"), at 5e-4 on 2 % (docs/results.md, demo). NLL summed over the chosen action's ~60 tokens: the
    # token mean gives each token λ/60 against the PL term's β-scale push, and the closed loop's flat / csn queries
    # came out unparseable 66 / 38 times against 14 / 3 (docs/limits.md)
    pldpo: DemoStage = field(default_factory=lambda: DemoStage(max_steps=100, lr=5.0e-4, nll_reduction="sum"))
    vision: DemoVision = field(default_factory=DemoVision)
    offline: DemoOffline = field(default_factory=DemoOffline)
    closed_loop: DemoClosedLoop = field(default_factory=DemoClosedLoop)
    # torch CPU threads of every stage (null = all cores: 1.77x the pretraining samples/s of one thread on an
    # idle 2-core machine, benchmarks/bench_cpu_precision.py). Set 1 on a machine shared with other jobs, where
    # OpenMP spin-waiting makes extra threads slower. Not part of any stage's key: it changes speed, not settings
    threads: int | None = None

    def check(self) -> list[str]:
        return threads_problems(self.threads)


#: the reduced sizes of ``--quick`` (and of the test that runs the demo)
QUICK = [
    "data.num_samples=400", "model.hidden_size=64", "model.num_layers=2", "model.intermediate_size=128",
    "model.vocab_size=1024", "pretrain.max_steps=20", "pldpo.max_steps=20", "offline.max_samples=40",
    "offline.action_rows=24", "data.test_samples=60", "vision.max_steps=10",
    "closed_loop.configurations=[base,pldpo+csn+semantic]", "closed_loop.routes=[r00-town01,r02-town02]",
    "closed_loop.route_length_m=60", "closed_loop.repetitions=2", "closed_loop.policy_period_s=1.0",
]


# --------------------------------------------------------------------------- #
# the stages
# --------------------------------------------------------------------------- #
def _stage_data(cfg: DemoConfig, stage: Stage) -> None:
    d = cfg.data
    summaries = generate_datasets(stage.dir, [("dataset", d.num_samples, d.seed),
                                              ("test", d.test_samples, d.seed + TEST_SEED_OFFSET)], d.prompt_condition)
    stage.finish(samples=summaries["dataset"].get("samples", d.num_samples))


def _stage_train(name: str, st: DemoStage, model_dir: Path, data_dir: Path, stage: Stage, threads: int) -> dict:
    config_file = {"pretrain": "pretrain_tiny_cpu.yaml", "sft": "sft_tiny_cpu.yaml"}.get(name, "tiny_cpu.yaml")
    overrides = [f"model.name_or_path={model_dir}", f"data.path={data_dir}", f"train.output_dir={stage.dir}",
                 *st.train_overrides(), "train.save_every=0", f"train.eval_every={max(st.max_steps // 2, 1)}",
                 f"eval.max_samples={TRAIN_EVAL_ROWS}", f"train.cpu_threads={threads}"]
    if name == "pretrain":  # one held-out check at the end; the offline stage checks fresh scenes
        overrides += ["train.eval_every=0", "eval.action_check_samples=60"]
    summary = run_training(config_file, overrides)
    stage.finish(summary=final_metrics(summary))
    return summary


def _stage_offline(cfg: DemoConfig, base: Path, adapter: Path, data_dir: Path, test_dir: Path, stage: Stage) -> dict:
    model, tok = load_policy(str(base), adapter_dir=str(adapter), dtype="float32")
    actions = compare_policies(model, tok, test_dir, conditions=cfg.offline.conditions,
                               max_rows=cfg.offline.action_rows)
    (stage.dir / "actions.json").write_text(json.dumps(actions, indent=2) + "\n")
    (stage.dir / "actions.md").write_text(format_comparison(actions))
    print(format_comparison(actions))
    rows = load_eval_rows(data_dir, eval_fraction=0.1, max_rows=cfg.offline.max_samples)
    spec = OfflineEvalSpec(conditions=list(cfg.offline.conditions), max_length=512, batch_size=16)
    report = evaluate_offline(model, tok, rows, spec, progress=True)
    (stage.dir / "offline.json").write_text(json.dumps(report, indent=2) + "\n")
    (stage.dir / "offline.md").write_text(format_offline_markdown(report))
    stage.finish()
    return report


def _stage_vision(cfg: DemoConfig, base: Path, data_dir: Path, test_dir: Path, stage: Stage, threads: int) -> None:
    """The vision row: LoRA SFT with a BEV prefix from the pretrained model, then its generated actions."""
    v = cfg.vision
    summary, changed, train_s = train_vision_policy(v, base, data_dir, stage.dir, threads=threads)
    t1 = time.perf_counter()
    model, tok, encoder, _ = load_vision_policy(base, stage.dir / "train" / "adapter")
    rows = load_check_rows(test_dir, cfg.offline.action_rows)
    report = check_actions(model, tok, rows, conditions=list(v.conditions), encoder=encoder)
    (stage.dir / "actions.json").write_text(json.dumps(report, indent=2) + "\n")
    stage.finish(summary=final_metrics(summary), vision_only_rows=changed, train_seconds=round(train_s, 1),
                 check_seconds=round(time.perf_counter() - t1, 1))


def _stage_closed_loop(cfg: DemoConfig, base: Path, adapter: Path, stage: Stage) -> list[dict]:
    c = cfg.closed_loop
    suite = closed_loop_suite(c.policy_period_s, c.repetitions, c.route_length_m, stage)
    configs = select_configurations(",".join(c.configurations))
    log: dict = {}
    drives: dict = {}
    routes = list(c.routes) or None
    rows = run_configurations(suite, configs, policy_generators(base, adapter), routes=routes, progress=True,
                              log=log, drives=drives)
    if c.references:
        rows += drive_references(suite, routes, drives)
    for name in [n for n in c.plot_routes if n in drives]:  # one picture per route and configuration
        write_route_plots(drives[name], stage.dir / "routes", prefix=name)
    write_experiment_outputs(rows, stage.dir, title=f"Closed loop ({suite.name}, {c.route_length_m:.0f} m routes)")
    (stage.dir / "interventions.json").write_text(json.dumps(log, indent=1) + "\n")
    stage.finish()
    return rows


# --------------------------------------------------------------------------- #
# report
# --------------------------------------------------------------------------- #
def _vision_markdown(cfg: DemoConfig, stages: dict[str, Stage]) -> str:
    """The vision row's generated actions next to the text-only policies' (the offline stage's, same rows)."""
    text = json.loads((stages["offline"].dir / "actions.json").read_text())["policies"]
    vision = json.loads((stages["vision"].dir / "actions.json").read_text())
    info = stages["vision"].info()
    lines = [f"LoRA SFT + BEV encoder (L = {cfg.vision.tokens} prefix tokens) from the pretrained model, "
             f"{info['summary'].get('steps', '?')} steps of {cfg.vision.batch_size}; "
             f"{info['vision_only_rows']} of its training rows carry the fixed `vision_only` prompt "
             f"(no scene text). Training {info['train_seconds']} s, check {info['check_seconds']} s.", "",
             "| policy | prefix | condition | " + " | ".join(TABLE_COLUMNS) + " |",
             "|---|---|---|" + "---|" * len(TABLE_COLUMNS)]
    for name, label in (("base", "pretrained (text only)"), ("policy", "PL-DPO (text only)")):
        for cond in [c for c in cfg.vision.conditions if c in text.get(name, {})]:
            lines.append(f"| {label} | – | {cond} | {metric_cells(text[name][cond]['all'])} |")
    for cond, groups in vision.items():
        lines.append(f"| vision SFT | bev | {cond} | {metric_cells(groups['all'])} |")
    if "constant" in text:  # the prompt-blind baseline: what vision_only must beat
        lines.append(f"| constant (straight at cruise) | – | any | {metric_cells(text['constant']['any']['all'])} |")
    return "\n".join(lines) + "\n"


def _data_and_training_lines(stages: dict[str, Stage]) -> list[str]:
    ds = json.loads((stages["data"].dir / "dataset" / "summary.json").read_text())
    shares = ", ".join(f"{t} {v:.1%}" for t, v in ds["scene_type_share"].items())
    lines = ["## Data", "",
             f"- {ds['samples']} samples; scene types: {shares}",
             f"- rejected per sample (K): {ds['k_distribution']}; short of K: {ds['short_of_k_share']:.2%}; "
             f"perturbations discarded as no riskier than the expert: {ds['discarded_candidates']}",
             f"- mean chosen risk {ds['chosen_risk_mean']:.3f}", ""]
    lines += ["## Training", "", "| stage | steps | seconds | final held-out metrics |", "|---|---|---|---|"]
    for name in [n for n in ("pretrain", "pldpo", "vision") if n in stages]:
        info = stages[name].info()
        summary = info.get("summary", {})
        metrics = ", ".join(f"{k.split('/')[1]}={v:.3g}" for k, v in summary.items()
                            if k.count("/") == 1 and not k.endswith("/n"))
        lines.append(f"| {name} | {summary.get('steps', '?')} | {info.get('seconds')} | {metrics} |")
    return lines


def _closed_loop_lines(out: Path, loop_dir: Path) -> list[str]:
    rows = json.loads((loop_dir / "results.json").read_text())
    lines = ["## Closed loop", "", results_markdown(rows, "Driving score per configuration"), ""]
    lines += [f"![{png.stem}]({png.relative_to(out)})" for png in sorted(loop_dir.glob("*.png"))]
    pictures = sorted((loop_dir / "routes").glob("*.png"))
    if pictures:  # the first run of each drawn configuration on the first route; the rest are linked
        first = pictures[0].stem.split("-", 1)[1]
        route = first[: first.rfind("-s")]
        lines += ["", "### Route drives", "", f"All pictures: `{(loop_dir / 'routes').relative_to(out)}/`", ""]
        lines += [f"![{p.stem}]({p.relative_to(out)})" for p in pictures if f"-{route}-s" in p.name][:6]
    return lines


def _report(out: Path, stages: dict[str, Stage], cfg: DemoConfig | None = None) -> Path:
    lines = ["# pldpo demo report", "",
             "Embedded default: town01 preference data from the built-in simulator, the tiny Llama, LoRA SFT "
             "then PL-DPO-NLL, offline ranking checks per text condition, and a short closed-loop suite.", ""]
    lines += _data_and_training_lines(stages)
    lines += ["", "## Generated actions on fresh scenes (test dataset, greedy)", "",
              (stages["offline"].dir / "actions.md").read_text(), ""]
    if "vision" in stages:
        lines += ["## Vision row (BEV prefix, generated actions on the test dataset)", "",
                  _vision_markdown(cfg, stages), ""]
    lines += ["## Offline ranking checks (held-out)", "", (stages["offline"].dir / "offline.md").read_text(), ""]
    lines += _closed_loop_lines(out, stages["closed_loop"].dir)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------- #
# entry point
# --------------------------------------------------------------------------- #
def run_demo(out: str | Path, overrides: list[str] = ()) -> Path:
    """Run (or resume) every stage into ``out``; returns the report path."""
    cfg, out, threads = open_run(DemoConfig, out, None, overrides, "demo_config.yaml")
    t0 = time.perf_counter()

    data = Stage(out, "data", stage_key(to_dict(cfg.data)))
    tiny = Stage(out, "tiny_model", stage_key(to_dict(cfg.model), data.key))
    pre = Stage(out, "pretrain", stage_key(to_dict(cfg.pretrain), tiny.key))
    pl = Stage(out, "pldpo", stage_key(to_dict(cfg.pldpo), pre.key))
    offline = Stage(out, "offline", stage_key(to_dict(cfg.offline), pl.key))
    loop = Stage(out, "closed_loop", stage_key(to_dict(cfg.closed_loop), pl.key))
    vision = Stage(out, "vision", stage_key(to_dict(cfg.vision), cfg.offline.action_rows, pre.key))
    data_dir, test_dir = data.dir / "dataset", data.dir / "test"
    base_model = pre.dir / "model"
    adapter = pl.dir / "adapter"

    steps = [
        Step(data, f"generate {cfg.data.num_samples} town01 samples", lambda: _stage_data(cfg, data)),
        Step(tiny, "build the tiny Llama and its tokenizer", lambda: build_tiny_model_stage(cfg.model, data_dir, tiny)),
        Step(pre, f"full-parameter pretraining, {cfg.pretrain.max_steps} steps",
             lambda: _stage_train("pretrain", cfg.pretrain, tiny.dir / "model", data_dir, pre, threads)),
        Step(pl, f"LoRA PL-DPO-NLL, {cfg.pldpo.max_steps} steps",
             lambda: _stage_train("pldpo", cfg.pldpo, base_model, data_dir, pl, threads)),
        *([Step(vision, f"vision row: LoRA SFT + BEV encoder, {cfg.vision.max_steps} steps",
                lambda: _stage_vision(cfg, base_model, data_dir, test_dir, vision, threads))]
          if cfg.vision.max_steps else []),
        Step(offline, "offline checks: " + ", ".join(cfg.offline.conditions),
             lambda: _stage_offline(cfg, base_model, adapter, data_dir, test_dir, offline)),
        Step(loop, "closed loop: " + ", ".join(cfg.closed_loop.configurations),
             lambda: _stage_closed_loop(cfg, base_model, adapter, loop)),
    ]
    stages = run_stages(steps)
    report = _report(out, stages, cfg)
    print("\n" + (loop.dir / "results.md").read_text())
    print(f"demo finished in {time.perf_counter() - t0:.0f} s; report: {report}")
    return report
