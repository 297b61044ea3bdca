"""The dataset card's on-policy section (``pldpo data-report`` of a ``pldpo collect`` folder), from the rows alone.

Per scene type: rows, how often a policy sample was ranked first (it had the lowest risk of every candidate
of its branch point: ``lowest_family`` policy, whatever rule chose), how often it is the chosen action, the
mean risk of the policy's samples against the expert's action at the same states, and how many policy samples
are rejected candidates. Where along the routes the branch points fell: by drive phase, by route arc length
(ROUTE_BINS_M) and off the route (|lateral| > OFF_ROUTE_M, a state the expert's path never visits).
Rows without the on-policy columns (a generated dataset) have no section.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict

__all__ = ["on_policy_section", "on_policy_markdown", "ROUTE_BINS_M", "OFF_ROUTE_M"]

ROUTE_BINS_M = (0.0, 50.0, 100.0, 200.0, 400.0)  # [m] lower edges of the route arc length bins
OFF_ROUTE_M = 1.75  # [m] half a lane: a branch point farther from the route centre line is off the route


def _mean(v: list[float]) -> float:
    return sum(v) / len(v) if v else math.nan


def on_policy_section(rows: list[dict]) -> dict | None:
    """The section's tables as plain data (module doc); None for rows that were not collected on a policy."""
    rows = [r for r in rows if r.get("source") is not None]
    if not rows:
        return None
    by_type: dict[str, dict] = defaultdict(lambda: {"rows": 0, "policy_first": 0, "policy_chosen": 0,
                                                    "policy_rejected": 0, "policy": [], "expert": []})
    phases, bins = Counter(), Counter()
    for r in rows:
        t = by_type[r["scene_type"]]
        t["rows"] += 1
        t["policy_first"] += r.get("lowest_family") == "policy"
        t["policy_chosen"] += r.get("chosen_family") == "policy"
        t["policy_rejected"] += sum(s == "policy" for s in r["source"][1:])
        t["policy"] += list(r.get("policy_risk") or [])
        t["expert"].append(r["expert_risk"])
        phases[r.get("phase") or "?"] += 1
        s = r.get("route_s") or 0.0
        bins[max(lo for lo in ROUTE_BINS_M if s >= lo)] += 1
    types = {name: {"rows": t["rows"], "policy_first_share": t["policy_first"] / t["rows"],
                    "policy_chosen_share": t["policy_chosen"] / t["rows"], "policy_rejected": t["policy_rejected"],
                    "policy_samples": len(t["policy"]), "policy_risk_mean": _mean(t["policy"]),
                    "expert_risk_mean": _mean(t["expert"])} for name, t in sorted(by_type.items())}
    off = sum(abs(r.get("route_lateral_m") or 0.0) > OFF_ROUTE_M for r in rows)
    return {"rows": len(rows), "chosen_rule": sorted({r.get("chosen_rule") for r in rows}),
            "policy_runs": sorted({r.get("policy_run") for r in rows}),
            "iterations": sorted({r.get("iteration") for r in rows}), "by_scene_type": types,
            "phase": dict(phases.most_common()), "route_s_bins": {f">= {lo:g} m": bins[lo] for lo in ROUTE_BINS_M},
            "off_route": off, "off_route_share": off / len(rows)}


def _f(v: float) -> str:
    return "n/a" if isinstance(v, float) and math.isnan(v) else f"{v:.3f}"


def on_policy_markdown(sec: dict | None) -> str:
    """The section as Markdown ("" without a section)."""
    if sec is None:
        return ""
    out = ["", "## On-policy collection", "",
           f"{sec['rows']} rows from policy {', '.join(map(str, sec['policy_runs']))} (iteration "
           f"{', '.join(map(str, sec['iterations']))}; chosen: {', '.join(map(str, sec['chosen_rule']))}).", "",
           "| scene type | rows | policy sample lowest risk | policy sample chosen | policy rejected | "
           "policy samples | mean risk: policy | mean risk: expert |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, t in sec["by_scene_type"].items():
        out.append(f"| {name} | {t['rows']} | {100 * t['policy_first_share']:.1f} % | "
                   f"{100 * t['policy_chosen_share']:.1f} % | {t['policy_rejected']} | {t['policy_samples']} | "
                   f"{_f(t['policy_risk_mean'])} | {_f(t['expert_risk_mean'])} |")
    out += ["", "Where the branch points fell: by phase " + ", ".join(f"{k} {v}" for k, v in sec["phase"].items())
            + "; by route arc length " + ", ".join(f"{k} {v}" for k, v in sec["route_s_bins"].items())
            + f"; off the route (|lateral| > {OFF_ROUTE_M} m) {sec['off_route']} "
              f"({100 * sec['off_route_share']:.1f} %)."]
    return "\n".join(out) + "\n"
