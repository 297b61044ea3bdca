"""What a resume reuses is checked (issue #31): the checkpoint manifest, the run's identity, the reference cache."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from pldpo.training.checkpoint import MANIFEST, resume_checkpoint, verify_checkpoint, write_manifest
from pldpo.training.ref_cache import RefCache
from pldpo.training.run_dir import RunDirError, data_fingerprint, model_identity


def _checkpoint(root):
    ckpt = root / "checkpoints" / "step-000003"
    (ckpt / "adapter").mkdir(parents=True)
    (ckpt / "trainer_state.json").write_text('{"step": 3}')
    (ckpt / "scheduler.json").write_text('{"last_epoch": 3}')
    torch.save({"torch": torch.zeros(2)}, ckpt / "random_states_0.pkl")  # a plain state file (weights_only)
    (ckpt / "adapter" / "adapter_model.safetensors").write_bytes(b"weights")
    write_manifest(ckpt)
    return ckpt


def test_the_manifest_lists_every_file_and_refuses_a_missing_or_changed_one(tmp_path):
    ckpt = _checkpoint(tmp_path)
    files = json.loads((ckpt / MANIFEST).read_text())["files"]
    assert sorted(files) == ["adapter/adapter_model.safetensors", "random_states_0.pkl", "scheduler.json",
                             "trainer_state.json"]
    assert resume_checkpoint(tmp_path / "checkpoints") == ckpt
    (ckpt / "adapter" / "adapter_model.safetensors").write_bytes(b"weightz")  # same size, other bytes
    with pytest.raises(RunDirError, match="adapter_model.safetensors differs from when the checkpoint was written"):
        verify_checkpoint(ckpt)
    (ckpt / "adapter" / "adapter_model.safetensors").write_bytes(b"weights")
    verify_checkpoint(ckpt)
    (ckpt / "random_states_0.pkl").unlink()
    with pytest.raises(RunDirError, match=f"checkpoint {ckpt} is missing random_states_0.pkl"):
        resume_checkpoint(tmp_path / "checkpoints")
    (ckpt / MANIFEST).unlink()
    with pytest.raises(RunDirError, match=f"has no {MANIFEST}"):
        resume_checkpoint(tmp_path / "checkpoints")
    assert resume_checkpoint(tmp_path / "nothing") is None


def test_identity_changes_with_the_rows_and_the_weights(tmp_path, pref_dataset, tiny_model_dir):
    data, model = tmp_path / "data", tmp_path / "model"
    shutil.copytree(pref_dataset, data)
    shutil.copytree(tiny_model_dir, model)
    assert data_fingerprint(data) == data_fingerprint(pref_dataset)  # contents, not paths
    assert model_identity(str(model)) == model_identity(str(tiny_model_dir))
    weights = model / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-1] ^= 1
    weights.write_bytes(bytes(raw))
    assert model_identity(str(model)) != model_identity(str(tiny_model_dir))
    assert model_identity("org/name") == "name:org/name"


def test_a_reference_cache_with_edited_values_or_other_weights_is_recomputed(tmp_path, capsys):
    cache = RefCache(tmp_path, "key", "weights-a")
    cache.table = {"a": torch.tensor([-1.0, -2.0]), "b": torch.tensor([-3.0, -4.0, -5.0])}
    cache.save()
    assert RefCache(tmp_path, "key", "weights-a").load()
    assert not RefCache(tmp_path, "key", "weights-b").load()
    assert "was computed from other model weights; recomputing" in capsys.readouterr().err
    blob = torch.load(cache.path, weights_only=True)
    blob["logps"][0, 0] = -0.5  # key intact, one value edited
    torch.save(blob, cache.path)
    assert not RefCache(tmp_path, "key", "weights-a").load()
    assert "holds values that differ from their stored SHA-256" in capsys.readouterr().err
