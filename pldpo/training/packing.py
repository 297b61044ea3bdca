"""Per-candidate sequence log-probs: the packed prefix-shared path and the naive padded path (DESIGN §5).

Both paths return the same :class:`SequenceLogps` — per-candidate summed
log-probs ``log π(y_c | x) = Σ_k log π(y_c,k | x, y_c,<k)`` as (B, M), token
counts (B, M), the (B, M) mask of real candidates, and the flat per-token
log-probs in the canonical order (sample, candidate, token) — so the naive
path is the reference implementation the packed one is tested against.

Packed row of one sample (one row per sample, right-padded to the batch's T)::

    tokens    [ prefix? | p0 p1 … p(P-1) | c1,0 … c1,R1-1 | c2,0 … | … | pad … ]
    segment     0 …       0 …               1 …              2 …          -1
    position    0 …       0 … P-1           P … P+R1-1       P … P+R2-1   0

* position ids restart at ``P`` (prefix + prompt length) for every candidate;
* the 4D **additive float** mask (B, 1, T, T) lets token i see token j iff
  ``j ≤ i`` and (j is in the prompt, or j is in i's own candidate); a pad
  token sees only itself (keeps softmax finite). A boolean 4D mask is silently
  wrong with eager attention in transformers, so the mask is 0 / dtype-min in
  the compute dtype;
* the logit for token k of candidate c is read at the previous position of the
  same segment, i.e. the last prompt token for k = 0.

Tokens per sample fall from M·(P+R) (naive) to P + Σ_c R_c (packed).

``prefix_embeds`` (B, L, H) is the hook for a per-sample prefix of embeddings
placed before the prompt (a VLA encoder's visual tokens): it occupies the first
L slots of every packed row, shared by all candidates exactly like the prompt.
Pack with ``prefix_len=L``; the slots hold ``pad_id`` and their embeddings are
replaced by ``prefix_embeds``. The naive path (``pad_samples(..., prefix_len=L)``)
repeats the sample's prefix in front of each of its candidate rows, so a visual
prefix is encoded once per sample and shared by all M candidates in both layouts
(and by the reference pass, which reuses the batch); ``pldpo.training.vision`` builds it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = [
    "SequenceLogps",
    "PackedBatch",
    "NaiveBatch",
    "pack_samples",
    "pad_samples",
    "collate",
    "additive_mask",
    "forward_packed",
    "forward_naive",
    "forward_logps",
]


@dataclass
class SequenceLogps:
    """Per-candidate log-probs of a batch."""

    #: (B, M) float32, summed log-prob of each candidate's tokens (0 at padded candidates)
    logps: torch.Tensor
    #: (B, M) long, completion tokens per candidate (0 at padded candidates)
    token_counts: torch.Tensor
    #: (B, M) bool, True for real candidates
    mask: torch.Tensor
    #: (N,) float32, per-token log-probs in (sample, candidate, token) order
    token_logps: torch.Tensor


class _Batch:
    def to(self, device):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                setattr(self, f.name, v.to(device))
        return self


@dataclass
class PackedBatch(_Batch):
    """One packed row per sample (see the module docstring)."""

    input_ids: torch.Tensor  # (B, T) long
    position_ids: torch.Tensor  # (B, T) long
    segment_ids: torch.Tensor  # (B, T) long: 0 prefix/prompt, c+1 candidate c, -1 padding
    target_ids: torch.Tensor  # (N,) long, completion tokens in canonical order
    pred_index: torch.Tensor  # (N,) long, flat index b*T + t of the logit predicting each target
    cand_index: torch.Tensor  # (N,) long, flat index b*M + c of each target's candidate
    token_counts: torch.Tensor  # (B, M) long
    mask: torch.Tensor  # (B, M) bool
    beta: torch.Tensor  # (B,) float32
    num_tokens: int  # real (non-pad) tokens in the batch
    prefix_len: int = 0  # slots reserved for prefix embeddings at the start of each row


@dataclass
class NaiveBatch(_Batch):
    """One right-padded row ``[prompt | candidate]`` per real candidate (the reference path)."""

    input_ids: torch.Tensor  # (K, T) long, K = number of real candidates in the batch
    attention_mask: torch.Tensor  # (K, T) long
    target_ids: torch.Tensor  # (N,) long
    pred_index: torch.Tensor  # (N,) long, flat index row*T + t
    cand_index: torch.Tensor  # (N,) long, flat index b*M + c
    token_counts: torch.Tensor  # (B, M) long
    mask: torch.Tensor  # (B, M) bool
    beta: torch.Tensor  # (B,) float32
    num_tokens: int
    prefix_len: int = 0  # slots reserved for prefix embeddings at the start of each row
    sample_index: torch.Tensor | None = None  # (K,) long, the sample b of each row (repeats its prefix)


def _targets(samples, M):
    """Canonical (sample, candidate, token) order of targets and their candidate slots."""
    targets, cand, counts = [], [], torch.zeros(len(samples), M, dtype=torch.long)
    for b, s in enumerate(samples):
        for c, ids in enumerate(s.completion_ids):
            targets.extend(ids)
            cand.extend([b * M + c] * len(ids))
            counts[b, c] = len(ids)
    return torch.tensor(targets, dtype=torch.long), torch.tensor(cand, dtype=torch.long), counts


def pack_samples(samples, pad_id: int, *, prefix_len: int = 0) -> PackedBatch:
    """Packed prefix-shared rows for ``samples`` (objects with ``prompt_ids``, ``completion_ids``, ``beta``)."""
    B = len(samples)
    M = max(s.num_candidates for s in samples)
    lengths = [prefix_len + len(s.prompt_ids) + sum(len(c) for c in s.completion_ids) for s in samples]
    T = max(lengths)
    input_ids = torch.full((B, T), pad_id, dtype=torch.long)
    position_ids = torch.zeros((B, T), dtype=torch.long)
    segment_ids = torch.full((B, T), -1, dtype=torch.long)
    pred = []
    for b, s in enumerate(samples):
        P = prefix_len + len(s.prompt_ids)
        input_ids[b, prefix_len:P] = torch.tensor(s.prompt_ids, dtype=torch.long)
        position_ids[b, :P] = torch.arange(P)
        segment_ids[b, :P] = 0
        start = P
        for c, ids in enumerate(s.completion_ids):
            R = len(ids)
            input_ids[b, start:start + R] = torch.tensor(ids, dtype=torch.long)
            position_ids[b, start:start + R] = torch.arange(P, P + R)
            segment_ids[b, start:start + R] = c + 1
            # token k is predicted at position start+k-1 of its segment; k = 0 by the last prompt token
            pred.append(b * T + P - 1)
            pred.extend(b * T + start + k - 1 for k in range(1, R))
            start += R
    targets, cand, counts = _targets(samples, M)
    return PackedBatch(
        input_ids=input_ids, position_ids=position_ids, segment_ids=segment_ids,
        target_ids=targets, pred_index=torch.tensor(pred, dtype=torch.long), cand_index=cand,
        token_counts=counts, mask=counts > 0, beta=torch.tensor([s.beta for s in samples], dtype=torch.float32),
        num_tokens=sum(lengths), prefix_len=prefix_len,
    )


def pad_samples(samples, pad_id: int, *, prefix_len: int = 0) -> NaiveBatch:
    """Naive padded rows ``[prefix? | prompt | candidate]``, one per real candidate, right-padded."""
    M = max(s.num_candidates for s in samples)
    rows = [(b, s.prompt_ids, ids) for b, s in enumerate(samples) for ids in s.completion_ids]
    T = prefix_len + max(len(p) + len(c) for _, p, c in rows)
    input_ids = torch.full((len(rows), T), pad_id, dtype=torch.long)
    attention_mask = torch.zeros((len(rows), T), dtype=torch.long)
    pred = []
    for r, (_, p, c) in enumerate(rows):
        P = prefix_len + len(p)
        input_ids[r, prefix_len:P + len(c)] = torch.tensor(list(p) + list(c), dtype=torch.long)
        attention_mask[r, :P + len(c)] = 1
        pred.extend(r * T + P + k - 1 for k in range(len(c)))
    targets, cand, counts = _targets(samples, M)
    return NaiveBatch(
        input_ids=input_ids, attention_mask=attention_mask, target_ids=targets,
        pred_index=torch.tensor(pred, dtype=torch.long), cand_index=cand, token_counts=counts, mask=counts > 0,
        beta=torch.tensor([s.beta for s in samples], dtype=torch.float32),
        num_tokens=int(attention_mask.sum()), prefix_len=prefix_len,
        sample_index=torch.tensor([b for b, _, _ in rows], dtype=torch.long),
    )


def collate(samples, pad_id: int, *, packed: bool = True, prefix_len: int = 0) -> PackedBatch | NaiveBatch:
    """The batch layout the trainer feeds to :func:`forward_logps` (``prefix_len`` slots for a visual prefix)."""
    if packed:
        return pack_samples(samples, pad_id, prefix_len=prefix_len)
    return pad_samples(samples, pad_id, prefix_len=prefix_len)


def _compute_dtype(model, device: torch.device) -> torch.dtype:
    if torch.is_autocast_enabled(device.type):
        return torch.get_autocast_dtype(device.type)
    for p in model.parameters():
        if p.is_floating_point():
            return p.dtype
    return torch.float32


def additive_mask(segment_ids: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, 1, T, T) additive mask: 0 where token i may attend token j, ``finfo(dtype).min`` elsewhere."""
    B, T = segment_ids.shape
    seg_i = segment_ids[:, :, None]  # (B, T, 1) query
    seg_j = segment_ids[:, None, :]  # (B, 1, T) key
    causal = torch.ones(T, T, dtype=torch.bool, device=segment_ids.device).tril()
    allowed = causal[None] & (seg_i >= 0) & ((seg_j == 0) | (seg_j == seg_i))
    allowed |= torch.eye(T, dtype=torch.bool, device=segment_ids.device)[None]  # pads see themselves
    mask = torch.zeros(B, 1, T, T, dtype=dtype, device=segment_ids.device)
    return mask.masked_fill_(~allowed[:, None], torch.finfo(dtype).min)


def _gather_logps(logits: torch.Tensor, batch, B: int, M: int) -> SequenceLogps:
    """log π of every target token from the logits at its prediction position, summed per candidate."""
    V = logits.shape[-1]
    picked = logits.reshape(-1, V).index_select(0, batch.pred_index).float()  # (N, V)
    token_logps = picked.gather(1, batch.target_ids[:, None]).squeeze(1) - torch.logsumexp(picked, dim=-1)
    logps = torch.zeros(B * M, dtype=token_logps.dtype, device=logits.device)
    logps = logps.index_add(0, batch.cand_index, token_logps).view(B, M)
    return SequenceLogps(logps=logps, token_counts=batch.token_counts, mask=batch.mask, token_logps=token_logps)


def forward_packed(model, batch: PackedBatch, *, prefix_embeds: torch.Tensor | None = None) -> SequenceLogps:
    """Per-candidate log-probs from one forward of the packed rows."""
    device = batch.input_ids.device
    B, T = batch.input_ids.shape
    M = batch.mask.shape[1]
    mask = additive_mask(batch.segment_ids, _compute_dtype(model, device))
    kwargs = _model_inputs(model, batch, prefix_embeds, B)
    out = model(**kwargs, attention_mask=mask, position_ids=batch.position_ids, use_cache=False)
    return _gather_logps(out.logits, batch, B, M)


def _model_inputs(model, batch, prefix_embeds: torch.Tensor | None, B: int, rows: torch.Tensor | None = None) -> dict:
    """``input_ids``, or ``inputs_embeds`` with the first ``prefix_len`` slots replaced by ``prefix_embeds``
    (B, L, H); ``rows`` (K,) picks the sample of each row (the naive layout repeats a prefix per candidate)."""
    if not batch.prefix_len:
        if prefix_embeds is not None:
            raise ValueError("prefix_embeds given but the batch was packed with prefix_len=0")
        return {"input_ids": batch.input_ids}
    if prefix_embeds is None or prefix_embeds.shape[:2] != (B, batch.prefix_len):
        got = None if prefix_embeds is None else tuple(prefix_embeds.shape)
        raise ValueError(f"batch reserves {batch.prefix_len} prefix slots: pass prefix_embeds of shape "
                         f"({B}, {batch.prefix_len}, hidden), got {got}")
    embeds = getattr(model, "module", model).get_input_embeddings()(batch.input_ids)  # (rows, T, H); DDP unwrapped
    prefix = prefix_embeds if rows is None else prefix_embeds.index_select(0, rows)  # (rows, L, H)
    return {"inputs_embeds": torch.cat([prefix.to(embeds.dtype), embeds[:, batch.prefix_len:]], dim=1)}


def forward_naive(model, batch: NaiveBatch, *, prefix_embeds: torch.Tensor | None = None) -> SequenceLogps:
    """Per-candidate log-probs from the naive padded batch (the reference implementation); ``prefix_embeds``
    (B, L, H) is repeated in front of each of the sample's candidate rows."""
    B, M = batch.mask.shape
    rows = batch.sample_index.to(batch.input_ids.device) if batch.prefix_len else None
    kwargs = _model_inputs(model, batch, prefix_embeds, B, rows)
    out = model(**kwargs, attention_mask=batch.attention_mask, use_cache=False)
    return _gather_logps(out.logits, batch, B, M)


def forward_logps(model, batch: PackedBatch | NaiveBatch, *, prefix_embeds: torch.Tensor | None = None) -> SequenceLogps:
    """Dispatch on the batch layout; ``prefix_embeds`` (B, L, H) fills the batch's ``prefix_len`` slots."""
    if isinstance(batch, PackedBatch):
        return forward_packed(model, batch, prefix_embeds=prefix_embeds)
    return forward_naive(model, batch, prefix_embeds=prefix_embeds)
