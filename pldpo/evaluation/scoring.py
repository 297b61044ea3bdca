"""Log-probs of candidate actions under a trained policy and its reference (for offline evaluation).

"Score" elsewhere is a rollout's risk (``data_gen``) or a route's driving score (``pldpo.evaluation.leaderboard``);
here the quantities are log-probs, so the function is ``candidate_logps``.

    from pldpo.policy import load_policy
    from pldpo.evaluation.scoring import candidate_logps
    model, tok = load_policy("runs/tiny", adapter_dir="runs/pldpo/adapter")
    policy, ref, counts, mask = candidate_logps(model, tok, prompts, candidates, max_length=1024, batch_size=8)
    rewards = beta * (policy - ref)          # (B, M) implicit rewards, as in training

``candidate_logps(model, tokenizer, prompts: list[str], candidates: list[list[str]], *, max_length: int,
batch_size: int = 8, packed: bool = True, use_chat_template: bool = False,
protect_prompt_tokens: int = 32) -> (policy_logps (B, M), ref_logps (B, M), token_counts (B, M), mask (B, M))``

* candidates of one prompt are in rank order (index 0 = chosen), any number
  ≥ 1, ragged across prompts (``mask`` is False at padded slots, where
  log-probs and counts are 0);
* tokenisation and left-truncation of the prompt are exactly the trainer's
  (completion + EOS, DESIGN §5); a prompt + candidates that cannot fit in
  ``max_length`` raises ``ValueError`` naming the prompt index;
* policy = adapter enabled, reference = the same model inside
  ``disable_adapter()`` (a model without an adapter is its own reference, so
  ``ref_logps == policy_logps``);
* tensors are float32 / long / bool on the CPU, computed under ``torch.no_grad()``.
"""

from __future__ import annotations

import torch

from pldpo.training.config import DataConfig
from pldpo.training.data import Sample, tokenize_prompt_spans, truncate_prompt
from pldpo.training.model import reference_mode
from pldpo.training.packing import collate, forward_logps

__all__ = ["candidate_logps", "tokenize_candidates"]


def tokenize_candidates(tokenizer, prompts, candidates, *, max_length: int, use_chat_template: bool = False,
                        protect_prompt_tokens: int = DataConfig.protect_prompt_tokens) -> list[Sample]:
    """Samples (β = 1) for ``prompts`` and their candidate lists, with the trainer's truncation rules."""
    if len(prompts) != len(candidates):
        raise ValueError(f"{len(prompts)} prompts but {len(candidates)} candidate lists")
    eos, bos = tokenizer.eos_token_id, tokenizer.bos_token_id
    samples = []
    for i, (prompt, cands) in enumerate(zip(prompts, candidates)):
        if not cands:
            raise ValueError(f"prompt {i} has no candidates")
        completions = [tokenizer(c, add_special_tokens=False)["input_ids"] + [eos] for c in cands]
        ids, head, cuttable = tokenize_prompt_spans(tokenizer, prompt, use_chat_template=use_chat_template,
                                                    protect_from=None)
        kept = truncate_prompt(ids, cuttable, max_length - sum(len(c) for c in completions),
                               protect_tokens=protect_prompt_tokens,
                               keep_first=bos is not None and bool(ids) and ids[0] == bos, keep_head=head)
        if kept is None:
            raise ValueError(f"prompt {i}: prompt + candidates do not fit in max_length={max_length}")
        samples.append(Sample(id=str(i), scene_type="", beta=1.0, prompt_ids=kept, completion_ids=completions,
                              prompt_tokens_cut=len(ids) - len(kept)))
    return samples


@torch.no_grad()
def candidate_logps(model, tokenizer, prompts, candidates, *, max_length: int, batch_size: int = 8,
                    packed: bool = True, use_chat_template: bool = False,
                    protect_prompt_tokens: int = DataConfig.protect_prompt_tokens, prefix=None, ref_prefix=None):
    """Summed log-probs of every candidate under the policy and the reference; see the module docstring.

    ``prefix`` (B, L, H), one visual prefix per prompt, fills the first L slots of the sample's row, shared by
    all its candidates (packed) or repeated before each (naive), as in training; the L slots count against
    ``max_length``. The reference gets ``ref_prefix`` (default: the same prefix)."""
    L = 0 if prefix is None else prefix.shape[1]
    ref_prefix = prefix if ref_prefix is None else ref_prefix
    samples = tokenize_candidates(tokenizer, prompts, candidates, max_length=max_length - L,
                                  use_chat_template=use_chat_template, protect_prompt_tokens=protect_prompt_tokens)
    M = max(s.num_candidates for s in samples)
    B = len(samples)
    policy = torch.zeros(B, M)
    ref = torch.zeros(B, M)
    counts = torch.zeros(B, M, dtype=torch.long)
    mask = torch.zeros(B, M, dtype=torch.bool)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    for start in range(0, B, batch_size):
        chunk = samples[start:start + batch_size]
        sl = slice(start, start + len(chunk))
        batch = collate(chunk, tokenizer.pad_token_id, packed=packed, prefix_len=L).to(device)
        m = batch.mask.shape[1]
        embeds = None if prefix is None else prefix[sl].to(device)  # (b, L, H): once per row
        out = forward_logps(model, batch, prefix_embeds=embeds)
        with reference_mode(model):
            out_ref = forward_logps(model, batch, prefix_embeds=None if prefix is None else ref_prefix[sl].to(device))
        policy[sl, :m] = out.logps.float().cpu()
        ref[sl, :m] = out_ref.logps.float().cpu()
        counts[sl, :m] = out.token_counts.cpu()
        mask[sl, :m] = out.mask.cpu()
    model.train(was_training)
    return policy, ref, counts, mask
