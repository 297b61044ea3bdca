"""The experiment table: configurations, results.json / markdown / plots, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pldpo.agents import ScriptedGenerator
from pldpo.cli import main
from pldpo.closed_loop import load_suite
from pldpo.experiments import (
    PAPER_CONFIGURATIONS,
    RESULT_KEYS,
    decomposition,
    results_markdown,
    run_configurations,
    select_configurations,
    write_experiment_outputs,
)

ROOT = Path(__file__).resolve().parents[2]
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
    made = []

    def factory(adapter: bool):
        made.append(adapter)
        return ScriptedGenerator(STRAIGHT if adapter else "no idea")

    configs = select_configurations("base,pldpo,pldpo+ttc,pldpo+csn+semantic")
    log: dict = {}
    rows = run_configurations(suite, configs, factory, log=log)
    assert made == [False, True, True, True]
    assert [r["config"] for r in rows] == ["base", "pldpo", "pldpo+ttc", "pldpo+csn+semantic"]
    for r in rows:
        assert all(k in r for k in RESULT_KEYS) and r["n"] == 2 and len(r["routes"]) == 2
        assert r["ds_ci_low"] <= r["ds_mean"] <= r["ds_ci_high"]
    assert rows[0]["ds_mean"] == 0.0 and rows[0]["unparseable_actions"] > 0  # "no idea" never parses
    assert rows[1]["rc_mean"] > 0.0
    assert set(log) == {"base", "pldpo", "pldpo+ttc", "pldpo+csn+semantic"}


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
