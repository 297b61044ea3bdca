"""``pldpo demo``: its options. The pipeline and its stages: :mod:`pldpo.pipelines.demo` (its docstring is this command's help)."""

from __future__ import annotations

import argparse

from pldpo.pipelines import demo
from pldpo_core.config import add_override_arguments, override_args

HELP = demo.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    parser.add_argument("--quick", action="store_true", help="reduced sizes: a couple of minutes on CPU")
    add_override_arguments(parser, "demo settings, e.g. pretrain.max_steps=400 closed_loop.repetitions=3")


def run(args: argparse.Namespace) -> int:
    demo.run_demo(args.out, (demo.QUICK if args.quick else []) + override_args(args, "pldpo demo"))
    return 0
