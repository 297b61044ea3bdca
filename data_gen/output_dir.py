"""Output folders: a command deletes only a folder it made, never one that holds its inputs.

Every command that writes a folder (``generate``, ``narrate --data``, ``train``) puts a
marker file, :data:`MARKER`, into it when it creates it. ``--overwrite`` removes an
existing folder only when

* the marker is there (the folder was made by this toolkit, not by a user), and
* the folder is not one of the command's inputs, does not contain one and is not
  inside one (``--out .`` next to the config, ``--out runs`` above ``runs/data``).

Anything else is refused with a :class:`OutputDirError` naming the path.

    from data_gen.output_dir import remove_output_dir, mark_output_dir
    remove_output_dir("runs/data", inputs=["configs/data/town01.yaml"])   # refused unless ours
    mark_output_dir("runs/data", "dataset")

Standard library only (``data_gen`` never imports torch or ``pldpo``).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path

__all__ = ["MARKER", "OutputDirError", "is_marked", "mark_output_dir", "overlapping_input", "is_empty_dir",
           "check_removable", "remove_output_dir", "check_writable_dir"]

#: marker file written into every folder this toolkit creates
MARKER = ".pldpo-output.json"


class OutputDirError(ValueError):
    """An output folder that may not be written or deleted; the message names the path."""


def is_marked(out: str | os.PathLike) -> bool:
    """Whether ``out`` carries this toolkit's marker file."""
    return (Path(out) / MARKER).is_file()


def mark_output_dir(out: str | os.PathLike, kind: str) -> Path:
    """Create ``out`` (parents too) and write the marker, unless it is there already."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / MARKER
    if not marker.exists():
        from data_gen.schema.dataset_io import atomic_write_text

        atomic_write_text(marker, json.dumps({"created_by": "pldpo", "kind": kind}) + "\n")
    return marker


def _resolved(path: str | os.PathLike) -> Path:
    return Path(path).expanduser().resolve()


def overlapping_input(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None]) -> Path | None:
    """The first input that ``out`` is, contains or lies inside (None when none does)."""
    target = _resolved(out)
    for item in inputs:
        if item is None or str(item) == "":
            continue
        src = _resolved(item)
        if src == target or target in src.parents or src in target.parents:
            return Path(item)
    return None


def is_empty_dir(path: str | os.PathLike) -> bool:
    """True for an existing directory without entries."""
    path = Path(path)
    return path.is_dir() and next(path.iterdir(), None) is None


def check_removable(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = (),
                    flag: str = "--overwrite") -> None:
    """Raise :class:`OutputDirError` unless ``out`` may be deleted (see the module docstring)."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise OutputDirError(f"{flag}: {out} is not a directory; refusing to delete it")
    clash = overlapping_input(out, inputs)
    if clash is not None:
        raise OutputDirError(f"{flag}: refusing to delete {out}: it is, contains or lies inside the input {clash}")
    if out.exists() and not is_empty_dir(out) and not is_marked(out):
        raise OutputDirError(f"{flag}: refusing to delete {out}: it was not created by pldpo (no {MARKER} in it); "
                             "choose another output directory or remove it yourself")


def remove_output_dir(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = (),
                      flag: str = "--overwrite") -> bool:
    """Delete ``out`` after :func:`check_removable`; returns whether something was deleted."""
    out = Path(out)
    check_removable(out, inputs, flag)
    if not out.exists():
        return False
    shutil.rmtree(out)
    return True


def check_writable_dir(out: str | os.PathLike, what: str = "output directory") -> None:
    """Refuse an output path that is a file, or an existing non-empty folder this toolkit did not make."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{what} {out} is a file, not a directory")
    if out.exists() and not is_empty_dir(out) and not is_marked(out):
        raise OutputDirError(f"{what} {out} is not empty and was not created by pldpo (no {MARKER} in it); "
                             "choose a new or empty directory")
