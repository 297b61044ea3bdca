"""The plain-tensor greedy decoder gives model.generate's tokens (adapter on and off, GQA and biases, a visual
prefix, EOS inside the batch) and refuses what it cannot run; closed-loop results do not depend on batching."""

from __future__ import annotations

import contextlib

import pytest
import torch

from pldpo.greedy_decode import greedy_decode, unsupported
from pldpo.policy import generate_texts

PROJECTIONS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def _lora(model, **kw):
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(0)  # init_lora_weights=False: B ≠ 0, so the adapter changes the logits
    return get_peft_model(model, LoraConfig(r=8, lora_alpha=16, target_modules=PROJECTIONS, init_lora_weights=False,
                                            **kw)).eval()


def _hf(model, ids, att, eos, n=24):
    with torch.no_grad():
        return model.generate(input_ids=ids, attention_mask=att, do_sample=False, max_new_tokens=n, pad_token_id=0,
                              eos_token_id=eos, use_cache=True)[:, ids.shape[1]:]


def _left_padded(B: int = 6, T: int = 18, vocab: int = 300, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(3, vocab, (B, T), generator=g)
    att = torch.ones(B, T, dtype=torch.long)
    for i in range(B):  # row i has 2 i left pads
        att[i, :2 * i] = 0
        ids[i, :2 * i] = 0
    return ids, att


@pytest.fixture(scope="module")
def tiny_lora(tiny_model_dir):
    from pldpo.policy import load_policy

    model, tok = load_policy(str(tiny_model_dir))
    return _lora(model), tok


@pytest.mark.parametrize("adapter", [True, False])
def test_texts_equal_hf_generate_on_a_fixed_batch(tiny_lora, pref_rows, adapter):
    model, tok = tiny_lora
    prompts = [r["prompt"] for r in pref_rows[:12]]  # lengths differ: left padding inside the batch
    fast = generate_texts(model, tok, prompts, max_new_tokens=40, use_adapter=adapter, decoder="fast")
    hf = generate_texts(model, tok, prompts, max_new_tokens=40, use_adapter=adapter, decoder="hf")
    assert fast == hf
    assert fast != generate_texts(model, tok, prompts, max_new_tokens=40, use_adapter=not adapter)  # adapter matters


@pytest.mark.parametrize("kv_heads,bias", [(4, False), (2, True)])
def test_tokens_equal_hf_with_gqa_biases_and_eos_inside_the_batch(kv_heads, bias):
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(1)
    cfg = LlamaConfig(vocab_size=300, hidden_size=64, num_hidden_layers=2, num_attention_heads=4,
                      num_key_value_heads=kv_heads, intermediate_size=128, attention_bias=bias, mlp_bias=bias,
                      pad_token_id=0, bos_token_id=1, eos_token_id=2)
    model = _lora(LlamaForCausalLM(cfg))
    ids, att = _left_padded()
    for ctx in (contextlib.nullcontext, model.disable_adapter):
        with ctx():
            ref = _hf(model, ids, att, 2)
            assert torch.equal(greedy_decode(model, att, input_ids=ids, max_new_tokens=24, eos_token_id=2,
                                             pad_token_id=0), ref)
            # a token some row emits by step 7 becomes EOS: that row ends at its first one and pads, others go on
            row = next(i for i in range(len(ref)) if int(ref[i, 6]) not in (0, 2))
            eos = int(ref[row, 6])
            k = int((ref[row] == eos).nonzero()[0])
            got = greedy_decode(model, att, input_ids=ids, max_new_tokens=24, eos_token_id=[eos], pad_token_id=0)
            assert torch.equal(got, _hf(model, ids, att, eos))
            assert got[row, k] == eos and bool((got[row, k + 1:] == 0).all()) and got.shape[1] > k + 1


def test_visual_prefix_texts_equal_hf(tiny_lora, pref_rows):
    model, tok = tiny_lora
    prompts = [r["prompt"] for r in pref_rows[:5]]
    prefix = torch.randn(5, 3, model.config.hidden_size, generator=torch.Generator().manual_seed(0))
    fast, hf = (generate_texts(model, tok, prompts, max_new_tokens=30, prefix_embeds=prefix, decoder=d)
                for d in ("fast", "hf"))
    assert fast == hf and fast != generate_texts(model, tok, prompts, max_new_tokens=30)


def test_unsupported_models_are_named_and_fall_back_to_hf(tiny_model_dir, pref_rows):
    from pldpo.policy import load_policy

    model, tok = load_policy(str(tiny_model_dir))
    assert unsupported(model) is None
    dora = _lora(load_policy(str(tiny_model_dir))[0], use_dora=True)
    assert "LoRA variant" in unsupported(dora)
    ids, att = _left_padded(vocab=model.config.vocab_size)
    with pytest.raises(ValueError, match="LoRA variant"):
        greedy_decode(dora, att, input_ids=ids, max_new_tokens=4, eos_token_id=2, pad_token_id=0)
    with pytest.raises(ValueError, match="exactly one"):
        greedy_decode(model, att, max_new_tokens=4, eos_token_id=2, pad_token_id=0)
    model.generation_config.repetition_penalty = 1.3
    assert "repetition_penalty" in unsupported(model)
    prompts = [r["prompt"] for r in pref_rows[:3]]  # decoder=fast falls back to model.generate, penalty honoured
    assert generate_texts(model, tok, prompts, max_new_tokens=20) == generate_texts(model, tok, prompts,
                                                                                   max_new_tokens=20, decoder="hf")
    with pytest.raises(ValueError, match="decoder"):
        generate_texts(model, tok, prompts, decoder="beam")


def test_closed_loop_is_the_same_in_one_batch_or_several(tiny_lora):
    """A run's result does not depend on which other runs share its decode batch and its world step."""
    from pldpo.evaluation.agents import LMGenerator, PolicyAgent
    from pldpo.evaluation.closed_loop import run_suite

    from .evaluation.test_closed_loop import short_suite

    model, tok = tiny_lora
    suite = short_suite(30.0, blocked_time_s=2.0, timeout_min_speed=0.5)
    routes = [r.name for r in suite.routes[:3]]
    runs = [run_suite(suite, PolicyAgent(LMGenerator(model, tok, max_new_tokens=40), "csn"), repetitions=1,
                      routes=routes, batch_size=size) for size in (None, 1)]
    assert [r.to_dict() for r in runs[0]] == [r.to_dict() for r in runs[1]]
