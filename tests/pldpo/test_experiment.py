"""`pldpo experiment`: the miniature experiment at --quick size, its resume, its YAML and its paired statistics."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import pytest
import yaml

from pldpo.evaluation.paired_stats import NOT_DISTINGUISHABLE
from pldpo.pipelines.experiment import run_experiment
from pldpo.pipelines.experiment_config import (
    OBJECTIVES,
    QUICK,
    ExperimentConfig,
    ExpObjectives,
    objective_overrides,
    offline_paired,
    paired_rows,
    risk_metrics,
    row_records,
)
from pldpo_core.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "configs" / "experiments" / "miniature.yaml"
STRAIGHT = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 4.0, 0.0, 5.0, 0.0, 2.0]  # expert: straight at 2 m/s


def test_yaml_mirrors_the_config_defaults():
    assert load_config(ExperimentConfig, str(YAML)) == ExperimentConfig()


def test_bad_settings_are_reported_at_once():
    with pytest.raises(ConfigError) as err:
        load_config(ExperimentConfig, None, ["objectives.names=[sft,nope]", "closed_loop.noise_level=loud",
                                             "offline.compare_condition=template", "offline.conditions=[csn]",
                                             "data.pretrain_samples=10", "threads=0"])
    text = str(err.value)
    assert "nope" in text and "loud" in text and "compare_condition" in text
    assert "pretrain_samples" in text and "threads" in text


def test_objectives_differ_only_in_their_loss():
    o = ExpObjectives()
    files = {n: objective_overrides(n, o) for n in OBJECTIVES}
    assert files["sft"][0] == "sft_tiny_cpu.yaml" and files["pl"][0] == "tiny_cpu.yaml"
    assert "loss.type=dpo_pairs" in files["dpo_pairs"][1] and "loss.nll_weight=0.0" in files["dpo_pairs"][1]
    assert "loss.nll_weight=0.0" in files["pl"][1] and "loss.nll_weight=0.1" in files["pl_nll"][1]
    # the NLL reduction reaches the +NLL objectives only; SFT's own loss keeps the training config's
    summed = {n: objective_overrides(n, ExpObjectives(nll_reduction="sum"))[1] for n in OBJECTIVES}
    assert all(("loss.nll_reduction=sum" in summed[n]) == OBJECTIVES[n][3] for n in OBJECTIVES)
    assert "loss.nll_reduction=sum" in summed["pl_nll"] and not any("nll_reduction" in x for x in summed["sft"])
    assert "nll_reduction must be mean or sum" in " ".join(ExpObjectives(nll_reduction="max").check())
    # fixed β: every scene type the table's mean (0.257...)
    fixed = [x for x in files["pl_nll_fixed_beta"][1] if x.startswith("loss.beta_by_scene")][0]
    assert fixed.count(f"{o.beta_fixed()}") == len(o.beta_by_scene) and abs(o.beta_fixed() - 1.8 / 7) < 1e-12


def test_row_records_follow_the_action_check_rules():
    recs = row_records(["waypoints: (1.0,0.0) (2.0,0.0) (3.0,0.0) (4.0,0.0) (6.0,0.0) speed: 0.0", "garbage"],
                       [STRAIGHT, STRAIGHT], [5.0, 5.0])
    assert recs[0]["ok"] and recs[0]["ade"] == pytest.approx(0.2) and recs[0]["fde"] == pytest.approx(1.0)
    assert recs[0]["turn_row"] is False and recs[0]["turn_hit"] is None
    assert recs[0]["stop_go_correct"] == 0.0  # stopped while the expert goes on
    assert not recs[1]["ok"] and recs[1]["ade"] is None and recs[1]["stop_go_correct"] == 0.0


def test_paired_rows_on_hand_made_numbers():
    """A: ADE 1, 2, 3, (unparsed); B: 2, 3, 4, 5 → three common rows, every difference −1: Δ = −1, CI [−1, −1]
    (every resample mean is −1), lower ADE is better so A is better. Equal rows give Δ = 0, not distinguishable."""
    a = [{"ade": 1.0}, {"ade": 2.0}, {"ade": 3.0}, {"ade": None}]
    b = [{"ade": 2.0}, {"ade": 3.0}, {"ade": 4.0}, {"ade": 5.0}]
    d = paired_rows(a, b, "ade", higher_is_better=False, names=("A", "B"))
    assert (d["mean"], d["ci_low"], d["ci_high"], d["n"]) == (-1.0, -1.0, -1.0, 3)
    assert d["verdict"] == "A better" and d["a_mean"] == 2.0 and d["b_mean"] == 3.0
    same = paired_rows(b, b, "ade", higher_is_better=False)
    assert same["mean"] == 0.0 and same["verdict"] == NOT_DISTINGUISHABLE
    assert paired_rows([{"ade": None}], [{"ade": 1.0}], "ade", higher_is_better=False) is None
    with pytest.raises(ValueError, match="same rows"):
        paired_rows(a, b[:2], "ade", higher_is_better=False)


def test_offline_paired_makes_the_comparisons_that_matter():
    rec = lambda ade: [{"ade": ade, "turn_hit": None, "stop_go_correct": None}] * 3  # noqa: E731
    records = {"sft": {"csn": rec(2.0), "flat": rec(2.0)}, "pl_nll": {"csn": rec(1.0), "flat": rec(1.5)}}
    out = {(p["label"], p["a"]): p for p in offline_paired(records, "csn", n_boot=100)}
    assert out[("PL-DPO-NLL − SFT", "pl_nll")]["mean"] == -1.0
    assert out[("PL-DPO-NLL − SFT", "pl_nll")]["verdict"] == "pl_nll better"
    assert out[("csn − flat", "pl_nll")]["mean"] == -0.5 and out[("csn − flat", "sft")]["mean"] == 0.0
    assert ("PL − pairwise DPO", "pl") not in out  # objectives not trained are left out


def test_risk_metrics_count_parse_failures_apart():
    recs = [{"risk": 1.0, "collision": True, "red_light": False, "off_road": False},
            {"risk": 3.0, "collision": False, "red_light": True, "off_road": False},
            {"risk": None, "collision": None, "red_light": None, "off_road": None}]  # did not parse
    m = risk_metrics(recs, ["turn", "turn", "normal"])
    assert m["all"] == {"n": 3, "parse_failures": 1, "scored": 2, "risk": 2.0, "collision": 0.5, "red_light": 0.5,
                        "off_road": 0.0}
    assert m["normal"]["risk"] is None and m["normal"]["parse_failures"] == 1 and m["turn"]["scored"] == 2
    # paired risk differences use the rows where both actions were rolled out; lower risk is better
    d = paired_rows(recs, [{"risk": 2.0}, {"risk": 4.0}, {"risk": 0.0}], "risk", higher_is_better=False,
                    names=("A", "B"))
    assert (d["mean"], d["n"], d["verdict"]) == (-1.0, 2, "A better")


@pytest.mark.slow
def test_quick_experiment_runs_end_to_end_and_resumes(tmp_path):
    out = tmp_path / "exp"
    report = run_experiment(out, YAML, QUICK)
    text = report.read_text()
    for section in ("## Data", "## Training", "## Generated actions per objective × condition",
                    "## Generated-action risk", "## Ranking metrics of the implicit reward",
                    "## Paired differences offline", "## Closed loop", "## Noise ablation"):
        assert section in text, section
    assert "PL-DPO-NLL − SFT" in text and "Paired differences of DS" in text
    for name in ("obj-sft", "obj-pl_nll", "obj-pl_nll_negatives"):
        assert (out / name / "adapter" / "adapter_config.json").exists()
    # the base policy learns from its own driving data (seed + 2000), the objectives from the preference data
    for stage, data in (("pretrain", "pretrain"), ("obj-sft", "dataset")):
        assert yaml.safe_load((out / stage / "config.yaml").read_text())["data"]["path"] == str(out / "data" / data)
    assert "the base policy's driving data (pretraining and tokenizer): 60 samples of seed 2000" in text
    # policy negatives: the base policy's riskier actions joined the training rows, the schema still holds
    neg = json.loads((out / "negatives" / "dataset" / "policy_negatives.json").read_text())
    # (at this size the base policy's actions rarely parse, so the insertion itself is tested in test_policy_negatives)
    assert neg["rows"] == 120 and neg["added"] + neg["unparsed"] <= neg["rows"] and "policy negatives" in text
    trained_on = (out / "obj-pl_nll_negatives" / "config.yaml").read_text()
    assert str(out / "negatives" / "dataset") in trained_on
    from datasets import load_from_disk
    for r in load_from_disk(str(out / "negatives" / "dataset")):
        risks = r["rejected_risk"]
        assert risks == sorted(risks) and min(risks) > r["chosen_risk"], r["id"]
        assert len(r["rejected"]) == len(r["rejected_family"]) == len(r["rejected_actions"]) == len(risks)
    assert "PL-DPO-NLL + policy negatives − SFT" in text
    check = json.loads((out / "check-pl_nll" / "check.json").read_text())
    assert {"flat", "csn", "csn@extreme"} <= set(check["actions"]) and check["ranking"]["n"] > 0
    assert len(check["records"]["csn"]) == check["rows"] == 12
    # generated-action risk: every generated action rolled out (or counted as a parse failure), the expert reference
    assert "RISK_NOT_AVAILABLE" not in text and "not available" not in text.split("## Generated-action risk")[1][:400]
    base = json.loads((out / "check-base" / "check.json").read_text())
    ref = base["expert_risk"]["all"]
    assert ref["n"] == 12 and ref["parse_failures"] == 0
    assert all(math.isfinite(ref[k]) and 0 <= ref[k] for k in ("risk", "collision", "red_light", "off_road"))
    for key, m in check["risk"].items():
        recs = check["records"][key]
        assert m["all"]["parse_failures"] == sum(not r["ok"] for r in recs), key
        assert all((r["risk"] is None) == (not r["ok"]) for r in recs), key
        assert all(math.isfinite(r["risk"]) for r in recs if r["ok"]), key
    row = re.search(r"^\| expert \| \(chosen action\) \| 12 \| 0 \| ([0-9.]+) \| ([0-9.]+) \|", text, re.M)
    assert row and math.isfinite(float(row.group(1))), text.split("## Generated-action risk")[1][:800]
    assert (out / "risk.png").exists()
    rows = json.loads((out / "closed_loop" / "results.json").read_text())
    assert [r["config"] for r in rows] == ["base", "pldpo"]
    assert (out / "actions.png").exists() and (out / "closed_loop" / "ds.png").exists()
    # the second seed set: its own results, and every verdict of either run side by side in the report
    second = json.loads((out / "closed_loop" / "second_seeds" / "results.json").read_text())
    assert [r["seed"] for r in second[0]["routes"]] == [r["seed"] + 500 for r in rows[0]["routes"]]
    stab = json.loads((out / "closed_loop" / "stability.json").read_text())
    assert [r["label"] for r in stab] == ["PL-DPO-NLL − base"] and "### Stability" in text
    assert "MDE (80 %)" in text
    assert (out / "closed_loop" / "routes" / "pldpo-r00-town01-s1000.png").exists()
    assert "| pldpo | r00-town01 | 1000 |" in text and "### Route pictures (town01)" in text
    # the vision policy: checked with its prefix under csn and vision_only, risk included, paired with SFT
    vision = json.loads((out / "check-vision" / "check.json").read_text())
    assert set(vision["actions"]) == set(vision["risk"]) == {"csn", "vision_only"}
    assert "| vision | vision_only |" in text and "vision + csn − SFT (text only)" in text

    # a second run with the same settings redoes nothing but the report
    stamps = {p.parent.name: p.read_text() for p in out.glob("*/stage.json")}
    t0 = time.perf_counter()
    run_experiment(out, YAML, QUICK)
    assert time.perf_counter() - t0 < 10
    assert {p.parent.name: p.read_text() for p in out.glob("*/stage.json")} == stamps
    # fewer check rows redo the offline checks only: not the training, not the closed loop
    run_experiment(out, YAML, QUICK + ["offline.action_rows=10"])
    now = {p.parent.name: p.read_text() for p in out.glob("*/stage.json")}
    assert all(now[n] == stamps[n] for n in ("data", "tiny_model", "pretrain", "obj-sft", "obj-pl_nll",
                                             "closed_loop"))
    assert all(now[n] != stamps[n] for n in ("check-base", "check-sft", "check-pl_nll"))
    assert json.loads((out / "check-sft" / "check.json").read_text())["rows"] == 10


def test_trainer_action_check_reads_eval_noise(tmp_path):
    """eval.noise reaches the trainer's generated-action check (the callback its caller passes) whole."""
    from types import SimpleNamespace

    from pldpo.training.config import load_train_config
    from pldpo.training.trainer import Trainer

    seen = {}

    def fake_check(model, tok, rows, **kw):
        seen.update(kw)
        return {"csn": {"all": {"parse_rate": 1.0, "ade": 0.5, "fde": 1.0, "turn_acc": None, "stop_go_bal_acc": None}}}

    acc = SimpleNamespace(is_main_process=True, unwrap_model=lambda m: m)
    for overrides, expect in (([], None), (["eval.noise.distance_sigma_m=1.5", "eval.noise.speed_noise_pct=20",
                                            "eval.noise.miss_rate=0.1", "eval.noise.seed=7"], (1.5, 20.0, 0.1, 7))):
        cfg = load_train_config(str(REPO / "configs" / "train" / "tiny_cpu.yaml"), overrides)
        fake = SimpleNamespace(accelerator=acc, cfg=cfg, model=None, tokenizer=None, action_rows=[{}], encoder=None,
                               action_check=fake_check)
        out = Trainer._action_check(fake, None)
        noise = seen["noise"]
        got = None if noise is None else (noise.distance_sigma_m, noise.speed_noise_pct, noise.miss_rate, noise.seed)
        assert got == (None if expect is None else pytest.approx(expect)), got
        assert out["eval/action/csn/ade"] == 0.5
