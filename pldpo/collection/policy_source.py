"""Which policy ``pldpo collect --policy`` drives: a model folder or a training run folder, and its run id."""

from __future__ import annotations

import hashlib
from pathlib import Path

from pldpo.training.config import load_train_config

__all__ = ["PolicySource", "resolve_policy"]

WEIGHT_SUFFIXES = (".safetensors", ".bin")
CONTENT_HASH_BYTES = 64 * 2**20  # weights up to this size are hashed by their bytes


class PolicySource:
    """``model`` (the base folder), ``adapter`` (a LoRA adapter folder or None) and ``run_id``."""

    def __init__(self, model: str, adapter: str | None, run_id: str):
        self.model, self.adapter, self.run_id = model, adapter, run_id

    def __repr__(self) -> str:
        return f"PolicySource(model={self.model!r}, adapter={self.adapter!r}, run_id={self.run_id!r})"


def _weights_hash(folder: Path, contents: bool) -> str:
    """12 hex digits identifying the weights in ``folder``: their bytes (``contents``, or weights of at most
    ``CONTENT_HASH_BYTES`` in all), else names and sizes plus ``config.json`` (a full model may be gigabytes)."""
    files = sorted(p for p in folder.iterdir() if p.suffix in WEIGHT_SUFFIXES or p.name == "config.json")
    contents = contents or sum(f.stat().st_size for f in files) <= CONTENT_HASH_BYTES
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes() if contents or f.name == "config.json" else str(f.stat().st_size).encode())
    return h.hexdigest()[:12]


def _model_name(folder: Path) -> str:
    """A model folder's name in a run id: ``round-1-pldpo/merged`` for the generic names a run gives its model."""
    return f"{folder.parent.name}/{folder.name}" if folder.name in ("model", "merged") else folder.name


def resolve_policy(path: str) -> PolicySource:
    """A model folder (``config.json``), a pretrain run (``model/``) or a training run folder (``adapter/`` and
    the ``config.yaml`` naming its base); anything else is a ValueError naming what is missing."""
    p = Path(path)
    if (p / "config.json").is_file():
        return PolicySource(str(p), None, f"{_model_name(p)}@{_weights_hash(p, contents=False)}")
    if (p / "adapter" / "adapter_config.json").is_file():
        if not (p / "config.yaml").is_file():
            raise ValueError(f"--policy {path}: a run folder with adapter/ but no config.yaml naming its base model")
        base = load_train_config(str(p / "config.yaml")).model.name_or_path
        if not (Path(base) / "config.json").is_file():
            raise ValueError(f"--policy {path}: its config.yaml names base model {base!r}, which is not a model "
                             "folder here (no config.json)")
        return PolicySource(base, str(p / "adapter"), f"{p.name}@{_weights_hash(p / 'adapter', contents=True)}")
    if (p / "model" / "config.json").is_file():  # a pretrain run saves its whole model
        return PolicySource(str(p / "model"), None, f"{_model_name(p / 'model')}@{_weights_hash(p / 'model', contents=False)}")
    raise ValueError(f"--policy {path}: not a model folder (no config.json) nor a training run folder "
                     "(adapter/ and config.yaml, or model/)")
