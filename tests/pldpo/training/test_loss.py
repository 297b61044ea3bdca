"""The PL-DPO-NLL loss contract (DESIGN §2), checked against numbers worked by hand."""

import itertools
import math

import pytest
import torch

from pldpo.training.loss import dpo_pairs_loss, pl_dpo_loss, reference_pl_loss


def _logps(r):
    """Policy/ref log-probs whose difference is exactly r (ref = -2 everywhere)."""
    r = torch.tensor(r, dtype=torch.float64)
    return r - 2.0, torch.full_like(r, -2.0)


def test_three_candidates_by_hand():
    """r = (1, -1, -2), β = 1.

    term 1: log(e^1 + e^-1 + e^-2) - 1 = log(1 + e^-2 + e^-3) = log(1.185122) = 0.169846
    term 2: log(e^-1 + e^-2) + 1      = log(1 + e^-1)        = log(1.367879) = 0.313262
    term 3: log(e^-2) + 2 = 0
    L_PL = 0.483108
    """
    pol, ref = _logps([[1.0, -1.0, -2.0]])
    out = pl_dpo_loss(pol, ref, 1.0)
    assert out.pl_loss.item() == pytest.approx(0.483108, abs=1e-6)
    assert reference_pl_loss([1.0, -1.0, -2.0], 1.0) == pytest.approx(0.483108, abs=1e-6)


def test_four_candidates_by_hand():
    """r = (0.5, 0, -0.5, -1), β = 2, so β r = (1, 0, -1, -2).

    term 1: log(1 + e^-1 + e^-2 + e^-3) = log(1.553001) = 0.440190
    term 2: log(1 + e^-1 + e^-2)        = log(1.503215) = 0.407606
    term 3: log(1 + e^-1)               = log(1.367879) = 0.313262
    term 4: 0
    L_PL = 1.161057
    """
    pol, ref = _logps([[0.5, 0.0, -0.5, -1.0]])
    out = pl_dpo_loss(pol, ref, 2.0)
    assert out.pl_loss.item() == pytest.approx(1.161057, abs=1e-6)
    assert reference_pl_loss([0.5, 0.0, -0.5, -1.0], 2.0) == pytest.approx(1.161057, abs=1e-6)
    assert out.rewards.tolist() == [[1.0, 0.0, -1.0, -2.0]]


def test_two_candidates_is_dpo():
    """M = 2: r = (0.3, -0.2), β = 0.5 -> -log σ(0.5 · 0.5) = log(1 + e^-0.25) = 0.575939."""
    pol, ref = _logps([[0.3, -0.2]])
    out = pl_dpo_loss(pol, ref, 0.5)
    expected = -torch.nn.functional.logsigmoid(torch.tensor(0.25, dtype=torch.float64)).item()
    assert out.pl_loss.item() == pytest.approx(expected, abs=1e-9)
    assert out.pl_loss.item() == pytest.approx(0.575939, abs=1e-6)
    assert dpo_pairs_loss(pol, ref, 0.5).pl_loss.item() == pytest.approx(expected, abs=1e-9)


def test_per_sample_beta_and_nll_weight():
    """Sample 0: r = (2, 1, -1), β = 0.5 -> β r = (1, 0.5, -0.5)
         term 1: log(1 + e^-0.5 + e^-1.5) = log(1.829660) = 0.604130
         term 2: log(1 + e^-1)            = 0.313262            -> L_PL = 0.917392
       Sample 1: r = (0.2, 0.4), β = 0.35 -> log(1 + e^{0.35·0.2}) = log(2.072508) = 0.728760
       chosen NLL (1.5, 2.0), λ = 0.1 -> loss = (1.067392, 0.928760)
    """
    pol = torch.tensor([[2.0, 1.0, -1.0], [0.2, 0.4, 0.0]], dtype=torch.float64)
    ref = torch.zeros_like(pol)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    out = pl_dpo_loss(pol, ref, torch.tensor([0.5, 0.35]), mask=mask,
                      chosen_nll=torch.tensor([1.5, 2.0], dtype=torch.float64), nll_weight=0.1)
    assert out.pl_loss.tolist() == pytest.approx([0.917392, 0.728760], abs=1e-6)
    assert out.nll_loss.tolist() == pytest.approx([1.5, 2.0])
    assert out.loss.tolist() == pytest.approx([1.067392, 0.928760], abs=1e-6)
    assert out.rewards[1, 2].item() == 0.0  # padded slot


def test_masked_batch_equals_unpadded_samples():
    torch.manual_seed(0)
    samples = [torch.randn(2, 4), torch.randn(2, 2), torch.randn(2, 3), torch.randn(2, 1)]
    betas = [0.35, 0.12, 0.25, 0.2]
    B, M = len(samples), 4
    pol = torch.full((B, M), float("nan"))  # padding holds garbage, it must not matter
    ref = torch.full((B, M), float("nan"))
    mask = torch.zeros(B, M, dtype=torch.bool)
    for b, s in enumerate(samples):
        m = s.shape[1]
        pol[b, :m], ref[b, :m], mask[b, :m] = s[0], s[1], True
    batched = pl_dpo_loss(pol, ref, torch.tensor(betas), mask=mask).pl_loss
    for b, s in enumerate(samples):
        single = pl_dpo_loss(s[0:1], s[1:2], betas[b]).pl_loss
        assert batched[b].item() == pytest.approx(single.item(), abs=1e-6)
        assert batched[b].item() == pytest.approx(reference_pl_loss((s[0] - s[1]).tolist(), betas[b]), abs=1e-5)
    assert batched[3].item() == 0.0  # one real candidate contributes nothing


def test_non_contiguous_mask():
    """A padded slot in the middle is skipped: (r1, pad, r3) == (r1, r3)."""
    pol = torch.tensor([[1.0, 123.0, -1.0]])
    mask = torch.tensor([[True, False, True]])
    out = pl_dpo_loss(pol, torch.zeros_like(pol), 1.0, mask=mask)
    assert out.pl_loss.item() == pytest.approx(reference_pl_loss([1.0, -1.0], 1.0), abs=1e-6)


def test_loss_is_lowest_in_rank_order():
    values = [1.0, 0.0, -1.0, -2.0]
    losses = {p: reference_pl_loss(p, 1.0) for p in itertools.permutations(values)}
    best = min(losses, key=losses.get)
    assert list(best) == values
    pol = torch.tensor(list(losses), dtype=torch.float64)
    out = pl_dpo_loss(pol, torch.zeros_like(pol), 1.0).pl_loss
    assert out.argmin().item() == list(losses).index(tuple(values))
    assert out.tolist() == pytest.approx(list(losses.values()), abs=1e-9)


def test_large_magnitude_is_finite_and_exact():
    """|β r| = 1e4: right order costs ~0, reversed order costs the gaps exactly."""
    pol = torch.tensor([[1e4, 0.0, -1e4], [-1e4, 0.0, 1e4]])
    out = pl_dpo_loss(pol, torch.zeros_like(pol), 1.0)
    assert torch.isfinite(out.loss).all()
    assert out.pl_loss[0].item() == pytest.approx(0.0, abs=1e-3)
    # reversed: term1 = 2e4, term2 = 1e4
    assert out.pl_loss[1].item() == pytest.approx(3e4, rel=1e-6)
    pol.requires_grad_(True)
    pl_dpo_loss(pol, torch.zeros_like(pol), 1.0).loss.sum().backward()
    assert torch.isfinite(pol.grad).all()


def test_bf16_inputs_compute_in_float32():
    pol = torch.tensor([[-1.0, -3.0, -4.0]], dtype=torch.bfloat16)
    ref = torch.full_like(pol, -2.0)
    out = pl_dpo_loss(pol, ref, 1.0)
    assert out.loss.dtype == torch.float32
    assert out.pl_loss.item() == pytest.approx(0.483108, abs=1e-5)


def test_gradcheck_float64():
    torch.manual_seed(1)
    pol = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    ref = torch.randn(3, 4, dtype=torch.float64)
    nll = torch.rand(3, dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 1, 1]], dtype=torch.bool)
    beta = torch.tensor([0.35, 0.12, 0.25], dtype=torch.float64)
    for fn in (pl_dpo_loss, dpo_pairs_loss):
        assert torch.autograd.gradcheck(
            lambda p, n, fn=fn: fn(p, ref, beta, mask=mask, chosen_nll=n, nll_weight=0.1).loss, (pol, nll)
        )


def test_gradient_of_dpo_by_hand():
    """M = 2, β = 1, r = (0, 0): dL/dr1 = -σ(0) = -0.5, dL/dr2 = +0.5."""
    pol = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    pl_dpo_loss(pol, torch.zeros(1, 2, dtype=torch.float64), 1.0).loss.sum().backward()
    assert pol.grad[0].tolist() == pytest.approx([-0.5, 0.5])


def test_pairs_loss_by_hand():
    """β r = (1, 0, -1): pairs mean = (log(1 + e^-1) + log(1 + e^-2)) / 2 = (0.313262 + 0.126928) / 2."""
    pol = torch.tensor([[1.0, 0.0, -1.0]])
    out = dpo_pairs_loss(pol, torch.zeros_like(pol), 1.0)
    assert out.pl_loss.item() == pytest.approx((0.313262 + 0.126928) / 2, abs=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(policy_logps=torch.zeros(2, 3), ref_logps=torch.zeros(2, 4), beta=0.1), "both be"),
        (dict(policy_logps=torch.zeros(3), ref_logps=torch.zeros(3), beta=0.1), "both be"),
        (dict(policy_logps=torch.zeros(2, 3), ref_logps=torch.zeros(2, 3), beta=torch.ones(3)), "beta must"),
        (dict(policy_logps=torch.zeros(2, 3), ref_logps=torch.zeros(2, 3), beta=0.0), "> 0"),
        (dict(policy_logps=torch.tensor([[0.0, float("inf")]]), ref_logps=torch.zeros(1, 2), beta=0.1), "non-finite"),
        (dict(policy_logps=torch.zeros(1, 2), ref_logps=torch.zeros(1, 2), beta=0.1,
              mask=torch.tensor([[False, True]])), "chosen"),
        (dict(policy_logps=torch.zeros(1, 2), ref_logps=torch.zeros(1, 2), beta=0.1,
              mask=torch.ones(2, 2, dtype=torch.bool)), "mask must"),
        (dict(policy_logps=torch.zeros(1, 2), ref_logps=torch.zeros(1, 2), beta=0.1,
              chosen_nll=torch.zeros(2)), "chosen_nll"),
    ],
)
def test_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        pl_dpo_loss(**kwargs)


def test_reference_matches_tensor_version_randomly():
    g = torch.Generator().manual_seed(3)
    for _ in range(20):
        m = int(torch.randint(2, 6, (1,), generator=g))
        r = (torch.randn(m, generator=g, dtype=torch.float64) * 5).tolist()
        beta = float(torch.rand(1, generator=g)) + 0.05
        t = pl_dpo_loss(torch.tensor([r], dtype=torch.float64), torch.zeros(1, m, dtype=torch.float64), beta)
        assert t.pl_loss.item() == pytest.approx(reference_pl_loss(r, beta), rel=1e-9, abs=1e-12)
        assert math.isfinite(t.loss.item())
