"""Bad inputs get one line naming the file / field / value and exit code 2 (issue #14 item 12).

Each case here is a row of docs/bad_inputs.md: what was tried and what the user sees.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import pytest

from pldpo.cli import error_line, main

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
