"""End to end: `pldpo generate` datasets — ranking invariants, determinism, shards, resume, CLI."""

import json

import numpy as np
import pytest
from datasets import concatenate_datasets, load_from_disk

from data_gen.generation.batches import draw_matching_scenes, scene_types_for
from data_gen.generation.generate import _beside, generate_dataset, parse_shard
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.risk import COMPONENTS
from data_gen.schema.actions import parse_action
from data_gen.sim.scenario import classify
from data_gen.sim.scene_batch import SCENE_TYPES
from pldpo.cli import main
from pldpo_core.config import ConfigError, load_config

SMALL = ["num_samples=150", "batch_size=40", "workers=1"]


def small_config(*extra) -> GenerateConfig:
    return load_config(GenerateConfig, None, [*SMALL, *extra])


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "data"
    summary = generate_dataset(small_config(), out, formats=("parquet", "jsonl", "pairwise"), progress=False)
    return out, summary, load_from_disk(str(out))


def test_every_row_keeps_the_ranking_invariants(small_run):
    out, summary, ds = small_run
    cfg = small_config()
    assert len(ds) == 150 == summary["samples"]
    assert len(set(ds["id"])) == len(ds)
    for row in ds:
        k = len(row["rejected"])
        assert 1 <= k <= cfg.rejected_k[row["scene_type"]]
        assert len(row["rejected_risk"]) == len(row["rejected_level"]) == len(row["rejected_family"]) == k
        assert all(r > row["chosen_risk"] for r in row["rejected_risk"])  # strictly riskier
        assert all(a <= b for a, b in zip(row["rejected_risk"], row["rejected_risk"][1:]))  # rank order
        assert set(row["rejected_level"]) <= {"critical", "high", "medium"}
        assert row["chosen"] not in row["rejected"]
        assert np.array_equal(parse_action(row["chosen"]), row["chosen_action"])
        for text, nums in zip(row["rejected"], row["rejected_actions"]):
            assert np.array_equal(parse_action(text), nums)
        comps = json.loads(row["risk_components"])
        assert len(comps) == k + 1 and set(comps[0]) == set(COMPONENTS)
        assert row["beta"] == cfg.beta_by_scene[row["scene_type"]]
        scene = json.loads(row["scene"])
        assert scene["schema"] == 1 and row["prompt"]


def test_rows_are_branch_points_of_drives_along_the_whole_route(small_run):
    """Rows keep their route, branch time and position; turn rows cover the approach, the
    junction and its exit, and road.in_junction is true where the ego is in a junction."""
    _, summary, ds = small_run
    scenes = [json.loads(s) for s in ds["scene"]]
    in_j = np.array([s["road"]["in_junction"] for s in scenes])
    assert in_j.mean() >= 0.08
    assert all(p == s["road"]["phase"] for p, s in zip(ds["phase"], scenes))
    assert all(0.5 <= t <= 2.0 for t in ds["branch_time_s"]) and all(r >= 0.0 for r in ds["route_s"])
    turn_phases = {p for p, t in zip(ds["phase"], ds["scene_type"]) if t == "turn"}
    assert {"approach", "junction", "exit"} <= turn_phases
    for scene, phase in zip(scenes, ds["phase"]):
        if phase == "junction":
            assert scene["road"]["in_junction"] and scene["road"]["junction_ahead_m"] == 0.0


def test_rows_are_labelled_by_their_scene(small_run):
    """Each row holds the type requested for its index, and that is the classifier's verdict on
    the scene (a mismatching scene is redrawn, never relabelled)."""
    _, summary, ds = small_run
    cfg = small_config()
    index = np.array([int(i.rsplit("-", 1)[1]) for i in ds["id"]])
    requested = scene_types_for(index, cfg.shares())
    assert ds["scene_type"] == [SCENE_TYPES[t] for t in requested]
    assert summary["type_mismatch_kept"] == 0
    rng = np.random.default_rng(7)
    types = np.arange(len(SCENE_TYPES)).repeat(20)
    branches, label, _ = draw_matching_scenes(rng, types, cfg, rng.integers(0, cfg.num_routes, len(types)))
    assert np.array_equal(label, types) and np.array_equal(classify(branches.snap), types)


def test_scenes_pass_the_scene_loader_and_prompts_are_narrated(small_run):
    """The scene column is valid input for the narration hook, and the prompt is its rendering."""
    scene_mod = pytest.importorskip("data_gen.schema.scene")
    narration = pytest.importorskip("data_gen.narration")
    _, _, ds = small_run
    for row in ds.select(range(40)):
        scene = json.loads(row["scene"])
        scene_mod.load_scene(scene)
        assert row["prompt"] == narration.render(scene, "csn").text


def test_exports(small_run):
    out, _, ds = small_run
    assert (out / "data.parquet").exists() and (out / "data.jsonl").exists()
    assert len((out / "data.jsonl").read_text().splitlines()) == len(ds)
    pairs = load_from_disk(str(out / "pairwise"))
    assert len(pairs) == sum(len(r) for r in ds["rejected"])
    assert set(pairs.column_names) >= {"prompt", "chosen", "rejected"}
    first = ds[0]
    mine = pairs.filter(lambda p: p["id"] == first["id"])
    assert mine["rejected"] == first["rejected"] and set(mine["chosen"]) == {first["chosen"]}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["short_of_k_share"] < 0.05
    assert abs(sum(summary["scene_type_share"].values()) - 1.0) < 1e-3


def test_deterministic_and_shards_union_to_the_single_run(tmp_path, small_run):
    _, _, full = small_run
    again = generate_dataset(small_config(), tmp_path / "again", progress=False)
    assert again["samples"] == len(full)
    assert load_from_disk(str(tmp_path / "again")).to_list() == full.to_list()
    parts = []
    for i in range(3):
        generate_dataset(small_config("workers=2"), tmp_path / f"shard{i}", shard=(i, 3), progress=False)
        parts.append(load_from_disk(str(tmp_path / f"shard{i}")))
    ids = [set(p["id"]) for p in parts]
    assert not (ids[0] & ids[1]) and not (ids[1] & ids[2]) and not (ids[0] & ids[2])
    union = concatenate_datasets(parts).sort("id")
    assert union.to_list() == full.sort("id").to_list()


def test_resume_regenerates_only_missing_batches(tmp_path, small_run):
    _, _, full = small_run
    out = tmp_path / "resume"
    generate_dataset(small_config(), out, progress=False)
    (out / "chunks" / "batch-000002.stats.json").unlink()  # as if killed while writing batch 2
    summary = generate_dataset(small_config(), out, progress=False)
    assert summary["resumed_batches"] == 3 and summary["generated_samples"] == 40
    assert load_from_disk(str(out)).to_list() == full.to_list()
    with pytest.raises(ConfigError, match="different run"):
        generate_dataset(small_config("seed=5"), out, progress=False)


def test_controls_format(tmp_path):
    generate_dataset(small_config("num_samples=20", "action_format=controls"), tmp_path / "c", progress=False)
    ds = load_from_disk(str(tmp_path / "c"))
    for row in ds:
        assert row["action_format"] == "controls"
        assert row["chosen"].startswith("steering:")
        assert np.array_equal(parse_action(row["chosen"], "controls"), row["chosen_action"])


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["generate", "--num-samples", "30", "--seed", "3", "--out", str(out), "--no-progress",
                 "batch_size=15", "workers=1"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "scene types" in printed and "short of K" in printed
    assert len(load_from_disk(str(out))) == 30
    assert main(["generate", "--out", str(tmp_path / "bad"), "scene_mix.tunnel=0.5"]) == 2
    assert "scene_mix has unknown scene types ['tunnel']" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path / "bad"), "--shard", "3/2"]) == 2


def test_parse_shard():
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


@pytest.mark.slow
def test_mix_and_short_share_at_10k(tmp_path):
    """10k samples of the paper config: scene-type shares within 1 pp, < 1 % short of K."""
    cfg = load_config(GenerateConfig, None, ["num_samples=10000"])
    summary = generate_dataset(cfg, tmp_path / "10k", progress=False)
    assert summary["samples"] == 10_000
    for t, share in summary["scene_type_requested"].items():
        assert abs(summary["scene_type_share"][t] - share) < 0.01, t
    assert summary["short_of_k_share"] < 0.01


def test_mixed_prompt_condition(tmp_path):
    """`prompt_condition=mixed` renders each prompt in one condition picked from its id, recorded per row."""
    from data_gen.narration import render

    generate_dataset(small_config("num_samples=60", "prompt_condition=mixed"), tmp_path / "m", progress=False)
    ds = load_from_disk(str(tmp_path / "m"))
    assert set(ds["prompt_condition"]) == {"template", "flat", "csn"}
    for row in ds:
        assert row["prompt"] == render(json.loads(row["scene"]), row["prompt_condition"]).text


def test_standstill_branch_points_pull_away(tmp_path):
    """Some normal rows start at rest (a route start): the prompt says 0 km/h, the expert pulls away, and
    staying at rest (over_timid_stop) is among the rejected, riskier than the expert by its lost progress."""
    generate_dataset(small_config("num_samples=160", "scene_mix={normal: 1.0, turn: 0, braking: 0, speed_adjust: 0, junction: 0, pedestrian: 0, red_light: 0}", "prompt_condition=csn"),
                     tmp_path / "s", progress=False)
    rest = [r for r in load_from_disk(str(tmp_path / "s")) if json.loads(r["scene"])["ego"]["speed"] == 0.0]
    assert 5 <= len(rest) <= 25  # STARTING_SHARE = 8 % of 160
    stays = 0
    for row in rest:
        assert row["prompt"].startswith("[EGO] speed 0 km/h")
        chosen = np.asarray(row["chosen_action"])
        assert chosen[8] > 2.0 and chosen[10] > 2.0, row["chosen"]  # last waypoint ahead, target speed [m/s]
        # K = 2 for normal rows: staying at rest is one of the two accepted candidates unless drawn late
        for family, r in zip(row["rejected_family"], row["rejected_risk"]):
            if family == "over_timid_stop":
                assert r > row["chosen_risk"] + 0.5, row["id"]
                stays += 1
    assert stays >= len(rest) // 2


@pytest.mark.parametrize("forked", [True, False])
def test_label_checks_beside_the_save_return_their_result_and_raise_their_error(forked):
    """generate runs the label checks in a forked child while it saves the dataset: the child's result comes
    back, its error is raised in the parent with its message, and the save's own error is not swallowed."""
    done = []
    assert _beside(lambda: {"checks": [1, 2]}, lambda: done.append(1), forked=forked) == {"checks": [1, 2]}
    assert done == [1]
    error = RuntimeError if forked else ZeroDivisionError
    with pytest.raises(error, match="division by zero"):
        _beside(lambda: 1 / 0, lambda: None, forked=forked)
    with pytest.raises(OSError, match="disk full"):
        _beside(lambda: {}, lambda: (_ for _ in ()).throw(OSError("disk full")), forked=forked)
