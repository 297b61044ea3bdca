"""Policy negatives: insertion into the risk order, the margin rule, and the schema still holding."""

import json
from pathlib import Path

import pytest

from pldpo.training.policy_negatives import POLICY_FAMILY, insert_negatives

CHOSEN = [2.0, 0.0, 4.0, 0.0, 6.0, 0.0, 8.0, 0.0, 10.0, 0.0, 4.0]
SOFT = [2.0, 0.0, 4.0, 0.0, 6.0, 0.0, 8.0, 0.0, 10.0, 0.0, 5.0]
HARD = [3.0, 0.0, 6.0, 0.0, 9.0, 0.0, 12.0, 0.0, 15.0, 0.0, 6.0]
TOWN01 = Path(__file__).resolve().parents[3] / "configs" / "data" / "town01.yaml"
POLICY_TEXT = "waypoints: (2.5,0.0) (5.0,0.0) (7.5,0.0) (10.0,0.0) (12.5,0.0) speed: 5.0"


def _row():
    return {"id": "town01-r000-000000", "chosen_action": CHOSEN, "chosen_risk": 0.10,
            "rejected": ["soft", "hard"], "rejected_risk": [0.50, 3.00], "rejected_level": ["medium", "critical"],
            "rejected_family": ["weak_braking", "ignore_hazard"], "rejected_actions": [SOFT, HARD],
            "risk_components": json.dumps([{"c": 0}, {"c": 1}, {"c": 2}])}


def _score(risk, ok=True):
    return {"ok": ok, "risk": risk if ok else None, "level": "high" if ok else None,
            "components": {"c": 9.0} if ok else None}


def test_inserted_at_its_place_in_the_risk_order():
    (row,), added = insert_negatives([_row()], [POLICY_TEXT], [_score(1.25)], margin=0.05)
    assert added == [True]
    assert row["rejected_risk"] == [0.50, 1.25, 3.00]  # between the two, so the ranking stays sorted
    assert row["rejected"] == ["soft", POLICY_TEXT, "hard"]
    assert row["rejected_family"] == ["weak_braking", POLICY_FAMILY, "ignore_hazard"]
    assert row["rejected_level"] == ["medium", "high", "critical"]
    assert row["rejected_actions"][1] == [2.5, 0.0, 5.0, 0.0, 7.5, 0.0, 10.0, 0.0, 12.5, 0.0, 5.0]
    assert [c["c"] for c in json.loads(row["risk_components"])] == [0, 1, 9.0, 2]  # [chosen, *rejected]


def test_riskiest_goes_last_and_least_risky_first():
    (last,), _ = insert_negatives([_row()], [POLICY_TEXT], [_score(7.0)], margin=0.05)
    assert last["rejected_risk"] == [0.50, 3.00, 7.0] and last["rejected_family"][-1] == POLICY_FAMILY
    (first,), _ = insert_negatives([_row()], [POLICY_TEXT], [_score(0.2)], margin=0.05)
    assert first["rejected_risk"] == [0.2, 0.50, 3.00] and first["rejected_family"][0] == POLICY_FAMILY


@pytest.mark.parametrize("score,text", [
    (_score(0.15), POLICY_TEXT),   # 0.15 <= chosen 0.10 + margin 0.05: not a worse action, not added
    (_score(0.0), POLICY_TEXT),    # safer than the expert's: adding it would teach the wrong order
    (_score(None, ok=False), "waypoints: (1.0"),  # unparsable: never scored, never added
    (_score(2.0), "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 5.0"),  # = a rejected one
])
def test_rows_left_unchanged(score, text):
    original = _row()
    (row,), added = insert_negatives([original], [text], [score], margin=0.05)
    assert added == [False] and row == _row()


def test_lengths_must_match():
    with pytest.raises(ValueError, match="one text and one score per row"):
        insert_negatives([_row()], [], [], margin=0.05)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """40 town01 rows in one batch, generated here (the scorer re-generates their world)."""
    from data_gen.generation.generate import generate_dataset
    from data_gen.generation.generation_config import GenerateConfig
    from pldpo_core.config import load_config

    out = tmp_path_factory.mktemp("negatives") / "data"
    cfg = load_config(GenerateConfig, str(TOWN01), ["num_samples=40", "seed=5", "batch_size=40", "workers=1"])
    generate_dataset(cfg, out, progress=False)
    return out


def test_written_dataset_holds_the_scored_actions_and_the_schema(generated, tmp_path):
    """A prompt-blind 'straight ahead at 8.3 m/s' policy: its action is scored at every branch point, the riskier
    ones join the ranking with the scorer's own risk, and the rows stay valid training rows."""
    import datasets

    from data_gen.generation.action_risk import BranchPointScorer
    from pldpo.evaluation.action_check import constant_action
    from pldpo.training.config import PAPER_BETA_BY_SCENE
    from pldpo.training.data import check_row
    from pldpo.training.policy_negatives import load_dataset_rows, write_negatives

    rows = load_dataset_rows(generated)
    texts = [constant_action(8.3) if i % 4 else None for i in range(len(rows))]  # None: a row not asked
    summary = write_negatives(generated, tmp_path / "neg", rows, texts, policy="constant")
    want = BranchPointScorer(generated).score(rows, [constant_action(8.3)] * len(rows))
    out = datasets.load_from_disk(str(tmp_path / "neg")).to_list()
    assert [r["id"] for r in out] == [r["id"] for r in rows] and summary["policy"] == "constant"
    riskier = [t is not None and w["risk"] > r["chosen_risk"] + 0.05 for r, w, t in zip(rows, want, texts)]
    assert summary["added"] == sum(riskier) > 0 and summary["unparsed"] == 0 and summary["asked"] == 30
    for old, new, w, more in zip(rows, out, want, riskier):
        assert (POLICY_FAMILY in new["rejected_family"]) == more, old["id"]
        assert len(new["rejected"]) == len(old["rejected"]) + more
        if more:
            k = new["rejected_family"].index(POLICY_FAMILY)
            assert new["rejected_risk"][k] == pytest.approx(w["risk"]) and new["rejected"][k] == constant_action(8.3)
        assert new["rejected_risk"] == sorted(new["rejected_risk"])
        check_row(new, 0, PAPER_BETA_BY_SCENE)  # the trainer's row check accepts it
    assert (tmp_path / "neg" / "config.yaml").read_text() == (generated / "config.yaml").read_text()
    with pytest.raises(ValueError, match="must not be the input dataset"):
        write_negatives(generated, generated, rows, texts)


def test_cli_refuses_to_overwrite_its_input(generated, capsys):
    from pldpo.cli import main

    rc = main(["policy-negatives", "--model", "no-model-here", "--data", str(generated), "--out", str(generated)])
    assert rc == 2 and "must not be the input dataset" in capsys.readouterr().err
    rc = main(["policy-negatives", "--model", "no-model-here", "--data", str(generated.parent / "nothing"),
               "--out", str(generated.parent / "out")])
    assert rc == 2 and "no config.yaml" in capsys.readouterr().err
