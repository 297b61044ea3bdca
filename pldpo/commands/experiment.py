"""``pldpo experiment``: its options. The experiment and its stages: :mod:`pldpo.pipelines.experiment` (its docstring is this command's help)."""

from __future__ import annotations

import argparse

from pldpo import CONFIGS
from pldpo.pipelines import experiment, experiment_config
from pldpo_core.config import add_override_arguments, override_args

HELP = experiment.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(CONFIGS / "experiments" / "miniature.yaml"),
                        help="experiment YAML (default: configs/experiments/miniature.yaml)")
    parser.add_argument("--out", default="runs/experiment", help="output folder (default: runs/experiment)")
    parser.add_argument("--quick", action="store_true", help="reduced sizes: seconds on CPU (the test suite's)")
    add_override_arguments(parser, "experiment settings, e.g. objectives.max_steps=300 closed_loop.repetitions=3")


def run(args: argparse.Namespace) -> int:
    experiment.run_experiment(args.out, args.config, (experiment_config.QUICK if args.quick else []) + override_args(args, "pldpo experiment"))
    return 0
