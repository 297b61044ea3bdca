"""The paper's experiment table: ten closed-loop configurations, results.json, markdown, plots.

    from pldpo.evaluation.comparisons import PAPER_CONFIGURATIONS, select_configurations, write_experiment_outputs

A configuration fixes three things (DESIGN §7-§9): whether the trained adapter is used
(``adapter``: off = the base model, on = base + PL-DPO-NLL adapter), the text condition of
the prompt (template | flat | csn | csn+noise) and the runtime safety layer (none | ttc |
semantic). The ten of the paper, with stable ids:

    base                 Base                   base model, template text
    base+csn             +CSN                   base model, csn text
    base+flat            +Flat                  base model, flat text
    base+semantic        +Semantic safety       base model, template text, SemanticSupervisor
    pldpo                PL-DPO-NLL             adapter, template text
    pldpo+ttc            +TTC                   adapter, template text, TTCMonitor
    pldpo+semantic       +Semantic              adapter, template text, SemanticSupervisor
    pldpo+csn            +CSN                   adapter, csn text
    pldpo+csn+semantic   +CSN+Safety            adapter, csn text, SemanticSupervisor
    pldpo+flat           +Flat                  adapter, flat text

``results.json`` is a list with one row per configuration (keys ``config, label, ds_mean,
ds_ci_low, ds_ci_high, rc_mean, is_mean, n, interventions`` and more); ``results.md`` the
table; ``ds.png`` the DS with 95 % CI whiskers per configuration; ``decomposition.png`` the
closed-loop info / struct decomposition per model (Utility_info = DS(flat) − DS(template),
Utility_struct = DS(csn) − DS(flat)).

Paired differences (:func:`paired_differences`, ``pldpo.evaluation.paired_stats``): every configuration
drives the same routes, seeds and repetitions, so each difference that matters
(:data:`PAIRED_COMPARISONS`: PL-DPO-NLL − base, csn − template, csn − flat, +supervisor −
without, +TTC − without, ...) is taken per (route, seed) pair and bootstrapped over pairs;
``paired.json`` holds them (mean Δ, 95 % CI, pairs, verdict), ``results.md`` shows them as a
second table and ``paired.png`` plots them. Decomposition shares of the total gain
DS(csn) − DS(template) are shown only when that total's paired CI excludes 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_gen.schema.vocab import PROMPT_CONDITIONS
from pldpo.evaluation.agents import PolicyAgent
from pldpo.evaluation.closed_loop import Lane, run_lanes
from pldpo.evaluation.leaderboard import summarize
from pldpo.evaluation.paired_stats import N_BOOT, NOT_DISTINGUISHABLE, paired_difference, share_cells
from pldpo_core.plots import pyplot, save_figure

__all__ = [
    "TableRow",
    "PAPER_CONFIGURATIONS",
    "CONDITIONS",
    "SAFETY_LAYERS",
    "select_configurations",
    "decomposition",
    "PAIRED_COMPARISONS",
    "paired_differences",
    "PAPER_EFFECTS",
    "effect_power",
    "paired_by_town",
    "stability",
    "results_markdown",
    "plot_results",
    "plot_paired",
    "paired_table",
    "stability_table",
    "write_experiment_outputs",
    "run_configurations",
    "result_row",
]

CONDITIONS = PROMPT_CONDITIONS  # a configuration's prompt condition (data_gen.schema.vocab)
SAFETY_LAYERS = ("none", "ttc", "semantic")
RESULT_KEYS = ("config", "ds_mean", "ds_ci_low", "ds_ci_high", "rc_mean", "is_mean", "n", "interventions")


@dataclass(frozen=True)
class TableRow:
    """One row of the experiment table: a policy (base, or base + adapter) under a prompt condition and a
    safety layer."""

    id: str  # stable id, e.g. "pldpo+csn+semantic"
    label: str  # the paper's name
    adapter: bool  # base + trained adapter (else the base model alone)
    condition: str = "template"  # prompt text condition (CONDITIONS)
    safety: str = "none"  # runtime safety layer (SAFETY_LAYERS)

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(f"configuration {self.id}: condition must be one of {CONDITIONS}, got {self.condition!r}")
        if self.safety not in SAFETY_LAYERS:
            raise ValueError(f"configuration {self.id}: safety must be one of {SAFETY_LAYERS}, got {self.safety!r}")


PAPER_CONFIGURATIONS: tuple[TableRow, ...] = (
    TableRow("base", "Base", False, "template", "none"),
    TableRow("base+csn", "+CSN", False, "csn", "none"),
    TableRow("base+flat", "+Flat", False, "flat", "none"),
    TableRow("base+semantic", "+Semantic safety", False, "template", "semantic"),
    TableRow("pldpo", "PL-DPO-NLL", True, "template", "none"),
    TableRow("pldpo+ttc", "+TTC", True, "template", "ttc"),
    TableRow("pldpo+semantic", "+Semantic", True, "template", "semantic"),
    TableRow("pldpo+csn", "+CSN", True, "csn", "none"),
    TableRow("pldpo+csn+semantic", "+CSN+Safety", True, "csn", "semantic"),
    TableRow("pldpo+flat", "+Flat", True, "flat", "none"),
)
_BY_ID = {c.id: c for c in PAPER_CONFIGURATIONS}

#: The differences that matter, (A, B, label) for A − B; each is reported when both are in the results.
PAIRED_COMPARISONS: tuple[tuple[str, str, str], ...] = (
    ("pldpo", "base", "PL-DPO-NLL − base"),
    ("pldpo+csn", "pldpo", "csn − template"),
    ("pldpo+csn", "pldpo+flat", "csn − flat"),
    ("pldpo+flat", "pldpo", "flat − template"),
    ("pldpo+csn+semantic", "pldpo+csn", "+supervisor − without (csn)"),
    ("pldpo+semantic", "pldpo", "+supervisor − without (template)"),
    ("pldpo+ttc", "pldpo", "+TTC − without"),
    ("base+csn", "base", "csn − template (base model)"),
    ("base+csn", "base+flat", "csn − flat (base model)"),
    ("base+flat", "base", "flat − template (base model)"),
    ("base+semantic", "base", "+supervisor − without (base model)"),
)


_SUPERVISOR_PAIRS = (("pldpo+csn+semantic", "pldpo+csn"), ("pldpo+semantic", "pldpo"), ("base+semantic", "base"))
#: effect sizes the paper reports: (name, comparisons it bears on (A, B), metric, size)
PAPER_EFFECTS: tuple[tuple[str, tuple[tuple[str, str], ...], str, float], ...] = (
    ("CSN on LMDrive (the base policy), +10.1 DS", (("base+csn", "base"),), "ds", 10.1),
    ("CSN on PL-DPO-NLL, +8.0 DS", (("pldpo+csn", "pldpo"),), "ds", 8.0),
    ("supervisor, +0.03 IS", _SUPERVISOR_PAIRS, "is", 0.03),
    ("supervisor, +0.06 IS", _SUPERVISOR_PAIRS, "is", 0.06),
)
#: the town of the preference data (the paper's distribution-shift split: this town against the others)
TRAINING_TOWN = "town01"


def select_configurations(spec: str | None) -> list[TableRow]:
    """``None`` / ``"all"`` → all ten; otherwise a comma list of ids (order kept, unknown ids are an error)."""
    if spec is None or spec.strip() in ("", "all"):
        return list(PAPER_CONFIGURATIONS)
    ids = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [i for i in ids if i not in _BY_ID]
    if unknown:
        raise ValueError(f"unknown configuration(s) {unknown}; known: {', '.join(_BY_ID)}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"configuration list {ids} repeats an id")
    return [_BY_ID[i] for i in ids]


def _bootstrap_settings(rows: list[dict], n_boot: int | None, seed: int | None) -> tuple[int, int]:
    """The suite's bootstrap settings as stored in the rows (``result_row``), unless given."""
    first = rows[0] if rows else {}
    return (int(first.get("bootstrap_resamples", N_BOOT)) if n_boot is None else n_boot,
            int(first.get("bootstrap_seed", 0)) if seed is None else seed)


def paired_differences(rows: list[dict], metric: str = "ds", n_boot: int | None = None,
                       seed: int | None = None, comparisons=PAIRED_COMPARISONS) -> list[dict]:
    """Paired bootstrap differences A − B of :data:`PAIRED_COMPARISONS` present in ``rows``.

    A comparison is reported when both configurations are in ``rows`` with their per-route
    runs (``"routes"``, as ``result_row`` writes them); the runs are paired by (route, seed)
    (``pldpo.evaluation.paired_stats.paired_difference``: Δ = mean_i [m(A, k_i) − m(B, k_i)], percentile
    bootstrap over the n pairs). One dict per comparison: ``a, b, label`` plus ``metric,
    mean, ci_low, ci_high, n, verdict, a_mean, b_mean, confidence``. ``n_boot`` / ``seed``
    default to the suite's bootstrap settings stored in the rows (else 1000 / 0). Runs
    that do not pair up (a missing or repeated (route, seed)) are a ValueError.
    """
    n_boot, seed = _bootstrap_settings(rows, n_boot, seed)
    by_id = {r["config"]: r for r in rows if r.get("routes")}
    out = []
    for a, b, label in comparisons:
        if a in by_id and b in by_id:
            d = paired_difference(by_id[a]["routes"], by_id[b]["routes"], metric, n_boot=n_boot, seed=seed,
                                  names=(a, b))
            out.append({"a": a, "b": b, "label": label, **d})
    return out


def effect_power(rows: list[dict], n_boot: int | None = None, seed: int | None = None) -> list[dict]:
    """Could this run detect the paper's effects (:data:`PAPER_EFFECTS`)? One dict per (effect, comparison)
    present in ``rows``: ``effect, size, metric, a, b, mean, ci_low, ci_high, n, mde, detectable`` with
    ``detectable`` = size ≥ MDE at 80 % power (``pldpo.evaluation.paired_stats.minimum_detectable_effect``); pairs
    that do not differ at all (MDE 0, e.g. a supervisor that never took over) make no power statement."""
    out = []
    for name, pairs, metric, size in PAPER_EFFECTS:
        comps = tuple((a, b, f"{a} − {b}") for a, b in pairs)
        for d in paired_differences(rows, metric, n_boot, seed, comparisons=comps):
            out.append({"effect": name, "size": size, **d,
                        "detectable": d["mde"] is not None and 0.0 < d["mde"] <= size})
    return out


def _subset(rows: list[dict], keep) -> list[dict]:
    """``rows`` with only the per-route runs ``keep(run)`` accepts (rows without runs dropped)."""
    out = []
    for r in rows:
        runs = [x for x in r.get("routes") or [] if keep(x)]
        if runs:
            out.append({**r, "routes": runs})
    return out


def paired_by_town(rows: list[dict], town: str = TRAINING_TOWN, n_boot: int | None = None,
                   seed: int | None = None, comparisons=PAIRED_COMPARISONS) -> dict[str, list[dict]]:
    """:func:`paired_differences` of DS on the runs in ``town`` (the preference data's) and on all other towns,
    from each run's ``town`` (``result_row``): the distribution-shift question. Keys ``town`` and "other towns"."""
    def diffs(keep):
        return paired_differences(_subset(rows, keep), "ds", n_boot, seed, comparisons=comparisons)

    return {town: diffs(lambda x: x.get("town") == town), "other towns": diffs(lambda x: x.get("town") != town)}


def stability(first: list[dict], second: list[dict]) -> list[dict]:
    """Verdicts of two runs of the same configurations on disjoint seed sets, side by side: for every paired
    difference in either, ``label, first, second`` (mean, CI, verdict of each, None when absent) and
    ``same_sign`` (both means of one sign) and ``same_verdict``."""
    a = {p["label"]: p for p in first}
    b = {p["label"]: p for p in second}
    out = []
    for label in [*a, *(k for k in b if k not in a)]:
        x, y = a.get(label), b.get(label)
        both = x is not None and y is not None
        out.append({"label": label, "first": x, "second": y,
                    "same_sign": both and (x["mean"] > 0) == (y["mean"] > 0) and x["mean"] != 0 and y["mean"] != 0,
                    "same_verdict": both and x["verdict"] == y["verdict"]})
    return out


def decomposition(rows: list[dict], n_boot: int | None = None, seed: int | None = None) -> dict[str, dict]:
    """Closed-loop info / struct decomposition of DS per model ("base", "pldpo").

    Uses the rows of ``<model>`` (template), ``<model>+flat`` and ``<model>+csn``; a model
    missing one of them is left out. info = DS(flat) − DS(template), struct = DS(csn) −
    DS(flat), total = info + struct, shares info / total and struct / total.

    Guard: when the rows carry per-route runs, the total's paired bootstrap CI over (route,
    seed) pairs is computed (``total_ci_low, total_ci_high, total_verdict``); a total whose CI
    spans 0 has no shares (``share_* = None``, ``total_verdict`` = "not distinguishable from
    0"): a share of a gain that may be zero means nothing (e.g. −32 % / 132 %). Without runs
    the CI keys are None and the shares are the plain ratios (null when the total is 0);
    :func:`results_markdown` prints shares only for a total whose CI excludes 0.
    """
    n_boot, seed = _bootstrap_settings(rows, n_boot, seed)
    by_id = {r["config"]: r for r in rows}
    out = {}
    for model in ("base", "pldpo"):
        ids = (model, f"{model}+flat", f"{model}+csn")
        if not all(i in by_id for i in ids):
            continue
        t, f, c = (by_id[i]["ds_mean"] for i in ids)
        info, struct = f - t, c - f
        total = info + struct
        d = {"template": t, "flat": f, "csn": c, "info": info, "struct": struct, "total": total,
             "share_info": info / total if abs(total) > 1e-12 else None,
             "share_struct": struct / total if abs(total) > 1e-12 else None,
             "total_ci_low": None, "total_ci_high": None, "total_verdict": None, "n_pairs": None}
        if by_id[ids[0]].get("routes") and by_id[ids[2]].get("routes"):
            p = paired_difference(by_id[ids[2]]["routes"], by_id[ids[0]]["routes"], "ds", n_boot=n_boot,
                                  seed=seed, names=(ids[2], ids[0]))
            d.update(total_ci_low=p["ci_low"], total_ci_high=p["ci_high"], total_verdict=p["verdict"],
                     n_pairs=p["n"])
            if p["verdict"] == NOT_DISTINGUISHABLE:
                d["share_info"] = d["share_struct"] = None
        out[model] = d
    return out


def results_markdown(rows: list[dict], title: str = "Closed-loop evaluation",
                     paired: list[dict] | None = None) -> str:
    """The experiment table (DS with 95 % CI, RC, IS, n, interventions), the paired differences, the decomposition.

    ``paired`` defaults to :func:`paired_differences` of ``rows``.
    """
    lines = [f"# {title}", "",
             "| config | label | DS | 95 % CI | RC | IS | n | interventions | unparseable |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['config']} | {r.get('label', '')} | {r['ds_mean']:.1f} | "
                     f"[{r['ds_ci_low']:.1f}, {r['ds_ci_high']:.1f}] | {r['rc_mean']:.1f} | {r['is_mean']:.3f} | "
                     f"{r['n']} | {r['interventions']} | {r.get('unparseable_actions', 0)} |")
    paired = paired_differences(rows) if paired is None else paired
    if paired:
        lines += ["", "## Paired differences of DS (A − B on the same routes and seeds, 95 % bootstrap CI over pairs)",
                  "", "MDE: the smallest difference this many pairs detect with 80 % power, from the observed "
                  "spread of the pair differences (`pldpo.evaluation.paired_stats`).", ""]
        lines += paired_table(paired)
        power = effect_power(rows)
        if power:
            lines += ["", "## What this run could detect (the paper's effect sizes against the MDE)", "",
                      "| paper effect | A − B | Δ | 95 % CI | pairs | MDE (80 %) | detectable |",
                      "|---|---|---:|---:|---:|---:|---|"]
            for q in power:
                digits = 1 if q["metric"] == "ds" else 3
                lines.append(f"| {q['effect']} | {q['a']} − {q['b']} ({q['metric'].upper()}) | {q['mean']:+.{digits}f} | "
                             f"[{q['ci_low']:+.{digits}f}, {q['ci_high']:+.{digits}f}] | {q['n']} | "
                             f"{_mde(q, digits)} | {'yes' if q['detectable'] else 'no'} |")
        towns = paired_by_town(rows)
        if all(towns.values()):
            lines += ["", f"## By town: {TRAINING_TOWN} (the preference data's town) against the other towns", ""]
            for town, part in towns.items():
                lines += [f"**{town}**", ""] + paired_table(part) + [""]
    dec = decomposition(rows)
    if dec:
        lines += ["", "## Text decomposition of DS (info = flat − template, struct = csn − flat)", "",
                  "Shares of the total csn − template are shown only when its paired 95 % CI excludes 0.", "",
                  "| model | DS template | DS flat | DS csn | info | struct | total | total 95 % CI | share info | "
                  "share struct |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for model, d in dec.items():
            si, ss = share_cells(d)
            ci = "–" if d["total_ci_low"] is None else f"[{d['total_ci_low']:+.1f}, {d['total_ci_high']:+.1f}]"
            lines.append(f"| {model} | {d['template']:.1f} | {d['flat']:.1f} | {d['csn']:.1f} | "
                         f"{d['info']:+.1f} | {d['struct']:+.1f} | {d['total']:+.1f} | {ci} | {si} | {ss} |")
    return "\n".join(lines) + "\n"


def _mde(p: dict, digits: int = 1) -> str:
    return "–" if p.get("mde") is None else f"{p['mde']:.{digits}f}"


def paired_table(paired: list[dict], metric: str = "DS", digits: int = 1) -> list[str]:
    """Markdown rows of paired differences of ``metric``: Δ, 95 % CI, its half-width, MDE at 80 % power, pairs,
    verdict, with ``digits`` decimals."""
    lines = [f"| difference | A | B | Δ{metric} | 95 % CI | half-width | MDE (80 %) | pairs | verdict |",
             "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for p in paired:
        lines.append(f"| {p['label']} | {p['a']} | {p['b']} | {p['mean']:+.{digits}f} | "
                     f"[{p['ci_low']:+.{digits}f}, {p['ci_high']:+.{digits}f}] | {p['half_width']:.{digits}f} | "
                     f"{_mde(p, digits)} | {p['n']} | {p['verdict']} |")
    return lines


def stability_table(rows: list[dict]) -> list[str]:
    """Markdown of :func:`stability`: each difference in both runs, and whether they agree."""
    def cell(p):
        return "–" if p is None else f"{p['mean']:+.1f} [{p['ci_low']:+.1f}, {p['ci_high']:+.1f}] {p['verdict']}"

    lines = ["| difference | first seed set | second seed set | same sign | same verdict |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {cell(r['first'])} | {cell(r['second'])} | "
                     f"{'yes' if r['same_sign'] else 'no'} | {'yes' if r['same_verdict'] else 'no'} |")
    return lines


def plot_paired(paired: list[dict], out_dir: str | Path) -> Path | None:
    """``paired.png``: each paired difference A − B with its 95 % CI and a zero line (None when there are none)."""
    if not paired:
        return None
    plt = pyplot()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    y = np.arange(len(paired))[::-1]
    mean = np.array([p["mean"] for p in paired])
    err = np.maximum(np.array([[p["mean"] - p["ci_low"] for p in paired],
                               [p["ci_high"] - p["mean"] for p in paired]]), 0.0)
    colors = ["#55A868" if p["ci_low"] > 0 else "#C44E52" if p["ci_high"] < 0 else "#8C8C8C" for p in paired]
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(paired) + 1.5))
    ax.axvline(0.0, color="black", lw=0.8)
    for yi, m, e0, e1, col in zip(y, mean, err[0], err[1], colors):
        ax.errorbar(m, yi, xerr=[[e0], [e1]], fmt="o", color=col, capsize=4)
    ax.set_yticks(y, [f"{p['label']}  ({p['a']} − {p['b']})" for p in paired], fontsize=8)
    ax.set_xlabel(f"Δ{paired[0]['metric'].upper()} [points], 95 % paired bootstrap CI")
    ax.set_title("Paired differences (same routes and seeds)")
    path = save_figure(fig, out_dir / "paired.png", dpi=120, tight_layout=True)
    return path


def plot_results(rows: list[dict], out_dir: str | Path) -> list[Path]:
    """``ds.png`` (DS per configuration with CI whiskers) and, when possible, ``decomposition.png``."""
    plt = pyplot()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    names = [r["config"] for r in rows]
    ds = np.array([r["ds_mean"] for r in rows])
    err = np.array([[r["ds_mean"] - r["ds_ci_low"] for r in rows], [r["ds_ci_high"] - r["ds_mean"] for r in rows]])
    fig, ax = plt.subplots(figsize=(max(4.0, 0.8 * len(rows) + 2), 4.0))
    colors = ["#4C72B0" if not r["config"].startswith("pldpo") else "#DD8452" for r in rows]
    ax.bar(range(len(rows)), ds, yerr=np.maximum(err, 0.0), capsize=4, color=colors)
    ax.set_xticks(range(len(rows)), names, rotation=35, ha="right")
    ax.set_ylabel("Driving score DS [%]")
    ax.set_ylim(0, 105)
    ax.set_title("Closed-loop DS (mean, 95 % bootstrap CI)")
    path = save_figure(fig, out_dir / "ds.png", dpi=120, tight_layout=True)
    written.append(path)
    dec = decomposition(rows)
    if dec:
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        models = list(dec)
        x = np.arange(len(models))
        ax.bar(x - 0.2, [dec[m]["info"] for m in models], 0.4, label="Utility_info (flat − template)")
        ax.bar(x + 0.2, [dec[m]["struct"] for m in models], 0.4, label="Utility_struct (csn − flat)")
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set_xticks(x, models)
        ax.set_ylabel("ΔDS [points]")
        ax.legend(fontsize=8)
        ax.set_title("What the text brings")
        path = save_figure(fig, out_dir / "decomposition.png", dpi=120, tight_layout=True)
        written.append(path)
    return written


def write_experiment_outputs(rows: list[dict], out_dir: str | Path, title: str = "Closed-loop evaluation",
                             plots: bool = True) -> dict[str, Path]:
    """Write ``results.json`` (list of rows), ``paired.json`` (:func:`paired_differences`, with half-widths and
    MDEs), ``power.json`` (:func:`effect_power`, :func:`paired_by_town`), ``results.md`` and the PNG plots
    (``ds``, ``decomposition``, ``paired``) into ``out_dir``; returns the paths by name."""
    for i, r in enumerate(rows):
        missing = [k for k in RESULT_KEYS if k not in r]
        if missing:
            raise ValueError(f"result row {i} ({r.get('config')!r}) lacks {missing}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "results.json", "paired_json": out_dir / "paired.json",
             "markdown": out_dir / "results.md"}
    paths["json"].write_text(json.dumps(rows, indent=2) + "\n")
    paired = paired_differences(rows)
    paths["paired_json"].write_text(json.dumps(paired, indent=2) + "\n")
    paths["power_json"] = out_dir / "power.json"
    paths["power_json"].write_text(json.dumps({"effects": effect_power(rows), "by_town": paired_by_town(rows)},
                                              indent=2) + "\n")
    paths["markdown"].write_text(results_markdown(rows, title, paired=paired))
    if plots:
        for p in plot_results(rows, out_dir):
            paths[p.stem] = p
        p = plot_paired(paired, out_dir)
        if p is not None:
            paths[p.stem] = p
    return paths


def run_configurations(
    suite,
    configurations: list[TableRow],
    generator_factory,
    *,
    repetitions: int | None = None,
    noise=None,
    routes: list[str] | None = None,
    progress: bool = False,
    log: dict | None = None,
    drives: dict | None = None,
) -> list[dict]:
    """Run the configurations on the suite, stepped together; one result row per configuration.

    ``generator_factory(adapter: bool)`` returns the text generator of the base model
    (False) or base + adapter (True), e.g. ``LMGenerator(model, tok, use_adapter=...)``; it is called once
    per value, and the configurations of one value share that generator, so their queries decode in one
    batch (``pldpo.evaluation.closed_loop.run_lanes``). ``noise`` is the perception noise of the
    ``csn+noise`` condition. ``log`` (a dict) receives the per-run intervention logs under each
    configuration id; ``drives`` (a dict) the recorded drives (for
    ``pldpo.evaluation.route_plot.write_route_plots``) under each id.
    """

    generators: dict[bool, object] = {}
    lanes = []
    for cfg in configurations:
        if cfg.adapter not in generators:
            generators[cfg.adapter] = generator_factory(cfg.adapter)
        agent = PolicyAgent(generators[cfg.adapter], cfg.condition, noise=noise)
        agent.name = cfg.id
        lanes.append(Lane(agent, cfg.safety))
    logs = [[] for _ in configurations]
    recorded = [[] for _ in configurations] if drives is not None else None
    results = run_lanes(suite, lanes, repetitions=repetitions, routes=routes, progress=progress, logs=logs,
                        drives=recorded)
    rows = []
    for i, cfg in enumerate(configurations):
        if drives is not None:
            drives[cfg.id] = recorded[i]
        rows.append(result_row(cfg.id, results[i], suite, label=cfg.label, adapter=cfg.adapter,
                               condition=cfg.condition, safety=cfg.safety))
        if log is not None:
            log[cfg.id] = logs[i]
    return rows


def result_row(config: str, results, suite, **extra) -> dict:
    """A results.json row: the summary of ``results`` (pldpo.evaluation.leaderboard.summarize) plus per-route rows.

    ``routes`` holds one run per (route, seed) (``RouteResult.to_dict``: route, seed, ds, rc,
    is, ..., plus the route's ``town``), the keys the paired differences match on; ``bootstrap_resamples`` /
    ``bootstrap_seed`` are the suite's bootstrap settings, reused for them.
    """

    s = summarize(results, n_resamples=suite.bootstrap_resamples, seed=suite.bootstrap_seed)
    town = {r.name: r.town for r in suite.routes}
    return {"config": config, **extra, **s, "bootstrap_resamples": suite.bootstrap_resamples,
            "bootstrap_seed": suite.bootstrap_seed,
            "routes": [{**r.to_dict(), "town": town.get(r.route)} for r in results]}
