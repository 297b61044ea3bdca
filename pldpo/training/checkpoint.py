"""What a training checkpoint holds, checked before it is resumed.

    from pldpo.training.checkpoint import write_manifest, resume_checkpoint
    write_manifest(tmp_dir)                          # last, before the checkpoint is renamed into place
    ckpt = resume_checkpoint("runs/x/checkpoints")   # newest step-*, every file checked; None when there is none

``manifest.json`` lists every file of the checkpoint (adapter, optimiser, RNG states, scheduler,
``trainer_state.json``, config) with its size and SHA-256 and is written after all of them, so
a checkpoint without it was cut short. :func:`resume_checkpoint` takes the newest ``step-*``
folder and refuses it, naming the file, when the manifest is missing, a listed file is missing or
its bytes changed: a resume never continues inexactly or silently starts over.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from pldpo.training.run_dir import RunDirError, check_checkpoint_files, hash_file_into
from pldpo_core.config import atomic_write_text

__all__ = ["MANIFEST", "file_sha256", "write_manifest", "verify_checkpoint", "resume_checkpoint"]

MANIFEST = "manifest.json"


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    hash_file_into(h, path)
    return h.hexdigest()


def _files(ckpt: Path) -> list[Path]:
    return sorted(p for p in ckpt.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(ckpt: str | os.PathLike) -> Path:
    """``ckpt/manifest.json``: every file's relative path, size and SHA-256 (call it after the last file)."""
    ckpt = Path(ckpt)
    files = {p.relative_to(ckpt).as_posix(): {"bytes": p.stat().st_size, "sha256": file_sha256(p)}
             for p in _files(ckpt)}
    path = ckpt / MANIFEST
    atomic_write_text(path, json.dumps({"files": files}, indent=1) + "\n")
    return path


def verify_checkpoint(ckpt: str | os.PathLike) -> None:
    """Raise :class:`RunDirError` naming the first file of ``ckpt`` that is missing or not as written."""
    ckpt = Path(ckpt)
    way_out = "delete this checkpoint folder to resume from the one before it, or start over with --overwrite"
    try:
        files = json.loads((ckpt / MANIFEST).read_text())["files"]
    except FileNotFoundError:
        raise RunDirError(f"--resume: checkpoint {ckpt} has no {MANIFEST} (cut short, or written by an older "
                          f"pldpo): it cannot be checked; {way_out}") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RunDirError(f"--resume: {ckpt / MANIFEST} is unreadable ({exc}); {way_out}") from None
    for rel, entry in files.items():
        path = ckpt / rel
        if not path.is_file():
            raise RunDirError(f"--resume: checkpoint {ckpt} is missing {rel}; {way_out}")
        if path.stat().st_size != entry["bytes"] or file_sha256(path) != entry["sha256"]:
            raise RunDirError(f"--resume: {path} differs from when the checkpoint was written (size or SHA-256 "
                              f"in {MANIFEST}); {way_out}")


def resume_checkpoint(root: str | os.PathLike) -> Path | None:
    """The newest ``step-*`` checkpoint under ``root``, refused when it holds pickled objects
    (``run_dir.check_checkpoint_files``) or fails :func:`verify_checkpoint`; None when there is none."""
    steps = sorted(p for p in Path(root).glob("step-*") if p.is_dir() and not p.name.endswith(".tmp"))
    if not steps:
        return None
    check_checkpoint_files(steps[-1])  # first: nothing in it is unpickled, whatever the manifest says
    verify_checkpoint(steps[-1])
    return steps[-1]
