"""Offline evaluation: re-rendering per condition, scoring, metrics and the info/struct decomposition."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from data_gen.narration import NoiseConfig
from pldpo.evaluation.offline_eval import (
    OfflineEvalSpec,
    decompose,
    evaluate_offline,
    format_offline_markdown,
    load_eval_rows,
)
from pldpo.training.tiny_model import TinyModelSpec

from ..logp_close import assert_logps_close

#: a ~0.1 M parameter model: fast on 2 cores
TEST_SPEC = TinyModelSpec(vocab_size=384, hidden_size=64, num_layers=2, num_heads=4, intermediate_size=128)


def action_text(speed: float, drift: float = 0.0) -> str:
    """Five waypoints 0.5 s apart at ``speed`` [m/s] with lateral ``drift`` [m] per step, then the speed."""
    pts = " ".join(f"({0.5 * k * speed:.1f},{drift * k:.1f})" for k in range(1, 6))
    return f"waypoints: {pts} speed: {speed:.1f}"


def scene(i: int) -> dict:
    hazard = i % 2 == 0
    actors = [{"id": 1, "kind": "pedestrian", "x": 8.0 + i % 5, "y": -3.0, "vx": 0.0, "vy": 1.4}] if hazard else []
    return {"schema": 1, "ego": {"speed": 5.0 + i % 3, "yaw_rate": 0.0, "speed_limit": 8.3},
            "command": ["left", "right", "straight", "follow"][i % 4],
            "road": {"junction_ahead_m": 20.0 + i, "in_junction": False, "lanes_left_open": False,
                     "lanes_right_open": True, "curvature": 0.0},
            "signal": {"state": "none", "elapsed_s": None, "distance_m": None, "stop_sign": False},
            "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
            "actors": actors}


def eval_rows(n: int = 12) -> list[dict]:
    from data_gen.narration import render

    rows = []
    for i in range(n):
        s = scene(i)
        hazard = bool(s["actors"])
        chosen = action_text(1.0 if hazard else 7.0)
        rejected = [action_text(6.0), action_text(10.0), action_text(12.0)] if hazard else [
            action_text(7.0, drift=0.6), action_text(12.0)]
        rows.append({"id": f"r{i:03d}", "scene": json.dumps(s), "prompt": render(s, "csn").text,
                     "chosen": chosen, "rejected": rejected, "scene_type": "pedestrian" if hazard else "normal"})
    return rows


@pytest.fixture(scope="module")
def eval_setup(tmp_path_factory):
    """A tiny model built on these rows plus a LoRA adapter with non-zero B (so policy ≠ reference)."""
    import datasets
    import torch

    from pldpo.policy import load_policy
    from pldpo.training.config import LoraConfig
    from pldpo.training.model import apply_lora
    from pldpo.training.tiny_model import build_tiny_model

    root = tmp_path_factory.mktemp("offline")
    rows = eval_rows()
    datasets.Dataset.from_list(rows).save_to_disk(str(root / "data"))
    model_dir = build_tiny_model(root / "data", root / "model", TEST_SPEC)
    base, _ = load_policy(str(model_dir))
    peft_model = apply_lora(base, LoraConfig(r=4, alpha=8, dropout=0.0))
    torch.manual_seed(0)
    for name, p in peft_model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.5)
    peft_model.save_pretrained(str(root / "adapter"))
    model, tok = load_policy(str(model_dir), adapter_dir=str(root / "adapter"))
    return root, rows, model, tok


def test_decompose_hand_computed():
    """top-1 0.40 / 0.55 / 0.70 → info 0.15, struct 0.15, shares 50 / 50; NLL 2.0 / 1.5 / 1.4 → info +0.5, struct +0.1."""
    per = {c: {"all": {"top1": t, "full_order": 0.1, "kendall_tau": 0.0, "margin": 0.0, "expert_nll": nll, "n": 4}}
           for c, t, nll in (("template", 0.40, 2.0), ("flat", 0.55, 1.5), ("csn", 0.70, 1.4))}
    d = decompose(per)["all"]
    assert d["top1"]["info"] == pytest.approx(0.15) and d["top1"]["struct"] == pytest.approx(0.15)
    assert d["top1"]["share_info"] == pytest.approx(0.5) and d["top1"]["share_struct"] == pytest.approx(0.5)
    assert d["expert_nll"]["info"] == pytest.approx(0.5) and d["expert_nll"]["struct"] == pytest.approx(0.1)
    assert d["expert_nll"]["share_info"] == pytest.approx(0.5 / 0.6)
    assert d["full_order"]["share_info"] is None  # no change at all
    assert decompose({"csn": per["csn"]}) == {}


def test_decompose_guard_with_per_row_samples():
    """Four rows (two pedestrian, two normal); top-1 per row template (0, 0, 0, 0), csn (1, 1, 1, 1): total d = 1
    on every row → CI [1, 1], shares kept. Kendall τ template (0, 0, 0, 0), csn (+1, −1, +1, −0.8): mean total
    0.05, the CI spans 0 → shares None and "not distinguishable from 0" in the markdown."""
    groups = ["pedestrian", "pedestrian", "normal", "normal"]
    samples = {"template": {"top1": [0.0] * 4, "kendall_tau": [0.0] * 4},
               "flat": {"top1": [0.5] * 4, "kendall_tau": [0.0] * 4},
               "csn": {"top1": [1.0] * 4, "kendall_tau": [1.0, -1.0, 1.0, -0.8]}}
    per = {c: {"all": {"top1": sum(v["top1"]) / 4, "kendall_tau": sum(v["kendall_tau"]) / 4, "full_order": 0.0,
                       "margin": 0.0, "expert_nll": 1.0, "n": 4}} for c, v in samples.items()}
    d = decompose(per, samples, groups)["all"]
    assert (d["top1"]["total_ci_low"], d["top1"]["total_ci_high"]) == (1.0, 1.0)
    assert d["top1"]["share_info"] == pytest.approx(0.5) and d["top1"]["total_verdict"] == "csn better"
    tau = d["kendall_tau"]
    assert tau["total"] == pytest.approx(0.05) and tau["total_ci_low"] < 0.0 < tau["total_ci_high"]
    assert tau["share_info"] is None and tau["total_verdict"] == "not distinguishable from 0"
    md = format_offline_markdown({"n": 4, "conditions": per, "decomposition": {"all": d}})
    assert "| all | kendall_tau |" in md and "not distinguishable from 0" in md and "| 50 % | 50 % |" in md
    assert "no paired CI" in md  # margin etc.: no per-row samples given, so no shares either


def test_load_eval_rows_split_and_errors(tmp_path):
    import datasets

    rows = eval_rows(40)
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "d"))
    assert len(load_eval_rows(tmp_path / "d")) == 40
    held = load_eval_rows(tmp_path / "d", eval_fraction=0.3)
    assert 0 < len(held) < 40 and all("scene" in r for r in held)
    bare = [{k: v for k, v in r.items() if k != "scene"} for r in rows]
    datasets.Dataset.from_list(bare).save_to_disk(str(tmp_path / "bare"))
    with pytest.raises(ValueError, match="scene"):
        load_eval_rows(tmp_path / "bare")
    with pytest.raises(FileNotFoundError):
        load_eval_rows(tmp_path / "missing")
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "data.jsonl").write_text(json.dumps(rows[0]) + "\n{broken\n")
    with pytest.raises(ValueError, match="line 2"):
        load_eval_rows(tmp_path / "j")


def test_evaluate_offline_per_condition_and_scene_type(eval_setup):
    _, rows, model, tok = eval_setup
    report = evaluate_offline(model, tok, rows, OfflineEvalSpec(max_length=512, batch_size=4))
    assert set(report["conditions"]) == {"template", "flat", "csn"}
    for cond, groups in report["conditions"].items():
        assert set(groups) == {"all", "pedestrian", "normal"}, cond
        m = groups["all"]
        assert m["n"] == len(rows)
        assert 0.0 <= m["top1"] <= 1.0 and 0.0 <= m["full_order"] <= m["top1"] + 1e-9
        assert -1.0 <= m["kendall_tau"] <= 1.0 and m["expert_nll"] > 0
    # the three prompts really differ, so the scores differ across conditions
    assert len({report["conditions"][c]["all"]["expert_nll"] for c in ("template", "flat", "csn")}) == 3
    d = report["decomposition"]["all"]["kendall_tau"]
    total = report["conditions"]["csn"]["all"]["kendall_tau"] - report["conditions"]["template"]["all"]["kendall_tau"]
    assert d["info"] + d["struct"] == pytest.approx(total)
    md = format_offline_markdown(report)
    assert "| csn | pedestrian |" in md and "Decomposition" in md


def test_evaluate_offline_base_model_has_zero_rewards(eval_setup):
    """Without an adapter the policy is its own reference: r = 0 for all, so top-1 (strict) is 0 and τ = 0."""
    from pldpo.policy import load_policy

    root, rows, _, _ = eval_setup
    base, tok = load_policy(str(root / "model"))
    report = evaluate_offline(base, tok, rows[:4], OfflineEvalSpec(conditions=["csn"], max_length=512))
    assert report["conditions"]["csn"]["all"]["top1"] == 0.0
    assert report["conditions"]["csn"]["all"]["kendall_tau"] == 0.0
    assert report["decomposition"] == {}


def test_evaluate_offline_noise_changes_prompts_and_is_validated(eval_setup):
    _, rows, model, tok = eval_setup
    clean = evaluate_offline(model, tok, rows, OfflineEvalSpec(conditions=["csn"], max_length=512))
    noisy = evaluate_offline(model, tok, rows, OfflineEvalSpec(conditions=["csn"], max_length=512,
                                                               noise=NoiseConfig(distance_sigma_m=3.0, miss_rate=0.5)))
    assert noisy["noise"]["miss_rate"] == 0.5
    assert clean["conditions"]["csn"]["pedestrian"]["expert_nll"] != noisy["conditions"]["csn"]["pedestrian"]["expert_nll"]
    with pytest.raises(ValueError, match="miss_rate"):
        evaluate_offline(model, tok, rows, OfflineEvalSpec(noise=NoiseConfig(miss_rate=2.0)))
    with pytest.raises(ValueError, match="conditions"):
        evaluate_offline(model, tok, rows, OfflineEvalSpec(conditions=["fancy"]))


def test_cli_offline_writes_report(eval_setup, capsys):
    from pldpo.cli import main

    root, rows, _, _ = eval_setup
    out = root / "report"
    rc = main(["evaluate", "offline", "--adapter", str(root / "adapter"), "--out", str(out), f"data.path={root / 'data'}",
               "data.eval_fraction=0", "eval.conditions=[template,csn]", "data.max_length=512"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / "offline.json").read_text())
    assert set(report["conditions"]) == {"template", "csn"} and report["n"] == len(rows)
    assert "| csn | all |" in (out / "offline.md").read_text()
    rc = main(["evaluate", "offline", "--adapter", str(root / "adapter"), "--out", str(out), f"data.path={root / 'data'}",
               "eval.conditions=[csn]", "eval.noise.miss_rate=3"])
    assert rc == 2 and "noise.miss_rate" in capsys.readouterr().err
    # the old flags still work, each with a deprecation message naming its config field
    rc = main(["evaluate", "offline", "--adapter", str(root / "adapter"), "--data", str(root / "data"),
               "--eval-fraction", "0", "--conditions", "csn", "--max-samples", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0 and "give eval.conditions=[csn] instead" in err and "deprecated" in err
    assert json.loads((out / "offline.json").read_text())["n"] == 2


def test_cli_offline_reads_the_run_config(eval_setup, tmp_path, capsys):
    """--run DIR: data, conditions and the held-out share come from DIR/config.yaml (eval.*, data.*)."""
    import shutil

    from pldpo.cli import main
    from pldpo.training.config import load_train_config
    from pldpo_core.config import save_config

    root, rows, _, _ = eval_setup
    run = tmp_path / "run"
    shutil.copytree(root / "adapter", run / "adapter")
    save_config(load_train_config(None, [f"data.path={root / 'data'}", "data.eval_fraction=0",
                                         "eval.conditions=[flat]", "data.max_length=512"]), run / "config.yaml")
    rc = main(["evaluate", "offline", "--run", str(run), "--out", str(tmp_path / "o"), "eval.max_samples=3"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "o" / "offline.json").read_text())
    assert list(report["conditions"]) == ["flat"] and report["n"] == 3 and report["adapter"] == str(run / "adapter")


# --------------------------------------------------------------------------- #
# a vision policy (#17): the visual prefix in the ranking evaluation
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def vision_setup(eval_setup):
    """eval_setup's adapter plus a seeded BEV encoder saved beside it (a vision policy's adapter directory);
    the projector's output layer is scaled up so the prefix visibly moves the scores."""
    import shutil

    import torch

    from pldpo.policy import load_vision_policy
    from pldpo.training.vision import BevEncoder, save_encoder

    root, rows, _, _ = eval_setup
    shutil.copytree(root / "adapter", root / "vision_adapter", dirs_exist_ok=True)
    torch.manual_seed(3)
    _, _, model, _ = eval_setup
    encoder = BevEncoder(model.config.hidden_size, tokens=4)
    torch.nn.init.normal_(encoder.proj[2].weight, std=0.5)
    save_encoder(encoder, root / "vision_adapter")
    return (root, rows, *load_vision_policy(root / "model", root / "vision_adapter"))


def test_a_vision_policy_needs_the_vision_loader(vision_setup):
    from pldpo.policy import load_policy, load_vision_policy

    root, _, _, _, encoder, ref_encoder = vision_setup
    with pytest.raises(ValueError, match="visual encoder"):
        load_policy(str(root / "model"), adapter_dir=str(root / "vision_adapter"))
    assert encoder.spec["kind"] == "bev" and encoder.spec["tokens"] == 4 and not encoder.training
    assert ref_encoder is None  # the base model holds no encoder: the reference shares the policy's prefix
    text_only = load_vision_policy(root / "model", root / "adapter")  # a text policy: no encoder, same model
    assert text_only[2] is None and text_only[3] is None


def test_evaluate_offline_with_a_visual_prefix(vision_setup):
    """The prefix changes the policy's scores (expert NLL) against the same weights without it; two runs agree
    exactly; vision_only runs (one fixed prompt) and differs from csn; packed = naive with the prefix; and
    vision_only without an encoder is refused."""
    import copy

    import torch

    root, rows, model, tok, encoder, _ = vision_setup
    spec = OfflineEvalSpec(conditions=["csn", "vision_only"], max_length=512, batch_size=4)
    a = evaluate_offline(model, tok, rows, spec, encoder=encoder)
    b = evaluate_offline(model, tok, rows, spec, encoder=encoder)
    assert a == b
    assert a["vision"]["prefix_len"] == 4 and a["vision"]["reference"] == "policy's prefix"
    text = evaluate_offline(model, tok, rows, OfflineEvalSpec(conditions=["csn"], max_length=512, batch_size=4))
    nll = a["conditions"]["csn"]["all"]["expert_nll"]
    assert nll != pytest.approx(text["conditions"]["csn"]["all"]["expert_nll"], rel=1e-4)
    assert a["conditions"]["vision_only"]["all"]["n"] == len(rows)
    assert a["conditions"]["vision_only"]["all"]["expert_nll"] != a["conditions"]["csn"]["all"]["expert_nll"]
    naive = evaluate_offline(model, tok, rows, replace(spec, packed=False), encoder=encoder)
    for cond in spec.conditions:
        for metric in ("expert_nll", "margin", "kendall_tau"):
            assert naive["conditions"][cond]["all"][metric] == pytest.approx(a["conditions"][cond]["all"][metric],
                                                                               rel=1e-4, abs=1e-4), (cond, metric)
    # a reference encoder of its own (as the SFT encoder of a PL-DPO run) changes the rewards, not the NLL
    other = copy.deepcopy(encoder)
    with torch.no_grad():
        other.pos.add_(1.0)
    c = evaluate_offline(model, tok, rows, spec, encoder=encoder, ref_encoder=other)
    assert c["conditions"]["csn"]["all"]["expert_nll"] == pytest.approx(nll)
    assert c["conditions"]["csn"]["all"]["margin"] != pytest.approx(a["conditions"]["csn"]["all"]["margin"])
    with pytest.raises(ValueError, match="vision_only"):
        evaluate_offline(model, tok, rows, spec)
    assert "| vision_only | all |" in format_offline_markdown(a)


def test_candidate_logps_with_a_prefix_packed_equals_naive(eval_setup):
    """scoring.candidate_logps(prefix=...), the one scorer offline evaluation uses with a visual prefix: the
    packed path (prefix once per sample) gives the naive path's log-probs (prefix before every candidate)."""
    import torch

    from pldpo.evaluation.scoring import candidate_logps

    _, rows, model, tok = eval_setup
    prompts = [r["prompt"] for r in rows[:3]]
    cands = [[r["chosen"], *r["rejected"]] for r in rows[:3]]
    prefix = torch.randn(3, 2, model.config.hidden_size, generator=torch.Generator().manual_seed(0))
    packed, naive = (candidate_logps(model, tok, prompts, cands, max_length=512, packed=p, prefix=prefix,
                                     ref_prefix=0.5 * prefix) for p in (True, False))
    for a, b in zip(packed[:2], naive[:2]):  # policy and reference log-probs
        assert_logps_close(a, b)
    assert all(torch.equal(a, b) for a, b in zip(packed[2:], naive[2:]))  # counts and mask: exact
    plain = candidate_logps(model, tok, prompts, cands, max_length=512)
    assert not torch.allclose(plain[0], packed[0])  # the prefix is really fed
