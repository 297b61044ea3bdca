"""Does a policy drive from its prompt? Greedy actions on a dataset against the expert (pldpo.evaluation.action_check).

    python scripts/check_actions.py --model runs/demo/pretrain/model --data runs/demo/data/test --rows 300
    python scripts/check_actions.py --model runs/demo/pretrain/model --adapter runs/demo/pldpo/adapter \
        --data runs/demo/data/test --out runs/check.json

Prints turn-direction accuracy, stop-vs-go balanced accuracy, ADE / FDE and parse rate per text
condition for the model (and, with an adapter, its base), next to the prompt-blind
"straight at cruise speed" baseline. Use a dataset generated with another seed than the
training data, so every scene is new to the model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data_gen.schema.vocab import TEXT_CONDITIONS
from pldpo.evaluation.action_check import compare_policies, format_comparison
from pldpo.training.model import load_policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory (a pretrain run's model/, or a base model)")
    p.add_argument("--adapter", default=None, help="LoRA adapter directory (optional)")
    p.add_argument("--data", required=True, help="dataset directory with scene and chosen_action columns")
    p.add_argument("--rows", type=int, default=300, help="rows checked (the first N)")
    p.add_argument("--conditions", default=",".join(TEXT_CONDITIONS), help="comma list of text conditions")
    p.add_argument("--groups", default="all,turn,braking,red_light,pedestrian", help="scene-type groups printed")
    p.add_argument("--out", default=None, help="write the full report (JSON) here")
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    model, tok = load_policy(a.model, adapter_dir=a.adapter)
    result = compare_policies(model, tok, a.data, conditions=a.conditions.split(","), max_rows=a.rows)
    print(format_comparison(result, groups=a.groups.split(",")))
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
