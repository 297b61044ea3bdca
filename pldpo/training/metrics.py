"""Ranking metrics of implicit rewards against the expert ranking (DESIGN §2).

All functions take (B, M) rewards in rank order (index 0 = chosen, then
rejected by increasing risk) and an optional (B, M) bool mask of real
candidates, and return per-sample (B,) float tensors so they can be averaged
overall or per scene type with :func:`aggregate`.

- ``top1``: 1 if the chosen candidate's reward is strictly the highest.
- ``full_order``: 1 if rewards strictly decrease along the rank order.
- ``kendall_tau``: τ-a between reward order and rank order over real pairs,
  ``(concordant − discordant) / n_pairs``; a tied pair counts as neither.
- ``margin``: reward of the chosen minus reward of the next real candidate (``r_1 − r_2``).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import torch

__all__ = ["ranking_metrics", "aggregate"]


def ranking_metrics(rewards: torch.Tensor, mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per-sample ranking metrics; see the module docstring for definitions."""
    if rewards.dim() != 2:
        raise ValueError(f"rewards must be (B, M), got shape {tuple(rewards.shape)}")
    rewards = rewards.detach().to(torch.float64)
    B, M = rewards.shape
    if mask is None:
        mask = torch.ones(B, M, dtype=torch.bool, device=rewards.device)
    elif mask.shape != rewards.shape:
        raise ValueError(f"mask must match rewards {tuple(rewards.shape)}, got {tuple(mask.shape)}")
    mask = mask.to(torch.bool)
    if M < 2:
        raise ValueError("ranking metrics need at least two candidates (M >= 2)")

    # pairs (i, j) with i ranked before j, both real: (B, M, M)
    upper = torch.triu(torch.ones(M, M, dtype=torch.bool, device=rewards.device), diagonal=1)
    pair = upper[None] & mask[:, :, None] & mask[:, None, :]
    diff = rewards[:, :, None] - rewards[:, None, :]  # r_i - r_j
    concordant = (pair & (diff > 0)).sum(dim=(1, 2))
    discordant = (pair & (diff < 0)).sum(dim=(1, 2))
    n_pairs = pair.sum(dim=(1, 2)).clamp(min=1)

    first_pairs = pair[:, 0, :]  # chosen vs every other real candidate
    top1 = ((diff[:, 0, :] > 0) | ~first_pairs).all(dim=1)
    full_order = concordant == pair.sum(dim=(1, 2))

    # index of the first real candidate after the chosen one
    idx = torch.arange(M, device=rewards.device).expand(B, M)
    nxt = torch.where(mask & (idx > 0), idx, torch.full_like(idx, M)).amin(dim=1).clamp(max=M - 1)
    margin = rewards[:, 0] - rewards.gather(1, nxt[:, None]).squeeze(1)

    return {
        "top1": top1.double(),
        "full_order": full_order.double(),
        "kendall_tau": (concordant - discordant).double() / n_pairs.double(),
        "margin": margin,
    }


def aggregate(
    metrics: dict[str, torch.Tensor], groups: Sequence[str] | None = None
) -> dict[str, dict[str, float]]:
    """Means of per-sample metrics overall (key ``"all"``) and per group (e.g. scene type).

    Each group's dict also holds ``"n"``, its sample count.
    """
    names = list(metrics)
    if not names:
        return {}
    n = len(metrics[names[0]])
    rows: dict[str, list[int]] = defaultdict(list)
    rows["all"] = list(range(n))
    if groups is not None:
        if len(groups) != n:
            raise ValueError(f"groups has {len(groups)} entries, metrics have {n} samples")
        for i, g in enumerate(groups):
            rows[str(g)].append(i)
    out: dict[str, dict[str, float]] = {}
    for group, idx in rows.items():
        index = torch.tensor(idx, dtype=torch.long)
        out[group] = {name: float(torch.as_tensor(metrics[name])[index].double().mean()) for name in names}
        out[group]["n"] = float(len(idx))
    return out
