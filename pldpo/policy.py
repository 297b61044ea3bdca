"""The policy as the rest of the toolkit meets it: loading a trained policy and generating its greedy action
texts. Training (its periodic checks, policy negatives) and evaluation (offline checks, closed loop) both use
this module; it sits below both and imports neither's higher layers.

    from pldpo.policy import load_policy, generate_texts
    model, tok = load_policy("runs/demo/pretrain/model", adapter_dir="runs/demo/pldpo/adapter")
    texts = generate_texts(model, tok, prompts)          # greedy, the same tokens as model.generate
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import torch
from peft import PeftModel
from torch import nn

from pldpo.greedy_decode import greedy_decode, unsupported
from pldpo.training.adapter_base import check_adapter_base, load_errors
from pldpo.training.config import ModelConfig
from pldpo.training.data import tokenize_prompt_spans, truncate_prompt
from pldpo.training.model import load_base_model, load_tokenizer, reference_mode
from pldpo.training.vision import VISION_FILE, load_encoder, load_policy_encoder, scene_prefix

__all__ = ["load_policy", "load_vision_policy", "generate_texts", "prompt_ids", "VisionLMGenerator", "DECODERS", "HF_BATCH",
           "FAST_BATCH"]


def load_policy(model_path: str, adapter_dir: str | None = None, *, dtype: str = "float32",
                attn_implementation: str = "sdpa", device: str | torch.device | None = None,
                allow_vision: bool = False):
    """(model, tokenizer) for scoring: base model + trained adapter, in eval mode.

    ``model_path`` is the base the adapter was trained on (for a PL-DPO run on
    top of SFT: the SFT stage's ``merged`` directory). With ``adapter_dir`` the
    model is a ``PeftModel`` and :func:`reference_mode` gives the reference.

    A policy trained with a visual prefix (``vision.json`` beside the adapter or model) needs its
    prefix in every forward: a caller that feeds it (``pldpo.training.vision.load_policy_encoder``, then
    ``prefix_embeds=``) passes ``allow_vision=True``; any other caller gets a clear error instead of
    text-only scores of a vision policy.
    """
    where = [d for d in (adapter_dir, model_path) if d is not None and (Path(d) / VISION_FILE).exists()]
    if where and not allow_vision:
        raise ValueError(f"{where[0]} holds a visual encoder ({VISION_FILE}: trained with model.vision): this "
                         f"evaluation path feeds text only. Load it with load_policy(..., allow_vision=True) and "
                         f"pldpo.training.vision.load_policy_encoder, and pass the visual prefix (prefix_embeds=)")
    cfg = ModelConfig(name_or_path=model_path, dtype=dtype, attn_implementation=attn_implementation)
    check_adapter_base(adapter_dir, model_path)  # vocabulary, hidden size, the base's identity
    with load_errors(model_path, adapter_dir):  # a truncated weight file: one line naming it
        model = load_base_model(cfg)
        if adapter_dir is not None:
            model = PeftModel.from_pretrained(model, adapter_dir)
    if device is not None:
        model = model.to(device)
    model.eval()
    return model, load_tokenizer(model_path)


def load_vision_policy(model_path: str | Path, adapter_dir: str | Path | None = None, *, dtype: str = "float32",
                       device=None):
    """(model, tokenizer, encoder, ref_encoder) of a policy for evaluation, vision or not.

    ``encoder`` is the trained one (:func:`load_policy_encoder`: beside the adapter, else beside the model),
    None for a text-only policy (which then evaluates exactly as through :func:`load_policy`).
    ``ref_encoder`` is the encoder saved with the base ``model_path`` when an adapter is given (PL-DPO on SFT's
    ``merged/``: the SFT encoder, which is what the trainer's reference used); None when the base has none (a
    vision SFT run from a text-only base: its reference started from a fresh encoder that is not saved) or
    without an adapter, and the reference (adapter disabled) then shares the policy's prefix
    (:func:`pldpo.evaluation.offline_eval.evaluate_offline`).
    """
    model, tok = load_policy(str(model_path), None if adapter_dir is None else str(adapter_dir), dtype=dtype,
                             device=device, allow_vision=True)
    encoder = load_policy_encoder(model_path, adapter_dir)
    ref = load_encoder(model_path) if adapter_dir is not None else None
    device = next(model.parameters()).device
    return (model, tok, None if encoder is None else encoder.to(device),
            None if ref is None else ref.eval().to(device))


class VisionLMGenerator:
    """Greedy action texts of a vision policy from prompts and the scenes they were rendered from (closed loop).

    Like ``pldpo.evaluation.agents.LMGenerator`` (one implementation: :func:`generate_texts`), plus each
    scene's BEV prefix (:func:`scene_prefix`). ``scenes`` is a keyword because the closed-loop agent passes
    prompts only today: the one change it needs is ``generator(prompts, scenes=scenes)``.
    """

    wants_scenes = True

    def __init__(self, model, tokenizer, encoder: nn.Module, *, use_adapter: bool = True, max_new_tokens: int = 96,
                 max_prompt_tokens: int = 768, use_chat_template: bool = False, batch_size: int = 32):
        self.model, self.tokenizer, self.encoder = model, tokenizer, encoder.eval()
        self.kwargs = {"use_adapter": use_adapter, "max_new_tokens": max_new_tokens,
                       "max_prompt_tokens": max_prompt_tokens, "use_chat_template": use_chat_template,
                       "batch_size": batch_size}

    def __call__(self, prompts: list[str], *, scenes: list | None = None) -> list[str]:
        if scenes is None or len(scenes) != len(prompts):
            raise ValueError("VisionLMGenerator needs one scene per prompt: generator(prompts, scenes=scenes)")
        device = next(self.model.parameters()).device
        prefix = scene_prefix(self.encoder.to(device), scenes, device)
        return generate_texts(self.model, self.tokenizer, prompts, prefix_embeds=prefix, **self.kwargs)


#: decoders of :func:`generate_texts`: fast = ``pldpo.greedy_decode`` (falls back to hf for a model it
#: cannot run), hf = ``model.generate``
DECODERS = ("fast", "hf")


HF_BATCH = 32  # [prompts] default batch of the hf decoder


FAST_BATCH = 512  # [prompts] default batch of the fast decoder (all prompts of a closed-loop query at once)


def generate_texts(model, tokenizer, prompts: Sequence[str], *, max_new_tokens: int = 96,
                   max_prompt_tokens: int = 768, use_chat_template: bool = False, batch_size: int | None = None,
                   use_adapter: bool = True, prefix_embeds=None, decoder: str = "fast", temperature: float = 0.0,
                   top_p: float = 1.0, num_samples: int = 1, seed: int | None = None) -> list[str]:
    """Greedy (or sampled) completions of ``prompts`` (left-padded batches), stopping at EOS or ``max_new_tokens``.

    The prompt is tokenised exactly like training (:func:`prompt_ids`) and cut from the
    left to ``max_prompt_tokens`` (a chat header and footer and a leading BOS kept). ``use_adapter=False`` generates with
    the reference policy (adapter disabled). ``prefix_embeds`` (N, L, H), one per prompt, is a visual
    prefix placed before each prompt as in training (``pldpo.training.vision``): the model gets
    ``inputs_embeds`` = [pads | prefix | prompt], positions counted from the first real slot.
    ``decoder``: fast (``pldpo.greedy_decode``, the same tokens as ``model.generate`` without its
    per-token overhead; a model it cannot run takes ``model.generate``) or hf (``model.generate``).
    ``batch_size``: prompts per batch (default FAST_BATCH for fast, HF_BATCH for hf).

    Sampling: ``temperature`` > 0 draws ``num_samples`` completions per prompt, each token from the softmax of
    logits / temperature cut to its top-p nucleus (the fast decoder; hf: ``model.generate`` with ``do_sample``,
    ``temperature``, ``top_p``); the texts come prompt-major (prompt 0's samples first), and
    ``seed`` seeds them without touching the caller's random state (same call, same seed -> same texts).
    """
    if decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
    sampling, prompts, prefix_embeds = _sampling(temperature, top_p, num_samples, prompts, prefix_embeds)
    fast = decoder == "fast" and unsupported(model) is None
    size = batch_size or (FAST_BATCH if fast else HF_BATCH)
    tok = tokenizer
    pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
    device = next(model.parameters()).device
    texts: list[str] = []
    ctx = contextlib.nullcontext() if use_adapter else reference_mode(model)
    was_training = model.training
    model.eval()
    cuda = [device] if device.type == "cuda" else []
    rng = torch.random.fork_rng(devices=cuda) if sampling else contextlib.nullcontext()  # the caller's state kept
    with torch.no_grad(), ctx, rng:
        if sampling is not None and seed is not None:
            torch.manual_seed(seed)
        for start in range(0, len(prompts), size):
            ids = [prompt_ids(tok, p, max_prompt_tokens, use_chat_template) for p in prompts[start:start + size]]
            input_ids, attn = (x.to(device) for x in _left_padded(ids, pad))
            embeds = None
            if prefix_embeds is not None:
                embeds, attn = _with_prefix(model, input_ids, attn, prefix_embeds[start:start + len(ids)].to(device))
            gen = _decode(model, input_ids, attn, embeds, fast=fast, max_new_tokens=max_new_tokens,
                          eos=tok.eos_token_id, pad=pad, sampling=sampling)
            texts += tok.batch_decode(gen, skip_special_tokens=True)
    model.train(was_training)
    return [t.strip() for t in texts]


def _sampling(temperature: float, top_p: float, num_samples: int, prompts, prefix_embeds):
    """(sampling settings or None for greedy, prompts and prefixes repeated ``num_samples`` times when sampling)."""
    if temperature < 0 or not 0.0 < top_p <= 1.0 or num_samples < 1:
        raise ValueError(f"sampling needs temperature >= 0, top_p in (0, 1] and num_samples >= 1, got {temperature}, "
                         f"{top_p}, {num_samples}")
    if temperature == 0:
        if num_samples > 1:
            raise ValueError(f"num_samples {num_samples} > 1 needs temperature > 0 (greedy decoding gives one text)")
        return None, prompts, prefix_embeds
    repeated = None if prefix_embeds is None else prefix_embeds.repeat_interleave(num_samples, dim=0)
    return {"temperature": temperature, "top_p": top_p}, [p for p in prompts for _ in range(num_samples)], repeated


def _sampler(temperature: float, top_p: float):
    """(B, V) logits -> (B,) token ids drawn from softmax(logits / temperature) within the top-p nucleus."""
    def pick(logits: torch.Tensor) -> torch.Tensor:
        probs = torch.softmax(logits.float() / temperature, dim=-1)
        if top_p < 1.0:
            p, idx = probs.sort(dim=-1, descending=True)
            probs = torch.zeros_like(probs).scatter(-1, idx, p * (p.cumsum(-1) - p < top_p))
        return torch.multinomial(probs, 1)[:, 0]
    return pick


def prompt_ids(tokenizer, prompt: str, max_prompt_tokens: int, use_chat_template: bool) -> list[int]:
    """The prompt's token ids as training gives them, cut from the left to ``max_prompt_tokens`` as training cuts
    them (a leading BOS and a chat template's header and footer are kept: only the user content goes)."""
    ids, head, cuttable = tokenize_prompt_spans(tokenizer, prompt, use_chat_template=use_chat_template,
                                                protect_from=None)
    keep_first = tokenizer.bos_token_id is not None and bool(ids) and ids[0] == tokenizer.bos_token_id
    kept = truncate_prompt(ids, cuttable, max_prompt_tokens, protect_tokens=0, keep_first=keep_first,
                           keep_head=head)
    if kept is None:
        raise ValueError(f"max_prompt_tokens={max_prompt_tokens} leaves no room for the prompt's content: the chat "
                         f"template's header and footer alone take {head + len(ids) - cuttable} tokens")
    return kept


def _left_padded(ids: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, T) ids left-padded with ``pad`` and their (N, T) attention mask."""
    T = max(len(x) for x in ids)
    input_ids = torch.full((len(ids), T), pad, dtype=torch.long)
    attn = torch.zeros((len(ids), T), dtype=torch.long)
    for i, x in enumerate(ids):
        input_ids[i, T - len(x):] = torch.tensor(x)
        attn[i, T - len(x):] = 1
    return input_ids, attn


def _decode(model, input_ids, attn, embeds, *, fast: bool, max_new_tokens: int, eos: int, pad: int,
            sampling: dict | None = None):
    """(N, new) greedy tokens: the fast decoder, or ``model.generate`` (new tokens only); ``sampling``
    (temperature, top_p) samples instead."""
    if fast:
        return greedy_decode(model, attn, input_ids=None if embeds is not None else input_ids,
                             inputs_embeds=embeds, max_new_tokens=max_new_tokens, eos_token_id=eos, pad_token_id=pad,
                             next_token=None if sampling is None else _sampler(**sampling))
    how = {"do_sample": True, **sampling, "top_k": 0} if sampling else {"do_sample": False}
    common = {**how, "max_new_tokens": max_new_tokens, "pad_token_id": pad,
              "eos_token_id": eos, "use_cache": True}  # training loads set use_cache=False
    if embeds is None:
        return model.generate(input_ids=input_ids, attention_mask=attn, **common)[:, input_ids.shape[1]:]
    return model.generate(inputs_embeds=embeds, attention_mask=attn, **common)  # returns the new tokens only


def _with_prefix(model, input_ids, attn, prefix):
    """Left-padded (b, T) ids -> (b, L + T, H) embeddings [pads | prefix | prompt] and their (b, L + T) mask."""
    emb = model.get_input_embeddings()(input_ids)  # (b, T, H)
    b, T, _ = emb.shape
    L = prefix.shape[1]
    lengths = attn.sum(1).tolist()
    embeds = torch.cat([emb[:, :1].expand(b, L, -1), emb], dim=1).clone()  # pad embeddings in front
    mask = torch.zeros(b, L + T, dtype=attn.dtype, device=attn.device)
    for i, n in enumerate(lengths):
        first = T - n  # slots [T - n, T - n + L) hold the prefix, right before the prompt's n tokens
        embeds[i, first:first + L] = prefix[i].to(emb.dtype)
        embeds[i, first + L:] = emb[i, T - n:]
        mask[i, first:] = 1
    return embeds, mask
