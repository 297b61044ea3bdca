"""The experiment table: configurations, results.json / markdown / plots, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pldpo.cli import main
from pldpo.evaluation.agents import ScriptedGenerator
from pldpo.evaluation.closed_loop import load_suite
from pldpo.evaluation.comparisons import (
    PAIRED_COMPARISONS,
    PAPER_CONFIGURATIONS,
    RESULT_KEYS,
    decomposition,
    effect_power,
    paired_by_town,
    paired_differences,
    results_markdown,
    run_configurations,
    select_configurations,
    stability,
    write_experiment_outputs,
)

ROOT = Path(__file__).resolve().parents[3]
PAPER16 = ROOT / "configs" / "eval" / "paper16.yaml"
STRAIGHT = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"
IDS = ["base", "base+csn", "base+flat", "base+semantic", "pldpo", "pldpo+ttc", "pldpo+semantic", "pldpo+csn",
       "pldpo+csn+semantic", "pldpo+flat"]


def tiny_suite_yaml(tmp_path: Path) -> Path:
    """Two 60 m routes of the paper suite, short blocking time: a CLI run takes about a second."""
    suite = load_suite(PAPER16)
    lines = ["name: tiny", "repetitions: 1", "blocked_time_s: 3.0", "routes:"]
    for r in suite.routes[:2]:
        lines += [f"  - {{name: {r.name}, town: {r.town}, index: {r.index}, weather: {r.weather}, "
                  f"length_m: 60.0, seed: {r.seed}}}"]
    path = tmp_path / "tiny.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_ten_paper_configurations():
    assert [c.id for c in PAPER_CONFIGURATIONS] == IDS
    by_id = {c.id: c for c in PAPER_CONFIGURATIONS}
    assert not by_id["base"].adapter and by_id["base"].condition == "template" and by_id["base"].safety == "none"
    assert by_id["base+semantic"].safety == "semantic" and not by_id["base+semantic"].adapter
    assert by_id["pldpo+ttc"].safety == "ttc" and by_id["pldpo+ttc"].adapter
    assert (by_id["pldpo+csn+semantic"].condition, by_id["pldpo+csn+semantic"].safety) == ("csn", "semantic")
    assert by_id["pldpo"].label == "PL-DPO-NLL"
    assert [c.id for c in select_configurations("all")] == IDS
    assert [c.id for c in select_configurations("pldpo+flat, base")] == ["pldpo+flat", "base"]
    with pytest.raises(ValueError, match="unknown configuration"):
        select_configurations("base,pldpo+lidar")


def row(config: str, ds: float) -> dict:
    return {"config": config, "label": config, "ds_mean": ds, "ds_ci_low": ds - 5, "ds_ci_high": ds + 5,
            "rc_mean": ds, "is_mean": 1.0, "n": 16, "interventions": 0}


def routed(config: str, ds_by_run: list[float]) -> dict:
    """A row with per-route runs on two routes × two repetitions (keys (r0, 0), (r0, 1000), (r1, 5), (r1, 1005))."""
    keys = [("r0", 0), ("r0", 1000), ("r1", 5), ("r1", 1005)]
    r = row(config, sum(ds_by_run) / len(ds_by_run))
    r["routes"] = [{"route": k[0], "seed": k[1], "ds": v} for k, v in zip(keys, ds_by_run)]
    return r


def test_decomposition_hand_computed():
    """DS 40 (template), 50 (flat), 70 (csn): info +10, struct +20, shares 1/3 and 2/3."""
    rows = [row("pldpo", 40.0), row("pldpo+flat", 50.0), row("pldpo+csn", 70.0), row("base", 10.0)]
    d = decomposition(rows)
    assert list(d) == ["pldpo"]
    assert d["pldpo"]["info"] == pytest.approx(10.0) and d["pldpo"]["struct"] == pytest.approx(20.0)
    assert d["pldpo"]["share_info"] == pytest.approx(1 / 3) and d["pldpo"]["share_struct"] == pytest.approx(2 / 3)
    md = results_markdown(rows)
    assert "| pldpo+csn |" in md and "share info" in md


def test_write_outputs_checks_rows_and_writes_plots(tmp_path):
    rows = [row(i, 10.0 * k) for k, i in enumerate(IDS)]
    paths = write_experiment_outputs(rows, tmp_path)
    assert json.loads(paths["json"].read_text()) == rows
    for name in ("ds", "decomposition"):
        assert paths[name].stat().st_size > 1000 and paths[name].read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="lacks"):
        write_experiment_outputs([{"config": "x"}], tmp_path)


def test_run_configurations_with_a_scripted_model(tmp_path):
    suite = load_suite(tiny_suite_yaml(tmp_path))
    made = {}

    def factory(adapter: bool):
        made[adapter] = ScriptedGenerator(STRAIGHT if adapter else "no idea")
        return made[adapter]

    configs = select_configurations("base,pldpo,pldpo+ttc,pldpo+csn+semantic")
    log: dict = {}
    rows = run_configurations(suite, configs, factory, log=log)
    made_calls = made[True].calls
    assert list(made) == [False, True]  # one generator per model, shared by its configurations
    # the three adapter configurations query in lockstep: one call per query step of the longest, not one each
    alone = []
    for cfg, joint in zip(configs[1:], rows[1:]):
        (row_alone,) = run_configurations(suite, [cfg], factory)
        alone.append(made[True].calls)
        assert row_alone["routes"] == joint["routes"]  # driving alongside others changes nothing
    assert made_calls == max(alone) < sum(alone)
    assert [r["config"] for r in rows] == ["base", "pldpo", "pldpo+ttc", "pldpo+csn+semantic"]
    for r in rows:
        assert all(k in r for k in RESULT_KEYS) and r["n"] == 2 and len(r["routes"]) == 2
        assert r["ds_ci_low"] <= r["ds_mean"] <= r["ds_ci_high"]
    assert rows[0]["ds_mean"] == 0.0 and rows[0]["unparseable_actions"] > 0  # "no idea" never parses
    assert rows[1]["rc_mean"] > 0.0
    assert set(log) == {"base", "pldpo", "pldpo+ttc", "pldpo+csn+semantic"}
    paired = paired_differences(rows)  # the real rows pair up by (route, seed)
    assert [(p["a"], p["b"], p["n"]) for p in paired] == [("pldpo", "base", 2), ("pldpo+ttc", "pldpo", 2)]
    assert paired[0]["mean"] == pytest.approx(rows[1]["ds_mean"] - rows[0]["ds_mean"])


def test_cli_closed_loop_expert_and_noop(tmp_path, capsys):
    suite = tiny_suite_yaml(tmp_path)
    for agent in ("expert", "noop"):
        out = tmp_path / agent
        assert main(["evaluate", "closed-loop", "--suite", str(suite), "--agent", agent, "--out", str(out),
                     "--no-progress"]) == 0
        rows = json.loads((out / "results.json").read_text())
        assert len(rows) == 1 and rows[0]["config"] == agent and rows[0]["n"] == 2
        assert (out / "results.md").exists() and (out / "ds.png").exists() and (out / "suite.yaml").exists()
    expert = json.loads((tmp_path / "expert" / "results.json").read_text())[0]
    noop = json.loads((tmp_path / "noop" / "results.json").read_text())[0]
    assert expert["ds_mean"] >= 85.0 and noop["ds_mean"] <= 1.0


def test_cli_errors_are_one_line(tmp_path, capsys):
    suite = tiny_suite_yaml(tmp_path)
    rc = main(["evaluate", "closed-loop", "--suite", str(suite), "--configurations", "base,warp", "--out",
               str(tmp_path / "x"), "--no-progress"])
    assert rc == 2 and "unknown configuration" in capsys.readouterr().err
    rc = main(["evaluate", "closed-loop", "--suite", str(suite), "--agent", "policy", "--out", str(tmp_path / "y")])
    assert rc == 2 and "--model" in capsys.readouterr().err
    rc = main(["evaluate", "closed-loop", "--suite", str(tmp_path / "missing.yaml"), "--agent", "expert",
               "--out", str(tmp_path / "z")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_cli_configurations_with_the_tiny_model(tmp_path, tiny_model_dir):
    """Two configurations of the real LM path (base model only: no adapter needed), one short route."""
    path = tiny_suite_yaml(tmp_path)
    one = tmp_path / "one.yaml"
    text = path.read_text().splitlines()
    one.write_text("\n".join(text[:-1]) + "\n")  # the first route only
    assert len(load_suite(one).routes) == 1
    out = tmp_path / "table"
    rc = main(["evaluate", "closed-loop", "--suite", str(one), "--model", str(tiny_model_dir),
               "--configurations", "base,base+semantic", "--max-new-tokens", "40", "--set", "blocked_time_s=1.0",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["config"] for r in rows] == ["base", "base+semantic"]
    assert (out / "interventions.json").exists()


def test_paired_differences_only_for_configurations_present():
    """pldpo = base + 10 on every run → Δ = +10, CI [10, 10]; csn − template: d = (+20, −20, +20, −20) → Δ 0,
    CI [−20, 20] (a resample is all +20 with probability 1/16 > 2.5 %) → not distinguishable; no flat, ttc,
    supervisor rows → those differences are left out."""
    base = [20.0, 40.0, 60.0, 80.0]
    rows = [routed("base", base), routed("pldpo", [v + 10 for v in base]),
            routed("pldpo+csn", [v + 10 + d for v, d in zip(base, (20, -20, 20, -20))])]
    paired = paired_differences(rows)
    assert [(p["a"], p["b"]) for p in paired] == [("pldpo", "base"), ("pldpo+csn", "pldpo")]
    first, second = paired
    assert (first["mean"], first["ci_low"], first["ci_high"], first["n"]) == (10.0, 10.0, 10.0, 4)
    assert first["verdict"] == "pldpo better" and first["label"] == "PL-DPO-NLL − base"
    assert second["mean"] == 0.0 and second["ci_low"] == pytest.approx(-20.0)
    assert second["ci_high"] == pytest.approx(20.0) and second["verdict"] == "not distinguishable from 0"
    md = results_markdown(rows)
    assert "## Paired differences" in md
    assert "| PL-DPO-NLL − base | pldpo | base | +10.0 | [+10.0, +10.0] | 0.0 | 0.0 | 4 |" in md
    # d = (20, −20, 20, −20): s_d = √(4 · 400 / 3) = 23.094, MDE = 2.8016 · 23.094 / √4 = 32.35
    assert second["mde"] == pytest.approx(32.35, abs=0.01) and second["half_width"] == pytest.approx(20.0)
    assert "| CSN on PL-DPO-NLL, +8.0 DS | pldpo+csn − pldpo (DS) | +0.0 | [-20.0, +20.0] | 4 | 32.3 | no |" in md
    assert {(a, b) for a, b, _ in PAIRED_COMPARISONS} >= {("pldpo+csn", "pldpo+flat"), ("pldpo+ttc", "pldpo"),
                                                          ("pldpo+csn+semantic", "pldpo+csn"),
                                                          ("pldpo+semantic", "pldpo")}
    rows[1]["routes"] = rows[1]["routes"][:3]  # one pair missing: a clear error naming it
    with pytest.raises(ValueError, match=r"route 'r1', seed 1005\) is in base but not in pldpo"):
        paired_differences(rows)


def test_decomposition_guard_prints_shares_only_for_a_distinguishable_total():
    """DS template 40 and flat 50 on all four runs (info = +10 both times).

    Case 1: csn = (80, 60, 80, 60), mean 70: total d = (40, 20, 40, 20), Δ = 30, CI inside [20, 40]
    → shares info 10 / 30 = 33 %, struct 20 / 30 = 67 %.
    Case 2: csn = (72, 10, 72, 10), mean 41: d = (32, −30, 32, −30), Δ = 1; a resample is all −30
    (all +32) with probability 1/16 > 2.5 %, so the CI is [−30, 32] and spans 0 → no shares
    (the plain ratios would be info +10 / 1 = 1000 % and struct −9 / 1 = −900 %).
    """
    t, f = routed("pldpo", [40.0] * 4), routed("pldpo+flat", [50.0] * 4)
    good = decomposition([t, f, routed("pldpo+csn", [80.0, 60.0, 80.0, 60.0])])["pldpo"]
    assert good["total"] == pytest.approx(30.0) and 20.0 <= good["total_ci_low"] < good["total_ci_high"] <= 40.0
    assert good["share_info"] == pytest.approx(1 / 3) and good["share_struct"] == pytest.approx(2 / 3)
    assert good["total_verdict"] == "pldpo+csn better" and good["n_pairs"] == 4
    rows = [t, f, routed("pldpo+csn", [72.0, 10.0, 72.0, 10.0])]
    bad = decomposition(rows)["pldpo"]
    assert bad["total"] == pytest.approx(1.0) and bad["total_ci_low"] < 0.0 < bad["total_ci_high"]
    assert bad["share_info"] is None and bad["share_struct"] is None
    assert bad["total_verdict"] == "not distinguishable from 0"
    md = results_markdown(rows)
    assert "| not distinguishable from 0 | – |" in md and "1000 %" not in md and "-900 %" not in md
    assert "| 33 % | 67 % |" in results_markdown([t, f, routed("pldpo+csn", [80.0, 60.0, 80.0, 60.0])])
    # rows without per-route runs: no paired CI, so no shares are printed either
    assert "| no paired CI | – |" in results_markdown([row("pldpo", 40.0), row("pldpo+flat", 50.0),
                                                        row("pldpo+csn", 70.0)])


def test_write_outputs_paired_json_and_plot(tmp_path):
    base = [20.0, 40.0, 60.0, 80.0]
    rows = [routed("base", base), routed("pldpo", [v + 10 for v in base]), routed("pldpo+ttc", base)]
    paths = write_experiment_outputs(rows, tmp_path)
    assert json.loads(paths["json"].read_text()) == rows  # results.json stays the list of rows
    paired = json.loads(paths["paired_json"].read_text())
    assert [(p["a"], p["b"], p["mean"]) for p in paired] == [("pldpo", "base", 10.0), ("pldpo+ttc", "pldpo", -10.0)]
    assert paired[1]["verdict"] == "pldpo better"
    assert paths["paired"].read_bytes()[:4] == b"\x89PNG" and "Paired differences" in paths["markdown"].read_text()


def test_by_town_split_and_stability_of_verdicts():
    """Runs on r0 are in town01, r1 in town05: each side's difference uses its own runs only."""
    def towned(config, ds):
        r = routed(config, ds)
        for x in r["routes"]:
            x["town"] = "town01" if x["route"] == "r0" else "town05"
        return r

    rows = [towned("base", [50.0, 50.0, 50.0, 50.0]), towned("pldpo", [60.0, 62.0, 40.0, 44.0])]
    split = paired_by_town(rows)
    (home,), (away,) = split["town01"], split["other towns"]
    assert (home["mean"], home["n"]) == (11.0, 2) and (away["mean"], away["n"]) == (-8.0, 2)
    assert "## By town" in results_markdown(rows)
    again = paired_differences([towned("base", [50.0] * 4), towned("pldpo", [40.0, 45.0, 41.0, 44.0])])
    (row,) = stability(paired_differences(rows), again)
    assert row["label"] == "PL-DPO-NLL − base" and not row["same_sign"] and not row["same_verdict"]
    (same,) = stability(again, again)
    assert same["same_sign"] and same["same_verdict"]


def test_effect_power_against_the_paper_effects():
    """base+csn − base per pair d = (12, 14, 10, 12): s_d = √(8 / 3) = 1.633, MDE = 2.8016 · 1.633 / 2 = 2.287 ≤ 10.1,
    so the run could detect the paper's CSN effect on LMDrive; identical pairs (MDE 0) claim nothing."""
    rows = [routed("base", [50.0] * 4), routed("base+csn", [62.0, 64.0, 60.0, 62.0])]
    (q,) = effect_power(rows)
    assert q["effect"].startswith("CSN on LMDrive") and (q["a"], q["b"]) == ("base+csn", "base")
    assert q["mde"] == pytest.approx(2.287, abs=1e-3) and q["detectable"]
    (same,) = effect_power([routed("base", [50.0] * 4), routed("base+csn", [50.0] * 4)])
    assert same["mde"] == 0.0 and not same["detectable"]
