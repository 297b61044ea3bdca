"""The paper's experiment table: ten closed-loop configurations, results.json, markdown, plots.

    from pldpo.experiments import PAPER_CONFIGURATIONS, select_configurations, write_experiment_outputs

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
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "Configuration",
    "PAPER_CONFIGURATIONS",
    "CONDITIONS",
    "SAFETY_LAYERS",
    "select_configurations",
    "decomposition",
    "results_markdown",
    "plot_results",
    "write_experiment_outputs",
    "run_configurations",
    "result_row",
]

CONDITIONS = ("template", "flat", "csn", "csn+noise")
SAFETY_LAYERS = ("none", "ttc", "semantic")
RESULT_KEYS = ("config", "ds_mean", "ds_ci_low", "ds_ci_high", "rc_mean", "is_mean", "n", "interventions")


@dataclass(frozen=True)
class Configuration:
    """One row of the experiment table."""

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


PAPER_CONFIGURATIONS: tuple[Configuration, ...] = (
    Configuration("base", "Base", False, "template", "none"),
    Configuration("base+csn", "+CSN", False, "csn", "none"),
    Configuration("base+flat", "+Flat", False, "flat", "none"),
    Configuration("base+semantic", "+Semantic safety", False, "template", "semantic"),
    Configuration("pldpo", "PL-DPO-NLL", True, "template", "none"),
    Configuration("pldpo+ttc", "+TTC", True, "template", "ttc"),
    Configuration("pldpo+semantic", "+Semantic", True, "template", "semantic"),
    Configuration("pldpo+csn", "+CSN", True, "csn", "none"),
    Configuration("pldpo+csn+semantic", "+CSN+Safety", True, "csn", "semantic"),
    Configuration("pldpo+flat", "+Flat", True, "flat", "none"),
)
_BY_ID = {c.id: c for c in PAPER_CONFIGURATIONS}


def select_configurations(spec: str | None) -> list[Configuration]:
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


def decomposition(rows: list[dict]) -> dict[str, dict]:
    """Closed-loop info / struct decomposition of DS per model ("base", "pldpo").

    Uses the rows of ``<model>`` (template), ``<model>+flat`` and ``<model>+csn``; a model
    missing one of them is left out. info = DS(flat) − DS(template), struct = DS(csn) −
    DS(flat), shares over the total DS(csn) − DS(template) (null when the total is 0).
    """
    by_id = {r["config"]: r for r in rows}
    out = {}
    for model in ("base", "pldpo"):
        ids = (model, f"{model}+flat", f"{model}+csn")
        if not all(i in by_id for i in ids):
            continue
        t, f, c = (by_id[i]["ds_mean"] for i in ids)
        info, struct = f - t, c - f
        total = info + struct
        out[model] = {"template": t, "flat": f, "csn": c, "info": info, "struct": struct, "total": total,
                      "share_info": info / total if abs(total) > 1e-12 else None,
                      "share_struct": struct / total if abs(total) > 1e-12 else None}
    return out


def results_markdown(rows: list[dict], title: str = "Closed-loop evaluation") -> str:
    """The experiment table (DS with 95 % CI, RC, IS, n, interventions) and the decomposition."""
    lines = [f"# {title}", "",
             "| config | label | DS | 95 % CI | RC | IS | n | interventions | unparseable |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['config']} | {r.get('label', '')} | {r['ds_mean']:.1f} | "
                     f"[{r['ds_ci_low']:.1f}, {r['ds_ci_high']:.1f}] | {r['rc_mean']:.1f} | {r['is_mean']:.3f} | "
                     f"{r['n']} | {r['interventions']} | {r.get('unparseable_actions', 0)} |")
    dec = decomposition(rows)
    if dec:
        lines += ["", "## Text decomposition of DS (info = flat − template, struct = csn − flat)", "",
                  "| model | DS template | DS flat | DS csn | info | struct | share info | share struct |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for model, d in dec.items():
            si = "–" if d["share_info"] is None else f"{round(100 * d['share_info'])} %"
            ss = "–" if d["share_struct"] is None else f"{round(100 * d['share_struct'])} %"
            lines.append(f"| {model} | {d['template']:.1f} | {d['flat']:.1f} | {d['csn']:.1f} | "
                         f"{d['info']:+.1f} | {d['struct']:+.1f} | {si} | {ss} |")
    return "\n".join(lines) + "\n"


def plot_results(rows: list[dict], out_dir: str | Path) -> list[Path]:
    """``ds.png`` (DS per configuration with CI whiskers) and, when possible, ``decomposition.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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
    fig.tight_layout()
    path = out_dir / "ds.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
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
        fig.tight_layout()
        path = out_dir / "decomposition.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def write_experiment_outputs(rows: list[dict], out_dir: str | Path, title: str = "Closed-loop evaluation",
                             plots: bool = True) -> dict[str, Path]:
    """Write ``results.json`` (list of rows), ``results.md`` and the PNG plots into ``out_dir``."""
    for i, r in enumerate(rows):
        missing = [k for k in RESULT_KEYS if k not in r]
        if missing:
            raise ValueError(f"result row {i} ({r.get('config')!r}) lacks {missing}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "results.json", "markdown": out_dir / "results.md"}
    paths["json"].write_text(json.dumps(rows, indent=2) + "\n")
    paths["markdown"].write_text(results_markdown(rows, title))
    if plots:
        for p in plot_results(rows, out_dir):
            paths[p.stem] = p
    return paths


def run_configurations(
    suite,
    configurations: list[Configuration],
    generator_factory,
    *,
    repetitions: int | None = None,
    noise=None,
    routes: list[str] | None = None,
    progress: bool = False,
    log: dict | None = None,
) -> list[dict]:
    """Run each configuration on the suite; one result row per configuration.

    ``generator_factory(adapter: bool)`` returns the text generator of the base model
    (False) or base + adapter (True), e.g. ``LMGenerator(model, tok, use_adapter=...)``;
    ``noise`` is the perception noise of the ``csn+noise`` condition. ``log`` (a dict)
    receives the per-run intervention logs under each configuration id.
    """
    from pldpo.agents import PolicyAgent
    from pldpo.closed_loop import run_suite

    rows = []
    for cfg in configurations:
        agent = PolicyAgent(generator_factory(cfg.adapter), cfg.condition, noise=noise)
        agent.name = cfg.id
        run_log: list = []
        results = run_suite(suite, agent, repetitions=repetitions, safety=cfg.safety, routes=routes,
                            progress=progress, log=run_log)
        rows.append(result_row(cfg.id, results, suite, label=cfg.label, adapter=cfg.adapter,
                               condition=cfg.condition, safety=cfg.safety))
        if log is not None:
            log[cfg.id] = run_log
    return rows


def result_row(config: str, results, suite, **extra) -> dict:
    """A results.json row: the summary of ``results`` (pldpo.leaderboard.summarize) plus per-route rows."""
    from pldpo.leaderboard import summarize

    s = summarize(results, n_resamples=suite.bootstrap_resamples, seed=suite.bootstrap_seed)
    return {"config": config, **extra, **s, "routes": [r.to_dict() for r in results]}
