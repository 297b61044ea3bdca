"""``pldpo collect``: on-policy preference data (the flags of ``generate`` plus ``--policy``). The step:
:mod:`pldpo.collection.collect` (its docstring is this command's help)."""

from __future__ import annotations

import argparse

import torch

from data_gen.generation.generation_config import GenerateConfig
from pldpo.collection import collect
from pldpo.collection.config import CollectConfig
from pldpo_core.config import add_override_arguments, load_config, override_args

HELP = collect.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, help="the policy: a model folder, or a training run folder "
                        "(adapter/ and the config.yaml naming its base; or a pretrain run's model/)")
    parser.add_argument("--config", default=None, help="YAML generation config (default: the paper defaults)")
    parser.add_argument("--num-samples", type=int, default=None, help="override num_samples")
    parser.add_argument("--seed", type=int, default=None, help="override seed")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--policy-samples", type=int, default=None, help="override collect.policy_samples")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory made by pldpo "
                        "(never a folder it did not create, nor one holding the config)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own; on shared "
                        "cores 1 is often fastest)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_override_arguments(parser, "overrides as KEY=VALUE pairs: generation config fields (e.g. batch_size=64) "
                           "and collect.* settings (e.g. collect.chosen=lowest_risk collect.temperature=0.7)")


def run(args: argparse.Namespace) -> int:
    overrides = override_args(args, "pldpo collect")
    gen = [o for o in overrides if not o.startswith("collect.")]
    own = [o.removeprefix("collect.") for o in overrides if o.startswith("collect.")]
    for flag, key in ((args.num_samples, "num_samples"), (args.seed, "seed")):
        if flag is not None:
            gen.append(f"{key}={flag}")
    if args.policy_samples is not None:
        own.append(f"policy_samples={args.policy_samples}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    cfg = load_config(GenerateConfig, args.config, gen)
    ccfg = load_config(CollectConfig, None, own)
    summary = collect.collect_dataset(cfg, ccfg, args.policy, args.out, overwrite=args.overwrite,
                                      progress=not args.no_progress, inputs=(args.config, args.policy))
    print(collect.format_summary(summary))
    print(f"dataset: {args.out} (datasets.load_from_disk; pldpo train takes it as data.path)")
    return 0
