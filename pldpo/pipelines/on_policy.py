"""On-policy iteration: the policy collects rankings in the states it drives into, PL-DPO-NLL learns them, repeat.

    pldpo iterate --config configs/experiments/on_policy.yaml --out runs/on-policy
    pldpo iterate --config configs/experiments/on_policy.yaml --out runs/iterate-quick --quick   # seconds
    pldpo iterate --out runs/on-policy rounds.count=2 rounds.reference=base rounds.data=accumulated

Stages under ``OUT/<stage>/``, hash-keyed and resumable like ``pldpo experiment`` (``pldpo.pipelines.runner``):

1. ``data``, ``tiny_model``, ``pretrain``, ``obj-sft``, ``obj-pl_nll`` — the experiment's own stages with its
   keys (:func:`pldpo.pipelines.experiment.training_steps`): the generated (expert-state) data, the base
   policy, SFT and off-policy PL-DPO-NLL on it.
2. per round k = 1..``rounds.count``:
   ``round-k-data``  — ``pldpo collect`` with the current policy (round 1: the base; then round k − 1's policy):
                       ``rounds.samples`` rows of town01 routes it drives, seed ``rounds.seed + k``,
                       ``collect.iteration = k`` (every round's data kept in its own folder);
   ``round-k-pldpo`` — LoRA PL-DPO-NLL (the ``objectives`` settings of the off-policy run: same steps, lr,
                       batch, seed, λ, β table) on ``rounds.data`` (this round's rows, every round's so far, or
                       those plus the generated data). ``rounds.reference=previous``: trained on round k − 1's
                       policy merged into its weights (``merged/``, the next round's policy), which is its
                       reference; ``base``: on the base with the base as reference (the policy = base + adapter).
3. ``loop-<policy>`` — each policy (base, SFT, off-policy, each round) under each ``closed_loop.conditions``
   text on the same paper16 routes, seeds and repetitions (80 paired runs per configuration at the paper's
   protocol), and again on disjoint seeds; ``closed_loop/`` puts them side by side (rebuilt every run): DS / RC /
   IS with 95 % CIs, the paired differences of :func:`pldpo.pipelines.on_policy_config.comparisons` with
   half-width and MDE, split into town01 and the other towns, and the two seed sets' verdicts.
4. ``check-<policy>`` — the experiment's generated-action check (``pldpo.pipelines.experiment.check_policy``):
   greedy actions on the test rows, each rolled out and risk-scored at its row's branch point.
5. ``report.md`` — rebuilt every run (``pldpo.pipelines.on_policy_report``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import datasets

from data_gen.generation.generation_config import GenerateConfig
from data_gen.schema import dataset_io
from pldpo import CONFIGS
from pldpo.collection.collect import collect_dataset, format_summary
from pldpo.evaluation.agents import LMGenerator, PolicyAgent
from pldpo.evaluation.closed_loop import Lane, run_lanes
from pldpo.evaluation.comparisons import (
    paired_by_town,
    paired_differences,
    plot_paired,
    plot_results,
    result_row,
    stability,
)
from pldpo.pipelines.common_stages import closed_loop_suite, final_metrics
from pldpo.pipelines.experiment import check_policy, train_objective, training_steps
from pldpo.pipelines.experiment_config import BASE, CHECK_VERSION
from pldpo.pipelines.on_policy_config import (
    OFF_POLICY,
    SFT,
    OnPolicyConfig,
    comparisons,
    policy_label,
    round_name,
)
from pldpo.pipelines.on_policy_report import write_report
from pldpo.pipelines.runner import Stage, Step, open_run, run_stages, stage_key
from pldpo.policy import load_policy
from pldpo_core.config import load_config, to_dict

__all__ = ["run_iterate", "Policy", "closed_loop_rows", "paired_all", "pooled_rows", "write_closed_loop",
           "keep_riskiest"]

CLOSED_LOOP_METRICS = ("ds", "rc", "is")


@dataclass
class Policy:
    """A measured policy: its model folder, its adapter (None: the model alone), the stage that made it, and the
    folder ``pldpo collect --policy`` takes for it."""

    model: Path
    adapter: Path | None
    stage: Stage
    source: Path


# --------------------------------------------------------------------------- #
# the round stages
# --------------------------------------------------------------------------- #
def _stage_collect(cfg: OnPolicyConfig, k: int, policy: Policy, stage: Stage, threads: int) -> None:
    r = cfg.rounds
    gen = load_config(GenerateConfig, CONFIGS / "data" / "town01.yaml",
                      [f"num_samples={r.samples}", f"seed={r.seed + k}", f"batch_size={r.batch_size}",
                       f"prompt_condition={cfg.data.prompt_condition}"])
    summary = collect_dataset(gen, replace(cfg.collect, iteration=k), policy.source, stage.dir / "dataset")
    print(format_summary(summary), flush=True)
    stage.finish(threads=threads, **{k: v for k, v in summary.items() if k != "label_checks_rows"})


def keep_riskiest(row: dict, k: int) -> dict:
    """``row`` with only its ``k`` riskiest rejected candidates (the last ``k``: rejected are least risky first),
    every per-candidate column cut alike (``source`` and ``risk_components`` hold the chosen first)."""
    if len(row["rejected"]) <= k:
        return row
    cut = {name: row[name][-k:] for name in ("rejected", *dataset_io.REJECTED_LISTS)}
    cut["source"] = row["source"][:1] + row["source"][1:][-k:]
    comps = json.loads(row["risk_components"])
    cut["risk_components"] = json.dumps(comps[:1] + comps[1:][-k:])
    return {**row, **cut}


def _round_rows(cfg: OnPolicyConfig, k: int, data_dir: Path, stage: Stage) -> Path:
    """The training rows of round ``k`` (``rounds.data``): its collection's folder, or a dataset of every round's
    rows so far (+ the generated data) written to ``stage.dir/data`` with the columns all of them share; with
    ``rounds.max_rejected`` the collected rows keep only that many rejected candidates (:func:`keep_riskiest`)."""
    own = [stage.dir.parent / f"round-{j}-data" / "dataset" for j in range(1, k + 1)]
    if cfg.rounds.data == "round" and cfg.rounds.max_rejected is None:
        return own[-1]
    own = own[-1:] if cfg.rounds.data == "round" else own
    parts = [dataset_io.load_saved_dataset(p) for p in own]
    if cfg.rounds.max_rejected is not None:
        parts = [p.map(keep_riskiest, fn_kwargs={"k": cfg.rounds.max_rejected}) for p in parts]
    parts += [dataset_io.load_saved_dataset(data_dir)] if cfg.rounds.data == "with_expert" else []
    shared = [c for c in parts[0].column_names if all(c in p.column_names for p in parts)]
    merged = datasets.concatenate_datasets([p.select_columns(shared) for p in parts])
    merged.save_to_disk(str(stage.dir / "data"))
    return stage.dir / "data"


def _stage_round_training(cfg: OnPolicyConfig, k: int, start: Path, data_dir: Path, stage: Stage,
                          threads: int) -> None:
    rows = _round_rows(cfg, k, data_dir, stage)
    merge = cfg.rounds.reference == "previous"
    summary = train_objective(OFF_POLICY, cfg.objectives, start, rows, stage.dir, threads,
                              (f"train.merge_adapter={str(merge).lower()}",))
    stage.finish(summary=final_metrics(summary), start=str(start), rows=str(rows))


def _round_steps(cfg: OnPolicyConfig, out: Path, base: Policy, data: Stage, threads: int) -> tuple[list[Step], dict]:
    """collect → PL-DPO-NLL for every round; returns the steps and the rounds' policies by name."""
    r, o = cfg.rounds, cfg.objectives
    shared = o.shared()
    collect_settings = (to_dict(cfg.collect), r.samples, r.seed, r.batch_size, cfg.data.prompt_condition)
    steps, policies, current, data_keys = [], {}, base, []
    for k in range(1, r.count + 1):
        col = Stage(out, f"round-{k}-data", stage_key("collect", k, collect_settings, current.stage.key))
        data_keys.append(col.key)
        start = base if r.reference == "base" else current
        used = data_keys if r.data != "round" else data_keys[-1:]
        fit = Stage(out, f"round-{k}-pldpo", stage_key("round", k, shared, r.reference, r.data, start.stage.key, used,
                                                        data.key if r.data == "with_expert" else None,
                                                        *([r.max_rejected] if r.max_rejected is not None else [])))
        steps += [Step(col, f"round {k}: collect {r.samples} rows with {current.stage.name}'s policy",
                       lambda k=k, p=current, s=col: _stage_collect(cfg, k, p, s, threads)),
                  Step(fit, f"round {k}: LoRA PL-DPO-NLL on its rows ({r.data}), {o.max_steps} steps",
                       lambda k=k, m=start.model, s=fit: _stage_round_training(cfg, k, m, data.dir / "dataset", s,
                                                                                threads))]
        if r.reference == "previous":
            current = Policy(fit.dir / "merged", None, fit, fit.dir / "merged")
        else:
            current = Policy(base.model, fit.dir / "adapter", fit, fit.dir)
        policies[round_name(k)] = current
    return steps, policies


# --------------------------------------------------------------------------- #
# the closed loop: one stage per policy, compared in the report
# --------------------------------------------------------------------------- #
def closed_loop_rows(cfg: OnPolicyConfig, suite, name: str, generator) -> list[dict]:
    """One results row per closed-loop condition of policy ``name`` (its text ``generator``, e.g. an
    ``LMGenerator``), its conditions driven in lockstep over the suite's runs (``run_lanes``); a row's ``config``
    is ``<policy>+<condition>``. Every policy drives the same routes, seeds and repetitions, so the rows of two
    policies pair up run by run."""
    c = cfg.closed_loop
    lanes = []
    for cond in c.conditions:
        agent = PolicyAgent(generator, cond)
        agent.name = f"{name}+{cond}"
        lanes.append(Lane(agent))
    results = run_lanes(suite, lanes, routes=list(c.routes) or None, progress=True)
    return [result_row(f"{name}+{cond}", res, suite, label=f"{policy_label(name)}, {cond}", policy=name,
                       condition=cond) for cond, res in zip(c.conditions, results)]


def _stage_loop(cfg: OnPolicyConfig, name: str, policy: Policy, stage: Stage) -> None:
    """``results.json`` of one policy on the suite, and ``second_seeds.json`` on route seeds + the offset."""
    c = cfg.closed_loop
    suite = closed_loop_suite(c.policy_period_s, c.repetitions, c.route_length_m, stage)
    model, tok = load_policy(str(policy.model), adapter_dir=None if policy.adapter is None else str(policy.adapter))
    generator = LMGenerator(model, tok, use_adapter=policy.adapter is not None)  # loaded once for both seed sets
    rows = closed_loop_rows(cfg, suite, name, generator)
    (stage.dir / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    if c.stability_seed_offset:
        second = replace(suite, routes=[replace(r, seed=r.seed + c.stability_seed_offset) for r in suite.routes])
        rows = closed_loop_rows(cfg, second, name, generator)
        (stage.dir / "second_seeds.json").write_text(json.dumps(rows, indent=1) + "\n")
    stage.finish()


def paired_all(cfg: OnPolicyConfig, rows: list[dict]) -> list[dict]:
    """Every comparison of ``comparisons(cfg)`` under every closed-loop condition, for DS, RC and IS."""
    comps = _loop_comparisons(cfg)
    return [d for m in CLOSED_LOOP_METRICS for d in paired_differences(rows, m, comparisons=comps)]


def _loop_comparisons(cfg: OnPolicyConfig) -> list[tuple[str, str, str]]:
    return [(f"{a}+{cond}", f"{b}+{cond}", f"{label} ({cond})") for cond in cfg.closed_loop.conditions
            for a, b, label in comparisons(cfg)]


def write_closed_loop(cfg: OnPolicyConfig, loops: dict[str, Stage], folder: Path) -> None:
    """Every policy's closed-loop rows side by side in ``folder``: ``results.json``, ``paired.json`` (DS, RC, IS),
    ``by_town.json`` (DS, town01 against the other towns), ``ds.png``, ``paired.png`` and, with the second seed
    set, ``second_seeds/``, ``stability.json`` (the DS verdicts of both sets) and ``pooled.json`` (the paired
    differences over both sets' runs together)."""
    sets = {"results.json": folder, "second_seeds.json": folder / "second_seeds"}
    paired, rows_of = {}, {}
    for file, out in sets.items():
        if not all((st.dir / file).exists() for st in loops.values()):
            continue
        rows = rows_of[file] = [r for st in loops.values() for r in json.loads((st.dir / file).read_text())]
        out.mkdir(parents=True, exist_ok=True)
        paired[file] = paired_all(cfg, rows)
        (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
        (out / "paired.json").write_text(json.dumps(paired[file], indent=1) + "\n")
        by_town = paired_by_town(rows, comparisons=_loop_comparisons(cfg))
        (out / "by_town.json").write_text(json.dumps(by_town, indent=1) + "\n")
        plot_results(rows, out)
        plot_paired([p for p in paired[file] if p["metric"] == "ds"], out)
    if len(paired) == 2:
        ds = [[p for p in ps if p["metric"] == "ds"] for ps in paired.values()]
        (folder / "stability.json").write_text(json.dumps(stability(*ds), indent=1) + "\n")
        both = pooled_rows(*rows_of.values())
        (folder / "pooled.json").write_text(json.dumps(paired_all(cfg, both), indent=1) + "\n")


def pooled_rows(first: list[dict], second: list[dict]) -> list[dict]:
    """The rows of both seed sets as one: every configuration's runs of the two (disjoint) seed sets together, so
    its paired differences are taken over twice the pairs (the MDE shrinks by about √2)."""
    runs = {r["config"]: r["routes"] for r in second}
    return [{**r, "routes": r["routes"] + runs[r["config"]]} for r in first if r["config"] in runs]


# --------------------------------------------------------------------------- #
# entry point
# --------------------------------------------------------------------------- #
def run_iterate(out: str | Path, config: str | Path | None = None, overrides=()) -> Path:
    """Run (or resume) every stage into ``out``; returns the report path."""
    cfg, out, threads = open_run(OnPolicyConfig, out, config, overrides, "on_policy_config.yaml")
    t0 = time.perf_counter()
    exp = cfg.experiment()
    steps, objectives = training_steps(exp, out, threads)
    stages = {s.stage.name: s.stage for s in steps}
    data, pre = stages["data"], stages["pretrain"]
    base = Policy(pre.dir / "model", None, pre, pre.dir / "model")
    policies = {BASE: base, **{n: Policy(base.model, objectives[n].dir / "adapter", objectives[n], objectives[n].dir)
                               for n in (SFT, OFF_POLICY)}}
    round_steps, rounds = _round_steps(cfg, out, base, data, threads)
    steps += round_steps
    policies.update(rounds)
    loops = {}
    if cfg.closed_loop.enabled:  # run before the checks: the paired verdicts are the run's instrument
        for name, p in policies.items():
            st = loops[name] = Stage(out, f"loop-{name}", stage_key("loop", to_dict(cfg.closed_loop), p.stage.key))
            steps.append(Step(st, f"closed loop of {policy_label(name)} under {', '.join(cfg.closed_loop.conditions)}",
                              lambda n=name, p=p, s=st: _stage_loop(cfg, n, p, s)))
    checks = {}
    for name, p in policies.items():
        st = checks[name] = Stage(out, f"check-{name}", stage_key(to_dict(cfg.offline), CHECK_VERSION, p.stage.key,
                                                                   data.key))
        steps.append(Step(st, f"offline check of {policy_label(name)}",
                          lambda n=name, p=p, s=st: check_policy(n, exp, p.model, p.adapter, data.dir / "dataset",
                                                                 data.dir / "test", s)))
    done = run_stages(steps)
    if loops:
        write_closed_loop(cfg, loops, out / "closed_loop")
    results = {n: json.loads((st.dir / "check.json").read_text()) for n, st in checks.items()}
    report = write_report(cfg, out, done, results, time.perf_counter() - t0)
    print(f"iterate finished in {time.perf_counter() - t0:.0f} s; report: {report}")
    return report
