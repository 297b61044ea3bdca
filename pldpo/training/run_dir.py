"""A training run's output folder: which run it holds, and whether this run may use it.

    from pldpo.training.run_dir import check_run_dir
    check_run_dir("runs/pldpo", cfg, resume=False, overwrite=False)   # raises RunDirError or returns

Rules (``pldpo train``):

* an empty or missing ``train.output_dir`` is used as it is;
* a folder that holds a run (finished or partial: ``config.yaml``, ``checkpoints/``,
  ``adapter/`` …) is refused unless ``--resume`` (continue the same run) or ``--overwrite``
  (delete it and start over: only a folder pldpo made that holds none of the run's inputs,
  ``data_gen.output_dir``);
* ``--resume`` compares the saved config with this one and refuses any difference outside
  :data:`RESUMABLE_FIELDS` (length of the run, logging, saving), listing every difference;
* any other non-empty folder (someone's own files) is refused;
* ``--resume`` also compares ``run_identity.json`` (written when the run starts): the run's config
  hash over its non-resumable fields, the fingerprint of the dataset at ``data.path`` and the
  identity of the base model (:func:`run_identity`); a dataset regenerated in place or another
  model under the same path is refused, naming which changed.

Checkpoint helpers: the scheduler is saved as JSON (never a pickle), a checkpoint holding
pickled objects is refused, final directories are swapped in atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from accelerate.utils import load as safe_load

from data_gen.output_dir import check_removable, check_writable_dir
from pldpo.training.config import load_train_config
from pldpo_core.config import atomic_write_text, replace_dir, to_dict

__all__ = ["RESUMABLE_FIELDS", "RunDirError", "run_state", "flatten", "config_differences", "check_run_dir",
           "replace_dir", "save_scheduler", "load_scheduler", "check_checkpoint_files", "absolute_base_model",
           "data_fingerprint", "model_identity", "run_identity", "save_run_identity", "check_run_identity",
           "hash_file_into"]

#: files and folders whose presence means a folder holds a training run
RUN_ENTRIES = ("config.yaml", "summary.json", "metrics.jsonl", "checkpoints", "adapter", "merged", "model")

#: config fields a resumed run may change: its length, logging, evaluation and saving cadence, paths of
#: outputs and the CPU thread count. Everything else changes what is trained and must match.
RESUMABLE_FIELDS = frozenset({
    "train.max_steps", "train.epochs", "train.log_every", "train.eval_every", "train.save_every",
    "train.save_total_limit", "train.cpu_threads", "train.output_dir", "train.merge_adapter",
    "train.ref_cache_dir", "eval.batch_size",
})

SCHEDULER_FILE = "scheduler.json"
IDENTITY_FILE = "run_identity.json"
#: weight files larger than this are identified by their size and the SHA-256 of their first and last MiB
WHOLE_HASH_BYTES = 64 << 20


class RunDirError(ValueError):
    """``train.output_dir`` cannot be used by this run; the message names the folder and the way out."""


def run_state(out: str | os.PathLike) -> str | None:
    """None when ``out`` holds no run, ``"finished"`` when its summary says completed, else ``"partial"``."""
    out = Path(out)
    if not out.is_dir() or not any((out / name).exists() for name in RUN_ENTRIES):
        return None
    try:
        status = json.loads((out / "summary.json").read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        status = None
    return "finished" if status == "completed" else "partial"


def flatten(data, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    if not isinstance(data, dict):
        return {prefix: data}
    out: dict = {}
    for key, value in data.items():
        out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def config_differences(saved: dict, current: dict, allowed=RESUMABLE_FIELDS) -> list[str]:
    """``"field: saved X, now Y"`` for every flattened field that differs and may not change."""
    a, b = flatten(saved), flatten(current)
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key in allowed or a.get(key, "<absent>") == b.get(key, "<absent>"):
            continue
        diffs.append(f"{key}: saved {a.get(key, '<absent>')!r}, now {b.get(key, '<absent>')!r}")
    return diffs


def _saved_config(out: Path):

    ckpts = sorted(p for p in (out / "checkpoints").glob("step-*") if p.is_dir() and not p.name.endswith(".tmp")
                   and (p / "config.yaml").exists())
    path = ckpts[-1] / "config.yaml" if ckpts else out / "config.yaml"
    if not path.exists():
        return None, path
    try:
        return load_train_config(str(path)), path
    except ValueError as exc:
        raise RunDirError(f"--resume: the saved config {path} no longer loads: {exc}") from None


def check_run_dir(out: str | os.PathLike, cfg, *, resume: bool, overwrite: bool, inputs=()) -> str | None:
    """Apply the rules of the module docstring (read-only); returns :func:`run_state` of ``out``."""
    out = Path(out)
    if resume and overwrite:
        raise RunDirError("--resume continues the run in train.output_dir, --overwrite deletes it: give one")
    if out.exists() and not out.is_dir():
        raise RunDirError(f"train.output_dir {out} is a file, not a directory")
    state = run_state(out)
    if overwrite:
        check_removable(out, inputs, flag="--overwrite")
        return state
    if state is not None and not resume:
        raise RunDirError(f"train.output_dir {out} already holds a {state} run; pass --resume to continue it, "
                          "--overwrite to delete it and start over, or choose another train.output_dir")
    if state is None:
        check_writable_dir(out, "train.output_dir")
        return state
    saved, path = _saved_config(out)
    if saved is not None:
        diffs = config_differences(to_dict(saved), to_dict(cfg))
        if diffs:
            raise RunDirError(f"--resume: {path} was saved with another configuration; only "
                              f"{', '.join(sorted(RESUMABLE_FIELDS))} may change. Differences: " + "; ".join(diffs))
    check_run_identity(out, cfg)
    return state


def hash_file_into(h, path: str | os.PathLike, *, head_and_tail: bool = False) -> None:
    """Feed the bytes of ``path`` to the hash ``h``: every byte, or with ``head_and_tail`` its first and last MiB."""
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        if head_and_tail and size > 2 << 20:
            h.update(fh.read(1 << 20))
            fh.seek(size - (1 << 20))
            h.update(fh.read(1 << 20))
            return
        while block := fh.read(1 << 20):
            h.update(block)


def data_fingerprint(path: str | os.PathLike) -> str:
    """SHA-256 of a dataset directory's rows: every byte of its Arrow files in ``state.json`` order (the
    file names are left out: they change with every save), else of ``data.jsonl``."""
    path, h = Path(path), hashlib.sha256()
    try:
        files = [path / e["filename"] for e in json.loads((path / "state.json").read_text())["_data_files"]]
    except (OSError, ValueError, KeyError, TypeError):
        files = [path / "data.jsonl"]
    for f in files:
        if f.is_file():
            h.update(f.suffix.encode())
            hash_file_into(h, f)
    return h.hexdigest()


def model_identity(name_or_path: str | None) -> str | None:
    """A local model folder: SHA-256 of its ``config.json`` and weight files (whole up to 64 MiB, else size +
    first and last MiB); a hub name: the name itself; None: None."""
    if not name_or_path:
        return None
    path = Path(name_or_path)
    if not path.is_dir():
        return f"name:{name_or_path}"
    h = hashlib.sha256()
    for f in sorted(path.iterdir()):
        if f.is_file() and (f.name == "config.json" or f.suffix in (".safetensors", ".bin")):
            size = f.stat().st_size
            h.update(f"{f.name}:{size}:".encode())
            hash_file_into(h, f, head_and_tail=f.suffix != ".json" and size > WHOLE_HASH_BYTES)
    return h.hexdigest()


def run_identity(cfg) -> dict:
    """What a resumed run must share with its start: the config hash, the data's fingerprint, the model's identity."""
    fixed = {k: v for k, v in flatten(to_dict(cfg)).items() if k not in RESUMABLE_FIELDS}
    ident = {"data_fingerprint": data_fingerprint(cfg.data.path), "model": model_identity(cfg.model.name_or_path),
             "tokenizer": model_identity(cfg.model.tokenizer)}
    payload = json.dumps({"config": fixed, **ident}, sort_keys=True, default=str)
    return {"config_hash": hashlib.sha256(payload.encode()).hexdigest(), **ident}


def save_run_identity(out: str | os.PathLike, cfg) -> Path:
    path = Path(out) / IDENTITY_FILE
    atomic_write_text(path, json.dumps(run_identity(cfg), indent=2) + "\n")
    return path


def check_run_identity(out: str | os.PathLike, cfg) -> None:
    """Refuse to resume when the data at ``data.path`` or the model changed since the run started (a run of a
    version without ``run_identity.json`` is compared by its config only)."""
    path = Path(out) / IDENTITY_FILE
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        return
    except (OSError, ValueError) as exc:
        raise RunDirError(f"--resume: {path} is unreadable ({exc}); start over with --overwrite") from None
    now = run_identity(cfg)
    what = {"data_fingerprint": f"the dataset at data.path={cfg.data.path}",
            "model": f"the model at model.name_or_path={cfg.model.name_or_path}",
            "tokenizer": f"the tokenizer at model.tokenizer={cfg.model.tokenizer}"}
    changed = [what[k] for k in what if saved.get(k) != now[k]]
    if changed or saved.get("config_hash") != now["config_hash"]:
        raise RunDirError(f"--resume: {' and '.join(changed) or 'the configuration'} changed since the run in {out} "
                          f"started (config hash saved {str(saved.get('config_hash'))[:12]}, now "
                          f"{now['config_hash'][:12]}; {path}); resume with the same inputs, or start over in "
                          "another train.output_dir")


def save_scheduler(scheduler, directory: str | os.PathLike) -> Path:
    """The lr scheduler's state as JSON (numbers only: no pickle to trust on resume)."""
    state = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    path = Path(directory) / SCHEDULER_FILE
    atomic_write_text(path, json.dumps(state, indent=2) + "\n")
    return path


def load_scheduler(scheduler, directory: str | os.PathLike) -> None:
    """Restore :func:`save_scheduler`'s state (the lr lambdas are rebuilt from the config)."""
    path = Path(directory) / SCHEDULER_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"checkpoint {directory}: cannot read {SCHEDULER_FILE}: {exc}") from None
    scheduler.load_state_dict({**state, "lr_lambdas": [None] * len(scheduler.lr_lambdas)})


def check_checkpoint_files(ckpt: str | os.PathLike) -> None:
    """Refuse a checkpoint that asks for code to run when it is loaded.

    Pickled objects (``custom_checkpoint_*.pkl``: older checkpoints stored the scheduler
    that way) are never loaded. The per-process RNG files are loaded by accelerate with
    ``weights_only=True``; one that does not load that way is refused here rather than
    skipped silently.
    """

    ckpt = Path(ckpt)
    pickled = sorted(p.name for p in ckpt.glob("custom_checkpoint_*.pkl"))
    if pickled:
        raise RunDirError(f"checkpoint {ckpt} holds pickled objects ({', '.join(pickled)}); pldpo never unpickles "
                          "them. Start over in another train.output_dir (a checkpoint of an earlier version that "
                          "pickled its scheduler cannot be resumed)")
    if not (ckpt / SCHEDULER_FILE).exists():
        raise RunDirError(f"checkpoint {ckpt} has no {SCHEDULER_FILE}; it cannot be resumed exactly")
    for rng in sorted(ckpt.glob("random_states_*.pkl")):
        try:
            safe_load(str(rng), weights_only=True)
        except Exception as exc:  # noqa: BLE001  (any failure: refuse, never fall back to a full unpickle)
            raise RunDirError(f"checkpoint {ckpt}: {rng.name} is not a plain state file ({type(exc).__name__}); "
                              "refusing to load it") from None


def absolute_base_model(adapter_dir: str | os.PathLike) -> None:
    """Store the adapter's base model as an absolute path when it is a local folder given relative to the cwd.

    PEFT writes ``base_model_name_or_path`` as it was given; ``runs/sft/merged`` read from
    another folder would be looked up on the hub.
    """
    path = Path(adapter_dir) / "adapter_config.json"
    if not path.exists():
        return
    cfg = json.loads(path.read_text())
    base = cfg.get("base_model_name_or_path")
    if base and not os.path.isabs(base) and Path(base).is_dir():
        cfg["base_model_name_or_path"] = str(Path(base).resolve())
        atomic_write_text(path, json.dumps(cfg, indent=2) + "\n")
