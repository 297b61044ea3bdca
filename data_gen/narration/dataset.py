"""Re-render the ``prompt`` column of any preference dataset that has a ``scene`` column.

Logs converted from other simulators get CSN (or flat / template) text this way, and the
evaluation hook uses it to score one dataset under several text conditions and noise levels::

    from data_gen.narration import NoiseConfig, rerender_dataset
    ds2 = rerender_dataset(ds, "csn", NoiseConfig(distance_sigma_m=1.0, seed=7))
    save_dataset_atomic(ds2, "runs/data_csn_noisy")

Row ``i`` is rendered with ``seed = row id`` (the ``id`` column when present, else ``i``), so
noise and template paraphrases differ between rows and repeat exactly between runs.
``datasets`` is imported lazily (only these functions need it).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from data_gen.narration.core import CONDITIONS, render
from data_gen.narration.noise import NoiseConfig
from data_gen.schema.scene import SceneError
from pldpo_core.config import replace_dir

__all__ = ["rerender_prompts", "rerender_dataset", "save_dataset_atomic"]


def rerender_prompts(scenes: list[str], condition: str, noise: NoiseConfig | None = None,
                     ids: list[Any] | None = None) -> list[str]:
    """Prompt texts for a list of scene JSON strings; errors name the row (and its id)."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown narration condition {condition!r}; choose one of {', '.join(CONDITIONS)}")
    if noise is not None and noise.is_identity:
        noise = None
    out = []
    for i, text in enumerate(scenes):
        key = i if ids is None else ids[i]
        where = f"row {i}" + ("" if ids is None else f" (id {key!r})")
        try:
            scene = json.loads(text)
        except (TypeError, json.JSONDecodeError) as exc:
            raise SceneError(f"{where}: scene column is not valid JSON ({exc})") from None
        try:
            out.append(render(scene, condition, noise=noise, seed=key).text)
        except SceneError as exc:
            raise SceneError(f"{where}: {exc}") from None
    return out


def rerender_dataset(dataset, condition: str = "csn", noise: NoiseConfig | None = None):
    """A copy of ``dataset`` (a ``datasets.Dataset``) whose ``prompt`` column is re-rendered from ``scene``."""
    if "scene" not in dataset.column_names:
        raise ValueError(f"dataset has no 'scene' column (columns: {', '.join(dataset.column_names)})")
    ids = dataset["id"] if "id" in dataset.column_names else None
    prompts = rerender_prompts(dataset["scene"], condition, noise, ids)
    order = list(dataset.column_names)
    if "prompt" not in order:
        order.append("prompt")
    dataset = dataset.remove_columns([c for c in ("prompt", "prompt_condition") if c in dataset.column_names])
    dataset = dataset.add_column("prompt", prompts)
    if "prompt_condition" in order:  # schema v1 datasets record the condition of each prompt
        dataset = dataset.add_column("prompt_condition", [condition] * len(prompts))
    return dataset.select_columns(order)  # keep the column order


def save_dataset_atomic(dataset, out: str | os.PathLike, *, overwrite: bool = False,
                        extra_files: dict[str, str] | None = None) -> Path:
    """``save_to_disk`` into a temporary sibling of ``out``, then rename it into place.

    ``extra_files`` maps file names to text written next to the data (e.g. ``summary.json``).
    An existing ``out`` is an error unless ``overwrite``; a reader never sees a half-written
    directory.
    """
    out = Path(out).resolve()
    if out.exists() and not overwrite:
        raise FileExistsError(f"output directory already exists: {out} (choose another or pass --overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        dataset.save_to_disk(str(tmp / "data"))
        for name, text in (extra_files or {}).items():
            (tmp / "data" / name).write_text(text, encoding="utf-8")
        replace_dir(tmp / "data", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
