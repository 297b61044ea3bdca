"""The training loop: outputs, stages, loss types, the reference cache, resume after SIGKILL, non-finite stop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from pldpo.training.config import load_train_config
from pldpo.training.trainer import (
    NonFiniteLossError,
    latest_checkpoint,
    length_grouped,
    lr_factor,
    repeat_stop_samples,
    rerender_rows,
    train,
)
from pldpo_core.config import ConfigError

REPO = Path(__file__).resolve().parents[3]
TINY_CONFIG = REPO / "configs" / "train" / "tiny_cpu.yaml"


def overrides(model_dir, data_dir, out, *extra):
    return [f"model.name_or_path={model_dir}", f"data.path={data_dir}", f"train.output_dir={out}",
            "data.eval_fraction=0.25", "train.per_device_batch_size=4", "train.log_every=2",
            "train.eval_every=0", "train.save_every=0", "eval.batch_size=16", *extra]


def test_every_train_config_loads():
    for path in sorted((REPO / "configs" / "train").glob("*.yaml")):
        cfg = load_train_config(path)
        assert cfg.lora.r == 32 and cfg.lora.alpha == 32 and len(cfg.lora.target_modules) == 7, path


def test_paper_config_mirrors_the_paper_defaults():
    cfg = load_train_config(REPO / "configs" / "train" / "pldpo_nll_llama7b.yaml")
    t = cfg.train
    assert (cfg.lora.dropout, t.optimizer, t.lr, t.per_device_batch_size, t.gradient_accumulation_steps,
            t.epochs, t.warmup_ratio, t.bf16, t.gradient_checkpointing, cfg.loss.nll_weight) == (
        0.05, "adamw_8bit", 1e-5, 4, 8, 3.0, 0.03, True, True, 0.1)
    assert cfg.loss.beta_by_scene == {"turn": 0.35, "normal": 0.12, "braking": 0.25, "speed_adjust": 0.20,
                                      "junction": 0.18, "pedestrian": 0.35, "red_light": 0.35}


def test_lr_schedule_by_hand():
    """10 steps, 2 warm-up: factors 1/3, 2/3, then cosine from 1 at step 2 down to 0 at step 10."""
    assert [round(lr_factor(s, 10, 2), 4) for s in (0, 1, 2, 6, 10)] == [0.3333, 0.6667, 1.0, 0.5, 0.0]


def test_length_grouped_by_hand():
    """perm [0, 1, 2, 3], lengths [5, 9, 1, 7], batch 2, one window: sorted [1, 3, 0, 2]."""
    out = length_grouped(torch.tensor([0, 1, 2, 3]), [5, 9, 1, 7], 2, torch.Generator().manual_seed(0), window=2)
    blocks = sorted([out[:2].tolist(), out[2:].tolist()])
    assert blocks == [[0, 2], [1, 3]]


def test_length_grouped_is_a_seeded_permutation_of_similar_lengths():
    g = torch.Generator().manual_seed(1)
    lengths = torch.randint(40, 240, (1000,), generator=g).tolist()
    perm = torch.randperm(1000, generator=g)
    a = length_grouped(perm, lengths, 16, torch.Generator().manual_seed(7))
    b = length_grouped(perm, lengths, 16, torch.Generator().manual_seed(7))
    assert torch.equal(a, b) and sorted(a.tolist()) == list(range(1000))
    last_window = sorted(perm.tolist()[512:], key=lambda i: -lengths[i])  # windows of 32 x 16 = 512
    assert a[992:].tolist() == last_window[-8:]  # the incomplete tail: the last window's shortest, last
    spread = [max(lengths[i] for i in blk) - min(lengths[i] for i in blk) for blk in a[:992].view(-1, 16).tolist()]
    random_spread = [max(lengths[i] for i in blk) - min(lengths[i] for i in blk) for blk in perm[:992].view(-1, 16).tolist()]
    assert sum(spread) < 0.2 * sum(random_spread)  # padding within a micro-batch mostly gone


def test_rerender_rows_share_keeps_a_fixed_fraction_of_one_condition(monkeypatch):
    """template share 0.25 of 2,000 rows: about 500 template copies (binomial sd ≈ 19), every flat copy,
    the same rows whatever the order, and no row twice."""
    import pldpo.training.trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "rerender_prompts", lambda scenes, c, ids: [f"{c}:{i}" for i in ids])
    rows = [{"id": f"r{i:04d}", "scene": "{}", "prompt": "stored"} for i in range(2000)]
    out, idx = rerender_rows(rows, list(range(2000)), ["template", "flat"], "src", {"template": 0.25})
    copies = [out[i] for i in idx]
    n_template = sum(r["id"].endswith("/template") for r in copies)
    assert 440 <= n_template <= 560 and sum(r["id"].endswith("/flat") for r in copies) == 2000
    assert all(r["prompt"] == f"{r['id'].split('/')[1]}:{r['id'].split('/')[0]}" for r in copies)
    back, back_idx = rerender_rows(rows[::-1], list(range(2000)), ["template", "flat"], "src", {"template": 0.25})
    assert {back[i]["id"] for i in back_idx} == {r["id"] for r in copies}
    assert len({r["id"] for r in copies}) == len(copies)
    with pytest.raises(ConfigError, match="prompt_condition_share"):
        load_train_config(TINY_CONFIG, ["data.prompt_conditions=[csn]", "data.prompt_condition_share={flat: 0.5}"])


def test_stop_repeat_copies_only_the_rows_whose_expert_stops_while_moving():
    """Three rows: a stop at 5 m/s (target 0.2 m/s), a standstill (ego 0.3 m/s, target 0: not scored as a stop)
    and a go (target 6 m/s). stop_repeat 3 → the stop sample three times, the others once; a row without
    numbers is named."""
    from types import SimpleNamespace

    def row(i, ego, target):
        return {"id": i, "scene": json.dumps({"ego": {"speed": ego}}), "chosen_action": [0.0] * 10 + [target]}

    rows = [row("stop", 5.0, 0.2), row("standstill", 0.3, 0.0), row("go", 5.0, 6.0)]
    samples = [SimpleNamespace(id=r["id"]) for r in rows]
    out = repeat_stop_samples(samples, rows, 3)
    assert [s.id for s in out] == ["stop", "standstill", "go", "stop", "stop"]
    assert repeat_stop_samples(samples, rows, 1) == samples
    with pytest.raises(ValueError, match="'bad'.*chosen_action"):
        repeat_stop_samples(samples, [{"id": "bad", "scene": "{}", "chosen_action": []}], 2)
    with pytest.raises(ConfigError, match="stop_repeat must be > 0"):
        load_train_config(TINY_CONFIG, ["data.stop_repeat=0"])


def test_stop_repeat_adds_the_stop_samples_of_the_training_split(tiny_model_dir, pref_rows, tmp_path):
    """The trainer wiring: with stop_repeat 3 the training split has 2 more copies of each of its stop rows."""
    import datasets

    from data_gen.schema.actions import expert_stops, parse_action
    from pldpo.training.data import split_train_eval

    rows = [{**r, "scene": json.dumps({"ego": {"speed": 6.0}}),
             "chosen_action": [float(x) for x in parse_action(r["chosen"], "waypoints")]} for r in pref_rows]
    data = tmp_path / "data"
    datasets.Dataset.from_list(rows).save_to_disk(str(data))
    train_idx, _ = split_train_eval(rows, 0.25)
    n_stop = sum(expert_stops(rows[i]) for i in train_idx)
    assert n_stop > 0

    def run(name, repeat):
        return train(load_train_config(TINY_CONFIG, overrides(tiny_model_dir, data, tmp_path / name, "stage=sft",
                                                              "train.max_steps=1", f"data.stop_repeat={repeat}")))

    assert run("repeat3", 3)["train_samples"] - run("once", 1)["train_samples"] == 2 * n_stop


def test_sft_then_cli_outputs(tiny_model_dir, pref_dataset, tmp_path):
    from peft import PeftModel
    from transformers import AutoModelForCausalLM

    from pldpo.cli import main

    out = tmp_path / "sft"
    args = ["train", "--config", str(TINY_CONFIG), "stage=sft", "train.max_steps=6",
            *overrides(tiny_model_dir, pref_dataset, out)]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps"] == 6 and summary["samples_seen"] == 24
    assert summary["stage"] == "sft" and "merged" in summary  # merge_adapter null -> yes for sft
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "train/loss" in r]
    assert [r["step"] for r in train_rows] == [2, 4, 6]
    for key in ("train/nll_loss", "train/lr", "train/grad_norm", "train/tokens_per_s", "train/samples_per_s"):
        assert key in train_rows[-1]
    ev = rows[-1]
    for key in ("eval/loss", "eval/top1_acc", "eval/full_order_acc", "eval/kendall_tau", "eval/margin"):
        assert key in ev
    assert any(k.startswith("eval/pedestrian/") for k in ev)
    assert load_train_config(out / "config.yaml").stage == "sft"
    base = AutoModelForCausalLM.from_pretrained(str(tiny_model_dir))
    PeftModel.from_pretrained(base, str(out / "adapter"))  # stock loader
    assert (out / "merged" / "config.json").exists() and (out / "merged" / "tokenizer.json").exists()


def test_eval_max_samples_caps_the_held_out_rows_scored(tiny_model_dir, pref_dataset, tmp_path):
    def run(name, *extra):
        return train(load_train_config(TINY_CONFIG, overrides(tiny_model_dir, pref_dataset, tmp_path / name,
                                                              "stage=sft", "train.max_steps=2", *extra)))

    every, capped = run("all"), run("capped", "eval.max_samples=3")
    assert every["eval_samples"] > 3 and capped["eval_samples"] == 3
    assert capped["train_samples"] == every["train_samples"]


def test_pldpo_pairs_naive_with_reference_cache(tiny_model_dir, pref_dataset, tmp_path):
    def run(out, *extra):
        cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, pref_dataset, out, "train.max_steps=4",
                                                       "train.precompute_ref=true", "train.packed=false",
                                                       "loss.type=dpo_pairs",
                                                       f"train.ref_cache_dir={tmp_path / 'cache'}", *extra))
        return train(cfg)

    first = run(tmp_path / "a")
    assert first["ref_cache"]["reused"] is False and Path(first["ref_cache"]["path"]).exists()
    assert first["loss_type"] == "dpo_pairs" and "train/pl_loss" in first["final_train"]
    assert first["final_train"]["train/top1_acc"] >= 0
    again = run(tmp_path / "b")
    assert again["ref_cache"]["reused"] is True
    stale = run(tmp_path / "c", "data.max_length=200", "data.protect_prompt_tokens=4")  # other budget
    assert stale["ref_cache"]["reused"] is False and stale["prompt_truncated"] > 0


def test_bad_row_stops_before_training(tiny_model_dir, pref_rows, tmp_path):
    import datasets

    rows = [dict(r) for r in pref_rows[:40]]
    rows[13]["rejected"] = [rows[13]["chosen"]]
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "bad"))
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, tmp_path / "bad", tmp_path / "o"))
    with pytest.raises(ValueError, match=r"row 13 \(id 'fixture-0013'\): field 'rejected\[0\]' duplicates"):
        train(cfg)
    assert not (tmp_path / "o" / "checkpoints").exists()
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, tmp_path / "bad", tmp_path / "o",
                                                   "data.on_bad_row=skip", "train.max_steps=2"))
    summary = train(cfg)
    assert sum(summary["skipped"]["train"].values()) + sum(summary["skipped"]["eval"].values()) == 1


def test_non_finite_loss_stops_and_keeps_last_checkpoint(tiny_model_dir, pref_dataset, tmp_path, monkeypatch):
    import pldpo.training.trainer as trainer_mod

    calls = {"n": 0}
    real = trainer_mod.forward_logps

    def poisoned(model, batch):
        out = real(model, batch)
        if torch.is_grad_enabled():  # policy forwards only
            calls["n"] += 1
            if calls["n"] == 3:  # third optimiser step (accumulation 1)
                out.logps = out.logps * float("nan")
        return out

    monkeypatch.setattr(trainer_mod, "forward_logps", poisoned)
    out = tmp_path / "nan"
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, pref_dataset, out, "train.max_steps=6",
                                                   "train.save_every=1", "train.save_total_limit=5"))
    with pytest.raises(NonFiniteLossError, match="step 3"):
        train(cfg)
    assert latest_checkpoint(out).name == "step-000002"
    assert json.loads((out / "summary.json").read_text())["status"].startswith("stopped")
    weights = load_file(str(latest_checkpoint(out) / "model.safetensors"))
    assert weights and all(torch.isfinite(w).all() for w in weights.values())
    assert not (out / "adapter").exists()


KILL_SCRIPT = """
import os, signal, sys
from pldpo_core.config import ConfigError
from pldpo.training.config import load_train_config
from pldpo.training import trainer as T
kill_at, resume, args = int(sys.argv[1]), sys.argv[2] == "1", sys.argv[3:]
orig = T.Trainer._loss
count = {"n": 0}
def _loss(self, samples, batch):
    count["n"] += 1
    if self.step == kill_at and count["n"] % 2 == 0:  # mid-step: second micro-batch of step kill_at + 1
        os.kill(os.getpid(), signal.SIGKILL)
    return orig(self, samples, batch)
T.Trainer._loss = _loss
T.train(load_train_config(args[0], args[1:]), resume=resume)
"""


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_same_adapter(tiny_model_dir, pref_dataset, tmp_path):
    """Kill mid step 8 (checkpoint at 5), resume, compare with an uninterrupted run (8-bit AdamW, dropout on)."""
    common = ["train.max_steps=10", "train.save_every=5", "train.gradient_accumulation_steps=2",
              "train.per_device_batch_size=2", "lora.dropout=0.1", "train.eval_every=5"]
    script = tmp_path / "kill.py"
    script.write_text(KILL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def launch(out, kill_at, resume):
        args = [sys.executable, str(script), str(kill_at), "1" if resume else "0", str(TINY_CONFIG),
                *overrides(tiny_model_dir, pref_dataset, out, *common)]
        return subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)

    killed = launch(tmp_path / "killed", 7, False)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert latest_checkpoint(tmp_path / "killed").name == "step-000005"
    assert not (tmp_path / "killed" / "adapter").exists()
    resumed = launch(tmp_path / "killed", 0, True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads((tmp_path / "killed" / "summary.json").read_text())["resumed_from"].endswith("step-000005")

    straight = launch(tmp_path / "straight", -1, False)
    assert straight.returncode == 0, straight.stderr[-3000:]
    a = load_file(str(tmp_path / "killed" / "adapter" / "adapter_model.safetensors"))
    b = load_file(str(tmp_path / "straight" / "adapter" / "adapter_model.safetensors"))
    assert set(a) == set(b) and len(a) == 28
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the metrics log of the resumed run has each step once
    steps = [json.loads(line)["step"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()
             if "train/loss" in line]
    assert steps == sorted(set(steps)) and steps[-1] == 10


def test_accelerate_configs_parse():
    from accelerate.commands.config.config_args import load_config_from_file

    expected = {"single_gpu": "NO", "multi_gpu": "MULTI_GPU", "cpu_ddp": "MULTI_GPU",
                "deepspeed_zero2": "DEEPSPEED", "deepspeed_zero3": "DEEPSPEED", "fsdp": "FSDP"}
    found = {p.stem: p for p in (REPO / "configs" / "accelerate").glob("*.yaml")}
    assert set(found) == set(expected)
    for name, kind in expected.items():
        cfg = load_config_from_file(str(found[name]))
        assert str(cfg.distributed_type).endswith(kind), (name, cfg.distributed_type)
    assert load_config_from_file(str(found["deepspeed_zero3"])).deepspeed_config["zero_stage"] == 3
    assert load_config_from_file(str(found["cpu_ddp"])).num_processes == 2


def test_action_check_needs_its_callback(tmp_path):
    """eval.action_check_samples > 0 without the check passed in is refused before anything is loaded."""
    from pldpo.training.config import load_train_config
    from pldpo.training.trainer import Trainer

    cfg = load_train_config(str(REPO / "configs" / "train" / "tiny_cpu.yaml"),
                            [f"train.output_dir={tmp_path / 'run'}", "eval.action_check_samples=4"])
    with pytest.raises(ValueError, match="action_check=pldpo.evaluation.action_check.check_actions"):
        Trainer(cfg)
    assert not (tmp_path / "run").exists()
