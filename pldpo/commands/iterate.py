"""``pldpo iterate``: its options. The rounds and their stages: :mod:`pldpo.pipelines.on_policy` (its docstring is this
command's help)."""

from __future__ import annotations

import argparse

from pldpo import CONFIGS
from pldpo.pipelines import on_policy, on_policy_config
from pldpo_core.config import add_override_arguments, override_args

HELP = on_policy.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(CONFIGS / "experiments" / "on_policy.yaml"),
                        help="iteration YAML (default: configs/experiments/on_policy.yaml)")
    parser.add_argument("--out", default="runs/on-policy", help="output folder (default: runs/on-policy)")
    parser.add_argument("--quick", action="store_true", help="reduced sizes: seconds on CPU (the test suite's)")
    add_override_arguments(parser, "iteration settings, e.g. rounds.count=2 rounds.reference=base collect.temperature=0.7")


def run(args: argparse.Namespace) -> int:
    quick = on_policy_config.QUICK if args.quick else []
    on_policy.run_iterate(args.out, args.config, quick + override_args(args, "pldpo iterate"))
    return 0
