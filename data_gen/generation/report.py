"""The dataset card: ``pldpo data-report DIR`` -> ``DIR/report.md`` + PNG figures, from the rows alone.

    pldpo generate --config configs/data/tiny.yaml --out runs/data
    pldpo data-report runs/data                       # runs/data/report.md, runs/data/report/*.png
    pldpo data-report runs/data --show town01-r003-000042   # one row as a top-down picture

Sections of the card (every number computed from the dataset's rows; the requested scene mix
and the risk weights come from ``DIR/config.yaml`` when it is there):

1. scene-type shares vs the requested mix;
2. K distribution (number of rejected actions per row);
3. risk of the chosen action vs each rejected rank (mean, median, 90th percentile);
4. risk gap: least risky rejected minus chosen, per row (histogram);
5. perturbation-family counts per scene type;
6. risk component shares: each component's weighted contribution w·f to the rejected actions'
   severity, as a share of their total (``risk_contributions``);
7. the label-consistency checks of ``data_gen.generation.label_checks``.

Figures: ``scene_types.png``, ``k_distribution.png``, ``risk_by_rank.png``, ``risk_gap.png``,
``families.png``, ``components.png`` in the folder named after the card beside it (``report/`` for
``report.md``, ``cards/a/`` for ``cards/a.md``: cards in one folder keep their figures apart).
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from dataclasses import asdict
from pathlib import Path

import yaml

from data_gen.generation.generation_config import RiskWeights
from data_gen.generation.label_checks import (
    CHECKS,
    checks_to_json,
    consistency_checks,
    label_check_rows,
    target_met,
)
from data_gen.generation.on_policy_report import on_policy_markdown, on_policy_section
from data_gen.output_dir import claim_output_dir, output_lock
from data_gen.schema import dataset_io
from pldpo_core.plots import pyplot, save_figure

__all__ = ["load_dataset_rows", "load_run_config", "risk_contributions", "dataset_card", "card_markdown",
           "write_report", "DEFAULT_WEIGHTS"]

#: severity weights of ``data_gen.generation.generation_config.RiskWeights`` (used when DIR has no config.yaml)
DEFAULT_WEIGHTS = asdict(RiskWeights())
_NOT_COMPONENTS = ("ttc_threshold", "comfort_accel")


def load_dataset_rows(path: str | Path) -> list[dict]:
    """Rows of a dataset directory: the saved dataset, else ``data.jsonl``, else the generation chunks;
    every row checked (``dataset_io.check_rows``: schema version, risk lists, the scene; 0 rows is an error)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset directory {path} does not exist (make one with `pldpo generate`)")
    if (path / "state.json").exists():
        return dataset_io.check_rows(dataset_io.load_saved_dataset(path).to_list(), str(path), scene=True)
    files = [path / "data.jsonl"] if (path / "data.jsonl").exists() else sorted((path / "chunks").glob("*.jsonl"))
    if not files:
        raise FileNotFoundError(f"{path} holds no dataset (no state.json, data.jsonl or chunks/*.jsonl)")
    rows = []
    for f in files:
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{f}: line {n} is not valid JSON ({exc.msg})") from None
    return dataset_io.check_rows(rows, str(files[0] if len(files) == 1 else path / "chunks"), scene=True)


def load_run_config(path: str | Path) -> dict:
    """``DIR/config.yaml`` as a dict ({} when absent)."""
    cfg = Path(path) / "config.yaml"
    if not cfg.exists():
        return {}
    return yaml.safe_load(cfg.read_text()) or {}


def risk_contributions(components: dict, weights: dict) -> dict[str, float]:
    """Weighted contribution w·f of each component to a candidate's severity.

    f is the raw value, except min TTC: f = max(0, (τ − min_ttc) / τ) with τ = ``ttc_threshold``
    (data_gen.generation.risk). A component without a weight counts with weight 0. e.g. with the defaults,
    {"min_ttc": 1.5, "comfort": 2.0} -> {"min_ttc": 3·0.5 = 1.5, "comfort": 0.2·2 = 0.4}.
    """
    out = {}
    tau = weights.get("ttc_threshold", 3.0)
    for name, value in components.items():
        w = weights.get(name, 0.0)
        if name in _NOT_COMPONENTS:
            continue
        f = max(0.0, (tau - value) / tau) if name == "min_ttc" else value
        out[name] = w * f
    return out


def main_component(components: dict, weights: dict) -> str:
    """Name of the largest contribution ("none" when every one is 0)."""
    contrib = risk_contributions(components, weights)
    name, value = max(contrib.items(), key=lambda kv: kv[1], default=("none", 0.0))
    return name if value > 0 else "none"


def _quantile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    pos = q * (len(v) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def _risk_tables(rows: list[dict], weights: dict) -> dict:
    """Per-rank risks, risk gaps, families per scene type and component contributions of ``rows``."""
    t = {"by_rank": defaultdict(list), "gaps": [], "chosen": [], "families": defaultdict(Counter),
         "contrib": Counter(), "main_by_rank": defaultdict(Counter)}
    for r in rows:
        t["chosen"].append(r["chosen_risk"])
        for rank, risk in enumerate(r["rejected_risk"], start=1):
            t["by_rank"][rank].append(risk)
        if r["rejected_risk"]:
            t["gaps"].append(r["rejected_risk"][0] - r["chosen_risk"])
        for fam in r.get("rejected_family") or []:
            t["families"][r["scene_type"]][fam] += 1
        comps = json.loads(r["risk_components"]) if r.get("risk_components") else []
        for rank, comp in enumerate(comps[1:], start=1):
            t["contrib"].update(risk_contributions(comp, weights))
            t["main_by_rank"][rank][main_component(comp, weights)] += 1
    return t


def _scene_types(rows: list[dict], config: dict) -> tuple[dict, list[str]]:
    mix = config.get("scene_mix") or {}
    total_mix = sum(mix.values()) or 1.0
    types = Counter(r["scene_type"] for r in rows)
    names = list(mix) + sorted(t for t in types if t not in mix)
    n = len(rows)
    return {t: {"count": types.get(t, 0), "share": types.get(t, 0) / n if n else math.nan,
                "requested": mix[t] / total_mix if t in mix else None} for t in names}, names


def dataset_card(rows: list[dict], config: dict | None = None) -> dict:
    """Every table of the card as plain data (module doc); ``config`` is the run's config dict."""
    config = config or {}
    checked, checks_rows = label_check_rows(rows)
    weights = dict(DEFAULT_WEIGHTS)
    weights.update({k: float(v) for k, v in (config.get("risk") or {}).items() if isinstance(v, (int, float))})
    scene_types, names = _scene_types(rows, config)
    tab = _risk_tables(rows, weights)
    by_rank, gaps, families = tab["by_rank"], tab["gaps"], tab["families"]
    risk_rows = [("chosen", tab["chosen"])] + [(f"rejected #{k}", by_rank[k]) for k in sorted(by_rank)]
    risk = {name: {"n": len(v), "mean": sum(v) / len(v) if v else math.nan, "median": _quantile(v, 0.5),
                   "p90": _quantile(v, 0.9)} for name, v in risk_rows}
    contrib_sum = tab["contrib"]
    total_contrib = sum(contrib_sum.values()) or 1.0
    fam_names = sorted({f for c in families.values() for f in c})
    return {
        "samples": len(rows),
        "scene_types": scene_types,
        "k_distribution": dict(sorted(Counter(len(r["rejected"]) for r in rows).items())),
        "risk_by_rank": risk,
        "risk_values": dict(risk_rows),
        "risk_gap": {"values": gaps, "median": _quantile(gaps, 0.5), "p10": _quantile(gaps, 0.1),
                     "min": min(gaps) if gaps else math.nan},
        "families": {t: {f: families[t][f] for f in fam_names} for t in names if t in families},
        "family_names": fam_names,
        "component_share": {c: contrib_sum[c] / total_contrib
                            for c in sorted(contrib_sum, key=lambda c: -contrib_sum[c])},
        "main_component_by_rank": {k: dict(v.most_common()) for k, v in sorted(tab["main_by_rank"].items())},
        "checks": consistency_checks(checked),
        "checks_rows": checks_rows,
    }


def _fmt(v, digits=3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def card_markdown(card: dict, title: str = "dataset", figures: str | None = "report") -> str:
    """The card as Markdown; ``figures`` is the PNG folder relative to the report (None: no images)."""
    img = (lambda name: f"\n![{name}]({figures}/{name}.png)\n") if figures else (lambda name: "")
    out = [f"# Dataset card: {title}", "", f"{card['samples']} samples.", "",
           "## Label consistency (from the rows)", "", f"Rows checked: {card['checks_rows']}.", "",
           "| check | share | count / total | target | met |", "|---|---:|---:|---:|:---:|"]
    for name, (n, t, share) in card["checks"].items():
        desc, direction, goal = CHECKS[name]
        met = target_met(name, share)
        out.append(f"| {desc} (`{name}`) | {'n/a' if math.isnan(share) else f'{100 * share:.1f} %'} | {n} / {t} | "
                   f"{'–' if goal is None else f'{direction} {100 * goal:g} %'} | "
                   f"{'–' if met is None else ('yes' if met else '**no**')} |")
    out += ["", "## Scene types", "", "| scene type | count | share | requested |", "|---|---:|---:|---:|"]
    for t, s in card["scene_types"].items():
        out.append(f"| {t} | {s['count']} | {_fmt(s['share'])} | {_fmt(s['requested'])} |")
    out.append(img("scene_types"))
    out += ["## K (rejected actions per row)", "", "| K | rows |", "|---:|---:|"]
    out += [f"| {k} | {v} |" for k, v in card["k_distribution"].items()]
    out.append(img("k_distribution"))
    out += ["## Risk of the chosen action and of each rejected rank", "", "| candidate | n | mean | median | p90 |",
            "|---|---:|---:|---:|---:|"]
    out += [f"| {name} | {s['n']} | {_fmt(s['mean'])} | {_fmt(s['median'])} | {_fmt(s['p90'])} |"
            for name, s in card["risk_by_rank"].items()]
    out.append(img("risk_by_rank"))
    g = card["risk_gap"]
    out += ["## Risk gap (least risky rejected − chosen)", "",
            f"median {_fmt(g['median'])}, 10th percentile {_fmt(g['p10'])}, smallest {_fmt(g['min'])}.",
            img("risk_gap")]
    fams = card["family_names"]
    out += ["## Perturbation families per scene type", "", "| scene type | " + " | ".join(fams) + " |",
            "|---|" + "---:|" * len(fams)]
    out += [f"| {t} | " + " | ".join(str(c[f]) for f in fams) + " |" for t, c in card["families"].items()]
    out.append(img("families"))
    out += ["## Risk components (weighted share of the rejected actions' severity)", "",
            "| component | share |", "|---|---:|"]
    out += [f"| {c} | {100 * s:.1f} % |" for c, s in card["component_share"].items()]
    out += ["", "Main component (largest weighted term) of each rejected rank:", ""]
    for rank, counts in card["main_component_by_rank"].items():
        out.append(f"- rank {rank}: " + ", ".join(f"{c} {v}" for c, v in counts.items()))
    out.append(img("components"))
    return "\n".join(out).rstrip() + "\n"


def _save(fig, folder: Path, name: str) -> Path:
    return save_figure(fig, folder / f"{name}.png", dpi=110, tight_layout=True)


def _fig_scene_types(card: dict, ax) -> None:
    st = card["scene_types"]
    names = list(st)
    xs = range(len(names))
    ax.bar([x - 0.2 for x in xs], [st[t]["share"] for t in names], 0.4, label="dataset")
    ax.bar([x + 0.2 for x in xs], [st[t]["requested"] or 0.0 for t in names], 0.4, label="requested")
    ax.set_xticks(list(xs), names, rotation=20)
    ax.set_ylabel("share")
    ax.legend()


def _fig_k(card: dict, ax) -> None:
    kd = card["k_distribution"]
    ax.bar([str(k) for k in kd], list(kd.values()))
    ax.set_xlabel("K (rejected actions)")
    ax.set_ylabel("rows")


def _fig_risk(card: dict, ax) -> None:
    vals = card["risk_values"]
    ax.boxplot([v or [0.0] for v in vals.values()], showfliers=False)
    ax.set_xticks(range(1, len(vals) + 1), list(vals))
    ax.set_ylabel("severity")


def _fig_gap(card: dict, ax) -> None:
    ax.hist(card["risk_gap"]["values"] or [0.0], bins=40)
    ax.set_xlabel("least risky rejected − chosen (severity)")
    ax.set_ylabel("rows")


def _fig_families(card: dict, ax) -> None:
    fams, bottom = card["family_names"], [0] * len(card["families"])
    types = list(card["families"])
    for f in fams:
        counts = [card["families"][t][f] for t in types]
        ax.bar(types, counts, bottom=bottom, label=f)
        bottom = [b + c for b, c in zip(bottom, counts)]
    ax.set_ylabel("rejected actions")
    ax.tick_params(axis="x", rotation=20)
    ax.legend(fontsize=7, ncol=2)


def _fig_components(card: dict, ax) -> None:
    cs = card["component_share"]
    ax.barh(list(cs)[::-1], list(cs.values())[::-1])
    ax.set_xlabel("share of rejected severity")


#: figure name -> (size in inches, drawer)
FIGURES = {"scene_types": ((7, 3.2), _fig_scene_types), "k_distribution": ((4, 3), _fig_k),
           "risk_by_rank": ((6, 3.2), _fig_risk), "risk_gap": ((6, 3.2), _fig_gap),
           "families": ((7, 3.5), _fig_families), "components": ((6, 3.2), _fig_components)}


def _figures(card: dict, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (size, draw) in FIGURES.items():
        fig, ax = pyplot().subplots(figsize=size)
        draw(card, ax)
        paths.append(_save(fig, folder, name))
    return paths


def card_paths(path: str | Path, out: str | Path | None = None) -> tuple[Path, Path, Path]:
    """(Markdown, JSON, figure folder) of the card of dataset ``path``: ``out`` (default ``path/report.md``),
    ``<stem>.json`` beside it and the folder ``<stem>/`` beside it, so cards in one folder keep their figures apart."""
    md = Path(out) if out is not None else Path(path) / "report.md"
    return md, md.parent / (md.stem + ".json"), md.parent / md.stem


def _check_not_input(data: Path, paths: tuple[Path, ...], out) -> None:
    """Refuse a card file that would replace one of the dataset's own files (``--out DATA/state.md``)."""
    for p in paths:
        if dataset_io.is_dataset_file(data, p):
            raise ValueError(f"--out {out}: the card would write {p}, a file of the dataset {data}; "
                             "choose another --out")
        if p.suffix and p.is_dir():
            raise ValueError(f"--out {out}: {p} is a directory")


def write_report(path: str | Path, out: str | Path | None = None, *, figures: bool = True) -> tuple[Path, dict]:
    """Write the card of the dataset in ``path`` to ``out`` (default ``path/report.md``).

    Returns (the Markdown path, the card of ``dataset_card``). The PNGs go to the folder named
    after the card beside it (``report/`` for ``report.md``); ``<stem>.json`` beside the Markdown
    holds the tables and the checks as JSON. The card's folder is locked while it is written; it is
    the dataset's own folder, or one that is new, empty or made by pldpo.
    """
    path = Path(path)
    md, js, fig_dir = card_paths(path, out)
    _check_not_input(path, (md, js, fig_dir), out if out is not None else md)
    rows = load_dataset_rows(path)
    card = dataset_card(rows, load_run_config(path))
    card["on_policy"] = on_policy_section(rows)  # None unless the rows were collected on a policy
    beside_data = md.parent.resolve() == path.resolve()
    claim = output_lock(path, "pldpo data-report") if beside_data else \
        claim_output_dir(md.parent, "report", what=f"--out {md}: its folder", inputs=[path])
    with claim:
        if figures:
            _figures(card, fig_dir)
        dataset_io.atomic_write_text(md, card_markdown(card, title=path.name, figures=md.stem if figures else None)
                                     + on_policy_markdown(card["on_policy"]))
        data = {k: v for k, v in card.items() if k not in ("risk_values", "checks")}
        data["risk_gap"] = {k: v for k, v in card["risk_gap"].items() if k != "values"}
        data["checks"] = checks_to_json(card["checks"])
        dataset_io.atomic_write_text(js, json.dumps(_no_nan(data), indent=2))
    return md, card


def _no_nan(v):
    """NaN -> None throughout (JSON has no NaN); int keys become strings as json does."""
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return {str(k): _no_nan(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_no_nan(x) for x in v]
    return v
