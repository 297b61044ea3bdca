"""``pldpo policy-negatives``: its options. The step: :mod:`pldpo.training.policy_negatives` (its docstring is this command's help)."""

from __future__ import annotations

import argparse
import json

from pldpo.training import policy_negatives

HELP = policy_negatives.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="the policy: a full model directory (e.g. a pretrain run's model/)")
    parser.add_argument("--adapter", default=None, help="optional LoRA adapter directory on top of --model")
    parser.add_argument("--data", required=True, help="a generated dataset directory (`pldpo generate` output)")
    parser.add_argument("--out", required=True, help="output dataset directory (not --data)")
    parser.add_argument("--batch-size", type=int, default=32, help="generation micro-batch")
    parser.add_argument("--max-rows", type=int, default=None, help="only the first N rows (a quick run)")
    parser.add_argument("--conditions", nargs="+", default=None, metavar="CONDITION",
                        help="only rows whose prompt_condition is listed (e.g. flat csn); default every row")


def run(args: argparse.Namespace) -> int:
    summary = policy_negatives.add_policy_negatives(args.model, args.data, args.out, adapter=args.adapter,
                                                    batch_size=args.batch_size, max_rows=args.max_rows,
                                                    conditions=args.conditions)
    print(f"policy negatives: {summary['added']} of {summary['rows']} rows got one, {summary['unparsed']} unparsable "
          f"-> {args.out}")
    print(json.dumps(summary, indent=2))
    return 0
