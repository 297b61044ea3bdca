"""Model loading, the adapter-disabled reference, optimiser choice, QLoRA guard, scoring and the ref cache."""

from __future__ import annotations

import sys

import pytest
import torch

from pldpo.policy import load_policy
from pldpo.training.config import LoraConfig, ModelConfig, TrainConfig
from pldpo.training.model import apply_lora, build_optimizer, load_base_model, reference_mode

from ..logp_close import REAL_ERROR, assert_logps_close


def _model(model_dir, **lora):
    torch.manual_seed(0)
    base = load_base_model(ModelConfig(name_or_path=str(model_dir), dtype="float32"))
    model = apply_lora(base, LoraConfig(**{"r": 4, "alpha": 8, "dropout": 0.0, **lora}))
    for name, p in model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.05)
    return model.eval()


def test_reference_by_disable_equals_the_base_model(tiny_model_dir):
    base = load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), dtype="float32")).eval()
    model = _model(tiny_model_dir)
    ids = torch.tensor([[1, 20, 30, 40, 50, 60]])
    with torch.no_grad():
        expected = base(input_ids=ids).logits
        with reference_mode(model):
            ref = model(input_ids=ids).logits
        policy = model(input_ids=ids).logits
    assert torch.equal(ref, expected)
    assert not torch.allclose(policy, expected)  # the adapter is active outside the context


def test_lora_defaults_cover_all_seven_projections(tiny_model_dir):
    model = _model(tiny_model_dir)
    adapted = {n.split(".")[-4] for n, _ in model.named_parameters() if "lora_A" in n}
    assert adapted == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    assert all(("lora_" in n) == p.requires_grad for n, p in model.named_parameters())


def test_unknown_target_module_lists_the_linear_layers(tiny_model_dir):
    with pytest.raises(ValueError, match=r"c_attn.*q_proj"):
        _model(tiny_model_dir, target_modules=["c_attn"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="the guard is for CPU-only machines")
def test_qlora_refuses_on_cpu(tiny_model_dir):
    with pytest.raises(ValueError, match="CUDA GPU"):
        load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), load_in_4bit=True))


def test_optimizer_8bit_and_fallback(tiny_model_dir, monkeypatch):
    model = _model(tiny_model_dir)
    opt = build_optimizer(model.parameters(), TrainConfig(optimizer="adamw_8bit", lr=1e-3))
    assert type(opt).__name__ == "AdamW8bit"
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == sum(
        p.numel() for p in model.parameters() if p.requires_grad)
    monkeypatch.setitem(sys.modules, "bitsandbytes", None)  # import fails as if not installed
    with pytest.warns(RuntimeWarning, match="falling back to torch AdamW"):
        opt = build_optimizer(model.parameters(), TrainConfig(optimizer="adamw_8bit", lr=1e-3))
    assert isinstance(opt, torch.optim.AdamW)


def test_load_policy_round_trip_and_scoring(tiny_model_dir, tmp_path, pref_rows):
    from pldpo.evaluation.scoring import candidate_logps

    model = _model(tiny_model_dir)
    model.save_pretrained(tmp_path / "adapter")
    policy, tok = load_policy(str(tiny_model_dir), str(tmp_path / "adapter"))
    rows = pref_rows[:5]
    prompts = [r["prompt"] for r in rows]
    cands = [[r["chosen"], *r["rejected"]] for r in rows]  # ragged: M = 4, 3, 4, 3, 4
    pol, ref, counts, mask = candidate_logps(policy, tok, prompts, cands, max_length=512, batch_size=2)
    assert pol.shape == (5, 4) and mask.sum(1).tolist() == [len(c) for c in cands]
    pol_n, ref_n, counts_n, mask_n = candidate_logps(policy, tok, prompts, cands, max_length=512, batch_size=3,
                                                      packed=False)
    assert_logps_close(pol, pol_n)
    assert_logps_close(ref, ref_n)
    assert torch.equal(counts, counts_n) and not torch.allclose(pol[mask], ref[mask])
    # the saved adapter reproduces the in-memory policy; the reference is the base model
    from pldpo.evaluation.scoring import tokenize_candidates
    from pldpo.training.packing import forward_packed, pack_samples

    samples = tokenize_candidates(tok, prompts, cands, max_length=512)
    with torch.no_grad():
        direct = forward_packed(model, pack_samples(samples, tok.pad_token_id)).logps
    assert_logps_close(pol, direct)
    off = direct.clone()
    off[4, 1] += REAL_ERROR  # one token's log-prob off by 1e-3: the check still sees it
    with pytest.raises(AssertionError):
        assert_logps_close(pol, off)
    base, _ = load_policy(str(tiny_model_dir))
    pol_b, ref_b, _, _ = candidate_logps(base, tok, prompts, cands, max_length=512)
    assert_logps_close(pol_b, ref)
    assert torch.equal(pol_b, ref_b)  # no adapter: its own reference


def test_ref_cache_key_and_staleness(tiny_model_dir, tmp_path, pref_rows, tiny_tokenizer):
    from pldpo.training.config import PAPER_BETA_BY_SCENE, DataConfig
    from pldpo.training.data import prepare_samples
    from pldpo.training.ref_cache import RefCache, cache_key, model_fingerprint

    model = _model(tiny_model_dir)
    samples, _ = prepare_samples(pref_rows[:6], tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)
    fp = model_fingerprint(model)
    key = cache_key(samples, fp, packed=True, attn_implementation="sdpa", bf16=False, dtype="float32")
    cache = RefCache(tmp_path, key)
    assert not cache.load()
    cache.compute(model, samples, tiny_tokenizer.pad_token_id, batch_size=4, packed=True)
    cache.save()
    again = RefCache(tmp_path, key)
    assert again.load() and again.reused
    torch.testing.assert_close(again.lookup(samples, 4), cache.lookup(samples, 4))
    # the cached values are the base model's log-probs
    base = load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), dtype="float32")).eval()
    from pldpo.training.packing import forward_packed, pack_samples

    with torch.no_grad():
        expected = forward_packed(base, pack_samples(samples, tiny_tokenizer.pad_token_id)).logps
    assert_logps_close(again.lookup(samples, 4), expected)
    # a different length budget, model or layout gives another key: the old file is not reused
    short, _ = prepare_samples(pref_rows[:6], tiny_tokenizer, DataConfig(max_length=230, protect_prompt_tokens=4),
                               PAPER_BETA_BY_SCENE)
    assert any(s.prompt_tokens_cut for s in short)
    assert not RefCache(tmp_path, cache_key(short, fp, packed=True, attn_implementation="sdpa", bf16=False,
                                            dtype="float32")).load()
    with torch.no_grad():
        next(p for n, p in base.named_parameters() if "embed" in n)[0, 0] += 1.0
    assert model_fingerprint(base) != model_fingerprint(model)
    assert model_fingerprint(load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), dtype="float32"))) == fp
    assert not RefCache(tmp_path, cache_key(samples, fp, packed=False, attn_implementation="sdpa", bf16=False,
                                            dtype="float32")).load()
