"""Comparisons of floating-point log-probabilities that hold on any CPU.

A sequence log-prob is a sum over its completion tokens (magnitude up to ~10³ nats here), so one
float32 ulp of it is up to 6e-5 and a CPU that sums in another order moves it by a few ulps. The
tolerance therefore scales with the magnitude: |a − b| ≤ LOGP_ATOL + LOGP_RTOL · |b| (LOGP_RTOL ≈ 8
float32 ulps). Per-token log-probs (magnitude ≲ 20) take the absolute TOKEN_ATOL. Every comparison checks
that its tolerance stays below REAL_ERROR, so a real error (one token's log-prob off by 1e-3) still fails.
Exact quantities (counts, masks, token ids) are compared with ``torch.equal``, not here.
"""

from __future__ import annotations

import torch

LOGP_RTOL = 1e-6  # [-] relative, ≈ 8 float32 ulps
LOGP_ATOL = 1e-5  # [nats]
TOKEN_ATOL = 2e-5  # [nats] per-token log-probs
REAL_ERROR = 1e-3  # [nats] the smallest error these checks must still catch


def assert_logps_close(actual: torch.Tensor, expected: torch.Tensor, *, per_token: bool = False) -> None:
    """``actual`` ≈ ``expected`` up to float32 summation order (module doc); raises AssertionError otherwise."""
    rtol, atol = (0.0, TOKEN_ATOL) if per_token else (LOGP_RTOL, LOGP_ATOL)
    worst = atol + rtol * float(expected.detach().abs().max()) if expected.numel() else atol
    assert worst < REAL_ERROR, (f"log-probs of magnitude {float(expected.abs().max()):.0f} are too large for a "
                                f"tolerance that still catches a {REAL_ERROR} error (tolerance {worst:.2g})")
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=atol)
