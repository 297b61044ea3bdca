"""`pldpo demo` end to end at reduced size (the README's main command), and its stage skipping."""

import json
import time

import pytest

from pldpo.pipelines.demo import QUICK, run_demo


@pytest.mark.slow
def test_quick_demo_runs_end_to_end_and_skips_finished_stages(tmp_path):
    out = tmp_path / "demo"
    report = run_demo(out, QUICK)
    text = report.read_text()
    for section in ("## Data", "## Training", "## Offline ranking checks", "## Closed loop"):
        assert section in text
    rows = json.loads((out / "closed_loop" / "results.json").read_text())
    assert [r["config"] for r in rows] == ["base", "pldpo+csn+semantic", "expert", "noop"]
    assert all(r["n"] == 4 for r in rows)  # 2 routes x 2 repetitions
    by_id = {r["config"]: r for r in rows}
    assert by_id["expert"]["ds_mean"] >= 85 and by_id["noop"]["ds_mean"] <= 5
    assert (out / "closed_loop" / "ds.png").exists()
    offline = json.loads((out / "offline" / "offline.json").read_text())
    assert set(offline["conditions"]) == {"template", "flat", "csn"}
    assert (out / "pldpo" / "adapter" / "adapter_config.json").exists()
    vision = json.loads((out / "vision" / "actions.json").read_text())  # the vision row (BEV prefix)
    assert set(vision) == {"csn", "vision_only"} and vision["vision_only"]["all"]["n"] == 24
    assert (out / "vision" / "train" / "adapter" / "vision.json").exists()
    assert "## Vision row" in text and "| vision SFT | bev | vision_only |" in text

    # a second run with the same settings redoes nothing, whatever its thread count
    t0 = time.perf_counter()
    run_demo(out, QUICK + ["threads=2"])
    assert time.perf_counter() - t0 < 10
    # changing a closed-loop knob redoes only the closed loop
    stamp = (out / "pldpo" / "stage.json").read_text()
    run_demo(out, QUICK + ["closed_loop.repetitions=1"])
    assert (out / "pldpo" / "stage.json").read_text() == stamp
    rows = json.loads((out / "closed_loop" / "results.json").read_text())
    assert all(r["n"] == 2 for r in rows)


def test_a_demo_stage_names_a_bad_nll_reduction():
    from pldpo.pipelines.demo import DemoStage

    assert DemoStage().check() == [] and DemoStage(nll_reduction="sum").check() == []
    assert DemoStage(nll_reduction="max").check() == ["nll_reduction must be mean or sum, got 'max'"]
    assert DemoStage(stop_repeat=0).check() == ["stop_repeat must be > 0"]
    assert "data.stop_repeat=3" in DemoStage(stop_repeat=3).train_overrides()


def test_demo_threads_must_be_positive():
    from pldpo.pipelines.demo import DemoConfig
    from pldpo_core.config import ConfigError, load_config

    assert load_config(DemoConfig, None, ["threads=2"]).threads == 2
    with pytest.raises(ConfigError, match="threads must be > 0 or null, got 0"):
        load_config(DemoConfig, None, ["threads=0"])
