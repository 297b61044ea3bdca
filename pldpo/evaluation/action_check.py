"""Generated-action check: does the policy drive from its prompt? (greedy, batched, cheap)

    from pldpo.evaluation.action_check import check_actions
    report = check_actions(model, tokenizer, rows, conditions=["template", "flat", "csn"])
    report["csn"]["all"]["turn_acc"], report["csn"]["turn"]["ade"]

For every held-out row the policy generates its action greedily from the row's prompt,
re-rendered from the row's ``scene`` under each text condition; the action is parsed
(``data_gen.schema.actions``) and compared with the expert's (``chosen_action``):

* ``parse_rate``   — share of generations that parse as a waypoint action;
* ``ade`` [m]      — mean over the 5 waypoints of ‖w_gen − w_expert‖ (parsed rows only);
* ``fde`` [m]      — ‖w_gen,5 − w_expert,5‖, the last waypoint;
* ``speed_mae`` [m/s] — |v_gen − v_expert| of the target speed;
* ``turn_acc``     — on *turn rows* (expert's last waypoint more than ``TURN_LATERAL_M`` to
  the side): share whose generated last waypoint is on the same side by at least
  ``TURN_HIT_M`` (an unparsable generation counts as wrong);
* ``stop_go_bal_acc`` — balanced accuracy of stop vs go, a *stop* being a target speed
  ≤ ``STOP_SPEED`` while the ego moves faster than ``MOVING_SPEED`` (DESIGN §8's label
  checks): ½ (recall_stop + recall_go), over rows where the ego moves; null with no stop
  or no go row. ``stop_go_bal_acc_reasoned`` is the same on rows whose prompt names a
  reason to stop (``REASON_WORDS``), so a label the text cannot explain is told apart.

The two accuracies come with 95 % intervals (``turn_acc_ci``, ``stop_go_bal_acc_ci``: ``[low, high]``), since
a few dozen stop rows leave them wide. ``turn_acc``: Wilson's score interval. ``stop_go_bal_acc``: the
Agresti–Caffo interval, used here for a half-sum rather than a difference. Each recall is adjusted to
p̃ = (x + 1) / (n + 2). The interval is ½ (p̃_stop + p̃_go) ± z · ½ √(p̃_stop (1 − p̃_stop) / (n_stop + 2) +
p̃_go (1 − p̃_go) / (n_go + 2)), clipped to [0, 1]. The intervals reach the tables as ``0.92 [0.88, 0.95]``
(:func:`metric_cell`).

All metrics are given overall (``"all"``) and per scene type, with their row counts.

A vision policy (``pldpo.training.vision.load_vision_policy`` -> model, tokenizer, encoder) passes ``encoder=``:
each row's visual prefix (its ``scene`` as a BEV raster, or its ``visual_features``) is encoded once
and put before the prompt of every condition, and condition ``vision_only`` (the fixed prompt
``pldpo.training.vision.VISION_ONLY_PROMPT``, no scene text) is available.
:func:`action_metrics` is the pure part (numbers in, numbers out) and also scores a fixed
baseline such as :func:`constant_action` ("straight ahead at cruise speed").
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from data_gen.schema.actions import (
    MOVING_SPEED,
    NUM_WAYPOINTS,
    STOP_SPEED,
    WAYPOINT_DT,
    expert_stops,
    format_action,
    parse_action,
)
from pldpo.policy import generate_texts
from pldpo.training.data import load_rows
from pldpo.training.vision import VISION_ONLY, check_conditions, condition_prompts, row_prefix

__all__ = ["waypoint_errors", "action_metrics", "expert_stops", "stop_go_errors", "check_actions",
           "constant_action", "wilson_interval", "balanced_accuracy_interval", "metric_cell", "metric_cells",
           "TABLE_COLUMNS",
           "format_action_check", "load_check_rows", "compare_policies", "format_comparison",
           "TURN_LATERAL_M", "TURN_HIT_M", "STOP_SPEED", "MOVING_SPEED", "REASON_WORDS"]

TURN_LATERAL_M = 1.0  # [m] |y| of the expert's last waypoint that makes a row a turn row
TURN_HIT_M = 0.5  # [m] |y| the generated last waypoint needs, on the expert's side, to count as turning
REASON_WORDS = ("YIELD", "BUT", "stop", "red", "wait", "Stop", "Red", "Wait", "yield")
CHECK_COLUMNS = ("id", "scene", "prompt", "scene_type", "chosen_action")
Z95 = 1.959964  # two-sided 95 % normal quantile
#: the metrics of a generated-action table, in order (:func:`metric_cell` renders one)
TABLE_COLUMNS = ("n", "parse_rate", "ade", "fde", "speed_mae", "turn_acc", "turn_n", "stop_n", "stop_go_bal_acc",
                 "stop_go_bal_acc_reasoned")




def stop_go_errors(rows: Sequence[dict], texts: Sequence[str]) -> list[tuple[int, bool]]:
    """``(index, expert stops)`` of every row where the ego moves (> ``MOVING_SPEED``) and the generated text
    and the expert disagree on stop vs go: the errors behind the stop-vs-go balanced accuracy. A text stops
    when it parses with a target speed ≤ ``STOP_SPEED``; an unparseable text counts as go, as in the metric."""
    out = []
    for i, (row, text) in enumerate(zip(rows, texts, strict=True)):
        if json.loads(row["scene"])["ego"]["speed"] <= MOVING_SPEED:
            continue
        try:
            gen_stops = float(parse_action(text, "waypoints")[-1]) <= STOP_SPEED
        except ValueError:
            gen_stops = False
        if gen_stops != expert_stops(row):
            out.append((i, not gen_stops))
    return out








def constant_action(speed: float = 8.3) -> str:
    """The prompt-blind baseline: straight ahead at ``speed`` [m/s] (waypoints at v·0.5 s steps)."""
    pts = [(speed * WAYPOINT_DT * (i + 1), 0.0) for i in range(NUM_WAYPOINTS)]
    return format_action([c for p in pts for c in p] + [speed])


def _ratio(num: float, den: float) -> float | None:
    return float(num / den) if den else None


def wilson_interval(hits: int, n: int, z: float = Z95) -> list[float] | None:
    """Wilson score interval of a proportion ``hits / n``: (p + z²/2n ± z √(p(1−p)/n + z²/4n²)) / (1 + z²/n)
    (its ends are in [0, 1]; the clip only removes rounding below 0 or above 1)."""
    if n <= 0:
        return None
    p, z2 = hits / n, z * z
    centre, half = p + z2 / (2 * n), z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return [max(0.0, float((centre - half) / (1 + z2 / n))), min(1.0, float((centre + half) / (1 + z2 / n)))]


def balanced_accuracy_interval(hits_a: int, n_a: int, hits_b: int, n_b: int, z: float = Z95) -> list[float] | None:
    """Agresti–Caffo-style interval of ½ (hits_a / n_a + hits_b / n_b) (module doc), clipped to [0, 1]."""
    if n_a <= 0 or n_b <= 0:
        return None
    pa, pb = (hits_a + 1) / (n_a + 2), (hits_b + 1) / (n_b + 2)
    half = z * 0.5 * math.sqrt(pa * (1 - pa) / (n_a + 2) + pb * (1 - pb) / (n_b + 2))
    centre = 0.5 * (pa + pb)
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def waypoint_errors(gen, expert) -> np.ndarray:
    """‖w_gen,k − w_expert,k‖ [m] per waypoint k: (..., 5) from two (..., 11) waypoint actions (ADE = mean, FDE = last)."""
    w_gen = np.asarray(gen, dtype=float)[..., :2 * NUM_WAYPOINTS]
    w_exp = np.asarray(expert, dtype=float)[..., :2 * NUM_WAYPOINTS]
    return np.linalg.norm((w_gen - w_exp).reshape(*w_gen.shape[:-1], NUM_WAYPOINTS, 2), axis=-1)


def _group_metrics(gen: np.ndarray, ok: np.ndarray, expert: np.ndarray, ego_speed: np.ndarray,
                   reasoned: np.ndarray) -> dict:
    """Metrics of one group; ``gen`` (N, 11) with NaN rows where ``ok`` is False."""
    n = len(expert)
    out: dict = {"n": n, "parse_rate": _ratio(ok.sum(), n)}
    w_gen = gen[:, :2 * NUM_WAYPOINTS].reshape(n, NUM_WAYPOINTS, 2)
    w_exp = expert[:, :2 * NUM_WAYPOINTS].reshape(n, NUM_WAYPOINTS, 2)
    dist = waypoint_errors(gen, expert)  # (N, 5)
    out["ade"] = float(dist[ok].mean()) if ok.any() else None
    out["fde"] = float(dist[ok, -1].mean()) if ok.any() else None
    out["speed_mae"] = float(np.abs(gen[ok, -1] - expert[ok, -1]).mean()) if ok.any() else None
    y_exp, y_gen = w_exp[:, -1, 1], np.nan_to_num(w_gen[:, -1, 1], nan=0.0)
    turn = np.abs(y_exp) > TURN_LATERAL_M
    hit = ok & (np.sign(y_gen) == np.sign(y_exp)) & (np.abs(y_gen) >= TURN_HIT_M)
    n_turn, turn_hits = int(turn.sum()), int((hit & turn).sum())
    out["turn_n"] = n_turn
    out["turn_acc"] = _ratio(turn_hits, n_turn)
    out["turn_acc_ci"] = wilson_interval(turn_hits, n_turn)
    moving = ego_speed > MOVING_SPEED
    stop_exp = expert[:, -1] <= STOP_SPEED
    stop_gen = ok & (np.nan_to_num(gen[:, -1], nan=np.inf) <= STOP_SPEED)
    for suffix, rows in (("", moving), ("_reasoned", moving & reasoned)):
        n_stop, n_go = int((rows & stop_exp).sum()), int((rows & ~stop_exp).sum())
        hit_stop, hit_go = int((rows & stop_exp & stop_gen).sum()), int((rows & ~stop_exp & ok & ~stop_gen).sum())
        rec_stop, rec_go = _ratio(hit_stop, n_stop), _ratio(hit_go, n_go)
        out[f"stop_n{suffix}"], out[f"go_n{suffix}"] = n_stop, n_go
        out[f"stop_go_bal_acc{suffix}"] = None if rec_stop is None or rec_go is None else 0.5 * (rec_stop + rec_go)
        out[f"stop_go_bal_acc{suffix}_ci"] = balanced_accuracy_interval(hit_stop, n_stop, hit_go, n_go)
    return out


def action_metrics(texts: Sequence[str], expert_actions, scene_types: Sequence[str], ego_speeds,
                   prompts: Sequence[str] | None = None) -> dict[str, dict]:
    """Scores of generated action ``texts`` against the expert's numbers, overall and per scene type.

    ``expert_actions`` (N, 11) waypoint-action numbers, ``ego_speeds`` (N,) [m/s]; ``prompts``
    (optional) mark the rows whose text names a reason to stop (see module doc).
    """
    expert = np.asarray(expert_actions, dtype=float).reshape(len(texts), -1)
    gen = np.full_like(expert, np.nan)
    ok = np.zeros(len(texts), dtype=bool)
    for i, t in enumerate(texts):
        try:
            gen[i] = parse_action(t)
            ok[i] = True
        except ValueError:
            pass
    ego = np.asarray(ego_speeds, dtype=float)
    reasoned = np.array([any(w in p for w in REASON_WORDS) for p in prompts]) if prompts is not None \
        else np.zeros(len(texts), dtype=bool)
    types = np.asarray(scene_types)
    report = {"all": _group_metrics(gen, ok, expert, ego, reasoned)}
    for t in sorted(set(types.tolist())):
        sel = types == t
        report[t] = _group_metrics(gen[sel], ok[sel], expert[sel], ego[sel], reasoned[sel])
    return report


def check_actions(model, tokenizer, rows: list[dict], *, conditions: Sequence[str] = ("template", "flat", "csn"),
                  batch_size: int = 32, use_chat_template: bool = False, use_adapter: bool = True,
                  noise=None, samples_out: list | None = None, encoder=None, vision: str | None = None,
                  texts_out: dict | None = None) -> dict[str, dict]:
    """:func:`action_metrics` of the policy's greedy actions per condition, on ``rows``.

    ``rows`` need ``CHECK_COLUMNS``; conditions are ``template`` / ``flat`` / ``csn`` (re-rendered from the
    row's ``scene``), ``prompt`` (the row's own prompt as stored) and, with an encoder, ``vision_only``
    (the fixed ``pldpo.training.vision.VISION_ONLY_PROMPT``: no scene text). ``samples_out`` (a list) receives
    ``{id, condition, prompt, generated, expert}`` per row; ``texts_out`` (a dict) the generated texts
    per condition. With a visual ``encoder`` (``pldpo.training.vision``; ``vision`` = its kind, bev | features, read
    from the encoder when omitted) every generation gets the row's visual prefix, encoded once per row and
    shared by all conditions; without one the policy is text-only, as before.
    """

    check_conditions(conditions, encoder, extra=("prompt",))
    scenes = [r["scene"] for r in rows]
    ids = [r["id"] for r in rows]
    expert = [r["chosen_action"] for r in rows]
    ego = [json.loads(s)["ego"]["speed"] for s in scenes]
    types = [r["scene_type"] for r in rows]
    prefix = None
    if encoder is not None:
        if vision is not None and vision != encoder.spec["kind"]:
            raise ValueError(f"vision={vision!r} but the encoder is a {encoder.spec['kind']} encoder")
        prefix = row_prefix(encoder, rows)  # (N, L, H), once per row
    report = {}
    for cond in conditions:
        prompts = condition_prompts(rows, cond, noise)
        texts = generate_texts(model, tokenizer, prompts, batch_size=batch_size,
                               use_chat_template=use_chat_template, use_adapter=use_adapter, prefix_embeds=prefix)
        report[cond] = action_metrics(texts, expert, types, ego, prompts)
        if texts_out is not None:
            texts_out[cond] = texts
        if samples_out is not None:
            samples_out += [{"id": i, "condition": cond, "prompt": p, "generated": g, "expert": format_action(e)}
                            for i, p, g, e in zip(ids, prompts, texts, expert)]
    return report


def metric_cell(m: dict, key: str) -> str:
    """One table cell: ``–`` when missing, counts as integers, ratios to 2 decimals followed by their 95 %
    interval when ``m`` has one (``key + "_ci"``), e.g. ``0.92 [0.88, 0.95]``."""
    v = m.get(key)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if not isinstance(v, float):
        return str(v)
    ci = m.get(f"{key}_ci")
    return f"{v:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def metric_cells(m: dict) -> str:
    """The :data:`TABLE_COLUMNS` cells of one metrics dict, joined as a Markdown row's middle (``a | b | …``)."""
    return " | ".join(metric_cell(m, c) for c in TABLE_COLUMNS)


def format_action_check(report: dict[str, dict], title: str = "Generated actions (greedy, held-out)") -> str:
    """Markdown table: one line per condition × group."""
    lines = [f"### {title}", "", "| condition | group | " + " | ".join(TABLE_COLUMNS) + " |",
             "|---|---|" + "---|" * len(TABLE_COLUMNS)]
    for cond, groups in report.items():
        for group, m in groups.items():
            lines.append(f"| {cond} | {group} | {metric_cells(m)} |")
    return "\n".join(lines) + "\n"


def load_check_rows(data_dir, max_rows: int | None = None) -> list[dict]:
    """The first ``max_rows`` rows of a dataset directory with the columns the check reads."""

    rows = load_rows(data_dir, CHECK_COLUMNS, why=" (the generated-action check needs the scene and the "
                                                  "expert's action numbers)")
    if not rows:
        raise ValueError(f"dataset {data_dir} has no rows to check")
    return rows[:max_rows] if max_rows else rows


def compare_policies(model, tokenizer, data_dir, *, conditions: Sequence[str] = ("template", "flat", "csn"),
                     max_rows: int | None = 300, batch_size: int = 32, encoder=None, ref_encoder=None,
                     use_chat_template: bool = False) -> dict:
    """Generated-action reports of ``model`` (adapter on), its base (adapter off, when it has an adapter) and
    the prompt-blind baseline :func:`constant_action` at the rows' median expert target speed.
    ``use_chat_template``: prompts as the model was trained on them (``model.use_chat_template``).

    A vision policy (``encoder``, from ``pldpo.training.vision.load_vision_policy``) generates with each row's prefix;
    its base gets the prefix of ``ref_encoder`` (the encoder saved with the base model), and is text-only
    when there is none (the base it started from never saw a prefix; ``vision_only`` is then left out).

    Returns ``{"rows": N, "source": str, "policies": {name: {condition: {group: metrics}}}}``.
    """
    rows = load_check_rows(data_dir, max_rows)
    policies = {}
    common = {"batch_size": batch_size, "use_chat_template": use_chat_template}
    if hasattr(model, "disable_adapter"):

        base_conditions = [c for c in conditions if ref_encoder is not None or c != VISION_ONLY]
        if base_conditions:
            policies["base"] = check_actions(model, tokenizer, rows, conditions=base_conditions, use_adapter=False,
                                             encoder=ref_encoder, **common)
        policies["policy"] = check_actions(model, tokenizer, rows, conditions=conditions, encoder=encoder, **common)
    else:
        policies["base"] = check_actions(model, tokenizer, rows, conditions=conditions, encoder=encoder, **common)
    expert = np.array([r["chosen_action"] for r in rows], dtype=float)
    const = constant_action(float(np.median(expert[:, -1])))
    ego = [json.loads(r["scene"])["ego"]["speed"] for r in rows]
    policies["constant"] = {"any": action_metrics([const] * len(rows), expert, [r["scene_type"] for r in rows], ego,
                                                  [r["prompt"] for r in rows])}
    return {"rows": len(rows), "source": str(data_dir), "constant_action": const, "policies": policies}


def format_comparison(result: dict, groups: Sequence[str] = ("all", "turn")) -> str:
    """Markdown: one line per policy × condition (``groups`` of scene types), then the baseline's action."""
    lines = [f"{result['rows']} rows of `{Path(result['source']).name}`; turn = expert's last waypoint > "
             f"{TURN_LATERAL_M:.0f} m to the side; stop = target ≤ {STOP_SPEED} m/s; [95 % interval]; "
             f"`constant` = `{result['constant_action']}` for every prompt.", "",
             "| policy | condition | group | " + " | ".join(TABLE_COLUMNS) + " |",
             "|---|---|---|" + "---|" * len(TABLE_COLUMNS)]
    for name, report in result["policies"].items():
        for cond, by_group in report.items():
            for group in groups:
                if group in by_group:
                    m = by_group[group]
                    lines.append(f"| {name} | {cond} | {group} | {metric_cells(m)} |")
    return "\n".join(lines) + "\n"
