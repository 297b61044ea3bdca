"""What the pretraining benchmarks share: the ``pldpo train`` command of a short run of the tiny model's
pretraining (configs/train/pretrain_tiny_cpu.yaml, no evaluation, no checkpoints), and the samples/s it logged.

Imported by ``bench_group_by_length.py`` and ``bench_cpu_precision.py`` (run as ``python benchmarks/NAME.py``,
so this folder is on ``sys.path``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def pretrain_parser(description: str, out: str, steps: int) -> argparse.ArgumentParser:
    """The arguments every pretraining benchmark takes: the tiny model, its data, the output folder (default
    ``out``), steps per run (default ``steps``) and the batch size; a benchmark adds its own."""
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="tiny model directory (pldpo build-tiny-model output)")
    p.add_argument("--data", required=True, help="training dataset (pldpo generate output)")
    p.add_argument("--out", default=out)
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch-size", type=int, default=16)
    return p


def pretrain_command(model: str, data: str, run: Path, steps: int, batch_size: int, *overrides: str) -> list[str]:
    """argv of ``pldpo train`` for ``steps`` pretraining steps of ``batch_size`` into ``run`` (overwritten),
    with evaluation, checkpoints and the generated-action check off, then ``overrides`` (``KEY=VALUE``)."""
    return [sys.executable, "-m", "pldpo.cli", "train", "--config",
            str(REPO / "configs" / "train" / "pretrain_tiny_cpu.yaml"), "--overwrite",
            f"model.name_or_path={model}", f"data.path={data}", f"train.output_dir={run}",
            f"train.max_steps={steps}", f"train.per_device_batch_size={batch_size}",
            "train.eval_every=0", "train.save_every=0", "eval.action_check_samples=0", *overrides]


def logged_samples_per_s(run: Path, skip_first: bool = False) -> float:
    """Median of the ``train/samples_per_s`` windows in ``run/metrics.jsonl``; ``skip_first`` leaves the first
    window (with the warm-up) out and then needs at least two."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rates = [r["train/samples_per_s"] for r in rows if "train/samples_per_s" in r]
    if skip_first:
        if len(rates) < 2:
            raise SystemExit(f"{run}/metrics.jsonl has {len(rates)} throughput windows: raise --steps")
        rates = rates[1:]
    return statistics.median(rates)
