"""Offline ranking checks of a trained policy per text condition (DESIGN §7, evaluation hook).

    from pldpo.evaluation.offline_eval import OfflineEvalSpec, evaluate_offline
    report = evaluate_offline(model, tokenizer, rows, OfflineEvalSpec(conditions=["template", "flat", "csn"]))

For every condition the held-out rows' prompts are re-rendered from their ``scene`` column
with the narration hook (``data_gen.narration.rerender_prompts``, optionally with
perception noise), every candidate ``[chosen, *rejected]`` is scored under the policy
(adapter on) and the reference (adapter off), and the implicit rewards

    r_i = β_s · (log πθ(y_i|x) − log πref(y_i|x))          (β_s from the scene type's β table)

are compared with the expert ranking (``pldpo.training.metrics``): top-1 accuracy, full-order
accuracy, Kendall τ, margin r_1 − r_2, and the expert NLL −log πθ(y_1|x) / |y_1| (token
mean, nats), overall and per scene type.

Decomposition of what the text brings (per metric m, per group):

    Utility_info   = m(flat) − m(template)      (the facts: numbers, states, zones)
    Utility_struct = m(csn)  − m(flat)          (the causal structure on top of the facts)
    share_info = Utility_info / (m(csn) − m(template)),  share_struct = 1 − share_info

(shares are null when the total is 0). For the expert NLL lower is better, so its utilities
are reported with the sign flipped (a positive utility always means "the text helped").
The held-out rows are the same under every condition, so the total m(csn) − m(template)
gets a paired bootstrap CI over rows (``pldpo.evaluation.paired_stats``); shares are given only when
that CI excludes 0, otherwise the total is "not distinguishable from 0".

A vision policy: ``evaluate_offline(..., encoder=, ref_encoder=)`` with the encoders of
``pldpo.training.vision.load_vision_policy``; every row's prefix is encoded once and shared by all candidates,
the reference and all conditions (``pldpo.evaluation.scoring.candidate_logps(prefix=...)``), and ``vision_only`` (no scene text)
is a condition (left out of the decomposition, which compares the three text conditions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from data_gen.narration import NoiseConfig
from pldpo.evaluation.paired_stats import NOT_DISTINGUISHABLE, bootstrap_difference, share_cells, verdict
from pldpo.evaluation.scoring import candidate_logps
from pldpo.training.config import PAPER_BETA_BY_SCENE
from pldpo.training.data import beta_for_scene, load_rows, split_train_eval
from pldpo.training.metrics import aggregate, ranking_metrics
from pldpo.training.vision import check_conditions, condition_prompts, row_prefix

__all__ = ["OfflineEvalSpec", "check_eval_fraction", "load_eval_rows", "evaluate_offline",
           "decompose", "format_offline_markdown"]

#: Metrics reported per condition and group; the NLL is "lower is better".
OFFLINE_METRICS = ("top1", "full_order", "kendall_tau", "margin", "expert_nll")
LOWER_IS_BETTER = {"expert_nll"}
EVAL_COLUMNS = ("id", "scene", "chosen", "rejected", "scene_type")


@dataclass
class OfflineEvalSpec:
    """What to evaluate offline."""

    # text conditions to re-render the prompts in (template | flat | csn)
    conditions: list[str] = field(default_factory=lambda: ["template", "flat", "csn"])
    # β per scene type for the implicit reward (a scene type missing here is an error)
    beta_by_scene: dict[str, float] = field(default_factory=lambda: dict(PAPER_BETA_BY_SCENE))
    # length budget of prompt + candidates [tokens]
    max_length: int = 1024
    # scoring micro-batch size
    batch_size: int = 8
    # perception noise on the re-rendered prompts (all zeros = none)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    # prompt-shared packed scoring (the trainer's default)
    packed: bool = True
    # apply the tokenizer's chat template (must match training)
    use_chat_template: bool = False

    def perception_noise(self):
        """The perception noise, None when there is none; invalid settings are a ValueError."""
        cfg = self.noise
        problems = cfg.check()
        if problems:
            raise ValueError("invalid perception noise: " + "; ".join(problems))
        return None if cfg.is_identity else cfg


def check_eval_fraction(eval_fraction: float | None, name: str = "eval_fraction") -> None:
    """``eval_fraction`` must be None or in (0, 1]: a share of the rows (1 = all of them)."""
    if eval_fraction is not None and not (math.isfinite(eval_fraction) and 0.0 < eval_fraction <= 1.0):
        raise ValueError(f"{name} must be in (0, 1] (the held-out share; 0 / none = every row), got {eval_fraction}")


def load_eval_rows(path: str | Path, *, eval_fraction: float | None = None,
                   max_rows: int | None = None) -> list[dict]:
    """Rows (id, scene, chosen, rejected, scene_type, and prompt when stored) of a preference dataset directory.

    ``eval_fraction`` keeps only the trainer's held-out split (``pldpo.training.data.split_train_eval``
    with the same fraction: keyed by the stored prompt, independent of any seed); None keeps
    every row. A dataset without a ``scene`` column cannot be re-rendered and is an error
    naming the column.
    """

    check_eval_fraction(eval_fraction)
    rows = load_rows(path, EVAL_COLUMNS, why="; offline evaluation re-renders prompts from the scene column",
                     optional=("prompt",))
    for n, row in enumerate(rows):
        missing = [c for c in EVAL_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"{path}: row {n} has no field(s) {missing}")
    if eval_fraction is not None:
        _, held = split_train_eval(rows, eval_fraction)
        rows = [rows[i] for i in held]
    if max_rows is not None:
        rows = rows[:max_rows]
    if not rows:
        raise ValueError(f"no rows to evaluate in {path} (eval_fraction={eval_fraction})")
    return rows


def _candidates(row: dict, index: int) -> list[str]:
    rejected = row["rejected"]
    if not isinstance(rejected, (list, tuple)) or not rejected:
        raise ValueError(f"row {index} (id {row.get('id')!r}): rejected must be a non-empty list of action texts")
    return [row["chosen"], *rejected]


def evaluate_offline(model, tokenizer, rows: list[dict], spec: OfflineEvalSpec | None = None,
                     progress: bool = False, *, encoder=None, ref_encoder=None) -> dict:
    """Ranking metrics per condition and scene type, and the info/struct decomposition.

    Returns ``{"n": N, "conditions": {cond: {group: {metric: value, "n": count}}},
    "decomposition": decompose(...)}`` (groups: ``all`` and each scene type).

    A vision policy (``pldpo.training.vision.load_vision_policy``) passes its ``encoder``: each row's visual prefix
    (from its ``scene`` or ``visual_features``) is encoded once, shared by all candidates and all
    conditions, and ``vision_only`` (the fixed prompt ``pldpo.training.vision.VISION_ONLY_PROMPT``, no scene text)
    becomes a valid condition. The reference pass (adapter disabled) gets the prefix of ``ref_encoder``
    (the encoder saved with the base model: for PL-DPO on SFT, the SFT encoder the trainer's reference
    used) or, without one, the policy's prefix. ``report["vision"]`` records the encoder specs.
    """


    spec = spec or OfflineEvalSpec()
    check_conditions(spec.conditions, encoder)
    if not rows:
        raise ValueError("evaluate_offline needs at least one row")
    noise = spec.perception_noise()
    candidates = [_candidates(r, i) for i, r in enumerate(rows)]
    beta = torch.tensor([beta_for_scene(r["scene_type"], spec.beta_by_scene) for r in rows])  # (B,)
    groups = [r["scene_type"] for r in rows]
    out: dict = {"n": len(rows), "noise": None if noise is None else vars(noise), "conditions": {}}
    prefix = ref_prefix = None
    if encoder is not None:  # (B, L, H) once per row, for every candidate and condition
        prefix = row_prefix(encoder, rows).cpu()
        ref_prefix = None if ref_encoder is None else row_prefix(ref_encoder, rows).cpu()
        out["vision"] = {"encoder": dict(encoder.spec), "prefix_len": int(prefix.shape[1]),
                         "reference": "policy's prefix" if ref_encoder is None else dict(ref_encoder.spec)}
    samples: dict[str, dict[str, list[float]]] = {}  # per-row metrics per condition, for the paired CIs
    conditions = spec.conditions
    if progress:

        conditions = tqdm(conditions, desc="conditions", unit="cond")
    for cond in conditions:
        prompts = condition_prompts(rows, cond, noise)
        common = {"max_length": spec.max_length, "batch_size": spec.batch_size, "packed": spec.packed,
                  "use_chat_template": spec.use_chat_template}
        policy, ref, counts, mask = candidate_logps(model, tokenizer, prompts, candidates, prefix=prefix,
                                                    ref_prefix=ref_prefix, **common)
        rewards = beta[:, None] * (policy - ref)  # (B, M)
        metrics = ranking_metrics(rewards, mask)
        metrics["expert_nll"] = -policy[:, 0].double() / counts[:, 0].clamp(min=1).double()  # (B,) nats/token
        out["conditions"][cond] = aggregate(metrics, groups)
        samples[cond] = {m: torch.as_tensor(v).double().tolist() for m, v in metrics.items() if m in OFFLINE_METRICS}
    out["decomposition"] = decompose(out["conditions"], samples, groups)
    return out


def decompose(per_condition: dict[str, dict[str, dict[str, float]]],
              samples: dict[str, dict[str, list[float]]] | None = None, groups: list[str] | None = None,
              n_boot: int = 1000, seed: int = 0) -> dict:
    """Utility_info = m(flat) − m(template), Utility_struct = m(csn) − m(flat) and their shares.

    ``per_condition[cond][group][metric]``; needs all three conditions, else returns {}.
    Example: top-1 0.40 (template), 0.55 (flat), 0.70 (csn) → info 0.15, struct 0.15,
    shares 0.5 / 0.5. For "lower is better" metrics the differences are negated.

    Guard: with ``samples[cond][metric]`` (per held-out row, the same rows in every
    condition) and ``groups`` (each row's scene type), the total gets a paired bootstrap CI
    over the group's rows, d_i = sign · (m_i(csn) − m_i(template))
    (``pldpo.evaluation.paired_stats.bootstrap_difference``): keys ``total_ci_low, total_ci_high,
    total_verdict``; a CI that spans 0 gives ``share_* = None`` and ``total_verdict`` =
    "not distinguishable from 0". Without samples the CI keys are None.
    """

    if not all(c in per_condition for c in ("template", "flat", "csn")):
        return {}
    out: dict = {}
    for group in per_condition["csn"]:
        if group not in per_condition["template"] or group not in per_condition["flat"]:
            continue
        out[group] = {}
        index = None
        if samples is not None and "csn" in samples and "template" in samples:
            n = len(next(iter(samples["csn"].values()), []))
            index = list(range(n)) if group == "all" else [i for i, g in enumerate(groups or []) if str(g) == group]
        for metric in OFFLINE_METRICS:
            vals = [per_condition[c][group].get(metric) for c in ("template", "flat", "csn")]
            if any(v is None for v in vals):
                continue
            sign = -1.0 if metric in LOWER_IS_BETTER else 1.0
            info = sign * (vals[1] - vals[0])
            struct = sign * (vals[2] - vals[1])
            total = info + struct
            d = {
                "info": info, "struct": struct, "total": total,
                "share_info": info / total if abs(total) > 1e-12 else None,
                "share_struct": struct / total if abs(total) > 1e-12 else None,
                "total_ci_low": None, "total_ci_high": None, "total_verdict": None,
            }
            if index and metric in samples["csn"] and metric in samples["template"]:
                c_i, t_i = samples["csn"][metric], samples["template"][metric]
                diffs = [sign * (c_i[i] - t_i[i]) for i in index]
                if not all(math.isfinite(x) for x in diffs):  # no CI rather than a failed evaluation
                    out[group][metric] = d
                    continue
                _, lo, hi = bootstrap_difference(diffs, n_boot, seed=seed)
                d.update(total_ci_low=lo, total_ci_high=hi, total_verdict=verdict(lo, hi, ("csn", "template")))
                if d["total_verdict"] == NOT_DISTINGUISHABLE:
                    d["share_info"] = d["share_struct"] = None
            out[group][metric] = d
    return out


def format_offline_markdown(report: dict) -> str:
    """Markdown tables: metrics per condition (overall and per scene type), then the decomposition."""
    lines = [f"# Offline evaluation ({report['n']} held-out samples)", ""]
    conds = list(report["conditions"])
    groups = list(next(iter(report["conditions"].values())))
    lines += ["| condition | group | n | top-1 | full order | Kendall τ | margin | expert NLL |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for cond in conds:
        for g in groups:
            m = report["conditions"][cond].get(g)
            if m is None:
                continue
            lines.append(f"| {cond} | {g} | {int(m['n'])} | {m['top1']:.3f} | {m['full_order']:.3f} | "
                         f"{m['kendall_tau']:.3f} | {m['margin']:.3f} | {m['expert_nll']:.3f} |")
    dec = report.get("decomposition") or {}
    if dec:

        lines += ["", "## Decomposition (Utility_info = flat − template, Utility_struct = csn − flat)", "",
                  "Shares of the total csn − template are shown only when its paired 95 % CI over rows excludes 0.",
                  "", "| group | metric | info | struct | total | total 95 % CI | share info | share struct |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        for g, per_metric in dec.items():
            for metric, d in per_metric.items():
                si, ss = share_cells(d)
                lo, hi = d.get("total_ci_low"), d.get("total_ci_high")
                ci = "–" if lo is None else f"[{lo:+.3f}, {hi:+.3f}]"
                lines.append(f"| {g} | {metric} | {d['info']:+.3f} | {d['struct']:+.3f} | {d['total']:+.3f} | "
                             f"{ci} | {si} | {ss} |")
    return "\n".join(lines) + "\n"


