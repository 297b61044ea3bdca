"""The pretraining stage gives a base policy that drives from its text: it beats a prompt-blind baseline.

A tiny Llama (number-aware tokenizer) pretrained full-parameter on prompt + chosen action of a
small generated town01 dataset, then checked on fresh scenes of another seed with greedy
decoding (``pldpo.evaluation.action_check``) against "straight ahead at the median expert speed".
"""

from __future__ import annotations

from pathlib import Path

import pytest

from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo.evaluation.action_check import check_actions, compare_policies
from pldpo.policy import load_policy
from pldpo.training.config import load_train_config
from pldpo.training.tiny_model import TinyModelSpec, build_tiny_model
from pldpo.training.trainer import train
from pldpo_core.config import load_config

REPO = Path(__file__).resolve().parents[3]


def _dataset(out: Path, n: int, seed: int) -> Path:
    cfg = load_config(GenerateConfig, REPO / "configs" / "data" / "town01.yaml",
                      [f"num_samples={n}", f"seed={seed}", "batch_size=128", "prompt_condition=csn", "workers=1"])
    generate_dataset(cfg, out, progress=False)
    return out


@pytest.mark.slow
def test_pretrained_tiny_model_beats_the_prompt_blind_baseline(tmp_path):
    data = _dataset(tmp_path / "data", 600, seed=0)
    test = _dataset(tmp_path / "test", 200, seed=1000)
    tiny = build_tiny_model(data, tmp_path / "tiny", TinyModelSpec(vocab_size=512, hidden_size=64, num_layers=2,
                                                                   num_heads=4, intermediate_size=192))
    out = tmp_path / "pretrain"
    cfg = load_train_config(str(REPO / "configs" / "train" / "pretrain_tiny_cpu.yaml"), [
        f"model.name_or_path={tiny}", f"data.path={data}", f"train.output_dir={out}", "data.prompt_conditions=[csn]",
        "data.prompt_condition_share={}",
        "train.max_steps=350", "train.per_device_batch_size=16", "train.lr=3e-3", "train.eval_every=0",
        "train.save_every=0", "train.log_every=50", "eval.action_check_samples=16", "eval.conditions=[csn]"])
    summary = train(cfg, action_check=check_actions)
    assert summary["status"] == "completed" and (out / "model" / "config.json").exists()
    assert "eval/action/csn/parse_rate" in summary["final_eval"]

    model, tok = load_policy(str(out / "model"))
    result = compare_policies(model, tok, test, conditions=["csn"], max_rows=200)
    policy, blind = result["policies"]["base"]["csn"]["all"], result["policies"]["constant"]["any"]["all"]
    assert policy["parse_rate"] >= 0.95, policy
    assert policy["turn_n"] >= 15 and blind["turn_acc"] == 0.0
    assert policy["turn_acc"] >= 0.4, policy
    assert policy["ade"] < blind["ade"] and policy["fde"] < blind["fde"], (policy, blind)
