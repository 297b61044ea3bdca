"""The stage runner of the pipelines: an output folder per stage, rebuilt only when its key changes.

    data = Stage(out, "data", stage_key(to_dict(cfg.data)))
    model = Stage(out, "model", stage_key(to_dict(cfg.model), data.key))   # reads data: its key is part of this one
    run_stages([Step(data, "generate", lambda: ...), Step(model, "build", lambda: ...)])

A stage is skipped when ``OUT/<stage>/stage.json`` holds its key (a hash of the stage's settings and of every
stage it reads), so re-running a pipeline is fast and changing one knob redoes only what depends on it. A stage
whose key changed has its folder removed first (only a folder pldpo made: ``data_gen.output_dir``), so stale
output is never mixed with new; ``stage.json`` is written last, atomically, so an interrupted stage reruns.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from data_gen.output_dir import is_marked, mark_output_dir, remove_output_dir
from pldpo_core.config import load_config, save_config

__all__ = ["Stage", "Step", "stage_key", "run_stages", "use_threads", "threads_problems", "open_run"]

_MARK = "demo-stage"  # the output-dir marker of a stage folder (its name predates the experiment)


def stage_key(*parts) -> str:
    """16 hex digits of the SHA-256 of ``parts`` as sorted JSON (non-JSON values by ``str``)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stage:
    """An output folder ``root/name`` that is rebuilt only when its key changes."""

    def __init__(self, root: Path, name: str, key: str):
        self.dir, self.name, self.key = root / name, name, key
        self.stamp = self.dir / "stage.json"

    def done(self) -> bool:
        if not self.stamp.exists():
            return False
        return json.loads(self.stamp.read_text()).get("key") == self.key

    def start(self) -> None:
        if self.dir.exists() and self.stamp.exists() and not is_marked(self.dir):
            mark_output_dir(self.dir, _MARK)  # a stage folder of an earlier version, made before the marker
        if self.dir.exists():  # stale output of another config: never mixed with the new one
            remove_output_dir(self.dir, flag="pldpo demo")  # only a folder pldpo made (data_gen.output_dir)
        mark_output_dir(self.dir, _MARK)
        self.t0 = time.perf_counter()

    def finish(self, **info) -> None:
        info = {"key": self.key, "seconds": round(time.perf_counter() - self.t0, 1), **info}
        tmp = self.stamp.with_suffix(".tmp")
        tmp.write_text(json.dumps(info, indent=2))
        tmp.replace(self.stamp)

    def info(self) -> dict:
        return json.loads(self.stamp.read_text())


@dataclass
class Step:
    """One stage of a pipeline: its folder, a few words on what it does, and the call that builds it."""

    stage: Stage
    what: str
    run: Callable[[], object]


def run_stages(steps: list[Step]) -> dict[str, Stage]:
    """Run every step whose stage is not up to date, in order, printing ``[i/n] name: what (state)``; returns the
    stages by name."""
    for i, step in enumerate(steps, 1):
        skipped = step.stage.done()
        state = "up to date, skipped" if skipped else "running"
        print(f"\n[{i}/{len(steps)}] {step.stage.name}: {step.what} ({state})", flush=True)
        if not skipped:
            step.stage.start()
            step.run()
    return {step.stage.name: step.stage for step in steps}


def use_threads(threads: int | None) -> int:
    """Set torch's CPU threads for this process (None: keep torch's default, all cores) and return the number;
    the check stages run on it, the training stages are given it as ``train.cpu_threads``."""
    n = threads or torch.get_num_threads()
    torch.set_num_threads(n)
    print(f"torch CPU threads: {n}")
    return n


def threads_problems(threads: int | None) -> list[str]:
    """The config check of a ``threads`` knob (the demo's and the experiment's): null or a positive count."""
    return [] if threads is None or threads > 0 else [f"threads must be > 0 or null, got {threads}"]


def open_run(cls, out: str | Path, config: str | Path | None, overrides, saved_as: str):
    """The start of a pipeline run: its config (``cls`` from ``config`` or the defaults, then ``overrides``), the
    output folder (made), the resolved config saved there as ``saved_as``, and torch's threads set from
    ``cfg.threads``. Returns (cfg, out, threads)."""
    cfg = load_config(cls, None if config is None else str(config), list(overrides))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / saved_as)
    return cfg, out, use_threads(cfg.threads)
