"""LoRA training of a driving LM: SFT, then listwise PL-DPO + λ·NLL (configs in configs/train/).

On CPU in minutes with the embedded tiny model (after `pldpo generate` and `pldpo build-tiny-model`):

    pldpo train --config configs/train/sft_tiny_cpu.yaml model.name_or_path=runs/tiny \\
        data.path=runs/data train.output_dir=runs/sft
    pldpo train --config configs/train/tiny_cpu.yaml model.name_or_path=runs/sft/merged \\
        data.path=runs/data train.output_dir=runs/pldpo

Overrides are dotted `key.sub=value` pairs over the YAML (`stage=sft`, `loss.type=dpo_pairs`,
`train.max_steps=50`, `lora.target_modules=[q_proj,v_proj]`). `--resume` continues from the newest
checkpoint in train.output_dir; a folder that already holds a run is refused without `--resume` or
`--overwrite` (which deletes only a folder pldpo made). Multi-process: `accelerate launch --config_file
configs/accelerate/multi_gpu.yaml -m pldpo.cli train --config ...`.
"""

from __future__ import annotations

import argparse
import os
import sys

from pldpo.training.config import load_train_config
from pldpo.training.inputs import check_model_dir
from pldpo_core.config import add_override_arguments, override_args

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="training YAML (configs/train/*.yaml); defaults = paper settings")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in train.output_dir from its newest checkpoint (same config; "
                             "only the run length, logging and saving may change)")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the run in train.output_dir first and start over (only a folder pldpo made)")
    add_override_arguments(parser)


def run(args: argparse.Namespace) -> int:

    cfg = load_train_config(args.config, override_args(args, "pldpo train"))

    # one line naming the field for a missing model or tokenizer, before accelerate and the data load
    if cfg.model.tokenizer:
        check_model_dir(cfg.model.name_or_path, "model.name_or_path")
        check_model_dir(cfg.model.tokenizer, "model.tokenizer", need_tokenizer=True)
    else:
        check_model_dir(cfg.model.name_or_path, "model.name_or_path", need_tokenizer=True)
    from pldpo.evaluation.action_check import check_actions  # start-up time: torch only once a run starts
    from pldpo.training.trainer import NonFiniteLossError, train  # start-up time, as above

    try:
        summary = train(cfg, resume=args.resume, overwrite=args.overwrite, action_check=check_actions)
    except NonFiniteLossError as exc:
        print(f"pldpo train: {exc}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) != 0:  # multi-process: the main process reports
        return 0
    ev = summary.get("final_eval") or {}
    shown = ", ".join(f"{k}={ev[k]:.3f}" for k in ("eval/loss", "eval/top1_acc", "eval/kendall_tau") if k in ev)
    print(f"{cfg.stage}: {summary['steps']} steps, {summary['samples_seen']} samples, "
          f"{summary['wall_time_s']:.1f} s; {shown}; {'model' if 'model' in summary else 'adapter'} -> {summary.get('model', summary.get('adapter'))}")
    skipped = {k: v for k, v in summary["skipped"].items() if v}
    if skipped:
        print(f"skipped rows: {skipped}")
    return 0
