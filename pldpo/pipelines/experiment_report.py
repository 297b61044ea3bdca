"""The experiment's report: ``OUT/report.md`` with its tables, paired differences and plots, rebuilt from the
stages' outputs on every run (:func:`write_report`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pldpo.evaluation.action_check import TABLE_COLUMNS, metric_cells
from pldpo.evaluation.comparisons import results_markdown
from pldpo.evaluation.paired_stats import NOT_DISTINGUISHABLE
from pldpo.pipelines.common_stages import TEST_SEED_OFFSET
from pldpo.pipelines.experiment_config import (
    BASE,
    CLOSED_LOOP_OBJECTIVE,
    EXPERT,
    OBJECTIVES,
    POLICY_NEGATIVE_OBJECTIVES,
    PRETRAIN_SEED_OFFSET,
    ROW_METRICS,
    ExperimentConfig,
    fmt_num,
    offline_paired,
    paired_rows,
    policy_label,
)
from pldpo.pipelines.runner import Stage
from pldpo_core.plots import pyplot, save_figure

__all__ = ["write_report"]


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
        return (f"{m['n']} | {m['parse_failures']} | {fmt_num(m['risk'], '.3f')} | {fmt_num(m['collision'])} | "
                f"{fmt_num(m['red_light'])} | {fmt_num(m['off_road'])}")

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
        return f"{fmt_num(m['risk'], '.2f')} / {fmt_num(m['collision'])} (n={m['n']}){fail}"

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


def _intro_lines(cfg: ExperimentConfig, stages: dict[str, Stage], checks: dict, seconds: float) -> list[str]:
    o = cfg.objectives
    return ["# pldpo experiment report", "",
            f"Every objective: LoRA on the same pretrained base, {o.max_steps} steps × {o.batch_size} samples at lr "
            f"{o.lr:g}, seed {o.seed}, λ = {o.nll_weight:g} for the +NLL objectives (their NLL: the {o.nll_reduction} "
            f"over the chosen action's tokens), fixed β = {o.beta_fixed():.3f}. "
            f"Generated actions on {checks[next(iter(checks))]['rows']} rows of a test dataset of seed "
            f"{cfg.data.seed + TEST_SEED_OFFSET} (no training scene). Wall time of this run: {seconds:.0f} s "
            f"(stages reused from an earlier run count 0); the stages' own times add up to "
            f"{sum(st.info().get('seconds', 0) for st in stages.values()):.0f} s.", ""]


def _data_lines(cfg: ExperimentConfig, stages: dict[str, Stage]) -> list[str]:
    o = cfg.objectives
    ds = json.loads((stages["data"].dir / "dataset" / "summary.json").read_text())
    shares = ", ".join(f"{t} {v:.1%}" for t, v in ds["scene_type_share"].items())
    lines = ["## Data", "", f"- {ds['samples']} town01 samples (seed {cfg.data.seed}); scene types: {shares}",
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
                     f"{fmt_num(ng.get('policy_mean_risk'), '.3f')} against the expert's "
                     f"{fmt_num(ng.get('chosen_mean_risk'), '.3f')}; {ng.get('unparsed')} unparsable actions")
    return lines + [""]


def _training_lines(stages: dict[str, Stage]) -> list[str]:
    lines = ["## Training", "", "| stage | objective | steps | seconds | final held-out metrics |",
             "|---|---|---:|---:|---|"]
    for name, st in stages.items():
        if name != "pretrain" and not name.startswith("obj-"):
            continue
        info = st.info()
        s = info.get("summary", {})
        metrics = ", ".join(f"{k.split('/', 1)[1]}={v:.3g}" for k, v in s.items()
                            if k.count("/") == 1 and not k.endswith("/n"))
        label = "full-parameter NLL (base policy)" if name == "pretrain" else policy_label(name[4:])
        lines.append(f"| {name} | {label} | {s.get('steps', '?')} | {info.get('seconds')} | {metrics} |")
    return lines


def _actions_lines(cfg: ExperimentConfig, checks: dict, out: Path) -> list[str]:
    cc = cfg.offline.compare_condition
    lines = ["", "## Generated actions per objective × condition (fresh scenes, greedy)", "",
             "ADE / FDE [m] and speed MAE [m/s] against the expert (parsed rows), turn accuracy on rows whose "
             "expert turns, stop-vs-go balanced accuracy (also on rows whose prompt names a reason), each with its "
             "95 % interval; `cond@level` = under that perception-noise level.", "",
             "| policy | condition | " + " | ".join(TABLE_COLUMNS) + " |", "|---|---|" + "---:|" * len(TABLE_COLUMNS)]
    for policy, c in checks.items():
        for key, groups in c["actions"].items():
            lines.append(f"| {policy} | {key} | {metric_cells(groups['all'])} |")
    groups = sorted({g for c in checks.values() for g in c["actions"].get(cc, {}) if g != "all"})
    lines += ["", f"Per scene type ({cc} text): ADE [m] / turn accuracy / stop-go balanced accuracy", "",
              "| policy | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
    for policy, c in checks.items():
        cells = []
        for g in groups:
            m = c["actions"].get(cc, {}).get(g)
            cells.append("–" if m is None else f"{fmt_num(m['ade'])} / {fmt_num(m['turn_acc'])} / "
                                               f"{fmt_num(m['stop_go_bal_acc'])} (n={m['n']})")
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    return lines + ["", f"![actions]({_plot_actions(checks, cfg.offline.conditions, out).name})",
                    f"![actions by scene type]({_plot_scene_types(checks, cc, out).name})", ""]


def _ranking_lines(checks: dict) -> list[str]:
    lines = ["## Ranking metrics of the implicit reward (held-out training rows)", "",
             "r_i = β_s (log πθ − log πref), reference = the pretrained base (adapter off); "
             "for SFT the rewards measure what SFT moved.", "",
             "| objective | condition | n | top-1 | full order | Kendall τ | margin | expert NLL |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for policy, c in checks.items():
        for cond, g in (c.get("ranking") or {}).get("conditions", {}).items():
            m = g["all"]
            lines.append(f"| {policy} | {cond} | {int(m['n'])} | {m['top1']:.3f} | {m['full_order']:.3f} | "
                         f"{m['kendall_tau']:.3f} | {m['margin']:.3f} | {m['expert_nll']:.3f} |")
    return lines


def _summary_lines(main: list[dict], stages: dict[str, Stage]) -> list[str]:
    """The report's summary: the offline differences that matter and the closed loop's main verdicts."""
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
    return summary + [""]


def _paired_offline_lines(cfg: ExperimentConfig, paired: list[dict], main: list[dict], out: Path) -> list[str]:
    cc = cfg.offline.compare_condition
    lines = ["", "## Paired differences offline (same test rows, 95 % bootstrap CI over rows)", "",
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
    return lines


def _route_picture_lines(cfg: ExperimentConfig, loop: Path, out: Path) -> list[str]:
    """The table of the drawn runs, with their own scores (``routes/results.json``)."""
    if not (loop / "routes" / "results.json").exists():
        return []
    drawn = json.loads((loop / "routes" / "results.json").read_text())
    runs = {(r["config"], x["route"], x["seed"]): x for r in drawn for x in r["routes"]}
    lines = ["", f"### Route pictures ({', '.join(cfg.closed_loop.plot_towns)}): `{(loop / 'routes').relative_to(out)}/`",
             "", "| configuration | route | seed | DS | RC | termination | picture |", "|---|---|---:|---:|---:|---|---|"]
    for (config, route, seed), run in sorted(runs.items()):
        png = loop / "routes" / f"{config}-{route}-s{seed}.png"
        if png.exists():
            lines.append(f"| {config} | {route} | {seed} | {run['ds']:.1f} | {run['rc']:.1f} | "
                         f"{run.get('termination', '')} | [png]({png.relative_to(out)}) |")
    return lines


def _stability_lines(cfg: ExperimentConfig, loop: Path, out: Path) -> list[str]:
    if not (loop / "stability.md").exists():
        return []
    table = json.loads((loop / "stability.json").read_text())
    agree = sum(r["same_verdict"] for r in table)
    return ["", f"### Stability: the same configurations on route seeds + {cfg.closed_loop.stability_seed_offset} "
                f"(disjoint), `{(loop / 'second_seeds').relative_to(out)}/results.md`", "",
            f"{agree} of {len(table)} verdicts agree; "
            f"{sum(r['same_sign'] for r in table)} of {len(table)} differences keep their sign.", "",
            (loop / "stability.md").read_text()]


def _closed_loop_lines(cfg: ExperimentConfig, stages: dict[str, Stage], out: Path) -> list[str]:
    lines = ["", "## Closed loop", ""]
    if "closed_loop" not in stages:
        return lines + ["closed loop disabled (`closed_loop.enabled=false`)"]
    loop = stages["closed_loop"].dir
    rows = json.loads((loop / "results.json").read_text())
    paired_cl = json.loads((loop / "paired.json").read_text())
    c = cfg.closed_loop
    lines += [f"`pldpo*` = base + the {OBJECTIVES[CLOSED_LOOP_OBJECTIVE][0]} adapter, `base*` = the pretrained "
              f"base policy; {len(c.routes) or 16} routes × {c.repetitions} repetitions, {c.route_length_m:.0f} m; "
              f"csn+noise at the '{c.noise_level}' level.", "",
              results_markdown(rows, "Driving score per configuration", paired=paired_cl)
              .replace("# ", "### ", 1).replace("\n## ", "\n### ")]
    lines += [f"![{png.stem}]({png.relative_to(out)})" for png in sorted(loop.glob("*.png"))]
    return lines + _route_picture_lines(cfg, loop, out) + _stability_lines(cfg, loop, out)


def _noise_lines(cfg: ExperimentConfig, checks: dict, out: Path) -> list[str]:
    off, levels = cfg.offline, cfg.noise.ordered()
    lines = ["", "## Noise ablation (perception noise on the offline generated-action check)", "",
             "Levels (distance σ [m], speed ± [%], actor miss rate): "
             + "; ".join(f"{k} {tuple(cfg.noise.levels[k])}" for k in levels), "",
             "| policy | condition | level | parse | ADE | turn acc | stop/go bal acc | Δ ADE vs clean [95 % CI] |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    for policy in [p for p in checks if p in cfg.noise.policies]:
        c = checks[policy]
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
                lines.append(f"| {policy} | {cond} | {lv} | {fmt_num(m['parse_rate'])} | {fmt_num(m['ade'])} | "
                             f"{fmt_num(m['turn_acc'])} | {fmt_num(m['stop_go_bal_acc'])} | {d} |")
    path = _plot_noise(checks, cfg, out)
    return lines + (["", f"![noise]({path.name})"] if path is not None else [])


def write_report(cfg: ExperimentConfig, out: Path, stages: dict[str, Stage], checks: dict, seconds: float) -> Path:
    """``out/report.md`` (and its PNGs and ``paired_offline.json``) from the stages' outputs and the checks."""
    cc = cfg.offline.compare_condition
    records = {p: c["records"] for p, c in checks.items()}
    paired = offline_paired(records, cc, cfg.offline.bootstrap_resamples, cfg.offline.bootstrap_seed)
    (out / "paired_offline.json").write_text(json.dumps(paired, indent=2) + "\n")
    main = [p for p in paired if p["label"] in ("PL-DPO-NLL − SFT", "PL − pairwise DPO")
            or (p["a"] == p["b"] == CLOSED_LOOP_OBJECTIVE and p["label"] in ("csn − flat", "csn − template"))]
    lines = _intro_lines(cfg, stages, checks, seconds)
    lines[2:2] = _summary_lines(main, stages)
    lines += _data_lines(cfg, stages) + _training_lines(stages) + _actions_lines(cfg, checks, out)
    lines += _risk_section(cfg, checks, out) + _ranking_lines(checks)
    lines += _paired_offline_lines(cfg, paired, main, out) + _closed_loop_lines(cfg, stages, out)
    lines += _noise_lines(cfg, checks, out)
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report
