"""``OUT/report.md`` of ``pldpo iterate``: the rounds' data, every policy in closed loop and offline, and the
answers to the two questions (does on-policy PL-DPO-NLL beat SFT and off-policy PL-DPO-NLL; does it improve
from the first round to the last), each a paired difference with its 95 % CI, half-width and MDE.
"""

from __future__ import annotations

import json
from pathlib import Path

from data_gen.generation.on_policy_report import on_policy_markdown, on_policy_section
from data_gen.schema import dataset_io
from pldpo.evaluation.comparisons import paired_table, stability_table
from pldpo.pipelines.experiment_config import BASE, EXPERT, ROW_METRICS, fmt_num, paired_rows
from pldpo.pipelines.on_policy_config import (
    OFF_POLICY,
    SFT,
    OnPolicyConfig,
    comparisons,
    policy_label,
    round_name,
)
from pldpo.pipelines.runner import Stage

__all__ = ["write_report", "offline_paired"]

ON_POLICY_COLUMNS = ("scene_type", "source", "lowest_family", "chosen_family", "policy_risk", "expert_risk", "phase",
                     "route_s", "route_lateral_m", "chosen_rule", "policy_run", "iteration")
METRIC_DIGITS = {"ds": ("DS", 1), "rc": ("RC", 1), "is": ("IS", 3)}


def offline_paired(cfg: OnPolicyConfig, checks: dict) -> list[dict]:
    """Per test row, A − B of every ``comparisons(cfg)`` under each offline condition: risk, ADE, turn hit,
    stop/go correctness (rows where both have a value), bootstrapped over rows."""
    o, out = cfg.offline, []
    for cond in o.conditions:
        for a, b, label in comparisons(cfg):
            ra, rb = checks[a]["records"].get(cond), checks[b]["records"].get(cond)
            for metric, higher in ROW_METRICS.items():
                d = ra and rb and paired_rows(ra, rb, metric, higher_is_better=higher, names=(a, b),
                                              n_boot=o.bootstrap_resamples, seed=o.bootstrap_seed)
                if d:
                    out.append({"label": f"{label} ({cond})", "a": a, "b": b, **d})
    return out


def _round_lines(cfg: OnPolicyConfig, stages: dict[str, Stage]) -> list[str]:
    lines = ["## The rounds", "", "| round | collected by | rows | branch points | policy samples (unparsable) | "
             "= expert | samples/s | label checks on target | train top-1 / Kendall τ (held out) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    sections = []
    for k in range(1, cfg.rounds.count + 1):
        col, fit = stages[f"round-{k}-data"].info(), stages[f"round-{k}-pldpo"].info().get("summary", {})
        checks = col.get("label_checks") or {}  # name -> count, total, share, target, met (label_checks)
        judged = {n: c for n, c in checks.items() if c["met"] is not None}
        on = sum(bool(c["met"]) for c in judged.values())
        lines.append(f"| {k} | {col['policy_run']} | {col['samples']} | {col['branch_points']} | "
                     f"{col['policy_samples']} ({col['policy_unparsed']}) | {col['policy_equal_expert']} | "
                     f"{col['samples_per_second']} | {on} / {len(judged)} | "
                     f"{fmt_num(fit.get('eval/top1_acc'))} / {fmt_num(fit.get('eval/kendall_tau'))} |")
        ds = dataset_io.load_saved_dataset(stages[f"round-{k}-data"].dir / "dataset")
        rows = ds.select_columns([c for c in ON_POLICY_COLUMNS if c in ds.column_names]).to_list()
        sections.append(on_policy_markdown(on_policy_section(rows)).replace("## On-policy collection",
                                                                            f"### Round {k}'s collection"))
        missed = [f"{n} {c['count']} / {c['total']} (target {c['target']})" for n, c in judged.items() if not c["met"]]
        if missed:
            sections.append(f"Label checks off target in round {k}: {', '.join(missed)} "
                            f"(`round-{k}-data/dataset/summary.json`).\n")
    return lines + [""] + sections


def _loop_table(rows: list[dict]) -> list[str]:
    """DS with its CI, RC, IS, and how the runs ended and what they hit: where a policy's DS comes from."""
    lines = ["| policy | text | DS | 95 % CI | RC | IS | runs | completed / left the route / blocked / timed out | "
             "collisions pedestrian / vehicle / static | red lights | unparsable queries |",
             "|---|---|---:|---:|---:|---:|---:|---|---|---:|---:|"]
    for r in rows:
        end, hit = r.get("terminations", {}), r.get("infractions", {})
        ends = " / ".join(str(end.get(k, 0)) for k in ("completed", "route_deviation", "blocked", "timeout"))
        hits = " / ".join(str(hit.get(f"collision_{k}", 0)) for k in ("pedestrian", "vehicle", "static"))
        lines.append(f"| {policy_label(r['policy'])} | {r['condition']} | {r['ds_mean']:.1f} | "
                     f"[{r['ds_ci_low']:.1f}, {r['ds_ci_high']:.1f}] | {r['rc_mean']:.1f} | {r['is_mean']:.3f} | "
                     f"{r['n']} | {ends} | {hits} | {hit.get('red_light', 0)} | {r.get('unparseable_actions', 0)} |")
    return lines


def _closed_loop_lines(cfg: OnPolicyConfig, out: Path) -> list[str]:
    c, loop = cfg.closed_loop, out / "closed_loop"
    if not (loop / "paired.json").exists():
        return []
    rows = json.loads((loop / "results.json").read_text())
    paired = json.loads((loop / "paired.json").read_text())
    routes = len(c.routes) or 16
    lines = ["## Closed loop", "", f"{routes} paper16 routes × {c.repetitions} repetitions ({c.route_length_m:.0f} m), "
             f"every policy on the same runs: `{(loop / 'results.json').relative_to(out)}`, "
             f"`{(loop / 'paired.json').relative_to(out)}`.", "", *_loop_table(rows), "",
             f"![DS per policy]({(loop / 'ds.png').relative_to(out)})", ""]
    for metric, (name, digits) in METRIC_DIGITS.items():
        lines += [f"### Paired {name}", "", *paired_table([p for p in paired if p["metric"] == metric], name, digits), ""]
    by_town = json.loads((loop / "by_town.json").read_text())
    for town, diffs in by_town.items():
        lines += [f"### Paired DS, {town} runs only", "", *paired_table(diffs), ""]
    if (loop / "stability.json").exists():
        lines += [f"### Stability: route seeds + {c.stability_seed_offset}", "",
                  *stability_table(json.loads((loop / "stability.json").read_text())), "",
                  "### Paired DS, both seed sets pooled", "",
                  *paired_table([p for p in json.loads((loop / "pooled.json").read_text()) if p["metric"] == "ds"]), ""]
    return lines


def _offline_lines(cfg: OnPolicyConfig, checks: dict, paired: list[dict]) -> list[str]:
    lines = ["## Offline: generated actions on the test rows, rolled out", "",
             "| policy | text | rows | parse | ADE [m] | turn | stop/go | risk | collision | red light | off road |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for cond in cfg.offline.conditions:
        for name, res in checks.items():
            a, r = res["actions"][cond]["all"], res["risk"][cond]["all"]
            lines.append(f"| {policy_label(name)} | {cond} | {res['rows']} | {a['parse_rate']:.2f} | "
                         f"{fmt_num(a['ade'])} | {fmt_num(a['turn_acc'])} | {fmt_num(a['stop_go_bal_acc'])} | "
                         f"{fmt_num(r['risk'], '.3f')} | {fmt_num(r['collision'], '.3f')} | "
                         f"{fmt_num(r['red_light'], '.3f')} | {fmt_num(r['off_road'], '.3f')} |")
    e = checks[BASE].get("expert_risk", {}).get("all")
    if e:
        lines.append(f"| {EXPERT} (the test rows' chosen action) | – | {e['n']} | – | – | – | – | "
                     f"{fmt_num(e['risk'], '.3f')} | {fmt_num(e['collision'], '.3f')} | "
                     f"{fmt_num(e['red_light'], '.3f')} | {fmt_num(e['off_road'], '.3f')} |")
    lines += ["", "Paired per test row (lower risk / ADE is better):", "",
              "| difference | metric | Δ | 95 % CI | half-width | MDE (80 %) | rows | verdict |",
              "|---|---|---:|---:|---:|---:|---:|---|"]
    for p in paired:
        lines.append(f"| {p['label']} | {p['metric']} | {p['mean']:+.3f} | [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] | "
                     f"{p['half_width']:.3f} | {fmt_num(p['mde'], '.3f')} | {p['n']} | {p['verdict']} |")
    return lines + [""]


def _answer(paired: list[dict], a: str, b: str, metric: str) -> str:
    hit = next((p for p in paired if p["a"] == a and p["b"] == b and p["metric"] == metric), None)
    if hit is None:
        return "not measured"
    name, digits = METRIC_DIGITS.get(metric, (metric, 3))
    return (f"Δ{name} {hit['mean']:+.{digits}f} [{hit['ci_low']:+.{digits}f}, {hit['ci_high']:+.{digits}f}] "
            f"(MDE {fmt_num(hit['mde'], f'.{digits}f')}, {hit['n']} pairs): {hit['verdict']}")


def _loop_answers(cfg: OnPolicyConfig, loop: Path) -> list[str]:
    """Closed-loop DS of every round against SFT and off-policy PL-DPO-NLL, and of the last round against the
    first: per seed set, and over both sets pooled when there is a second one."""
    cond, k = cfg.closed_loop.conditions[0], cfg.rounds.count
    sets = {"first seed set": loop / "paired.json", "second seed set": loop / "second_seeds" / "paired.json",
            "both pooled": loop / "pooled.json"}
    sets = {name: json.loads(path.read_text()) for name, path in sets.items() if path.exists()}
    pairs = [(round_name(j), b, f"round {j} − {label}") for j in range(1, k + 1)
             for b, label in ((SFT, "SFT"), (OFF_POLICY, "off-policy PL-DPO-NLL"))]
    pairs += [(round_name(k), round_name(1), f"round {k} − round 1")] if k > 1 else []
    lines = []
    for a, b, label in pairs:
        cells = "; ".join(f"{name} {_answer(p, f'{a}+{cond}', f'{b}+{cond}', 'ds')}" for name, p in sets.items())
        lines.append(f"- Closed loop ({cond}), {label}: {cells}")
    return lines


def _answer_lines(cfg: OnPolicyConfig, out: Path, offline: list[dict]) -> list[str]:
    last, k = round_name(cfg.rounds.count), cfg.rounds.count
    lines = ["## The answers", ""]
    if (out / "closed_loop" / "paired.json").exists():
        lines += _loop_answers(cfg, out / "closed_loop")
    oc = cfg.offline.conditions[0]
    lines += [f"- Offline generated-action risk ({oc}), round {k} − SFT: {_answer(offline, last, SFT, 'risk')}",
              f"- Offline generated-action risk ({oc}), round {k} − off-policy: "
              f"{_answer(offline, last, OFF_POLICY, 'risk')}"]
    return lines + [""]


def write_report(cfg: OnPolicyConfig, out: Path, stages: dict[str, Stage], checks: dict, seconds: float) -> Path:
    """Write ``out/report.md`` (and ``out/paired_offline.json``); returns its path."""
    offline = offline_paired(cfg, checks)
    (out / "paired_offline.json").write_text(json.dumps(offline, indent=1) + "\n")
    times = ", ".join(f"{n} {st.info().get('seconds', 0):.0f} s" for n, st in stages.items())
    r = cfg.rounds
    lines = ["# On-policy iteration (`pldpo iterate`)", "",
             f"{r.count} rounds of {r.samples} rows collected by the current policy, PL-DPO-NLL with reference "
             f"`{r.reference}` on `{r.data}` rows, against SFT and off-policy PL-DPO-NLL on {cfg.data.num_samples} "
             f"generated rows. Run time {seconds:.0f} s this call; stage times: {times}.", "",
             *_answer_lines(cfg, out, offline), *_round_lines(cfg, stages),
             *_closed_loop_lines(cfg, out), *_offline_lines(cfg, checks, offline)]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
