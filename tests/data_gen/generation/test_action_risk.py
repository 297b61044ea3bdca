"""data_gen.generation.action_risk: any action scored at a row's branch point exactly as generation scores candidates."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import datasets
import pytest

from data_gen.generation.action_risk import BranchPointError, BranchPointScorer, batch_of, score_actions
from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo_core.config import load_config

TOWN01 = Path(__file__).resolve().parents[3] / "configs" / "data" / "town01.yaml"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """120 town01 rows in three batches of 40 (every scene type of the paper's mix is drawn)."""
    out = tmp_path_factory.mktemp("action_risk") / "data"
    cfg = load_config(GenerateConfig, str(TOWN01), ["num_samples=120", "seed=3", "batch_size=40", "workers=1"])
    generate_dataset(cfg, out, progress=False)
    ds = datasets.load_from_disk(str(out))
    return out, [ds[i] for i in range(len(ds))]


def test_own_candidates_reproduce_the_stored_risks_of_every_row(dataset):
    out, rows = dataset
    scorer = BranchPointScorer(out)
    records = scorer.score_candidates(rows)
    assert len(rows) == 120 and len({r["scene_type"] for r in rows}) >= 5
    for row, rec in zip(rows, records):
        assert [round(x["risk"], 6) for x in rec] == [row["chosen_risk"], *row["rejected_risk"]], row["id"]
        assert [x["level"] for x in rec[1:]] == row["rejected_level"], row["id"]
        stored = json.loads(row["risk_components"])
        for got, want in zip(rec, stored):
            assert {k: round(v, 4) for k, v in got["components"].items()} == want, row["id"]
    assert len(scorer._batches) == 3  # each batch re-generated once


def test_actions_without_a_known_lane_use_the_inferred_junction_branch(dataset):
    """With the branch inferred from the last waypoint, the expert's action always reproduces; the only misses
    are a wrong exit whose waypoints have not left the approach yet, or a lane drift inside the junction."""
    out, rows = dataset
    records = BranchPointScorer(out).score_candidates(rows, generated_turns=False)
    misses, total = Counter(), 0
    for row, rec in zip(rows, records):
        for family, want, got in zip(["expert", *row["rejected_family"]], [row["chosen_risk"], *row["rejected_risk"]],
                                     rec):
            total += 1
            misses[family] += round(got["risk"], 6) != want
    assert misses["expert"] == 0
    assert set(+misses) <= {"wrong_direction", "lane_departure"}
    assert sum(misses.values()) <= 0.05 * total, misses


def test_texts_numbers_and_parse_failures(dataset):
    out, rows = dataset
    rows = rows[:6]
    texts = [r["chosen"] for r in rows]
    texts[2] = "waypoints: (1.0,0.0) speed: 3"  # does not parse
    rec = score_actions(rows, texts, out)
    assert [round(r["risk"], 6) for i, r in enumerate(rec) if i != 2] == [r["chosen_risk"] for i, r in enumerate(rows)
                                                                          if i != 2]
    assert rec[2]["ok"] is False and rec[2]["risk"] is None and "cannot parse" in rec[2]["error"]
    by_numbers = score_actions(rows[:2], [rows[0]["chosen_action"], rows[1]["rejected_actions"][0]], out)
    assert round(by_numbers[0]["risk"], 6) == rows[0]["chosen_risk"]
    for r in rec:
        if r["ok"]:
            assert isinstance(r["collision"], bool) and isinstance(r["off_road"], bool) and r["min_ttc"] > 0


def test_rows_that_cannot_be_rebuilt_are_named(dataset, tmp_path):
    out, rows = dataset
    scorer = BranchPointScorer(out)
    with pytest.raises(BranchPointError, match="lmdrive-0007.*sample index"):
        scorer.score([{**rows[0], "id": "lmdrive-0007x"}], [rows[0]["chosen"]])
    with pytest.raises(BranchPointError, match=f"{rows[1]['id']}.*chosen_risk differs"):
        scorer.score([{**rows[1], "chosen_risk": rows[1]["chosen_risk"] + 0.5}], [rows[1]["chosen"]])
    with pytest.raises(BranchPointError, match=f"{rows[1]['id']}.*rejected_actions differs"):
        moved = [[v + 0.1 for v in a] for a in rows[1]["rejected_actions"]]
        scorer.score([{**rows[1], "rejected_actions": moved}], [rows[1]["chosen"]])
    # the scene JSON is the perception's rendering of the world: a re-rendered scene still scores
    assert scorer.score([{**rows[1], "scene": "{}"}], [rows[1]["chosen"]])[0]["ok"]
    with pytest.raises(BranchPointError, match=f"{rows[2]['id']}.*batch seed"):
        scorer.score([{**rows[2], "seed": 12345}], [rows[2]["chosen"]])
    other = load_config(GenerateConfig, str(TOWN01), ["num_samples=120", "seed=4", "batch_size=40"])
    with pytest.raises(BranchPointError, match="another generation config"):
        BranchPointScorer(other).score(rows[:1], [rows[0]["chosen"]])
    with pytest.raises(BranchPointError, match="no generation config.yaml"):
        BranchPointScorer(tmp_path)
    controls = load_config(GenerateConfig, str(TOWN01), ["action_format=controls"])
    with pytest.raises(BranchPointError, match="controls"):
        BranchPointScorer(controls)
    assert batch_of("town01-r003-000085", 40) == (2, 85)
