"""Reliability of the data commands (issue #14): what --overwrite may delete, atomic final files,
file modes, workers dying with their parent, one-line errors for bad inputs."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from datasets import Dataset, load_from_disk

from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from data_gen.output_dir import MARKER, OutputDirError, check_removable, remove_output_dir
from data_gen.schema import dataset_io
from pldpo.cli import main
from pldpo_core.config import load_config, save_config

REPO = Path(__file__).resolve().parents[3]
TINY = ["num_samples=12", "batch_size=6", "workers=1"]


def tiny_config(*extra) -> GenerateConfig:
    return load_config(GenerateConfig, None, [*TINY, *extra])


SCENE = {"schema": 1, "ego": {"speed": 6.9, "yaw_rate": 0.0, "speed_limit": 8.3}, "command": "left",
         "road": {"junction_ahead_m": 20.0, "in_junction": False, "lanes_left_open": False,
                  "lanes_right_open": True, "curvature": 0.0},
         "signal": {"state": "red", "elapsed_s": 3.2, "distance_m": 18.0, "stop_sign": False},
         "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
         "actors": [{"id": 3, "kind": "pedestrian", "x": 5.0, "y": -2.0, "vx": 0.0, "vy": 1.4}]}


def _user_folder(root: Path) -> Path:
    """A folder of someone's own files (what `--out . --overwrite` used to delete)."""
    root.mkdir(parents=True)
    (root / "notes.txt").write_text("mine")
    (root / "src").mkdir()
    (root / "src" / "main.py").write_text("print('hi')\n")
    return root


# --------------------------------------------------------------------------------------------- #
# item 1: --overwrite deletes only a folder pldpo made, never one holding an input
# --------------------------------------------------------------------------------------------- #
def test_generate_overwrite_refuses_a_folder_it_did_not_make(tmp_path, capsys):
    user = _user_folder(tmp_path / "project")
    code = main(["generate", "--out", str(user), "--overwrite", "--no-progress", *TINY])
    assert code == 2
    err = capsys.readouterr().err
    assert f"refusing to delete {user}" in err and err.count("\n") == 1
    assert (user / "notes.txt").read_text() == "mine" and (user / "src" / "main.py").exists()
    # and without --overwrite it does not write into someone's non-empty folder either
    assert main(["generate", "--out", str(user), "--no-progress", *TINY]) == 2
    assert "not created by pldpo" in capsys.readouterr().err
    assert sorted(p.name for p in user.iterdir()) == ["notes.txt", "src"]


def test_generate_overwrite_refuses_a_folder_holding_the_config(tmp_path, capsys):
    out = tmp_path / "proj"
    generate_dataset(tiny_config(), out, progress=False)  # made by pldpo: marker present
    cfg = out / "my.yaml"
    save_config(tiny_config(), cfg)
    assert main(["generate", "--config", str(cfg), "--out", str(out), "--overwrite", "--no-progress"]) == 2
    assert "contains or lies inside the input" in capsys.readouterr().err
    assert cfg.exists()


def test_generate_overwrite_replaces_its_own_folder(tmp_path):
    out = tmp_path / "data"
    generate_dataset(tiny_config(), out, progress=False)
    assert (out / MARKER).exists()
    summary = generate_dataset(tiny_config("seed=3"), out, overwrite=True, progress=False)
    assert summary["samples"] == 12 and (out / MARKER).exists()
    assert json.loads((out / "run.json").read_text()) == {"shard": [0, 1]}


def test_narrate_overwrite_never_deletes_its_input_or_siblings(tmp_path, capsys):
    runs = tmp_path / "proj" / "runs"
    data = runs / "data"
    scenes = [json.dumps(SCENE)] * 3
    Dataset.from_dict({"id": ["a", "b", "c"], "scene": scenes, "prompt": ["p"] * 3}).save_to_disk(str(data))
    (runs / "sibling").mkdir()
    (runs / "sibling" / "keep.txt").write_text("x")
    assert main(["narrate", "--data", str(data), "--out", str(runs), "--overwrite"]) == 2
    assert "must not be --data" in capsys.readouterr().err
    assert len(load_from_disk(str(data))) == 3 and (runs / "sibling" / "keep.txt").exists()
    # an existing folder not made by pldpo is not replaced either
    other = _user_folder(tmp_path / "mine")
    assert main(["narrate", "--data", str(data), "--out", str(other), "--overwrite"]) == 2
    assert "not created by pldpo" in capsys.readouterr().err
    assert (other / "notes.txt").exists()
    # its own output is replaceable, and carries the marker
    out = tmp_path / "flat"
    assert main(["narrate", "--data", str(data), "--out", str(out), "--condition", "flat"]) == 0
    assert (out / MARKER).exists()
    assert main(["narrate", "--data", str(data), "--out", str(out), "--condition", "csn", "--overwrite"]) == 0


def test_remove_output_dir_rules(tmp_path):
    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / MARKER).write_text("{}")
    inside = ours / "input.yaml"
    inside.write_text("a: 1")
    with pytest.raises(OutputDirError, match="contains or lies inside the input"):
        remove_output_dir(ours, inputs=[inside])
    with pytest.raises(OutputDirError, match="lies inside"):
        check_removable(ours / "sub", inputs=[ours])  # out inside an input
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputDirError, match="not a directory"):
        remove_output_dir(tmp_path / "afile")
    assert remove_output_dir(ours) and not ours.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert remove_output_dir(empty)  # an empty folder holds nothing to lose


# --------------------------------------------------------------------------------------------- #
# item 4: the final dataset is switched atomically
# --------------------------------------------------------------------------------------------- #
def _rows(n, tag):
    return Dataset.from_dict({"id": [f"{tag}-{i}" for i in range(n)], "x": list(range(n))})


def test_save_dataset_kill_mid_write_keeps_the_old_dataset(tmp_path, monkeypatch):
    out = tmp_path / "d"
    out.mkdir()
    dataset_io.save_dataset(_rows(5, "old"), out)
    real_replace = os.replace
    calls = {"n": 0}

    def dying_replace(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:  # after the new Arrow file moved in, before the commit
            raise KeyboardInterrupt("killed")
        return real_replace(src, dst)

    monkeypatch.setattr(dataset_io.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        dataset_io.save_dataset(_rows(7, "new"), out)
    monkeypatch.setattr(dataset_io.os, "replace", real_replace)
    assert load_from_disk(str(out))["id"] == [f"old-{i}" for i in range(5)]
    dataset_io.save_dataset(_rows(7, "new"), out)
    assert load_from_disk(str(out))["id"] == [f"new-{i}" for i in range(7)]
    state = json.loads((out / "state.json").read_text())
    assert sorted(p.name for p in out.glob("data-*.arrow")) == sorted(f["filename"] for f in state["_data_files"])


# --------------------------------------------------------------------------------------------- #
# item 15: files get the user's umask, not mkstemp's 0600
# --------------------------------------------------------------------------------------------- #
def test_atomic_writer_follows_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        dataset_io.atomic_write_text(tmp_path / "a.json", "{}")
        save_config(tiny_config(), tmp_path / "c.yaml")
        os.umask(0o077)
        dataset_io.atomic_write_text(tmp_path / "b.json", "{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "c.yaml").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600
    assert not list(tmp_path.glob(".*.tmp"))


# --------------------------------------------------------------------------------------------- #
# item 13: generate's workers die with their parent
# --------------------------------------------------------------------------------------------- #
def _children(pid: int) -> set[int]:
    kids: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids |= {int(k) for k in (task / "children").read_text().split()}
        except OSError:
            pass
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc to find the workers")
def test_generate_workers_die_with_a_killed_parent(tmp_path):
    cmd = [sys.executable, "-m", "pldpo.cli", "generate", "--out", str(tmp_path / "d"), "--no-progress",
           "--workers", "2", "--num-samples", "20000", "batch_size=200"]
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        workers: set[int] = set()
        while time.time() < deadline and len(workers) < 2:
            time.sleep(0.2)
            workers = _children(proc.pid)
        assert len(workers) >= 2, "the two workers never started"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.time() + 10
        while time.time() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        left = [w for w in workers if _alive(w)]
        for w in left:  # clean up before failing
            os.kill(w, signal.SIGKILL)
        assert not left, f"workers {left} outlived their killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()


# --------------------------------------------------------------------------------------------- #
# item 9: a dotted override sets one key of a table and keeps the rest
# --------------------------------------------------------------------------------------------- #
def test_dotted_override_of_a_table_keeps_the_other_keys(tmp_path):
    from pldpo.training.config import PAPER_BETA_BY_SCENE, load_train_config

    cfg = load_train_config(None, ["loss.beta_by_scene.turn=0.40"])
    assert cfg.loss.beta_by_scene == {**PAPER_BETA_BY_SCENE, "turn": 0.40}
    assert cfg.loss.nll_weight == 0.1  # the rest of the section keeps its defaults too
    (tmp_path / "c.yaml").write_text("stage: sft\nloss:\n  nll_weight: 0.5\n")
    cfg = load_train_config(tmp_path / "c.yaml", ["loss.beta_by_scene.junction=0.3"])
    assert cfg.loss.beta_by_scene == {**PAPER_BETA_BY_SCENE, "junction": 0.3} and cfg.loss.nll_weight == 0.5
    # a table written out in the file is the file's table: the override changes one key of it
    (tmp_path / "t.yaml").write_text("loss:\n  beta_by_scene: {turn: 0.3, normal: 0.1}\n")
    cfg = load_train_config(tmp_path / "t.yaml", ["loss.beta_by_scene.turn=0.4"])
    assert cfg.loss.beta_by_scene == {"turn": 0.4, "normal": 0.1}
    gen = load_config(GenerateConfig, None, ["scene_mix.turn=0.5"])
    assert gen.scene_mix["turn"] == 0.5 and len(gen.scene_mix) == len(GenerateConfig().scene_mix)


def test_demo_stage_never_deletes_a_folder_it_did_not_make(tmp_path):
    from pldpo.pipelines.runner import Stage

    user = _user_folder(tmp_path / "data")  # `pldpo demo --out .` next to someone's data/ folder
    with pytest.raises(OutputDirError, match="refusing to delete"):
        Stage(tmp_path, "data", "k1").start()
    assert (user / "notes.txt").exists()
    stage = Stage(tmp_path, "fresh", "k1")
    stage.start()
    stage.finish()
    (stage.dir / "old-output.txt").write_text("x")
    Stage(tmp_path, "fresh", "k2").start()  # its own stale output is replaced
    assert not (stage.dir / "old-output.txt").exists() and (stage.dir / MARKER).exists()
