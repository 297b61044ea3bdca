"""Generate a ranked Plackett-Luce preference dataset in the built-in simulator.

Each sample: a driving scene (JSON + prompt text), the expert's action and K rejected
actions ranked by the severity of their rolled-out risk.  Runs on CPU; a small dataset in
well under a minute:

    pldpo generate --config configs/data/town01.yaml --num-samples 2000 --seed 0 --out runs/data

Paper size (51,124 samples, 67 routes): drop --num-samples.  Shards: ``--shard 0/4`` … ``3/4``
into separate directories give disjoint parts whose union is the single run.  A killed run
resumes from its finished batches when rerun with the same arguments.  Extra ``key=value``
arguments override config fields (e.g. ``candidates.draws_per_round=9 town=town03``).
"""

from __future__ import annotations

import argparse

from data_gen.generation.generate import format_summary, generate_dataset, parse_shard
from data_gen.generation.generation_config import GenerateConfig
from pldpo_core.config import add_override_arguments, load_config, override_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="YAML generation config (default: the paper defaults)")
    parser.add_argument("--num-samples", type=int, default=None, help="override num_samples")
    parser.add_argument("--seed", type=int, default=None, help="override seed")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--shard", default="0/1", help="i/N: generate only shard i of N (default 0/1, all)")
    parser.add_argument("--format", default="", help="extra exports, comma separated: parquet,jsonl,pairwise")
    parser.add_argument("--workers", type=int, default=None, help="override workers (processes)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory made by pldpo "
                        "(never a folder it did not create, nor one holding the config)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_override_arguments(parser, "config overrides as KEY=VALUE pairs, e.g. sim.horizon_s=4 scene_mix.turn=0.5")


def run(args: argparse.Namespace) -> int:
    overrides = override_args(args, "pldpo generate")
    for flag, key in ((args.num_samples, "num_samples"), (args.seed, "seed"), (args.workers, "workers")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    cfg = load_config(GenerateConfig, args.config, overrides)
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    summary = generate_dataset(cfg, args.out, shard=parse_shard(args.shard), formats=formats,
                               overwrite=args.overwrite, progress=not args.no_progress,
                               inputs=(args.config,) if args.config else ())
    print(format_summary(summary))
    print(f"dataset: {args.out} (datasets.load_from_disk)")
    return 0
