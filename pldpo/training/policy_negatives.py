"""Policy negatives: the policy's own risky actions added to a preference dataset as rejected candidates.

    from pldpo.training.policy_negatives import add_policy_negatives
    summary = add_policy_negatives("runs/pretrain/model", "runs/data", "runs/data-negatives")

Why. A generated dataset's rejected actions are perturbations of the expert's plan (late braking,
ignored hazards, lane departures, ...). A policy's own mistakes need not look like any of them: on
the miniature experiment's fresh scenes, the 35 of 150 rows where the SFT policy's greedy action is
riskier than the expert's by more than 1 carry 88 % of its excess risk, and on them the action is
1.18 m (median ADE) from the nearest candidate of its row, against 0.51 m on all rows
(``scripts/policy_coverage.py``; ``docs/experiment.md``). DPO-style objectives only move probability
between the candidates they are shown, so off-policy rejected actions leave such mistakes where they
are. This step shows the objective the policy's own greedy action, as in on-policy / iterative DPO.

How. For every row the policy generates its action greedily from the row's own ``prompt`` (what
the row trains on); the action is rolled out at the row's branch point with the generator's own
rollout and risk (:class:`data_gen.generation.action_risk.BranchPointScorer`). An action is added
to the row's ``rejected`` list, at its place in the risk order, when

    it parses,   risk(policy) > chosen_risk + min_risk_margin   (the dataset contract, ``dataset_io``),

and it is not already one of the row's candidates (same rounded numbers). Its family is
``policy``; level and risk components come from the same rollout. So a row gets at most one
more rejected action (K ≤ 4 with the paper's K ≤ 3), and every row still satisfies the schema
(``data_gen.schema.dataset_io``): rejected risks non-decreasing, each above chosen + margin.
Rows whose policy action is safe enough are left unchanged.

The output is a dataset folder like the input: the same ``config.yaml`` (the world is unchanged)
and ``policy_negatives.json`` with the counts and the policy it came from.
:func:`insert_negatives` is the pure part (rows, texts and scores in; rows out), :func:`write_negatives`
scores and writes actions of any source, :func:`add_policy_negatives` generates them with a policy.
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import datasets
import numpy as np

from data_gen.generation.action_risk import BranchPointScorer
from data_gen.generation.generation_config import GenerateConfig
from data_gen.schema.actions import format_action, parse_action
from data_gen.schema.dataset_io import rows_to_dataset, save_dataset
from pldpo.policy import generate_texts, load_policy
from pldpo_core.config import load_config, replace_dir

__all__ = ["POLICY_FAMILY", "insert_negatives", "load_dataset_rows", "write_negatives", "add_policy_negatives"]

POLICY_FAMILY = "policy"  # rejected_family of an added policy action
#: columns the step reads (and rewrites) besides the rest of the row
NEEDED_COLUMNS = ("id", "seed", "prompt", "prompt_condition", "scene_type", "chosen_action", "chosen_risk",
                  "rejected", "rejected_risk", "rejected_level", "rejected_family", "rejected_actions",
                  "risk_components")


def insert_negatives(rows: Sequence[dict], texts: Sequence[str], scores: Sequence[dict],
                     margin: float) -> tuple[list[dict], list[bool]]:
    """Rows with each parsed, riskier policy action inserted into ``rejected`` (module doc).

    ``texts[i]`` is the policy's action text for ``rows[i]`` and ``scores[i]`` its
    ``BranchPointScorer.score`` record (``ok``, ``risk``, ``level``, ``components``). Returns the new
    rows (copies; an unchanged row is returned as it was) and, per row, whether one was added.
    """

    if not len(rows) == len(texts) == len(scores):
        raise ValueError(f"insert_negatives needs one text and one score per row, got {len(rows)} rows, "
                         f"{len(texts)} texts and {len(scores)} scores")
    out, added = [], []
    for row, text, score in zip(rows, texts, scores):
        riskier = bool(score.get("ok")) and score["risk"] > row["chosen_risk"] + margin
        numbers = parse_action(text) if riskier else None
        known = [row["chosen_action"], *row["rejected_actions"]]
        if numbers is None or any(np.allclose(numbers, np.asarray(k, dtype=float), atol=1e-9) for k in known):
            out.append(row)  # not worse than the expert's, unparsable, or already one of the row's candidates
            added.append(False)
            continue
        risks = list(row["rejected_risk"])
        at = int(np.searchsorted(np.asarray(risks), score["risk"], side="right"))
        comps = json.loads(row["risk_components"])  # [chosen, *rejected]
        own = {k: round(float(v), 4) for k, v in score["components"].items()}
        new = dict(row)
        new["rejected"] = [*row["rejected"][:at], format_action(numbers), *row["rejected"][at:]]
        new["rejected_risk"] = [*risks[:at], float(score["risk"]), *risks[at:]]
        new["rejected_level"] = [*row["rejected_level"][:at], score["level"], *row["rejected_level"][at:]]
        new["rejected_family"] = [*row["rejected_family"][:at], POLICY_FAMILY, *row["rejected_family"][at:]]
        new["rejected_actions"] = [*row["rejected_actions"][:at], [float(v) for v in numbers],
                                   *row["rejected_actions"][at:]]
        new["risk_components"] = json.dumps([*comps[:at + 1], own, *comps[at + 1:]])
        out.append(new)
        added.append(True)
    return out, added


def load_dataset_rows(data_dir: str | Path, max_rows: int | None = None) -> list[dict]:
    """Every row (all columns) of a generated dataset folder, checked to be one policy negatives can extend."""
    data_dir = Path(data_dir)
    if not (data_dir / "config.yaml").is_file():
        raise ValueError(f"policy negatives: {data_dir} has no config.yaml: the actions are rolled out in the world "
                         "the dataset was generated in, which is rebuilt from that config")
    if not (data_dir / "state.json").is_file():
        raise ValueError(f"policy negatives: {data_dir} is not a saved dataset (no state.json; make one with "
                         "`pldpo generate`)")

    ds = datasets.load_from_disk(str(data_dir))
    missing = [c for c in NEEDED_COLUMNS if c not in ds.column_names]
    if missing:
        raise ValueError(f"policy negatives: dataset {data_dir} has no column(s) {missing}: its rows are rolled out "
                         "at their branch points, which needs the generator's columns")
    rows = ds.to_list() if max_rows is None else ds.select(range(min(max_rows, len(ds)))).to_list()
    if not rows:
        raise ValueError(f"policy negatives: {data_dir} has no rows")
    return rows


def _check_output(data_dir: Path, out_dir: Path) -> None:
    if out_dir.resolve() == data_dir.resolve():
        raise ValueError(f"policy negatives: the output {out_dir} must not be the input dataset (write a new folder)")


def write_negatives(data_dir: str | Path, out_dir: str | Path, rows: Sequence[dict], texts: Sequence[str | None],
                    **info) -> dict:
    """Score ``texts[i]`` at ``rows[i]``'s branch point, insert the riskier ones and write ``out_dir``.

    ``rows`` are rows of the dataset in ``data_dir`` (:func:`load_dataset_rows`), ``texts`` one action text
    per row from any source (a policy's greedy actions, samples, another model's), None for a row left as it
    is (not asked). The summary written to
    ``out_dir/policy_negatives.json`` (and returned) holds the counts, ``info`` and the timings.
    ``out_dir`` must not be ``data_dir``; an existing one is replaced only once the new dataset is complete.
    """

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    _check_output(data_dir, out_dir)
    if len(texts) != len(rows):
        raise ValueError(f"policy negatives: one action text (or None) per row, got {len(texts)} for {len(rows)} rows")
    t0 = time.perf_counter()
    cfg = load_config(GenerateConfig, str(data_dir / "config.yaml"))
    asked = [i for i, t in enumerate(texts) if t is not None]
    scores = BranchPointScorer(cfg).score([rows[i] for i in asked], [texts[i] for i in asked])
    new_rows, added = list(rows), [False] * len(rows)
    changed, flags = insert_negatives([rows[i] for i in asked], [texts[i] for i in asked], scores,
                                      cfg.candidates.min_risk_margin)
    for i, row, flag in zip(asked, changed, flags):
        new_rows[i], added[i] = row, flag
    tmp = out_dir.parent / f".{out_dir.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_dataset(rows_to_dataset(new_rows), tmp)
    shutil.copy2(data_dir / "config.yaml", tmp / "config.yaml")
    ok = [s for s in scores if s["ok"]]
    types = Counter(r["scene_type"] for r, a in zip(rows, added) if a)
    summary = {
        **info, "source": str(data_dir), "rows": len(rows), "asked": len(asked), "added": int(sum(added)),
        "unparsed": len(asked) - len(ok),
        "added_by_scene_type": dict(sorted(types.items())),
        "policy_mean_risk": float(np.mean([s["risk"] for s in ok])) if ok else None,
        "chosen_mean_risk": float(np.mean([rows[i]["chosen_risk"] for i in asked])) if asked else None,
        "margin": cfg.candidates.min_risk_margin, "score_seconds": round(time.perf_counter() - t0, 1),
    }
    (tmp / "policy_negatives.json").write_text(json.dumps(summary, indent=2) + "\n")
    replace_dir(tmp, out_dir)
    return summary


def add_policy_negatives(model_path: str | Path, data_dir: str | Path, out_dir: str | Path, *,
                         adapter: str | Path | None = None, batch_size: int = 32,
                         max_rows: int | None = None, conditions: Sequence[str] | None = None) -> dict:
    """Write ``out_dir``: the dataset of ``data_dir`` with the policy's riskier greedy actions added (module doc).

    The policy is ``model_path`` (a full model, e.g. a pretrain stage's ``model/``) with an optional LoRA
    ``adapter``; it generates from each row's own ``prompt``. ``conditions`` (e.g. ``["flat", "csn"]``) asks
    only the rows whose ``prompt_condition`` is listed: a template prompt does not determine the action
    (no distances, no states), so a policy's mistake on it may not be learnable from its text. ``max_rows``
    keeps only the first rows (a quick run). Returns :func:`write_negatives`'s summary.
    """

    _check_output(Path(data_dir), Path(out_dir))  # before minutes of generation
    rows = load_dataset_rows(data_dir, max_rows)
    t0 = time.perf_counter()
    model, tok = load_policy(str(model_path), None if adapter is None else str(adapter))
    asked = [i for i, r in enumerate(rows) if conditions is None or r["prompt_condition"] in conditions]
    texts: list[str | None] = [None] * len(rows)
    for i, text in zip(asked, generate_texts(model, tok, [rows[i]["prompt"] for i in asked], batch_size=batch_size)):
        texts[i] = text
    return write_negatives(data_dir, out_dir, rows, texts, policy=str(model_path),
                           adapter=None if adapter is None else str(adapter),
                           conditions=None if conditions is None else list(conditions),
                           generate_seconds=round(time.perf_counter() - t0, 1))
