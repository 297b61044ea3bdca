"""The packed prefix-shared path equals the naive padded path (DESIGN §5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pldpo.training.config import LoraConfig, ModelConfig
from pldpo.training.data import Sample
from pldpo.training.loss import pl_dpo_loss
from pldpo.training.model import apply_lora, load_base_model
from pldpo.training.packing import additive_mask, forward_naive, forward_packed, pack_samples, pad_samples

from ..logp_close import assert_logps_close


def random_samples(n: int, vocab: int, seed: int = 0) -> list[Sample]:
    """Variable prompt length (3-24), M (2-4) and candidate length (1-7)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        prompt = rng.integers(4, vocab, size=int(rng.integers(3, 25))).tolist()
        M = int(rng.integers(2, 5))
        cands = [rng.integers(4, vocab, size=int(rng.integers(1, 8))).tolist() for _ in range(M)]
        out.append(Sample(id=str(i), scene_type="turn", beta=0.35, prompt_ids=prompt, completion_ids=cands))
    return out


def _lora_model(model_dir, attn="sdpa", gc=False):
    torch.manual_seed(0)
    base = load_base_model(ModelConfig(name_or_path=str(model_dir), dtype="float32", attn_implementation=attn),
                           gradient_checkpointing=gc)
    model = apply_lora(base, LoraConfig(r=4, alpha=8, dropout=0.0), gradient_checkpointing=gc)
    for name, p in model.named_parameters():
        if "lora_B" in name:  # non-zero adapter so the policy differs from the base
            torch.nn.init.normal_(p, std=0.05)
    return model


def test_layout_by_hand():
    """Prompt [5, 6], candidates [7, 8] and [9]: T = 5.

    positions 0 1 | 2 3 | 2; segments 0 0 | 1 1 | 2. Token 7 is predicted at index 1 (last prompt
    token), 8 at index 2, 9 at index 1 again. Row i may see j iff j ≤ i and (j in prompt or same segment).
    """
    batch = pack_samples([Sample("a", "turn", 1.0, [5, 6], [[7, 8], [9]])], pad_id=0)
    assert batch.input_ids.tolist() == [[5, 6, 7, 8, 9]]
    assert batch.position_ids.tolist() == [[0, 1, 2, 3, 2]]
    assert batch.pred_index.tolist() == [1, 2, 1] and batch.target_ids.tolist() == [7, 8, 9]
    assert batch.token_counts.tolist() == [[2, 1]]
    allowed = (additive_mask(batch.segment_ids, torch.float32)[0, 0] == 0).int().tolist()
    assert allowed == [[1, 0, 0, 0, 0],
                       [1, 1, 0, 0, 0],
                       [1, 1, 1, 0, 0],
                       [1, 1, 1, 1, 0],
                       [1, 1, 0, 0, 1]]
    m = additive_mask(batch.segment_ids, torch.bfloat16)
    assert m.dtype == torch.bfloat16 and m.min() == torch.finfo(torch.bfloat16).min


@pytest.mark.parametrize("attn", ["eager", "sdpa"])
def test_packed_equals_naive_per_token(tiny_model_dir, attn):
    model = _lora_model(tiny_model_dir, attn).eval()
    samples = random_samples(6, model.config.vocab_size)
    with torch.no_grad():
        a = forward_packed(model, pack_samples(samples, 0))
        b = forward_naive(model, pad_samples(samples, 0))
    assert a.token_logps.shape == b.token_logps.shape == (sum(len(c) for s in samples for c in s.completion_ids),)
    assert_logps_close(a.token_logps, b.token_logps, per_token=True)
    assert_logps_close(a.logps, b.logps)
    assert torch.equal(a.mask, b.mask) and torch.equal(a.token_counts, b.token_counts)
    assert a.mask.sum(1).tolist() == [s.num_candidates for s in samples]
    assert bool((a.logps[~a.mask] == 0).all())


@pytest.mark.parametrize("gc", [False, True])
def test_packed_equals_naive_lora_gradients(tiny_model_dir, gc):
    samples = random_samples(5, 300, seed=1)

    def grads(packed: bool, checkpointing: bool):
        model = _lora_model(tiny_model_dir, "sdpa", gc=checkpointing).train()
        inner = model.base_model.model
        flag = getattr(inner, "is_activation_checkpointing", None)  # transformers 5.x name
        assert (inner.is_gradient_checkpointing if flag is None else flag) == checkpointing
        batch = pack_samples(samples, 0) if packed else pad_samples(samples, 0)
        out = forward_packed(model, batch) if packed else forward_naive(model, batch)
        with torch.no_grad(), model.disable_adapter():
            ref = (forward_packed(model, batch) if packed else forward_naive(model, batch)).logps
        loss = pl_dpo_loss(out.logps, ref, batch.beta, mask=batch.mask,
                           chosen_nll=-out.logps[:, 0] / out.token_counts[:, 0], nll_weight=0.1).loss.mean()
        loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad}

    naive = grads(packed=False, checkpointing=False)
    packed = grads(packed=True, checkpointing=gc)
    assert set(naive) == set(packed) and len(naive) == 2 * 7 * 2  # A and B of 7 projections × 2 layers
    scale = max(g.abs().max() for g in naive.values())
    assert scale > 0
    for name in naive:
        torch.testing.assert_close(packed[name], naive[name], rtol=1e-4, atol=1e-5 * float(scale), msg=name)


def test_prefix_embeds_hook_equals_tokens_in_the_prompt(tiny_model_dir):
    """Prefix embeddings equal to the embeddings of the first 3 prompt tokens give the same log-probs."""
    model = _lora_model(tiny_model_dir).eval()
    samples = [s for s in random_samples(6, 300, seed=2) if len(s.prompt_ids) > 3][:3]
    L = 3
    head = torch.tensor([s.prompt_ids[:L] for s in samples])
    short = [Sample(s.id, s.scene_type, s.beta, s.prompt_ids[L:], s.completion_ids) for s in samples]
    with torch.no_grad():
        full = forward_packed(model, pack_samples(samples, 0))
        embeds = model.get_input_embeddings()(head)
        hooked = forward_packed(model, pack_samples(short, 0, prefix_len=L), prefix_embeds=embeds)
    assert_logps_close(hooked.token_logps, full.token_logps, per_token=True)
    with pytest.raises(ValueError, match="prefix_embeds"):
        forward_packed(model, pack_samples(short, 0, prefix_len=L))


def test_packed_row_is_shorter():
    """Tokens per sample: naive M·P + Σ R, packed P + Σ R."""
    s = Sample("a", "turn", 1.0, list(range(4, 204)), [list(range(4, 34))] * 4)
    assert pack_samples([s], 0).num_tokens == 200 + 4 * 30
    assert pad_samples([s], 0).num_tokens == 4 * (200 + 30)
