"""Does a policy drive from its prompt? Greedy actions on a dataset against the expert (pldpo.evaluation.action_check).

    python scripts/check_actions.py --model runs/demo/pretrain/model --data runs/demo/data/test --rows 300
    python scripts/check_actions.py --model runs/demo/pretrain/model --adapter runs/demo/pldpo/adapter \
        --data runs/demo/data/test --out runs/check.json
    python scripts/check_actions.py --model runs/demo/pretrain/model --data runs/demo/data/test --rows 600 \
        --stops csn
    python scripts/check_actions.py --model runs/smollm2 --adapter runs/smollm2_sft/adapter --chat-template \
        --data runs/data_test --rows 60        # a real checkpoint: the SFT adapter against the untouched model

Prints turn-direction accuracy, stop-vs-go balanced accuracy, ADE / FDE and parse rate per text
condition for the model (and, with an adapter, its base), next to the prompt-blind
"straight at cruise speed" baseline. Use a dataset generated with another seed than the
training data, so every scene is new to the model.

``--stops COND`` then lists the stop-vs-go errors of the policy under that text condition: every row
where the ego moves and the expert stops but the policy does not, or the policy stops and the expert
does not, with both target speeds and both actions rolled out at the row's branch point
(``data_gen.action_risk``: risk, collision, red light / stop sign). It tells a miss that matters
(the rollout hits something or runs a line) from one that only lands on the other side of the
``STOP_SPEED`` threshold. It needs a dataset this code can re-generate (the generator's columns).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data_gen.schema.vocab import TEXT_CONDITIONS
from pldpo.evaluation.action_check import compare_policies, format_comparison
from pldpo.policy import load_policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory (a pretrain run's model/, or a base model)")
    p.add_argument("--adapter", default=None, help="LoRA adapter directory (optional)")
    p.add_argument("--data", required=True, help="dataset directory with scene and chosen_action columns")
    p.add_argument("--rows", type=int, default=300, help="rows checked (the first N)")
    p.add_argument("--conditions", default=",".join(TEXT_CONDITIONS), help="comma list of text conditions")
    p.add_argument("--groups", default="all,turn,braking,red_light,pedestrian", help="scene-type groups printed")
    p.add_argument("--chat-template", action="store_true",
                   help="prompts in the tokenizer's chat template (a model trained with model.use_chat_template)")
    p.add_argument("--out", default=None, help="write the full report (JSON) here")
    p.add_argument("--stops", default=None, metavar="COND", help="list the stop-vs-go errors under this condition, "
                                                                 "rolled out (see above)")
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    model, tok = load_policy(a.model, adapter_dir=a.adapter)
    result = compare_policies(model, tok, a.data, conditions=a.conditions.split(","), max_rows=a.rows,
                              use_chat_template=a.chat_template)
    print(format_comparison(result, groups=a.groups.split(",")))
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2) + "\n")
    if a.stops:
        print(stop_errors(model, tok, a.data, a.rows, a.stops))


def stop_errors(model, tok, data_dir: str, n_rows: int, condition: str) -> str:
    """Markdown table of the policy's stop-vs-go errors under ``condition``, each rolled out (module doc)."""
    from data_gen.action_risk import BranchPointScorer
    from data_gen.schema.actions import parse_action
    from pldpo.evaluation.action_check import CHECK_COLUMNS, check_actions, stop_go_errors
    from pldpo.training.data import load_rows

    rows = load_rows(data_dir, (*CHECK_COLUMNS, "town", "seed", "chosen_risk", "rejected_risk", "rejected_actions"),
                     why=" (--stops rolls actions out at the rows' branch points)")[:n_rows]
    texts: dict = {}
    check_actions(model, tok, rows, conditions=[condition], texts_out=texts)
    wrong = stop_go_errors(rows, texts[condition])
    lines = [f"### Stop-vs-go errors under {condition} text ({len(wrong)} of {len(rows)} rows)", "",
             "| row | scene type | ego [m/s] | expert stops | target expert / policy [m/s] | risk expert / policy "
             "| policy rollout |", "|---|---|---:|---|---:|---:|---|"]
    if not wrong:
        return "\n".join(lines) + "\n"
    picked = [rows[i] for i, _ in wrong]
    generated = [texts[condition][i] for i, _ in wrong]
    scorer = BranchPointScorer(data_dir)
    by_expert = scorer.score(picked, [r["chosen_action"] for r in picked])
    by_policy = scorer.score(picked, generated)
    for (_, exp_stop), r, text, e, g in zip(wrong, picked, generated, by_expert, by_policy):
        what = ", ".join(name for name, on in ((f"collision {g['collision_kind']}", g["collision"]),
                                               ("red light", g["red_light"]), ("stop sign", g["stop_sign"]),
                                               ("off road", g["off_road"])) if on) or "–"
        if g["ok"]:
            target, risk = f"{parse_action(text)[-1]:.1f}", f"{g['risk']:.2f}"
        else:
            target, risk, what = "unparseable", "–", "–"
        lines.append(f"| {r['id']} | {r['scene_type']} | {json.loads(r['scene'])['ego']['speed']:.1f} | "
                     f"{'yes' if exp_stop else 'no'} | {float(r['chosen_action'][-1]):.1f} / {target} | "
                     f"{e['risk']:.2f} / {risk} | {what} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
