"""Reliability of `pldpo train` (issue #14): one run per folder, resume only the same run, atomic final
artefacts, no pickles on resume, exact counters after resume."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest

from pldpo.cli import main
from pldpo.training.config import load_train_config
from pldpo.training.run_dir import RunDirError, config_differences
from pldpo.training.trainer import Trainer, latest_checkpoint, train

REPO = Path(__file__).resolve().parents[3]
TINY_CONFIG = REPO / "configs" / "train" / "tiny_cpu.yaml"


def overrides(model_dir, data_dir, out, *extra):
    return [f"model.name_or_path={model_dir}", f"data.path={data_dir}", f"train.output_dir={out}",
            "data.eval_fraction=0.25", "train.per_device_batch_size=4", "train.log_every=2",
            "train.eval_every=0", "train.save_every=0", "eval.batch_size=16", "train.optimizer=adamw", *extra]


def cfg_of(model_dir, data_dir, out, *extra):
    return load_train_config(TINY_CONFIG, overrides(model_dir, data_dir, out, *extra))


class Killed(Exception):
    """Stands in for a SIGKILL in the middle of a run."""


# --------------------------------------------------------------------------------------------- #
# items 2 and 3: a run folder is continued only with --resume and the same config
# --------------------------------------------------------------------------------------------- #
def test_a_folder_holding_a_run_needs_resume_or_overwrite(tiny_model_dir, pref_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--config", str(TINY_CONFIG), *overrides(tiny_model_dir, pref_dataset, out)]
    assert main([*args, "train.max_steps=4"]) == 0
    adapter = (out / "adapter" / "adapter_model.safetensors").read_bytes()
    capsys.readouterr()
    assert main([*args, "train.max_steps=2"]) == 2
    err = capsys.readouterr().err
    assert "already holds a finished run" in err and "--resume" in err and err.count("\n") == 1
    assert (out / "adapter" / "adapter_model.safetensors").read_bytes() == adapter
    # a shorter run cannot "resume" from a checkpoint past its end
    assert main([*args, "train.max_steps=2", "--resume"]) == 2
    assert "past this run's 2 steps" in capsys.readouterr().err
    # --overwrite starts over in a folder pldpo made
    assert main([*args, "train.max_steps=2", "--overwrite"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 2 and summary["resumed_from"] is None
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step-000002"]


def test_overwrite_never_deletes_someone_elses_folder(tiny_model_dir, pref_dataset, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match="refusing to delete"):
        train(cfg_of(tiny_model_dir, pref_dataset, mine, "train.max_steps=1"), overwrite=True)
    with pytest.raises(ValueError, match="not empty and was not created by pldpo"):
        train(cfg_of(tiny_model_dir, pref_dataset, mine, "train.max_steps=1"))
    assert (mine / "notes.txt").read_text() == "keep"
    # nor a folder holding the run's own data
    with pytest.raises(ValueError, match="contains or lies inside the input"):
        train(cfg_of(tiny_model_dir, pref_dataset, pref_dataset.parent, "train.max_steps=1"), overwrite=True)
    assert (pref_dataset / "state.json").exists()


def test_resume_refuses_another_config_and_keeps_the_saved_one(tiny_model_dir, pref_dataset, tmp_path):
    out = tmp_path / "run"
    train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=2"))
    with pytest.raises(RunDirError, match=r"data\.path: saved .*, now .*elsewhere"):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4", f"data.path={tmp_path}/elsewhere"),
              resume=True)
    with pytest.raises(RunDirError, match=r"lora\.r: saved 32, now 16.*loss\.beta_by_scene\.turn"):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4", "lora.r=16",
                     "loss.beta_by_scene.turn=0.4"), resume=True)
    assert load_train_config(out / "config.yaml").lora.r == 32  # not overwritten by the refused run
    summary = train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4", "train.log_every=1"), resume=True)
    assert summary["steps"] == 4 and summary["resumed_from"].endswith("step-000002")


def test_config_differences_by_hand():
    saved = {"train": {"max_steps": 4, "lr": 1e-3}, "loss": {"beta_by_scene": {"turn": 0.35}}}
    now = {"train": {"max_steps": 9, "lr": 2e-3}, "loss": {"beta_by_scene": {"turn": 0.35, "x": 1.0}}}
    assert config_differences(saved, now) == ["loss.beta_by_scene.x: saved '<absent>', now 1.0",
                                              "train.lr: saved 0.001, now 0.002"]


# --------------------------------------------------------------------------------------------- #
# item 4: the final adapter is swapped in whole
# --------------------------------------------------------------------------------------------- #
def test_kill_while_writing_the_adapter_keeps_the_previous_one(tiny_model_dir, pref_dataset, tmp_path, monkeypatch):
    import pldpo.training.trainer as trainer_mod

    out = tmp_path / "run"
    train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=2"))
    before = (out / "adapter" / "adapter_model.safetensors").read_bytes()
    real = trainer_mod.save_config

    def dying_save_config(cfg, path):
        if Path(path).name == "pldpo_config.yaml":  # the adapter's weights are written, its config not yet
            raise Killed()
        return real(cfg, path)

    monkeypatch.setattr(trainer_mod, "save_config", dying_save_config)
    with pytest.raises(Killed):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4"), resume=True)
    assert (out / "adapter" / "adapter_model.safetensors").read_bytes() == before
    assert (out / "adapter" / "pldpo_config.yaml").exists()
    cfg = json.loads((out / "adapter" / "adapter_config.json").read_text())
    assert Path(cfg["base_model_name_or_path"]).is_absolute()  # item 12: evaluable from any folder


# --------------------------------------------------------------------------------------------- #
# item 6: no pickle is ever loaded on resume
# --------------------------------------------------------------------------------------------- #
class _Payload:
    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (Path.write_text, (self.target, "pwned"))


def test_resume_never_unpickles(tiny_model_dir, pref_dataset, tmp_path):
    out = tmp_path / "run"
    train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=2"))
    ckpt = latest_checkpoint(out)
    assert (ckpt / "scheduler.json").exists() and not list(ckpt.glob("custom_checkpoint_*.pkl"))
    pwned = tmp_path / "pwned"
    (ckpt / "custom_checkpoint_0.pkl").write_bytes(pickle.dumps(_Payload(pwned)))
    with pytest.raises(RunDirError, match="pickled objects"):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4"), resume=True)
    (ckpt / "custom_checkpoint_0.pkl").unlink()
    (ckpt / "random_states_0.pkl").write_bytes(pickle.dumps(_Payload(pwned)))
    with pytest.raises(RunDirError, match="random_states_0.pkl is not a plain state file"):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "train.max_steps=4"), resume=True)
    assert not pwned.exists()


# --------------------------------------------------------------------------------------------- #
# item 14: counters, TensorBoard and loss names after a resume
# --------------------------------------------------------------------------------------------- #
def test_counters_and_tensorboard_after_resume(tiny_model_dir, pref_dataset, tmp_path, monkeypatch):
    import torch.utils.tensorboard as tb

    common = ("train.max_steps=6", "train.save_every=3", "train.log_every=4")
    straight = train(cfg_of(tiny_model_dir, pref_dataset, tmp_path / "straight", *common))

    real_loss = Trainer._loss

    def dying_loss(self, samples, batch):
        if self.step == 4:  # after the checkpoint at step 3, before the next log (step 6)
            raise Killed()
        return real_loss(self, samples, batch)

    monkeypatch.setattr(Trainer, "_loss", dying_loss)
    with pytest.raises(Killed):
        train(cfg_of(tiny_model_dir, pref_dataset, tmp_path / "killed", *common))
    monkeypatch.setattr(Trainer, "_loss", real_loss)
    writers = []
    real_writer = tb.SummaryWriter

    def recording_writer(*args, **kwargs):
        writers.append(kwargs)
        return real_writer(*args, **kwargs)

    monkeypatch.setattr(tb, "SummaryWriter", recording_writer)
    resumed = train(cfg_of(tiny_model_dir, pref_dataset, tmp_path / "killed", *common), resume=True)
    assert resumed["resumed_from"].endswith("step-000003")
    assert (resumed["samples_seen"], resumed["tokens_seen"]) == (straight["samples_seen"], straight["tokens_seen"])
    assert straight["samples_seen"] == 6 * 4
    assert writers and writers[-1].get("purge_step") == 4



# --------------------------------------------------------------------------------------------- #
# item 7: the reference cache key covers everything that changes the numbers
# --------------------------------------------------------------------------------------------- #
def test_ref_cache_key_covers_numerics_and_every_weight(tiny_model_dir, pref_rows, tiny_tokenizer):
    import torch

    from pldpo.training.config import PAPER_BETA_BY_SCENE, DataConfig, ModelConfig
    from pldpo.training.data import prepare_samples
    from pldpo.training.model import load_base_model
    from pldpo.training.ref_cache import cache_key, model_fingerprint

    model = load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), dtype="float32"))
    fp = model_fingerprint(model)
    samples, _ = prepare_samples(pref_rows[:4], tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)
    key = {"packed": True, "attn_implementation": "sdpa", "bf16": False, "dtype": "float32"}
    base = cache_key(samples, fp, **key)
    assert cache_key(samples, fp, **{**key, "bf16": True}) != base
    assert cache_key(samples, fp, **{**key, "dtype": "bfloat16"}) != base
    assert cache_key(samples, fp, **key, device_type="cuda") != base
    # an in-place edit of one value between the points a strided sample would read
    weight = max((p for n, p in model.named_parameters()), key=lambda p: p.numel())
    with torch.no_grad():
        weight.view(-1)[1] += 0.5
    assert model_fingerprint(model) != fp


def test_trainer_keys_the_cache_on_bf16(tiny_model_dir, pref_dataset, tmp_path, monkeypatch):
    import pldpo.training.trainer as trainer_mod

    seen = []
    real = trainer_mod.cache_key

    def recording_key(*args, **kwargs):
        seen.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer_mod, "cache_key", recording_key)
    train(cfg_of(tiny_model_dir, pref_dataset, tmp_path / "run", "train.max_steps=1", "train.precompute_ref=true",
                 "train.bf16=false"))
    assert seen and seen[0]["bf16"] is False and seen[0]["dtype"] == "float32"


# --------------------------------------------------------------------------------------------- #
# item 8: truncation under a chat template cuts the user content only
# --------------------------------------------------------------------------------------------- #
def test_chat_template_truncation_keeps_header_and_footer(tiny_model_dir, pref_rows):
    from pldpo.evaluation.scoring import tokenize_candidates
    from pldpo.training.config import PAPER_BETA_BY_SCENE, DataConfig
    from pldpo.training.data import chat_frame, prepare_samples
    from pldpo.training.model import load_tokenizer

    tok = load_tokenizer(str(tiny_model_dir))
    tok.chat_template = ("{% for m in messages %}<|system|> drive safely <|user|> {{ m['content'] }} <|end|>"
                         "{% endfor %}{% if add_generation_prompt %} <|assistant|> {% endif %}")
    header, footer = chat_frame(tok)
    head_ids = tok(header, add_special_tokens=False)["input_ids"]
    foot_ids = tok(footer, add_special_tokens=False)["input_ids"]
    rows = [dict(r, prompt=" ".join([r["prompt"]] * 6)) for r in pref_rows[:10]]
    cfg = DataConfig(max_length=330, protect_prompt_tokens=4)
    samples, skipped = prepare_samples(rows, tok, cfg, PAPER_BETA_BY_SCENE, use_chat_template=True)
    assert samples and all(s.prompt_tokens_cut > 0 for s in samples), skipped.as_dict()
    for s in samples:
        assert s.packed_length <= 330
        assert s.prompt_ids[:len(head_ids) - 1] == head_ids[:-1]  # the role header survives
        assert tok.decode(s.prompt_ids).replace(" ", "").endswith(footer.replace(" ", ""))
        assert "<|user|>" in tok.decode(s.prompt_ids).replace(" ", "")
    # the evaluation path truncates the same way
    scored = tokenize_candidates(tok, [r["prompt"] for r in rows[:2]], [[r["chosen"]] for r in rows[:2]],
                                 max_length=150, use_chat_template=True)
    assert all("<|user|>" in tok.decode(s.prompt_ids).replace(" ", "") for s in scored)
    assert foot_ids


# --------------------------------------------------------------------------------------------- #
# items 10 and 11: one data-derived split for every stage; the eval fraction is checked
# --------------------------------------------------------------------------------------------- #
def test_split_is_data_derived_and_keeps_prompt_groups(tiny_model_dir, pref_rows, tmp_path):
    import datasets

    from pldpo.evaluation.offline_eval import load_eval_rows
    from pldpo.training.data import split_train_eval

    rows = [dict(r, prompt=f"prompt {i % 30}", scene="{}") for i, r in enumerate(pref_rows)]  # ~3 rows per prompt
    train_idx, held_idx = split_train_eval(rows, 0.3)
    assert held_idx and not {rows[i]["prompt"] for i in train_idx} & {rows[i]["prompt"] for i in held_idx}
    data = tmp_path / "data"
    datasets.Dataset.from_list(rows).save_to_disk(str(data))
    assert [r["id"] for r in load_eval_rows(data, eval_fraction=0.3)] == [rows[i]["id"] for i in held_idx]
    # two stages with different train.seed hold out the same rows
    held = []
    for seed in (0, 7):
        trainer = Trainer(cfg_of(tiny_model_dir, data, tmp_path / f"s{seed}", f"train.seed={seed}",
                                 "data.eval_fraction=0.3"))
        try:
            held.append(sorted(s.id for s in trainer.eval_samples))
        finally:
            trainer.close()
    assert held[0] == held[1] == sorted(rows[i]["id"] for i in held_idx)


def test_evaluate_offline_refuses_an_eval_fraction_outside_0_1(tmp_path, capsys, pref_dataset):
    for bad in ("1.5", "-0.1", "nan"):
        code = main(["evaluate", "offline", "--model", str(tmp_path), "--out", str(tmp_path / "o"),
                     f"data.path={pref_dataset}", f"data.eval_fraction={bad}"])
        assert code == 2
        err = capsys.readouterr().err
        assert "data.eval_fraction must be" in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_sft_logs_the_same_loss_under_the_same_name(tiny_model_dir, pref_dataset, tmp_path):
    summary = train(cfg_of(tiny_model_dir, pref_dataset, tmp_path / "sft", "stage=sft", "train.max_steps=2",
                           "train.merge_adapter=false"))
    ev = summary["final_eval"]
    assert ev["eval/loss"] == ev["eval/nll_loss"]  # train/loss is the NLL in SFT: eval/loss is too
    assert "eval/pl_loss" not in ev


def test_pretrain_model_is_swapped_in_whole(tiny_model_dir, pref_dataset, tmp_path, monkeypatch):
    import pldpo.training.trainer as trainer_mod

    out = tmp_path / "pre"
    train(cfg_of(tiny_model_dir, pref_dataset, out, "stage=pretrain", "train.max_steps=1"))
    before = (out / "model" / "model.safetensors").read_bytes()
    real = trainer_mod.save_config

    def dying_save_config(cfg, path):
        if Path(path).name == "pldpo_config.yaml":
            raise Killed()
        return real(cfg, path)

    monkeypatch.setattr(trainer_mod, "save_config", dying_save_config)
    with pytest.raises(Killed):
        train(cfg_of(tiny_model_dir, pref_dataset, out, "stage=pretrain", "train.max_steps=2"), resume=True)
    assert (out / "model" / "model.safetensors").read_bytes() == before
