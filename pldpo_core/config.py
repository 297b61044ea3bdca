"""Typed configuration dataclasses <-> YAML, with dotted CLI overrides.

One way to configure everything in the toolkit (data generation, training,
evaluation):

    cfg = load_config(TrainConfig, "configs/train/tiny_cpu.yaml",
                      ["train.output_dir=runs/x", "lora.r=16"])

* A config is a (nested) ``@dataclass``; every field has a default and a
  one-line docstring comment above it.
* ``from_dict`` converts a plain mapping (parsed YAML) into the dataclass,
  type-checking every leaf; unknown keys are problems, not silently ignored.
* Override values are parsed as YAML scalars/flow collections, so
  ``lora.target_modules=[q_proj,v_proj]`` and ``train.bf16=false`` work.
* Every dataclass may define ``check(self) -> list[str]`` returning problems as
  ``"<field> <message>"`` relative to itself; ``validate`` walks the tree,
  prefixes the field path and reports every problem at once in one
  ``ConfigError`` (never a traceback from deep inside a run).

It lives in ``pldpo_core``, the small package both ``data_gen`` and ``pldpo``
import (``data_gen`` must not import ``pldpo``); it depends on nothing but the
standard library and PyYAML.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import shutil
import sys
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "from_dict",
    "to_dict",
    "apply_overrides",
    "read_text_file",
    "validate",
    "load_config",
    "save_config",
    "add_override_arguments",
    "override_args",
    "parse_args_with_overrides",
    "atomic_write_text",
    "atomic_write",
    "replace_dir",
]


class ConfigError(ValueError):
    """Raised with every configuration problem found, one per line."""

    def __init__(self, problems: list[str], source: str | None = None):
        self.problems = list(problems)
        head = f"invalid configuration{f' ({source})' if source else ''}:"
        if len(self.problems) == 1:  # one problem, one line
            super().__init__(f"{head} {self.problems[0]}")
        else:
            super().__init__("\n  ".join([head, *self.problems]))


# --------------------------------------------------------------------------- #
# dict -> dataclass
# --------------------------------------------------------------------------- #
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, path: str, problems: list[str]) -> Any:
    """Convert ``value`` to type ``tp``; append a problem and return None on failure."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        return _convert_union(value, tp, path, problems)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            problems.append(f"{path} must be one of {list(choices)}, got {value!r}")
            return None
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            problems.append(f"{path} must be a mapping, got {value!r}")
            return None
        return _from_dict(tp, value, path, problems)
    if origin in (list, tuple):
        return _convert_sequence(value, tp, path, problems)
    if origin is dict:
        return _convert_mapping(value, tp, path, problems)
    if tp is bool:
        return _to_bool(value, path, problems)
    if tp is int:
        return _to_int(value, path, problems)
    if tp is float:
        return _to_float(value, path, problems)
    if tp is str:
        return _to_str(value, path, problems)
    problems.append(f"{path}: unsupported field type {_type_name(tp)}")
    return None


def _convert_union(value: Any, tp: Any, path: str, problems: list[str]) -> Any:
    """``X | Y | None``: None where allowed, else the first member type that converts without a problem."""
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    for arg in (a for a in args if a is not type(None)):
        sub: list[str] = []
        out = _convert(value, arg, path, sub)
        if not sub:
            return out
    problems.append(f"{path} must be {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    return None


def _convert_sequence(value: Any, tp: Any, path: str, problems: list[str]) -> Any:
    """``list[X]`` / ``tuple[X, ...]``: every item converted to X (``path[i]`` in problems)."""
    if not isinstance(value, (list, tuple)):
        problems.append(f"{path} must be a list, got {value!r}")
        return None
    (item_tp, *_) = get_args(tp) or (Any,)
    out = [_convert(v, item_tp, f"{path}[{i}]", problems) for i, v in enumerate(value)]
    return tuple(out) if get_origin(tp) is tuple else out


def _convert_mapping(value: Any, tp: Any, path: str, problems: list[str]) -> Any:
    """``dict[K, V]``: every key converted to K, every value to V (``path.key`` in problems)."""
    if not isinstance(value, dict):
        problems.append(f"{path} must be a mapping, got {value!r}")
        return None
    key_tp, val_tp = get_args(tp) or (Any, Any)
    return {
        _convert(k, key_tp, f"{path} key", problems): _convert(v, val_tp, f"{path}.{k}", problems)
        for k, v in value.items()
    }


def _to_bool(value: Any, path: str, problems: list[str]) -> bool | None:
    if isinstance(value, bool):
        return value
    problems.append(f"{path} must be true or false, got {value!r}")
    return None


def _to_int(value: Any, path: str, problems: list[str]) -> int | None:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    problems.append(f"{path} must be an integer, got {value!r}")
    return None


def _to_float(value: Any, path: str, problems: list[str]) -> float | None:
    """A finite number; a string float literal too (YAML 1.1 reads ``1e-5``, without a dot, as a string)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(float(value)):
            problems.append(f"{path} must be finite, got {value!r}")
            return None
        return float(value)
    problems.append(f"{path} must be a number, got {value!r}")
    return None


def _to_str(value: Any, path: str, problems: list[str]) -> str | None:
    """A string; a number too, as its text (``run_name=123`` on the command line)."""
    if isinstance(value, str):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    problems.append(f"{path} must be a string, got {value!r}")
    return None


def _from_dict(cls: type[T], data: dict, path: str, problems: list[str]) -> T:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            where = f"{path}.{key}" if path else str(key)
            problems.append(f"{where} is not a known field (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name in fields:
        if name in data:
            where = f"{path}.{name}" if path else name
            value = _convert(data[name], hints[name], where, problems)
            if value is not None or data[name] is None:
                kwargs[name] = value
    return cls(**kwargs)


def from_dict(cls: type[T], data: dict | None, *, source: str | None = None) -> T:
    """Build ``cls`` from a mapping, raising one ``ConfigError`` listing every problem."""
    problems: list[str] = []
    obj = _from_dict(cls, data or {}, "", problems)
    if problems:
        raise ConfigError(problems, source)
    return obj


def to_dict(obj: Any) -> Any:
    """Plain (YAML-safe) structure of a config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


# --------------------------------------------------------------------------- #
# overrides, validation, files
# --------------------------------------------------------------------------- #
def apply_overrides(data: dict, overrides: typing.Iterable[str], defaults: dict | None = None) -> dict:
    """Apply ``a.b.c=value`` strings to a nested mapping (returns a new mapping).

    Values are parsed as YAML (``1e-5`` -> float, ``false`` -> bool,
    ``[a,b]`` -> list, ``null`` -> None). ``defaults`` (the config's default tree) fills a
    section or table the mapping lacks before one of its keys is set, so
    ``loss.beta_by_scene.turn=0.40`` changes that key and keeps the rest of the table.
    """
    out = yaml.safe_load(yaml.safe_dump(data)) or {}
    bad = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            bad.append(f"override {item!r} must look like key.sub=value")
            continue
        node, default = out, defaults
        parts = key.strip().split(".")
        for part in parts[:-1]:
            default = default.get(part) if isinstance(default, dict) else None
            if part not in node:
                node[part] = copy.deepcopy(default) if isinstance(default, dict) else {}
            node = node[part]
            if not isinstance(node, dict):
                bad.append(f"override {item!r}: {part} is not a section")
                break
        else:
            try:
                value = yaml.safe_load(raw) if raw.strip() else ""
            except yaml.YAMLError as exc:
                reason = str(getattr(exc, "problem", None) or exc).splitlines()[0]
                bad.append(f"override {item!r}: the value is not valid YAML ({reason})")
                continue
            if isinstance(value, str):
                value = raw  # keep strings verbatim (e.g. paths with ':')
            node[parts[-1]] = value
    if bad:
        raise ConfigError(bad)
    return out


def read_text_file(path: str | os.PathLike, what: str = "file") -> str:
    """UTF-8 text of ``path``; every failure is a ``ConfigError`` naming the file (and line, when not UTF-8)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError([f"{what} {path} does not exist"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{what} {path} is a directory, not a file"]) from None
    except OSError as exc:
        raise ConfigError([f"{what} {path} cannot be read: {exc.strerror or exc}"]) from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError([f"{what} {path}: line {line} is not valid UTF-8 (byte 0x{raw[exc.start]:02x})"]) from None


def _collect(obj: Any, path: str, problems: list[str]) -> None:
    if isinstance(obj, (list, tuple)):
        for i, item in enumerate(obj):  # e.g. a suite's routes: routes[3].town ...
            _collect(item, f"{path}[{i}]", problems)
        return
    if not dataclasses.is_dataclass(obj):
        return
    check = getattr(obj, "check", None)
    if callable(check):
        for msg in check():
            problems.append(f"{path}.{msg}" if path else msg)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        _collect(value, f"{path}.{f.name}" if path else f.name, problems)


def validate(cfg: Any, *, source: str | None = None) -> Any:
    """Run every ``check()`` in the tree; raise one ``ConfigError`` with all problems."""
    problems: list[str] = []
    _collect(cfg, "", problems)
    if problems:
        raise ConfigError(problems, source)
    return cfg


def _defaults(cls) -> dict | None:
    """The default tree of ``cls`` (None when a field has no default)."""
    try:
        return to_dict(cls())
    except TypeError:
        return None


def load_config(cls: type[T], path: str | os.PathLike | None = None, overrides: typing.Iterable[str] = ()) -> T:
    """Load YAML ``path`` (or defaults), apply dotted overrides, convert and validate."""
    data: dict = {}
    source = str(path) if path else None
    if path is not None:
        text = read_text_file(path, "config file")
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError([f"config file {path} is not valid YAML: {exc}"]) from None
        if not isinstance(data, dict):
            raise ConfigError([f"config file {path} must hold a mapping at the top level"])
    data = apply_overrides(data, overrides, defaults=_defaults(cls))
    # Type problems and check() problems are reported together: a field that
    # failed conversion keeps its default, so check() can still run.
    problems: list[str] = []
    cfg = _from_dict(cls, data, "", problems)
    _collect(cfg, "", problems)
    if problems:
        raise ConfigError(problems, source)
    return cfg


# --------------------------------------------------------------------------- #
# the command line: one override syntax for every command

OVERRIDES_HELP = "config overrides as dotted KEY=VALUE pairs after the options, e.g. train.max_steps=50 lora.r=16"


def add_override_arguments(parser, help: str = OVERRIDES_HELP) -> None:
    """Add the overrides every ``pldpo`` command takes: positional ``KEY=VALUE`` pairs.

    The old spelling ``--set KEY=VALUE [KEY=VALUE ...]`` (repeatable) is still accepted and
    merged in, with a deprecation message from ``override_args``.
    """
    parser.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE", help=help)
    parser.add_argument("--set", dest="deprecated_set", nargs="+", action="extend", default=[],
                        metavar="KEY=VALUE", help=argparse.SUPPRESS)


def override_args(args, command: str = "pldpo") -> list[str]:
    """The ``KEY=VALUE`` overrides of parsed ``args`` (``add_override_arguments``), in the order given;
    ``--set`` pairs are kept and reported as deprecated on stderr. A positional that is not
    ``KEY=VALUE`` is an error naming it."""
    given = list(getattr(args, "overrides", None) or [])
    bad = [item for item in given if "=" not in item or item.startswith("-")]
    if bad:
        raise ConfigError([f"unexpected argument {item!r}: overrides look like key.sub=value" for item in bad])
    legacy = list(getattr(args, "deprecated_set", None) or [])
    if legacy:
        print(f"{command}: --set is deprecated: give the overrides as KEY=VALUE after the options "
              f"({' '.join(legacy)})", file=sys.stderr)
    return legacy + given


def parse_args_with_overrides(parser, argv=None):
    """``parser.parse_args`` that also takes ``KEY=VALUE`` overrides between the options
    (``pldpo train lora.r=8 --config C train.max_steps=5``): argparse alone accepts one run of
    positionals, so the later pairs are appended to ``args.overrides`` here."""
    args, extra = parser.parse_known_args(argv)
    if extra and hasattr(args, "overrides"):
        pairs = [item for item in extra if "=" in item and not item.startswith("-")]
        args.overrides = list(args.overrides or []) + pairs
        extra = [item for item in extra if item not in pairs]
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def current_umask() -> int:
    """The process umask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write) -> None:
    """The toolkit's one atomic file writer: ``write(tmp)`` fills a temporary sibling of ``path``,
    which is then renamed over ``path`` (a reader sees the old file or the new one, never half).

    ``mkstemp`` creates 0600 files; the file gets the mode a plain ``open`` would give
    (0666 minus the user's umask), so shared run folders stay readable.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        os.close(fd)
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (``atomic_write``)."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> None:
    """Move the finished directory ``tmp`` to ``final``; the old ``final`` stays whole until the swap."""
    tmp, final = Path(tmp), Path(final)
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def save_config(cfg: Any, path: str | os.PathLike) -> Path:
    """Write the resolved config as YAML, atomically (temp file + rename)."""
    path = Path(path)
    atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
    return path
