"""``pldpo import-lmdrive``: its options. The import: :mod:`data_gen.carla_bridge.lmdrive_import` (its docstring is this command's help)."""

from __future__ import annotations

import argparse
import json

from data_gen.carla_bridge import lmdrive_import
from data_gen.carla_bridge.lmdrive_import import LMDriveImportConfig, import_lmdrive
from data_gen.output_dir import claim_output_dir
from data_gen.schema.vocab import TEXT_CONDITIONS
from pldpo.collection.policy_source import resolve_policy
from pldpo_core.config import add_override_arguments, load_config, override_args

HELP = lmdrive_import.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="LMDrive dataset root (route folders with measurements/)")
    parser.add_argument("--out", required=True, help="output directory (HF dataset + scenes.jsonl + summary.json)")
    parser.add_argument("--config", default=None, help="YAML with LMDriveImportConfig fields")
    parser.add_argument("--condition", choices=TEXT_CONDITIONS, default=None,
                        help="prompt condition (default from config: csn)")
    parser.add_argument("--frame-stride", type=int, default=None, help="keep every N-th frame (default 10)")
    parser.add_argument("--max-routes", type=int, default=None, help="import at most N routes")
    parser.add_argument("--scenes-only", action="store_true", help="write scenes.jsonl only, no preference samples")
    parser.add_argument("--policy", default=None, metavar="MODEL_OR_RUN",
                        help="a model folder or training run folder (as pldpo collect --policy) whose own samples "
                             "join each frame's candidates; settings policy.KEY=VALUE (temperature, top_p, ...)")
    parser.add_argument("--policy-samples", type=int, default=None,
                        help="policy samples per kept frame (default from config: policy.samples = 4)")
    add_override_arguments(parser, "config overrides as KEY=VALUE pairs after the options, e.g. seed=3 horizon_s=4")


def run(args: argparse.Namespace) -> int:

    overrides = override_args(args, "pldpo import-lmdrive")
    for flag, name in (("condition", "condition"), ("frame_stride", "frame_stride"), ("max_routes", "max_routes"),
                       ("policy_samples", "policy.samples")):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"{name}={value}")
    cfg = load_config(LMDriveImportConfig, args.config, overrides)
    source = None
    if args.policy is not None:
        if args.scenes_only:
            raise ValueError("--policy adds candidates to preference samples: not with --scenes-only")
        source = resolve_policy(args.policy)  # a ValueError naming the folder before anything is loaded
    with claim_output_dir(args.out, "dataset", inputs=[args.root, args.config, args.policy]):
        policy = None
        if source is not None:
            from pldpo.collection.collect import LMPolicy  # torch: only with a policy

            policy = LMPolicy(source, cfg.policy)  # samples as pldpo collect's (cfg.policy: temperature, top_p, ...)
        summary = import_lmdrive(args.root, args.out, cfg, scenes_only=args.scenes_only, policy=policy)
    print(json.dumps(summary, indent=2))
    return 0
