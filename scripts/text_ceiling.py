"""How well can the expert's action be predicted from the prompt text alone? A nearest-neighbour probe.

    python scripts/text_ceiling.py --train runs/demo/data/dataset --test runs/demo/data/test --condition csn

No language model: every prompt (re-rendered from the row's ``scene`` in ``--condition``) is split
into its *wording* (the text with every number replaced by ``#``) and its *numbers*. A test row's
action is predicted as the mean action of the ``--k`` training rows with the same wording whose
numbers are nearest (each number scaled by its spread within the wording group, + 1); rows whose
wording no training row shares are counted apart. The metrics are those of ``pldpo.evaluation.action_check``
(ADE, turn accuracy on turn rows, stop-vs-go balanced accuracy on moving rows), so the figures
are a rough *reachable-from-text* level to read a trained policy's figures against: if the probe
reaches them, the information is in the text and a policy that misses them is short of
capacity or training; if the probe misses them too, the labels are not a function of the text.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict

import numpy as np

from pldpo.evaluation.action_check import action_metrics, load_check_rows

_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def split_prompt(prompt: str) -> tuple[str, np.ndarray]:
    """(wording with every number as '#', the numbers in order)."""
    return _NUMBER.sub("#", prompt), np.array([float(x) for x in _NUMBER.findall(prompt)])


def knn_actions(train_prompts, train_actions, test_prompts, k: int) -> list[np.ndarray | None]:
    """The mean action of the k nearest same-wording training rows for every test prompt (None: no such row)."""
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for p, a in zip(train_prompts, train_actions):
        words, nums = split_prompt(p)
        groups[words].append((nums, np.asarray(a, dtype=float)))
    out = []
    for p in test_prompts:
        words, nums = split_prompt(p)
        group = groups.get(words, [])
        if not group:
            out.append(None)
            continue
        x = np.stack([g[0] for g in group])
        y = np.stack([g[1] for g in group])
        d = (((x - nums) / (x.std(axis=0) + 1.0)) ** 2).sum(axis=1)
        out.append(y[np.argsort(d, kind="stable")[:k]].mean(axis=0))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train", required=True, help="training dataset directory (pldpo generate output)")
    p.add_argument("--test", required=True, help="dataset of another seed (fresh scenes)")
    p.add_argument("--condition", default="csn", choices=("template", "flat", "csn"))
    p.add_argument("--k", type=int, default=3)
    a = p.parse_args()
    from data_gen.narration import rerender_prompts
    from data_gen.schema.actions import format_action

    train, test = load_check_rows(a.train, None), load_check_rows(a.test, None)
    prompts = {name: rerender_prompts([r["scene"] for r in rows], a.condition, None, [r["id"] for r in rows])
               for name, rows in (("train", train), ("test", test))}
    pred = knn_actions(prompts["train"], [r["chosen_action"] for r in train], prompts["test"], a.k)
    keep = [i for i, y in enumerate(pred) if y is not None]
    texts = [format_action(pred[i]) for i in keep]
    report = action_metrics(texts, [test[i]["chosen_action"] for i in keep], [test[i]["scene_type"] for i in keep],
                            [json.loads(test[i]["scene"])["ego"]["speed"] for i in keep],
                            [prompts["test"][i] for i in keep])
    m = report["all"]
    print(f"{a.condition} text, k = {a.k}: {len(keep)} of {len(test)} test rows share a wording with a training row")
    print(f"  ADE {m['ade']:.2f} m  FDE {m['fde']:.2f} m  turn {m['turn_acc']:.2f} (n={m['turn_n']})  "
          f"stop/go {m['stop_go_bal_acc']:.2f}  stop/go (reason named) {m['stop_go_bal_acc_reasoned']:.2f}")


if __name__ == "__main__":
    main()
