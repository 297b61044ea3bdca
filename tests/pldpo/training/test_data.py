"""Row checks, β lookup, tokenisation and the truncation rules of DESIGN §5."""

from __future__ import annotations

import copy

import pytest

from pldpo.training.config import PAPER_BETA_BY_SCENE, DataConfig
from pldpo.training.data import (
    BadRowError,
    beta_for_scene,
    check_row,
    load_rows,
    prepare_samples,
    split_train_eval,
    truncate_prompt,
)


def test_beta_lookup_uses_the_config_table():
    assert beta_for_scene("turn", PAPER_BETA_BY_SCENE) == 0.35
    assert beta_for_scene("normal", PAPER_BETA_BY_SCENE) == 0.12
    assert beta_for_scene("turn", {"turn": 0.40}) == 0.40  # the dataset card's value, by override


def test_unknown_scene_type_is_an_error_listing_valid_types():
    with pytest.raises(ValueError) as exc:
        beta_for_scene("roundabout", PAPER_BETA_BY_SCENE)
    msg = str(exc.value)
    assert "roundabout" in msg
    for name in PAPER_BETA_BY_SCENE:
        assert name in msg


GOOD = {"id": "r-1", "prompt": "Turn left.", "chosen": "speed: 1.0", "rejected": ["speed: 5.0", "speed: 9.0"],
        "scene_type": "turn"}


@pytest.mark.parametrize(
    ("mutate", "field", "reason"),
    [
        (lambda r: r.pop("rejected"), "rejected", "missing_field"),
        (lambda r: r.update(prompt=None), "prompt", "missing_field"),
        (lambda r: r.update(rejected=[]), "rejected", "too_few_candidates"),
        (lambda r: r.update(chosen="  "), "chosen", "empty_candidate"),
        (lambda r: r.update(rejected=["speed: 5.0", ""]), "rejected[1]", "empty_candidate"),
        (lambda r: r.update(rejected=["speed: 5.0", "speed: 1.0"]), "rejected[1]", "duplicate_candidate"),
        (lambda r: r.update(scene_type="roundabout"), "scene_type", "unknown_scene_type"),
        (lambda r: r.update(prompt=""), "prompt", "empty_prompt"),
    ],
)
def test_bad_rows_name_the_row_and_field(mutate, field, reason):
    row = copy.deepcopy(GOOD)
    mutate(row)
    with pytest.raises(BadRowError) as exc:
        check_row(row, 7, PAPER_BETA_BY_SCENE, source="data/dir")
    msg = str(exc.value)
    assert "row 7" in msg and "'r-1'" in msg and f"'{field}'" in msg and msg.startswith("data/dir")
    assert exc.value.reason == reason


def test_good_row_passes():
    check_row(GOOD, 0, PAPER_BETA_BY_SCENE)


def _bad_rows(pref_rows):
    rows = copy.deepcopy(pref_rows[:10])
    rows[2]["rejected"] = []  # too few candidates
    rows[4]["scene_type"] = "roundabout"
    rows[6]["id"] = rows[5]["id"]  # duplicate id
    return rows


def test_bad_row_errors_before_training_by_default(pref_rows, tiny_tokenizer):
    with pytest.raises(BadRowError, match=r"row 2 .*'rejected'"):
        prepare_samples(_bad_rows(pref_rows), tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)


def test_bad_rows_skipped_and_counted(pref_rows, tiny_tokenizer):
    samples, skipped = prepare_samples(_bad_rows(pref_rows), tiny_tokenizer, DataConfig(on_bad_row="skip"),
                                       PAPER_BETA_BY_SCENE)
    assert len(samples) == 7
    assert skipped.as_dict() == {"duplicate_id": 1, "too_few_candidates": 1, "unknown_scene_type": 1}


def test_missing_column_is_named(tmp_path, pref_rows):
    import datasets

    rows = [{k: v for k, v in r.items() if k != "scene_type"} for r in pref_rows[:4]]
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "d"))
    with pytest.raises(ValueError, match="scene_type"):
        load_rows(tmp_path / "d")


def test_tokenisation_prompt_once_completions_end_with_eos(pref_rows, tiny_tokenizer):
    samples, _ = prepare_samples(pref_rows[:4], tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)
    tok = tiny_tokenizer
    for s, row in zip(samples, pref_rows[:4]):
        assert s.prompt_ids == tok(row["prompt"])["input_ids"] and s.prompt_ids[0] == tok.bos_token_id
        texts = [row["chosen"], *row["rejected"]]
        assert [c[:-1] for c in s.completion_ids] == [tok(t, add_special_tokens=False)["input_ids"] for t in texts]
        assert all(c[-1] == tok.eos_token_id for c in s.completion_ids)
        assert s.beta == PAPER_BETA_BY_SCENE[row["scene_type"]]


def test_truncate_prompt_by_hand():
    """BOS=0 then body 1..10 (P = 11). Budget 6 keeps BOS + the last 5 body tokens 6..10.

    With 6 protected tokens, 5 must go but only the first 10 - 6 = 4 body tokens may: None.
    """
    ids = [0, *range(1, 11)]
    assert truncate_prompt(ids, 11, 6, protect_tokens=3, keep_first=True) == [0, 6, 7, 8, 9, 10]
    assert truncate_prompt(ids, 11, 6, protect_tokens=6, keep_first=True) is None
    assert truncate_prompt(ids, 11, 11, protect_tokens=6, keep_first=True) == ids  # fits: untouched
    assert truncate_prompt(ids, 11, 3, protect_tokens=0, keep_first=False) == [8, 9, 10]
    # only the first 3 tokens are cuttable (e.g. protect_from found at token 3)
    assert truncate_prompt(ids, 3, 8, protect_tokens=0, keep_first=False) == [3, 4, 5, 6, 7, 8, 9, 10]
    assert truncate_prompt(ids, 3, 7, protect_tokens=0, keep_first=False) is None


def test_prompt_cut_from_left_completions_never_cut(pref_rows, tiny_tokenizer):
    rows = pref_rows[0:8:2]  # hazard scenes: 4 candidates each
    full, _ = prepare_samples(rows, tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)
    completion_tokens = [sum(len(c) for c in s.completion_ids) for s in full]
    max_len = max(completion_tokens) + 30  # room for only ~30 prompt tokens
    cut, skipped = prepare_samples(rows, tiny_tokenizer, DataConfig(max_length=max_len,
                                   protect_prompt_tokens=10), PAPER_BETA_BY_SCENE)
    assert skipped.total == 0
    for a, b in zip(full, cut):
        assert b.completion_ids == a.completion_ids  # never cut
        assert b.packed_length <= max_len
        assert b.prompt_ids[0] == tiny_tokenizer.bos_token_id
        tail = len(b.prompt_ids) - 1
        assert b.prompt_ids[1:] == a.prompt_ids[-tail:]  # the end (the instruction) survives
        assert b.prompt_tokens_cut == len(a.prompt_ids) - len(b.prompt_ids) > 0


def test_sample_that_cannot_fit_is_skipped_and_counted(pref_rows, tiny_tokenizer):
    cfg = DataConfig(max_length=60, protect_prompt_tokens=32)  # the 4 candidates alone take > 60 tokens
    samples, skipped = prepare_samples(pref_rows[:4], tiny_tokenizer, cfg, PAPER_BETA_BY_SCENE)
    assert samples == [] and skipped.as_dict() == {"too_long": 4}
    assert "data.max_length=60" in skipped.examples[0]


def test_protect_from_marker_keeps_the_instruction(pref_rows, tiny_tokenizer):
    row = pref_rows[0]  # "... [SIGNAL] none. Turn left, BUT a ... ahead, so slow down and stop."
    full, _ = prepare_samples([row], tiny_tokenizer, DataConfig(), PAPER_BETA_BY_SCENE)
    comp = sum(len(c) for c in full[0].completion_ids)
    instr = tiny_tokenizer(row["prompt"][row["prompt"].rfind("[SIGNAL]"):], add_special_tokens=False)["input_ids"]
    cfg = DataConfig(max_length=comp + len(instr) - 3, protect_prompt_tokens=0, protect_from="[SIGNAL]")
    samples, skipped = prepare_samples([row], tiny_tokenizer, cfg, PAPER_BETA_BY_SCENE)
    assert samples == [] and skipped.as_dict() == {"too_long": 1}
    cfg = DataConfig(max_length=comp + len(instr) + 3, protect_prompt_tokens=0, protect_from="[SIGNAL]")
    samples, _ = prepare_samples([row], tiny_tokenizer, cfg, PAPER_BETA_BY_SCENE)
    assert tiny_tokenizer.decode(samples[0].prompt_ids).endswith(row["prompt"][row["prompt"].rfind("[SIGNAL]"):])


def test_split_is_disjoint_and_stable(pref_rows):
    train, held = split_train_eval(pref_rows, 0.25)
    assert sorted(train + held) == list(range(len(pref_rows))) and 10 < len(held) < 40
    ids = {pref_rows[i]["id"] for i in held}
    rev = pref_rows[::-1]
    _, held_rev = split_train_eval(rev, 0.25)
    assert {rev[i]["id"] for i in held_rev} == ids
