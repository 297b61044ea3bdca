"""The embedded model's tokenizer: numbers are compositional (one token per digit, sign, point)."""

from __future__ import annotations

import pytest

from pldpo.training.tiny_model import TinyModelSpec, train_tokenizer

CORPUS = ["[EGO] speed 24 km/h, limit 30 km/h. Turn left at the junction in 12 m.",
          "waypoints: (3.4,0.0) (7.0,-0.2) (10.3,-1.1) (13.1,-2.3) (15.4,-3.5) speed: 4.6"] * 50


def test_digits_mode_gives_one_token_per_digit_sign_and_point():
    tok = train_tokenizer(CORPUS, vocab_size=400, numbers="digits")
    pieces = tok.convert_ids_to_tokens(tok("(13.1,-20.4)", add_special_tokens=False)["input_ids"])
    assert pieces == ["(", "1", "3", ".", "1", ",", "-", "2", "0", ".", "4", ")"]
    text = CORPUS[1]
    assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text  # lossless round trip


def test_bpe_mode_merges_digit_runs():
    tok = train_tokenizer(CORPUS, vocab_size=400, numbers="bpe")
    pieces = tok.convert_ids_to_tokens(tok("(13.1,-2.3)", add_special_tokens=False)["input_ids"])
    assert any(len(p.strip("Ġ")) > 1 and any(c.isdigit() for c in p) for p in pieces)  # a multi-char number token


def test_unknown_number_mode_is_refused():
    assert TinyModelSpec(numbers="words").check() == ["numbers must be one of ['digits', 'bpe'], got 'words'"]
    with pytest.raises(ValueError, match="numbers must be one of"):
        train_tokenizer(CORPUS, vocab_size=400, numbers="words")
