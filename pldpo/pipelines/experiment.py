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
reads; ``pldpo.pipelines.runner.Stage``) matches:

1. ``data``            — town01 preference data (one seed), a test dataset (seed + 1000) and the base
                         policy's own driving data (``data.pretrain_samples`` rows of seed + 2000)
2. ``tiny_model``      — digit tokenizer + small Llama (``pldpo.training.tiny_model``)
3. ``pretrain``        — full-parameter NLL pretraining on the driving data, the demo's recipe (the
                         stand-in for LMDrive's own training): the base policy shared by all objectives
4. ``obj-<name>``      — one LoRA run per objective (:data:`OBJECTIVES`): SFT only; pairwise DPO
                         (``loss.type=dpo_pairs``, λ = 0); PL-DPO (λ = 0); PL-DPO + λ·NLL with the
                         scene-adaptive β table; PL-DPO + λ·NLL with one fixed β for every scene type;
                         the preference objectives share one reference log-prob cache (``OUT/ref_cache``)
5. ``closed_loop``     — the ten configurations of ``pldpo.evaluation.comparisons`` for the PL-DPO-NLL adapter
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
import time
from dataclasses import replace
from pathlib import Path

from data_gen.generation.action_risk import BranchPointScorer
from data_gen.schema.actions import expert_stops
from pldpo.evaluation.action_check import CHECK_COLUMNS, action_metrics
from pldpo.evaluation.comparisons import (
    run_configurations,
    select_configurations,
    stability,
    stability_table,
    write_experiment_outputs,
)
from pldpo.evaluation.offline_eval import OfflineEvalSpec, evaluate_offline, load_eval_rows
from pldpo.evaluation.route_plot import write_route_plots
from pldpo.pipelines.common_stages import (
    TEST_SEED_OFFSET,
    build_tiny_model_stage,
    closed_loop_suite,
    drive_references,
    final_metrics,
    generate_datasets,
    policy_generators,
    run_training,
    train_vision_policy,
)
from pldpo.pipelines.experiment_config import (
    BASE,
    CHECK_VERSION,
    CLOSED_LOOP_OBJECTIVE,
    OBJECTIVES,
    POLICY_NEGATIVE_OBJECTIVES,
    PRETRAIN_SEED_OFFSET,
    RISK_FIELDS,
    VISION,
    ExperimentConfig,
    ExpObjectives,
    fmt_num,
    objective_overrides,
    policy_label,
    risk_metrics,
    row_records,
)
from pldpo.pipelines.experiment_report import write_report
from pldpo.pipelines.runner import Stage, Step, open_run, run_stages, stage_key
from pldpo.policy import generate_texts, load_vision_policy
from pldpo.training.data import load_rows
from pldpo.training.policy_negatives import add_policy_negatives
from pldpo.training.vision import condition_prompts, row_prefix
from pldpo_core.config import to_dict

__all__ = ["run_experiment", "training_steps", "train_objective", "check_policy"]


# --------------------------------------------------------------------------- #
# the stages
# --------------------------------------------------------------------------- #
def _stage_data(cfg: ExperimentConfig, stage: Stage) -> None:
    d = cfg.data
    generate_datasets(stage.dir, [("dataset", d.num_samples, d.seed), ("test", d.test_samples, d.seed + TEST_SEED_OFFSET),
                                  ("pretrain", d.pretrain_samples, d.seed + PRETRAIN_SEED_OFFSET)], d.prompt_condition)
    stage.finish()


def _stage_pretrain(cfg: ExperimentConfig, model_dir: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    summary = run_training("pretrain_tiny_cpu.yaml", [
        f"model.name_or_path={model_dir}", f"data.path={data_dir}", f"train.output_dir={stage.dir}",
        *cfg.pretrain.train_overrides(), "train.save_every=0", "train.eval_every=0", "eval.action_check_samples=0",
        f"train.cpu_threads={threads}"])
    stage.finish(summary=final_metrics(summary))


def train_objective(name: str, o: ExpObjectives, base: Path, data_dir: Path, out: Path, threads: int,
                    overrides: tuple[str, ...] = ()) -> dict:
    """One LoRA run of objective ``name`` with the objectives' shared settings (steps, lr, batch, seed) on
    ``base`` and ``data_dir`` into ``out``; ``overrides`` go last. Returns the training summary."""
    config_file, own = objective_overrides(name, o)
    return run_training(config_file, own + [
        f"model.name_or_path={base}", f"data.path={data_dir}", f"train.output_dir={out}",
        f"train.max_steps={o.max_steps}", f"train.lr={o.lr}", f"train.per_device_batch_size={o.batch_size}",
        f"train.seed={o.seed}", "train.save_every=0", "train.eval_every=0", "eval.action_check_samples=0",
        f"train.cpu_threads={threads}", *overrides])


def _stage_objective(name: str, cfg: ExperimentConfig, base: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    o = cfg.objectives
    overrides = objective_overrides(name, o)[1]
    cache = []
    if o.share_reference and OBJECTIVES[name][1] == "pldpo":
        # the cache validates its own key (samples, base weights, numerics): a changed base recomputes it
        folder = "ref_cache-negatives" if name in POLICY_NEGATIVE_OBJECTIVES else "ref_cache"  # one per dataset
        cache = ["train.precompute_ref=true", f"train.ref_cache_dir={stage.dir.parent / folder}"]
    summary = train_objective(name, o, base, data_dir, stage.dir, threads, tuple(cache))
    stage.finish(summary=final_metrics(summary), overrides=overrides + cache)


def _stage_negatives(base: Path, data_dir: Path, conditions: list[str], stage: Stage) -> None:
    """The training dataset with the base policy's riskier greedy actions added (``policy_negatives``)."""
    summary = add_policy_negatives(base, data_dir, stage.dir / "dataset", conditions=conditions or None)
    print(f"  policy negatives: {summary['added']} of {summary['asked']} rows asked ({summary['rows']} rows) got one "
          f"({summary['added_by_scene_type']}), {summary['unparsed']} unparsable; base policy's mean risk "
          f"{fmt_num(summary['policy_mean_risk'], '.3f')}, expert's {summary['chosen_mean_risk']:.3f}", flush=True)
    stage.finish(**{k: v for k, v in summary.items() if k not in ("policy", "adapter", "source")})


def _stage_vision(cfg: ExperimentConfig, base: Path, data_dir: Path, stage: Stage, threads: int) -> None:
    """The vision policy (``common_stages.train_vision_policy``); its adapter is ``stage.dir/train/adapter``."""
    summary, changed, seconds = train_vision_policy(cfg.vision, base, data_dir, stage.dir, threads=threads)
    stage.finish(summary=final_metrics(summary), vision_only_rows=changed, train_seconds=round(seconds, 1))


def _check_rows(cfg: ExperimentConfig, test_dir: Path) -> tuple[list[dict], BranchPointScorer]:
    """The test rows of the generated-action check (with enough expert stops) and their risk scorer."""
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
    return rows, scorer


def _check_plan(policy: str, cfg: ExperimentConfig, vision: bool) -> list[tuple[str, str]]:
    """The (condition, noise level) pairs a policy's check generates actions under."""
    levels = cfg.noise.ordered()
    todo = [(c, levels[0]) for c in (cfg.vision.conditions if vision else cfg.offline.conditions)]
    if policy in cfg.noise.policies and not vision:
        todo += [(c, lv) for lv in levels[1:] for c in cfg.noise.conditions]
        todo += [(c, levels[0]) for c in cfg.noise.conditions if c not in cfg.offline.conditions]
    return todo


def _check_condition(result: dict, key: str, texts: list[str], prompts: list[str], rows: list[dict],
                     ego: list[float], scorer: BranchPointScorer) -> float:
    """Score one condition's generated ``texts`` into ``result`` (actions, records, risk, texts); ``ego`` = the
    rows' ego speeds [m/s]. Returns the seconds spent on the risk rollouts."""
    expert = [r["chosen_action"] for r in rows]
    types = result["scene_types"]
    result["actions"][key] = action_metrics(texts, expert, types, ego, prompts)
    t = time.perf_counter()
    scored = scorer.score(rows, texts)  # an unparsable text is not rolled out: its risk fields are None
    seconds = time.perf_counter() - t
    result["records"][key] = [{**rec, **{k: sc[k] for k in RISK_FIELDS}}
                              for rec, sc in zip(row_records(texts, expert, ego), scored)]
    result["risk"][key] = risk_metrics(result["records"][key], types)
    result["texts"][key] = texts
    a, r = result["actions"][key]["all"], result["risk"][key]["all"]
    print(f"  {result['policy']:>18} {key:>16}: parse {a['parse_rate']:.2f}  ADE {fmt_num(a['ade'])}  "
          f"turn {fmt_num(a['turn_acc'])}  stop/go {fmt_num(a['stop_go_bal_acc'])}  risk {fmt_num(r['risk'])}  "
          f"collision {fmt_num(r['collision'])}", flush=True)
    return seconds


def check_policy(policy: str, cfg: ExperimentConfig, base: Path, adapter: Path | None, data_dir: Path,
                 test_dir: Path, stage: Stage) -> None:
    """Generated actions (clean conditions + noise levels) and ranking metrics of one policy; a vision policy
    (``vision.json`` beside its adapter) gets each row's visual prefix and is checked under ``vision.conditions``."""
    model, tok, encoder, ref_encoder = load_vision_policy(base, adapter)
    rows, scorer = _check_rows(cfg, test_dir)
    types = [r["scene_type"] for r in rows]
    result: dict = {"policy": policy, "rows": len(rows), "ids": [r["id"] for r in rows], "scene_types": types,
                    "actions": {}, "records": {}, "texts": {}, "risk": {}}
    risk_seconds = 0.0
    if policy == BASE:  # the reference: the expert's chosen action, rolled out the same way
        t = time.perf_counter()
        records = [{k: r[k] for k in RISK_FIELDS} for r in scorer.score(rows, [r["chosen_action"] for r in rows])]
        result["expert_records"], result["expert_risk"] = records, risk_metrics(records, types)
        risk_seconds += time.perf_counter() - t
    prefix = None if encoder is None else row_prefix(encoder, rows)  # (N, L, H), once per row
    ego = [json.loads(r["scene"])["ego"]["speed"] for r in rows]
    clean = cfg.noise.ordered()[0]
    for cond, level in _check_plan(policy, cfg, vision=encoder is not None):
        prompts = condition_prompts(rows, cond, cfg.noise.config(level))
        texts = generate_texts(model, tok, prompts, batch_size=cfg.offline.batch_size, prefix_embeds=prefix)
        risk_seconds += _check_condition(result, cond if level == clean else f"{cond}@{level}", texts, prompts,
                                         rows, ego, scorer)
    result["risk_seconds"] = round(risk_seconds, 1)
    if adapter is not None and cfg.offline.ranking_rows > 0:
        eval_rows = load_eval_rows(data_dir, eval_fraction=0.1, max_rows=cfg.offline.ranking_rows)
        spec = OfflineEvalSpec(conditions=list(cfg.offline.conditions), max_length=512, batch_size=16,
                               beta_by_scene=dict(cfg.objectives.beta_by_scene))
        result["ranking"] = evaluate_offline(model, tok, eval_rows, spec, encoder=encoder, ref_encoder=ref_encoder)
    (stage.dir / "check.json").write_text(json.dumps(result) + "\n")
    stage.finish()


def _second_seeds(cfg: ExperimentConfig, suite, configs, factory, routes, first: dict, stage: Stage) -> None:
    """The same configurations on a disjoint seed set (route seeds + ``stability_seed_offset``): do the verdicts
    hold? Writes ``second_seeds/`` and ``stability.json`` / ``.md``."""
    c = cfg.closed_loop
    second = replace(suite, routes=[replace(r, seed=r.seed + c.stability_seed_offset) for r in suite.routes])
    rows2 = run_configurations(second, configs, factory, routes=routes, noise=cfg.noise.config(c.noise_level),
                               progress=True)
    again = write_experiment_outputs(rows2, stage.dir / "second_seeds",
                                     title=f"{_loop_title(cfg, suite)}, route seeds + {c.stability_seed_offset}")
    table = stability(*(json.loads(paths["paired_json"].read_text()) for paths in (first, again)))
    (stage.dir / "stability.json").write_text(json.dumps(table, indent=1) + "\n")
    (stage.dir / "stability.md").write_text("\n".join(stability_table(table)) + "\n")


def _route_pictures(cfg: ExperimentConfig, suite, configs, factory, routes, stage: Stage) -> None:
    """Route pictures of ``plot_routes`` on the ``plot_towns`` routes: the same runs driven again with their
    record kept; ``routes/results.json`` holds the drawn runs' own scores (driven in a smaller batch, they may
    differ from the main run's by rounding)."""
    c = cfg.closed_loop
    drawn = [r.name for r in suite.routes if r.town in c.plot_towns and (routes is None or r.name in routes)]
    plotted = [x for x in configs if x.id in c.plot_routes]
    if not (drawn and plotted):
        return
    drives: dict = {}
    drawn_rows = run_configurations(suite, plotted, factory, routes=drawn, noise=cfg.noise.config(c.noise_level),
                                    drives=drives)
    for name, recorded in drives.items():
        write_route_plots(recorded, stage.dir / "routes", prefix=name)
    (stage.dir / "routes" / "results.json").write_text(json.dumps(drawn_rows, indent=1) + "\n")


def _loop_title(cfg: ExperimentConfig, suite) -> str:
    c = cfg.closed_loop
    return f"Closed loop ({suite.name}, {c.route_length_m:.0f} m routes, {c.repetitions} repetitions)"


def _stage_closed_loop(cfg: ExperimentConfig, base: Path, adapter: Path, stage: Stage) -> None:
    c = cfg.closed_loop
    suite = closed_loop_suite(c.policy_period_s, c.repetitions, c.route_length_m, stage)
    configs = select_configurations(",".join(c.configurations))
    factory = policy_generators(base, adapter)
    log: dict = {}
    routes = list(c.routes) or None
    rows = run_configurations(suite, configs, factory, routes=routes, noise=cfg.noise.config(c.noise_level),
                              progress=True, log=log)
    if c.references:
        rows += drive_references(suite, routes)
    first = write_experiment_outputs(rows, stage.dir, title=_loop_title(cfg, suite))
    (stage.dir / "interventions.json").write_text(json.dumps(log, indent=1) + "\n")
    if c.stability_seed_offset:
        _second_seeds(cfg, suite, configs, factory, routes, first, stage)
    _route_pictures(cfg, suite, configs, factory, routes, stage)
    stage.finish()


# --------------------------------------------------------------------------- #
# entry point
# --------------------------------------------------------------------------- #
def training_steps(cfg: ExperimentConfig, out: Path, threads: int) -> tuple[list[Step], dict[str, Stage]]:
    """data → tiny model → pretrain → (negatives) → one LoRA stage per objective (+ the vision policy); returns
    the steps and the objective stages by policy name."""
    data = Stage(out, "data", stage_key("experiment", to_dict(cfg.data)))
    tiny = Stage(out, "tiny_model", stage_key(to_dict(cfg.model), data.key))
    pre = Stage(out, "pretrain", stage_key(to_dict(cfg.pretrain), tiny.key))
    data_dir, base = data.dir / "dataset", pre.dir / "model"
    drive_dir = data.dir / "pretrain" if cfg.data.pretrain_samples else data_dir  # the base policy's driving data
    o = cfg.objectives
    shared = o.shared()
    steps = [Step(data, "generate the town01 data, the test dataset and the driving data", lambda: _stage_data(cfg, data)),
             Step(tiny, "build the tiny Llama and its digit tokenizer",
                  lambda: build_tiny_model_stage(cfg.model, drive_dir, tiny)),
             Step(pre, f"full-parameter pretraining, {cfg.pretrain.max_steps} steps (the base policy)",
                  lambda: _stage_pretrain(cfg, tiny.dir / "model", drive_dir, pre, threads))]
    neg_settings = ("policy-negatives-1", *([o.negatives_conditions] if o.negatives_conditions else []))
    neg = Stage(out, "negatives", stage_key(*neg_settings, pre.key, data.key))
    if any(n in POLICY_NEGATIVE_OBJECTIVES for n in o.names):
        steps.append(Step(neg, "add the base policy's own risky actions to the training data as rejected candidates",
                          lambda: _stage_negatives(base, data_dir, o.negatives_conditions, neg)))
    objectives = {}
    for name in o.names:
        negatives = name in POLICY_NEGATIVE_OBJECTIVES
        st = objectives[name] = Stage(out, f"obj-{name}", stage_key(name, shared, neg.key if negatives else pre.key))
        steps.append(Step(st, f"LoRA {OBJECTIVES[name][0]}, {o.max_steps} steps",
                          lambda n=name, s=st, d=neg.dir / "dataset" if negatives else data_dir:
                          _stage_objective(n, cfg, base, d, s, threads)))
    if cfg.vision.max_steps > 0:
        vis = objectives[VISION] = Stage(out, f"obj-{VISION}", stage_key(to_dict(cfg.vision), pre.key))
        steps.append(Step(vis, f"LoRA SFT + BEV encoder (the vision policy), {cfg.vision.max_steps} steps",
                          lambda: _stage_vision(cfg, base, data_dir, vis, threads)))
    return steps, objectives


def _closed_loop_step(cfg: ExperimentConfig, out: Path, objectives: dict[str, Stage]) -> list[Step]:
    """The closed loop right after training: its paired verdicts are the run's instrument, the checks follow."""
    if not cfg.closed_loop.enabled:
        return []
    if CLOSED_LOOP_OBJECTIVE not in objectives:
        raise ValueError(f"the closed loop drives the {CLOSED_LOOP_OBJECTIVE} adapter: add it to objectives.names "
                         "or set closed_loop.enabled=false")
    c, cl_obj, base = cfg.closed_loop, objectives[CLOSED_LOOP_OBJECTIVE], out / "pretrain" / "model"
    loop = Stage(out, "closed_loop", stage_key(to_dict(c), cfg.noise.levels[c.noise_level], cfg.noise.seed, cl_obj.key))
    return [Step(loop, "closed loop: " + ", ".join(c.configurations),
                 lambda: _stage_closed_loop(cfg, base, cl_obj.dir / "adapter", loop))]


def _check_steps(cfg: ExperimentConfig, out: Path, stages: dict[str, Stage],
                 objectives: dict[str, Stage]) -> tuple[list[Step], dict[str, Stage]]:
    """One offline check per policy (the base and every objective); returns the steps and the check stages."""
    data, pre = stages["data"], stages["pretrain"]
    base, data_dir, test_dir = pre.dir / "model", data.dir / "dataset", data.dir / "test"
    adapters = {n: s.dir / ("train/adapter" if n == VISION else "adapter") for n, s in objectives.items()}
    settings = (to_dict(cfg.offline), to_dict(cfg.noise), to_dict(cfg.vision), CHECK_VERSION)
    checks = {BASE: Stage(out, f"check-{BASE}", stage_key(settings, pre.key, data.key))}
    checks.update({n: Stage(out, f"check-{n}", stage_key(settings, s.key, data.key)) for n, s in objectives.items()})
    steps = []
    for name, st in checks.items():
        adapter = adapters.get(name)
        steps.append(Step(st, f"offline checks of {policy_label(name)}",
                          lambda n=name, s=st, a=adapter: check_policy(n, cfg, base, a, data_dir, test_dir, s)))
    return steps, checks


def run_experiment(out: str | Path, config: str | Path | None = None, overrides=()) -> Path:
    """Run (or resume) every stage into ``out``; returns the report path."""
    cfg, out, threads = open_run(ExperimentConfig, out, config, overrides, "experiment_config.yaml")
    t0 = time.perf_counter()
    steps, objectives = training_steps(cfg, out, threads)
    steps += _closed_loop_step(cfg, out, objectives)
    check_steps, checks = _check_steps(cfg, out, {s.stage.name: s.stage for s in steps}, objectives)
    stages = run_stages(steps + check_steps)
    results = {n: json.loads((st.dir / "check.json").read_text()) for n, st in checks.items()}
    report = write_report(cfg, out, stages, results, time.perf_counter() - t0)
    print(f"experiment finished in {time.perf_counter() - t0:.0f} s; report: {report}")
    return report
