"""An adapter and the base model it was trained on: recorded at save, checked at load.

    from pldpo.training.adapter_base import record_base, check_adapter_base
    record_base("runs/x/adapter", "runs/sft/merged")        # pldpo train, beside adapter_config.json
    check_adapter_base("runs/x/adapter", "runs/other")       # ValueError naming both when they do not fit

``pldpo_base.json`` beside the adapter holds the base's name (an absolute path for a local
folder), its identity (``run_dir.model_identity``: ``config.json`` and the weight files), its
vocabulary size and hidden size. Loading the adapter onto a base whose vocabulary or hidden size
differs, or whose identity differs (other weights under the name), is refused naming both. An
adapter without the record (not written by ``pldpo train``) is checked only by PEFT's own loading;
a weight file that does not load (truncated, not safetensors) is one error naming it (:func:`load_errors`).
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from safetensors import SafetensorError

from pldpo.training.run_dir import model_identity
from pldpo_core.config import atomic_write_text

__all__ = ["BASE_FILE", "base_record", "record_base", "check_adapter_base", "load_errors"]

BASE_FILE = "pldpo_base.json"


def _config(base: str | os.PathLike) -> dict:
    path = Path(base) / "config.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc})") from None


def base_record(base: str | os.PathLike) -> dict:
    """What identifies the base model ``base`` (module doc)."""
    cfg = _config(base)
    name = str(Path(base).resolve()) if Path(base).is_dir() else str(base)
    return {"name": name, "identity": model_identity(str(base)), "vocab_size": cfg.get("vocab_size"),
            "hidden_size": cfg.get("hidden_size")}


def record_base(adapter_dir: str | os.PathLike, base: str | os.PathLike) -> Path:
    path = Path(adapter_dir) / BASE_FILE
    atomic_write_text(path, json.dumps(base_record(base), indent=2) + "\n")
    return path


def check_adapter_base(adapter_dir: str | os.PathLike | None, base: str | os.PathLike) -> None:
    """Raise ``ValueError`` when the adapter's recorded base does not fit ``base`` (module doc)."""
    if adapter_dir is None or not (Path(adapter_dir) / BASE_FILE).is_file():
        return
    try:
        saved = json.loads((Path(adapter_dir) / BASE_FILE).read_text())
    except ValueError as exc:
        raise ValueError(f"{Path(adapter_dir) / BASE_FILE} is not valid JSON ({exc})") from None
    now = base_record(base)
    for key, what in (("vocab_size", "vocabulary"), ("hidden_size", "hidden size")):
        if saved.get(key) is not None and now[key] is not None and saved[key] != now[key]:
            raise ValueError(f"the adapter {adapter_dir} was trained on {saved['name']} ({what} {saved[key]}); the "
                             f"model {base} has {what} {now[key]}: they do not fit (give the base it was trained on)")
    if saved.get("identity") != now["identity"]:
        raise ValueError(f"the adapter {adapter_dir} was trained on {saved.get('name')}, whose weights differ from "
                         f"those of the model {base} (identity {str(saved.get('identity'))[:12]} vs "
                         f"{str(now['identity'])[:12]}); give the base it was trained on")


@contextmanager
def load_errors(model_path: str | os.PathLike, adapter_dir: str | os.PathLike | None = None):
    """Turn a weight file that does not load (truncated, damaged, wrong shapes) into one error naming the folders."""
    try:
        yield
    except (SafetensorError, RuntimeError, OSError, EOFError) as exc:
        where = f"the adapter {adapter_dir} on the model {model_path}" if adapter_dir else f"the model {model_path}"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot load {where}: {type(exc).__name__}: {first[:300]} (a truncated or damaged "
                         "*.safetensors, or an adapter of another base)") from None
