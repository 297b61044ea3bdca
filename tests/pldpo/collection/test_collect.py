"""pldpo collect: a policy's own drives ranked into a dataset the trainer takes; resume and refusal like generate."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import datasets
import numpy as np
import pytest

from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from data_gen.output_dir import OutputDirError
from data_gen.sim.scene_batch import SCENE_TYPES
from pldpo.cli import main
from pldpo.collection.collect import _Batch, collect_dataset
from pldpo.collection.config import CollectConfig
from pldpo.collection.policy_source import resolve_policy
from pldpo.training.config import load_train_config
from pldpo.training.trainer import train
from pldpo_core.config import ConfigError

REPO = Path(__file__).resolve().parents[3]
SLOW = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"
FAST = "waypoints: (6.0,0.0) (12.0,0.0) (18.0,0.0) (24.0,0.0) (30.0,0.0) speed: 12.0"
STOP = "waypoints: (0.3,0.0) (0.5,0.0) (0.6,0.0) (0.6,0.0) (0.6,0.0) speed: 0.0"


class Scripted:
    """A policy without a model: drives straight at 4 m/s (it leaves the route at curves and turns) and samples
    a slow, a fast and a stopping action plus one unparsable text."""

    def __init__(self, run_id: str = "scripted"):
        self.run_id = run_id

    def greedy(self, prompts):
        return [SLOW] * len(prompts)

    def sample(self, prompts, num, seed):
        return [([SLOW, FAST, STOP, "no action"] * num)[:num] for _ in prompts]


def _collect(out, rule="expert", n=24, policy=None, data_mix=None, **kw):
    cfg = GenerateConfig(num_samples=n, batch_size=12, prompt_condition="mixed",
                         **({"scene_mix": data_mix} if data_mix else {}))
    ccfg = CollectConfig(runs=6, policy_samples=4, chosen=rule, **{"branch_every_s": 1.0, **kw})
    return collect_dataset(cfg, ccfg, policy or Scripted(), out, progress=False)


@pytest.fixture(scope="module")
def lowest(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "lowest"
    return out, _collect(out, "lowest_risk"), datasets.load_from_disk(str(out)).to_list()


def test_lowest_risk_rows_choose_the_least_risky_candidate(lowest):
    _, summary, rows = lowest
    assert len(rows) == summary["samples"] == 24
    for r in rows:
        candidates = [*r["rejected_risk"], *r["policy_risk"], r["expert_risk"]]
        assert r["chosen_risk"] <= min(candidates) + 1e-9, r["id"]
        assert all(x > r["chosen_risk"] + 0.05 for x in r["rejected_risk"]), r["id"]
        assert r["chosen_rule"] == "lowest_risk" and r["chosen_family"] == r["lowest_family"]
        assert len(r["source"]) == 1 + len(r["rejected"])
        for src, fam in zip(r["source"][1:], r["rejected_family"]):
            assert (src == "policy") == (fam == "policy")
    assert {r["prompt_condition"] for r in rows} == {"template", "flat", "csn"}  # mixed: by the row id


def test_expert_rows_choose_the_expert_and_hold_each_action_once(tmp_path):
    """(A policy sample equal to the expert's action: tests/data_gen/generation/test_on_policy.py.)"""

    class Repeater(Scripted):  # every action sampled twice
        def sample(self, prompts, num, seed):
            return [[FAST, FAST, SLOW, SLOW][:num] for _ in prompts]

    _collect(tmp_path / "a", "expert", n=12, policy=Repeater())
    for r in datasets.load_from_disk(str(tmp_path / "a")).to_list():
        assert r["chosen_family"] == "expert" and r["source"][0] == "expert"
        assert r["chosen_risk"] == r["expert_risk"]
        texts = r["rejected"]
        assert r["chosen"] not in texts and len(set(texts)) == len(texts), r["id"]  # rounded actions: no copies
        assert sum(f == "policy" for f in r["rejected_family"]) <= 2  # FAST and SLOW, each once at most


def test_resume_keeps_finished_batches_and_foreign_folders_are_refused(tmp_path, lowest):
    out, summary, rows = lowest
    again = tmp_path / "again"
    shutil.copytree(out, again)
    for f in (again / "chunks").glob("batch-000001.*"):
        f.unlink()
    resumed = _collect(again, "lowest_risk")
    assert resumed["resumed_batches"] == 1
    assert datasets.load_from_disk(str(again)).to_list() == rows  # same seed, same rows
    with pytest.raises(ConfigError, match="holds a different run"):
        _collect(again, "expert")  # other settings
    with pytest.raises(ConfigError, match="holds a different run"):
        _collect(again, "lowest_risk", policy=Scripted("another-policy"))
    gen = tmp_path / "generated"
    generate_dataset(GenerateConfig(num_samples=12, batch_size=12, workers=1), gen, progress=False)
    with pytest.raises(ConfigError, match="holds a different run"):
        _collect(gen, "lowest_risk")  # a generate folder is not a collection
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputDirError):
        _collect(foreign)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_a_tiny_policy_collects_a_dataset_pldpo_train_takes(tiny_model_dir, tmp_path, capsys):
    out = tmp_path / "on-policy"
    code = main(["collect", "--policy", str(tiny_model_dir), "--config", str(REPO / "configs/data/town01.yaml"),
                 "--num-samples", "6", "--seed", "1", "--out", str(out), "--no-progress", "batch_size=6",
                 "collect.runs=3", "collect.policy_samples=2", "collect.max_new_tokens=16"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 6 and summary["policy_samples"] == 12
    rows = datasets.load_from_disk(str(out)).to_list()
    assert {r["policy_run"] for r in rows} == {f"{tiny_model_dir.parent.name}/model@{summary['policy_run'].split('@')[1]}"}
    assert all(r["iteration"] == 1 and len(r["rejected"]) >= 1 for r in rows)
    cfg = load_train_config(REPO / "configs" / "train" / "tiny_cpu.yaml", [
        f"model.name_or_path={tiny_model_dir}", f"data.path={out}", f"train.output_dir={tmp_path / 'run'}",
        "data.eval_fraction=0", "train.per_device_batch_size=2", "train.max_steps=2", "train.eval_every=0",
        "train.save_every=0", "train.log_every=1"])
    result = train(cfg)
    assert result["status"] == "completed" and result["steps"] == 2, result["status"]
    assert result["train_samples"] == 6 and np.isfinite(result["final_train"]["train/loss"])
    code = main(["collect", "--policy", str(tmp_path), "--num-samples", "6", "--out", str(tmp_path / "x")])
    assert code == 2 and "not a model folder" in capsys.readouterr().err


def test_import_lmdrive_with_a_tiny_policy_gives_a_dataset_pldpo_train_takes(tiny_model_dir, tmp_path, capsys):
    """``pldpo import-lmdrive --policy``: the same policy folders and sampling as collect, on the LMDrive fixture."""
    from tests.data_gen.carla_bridge.test_lmdrive_import import write_fixture

    root, out = write_fixture(tmp_path / "lmdrive"), tmp_path / "imported"
    code = main(["import-lmdrive", str(root), "--out", str(out), "--policy", str(tiny_model_dir), "--policy-samples",
                 "2", "--max-routes", "1", "--frame-stride", "20", "policy.max_new_tokens=16", "policy.temperature=0.7"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    rows = datasets.load_from_disk(str(out)).to_list()
    assert summary["policy_run"] == resolve_policy(str(tiny_model_dir)).run_id and summary["policy_samples"] == 2 * 4
    assert {r["policy_run"] for r in rows} == {summary["policy_run"]} and len(rows) == summary["samples"] > 0
    assert all(len(r["source"]) == 1 + len(r["rejected"]) for r in rows)
    cfg = load_train_config(REPO / "configs" / "train" / "tiny_cpu.yaml", [
        f"model.name_or_path={tiny_model_dir}", f"data.path={out}", f"train.output_dir={tmp_path / 'run'}",
        "data.eval_fraction=0", "train.per_device_batch_size=2", "train.max_steps=1", "train.eval_every=0",
        "train.save_every=0", "train.log_every=1"])
    result = train(cfg)
    assert result["status"] == "completed" and np.isfinite(result["final_train"]["train/loss"])


def test_policy_folders_resolve_to_their_base_and_adapter(tiny_model_dir, tmp_path):
    run = tmp_path / "pldpo-run"
    (run / "adapter").mkdir(parents=True)
    (run / "adapter" / "adapter_config.json").write_text("{}")
    (run / "adapter" / "adapter_model.safetensors").write_bytes(b"weights-1")
    (run / "config.yaml").write_text(f"model:\n  name_or_path: {tiny_model_dir}\n")
    src = resolve_policy(str(run))
    assert (src.model, src.adapter) == (str(tiny_model_dir), str(run / "adapter"))
    assert src.run_id.startswith("pldpo-run@")
    (run / "adapter" / "adapter_model.safetensors").write_bytes(b"weights-2")
    assert resolve_policy(str(run)).run_id != src.run_id  # other weights, another run id
    assert resolve_policy(str(tiny_model_dir)).adapter is None
    (run / "config.yaml").write_text("model:\n  name_or_path: nowhere/model\n")
    with pytest.raises(ValueError, match="not a model folder here"):
        resolve_policy(str(run))


def test_a_bad_collect_setting_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(["collect", "--policy", str(tmp_path), "--num-samples", "4", "--out", str(tmp_path / "o"),
                 "collect.chosen=best", "collect.temperature=0"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert "collect.chosen must be one of" in err and "collect.temperature must be > 0" in err
    assert not (tmp_path / "o").exists()


def test_hazard_scenes_take_branch_points_at_their_own_rate(tmp_path):
    """collect.hazard_every_s against collect.branch_every_s: the branch points follow the rates of their scene
    types (a normal scene: 0.5 s / branch_every_s per policy query; any other type: 0.5 s / hazard_every_s)."""
    def hazard_share(out, **kw):
        _collect(out, n=36, **kw)
        return np.mean([r["scene_type"] != "normal" for r in datasets.load_from_disk(str(out)).to_list()])

    towards = hazard_share(tmp_path / "hazard", branch_every_s=60.0, hazard_every_s=0.5)
    away = hazard_share(tmp_path / "normal", branch_every_s=0.5, hazard_every_s=60.0)
    assert towards >= 0.8 and away <= 0.2, (towards, away)


def test_scene_mix_data_keeps_each_type_under_its_share_of_the_types_met():
    """collect.scene_mix=data: a picked state of type t is taken while taken_t < share_t · (taken + 1), the
    shares renormalised over the types met; a type never met takes no share."""
    cfg = GenerateConfig(scene_mix={"turn": 0.5, "normal": 0.25, "braking": 0.25, "speed_adjust": 0.0,
                                    "junction": 0.0, "pedestrian": 0.0, "red_light": 0.0})
    batch = _Batch(None, cfg, CollectConfig(scene_mix="data"), 0, 100)
    turn, normal = SCENE_TYPES.index("turn"), SCENE_TYPES.index("normal")
    batch.met[[turn, normal]] = True  # braking never met: turn 2/3, normal 1/3
    label = np.array([normal] * 6 + [turn] * 6)
    kept = batch._under_quota(np.arange(12), label)
    # normal: 0 < 1/3 · 1 yes, 1 < 1/3 · 2 no, ...; then the turns: 0 < 2/3 · 2, 1 < 2/3 · 3, 2 < 2/3 · 4,
    # 3 < 2/3 · 5 (3.33), 4 < 2/3 · 6 no (4 = 4)
    assert kept.tolist() == [0, 6, 7, 8, 9]


def test_scene_mix_data_never_stalls_on_a_rare_type():
    """A type met once (braking) keeps its share; its quota then shuts out the others, so a state over its quota
    is still taken while the batch has taken fewer than collect.min_take_share (0.05) of the states picked so
    far; at 0 the quota alone decides."""
    cfg = GenerateConfig(scene_mix={"turn": 0.0, "normal": 0.5, "braking": 0.5, "speed_adjust": 0.0,
                                    "junction": 0.0, "pedestrian": 0.0, "red_light": 0.0})
    batch = _Batch(None, cfg, CollectConfig(scene_mix="data"), 0, 100)
    normal, braking = SCENE_TYPES.index("normal"), SCENE_TYPES.index("braking")
    batch.met[[normal, braking]] = True
    batch.taken[normal] = 2  # 2 >= 0.5 · (2 + 1): normal is over its quota
    label = np.array([normal])
    assert batch._under_quota(np.arange(1), label).tolist() == []  # 2 of 1 picked: over the floor
    batch.picked = 100  # 2 taken of 101 picked: below 0.05
    assert batch._under_quota(np.arange(1), label).tolist() == [0]
    batch.ccfg.min_take_share = 0.0
    assert batch._under_quota(np.arange(1), label).tolist() == []


def test_scene_mix_data_takes_fewer_normal_rows(tmp_path):
    """End to end: with every state picked (both rates 0.5 s) and a data mix of 20 % normal rows, scene_mix=data
    gives fewer normal rows than the route rule, whose rows follow the drives' own (mostly normal) states."""
    mix = {t: (0.2 if t == "normal" else 0.8 / (len(SCENE_TYPES) - 1)) for t in SCENE_TYPES}

    def normal_share(out, **kw):
        _collect(out, n=36, branch_every_s=0.5, hazard_every_s=0.5, data_mix=mix, **kw)
        return np.mean([r["scene_type"] == "normal" for r in datasets.load_from_disk(str(out)).to_list()])

    route, data = normal_share(tmp_path / "route"), normal_share(tmp_path / "data", scene_mix="data")
    assert data < route, (route, data)
