"""Generated-action metrics on hand-made actions (pldpo.evaluation.action_check.action_metrics)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from data_gen.schema.actions import format_action, parse_action
from pldpo.evaluation.action_check import (
    action_metrics,
    balanced_accuracy_interval,
    constant_action,
    metric_cell,
    metric_cells,
    stop_go_errors,
    wilson_interval,
)


def wp(last_y: float, speed: float, step: float = 2.0) -> list[float]:
    """Five waypoints ``step`` m apart in x, lateral offset growing linearly to ``last_y``, then the speed."""
    pts = [(step * (k + 1), last_y * (k + 1) / 5) for k in range(5)]
    return [c for p in pts for c in p] + [speed]


def test_hand_computed_metrics():
    """Four rows, ego moving at 5 m/s:

    0 turn left  (expert y5 = +2.0), generated y5 = +1.0, same x       -> turn hit; ADE = mean(0.2,0.4,..,1.0)=0.6
    1 turn right (expert y5 = −2.0), generated y5 = +0.2               -> turn miss
    2 straight, expert stops (v 0.0), generated stops (v 0.3)           -> stop recalled
    3 straight, expert goes (v 6.0), generated text unparsable          -> go missed, parse 3/4
    turn_acc = 1/2; go rows are 0, 1, 3: rows 0 and 1 generate v 5 (go), row 3 does not parse, so
    recall_go = 2/3 and recall_stop = 1/1 -> bal = ½ (1 + 2/3) = 5/6.
    """
    expert = [wp(2.0, 5.0), wp(-2.0, 5.0), wp(0.0, 0.0, step=0.5), wp(0.0, 6.0)]
    texts = [format_action(wp(1.0, 5.0)), format_action(wp(0.2, 5.0)), format_action(wp(0.0, 0.3, step=0.5)),
             "waypoints: nonsense"]
    m = action_metrics(texts, expert, ["turn", "turn", "braking", "normal"], [5.0] * 4,
                       prompts=["Turn left.", "Turn right.", "Stop BUT a car.", "Follow the lane."])["all"]
    assert m["n"] == 4 and m["parse_rate"] == pytest.approx(0.75)
    assert m["turn_n"] == 2 and m["turn_acc"] == pytest.approx(0.5)
    # ADE: row 0 errors 0.2·k (k = 1..5) -> 0.6; row 1 errors 0.44·k -> 1.32; row 2 zero -> mean 0.64
    assert m["ade"] == pytest.approx((0.6 + 1.32 + 0.0) / 3, abs=1e-9)
    assert m["fde"] == pytest.approx((1.0 + 2.2 + 0.0) / 3, abs=1e-9)
    assert m["speed_mae"] == pytest.approx(0.3 / 3)
    assert m["stop_n"] == 1 and m["go_n"] == 3
    assert m["stop_go_bal_acc"] == pytest.approx(0.5 * (1.0 + 2.0 / 3.0))
    # reasoned subset: only row 2 names a reason; it has no go row -> undefined
    assert m["stop_n_reasoned"] == 1 and m["go_n_reasoned"] == 0 and m["stop_go_bal_acc_reasoned"] is None
    # intervals: Wilson for the turns (1 of 2), Agresti–Caffo for stop 1/1 and go 2/3 (see test_intervals)
    assert m["turn_acc_ci"] == pytest.approx([0.09453, 0.90547], abs=1e-5)
    assert m["stop_go_bal_acc_ci"] == pytest.approx([0.29093, 0.97574], abs=1e-5)
    assert m["stop_go_bal_acc_reasoned_ci"] is None


def test_intervals():
    """By hand, z = 1.96:
    Wilson 1 of 2: p = 0.5, z²/n = 1.92073; centre (0.5 + 0.96037) / 2.92073, half 1.96 √(0.125 + 0.24009) / 2.92073
    -> [0.09453, 0.90547].
    Agresti–Caffo half-sum, stop 1/1, go 2/3: p̃ = 2/3 and 3/5, centre 0.63333,
    half 0.98 √((2/3)(1/3)/3 + 0.6·0.4/5) = 0.98 · 0.34939 = 0.34240 -> [0.29093, 0.97574].
    A 3,000-row check, stop 82/95, go 2,692/2,750: p̃ = 83/97 = 0.85567 and 2693/2752 = 0.97856, centre 0.91712,
    half 0.98 √(0.0012732 + 0.0000076) = 0.03507 -> [0.88204, 0.95219]. Cells print a ratio with its interval."""
    assert wilson_interval(1, 2) == pytest.approx([0.09453, 0.90547], abs=1e-5)
    assert wilson_interval(0, 7) == pytest.approx([0.0, 0.35433], abs=1e-5) and wilson_interval(0, 7)[0] >= 0.0
    assert wilson_interval(7, 7)[1] <= 1.0
    assert wilson_interval(0, 0) is None
    assert balanced_accuracy_interval(1, 1, 2, 3) == pytest.approx([0.29093, 0.97574], abs=1e-5)
    assert balanced_accuracy_interval(82, 95, 2692, 2750) == pytest.approx([0.88204, 0.95219], abs=1e-5)
    assert balanced_accuracy_interval(0, 0, 3, 3) is None
    # 1/1 and 1/1: p̃ = 2/3 twice, half 0.98 √(2 · (2/9) / 3) = 0.37720 -> [0.28947, 1.04387], clipped at 1
    assert balanced_accuracy_interval(1, 1, 1, 1) == pytest.approx([0.28947, 1.0], abs=1e-5)
    m = {"turn_acc": 0.9234, "turn_acc_ci": [0.881, 0.952], "ade": 0.3777, "n": 12, "fde": None}
    assert metric_cell(m, "turn_acc") == "0.92 [0.88, 0.95]"
    assert metric_cell(m, "ade") == "0.38" and metric_cell(m, "n") == "12" and metric_cell(m, "fde") == "–"
    row = metric_cells({**m, "stop_n": 3})  # every TABLE_COLUMNS cell, in order
    assert row.split(" | ") == ["12", "–", "0.38", "–", "–", "0.92 [0.88, 0.95]", "–", "3", "–", "–"]


def test_stop_go_errors_are_the_rows_the_balanced_accuracy_counts_wrong():
    """Rows (ego speed, expert target, generated text): 0 moving, expert stops, policy goes (1.8) -> error, expert
    stops; 1 moving, both stop -> fine; 2 moving, expert goes, policy stops (0.5, at the threshold) -> error;
    3 standing ego, expert goes, policy stops -> not scored; 4 moving, expert stops, text unparseable (a go) -> error."""
    def row(ego: float, target: float) -> dict:
        return {"id": "r", "scene": json.dumps({"ego": {"speed": ego}}), "chosen_action": wp(0.0, target)}

    rows = [row(5.0, 0.1), row(5.0, 0.0), row(5.0, 0.6), row(0.0, 3.0), row(4.0, 0.0)]
    texts = [format_action(wp(0.0, 1.8)), format_action(wp(0.0, 0.2)), format_action(wp(0.0, 0.5)),
             format_action(wp(0.0, 0.0)), "waypoints: (1.0,"]
    assert stop_go_errors(rows, texts) == [(0, True), (2, False), (4, True)]
    m = action_metrics(texts, [r["chosen_action"] for r in rows], ["braking"] * 5, [5.0, 5.0, 5.0, 0.0, 4.0])["all"]
    assert m["stop_go_bal_acc"] == pytest.approx(0.5 * (1 / 3 + 0 / 1))  # the same three rows are wrong
    with pytest.raises(ValueError):
        stop_go_errors(rows, texts[:2])  # one text per row


def test_per_scene_type_groups_and_stationary_rows():
    expert = [wp(0.0, 0.0, step=0.0), wp(0.0, 6.0)]
    texts = [format_action(wp(0.0, 0.0, step=0.0)), format_action(wp(0.0, 6.0))]
    report = action_metrics(texts, expert, ["red_light", "normal"], [0.0, 6.0])
    assert set(report) == {"all", "red_light", "normal"}
    assert report["red_light"]["ade"] == 0.0
    # the stationary ego (0 m/s) is not a stop-vs-go row
    assert report["all"]["stop_n"] == 0 and report["all"]["stop_go_bal_acc"] is None
    assert report["all"]["turn_n"] == 0 and report["all"]["turn_acc"] is None


def test_constant_baseline_never_turns():
    c = constant_action(8.0)
    a = parse_action(c)
    assert np.allclose(a[:10].reshape(5, 2)[:, 0], [4.0, 8.0, 12.0, 16.0, 20.0]) and a[-1] == 8.0
    m = action_metrics([c, c], [wp(3.0, 5.0), wp(-3.0, 5.0)], ["turn", "turn"], [5.0, 5.0])["all"]
    assert m["turn_acc"] == 0.0 and math.isfinite(m["ade"])


# --------------------------------------------------------------------------- #
# a vision policy (#17): generated actions with the visual prefix
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def vision_policy(tiny_model_dir, tmp_path_factory):
    """The fixture tiny model + a LoRA adapter (B ≠ 0) + a seeded BEV encoder saved beside it, loaded back;
    check rows with scenes from test_offline_eval (chosen_action = the chosen text's numbers)."""
    import torch

    from pldpo.policy import load_vision_policy
    from pldpo.training.config import LoraConfig, ModelConfig
    from pldpo.training.model import apply_lora, load_base_model
    from pldpo.training.vision import BevEncoder, save_encoder

    from .test_offline_eval import eval_rows

    out = tmp_path_factory.mktemp("vision_policy") / "adapter"
    torch.manual_seed(0)
    model = apply_lora(load_base_model(ModelConfig(name_or_path=str(tiny_model_dir))), LoraConfig(r=4, alpha=8))
    for name, p in model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.2)
    model.save_pretrained(str(out))
    encoder = BevEncoder(model.config.hidden_size, tokens=4)
    torch.nn.init.normal_(encoder.proj[2].weight, std=0.5)
    save_encoder(encoder, out)
    rows = [{**r, "chosen_action": parse_action(r["chosen"]).tolist()} for r in eval_rows(6)]
    return (rows, *load_vision_policy(tiny_model_dir, out))


def test_generated_actions_with_a_visual_prefix(vision_policy):
    """Greedy texts with the prefix differ from the same weights without it and are the same twice; vision_only
    (one fixed prompt for every row) runs; vision_only without an encoder is refused."""
    from pldpo.evaluation.action_check import check_actions
    from pldpo.training.vision import VISION_ONLY_PROMPT

    rows, model, tok, encoder, _ = vision_policy
    with_prefix, again, text_only, samples = {}, {}, {}, []
    report = check_actions(model, tok, rows, conditions=["csn", "vision_only"], encoder=encoder,
                           texts_out=with_prefix, samples_out=samples)
    check_actions(model, tok, rows, conditions=["csn", "vision_only"], encoder=encoder, texts_out=again)
    check_actions(model, tok, rows, conditions=["csn"], texts_out=text_only)
    assert with_prefix == again
    assert with_prefix["csn"] != text_only["csn"]
    assert set(report) == {"csn", "vision_only"} and report["vision_only"]["all"]["n"] == len(rows)
    assert {s["prompt"] for s in samples if s["condition"] == "vision_only"} == {VISION_ONLY_PROMPT}
    with pytest.raises(ValueError, match="vision_only"):
        check_actions(model, tok, rows, conditions=["vision_only"])
    with pytest.raises(ValueError, match="conditions"):
        check_actions(model, tok, rows, conditions=["fancy"], encoder=encoder)


def test_compare_policies_of_a_vision_policy(vision_policy, tmp_path):
    """The policy generates with its prefix (vision_only included); its base has no encoder of its own, so it
    is the text-only model it started from and vision_only is left out for it."""
    import datasets

    from pldpo.evaluation.action_check import compare_policies, format_comparison

    rows, model, tok, encoder, ref_encoder = vision_policy
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "test"))
    result = compare_policies(model, tok, tmp_path / "test", conditions=["csn", "vision_only"], encoder=encoder,
                              ref_encoder=ref_encoder)
    assert set(result["policies"]["policy"]) == {"csn", "vision_only"}
    assert set(result["policies"]["base"]) == {"csn"}
    assert "| policy | vision_only | all |" in format_comparison(result)
