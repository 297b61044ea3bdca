"""End to end on the tiny model: build it with the CLI, train PL-DPO a few hundred steps, held-out top-1 rises."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from pldpo.commands import build_tiny_model
from pldpo.training.config import load_train_config
from pldpo.training.trainer import train

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_pldpo_on_tiny_model_beats_chance(pref_dataset, tiny_spec, tmp_path):
    parser = argparse.ArgumentParser()
    build_tiny_model.add_arguments(parser)
    args = parser.parse_args(["--data", str(pref_dataset), "--out", str(tmp_path / "tiny"),
                              "--vocab-size", str(tiny_spec.vocab_size), "--hidden-size", str(tiny_spec.hidden_size),
                              "--num-layers", str(tiny_spec.num_layers), "--intermediate-size",
                              str(tiny_spec.intermediate_size)])
    assert build_tiny_model.run(args) == 0
    meta = json.loads((tmp_path / "tiny" / "tiny_model.json").read_text())
    assert meta["parameters"] < 5_000_000

    out = tmp_path / "pldpo"
    cfg = load_train_config(REPO / "configs" / "train" / "tiny_cpu.yaml", [
        f"model.name_or_path={tmp_path / 'tiny'}", f"data.path={pref_dataset}", f"train.output_dir={out}",
        "data.eval_fraction=0.25", "train.per_device_batch_size=4", "train.max_steps=200",
        "train.eval_every=100", "train.save_every=0", "train.log_every=20"])
    summary = train(cfg)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["train/loss"] for r in rows if "train/loss" in r]
    final = summary["final_eval"]
    # chance top-1 = mean over held-out samples of 1/M (M = 3 or 4 here); all-zero rewards give 0
    n3, n4 = (sum(final.get(f"eval/{s}/n", 0) for s in scenes) for scenes in
              (("normal", "turn"), ("braking", "pedestrian", "red_light")))
    chance = (n3 / 3 + n4 / 4) / (n3 + n4)
    assert n3 + n4 == final["eval/n"] >= 15
    assert final["eval/top1_acc"] >= max(0.6, chance + 0.3), (final, chance)
    assert final["eval/kendall_tau"] > 0.3
    assert losses[-1] < 0.7 * losses[0], losses
    assert summary["steps"] == 200 and summary["status"] == "completed"
