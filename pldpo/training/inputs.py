"""Checks of the model and adapter paths a command is given, before anything heavy is loaded.

A local path that is missing, a model folder without a tokenizer or an adapter that names a
base model by a relative path must fail with one line naming the option and the path, not
with a hub look-up ("Repo id must be in the form …") or a traceback from deep inside
``transformers``.

    from pldpo.training.inputs import check_model_dir
    check_model_dir("runs/tiny", "model.name_or_path", need_tokenizer=True)
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["TOKENIZER_FILES", "looks_local", "check_model_dir", "check_adapter_dir", "adapter_base_model"]

#: any of these marks a folder that holds a tokenizer transformers can load
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model", "vocab.json", "spiece.model")


def looks_local(path: str) -> bool:
    """Whether ``path`` names a local folder rather than a hub id (``org/name``).

    Local: it exists, starts with ``.``, ``/`` or ``~``, has more than one ``/`` or a
    backslash, or its first component is an existing local folder (``runs/tiny``).
    """
    if os.path.exists(path) or path.startswith((".", "/", "~")) or "\\" in path or path.count("/") > 1:
        return True
    head = path.split("/", 1)[0]
    return "/" in path and os.path.isdir(head)


def check_model_dir(path: str | None, option: str, *, need_tokenizer: bool = False) -> None:
    """Raise ``FileNotFoundError`` / ``ValueError`` naming ``option`` when a local model path cannot be loaded."""
    if not path:
        raise ValueError(f"{option} is empty: give a model directory")
    path = str(path)
    if not looks_local(path):
        return  # a hub id: transformers resolves it (cache or download)
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"{option}={path}: no such directory")
    if not p.is_dir():
        raise ValueError(f"{option}={path} is a file; give the model directory")
    if not (p / "config.json").exists() and not (p / "adapter_config.json").exists():
        raise ValueError(f"{option}={path} is not a model directory (no config.json in it)")
    if need_tokenizer and not any((p / name).exists() for name in TOKENIZER_FILES):
        raise ValueError(f"{option}={path} holds no tokenizer ({', '.join(TOKENIZER_FILES[:2])}); "
                         "save one there or give its folder as model.tokenizer")


def check_adapter_dir(path: str, option: str = "--adapter") -> None:
    """The adapter folder exists and holds ``adapter_config.json``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{option} {path}: no such directory")
    if not (p / "adapter_config.json").is_file():
        raise ValueError(f"{option} {path} is not a PEFT adapter directory (no adapter_config.json in it)")


def adapter_base_model(path: str, option: str = "--adapter") -> str | None:
    """The base model an adapter names, checked to be loadable from here (None when it names none)."""
    check_adapter_dir(path, option)
    cfg_path = Path(path) / "adapter_config.json"
    try:
        base = json.loads(cfg_path.read_text()).get("base_model_name_or_path")
    except ValueError as exc:
        raise ValueError(f"{cfg_path} is not valid JSON: {exc}") from None
    if base and looks_local(base) and not os.path.isabs(base) and not Path(base).exists():
        raise FileNotFoundError(f"{option} {path} names its base model by the relative path {base!r}, which does not "
                                "exist from this folder; give --model DIR (or run from the training folder)")
    return base or None
