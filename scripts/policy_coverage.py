"""Do a dataset's rejected candidates cover a policy's own mistakes? (reads a `pldpo experiment` folder)

    python scripts/policy_coverage.py runs/experiment --policy sft --condition csn

For every test row checked by the experiment (``check-<policy>/check.json``) it compares the
policy's greedy action with the row's own candidates (the expert's chosen action and the
generator's rejected ones):

* *excess risk* = risk(policy action) − chosen_risk, per row; a *failure* is a row whose excess
  exceeds ``--failure`` (severity units), and the share of the total excess the failures carry;
* *nearest candidate*: ADE [m] from the policy action to the nearest of the row's candidates, on
  failures and on all rows; and how often the nearest one is a rejected candidate;
* for every other checked policy (``--compare``): how far its greedy action moved from this
  policy's (median ADE, share of rows moved more than 0.5 m), on all rows and on the failures. (Not
  their risk on these failures: rows picked for this policy's high risk would favour any other policy.)

A preference objective only moves probability between the candidates it is shown, so failures far
from every candidate are mistakes the data does not teach against (``pldpo.training.policy_negatives``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _ade(a, b) -> float:
    from pldpo.evaluation.action_check import waypoint_errors

    return float(waypoint_errors(a, b).mean())


def coverage(exp: Path, policy: str, condition: str, failure: float, compare: list[str]) -> dict:
    from datasets import load_from_disk

    from data_gen.schema.actions import parse_action

    check = json.loads((exp / f"check-{policy}" / "check.json").read_text())
    rows = {r["id"]: r for r in load_from_disk(str(exp / "data" / "test")).select_columns(
        ["id", "chosen_action", "chosen_risk", "rejected_actions"]).to_list()}
    others = {p: json.loads((exp / f"check-{p}" / "check.json").read_text()) for p in compare
              if (exp / f"check-{p}" / "check.json").is_file()}
    recs, texts = check["records"][condition], check["texts"][condition]
    risk, excess, near, near_rejected, moved = [], [], [], [], {p: [] for p in others}
    for i, rid in enumerate(check["ids"]):
        if not recs[i]["ok"]:
            continue
        row, g = rows[rid], parse_action(texts[i])
        d_chosen = _ade(g, row["chosen_action"])
        d_rej = min(_ade(g, a) for a in row["rejected_actions"])
        risk.append(recs[i]["risk"])
        excess.append(recs[i]["risk"] - row["chosen_risk"])
        near.append(min(d_chosen, d_rej))
        near_rejected.append(d_rej < d_chosen)
        for p, c in others.items():
            ok = c["records"][condition][i]["ok"]
            moved[p].append(_ade(g, parse_action(c["texts"][condition][i])) if ok else np.nan)
    risk, excess, near, near_rejected = np.array(risk), np.array(excess), np.array(near), np.array(near_rejected)
    fail = excess > failure
    out = {"policy": policy, "condition": condition, "rows": int(len(excess)), "failures": int(fail.sum()),
           "failure_share_of_excess": float(excess[fail].sum() / excess[excess > 0].sum()),
           "mean_excess": float(excess.mean()),
           "nearest_candidate_ade_failures": float(np.median(near[fail])),
           "nearest_candidate_ade_all": float(np.median(near)),
           "nearest_is_rejected_failures": float(near_rejected[fail].mean()),
           "nearest_is_rejected_all": float(near_rejected.mean()), "risk_on_failures": float(risk[fail].mean()),
           "compare": {}}
    for p in others:
        m = np.array(moved[p])
        out["compare"][p] = {"moved_median_all": float(np.nanmedian(m)), "moved_over_half_m_all": float(np.nanmean(m > 0.5)),
                             "moved_median_failures": float(np.nanmedian(m[fail]))}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", type=Path, help="a `pldpo experiment --out` folder")
    ap.add_argument("--policy", default="sft", help="the policy whose mistakes are analysed (default sft)")
    ap.add_argument("--condition", default="csn", help="text condition of the check (default csn)")
    ap.add_argument("--failure", type=float, default=1.0, help="excess risk that makes a row a failure (default 1.0)")
    ap.add_argument("--compare", nargs="*", default=["pl_nll", "pl_nll_negatives"],
                    help="policies whose greedy actions are compared with this one's")
    args = ap.parse_args()
    r = coverage(args.experiment, args.policy, args.condition, args.failure, args.compare)
    print(f"{r['policy']} ({r['condition']}), {r['rows']} parsed rows: {r['failures']} failures (risk > chosen + "
          f"{args.failure:g}) carry {r['failure_share_of_excess']:.0%} of the excess risk; mean risk on them "
          f"{r['risk_on_failures']:.2f}")
    print(f"  ADE to the row's nearest candidate: failures median {r['nearest_candidate_ade_failures']:.2f} m, "
          f"all rows {r['nearest_candidate_ade_all']:.2f} m; nearest is a rejected one on "
          f"{r['nearest_is_rejected_failures']:.0%} of failures ({r['nearest_is_rejected_all']:.0%} of all rows)")
    for p, c in r["compare"].items():
        print(f"  {p}: greedy action moved median {c['moved_median_all']:.2f} m (> 0.5 m on "
              f"{c['moved_over_half_m_all']:.0%} of rows), on failures {c['moved_median_failures']:.2f} m")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
