"""Smoke test of ``benchmarks/bench_vs_trl.py``: arguments, synthetic rankings, token arithmetic (no training)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

pytest.importorskip("trl", reason="the benchmark needs the optional extra `bench` (trl)")

BENCH_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_vs_trl.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_vs_trl", BENCH_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def small(bench):
    settings = bench.BenchSettings(batch=2, steps=1, warmup=1, candidates=3, prompt_tokens=90, candidate_tokens=24)
    tokenizer = bench.build_tokenizer(settings)
    return settings, tokenizer, bench.make_rankings(tokenizer, settings)


def test_token_counts_hand_computed(bench):
    """Two rankings: P = 10 with R = (3, 2, 5), and P = 4 with R = (1, 1).

    packed: (10 + 3 + 2 + 5) = 20 and (4 + 1 + 1) = 6              -> mean 13
    naive:  (13 + 12 + 15) = 40 and (5 + 5) = 10                     -> mean 25
    pairs:  (2·10 + 3 + 2) + (2·10 + 3 + 5) = 25 + 28 = 53; 2·4 + 1 + 1 = 10 -> mean 31.5
    """
    counts = bench.token_counts([10, 4], [[3, 2, 5], [1, 1]])
    assert counts == {"packed": 13.0, "naive": 25.0, "pairs": 31.5}


def test_pairs_equal_naive_for_two_candidates(bench):
    """With M = 2 one pair is exactly the two naive rows: 2P + R1 + R2 = (P + R1) + (P + R2)."""
    counts = bench.token_counts([7, 9], [[2, 3], [4, 1]])
    assert counts["pairs"] == counts["naive"] == pytest.approx(((7 + 2) + (7 + 3) + (9 + 4) + (9 + 1)) / 2)
    assert counts["packed"] == pytest.approx(((7 + 2 + 3) + (9 + 4 + 1)) / 2)


def test_arguments_to_settings(bench):
    parser = bench.build_parser()
    defaults = bench.settings_from_args(parser.parse_args([]))
    assert defaults == bench.BenchSettings()
    assert defaults.rankings == defaults.batch * (defaults.warmup + defaults.steps)
    s = bench.settings_from_args(parser.parse_args(
        ["--hidden", "512", "--layers", "2", "--bf16", "--candidates", "3", "--prompt-tokens", "150",
         "--threads", "0"]))
    assert (s.hidden, s.layers, s.bf16, s.candidates, s.prompt_tokens, s.threads) == (512, 2, True, 3, 150, 0)
    assert s.heads == 8 and s.intermediate == 1408  # 8/3 · 512 = 1365.3 -> next multiple of 64
    with pytest.raises(ValueError, match="hidden must be a multiple of 64"):
        bench.settings_from_args(parser.parse_args(["--hidden", "100"]))
    with pytest.raises(ValueError, match="warmup must be >= 1"):
        bench.settings_from_args(parser.parse_args(["--warmup", "0"]))


def test_rankings_follow_the_schema_and_the_sizes(bench, small):
    from pldpo.training.config import DataConfig
    from pldpo.training.data import prepare_samples

    settings, tokenizer, rows = small
    assert len(rows) == settings.rankings == 4
    schema = {"id", "schema_version", "town", "route", "seed", "scene_type", "beta", "scene", "prompt", "chosen",
              "rejected", "chosen_risk", "rejected_risk", "rejected_level", "rejected_family", "risk_components",
              "action_format", "chosen_action", "rejected_actions"}
    for row in rows:
        assert set(row) == schema
        assert len(row["rejected"]) == len(row["rejected_risk"]) == settings.candidates - 1
        assert all(r > row["chosen_risk"] for r in row["rejected_risk"])
        assert row["rejected_risk"] == sorted(row["rejected_risk"])
    prompt_lens, cand_lens = bench.measure_tokens(rows, tokenizer)
    assert prompt_lens == [settings.prompt_tokens] * len(rows)
    assert all(r == settings.candidate_tokens for R in cand_lens for r in R)
    # the trainer accepts them, and its packed rows hold P + Σ R tokens
    samples, skipped = prepare_samples(rows, tokenizer, DataConfig(max_length=4096), {"turn": 0.35})
    assert skipped.total == 0
    assert [s.packed_length for s in samples] == [settings.prompt_tokens + settings.candidates
                                                 * settings.candidate_tokens] * len(rows)


def test_pairs_feed_trl_the_same_tokens(bench, small):
    """TRL tokenises prompt + completion + EOS text; the prompt's tokens must be its prefix (no boundary merge)."""
    settings, tokenizer, rows = small
    pairs = bench.to_pairs(rows)
    assert len(pairs) == len(rows) * (settings.candidates - 1)
    assert [p["rejected"] for p in pairs[: settings.candidates - 1]] == rows[0]["rejected"]
    for pair in pairs:
        prompt = tokenizer(pair["prompt"])["input_ids"]
        for completion in (pair["chosen"], pair["rejected"]):
            full = tokenizer(pair["prompt"] + completion + tokenizer.eos_token)["input_ids"]
            assert full[: len(prompt)] == prompt
            assert len(full) - len(prompt) == settings.candidate_tokens


def test_ratios(bench):
    results = {"trl": {"rankings_per_s": 2.0, "rankings_per_cpu_s": 1.0},
               "pl": {"rankings_per_s": 9.0, "rankings_per_cpu_s": 4.5},
               "naive": {"rankings_per_s": 3.0, "rankings_per_cpu_s": 1.5}}
    assert bench.ratios(results) == {"pl_vs_trl": 4.5, "naive_vs_trl": 1.5, "packing_pl_vs_naive": 3.0}
    assert bench.ratios(results, "rankings_per_cpu_s")["pl_vs_trl"] == 4.5


def test_missing_trl_names_the_extra(bench, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "trl", None)  # `import trl` raises ImportError
    assert bench.main(["--runs", "trl"]) == 2
    assert 'pip install -e ".[bench]"' in capsys.readouterr().err
