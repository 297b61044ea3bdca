"""Bad inputs get one line naming the file / field / value and exit code 2 (issue #14 item 12).

Each case here is a row of docs/bad_inputs.md: what was tried and what the user sees.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import datasets
import pytest
from safetensors import SafetensorError

import pldpo.commands.build_tiny_model as btm
from data_gen.schema.dataset_io import load_saved_dataset
from pldpo.cli import error_line, main
from pldpo.training.data import split_train_eval
from pldpo.training.tiny_model import build_tiny_model
from tests.pldpo.conftest import make_rows

REPO = Path(__file__).resolve().parents[2]
TINY_CONFIG = REPO / "configs" / "train" / "tiny_cpu.yaml"


def _one_error_line(capsys, code) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("pldpo ")]
    assert len(lines) == 1, err
    return lines[0]


def _train(model, data, out, *extra):
    return ["train", "--config", str(TINY_CONFIG), f"model.name_or_path={model}", f"data.path={data}",
            f"train.output_dir={out}", "train.max_steps=1", "data.eval_fraction=0.25", *extra]


def _jsonl_data(tmp_path: Path, rows: list[dict], raw: bytes = b"") -> Path:
    d = tmp_path / "jdata"
    d.mkdir()
    (d / "data.jsonl").write_bytes("".join(json.dumps(r) + "\n" for r in rows).encode() + raw)
    return d


# --------------------------------------------------------------------------------------------- #
# configs and overrides
# --------------------------------------------------------------------------------------------- #
def test_override_that_is_not_yaml(tmp_path, capsys):
    line = _one_error_line(capsys, main(["generate", "--out", str(tmp_path / "o"), "scene_mix={turn: [1"]))
    assert "override 'scene_mix={turn: [1': the value is not valid YAML" in line


def test_config_is_a_directory(tmp_path, capsys):
    line = _one_error_line(capsys, main(["train", "--config", str(tmp_path)]))
    assert f"config file {tmp_path} is a directory" in line


def test_config_not_utf8(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_bytes(b"stage: sft\nlora:\n  r: 8 \xff\n")
    line = _one_error_line(capsys, main(["generate", "--config", str(cfg), "--out", str(tmp_path / "o")]))
    assert f"config file {cfg}: line 3 is not valid UTF-8 (byte 0xff)" in line


def test_negative_weight_decay(tmp_path, capsys):
    line = _one_error_line(capsys, main(["train", "--config", str(TINY_CONFIG), "train.weight_decay=-1"]))
    assert "train.weight_decay must be >= 0, got -1.0" in line


# --------------------------------------------------------------------------------------------- #
# output paths
# --------------------------------------------------------------------------------------------- #
def test_output_is_a_file(tmp_path, capsys, tiny_model_dir, pref_dataset):
    f = tmp_path / "file"
    f.write_text("x")
    line = _one_error_line(capsys, main(["generate", "--out", str(f), "--no-progress", "num_samples=6"]))
    assert f"--out {f} is a file" in line
    line = _one_error_line(capsys, main(_train(tiny_model_dir, pref_dataset, f)))
    assert f"train.output_dir {f} is a file" in line
    line = _one_error_line(capsys, main(["evaluate", "closed-loop", "--agent", "expert", "--routes", "x",
                                         "--out", str(f / "sub")]))
    assert f"{f / 'sub'}: Not a directory" in line or f"{f / 'sub'}: File exists" in line


@pytest.mark.parametrize("code, name", [(errno.EACCES, "Permission denied"), (errno.ENOSPC, "No space left")])
def test_read_only_output_and_full_disk(tmp_path, capsys, monkeypatch, code, name):
    import pldpo.commands.generate as gen_cli

    def failing(*args, **kwargs):
        raise OSError(code, os.strerror(code), str(tmp_path / "o" / "chunks" / "batch-000000.jsonl"))

    monkeypatch.setattr(gen_cli, "generate_dataset", failing)
    line = _one_error_line(capsys, main(["generate", "--out", str(tmp_path / "o"), "--no-progress"]))
    assert f"batch-000000.jsonl: {name}" in line
    assert error_line(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))) == "writing output: No space left on device"


def test_resume_and_overwrite_together(tmp_path, capsys, tiny_model_dir, pref_dataset):
    line = _one_error_line(capsys, main([*_train(tiny_model_dir, pref_dataset, tmp_path / "o"), "--resume",
                                         "--overwrite"]))
    assert "--resume continues the run" in line


# --------------------------------------------------------------------------------------------- #
# models and adapters
# --------------------------------------------------------------------------------------------- #
def test_train_missing_model_path(tmp_path, capsys, pref_dataset):
    missing = tmp_path / "no" / "model"
    line = _one_error_line(capsys, main(_train(missing, pref_dataset, tmp_path / "o")))
    assert f"model.name_or_path={missing}: no such directory" in line


def test_model_folder_without_tokenizer(tmp_path, capsys, tiny_model_dir, pref_dataset):
    bare = tmp_path / "bare"
    shutil.copytree(tiny_model_dir, bare)
    for name in ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "vocab.json"):
        (bare / name).unlink(missing_ok=True)
    line = _one_error_line(capsys, main(_train(bare, pref_dataset, tmp_path / "o")))
    assert f"model.name_or_path={bare} holds no tokenizer" in line


def test_evaluate_missing_local_model(tmp_path, capsys, pref_dataset):
    line = _one_error_line(capsys, main(["evaluate", "offline", "--model", "runs/nowhere/model", "--out",
                                         str(tmp_path / "o"), f"data.path={pref_dataset}"]))
    assert "--model=runs/nowhere/model: no such directory" in line and "Repo id" not in line


def test_adapter_with_a_relative_base_model(tmp_path, capsys, pref_dataset, monkeypatch):
    adapter = tmp_path / "adapter"
    adapter.mkdir()
    (adapter / "adapter_config.json").write_text(json.dumps({"base_model_name_or_path": "runs/sft/merged"}))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    line = _one_error_line(capsys, main(["evaluate", "offline", "--adapter", str(adapter), "--out",
                                         str(tmp_path / "o"), f"data.path={pref_dataset}"]))
    assert "names its base model by the relative path 'runs/sft/merged'" in line and "--model" in line
    line = _one_error_line(capsys, main(["evaluate", "offline", "--adapter", str(tmp_path / "nope"), "--out",
                                         str(tmp_path / "o"), f"data.path={pref_dataset}"]))
    assert "no such directory" in line


# --------------------------------------------------------------------------------------------- #
# data rows and scene files
# --------------------------------------------------------------------------------------------- #
def test_scene_type_given_as_a_list(tmp_path, capsys, tiny_model_dir, pref_rows):
    rows = [dict(r) for r in pref_rows[:40]]
    rows[3]["scene_type"] = ["turn"]
    data = _jsonl_data(tmp_path, rows)
    line = _one_error_line(capsys, main(_train(tiny_model_dir, data, tmp_path / "o")))
    assert "row 3 (id 'fixture-0003'): field 'scene_type' must be text, got list ['turn']" in line


def test_nan_prompt_is_not_called_empty(tmp_path, capsys, tiny_model_dir, pref_rows):
    rows = [dict(r) for r in pref_rows[:40]]
    rows[5]["prompt"] = float("nan")
    data = _jsonl_data(tmp_path, rows)
    line = _one_error_line(capsys, main(_train(tiny_model_dir, data, tmp_path / "o")))
    assert "row 5 (id 'fixture-0005'): field 'prompt' must be text, got float nan" in line


def test_data_jsonl_not_utf8(tmp_path, capsys, tiny_model_dir, pref_rows):
    data = _jsonl_data(tmp_path, pref_rows[:2], raw=b'{"id": "x\xe9"}\n')
    line = _one_error_line(capsys, main(_train(tiny_model_dir, data, tmp_path / "o")))
    assert f"{data / 'data.jsonl'}: line 3 is not valid UTF-8 (byte 0xe9" in line


def test_scene_file_not_utf8_or_a_directory(tmp_path, capsys):
    scene = tmp_path / "scene.json"
    scene.write_bytes(b'{"schema": 1,\n "command": "l\xffeft"}')
    line = _one_error_line(capsys, main(["narrate", str(scene)]))
    assert f"scene file {scene}: line 2 is not valid UTF-8" in line
    line = _one_error_line(capsys, main(["narrate", str(tmp_path)]))
    assert f"scene file {tmp_path} is a directory" in line
    scene.write_text('{"schema": 1,\n "command": }')
    line = _one_error_line(capsys, main(["narrate", str(scene)]))
    assert f"scene file {scene}: line 2 is not valid JSON" in line


# --------------------------------------------------------------------------------------------- #
# issue #31: one test per class (docs/bad_inputs.md, sections "Output folders" … "One line, not a traceback")
# --------------------------------------------------------------------------------------------- #
HOLDER = ("import sys, time\nfrom data_gen.output_dir import output_lock\n"
          "with output_lock(sys.argv[1], 'pldpo train'):\n    print('held', flush=True)\n    time.sleep(30)\n")


def _run_args(model, data, out, *extra):
    return ["train", "--config", str(TINY_CONFIG), f"model.name_or_path={model}", f"data.path={data}",
            f"train.output_dir={out}", "data.eval_fraction=0.25", "train.log_every=1", "train.eval_every=0",
            "eval.max_samples=4", *extra]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, tiny_model_dir, pref_dataset):
    """A 2-step run (checkpoints step-000001 and step-000002, adapter/) on its own copy of the data."""
    root = tmp_path_factory.mktemp("run31")
    data = root / "data"
    shutil.copytree(pref_dataset, data)
    assert main(_run_args(tiny_model_dir, data, root / "run", "train.max_steps=2", "train.save_every=1")) == 0
    return root / "run", data


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """A small generated dataset (every schema-v1 column) and the rows it holds."""
    out = tmp_path_factory.mktemp("gen31") / "data"
    assert main(["generate", "--out", str(out), "--no-progress", "num_samples=8", "batch_size=4", "workers=1"]) == 0
    return out, load_saved_dataset(out).to_list()


def _saved(tmp_path, rows, name="d"):
    out = tmp_path / name
    datasets.Dataset.from_list(rows).save_to_disk(str(out))
    return out


def test_class1_one_owner_per_output_folder(tmp_path, capsys, tiny_model_dir, pref_dataset):
    """Class 1: a folder another live process writes (here: holds the lock of) is refused, naming that process;
    two real ``generate`` runs: ``tests/data_gen/test_output_dir.py``."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, env=env, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        line = _one_error_line(capsys, main(_run_args(tiny_model_dir, pref_dataset, out, "train.max_steps=1")))
        assert f"{out} is in use by pid {proc.pid}" in line and "(pldpo train" in line
        line = _one_error_line(capsys, main(["generate", "--out", str(out), "--no-progress", "num_samples=4"]))
        assert f"{out} is in use by pid {proc.pid}" in line
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert not (out / "metrics.jsonl").exists() and not (out / "config.yaml").exists()


def test_class2_outputs_never_replace_foreign_files_or_inputs(tmp_path, capsys, tiny_model_dir, pref_dataset,
                                                              generated):
    """Class 2: a user's folder, the command's own input, and two cards in one folder."""
    mine = tmp_path / "mine"
    mine.mkdir()
    for name in ("config.json", "scenes.jsonl", "summary.json", "offline.json"):
        (mine / name).write_text("mine\n")
    line = _one_error_line(capsys, main(["build-tiny-model", "--data", str(pref_dataset), "--out", str(mine)]))
    assert f"--out {mine} is not empty and was not created by pldpo" in line
    line = _one_error_line(capsys, main(["import-lmdrive", str(tmp_path / "logs"), "--out", str(mine)]))
    assert f"--out {mine} is not empty and was not created by pldpo" in line
    line = _one_error_line(capsys, main(["evaluate", "offline", "--model", str(tiny_model_dir), "--out", str(mine),
                                         f"data.path={pref_dataset}"]))
    assert f"--out {mine} is not empty" in line
    assert all((mine / n).read_text() == "mine\n" for n in ("config.json", "scenes.jsonl", "summary.json",
                                                              "offline.json"))
    data, _ = generated
    state = (data / "state.json").read_text()
    line = _one_error_line(capsys, main(["data-report", str(data), "--out", str(data / "state.md")]))
    assert f"the card would write {data / 'state.json'}, a file of the dataset" in line
    assert (data / "state.json").read_text() == state
    line = _one_error_line(capsys, main(["data-report", str(data), "--out", str(mine / "x.md")]))
    assert f"--out {mine / 'x.md'}: its folder {mine} is not empty and was not created by pldpo" in line
    cards = tmp_path / "cards"
    for name in ("a", "b"):
        assert main(["data-report", str(data), "--out", str(cards / f"{name}.md")]) == 0
        assert f"]({name}/scene_types.png)" in (cards / f"{name}.md").read_text()
        assert (cards / name / "scene_types.png").is_file() and (cards / f"{name}.json").is_file()
    capsys.readouterr()


def test_class3_resume_checks_what_it_resumes(tmp_path, capsys, tiny_model_dir, trained_run, pref_rows):
    """Class 3: a checkpoint missing a file, a dataset regenerated in place, a generate chunk missing lines."""
    run, data = trained_run
    for missing in ("random_states_0.pkl", "trainer_state.json"):
        copy = tmp_path / f"run-{missing}"
        shutil.copytree(run, copy)
        (copy / "checkpoints" / "step-000002" / missing).unlink()
        line = _one_error_line(capsys, main([*_run_args(tiny_model_dir, data, copy, "train.max_steps=3",
                                                         "train.save_every=1"), "--resume"]))
        assert f"checkpoint {copy / 'checkpoints' / 'step-000002'} is missing {missing}" in line
    regenerated = tmp_path / "data"
    shutil.copytree(data, regenerated)
    copy = tmp_path / "run-data"
    shutil.copytree(run, copy)
    args = _run_args(tiny_model_dir, regenerated, copy, "train.max_steps=3", "train.save_every=1")
    (copy / "config.yaml").write_text((copy / "config.yaml").read_text().replace(str(data), str(regenerated)))
    for ckpt in (copy / "checkpoints").glob("step-*"):
        (ckpt / "config.yaml").write_text((ckpt / "config.yaml").read_text().replace(str(data), str(regenerated)))
    shutil.rmtree(regenerated)  # the same path, another seed's rows
    datasets.Dataset.from_list(make_rows(96, seed=7)).save_to_disk(str(regenerated))
    line = _one_error_line(capsys, main([*args, "--resume"]))
    assert f"the dataset at data.path={regenerated} changed since the run in {copy} started" in line


def test_class3_a_generate_chunk_missing_lines_is_made_again(tmp_path, capsys):
    out = tmp_path / "data"
    cmd = ["generate", "--out", str(out), "--no-progress", "num_samples=8", "batch_size=4", "workers=1"]
    assert main(cmd) == 0
    before = load_saved_dataset(out).to_list()
    chunk = out / "chunks" / "batch-000000.jsonl"
    chunk.write_text("".join(chunk.read_text().splitlines(keepends=True)[1:]))  # one whole line gone
    capsys.readouterr()
    assert main(cmd) == 0
    assert f"{chunk}: 3 rows, its stats say 4" in capsys.readouterr().err
    assert load_saved_dataset(out).to_list() == before  # the same seed gives the same rows


def test_class4_no_silent_wrong_answers(tmp_path, capsys, tiny_model_dir, trained_run, pref_rows, generated,
                                        tiny_spec):
    """Class 4: adapter on another base, a run without adapter, schema 2, risk lists, an id in both splits."""
    run, data = trained_run
    other = build_tiny_model(data, tmp_path / "other", replace(tiny_spec, vocab_size=320))
    scenes, _ = generated  # offline evaluation re-renders prompts from the scene column
    line = _one_error_line(capsys, main(["evaluate", "offline", "--adapter", str(run / "adapter"), "--model",
                                         str(other), "--out", str(tmp_path / "e1"), f"data.path={scenes}",
                                         "data.eval_fraction=0"]))
    assert f"the adapter {run / 'adapter'} was trained on {tiny_model_dir.resolve()} (vocabulary" in line
    bare = tmp_path / "unfinished"
    bare.mkdir()
    shutil.copy(run / "config.yaml", bare / "config.yaml")
    line = _one_error_line(capsys, main(["evaluate", "offline", "--run", str(bare), "--out", str(tmp_path / "e2")]))
    assert f"--run {bare} holds no adapter/" in line
    rows = [dict(r) for r in pref_rows[:40]]
    rows[2]["schema_version"] = 2
    v2 = _jsonl_data(tmp_path, rows)
    line = _one_error_line(capsys, main(_train(tiny_model_dir, v2, tmp_path / "o")))
    assert "row 2 (id 'fixture-0002'): field 'schema_version' is 2; this version of pldpo reads dataset schema 1" in line
    _, full = generated
    for name, change in (("short", lambda r: r["rejected_risk"][:-1]), ("reversed", lambda r: r["rejected_risk"][::-1])):
        bad = [dict(r) for r in full]
        bad[1]["rejected_risk"] = change(bad[1]) if len(bad[1]["rejected_risk"]) > 1 else [1.0, 0.5]
        line = _one_error_line(capsys, main(["data-report", str(_saved(tmp_path, bad, name)), "--no-figures"]))
        assert f"row 1 (id {bad[1]['id']!r}): field 'rejected_risk'" in line
        bad[1]["schema_version"] = 2
        line = _one_error_line(capsys, main(["narrate", "--data", str(_saved(tmp_path, bad, name + "2")), "--out",
                                             str(tmp_path / (name + "-out"))]))
        assert "field 'schema_version' is 2" in line
    train_idx, eval_idx = split_train_eval(pref_rows, 0.25)
    rows = [dict(r) for r in pref_rows]
    rows[eval_idx[0]]["id"] = rows[train_idx[0]]["id"]
    line = _one_error_line(capsys, main(_train(tiny_model_dir, _saved(tmp_path, rows, "dup"), tmp_path / "o2")))
    assert (f"id {rows[train_idx[0]]['id']!r} is in the train split (row {train_idx[0]}) and the eval split "
            f"(row {eval_idx[0]})") in line


def test_class5_one_line_not_a_traceback(tmp_path, capsys, monkeypatch, tiny_model_dir, trained_run, generated):
    """Class 5: NaN / null table entries, truncated weights, 0 rows, a scene without ego, damaged dataset
    files, a full disk while saving."""
    for cmd, knob, shown in ((_train(tiny_model_dir, "d", tmp_path / "o"), "loss.beta_by_scene.braking=nan",
                              "loss.beta_by_scene.braking must be finite"),
                             (["generate", "--out", str(tmp_path / "g")], "scene_mix.turn=nan", "scene_mix.turn"),
                             (["generate", "--out", str(tmp_path / "g")], "sim.horizon_by_scene.red_light=null",
                              "sim.horizon_by_scene.red_light")):
        assert shown in _one_error_line_block(capsys, main([*cmd, knob]))
    run, data = trained_run
    adapter = tmp_path / "adapter"
    shutil.copytree(run / "adapter", adapter)
    weights = adapter / "adapter_model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    line = _one_error_line(capsys, main(["evaluate", "offline", "--adapter", str(adapter), "--out",
                                         str(tmp_path / "e"), f"data.path={generated[0]}", "data.eval_fraction=0"]))
    assert f"cannot load the adapter {adapter}" in line and "SafetensorError" in line
    base = tmp_path / "base"
    shutil.copytree(tiny_model_dir, base)
    (base / "model.safetensors").write_bytes((base / "model.safetensors").read_bytes()[:1000])
    line = _one_error_line(capsys, main(["evaluate", "closed-loop", "--model", str(base), "--routes", "x",
                                         "--out", str(tmp_path / "c")]))
    assert f"cannot load the model {base}" in line
    empty = _jsonl_data(tmp_path, [])
    for cmd in (_train(tiny_model_dir, empty, tmp_path / "o"), ["data-report", str(empty)],
                ["build-tiny-model", "--data", str(empty), "--out", str(tmp_path / "m")],
                ["evaluate", "offline", "--model", str(tiny_model_dir), "--out", str(tmp_path / "e0"),
                 f"data.path={empty}", "data.eval_fraction=0"]):
        assert f"{empty / 'data.jsonl'} holds 0 rows" in _one_error_line(capsys, main(cmd))
    nothing = tmp_path / "nothing"
    datasets.Dataset.from_dict({"id": [], "scene": []}).save_to_disk(str(nothing))
    line = _one_error_line(capsys, main(["narrate", "--data", str(nothing), "--out", str(tmp_path / "n")]))
    assert f"{nothing} holds 0 rows" in line
    _, full = generated
    rows = [dict(r) for r in full]
    scene = json.loads(rows[3]["scene"])
    del scene["ego"]
    rows[3]["scene"] = json.dumps(scene)
    line = _one_error_line(capsys, main(["data-report", str(_saved(tmp_path, rows, "noego")), "--no-figures"]))
    assert f"row 3 (id {rows[3]['id']!r}): field 'scene'.ego: missing field" in line
    damaged = tmp_path / "damaged"
    shutil.copytree(data, damaged)
    arrow = next(damaged.glob("*.arrow"))
    arrow.write_bytes(arrow.read_bytes()[: arrow.stat().st_size // 2])
    line = _one_error_line(capsys, main(_train(tiny_model_dir, damaged, tmp_path / "o")))
    assert f"{damaged}: the saved dataset does not load ({arrow.name} is truncated" in line
    shutil.rmtree(damaged)
    shutil.copytree(data, damaged)
    (damaged / "dataset_info.json").write_text((damaged / "dataset_info.json").read_text()[:-3])
    line = _one_error_line(capsys, main(["data-report", str(damaged), "--no-figures"]))
    assert f"{damaged / 'dataset_info.json'}: not valid JSON" in line
    def full_disk(*args, **kwargs):
        raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: '
                              '"No space left on device" })')

    monkeypatch.setattr(btm, "build_tiny_model", full_disk)
    line = _one_error_line(capsys, main(["build-tiny-model", "--data", str(data), "--out", str(tmp_path / "m2")]))
    assert "writing output failed (SafetensorError: Error while serializing" in line and "disk full" in line


def _one_error_line_block(capsys, code) -> str:
    """The error of an invalid configuration: one header line, then one indented line per problem."""
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert len([line for line in err.splitlines() if line.startswith("pldpo ")]) == 1, err
    return err
