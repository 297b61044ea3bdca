"""Output folders: one owner at a time; a command writes and deletes only a folder it made, never one that holds its inputs.

Every command that writes a folder (``generate``, ``narrate --data``, ``train``) puts a
marker file, :data:`MARKER`, into it when it creates it. ``--overwrite`` removes an
existing folder only when

* the marker is there (the folder was made by this toolkit, not by a user), and
* the folder is not one of the command's inputs, does not contain one and is not
  inside one (``--out .`` next to the config, ``--out runs`` above ``runs/data``).

Anything else is refused with a :class:`OutputDirError` naming the path.

One owner per folder: every writer holds :func:`output_lock` on its output folder for its
whole run. The lock is the file ``.<name>.pldpo-lock`` beside the folder (so deleting or
swapping the folder keeps it), holding the owner's pid, host, command and start time, and an
exclusive ``flock`` on it. A second command on the same folder is refused with the owner
named; a lock left by a killed process (its ``flock`` is gone with it) is named on stderr and
taken over; one written on another host is refused (its process cannot be checked from here).
:func:`claim_output_dir` is the lock plus the ownership rule for commands that write into a
folder: new, empty or made by pldpo, and none of the command's inputs.

    from data_gen.output_dir import remove_output_dir, mark_output_dir
    remove_output_dir("runs/data", inputs=["configs/data/town01.yaml"])   # refused unless ours
    mark_output_dir("runs/data", "dataset")
    with claim_output_dir("runs/eval", "evaluate", what="--out", inputs=["runs/data"]):
        ...                                     # write into runs/eval; the lock goes at the end

Standard library and ``pldpo_core.config`` only (``data_gen`` never imports torch or ``pldpo``).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from pldpo_core.config import atomic_write_text

__all__ = ["MARKER", "OutputDirError", "is_marked", "mark_output_dir", "overlapping_input", "is_empty_dir",
           "check_removable", "remove_output_dir", "check_writable_dir", "marker_kind", "OutputLockError", "lock_path",
           "output_lock", "claim_output_dir"]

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


class OutputLockError(OutputDirError):
    """The output folder is held by another command (or a lock this host cannot check); the message names it."""


def lock_path(out: str | os.PathLike) -> Path:
    """The lock file of ``out``: ``.<name>.pldpo-lock`` in its parent folder."""
    out = _resolved(out)
    return out.parent / f".{out.name}.pldpo-lock"


def _holder_text(info: dict) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("started", 0)))
    return (f"pid {info.get('pid', '?')} on host {info.get('host') or '?'} "
            f"({info.get('command', '?')}, since {started})")


def _read_holder(fd_or_path) -> dict:
    try:
        if isinstance(fd_or_path, int):
            os.lseek(fd_or_path, 0, os.SEEK_SET)
            raw = os.read(fd_or_path, 65536)
        else:
            raw = Path(fd_or_path).read_bytes()
        info = json.loads(raw.decode("utf-8")) if raw.strip() else {}
    except (OSError, ValueError):
        return {"pid": "?", "host": None, "command": "unreadable lock file"}  # cut short: stale (we hold the flock)
    return info if isinstance(info, dict) else {}


def _lock_fd(path: Path, out: Path) -> int:
    """An open descriptor of ``path`` holding its exclusive flock (raises when another process holds it)."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise OutputLockError(f"{out} is in use by {_holder_text(holder)} (lock file {path}); wait for it "
                                  "to finish or choose another output directory") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:  # its owner released (unlinked) it between our open and our flock
            same = False
        if same:
            return fd
        os.close(fd)


def _take_over(fd: int, path: Path, out: Path, command: str) -> None:
    """Write this process into the locked file; a previous owner's record is a stale lock (named, or refused)."""
    previous = _read_holder(fd)
    host = socket.gethostname()
    if previous and previous.get("host") not in (None, host):
        raise OutputLockError(f"{out} is locked by {_holder_text(previous)} (lock file {path}); pldpo cannot check "
                              "a process on another host: if it is gone, delete the lock file")
    if previous:
        print(f"pldpo: note: {path} was a stale lock of {_holder_text(previous)}, which no longer runs; "
              "taking it over", file=sys.stderr)
    record = {"pid": os.getpid(), "host": host, "command": command, "started": time.time()}
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, (json.dumps(record) + "\n").encode())
    os.fsync(fd)


@contextmanager
def output_lock(out: str | os.PathLike, command: str, what: str = "output directory") -> Iterator[Path]:
    """Hold the exclusive lock of the folder ``out`` for the ``with`` block (module doc); its parent is created."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{what} {out} is a file, not a directory")
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _lock_fd(path, out)
    try:
        _take_over(fd, path, out, command)
    except BaseException:
        os.close(fd)  # not ours: the file (another host's record) stays as it is
        raise
    try:
        yield path
    finally:
        try:
            path.unlink()  # unlinked while still held: a waiting opener sees another inode and retries
        except FileNotFoundError:
            pass
        os.close(fd)


@contextmanager
def claim_output_dir(out: str | os.PathLike, kind: str, *, what: str = "--out",
                     inputs: Iterable[str | os.PathLike | None] = ()) -> Iterator[Path]:
    """Lock ``out`` and make it this command's: neither one of ``inputs`` nor a folder holding one; new,
    empty or made by pldpo; marked. (A new folder inside an input, e.g. ``RUN/eval``, is fine.)"""
    out = Path(out)
    target = _resolved(out)
    clash = next((Path(i) for i in inputs if i is not None and str(i) != ""
                  and (_resolved(i) == target or target in _resolved(i).parents)), None)
    if clash is not None:
        raise OutputDirError(f"{what} {out} must not be the input {clash} or a folder holding it")
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{what} {out} is a file, not a directory")
    out.mkdir(parents=True, exist_ok=True)  # a file on the way is named by the OSError (``a/file/b: Not a directory``)
    with output_lock(out, f"pldpo {kind}", what):
        check_writable_dir(out, what)
        made_for = marker_kind(out)
        if made_for not in (None, kind):
            raise OutputDirError(f"{what} {out} was made by pldpo for {made_for!r} output, not {kind!r}; choose "
                                 "a new or empty directory")
        mark_output_dir(out, kind)
        yield out


def marker_kind(out: str | os.PathLike) -> str | None:
    """The ``kind`` recorded in the marker of ``out`` (None without a marker)."""
    try:
        return str(json.loads((Path(out) / MARKER).read_text(encoding="utf-8")).get("kind"))
    except (OSError, ValueError, AttributeError):
        return None
