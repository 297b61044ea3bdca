"""Why does PL-DPO-NLL not beat SFT? The objectives re-trained with more steps, another λ / β, other seeds.

    python benchmarks/sweep_objectives.py --base runs/experiment --out runs/sweep-objectives \
        --variant steps480 objectives.max_steps=480 \
        --variant steps480-lam1 objectives.max_steps=480 objectives.nll_weight=1.0

``--base`` is a finished ``pldpo experiment`` folder. Each variant is the same experiment with
its overrides, in ``OUT/<variant>``, starting from copies of the base's data, tiny model,
pretrained base policy, base check, policy negatives and reference cache (their keys do not
depend on the objectives' settings, so they are reused), with the closed loop off and only the
objectives of ``--names`` (or the variant's own ``objectives.names=[...]``). So every variant
trains and checks its objectives on the same pretrained base and test rows as the base
experiment, and the script prints, per variant and objective, the
generated-action risk / ADE under ``--condition`` text with the paired 95 % bootstrap CI of its
difference to the reference policy (``--reference``, default: the base experiment's SFT) over
the same test rows, and of stop/go correctness. ``--reference same`` pairs each objective with
the base experiment's run of the same objective, so the table is what the variant's overrides did:

    python benchmarks/sweep_objectives.py --base runs/experiment --out runs/sweep-nll --reference same \
        --names pl_nll,pl_nll_negatives --variant mean objectives.nll_reduction=mean "noise.policies=[base]"

``--within`` pairs each variant's objectives with the variant's own reference policy instead, e.g. other
objective seeds against their own SFT; it then also prints, per objective, the mean over the variants
(the base included) of each row's difference, bootstrapped over rows:

    python benchmarks/sweep_objectives.py --base runs/experiment --out runs/sweep-seed --within \
        --variant seed1 objectives.seed=1 "noise.policies=[base]" --variant seed2 objectives.seed=2 "noise.policies=[base]"
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: stage folders of the base experiment a variant starts from a copy of (their keys do not depend on the objectives)
SHARED = ("data", "tiny_model", "pretrain", "check-base", "negatives", "ref_cache", "ref_cache-negatives",
          "obj-vision", "check-vision")


def _copy_shared(base: Path, out: Path) -> None:
    """Copies, not links: a variant whose overrides do change a shared stage's key redoes it in its own folder."""
    out.mkdir(parents=True, exist_ok=True)
    for name in SHARED:
        src, dst = base / name, out / name
        if src.exists() and not dst.exists():
            shutil.copytree(src, dst, symlinks=True)


def _records(exp: Path, policy: str, condition: str) -> list[dict] | None:
    path = exp / f"check-{policy}" / "check.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text())["records"][condition]


def _variant_mean(pairs: list[tuple[list[dict], list[dict]]], metric: str) -> tuple[float, float, float, int]:
    """(Δ, low, high, rows): per test row, the mean over the variants of A − reference of ``metric``, on the rows
    where every variant has both values; the percentile bootstrap over rows of those means."""
    import numpy as np

    from pldpo.evaluation.paired_stats import bootstrap_difference

    per_row = []
    for i in range(len(pairs[0][0])):
        d = [a[i][metric] - b[i][metric] for a, b in pairs if a[i].get(metric) is not None
             and b[i].get(metric) is not None]
        if len(d) == len(pairs):
            per_row.append(float(np.mean(d)))
    return (*bootstrap_difference(per_row), len(per_row))


def main() -> int:
    from pldpo.evaluation.paired_stats import verdict
    from pldpo.pipelines.experiment import run_experiment
    from pldpo.pipelines.experiment_config import paired_rows

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="a finished `pldpo experiment --out` folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--variant", nargs="+", action="append", default=[], metavar=("NAME", "KEY=VALUE"),
                    help="a variant: its name, then experiment overrides (repeat --variant for more)")
    ap.add_argument("--names", default="sft,pl_nll,pl_nll_negatives",
                    help="objectives trained per variant (a variant's own objectives.names=[...] wins) and tabled")
    ap.add_argument("--condition", default="csn")
    ap.add_argument("--reference", default="sft",
                    help="policy of the base experiment every objective is paired with; 'same' pairs each "
                         "objective with the base experiment's run of the same objective (what the variant changed)")
    ap.add_argument("--within", action="store_true",
                    help="pair each variant's objectives with that variant's own --reference policy (e.g. its own "
                         "SFT, for a variant that changes every objective's seed) instead of the base experiment's")
    args = ap.parse_args()
    if args.within and args.reference == "same":
        raise SystemExit("--within pairs with a variant's own --reference policy; --reference same has none")
    cfg_file = args.base / "experiment_config.yaml"
    if not cfg_file.is_file():
        raise SystemExit(f"{args.base} is not an experiment folder (no experiment_config.yaml)")
    policies = args.names.split(",")
    ref_of = {p: p if args.reference == "same" else args.reference for p in policies}  # reference policy per objective
    refs = {p: _records(args.base, ref_of[p], args.condition) for p in policies}
    missing = sorted({ref_of[p] for p, r in refs.items() if r is None})
    if missing:
        raise SystemExit(f"{args.base} has no check-{', check-'.join(missing)}: run the experiment with it first")
    lines = [f"reference: {'each objective itself' if args.reference == 'same' else args.reference} of "
             f"{'each variant' if args.within else args.base} ({args.condition} text); A − reference per test "
             "row, paired bootstrap 95 % CI", "",
             "| variant | objective | risk | Δ risk [95 % CI] | verdict | ADE [m] | Δ ADE [95 % CI] "
             "| Δ stop/go correct [95 % CI] | parse |",
             "|---|---|---:|---|---|---:|---|---|---:|"]
    variants = [("base", [])] + [(v[0], v[1:]) for v in args.variant]
    pairs_of: dict[str, list[tuple[list[dict], list[dict]]]] = {p: [] for p in policies}  # (recs, ref) per variant
    for name, overrides in variants:
        exp = args.base
        if overrides:
            exp = args.out / name
            _copy_shared(args.base, exp)
            names = [] if any(o.startswith("objectives.names=") for o in overrides) else [
                f"objectives.names=[{args.names}]"]
            run_experiment(exp, cfg_file, [*names, *overrides, "closed_loop.enabled=false"])
        own_ref = _records(exp, args.reference, args.condition) if args.within else None
        if args.within and own_ref is None:
            raise SystemExit(f"{exp} has no check-{args.reference} to pair with (--within): add it to --names")
        for policy in policies:
            recs = _records(exp, policy, args.condition)
            if recs is None:
                continue
            ref = own_ref if args.within else refs[policy]
            pairs_of[policy].append((recs, ref))
            pair = (f"{name}/{policy}", f"{name if args.within else 'base'}/{ref_of[policy]}")
            r = paired_rows(recs, ref, "risk", higher_is_better=False, names=pair)
            a = paired_rows(recs, ref, "ade", higher_is_better=False, names=pair)
            g = paired_rows(recs, ref, "stop_go_correct", higher_is_better=True, names=pair) or {
                "mean": float("nan"), "ci_low": float("nan"), "ci_high": float("nan")}  # no row where the ego moves
            parse = sum(x["ok"] for x in recs) / len(recs)
            lines.append(f"| {name} | {policy} | {r['a_mean']:.3f} | {r['mean']:+.3f} [{r['ci_low']:+.3f}, "
                         f"{r['ci_high']:+.3f}] | {r['verdict']} | {a['a_mean']:.2f} | {a['mean']:+.2f} "
                         f"[{a['ci_low']:+.2f}, {a['ci_high']:+.2f}] | {g['mean']:+.3f} [{g['ci_low']:+.3f}, "
                         f"{g['ci_high']:+.3f}] | {parse:.2f} |")
        print("\n".join(lines), flush=True)
    if args.within and len(variants) > 1:
        pooled = ["", f"mean over the {len(variants)} variants of each row's A − reference (rows where every "
                      "variant has both), bootstrap over rows:", "",
                  "| objective | Δ risk [95 % CI] | verdict | Δ ADE [95 % CI] | rows |", "|---|---|---|---|---:|"]
        for policy in policies:
            if policy == args.reference or len(pairs_of[policy]) < 2:
                continue
            r, a = (_variant_mean(pairs_of[policy], m) for m in ("risk", "ade"))
            pooled.append(f"| {policy} | {r[0]:+.3f} [{r[1]:+.3f}, {r[2]:+.3f}] | "
                          f"{verdict(r[1], r[2], (policy, args.reference), False)} | "
                          f"{a[0]:+.2f} [{a[1]:+.2f}, {a[2]:+.2f}] | {r[3]} |")
        print("\n".join(pooled), flush=True)
        lines += pooled
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sweep.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
