"""Where does a preference adapter take probability from the expert's action? Per-token log-prob shifts.

    python scripts/token_shift.py --model runs/demo/pretrain/model --adapter runs/demo/pldpo/adapter \
        --data runs/demo/data/dataset --select stop

For every selected row, each token t of the chosen action is scored under the adapter and under its
reference (adapter off), teacher-forced on the row's prompt:

    shift(t) = log πθ(t | prompt, t<) − log π_ref(t | prompt, t<)      [nats]

The script prints the chosen action's summed shift (mean, min over rows), the token contexts
(previous token → token) with the most negative mean shift, and the single worst tokens with the
adapter's three most likely tokens there. A shift concentrated on one context — e.g. the digit after
a decimal point losing mass to ``waypoints`` or ``.`` — is the token the greedy decoder gets wrong when
the action comes out unparseable. ``--select stop``: rows whose expert plans a stop (target ≤ 0.5 m/s
and a short plan); ``move``: target > 3 m/s; ``all``: every row.
"""

from __future__ import annotations

import argparse
import collections
import contextlib

from data_gen.schema.actions import STOP_SPEED  # [m/s] the action check's stop threshold


def _selected(row: dict, select: str) -> bool:
    a = row["chosen_action"]
    if select == "stop":
        return a[-1] <= STOP_SPEED and a[8] < 0.5  # last waypoint's x [m]: the plan barely moves
    if select == "move":
        return a[-1] > 3.0
    return True


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="the reference model directory the adapter was trained on")
    p.add_argument("--adapter", required=True, help="LoRA adapter directory")
    p.add_argument("--data", required=True, help="dataset directory (prompt, chosen, chosen_action columns)")
    p.add_argument("--select", choices=("stop", "move", "all"), default="stop")
    p.add_argument("--rows", type=int, default=60, help="rows scored (the first N selected)")
    p.add_argument("--conditions", default="flat,csn", help="prompt conditions scored (comma list)")
    p.add_argument("--top", type=int, default=10, help="contexts and tokens printed")
    a = p.parse_args()
    import torch

    from pldpo.policy import load_policy
    from pldpo.training.data import load_rows, tokenize_prompt
    from pldpo.training.model import reference_mode

    torch.set_num_threads(1)
    model, tok = load_policy(a.model, adapter_dir=a.adapter)
    conditions = set(a.conditions.split(","))
    rows = [r for r in load_rows(a.data, ("id", "prompt", "chosen", "chosen_action", "prompt_condition"))
            if r["prompt_condition"] in conditions and _selected(r, a.select)][:a.rows]
    if not rows:
        raise SystemExit(f"no {a.select} rows with prompt_condition in {sorted(conditions)} in {a.data}")

    def scores(prompt_ids, ids, adapter: bool):
        x = torch.tensor([prompt_ids + ids])
        with torch.no_grad(), (contextlib.nullcontext() if adapter else reference_mode(model)):
            logp = torch.log_softmax(model(input_ids=x).logits[0, len(prompt_ids) - 1:-1].float(), -1)
        return logp[torch.arange(len(ids)), torch.tensor(ids)], logp

    by_context: dict[tuple[str, str], list[float]] = collections.defaultdict(list)
    seq_shift, worst = [], []
    for r in rows:
        prompt_ids, _ = tokenize_prompt(tok, r["prompt"], use_chat_template=False, protect_from=None)
        ids = tok(r["chosen"], add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
        ref, _ = scores(prompt_ids, ids, adapter=False)
        pol, logp = scores(prompt_ids, ids, adapter=True)
        shift = pol - ref
        seq_shift.append(float(shift.sum()))
        for k, t in enumerate(ids):
            ctx = (tok.decode([ids[k - 1]]) if k else "^", tok.decode([t]))
            by_context[ctx].append(float(shift[k]))
            alts = [tok.decode([i]) for i in logp[k].topk(3).indices.tolist()]
            worst.append((float(shift[k]), float(pol[k]), float(ref[k]), k, ctx, r["id"], alts))
    print(f"{len(rows)} {a.select} rows ({', '.join(sorted(conditions))}); chosen action's summed shift: "
          f"mean {sum(seq_shift) / len(seq_shift):+.3f}, min {min(seq_shift):+.3f} nats")
    print("\ncontexts with the most negative mean shift (previous token -> token):")
    means = sorted((sum(v) / len(v), ctx, len(v)) for ctx, v in by_context.items())
    for m, ctx, n in means[:a.top]:
        print(f"  {ctx[0]!r:>12} -> {ctx[1]!r:<10} n={n:5d}  mean shift {m:+.3f}")
    print("\nworst single tokens (shift, log p adapter / reference, position, context, row, adapter's top 3):")
    for s, lp, lr, k, ctx, rid, alts in sorted(worst)[:a.top]:
        print(f"  {s:+7.3f}  {lp:7.3f} / {lr:7.3f}  @{k:<3d} {ctx[0]!r}->{ctx[1]!r}  {rid}  {alts}")


if __name__ == "__main__":
    main()
