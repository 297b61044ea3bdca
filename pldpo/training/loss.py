r"""Listwise Plackett-Luce DPO loss with an NLL term (the public contract, DESIGN §2).

For one sample with candidates :math:`y_{(1)}, \dots, y_{(M)}` in rank order
(index 0 = the expert's chosen action, then rejected actions by increasing
risk) and implicit rewards

.. math::

    r_i = \log \pi_\theta(y_{(i)} \mid x) - \log \pi_{ref}(y_{(i)} \mid x)

(log-probs summed over completion tokens), the loss is

.. math::

    L_{PL}  = -\sum_{i=1}^{M} \log \frac{\exp(\beta r_i)}{\sum_{j=i}^{M} \exp(\beta r_j)}
            = \sum_{i=1}^{M} \Big[ \operatorname{LSE}_{j \ge i}(\beta r_j) - \beta r_i \Big]

    L = L_{PL} + \lambda \, L_{NLL}, \qquad L_{NLL} = -\log \pi_\theta(y_{(1)} \mid x)

With M = 2 this is exactly DPO, :math:`-\log\sigma(\beta (r_1 - r_2))`.
The last term of the sum (i = M) is always 0, and a sample with a single real
candidate contributes 0.

Everything is computed in float32 (float64 stays float64) whatever the input
dtype, through a reverse ``logcumsumexp``, so the loss is finite for any
finite input, including :math:`|\beta r|` in the thousands. Padded candidates
(``mask`` False) take no part in any numerator or denominator: they are
replaced by a value so far below every real reward that ``exp`` of the gap is
exactly zero in float32 and float64.

Example (worked by hand in docs/loss.md and ``tests/pldpo/training/test_loss.py``)::

    >>> import torch
    >>> from pldpo.training.loss import pl_dpo_loss
    >>> out = pl_dpo_loss(torch.tensor([[-1.0, -3.0, -4.0]]), torch.tensor([[-2.0, -2.0, -2.0]]), 1.0)
    >>> round(out.pl_loss.item(), 4)   # r = (1, -1, -2)
    0.4831
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["PLDPOLossOutput", "pl_dpo_loss", "dpo_pairs_loss", "reference_pl_loss"]

#: gap below the smallest real reward given to padded slots; exp(-_PAD_GAP) == 0 in float64
_PAD_GAP = 1.0e4


@dataclass
class PLDPOLossOutput:
    """Per-sample terms of the loss; the caller reduces over the batch (usually ``.loss.mean()``)."""

    #: (B,) pl_loss + nll_weight * nll_loss
    loss: torch.Tensor
    #: (B,) listwise (or pairwise) preference term
    pl_loss: torch.Tensor
    #: (B,) chosen NLL as given (unweighted); zeros when no NLL was given
    nll_loss: torch.Tensor
    #: (B, M) β·r, detached; 0 at padded slots
    rewards: torch.Tensor


def _prepare(policy_logps, ref_logps, beta, mask, chosen_nll):
    """Check the contract and return (z = β·r, mask, nll) in the compute dtype."""
    if not (isinstance(policy_logps, torch.Tensor) and isinstance(ref_logps, torch.Tensor)):
        raise ValueError("policy_logps and ref_logps must be torch tensors of shape (B, M)")
    if policy_logps.dim() != 2 or policy_logps.shape != ref_logps.shape:
        raise ValueError(
            f"policy_logps and ref_logps must both be (B, M); got {tuple(policy_logps.shape)} "
            f"and {tuple(ref_logps.shape)}"
        )
    B, M = policy_logps.shape
    if M < 1:
        raise ValueError("need at least one candidate per sample (M >= 1)")
    dtype = torch.promote_types(policy_logps.dtype, torch.float32)
    device = policy_logps.device

    if mask is None:
        mask = torch.ones(B, M, dtype=torch.bool, device=device)
    else:
        if not isinstance(mask, torch.Tensor) or mask.shape != (B, M):
            raise ValueError(f"mask must be a (B, M) = {(B, M)} tensor, got {getattr(mask, 'shape', mask)}")
        mask = mask.to(device=device, dtype=torch.bool)
        if not bool(mask[:, 0].all()):
            bad = torch.nonzero(~mask[:, 0]).flatten().tolist()
            raise ValueError(f"mask[:, 0] (the chosen candidate) must be True; False for samples {bad}")

    if isinstance(beta, torch.Tensor):
        if beta.dim() == 0:
            beta = beta.expand(B)
        if beta.shape != (B,):
            raise ValueError(f"beta must be a float or a (B,) = ({B},) tensor, got shape {tuple(beta.shape)}")
        beta_t = beta.to(device=device, dtype=dtype)
    else:
        beta_t = torch.full((B,), float(beta), device=device, dtype=dtype)
    if not bool(torch.isfinite(beta_t).all()) or bool((beta_t <= 0).any()):
        raise ValueError(f"beta must be finite and > 0, got {beta_t.tolist()}")

    policy = policy_logps.to(dtype)
    ref = ref_logps.to(dtype)
    for name, value in (("policy_logps", policy), ("ref_logps", ref)):
        bad = mask & ~torch.isfinite(value)
        if bool(bad.any()):
            raise ValueError(f"{name} has non-finite values at (sample, candidate) {torch.nonzero(bad).tolist()}")

    if chosen_nll is None:
        nll = torch.zeros(B, device=device, dtype=dtype)
    else:
        if not isinstance(chosen_nll, torch.Tensor) or chosen_nll.shape != (B,):
            raise ValueError(f"chosen_nll must be a (B,) = ({B},) tensor, got {getattr(chosen_nll, 'shape', chosen_nll)}")
        nll = chosen_nll.to(dtype)
        if not bool(torch.isfinite(nll).all()):
            raise ValueError("chosen_nll has non-finite values")

    r = torch.where(mask, policy - ref, torch.zeros((), dtype=dtype, device=device))
    z = beta_t[:, None] * r  # (B, M)
    return z, mask, nll


def _finish(pl, nll, nll_weight, z, mask) -> PLDPOLossOutput:
    if not math.isfinite(nll_weight) or nll_weight < 0:
        raise ValueError(f"nll_weight must be finite and >= 0, got {nll_weight}")
    rewards = torch.where(mask, z, torch.zeros((), dtype=z.dtype, device=z.device)).detach()
    return PLDPOLossOutput(loss=pl + nll_weight * nll, pl_loss=pl, nll_loss=nll, rewards=rewards)


def pl_dpo_loss(
    policy_logps: torch.Tensor,
    ref_logps: torch.Tensor,
    beta: float | torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    chosen_nll: torch.Tensor | None = None,
    nll_weight: float = 0.0,
) -> PLDPOLossOutput:
    r"""Listwise Plackett-Luce DPO + λ·NLL, per sample.

    ``L_PL = Σ_i [ logsumexp_{j≥i, real} β r_j − β r_i ]`` over real candidates i,
    ``L = L_PL + nll_weight · chosen_nll``.

    Args:
        policy_logps: (B, M) summed log-probs under the policy, rank order, index 0 = chosen.
        ref_logps: (B, M) the same under the reference policy.
        beta: float or (B,) tensor, the per-sample temperature (> 0).
        mask: (B, M) bool, False marks a padding candidate; ``mask[:, 0]`` must be True.
        chosen_nll: (B,) the chosen completion's NLL, already normalised (token mean or sum).
        nll_weight: λ, weight of the NLL term.

    Returns:
        :class:`PLDPOLossOutput` with (B,) ``loss``, ``pl_loss``, ``nll_loss`` and (B, M) ``rewards``.

    Raises:
        ValueError: on shape mismatch, a False chosen slot in ``mask``, β ≤ 0, or non-finite inputs.
    """
    z, mask, nll = _prepare(policy_logps, ref_logps, beta, mask, chosen_nll)
    # Padded slots get a value whose exp is exactly 0 next to any real one.
    real_min = torch.where(mask, z, torch.full_like(z, math.inf)).amin(dim=1, keepdim=True).detach()
    z_filled = torch.where(mask, z, real_min - _PAD_GAP)  # (B, M)
    # suffix_lse[:, i] = logsumexp_{j >= i} z_j, via a reverse cumulative logsumexp
    suffix_lse = torch.logcumsumexp(z_filled.flip(1), dim=1).flip(1)  # (B, M)
    pl = ((suffix_lse - z_filled) * mask).sum(dim=1)  # (B,)
    return _finish(pl, nll, nll_weight, z, mask)


def dpo_pairs_loss(
    policy_logps: torch.Tensor,
    ref_logps: torch.Tensor,
    beta: float | torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    chosen_nll: torch.Tensor | None = None,
    nll_weight: float = 0.0,
) -> PLDPOLossOutput:
    r"""Pairwise baseline: chosen vs each real rejected candidate, averaged per sample.

    ``L_pairs = mean_{j ≥ 2, real} −log σ(β (r_1 − r_j))`` (= softplus(β (r_j − r_1)));
    what a pairwise DPO trainer optimises when a ranking is fed to it as pairs.
    Same arguments and return as :func:`pl_dpo_loss`; a sample with no real
    rejected candidate contributes 0. With M = 2 both losses are identical.
    """
    z, mask, nll = _prepare(policy_logps, ref_logps, beta, mask, chosen_nll)
    pair_mask = mask[:, 1:]  # (B, M-1)
    pair_loss = F.softplus(z[:, 1:] - z[:, :1]) * pair_mask  # (B, M-1)
    n_pairs = pair_mask.sum(dim=1).clamp(min=1)
    pl = pair_loss.sum(dim=1) / n_pairs
    return _finish(pl, nll, nll_weight, z, mask)


def reference_pl_loss(rewards: Sequence[float], beta: float) -> float:
    """Plain-Python Plackett-Luce loss of one ranking (no torch), the formula line by line.

    ``rewards`` are the implicit rewards ``r_i`` (log-ratio policy vs reference)
    in rank order, chosen first; the result is
    ``−Σ_i log( exp(β r_i) / Σ_{j≥i} exp(β r_j) )``.
    Use it to check :func:`pl_dpo_loss` against rankings computed by hand.
    """
    z = [beta * float(r) for r in rewards]
    loss = 0.0
    for i in range(len(z)):
        tail = z[i:]
        top = max(tail)  # shift for a stable log-sum-exp
        log_denominator = top + math.log(sum(math.exp(v - top) for v in tail))
        loss -= z[i] - log_denominator
    return loss
