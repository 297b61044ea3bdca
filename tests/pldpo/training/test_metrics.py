"""Ranking metrics against hand-counted pairs."""

import pytest
import torch

from pldpo.training.metrics import aggregate, ranking_metrics


def test_metrics_by_hand():
    """Rows (rank order, chosen first):
    0: (3, 2, 1)        perfect: top1 1, full 1, tau (3-0)/3 = 1, margin 1
    1: (3, 1, 2)        top1 1, full 0, pairs (0,1)+ (0,2)+ (1,2)- -> tau 1/3, margin 2
    2: (1, 2, 3)        reversed: top1 0, full 0, tau -1, margin -1
    3: (2, 5, pad)      one pair discordant: tau -1, margin -3 (pad ignored)
    4: (1, 1, 0)        tie between chosen and next: top1 0, tau (2-0)/3, margin 0
    """
    rewards = torch.tensor([[3.0, 2, 1], [3, 1, 2], [1, 2, 3], [2, 5, 99], [1, 1, 0]])
    mask = torch.ones(5, 3, dtype=torch.bool)
    mask[3, 2] = False
    m = ranking_metrics(rewards, mask)
    assert m["top1"].tolist() == [1, 1, 0, 0, 0]
    assert m["full_order"].tolist() == [1, 0, 0, 0, 0]
    assert m["kendall_tau"].tolist() == pytest.approx([1, 1 / 3, -1, -1, 2 / 3])
    assert m["margin"].tolist() == pytest.approx([1, 2, -1, -3, 0])


def test_margin_uses_next_real_candidate():
    rewards = torch.tensor([[2.0, 7.0, 1.0]])
    mask = torch.tensor([[True, False, True]])
    assert ranking_metrics(rewards, mask)["margin"].item() == pytest.approx(1.0)
    assert ranking_metrics(rewards, mask)["top1"].item() == 1.0


def test_aggregate_per_group():
    m = {"top1": torch.tensor([1.0, 0.0, 1.0, 1.0])}
    out = aggregate(m, ["turn", "turn", "normal", "normal"])
    assert out["all"]["top1"] == pytest.approx(0.75)
    assert out["turn"] == {"top1": 0.5, "n": 2.0}
    assert out["normal"]["top1"] == 1.0
    with pytest.raises(ValueError, match="groups"):
        aggregate(m, ["turn"])
