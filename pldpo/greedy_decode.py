"""Greedy decoding of a Llama-family causal LM in plain tensor ops (the closed loop's and offline checks' decoder).

    from pldpo.greedy_decode import greedy_decode, unsupported
    new_ids = greedy_decode(model, attention_mask, input_ids=input_ids, max_new_tokens=96, eos_token_id=2,
                            pad_token_id=0)

The same tokens as ``model.generate(do_sample=False)`` on a left-padded batch, without its per-token cost
(module wrappers, cache objects, logits processors, stopping criteria): 1.57× faster in the closed loop of
the demo's 0.93 M-parameter model (``benchmarks/bench_closed_loop.py``). One decode step is about 25 tensor
ops per layer; with 32 rows on a 2-core CPU it spends 44 % in attention and 24 % in the linear layers, so
what is left is arithmetic and memory, not loop overhead:

    weights    W_p = W_p + Σ_a s_a B_a A_a                   LoRA merged once per call (adapter off: W_p)
               W_qkv = [W_q; W_k; W_v], W_gu = [W_gate; W_up]  (one matmul each)
    prefill    positions p_t = Σ_{t' ≤ t} m_t' − 1 (left pads: 1, as HF); every prompt token at once
    step       h = RMSNorm(x);  [q; k] = RoPE(h W_qk^T, p);  v = h W_v^T;  K, V cache at slot T + s
               x += SDPA(q, K[:n], V[:n], mask = real keys) W_o^T;  x += (silu(h' W_g^T) ⊙ h' W_u^T) W_d^T
    greedy     y = argmax(RMSNorm(x_last) W_head^T); finished rows emit the pad id; stop when all have ended

The KV cache is one pre-allocated (layers, B, H_kv, T + max_new, D) tensor pair; RoPE's cos / sin come from
the model's own rotary module (so its scaling variants hold). :func:`unsupported` names why a model cannot
take this path (not Llama-family, a LoRA variant such as DoRA, a generation config with penalties or
forced tokens); ``pldpo.policy.generate_texts`` then falls back to ``model.generate``.
Sums are taken in another order than HF's, so logits agree to float rounding and the greedy tokens agree
unless two logits tie to within it (tests/pldpo/test_greedy_decode.py checks equality).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["unsupported", "greedy_decode"]

#: architectures with the Llama block (pre-norm RMSNorm, RoPE, SwiGLU MLP, optional GQA and biases)
LLAMA_FAMILY = ("llama",)
#: generation-config fields whose non-default value changes greedy decoding
_NEUTRAL_GENERATION = {"repetition_penalty": (None, 1.0), "no_repeat_ngram_size": (None, 0),
                       "bad_words_ids": (None,), "min_length": (None, 0), "min_new_tokens": (None, 0),
                       "forced_bos_token_id": (None,), "forced_eos_token_id": (None,), "suppress_tokens": (None,),
                       "begin_suppress_tokens": (None,), "sequence_bias": (None,), "encoder_repetition_penalty":
                       (None, 1.0), "exponential_decay_length_penalty": (None,)}
_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


def _causal_lm(model):
    """The ``*ForCausalLM`` inside a PEFT wrapper (or the model itself)."""
    inner = model.get_base_model() if hasattr(model, "get_base_model") else model
    return getattr(inner, "module", inner)


def unsupported(model) -> str | None:
    """Why ``model`` cannot use :func:`greedy_decode` (None when it can)."""
    lm = _causal_lm(model)
    cfg = getattr(lm, "config", None)
    if cfg is None or getattr(cfg, "model_type", None) not in LLAMA_FAMILY:
        return f"model type {getattr(cfg, 'model_type', None)!r} is not one of {LLAMA_FAMILY}"
    if getattr(cfg, "hidden_act", "silu") != "silu":
        return f"hidden_act {cfg.hidden_act!r} is not silu"
    if getattr(cfg, "pretraining_tp", 1) != 1:
        return "pretraining_tp > 1"
    gen = getattr(lm, "generation_config", None)
    for name, neutral in _NEUTRAL_GENERATION.items():
        value = getattr(gen, name, None) if gen is not None else None
        if value not in neutral:
            return f"generation_config.{name} = {value!r} changes greedy decoding"
    for layer in lm.model.layers:
        for mod in (layer.self_attn, layer.mlp):
            for name in _PROJECTIONS:
                proj = getattr(mod, name, None)
                if proj is not None and getattr(proj, "lora_variant", None):
                    return f"{name} carries a LoRA variant ({', '.join(proj.lora_variant)}), e.g. DoRA"
    return None


def _weight(proj) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(W, b) of a linear projection as it computes now: a PEFT LoRA layer's active adapters merged in."""
    base = getattr(proj, "base_layer", None)
    if base is None:
        return proj.weight, proj.bias
    w = base.weight
    if not proj.disable_adapters and not proj.merged:
        for name in proj.active_adapters:
            if name in proj.lora_A:
                w = w + proj.get_delta_weight(name).to(w.dtype)
    return w, base.bias


def _cat(parts: list[tuple[torch.Tensor, torch.Tensor | None]]) -> tuple[torch.Tensor, torch.Tensor | None]:
    w = torch.cat([p[0] for p in parts])
    if all(p[1] is None for p in parts):
        return w, None
    return w, torch.cat([p[1] if p[1] is not None else w.new_zeros(p[0].shape[0]) for p in parts])


class _Layer:
    """The fused weights of one decoder block."""

    def __init__(self, layer):
        att, mlp = layer.self_attn, layer.mlp
        self.qkv = _cat([_weight(att.q_proj), _weight(att.k_proj), _weight(att.v_proj)])
        self.o = _weight(att.o_proj)
        self.gu = _cat([_weight(mlp.gate_proj), _weight(mlp.up_proj)])
        self.down = _weight(mlp.down_proj)
        self.norm_in = (layer.input_layernorm.weight, layer.input_layernorm.variance_epsilon)
        self.norm_post = (layer.post_attention_layernorm.weight, layer.post_attention_layernorm.variance_epsilon)


def _rms(x: torch.Tensor, norm) -> torch.Tensor:
    """RMSNorm as HF computes it: w · (x / √(mean(x²) + ε)), in float32 (F.rms_norm is slower on CPU)."""
    w, eps = norm
    h = x.float()
    return w * (h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)).to(x.dtype)


def _rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x cos + rotate_half(x) sin, rotate_half([a, b]) = [−b, a]; x (B, heads, T, D), cos / sin (B, 1, T, D)."""
    half = x.shape[-1] // 2
    return x * cos + torch.cat((-x[..., half:], x[..., :half]), dim=-1) * sin


class _Fused:
    """The model's weights as the decoder uses them: fused per block, LoRA merged, with the attention sizes."""

    def __init__(self, model):
        lm = _causal_lm(model)
        cfg, self.core = lm.config, lm.model
        self.H = cfg.num_attention_heads
        self.Hkv = getattr(cfg, "num_key_value_heads", None) or self.H
        self.D = getattr(cfg, "head_dim", None) or cfg.hidden_size // self.H
        self.layers = [_Layer(layer) for layer in self.core.layers]
        self.head = _weight(lm.lm_head)  # tied embeddings: the same tensor as embed_tokens.weight
        self.final_norm = (self.core.norm.weight, self.core.norm.variance_epsilon)

    def blocks(self, x, cos, sin, cache, start: int, n: int, attn_mask) -> torch.Tensor:
        """Every layer over n new positions written at cache slots [start, start + n); (B, V) last logits."""
        H, Hkv, D = self.H, self.Hkv, self.D
        keys, values = cache
        b, t, _ = x.shape
        for li, w in enumerate(self.layers):
            h = F.linear(_rms(x, w.norm_in), *w.qkv)  # (B, t, (H + 2 Hkv) D)
            qk = _rope(h[..., :(H + Hkv) * D].view(b, t, H + Hkv, D).transpose(1, 2), cos, sin)  # (B, H + Hkv, t, D)
            keys[li, :, :, start:start + n] = qk[:, H:]
            values[li, :, :, start:start + n] = h[..., (H + Hkv) * D:].view(b, t, Hkv, D).transpose(1, 2)
            a = F.scaled_dot_product_attention(qk[:, :H], keys[li, :, :, :start + n], values[li, :, :, :start + n],
                                               attn_mask=attn_mask, enable_gqa=Hkv != H)  # (B, H, t, D)
            x = x + F.linear(a.transpose(1, 2).reshape(b, t, H * D), *w.o)
            g, u = F.linear(_rms(x, w.norm_post), *w.gu).chunk(2, dim=-1)
            x = x + F.linear(F.silu(g) * u, *w.down)
        return F.linear(_rms(x[:, -1], self.final_norm), *self.head)


def _prefill_mask(mask: torch.Tensor) -> torch.Tensor:
    """(B, 1, T, T): causal over real keys; a pad query sees itself so no row is empty."""
    T = mask.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=mask.device).tril()
    return (causal & mask[:, None, :] | torch.eye(T, dtype=torch.bool, device=mask.device))[:, None]


@torch.no_grad()
def greedy_decode(model, attention_mask: torch.Tensor, *, input_ids: torch.Tensor | None = None,
                  inputs_embeds: torch.Tensor | None = None, max_new_tokens: int, eos_token_id,
                  pad_token_id: int, next_token=None) -> torch.Tensor:
    """(B, n ≤ max_new_tokens) greedy continuation of a left-padded batch (module doc), pads after each EOS.

    ``attention_mask`` (B, T) (1 = real token); the prompt as ``input_ids`` (B, T) or as ``inputs_embeds``
    (B, T, H) (e.g. with a visual prefix), exactly one of them.
    ``eos_token_id``: an id or a list of ids. The model must pass :func:`unsupported`.
    ``next_token`` ((B, V) logits -> (B,) ids) replaces the argmax, e.g. by a sampler.
    """
    if (input_ids is None) == (inputs_embeds is None):
        raise ValueError("greedy_decode takes exactly one of input_ids and inputs_embeds")
    reason = unsupported(model)
    if reason is not None:
        raise ValueError(f"greedy_decode cannot run this model: {reason}")
    f = _Fused(model)
    B, T = attention_mask.shape
    mask = attention_mask.bool()
    x = f.core.embed_tokens(input_ids) if inputs_embeds is None else inputs_embeds
    device = x.device
    eos = torch.tensor([eos_token_id] if isinstance(eos_token_id, int) else list(eos_token_id), device=device)
    total = T + max_new_tokens
    # positions as HF: count of real tokens before, pads at 1; a table of cos / sin for every position
    pos = (attention_mask.long().cumsum(-1) - 1).masked_fill(~mask, 1)  # (B, T)
    cos_t, sin_t = (t[0] for t in f.core.rotary_emb(x, torch.arange(total + 1, device=device)[None]))
    keys = torch.zeros(len(f.layers), B, f.Hkv, total, f.D, dtype=x.dtype, device=device)
    cache = (keys, torch.zeros_like(keys))
    real = torch.ones(B, total, dtype=torch.bool, device=device)  # keys a query may attend (pads: no)
    real[:, :T] = mask
    logits = f.blocks(x, cos_t[pos][:, None], sin_t[pos][:, None], cache, 0, T, _prefill_mask(mask))
    next_pos = pos[:, -1] + 1  # (B,) position of the next token
    unfinished = torch.ones(B, dtype=torch.bool, device=device)
    out = []
    for s in range(max_new_tokens):
        tok = logits.argmax(-1) if next_token is None else next_token(logits)
        tok = torch.where(unfinished, tok, torch.full_like(tok, pad_token_id))
        out.append(tok)
        unfinished &= ~torch.isin(tok, eos)
        if s == max_new_tokens - 1 or not bool(unfinished.any()):
            break
        c, si = cos_t[next_pos][:, None, None], sin_t[next_pos][:, None, None]  # (B, 1, 1, D)
        logits = f.blocks(f.core.embed_tokens(tok)[:, None], c, si, cache, T + s, 1, real[:, None, None, :T + s + 1])
        next_pos = next_pos + 1
    return torch.stack(out, dim=1) if out else torch.zeros((B, 0), dtype=torch.long, device=device)
