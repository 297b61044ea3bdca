"""`pldpo iterate`: on-policy rounds at --quick size, each round's data kept and collected by the previous
round's policy, resume, a new round redoing only what depends on it, the data and reference knobs, the YAML."""

from __future__ import annotations

import json
from pathlib import Path

import datasets
import pytest

from pldpo.pipelines.on_policy import keep_riskiest, run_iterate
from pldpo.pipelines.on_policy_config import QUICK, OnPolicyConfig, comparisons, policy_names
from pldpo_core.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "configs" / "experiments" / "on_policy.yaml"


def test_yaml_mirrors_the_config_defaults():
    assert load_config(OnPolicyConfig, str(YAML)) == OnPolicyConfig()


def test_bad_settings_are_reported_at_once():
    with pytest.raises(ConfigError) as err:
        load_config(OnPolicyConfig, None, ["objectives.names=[sft]", "rounds.reference=teacher", "rounds.data=all",
                                           "collect.iteration=2", "closed_loop.conditions=[loud]", "rounds.count=0",
                                           "rounds.max_rejected=0"])
    text = str(err.value)
    for word in ("objectives.names", "teacher", "'all'", "collect.iteration", "loud", "count", "max_rejected"):
        assert word in text


def test_every_round_is_compared_with_both_off_policy_policies():
    cfg = load_config(OnPolicyConfig, None, ["rounds.count=3"])
    assert policy_names(cfg) == ["base", "sft", "pl_nll", "on_policy-1", "on_policy-2", "on_policy-3"]
    pairs = {(a, b) for a, b, _ in comparisons(cfg)}
    for k in (1, 2, 3):
        assert {(f"on_policy-{k}", "sft"), (f"on_policy-{k}", "pl_nll"), (f"on_policy-{k}", "base")} <= pairs
    assert ("on_policy-3", "on_policy-1") in pairs


def _stages(log: str) -> dict[str, str]:
    """stage name -> running | skipped, from the runner's ``[i/n] name: what (state)`` lines."""
    out = {}
    for line in log.splitlines():
        if line.startswith("[") and "] " in line and line.endswith(")"):
            name = line.split("] ", 1)[1].split(":", 1)[0]
            out[name] = "skipped" if line.endswith("(up to date, skipped)") else "running"
    return out


def test_quick_rounds_collect_with_the_previous_policy_and_resume(tmp_path, capsys):
    out = tmp_path / "iter"
    quick = QUICK + ["threads=1", "closed_loop.stability_seed_offset=500"]
    report = run_iterate(out, YAML, quick)
    text = report.read_text()
    for section in ("## The answers", "## The rounds", "## Closed loop", "### Paired DS", "### Stability", "## Offline"):
        assert section in text
    assert "round 2 − SFT" in text and "round 2 − off-policy" in text and "round 2 − round 1" in text
    rounds = [datasets.load_from_disk(str(out / f"round-{k}-data" / "dataset")) for k in (1, 2)]
    assert [set(ds["iteration"]) for ds in rounds] == [{1}, {2}]
    # round 1 is collected by the base, round 2 by round 1's merged policy (rounds.reference=previous)
    assert {r.split("@")[0] for r in rounds[0]["policy_run"]} == {"pretrain/model"}
    assert {r.split("@")[0] for r in rounds[1]["policy_run"]} == {"round-1-pldpo/merged"}
    loop = json.loads((out / "closed_loop" / "results.json").read_text())
    assert [r["config"] for r in loop] == [f"{p}+csn" for p in ("base", "sft", "pl_nll", "on_policy-1", "on_policy-2")]
    stable = json.loads((out / "closed_loop" / "stability.json").read_text())
    assert {r["label"] for r in stable} >= {"round 2 − SFT (csn)", "round 2 − round 1 (csn)"}
    seeds = [{x["seed"] for x in json.loads((out / "closed_loop" / f).read_text())[0]["routes"]}
             for f in ("results.json", "second_seeds/results.json")]
    assert seeds[0].isdisjoint(seeds[1])
    pooled = json.loads((out / "closed_loop" / "pooled.json").read_text())  # both sets' pairs together
    assert {p["n"] for p in pooled} == {2}
    capsys.readouterr()

    run_iterate(out, YAML, quick)  # everything up to date
    assert set(_stages(capsys.readouterr().out).values()) == {"skipped"}

    run_iterate(out, YAML, quick + ["rounds.count=3"])  # one more round: only what reads it reruns
    states = _stages(capsys.readouterr().out)
    running = {n for n, s in states.items() if s == "running"}
    assert running == {"round-3-data", "round-3-pldpo", "loop-on_policy-3", "check-on_policy-3"}
    assert set(datasets.load_from_disk(str(out / "round-3-data" / "dataset"))["iteration"]) == {3}


def test_accumulated_rounds_from_the_base(tmp_path):
    out = tmp_path / "acc"
    run_iterate(out, YAML, QUICK + ["threads=1", "rounds.reference=base", "rounds.data=accumulated",
                                    "closed_loop.enabled=false"])
    both = datasets.load_from_disk(str(out / "round-2-pldpo" / "data"))
    assert len(both) == 24 and set(both["iteration"]) == {1, 2}
    # reference = base: round 2 is the base + its own adapter, and round 1's run folder collected round 2
    assert not (out / "round-1-pldpo" / "merged").exists() and (out / "round-2-pldpo" / "adapter").is_dir()
    assert {r.split("@")[0] for r in datasets.load_from_disk(str(out / "round-2-data" / "dataset"))["policy_run"]} \
        == {"round-1-pldpo"}


def test_keep_riskiest_cuts_every_candidate_column_alike():
    comps = [{"collision": float(i)} for i in range(4)]  # the chosen's, then the rejected least risky first
    row = {"rejected": ["a", "b", "c"], "rejected_risk": [0.2, 0.5, 0.9], "rejected_level": ["low", "low", "high"],
           "rejected_family": ["policy", "over_speed", "policy"], "rejected_actions": [[1.0], [2.0], [3.0]],
           "source": ["expert", "policy", "expert", "policy"], "risk_components": json.dumps(comps), "id": "x"}
    cut = keep_riskiest(row, 2)
    assert cut["rejected"] == ["b", "c"] and cut["rejected_risk"] == [0.5, 0.9]
    assert cut["rejected_family"] == ["over_speed", "policy"] and cut["rejected_actions"] == [[2.0], [3.0]]
    assert cut["source"] == ["expert", "expert", "policy"]
    assert json.loads(cut["risk_components"]) == [comps[0], comps[2], comps[3]]
    assert keep_riskiest(row, 3) is row and cut["id"] == "x"
