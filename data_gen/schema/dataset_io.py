"""Dataset files: resumable per-batch chunks, the final Hugging Face dataset, exports.

Layout of an output directory ``DIR``::

    DIR/config.yaml            resolved generation config (written first; a resume must match it)
    DIR/chunks/batch-000012.jsonl + .stats.json   one finished batch (the stats file is the
                                commit marker: a batch counts as done only when both exist)
    DIR/data-*.arrow, dataset_info.json, state.json   ``datasets.Dataset.save_to_disk(DIR)``
    DIR/data.parquet, DIR/data.jsonl     optional exports (``--format``)
    DIR/pairwise/              optional TRL-style pairwise dataset (``--format pairwise``)
    DIR/summary.json           run summary, written last

Every file is written to a temporary name and renamed into place, so a killed run never
leaves a half-written file behind; ``datasets.load_from_disk(DIR)`` loads the dataset.

Dataset schema, version 1 (``schema_version`` column; one row per Plackett-Luce sample)
-------------------------------------------------------------------------------------

==================  ==================  ==================================================================
column              type                meaning
==================  ==================  ==================================================================
id                  string              unique, ``<town>-r<route:03d>-<global index:06d>``
schema_version      int32               1
town                string              town family (``data_gen.sim.towns``)
route               int32               route index in the town, 0 … num_routes − 1
route_s             float64             route arc length of the ego at the branch point [m] (null: imported)
branch_time_s       float64             time of the branch point in the expert's drive [s] (null: imported)
phase               string              drive phase there: road | approach | junction | exit (null: imported)
seed                int64               seed of the scene's batch: ``generate_batch(cfg, b)`` remakes it
scene_type          string              turn | normal | braking | speed_adjust | junction | pedestrian |
                                        red_light (``scenario.classify`` of the scene)
beta                float64             β of the scene type (informational; the trainer has its own table)
scene               string              JSON of the scene, DESIGN §6 (``"schema": 1``; ego frame, m, m/s)
prompt              string              ``data_gen.narration.render(scene, prompt_condition).text``
prompt_condition    string              template | flat | csn: the condition the prompt was rendered in
                                        (config ``prompt_condition``; ``mixed`` draws one per sample id)
chosen              string              expert action text (``data_gen.schema.actions``)
rejected            list[string]        rejected action texts, rank order: least risky first
chosen_risk         float64             severity of the expert's rollout (``data_gen.generation.risk``)
rejected_risk       list[float64]       non-decreasing, each > chosen_risk + min_risk_margin
rejected_level      list[string]        critical | high | medium per rejected action
rejected_family     list[string]        perturbation family per rejected action (``perturbations``)
risk_components     string              JSON list, one {component: raw value} per candidate, order
                                        [chosen, *rejected] (``risk.COMPONENTS``)
action_format       string              waypoints | controls
chosen_action       list[float64]       the chosen action's numbers (waypoints: x1, y1 … x5, y5, v;
                                        controls: steering, throttle, brake) = parse_action(chosen)
rejected_actions    list[list[float64]] numbers of each rejected action, same order as ``rejected``
==================  ==================  ==================================================================

Rows collected on a policy's own drives (``pldpo collect``) have every column above (their ``id`` is
``<town>-r<route:03d>-it<iteration>-<batch:05d>.<k:04d>``: not a generator's sample index, so
``action_risk`` refuses to rebuild their world, ``branch_time_s`` the time in the policy's drive,
``chosen`` the expert's action or the lowest-risk candidate) and add the columns of ``ON_POLICY_COLUMNS``:

- ``source`` list[string]: expert | policy per candidate, order [chosen, *rejected] (perturbations are the
  expert's plan perturbed: expert);
- ``chosen_rule`` string: expert | lowest_risk; ``chosen_family`` string: the chosen candidate's family
  (expert, policy or a perturbation family); ``lowest_family`` string: the lowest-risk candidate's family;
- ``expert_risk`` float64: severity of the expert's action; ``policy_risk`` list[float64]: severity of every
  parsed policy sample, whether or not it was kept as a candidate;
- ``route_lateral_m`` float64: the ego's lateral offset from the route there [m] (left +);
- ``iteration`` int32: the collection round; ``policy_run`` string: the policy (folder name and weights hash).

A change to a column's meaning or type bumps ``data_gen.generation.batches.DATASET_SCHEMA_VERSION``.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from pathlib import Path

from pldpo_core.config import (  # the one atomic writer, re-exported here
    atomic_write,
    atomic_write_text,
    replace_dir,
)

CHUNK_DIR = "chunks"
PAIRWISE_DIR = "pairwise"


def chunk_paths(out: Path, batch_index: int) -> tuple[Path, Path]:
    base = out / CHUNK_DIR / f"batch-{batch_index:06d}"
    return base.with_suffix(".jsonl"), base.with_suffix(".stats.json")


def write_chunk(out: Path, batch_index: int, rows: list[dict], stats: dict) -> None:
    rows_path, stats_path = chunk_paths(out, batch_index)
    atomic_write_text(rows_path, "".join(json.dumps(r) + "\n" for r in rows))
    atomic_write_text(stats_path, json.dumps(stats))  # commit marker, written last


def chunk_done(out: Path, batch_index: int) -> bool:
    rows_path, stats_path = chunk_paths(out, batch_index)
    return rows_path.exists() and stats_path.exists()


def read_chunk(out: Path, batch_index: int) -> tuple[list[dict], dict]:
    rows_path, stats_path = chunk_paths(out, batch_index)
    rows = [json.loads(line) for line in rows_path.read_text().splitlines() if line]
    return rows, json.loads(stats_path.read_text())


def features():
    """The ``datasets.Features`` of dataset schema v1."""
    from datasets import Features, Sequence, Value

    text_list = Sequence(Value("string"))
    return Features({
        "id": Value("string"), "schema_version": Value("int32"), "town": Value("string"), "route": Value("int32"),
        "route_s": Value("float64"), "branch_time_s": Value("float64"), "phase": Value("string"),
        "seed": Value("int64"), "scene_type": Value("string"), "beta": Value("float64"), "scene": Value("string"),
        "prompt": Value("string"), "prompt_condition": Value("string"), "chosen": Value("string"),
        "rejected": text_list,
        "chosen_risk": Value("float64"), "rejected_risk": Sequence(Value("float64")),
        "rejected_level": text_list, "rejected_family": text_list, "risk_components": Value("string"),
        "action_format": Value("string"), "chosen_action": Sequence(Value("float64")),
        "rejected_actions": Sequence(Sequence(Value("float64"))),
    })


#: columns on-policy rows add (module doc): name -> Arrow value type (``list[...]``: a sequence of it)
ON_POLICY_COLUMNS = {"source": "list[string]", "chosen_rule": "string", "chosen_family": "string",
                     "lowest_family": "string", "expert_risk": "float64", "policy_risk": "list[float64]",
                     "route_lateral_m": "float64", "iteration": "int32", "policy_run": "string"}


def rows_to_dataset(rows: list[dict]):
    """In-memory ``datasets.Dataset`` of schema-v1 rows (built through one Arrow table: fast); rows with a
    ``source`` column are on-policy rows and keep its columns (``ON_POLICY_COLUMNS``)."""
    import pyarrow as pa
    from datasets import Dataset, DatasetInfo, Features, Sequence, Value
    from datasets.table import InMemoryTable

    feats = features()
    if rows and "source" in rows[0]:
        feats = Features({**feats, **{name: Sequence(Value(kind[5:-1])) if kind.startswith("list[") else Value(kind)
                                      for name, kind in ON_POLICY_COLUMNS.items()}})
    table = pa.Table.from_pylist(rows, schema=feats.arrow_schema)
    return Dataset(InMemoryTable(table), info=DatasetInfo(features=feats))


def save_dataset(ds, out: Path) -> None:
    """``save_to_disk`` into ``out`` so that a reader always finds the old or the new dataset whole.

    The dataset is saved into a staging directory; its Arrow files are moved in under fresh
    names (``data-<tag>-00000-of-00001.arrow``, never clashing with the files the current
    ``state.json`` lists), ``dataset_info.json`` follows, and renaming the new ``state.json``
    into place commits the switch. Only then are the old Arrow files removed: a kill at any
    point leaves ``load_from_disk(out)`` loading a complete dataset.
    """
    out = Path(out)
    stage = Path(tempfile.mkdtemp(dir=out, prefix=".staging-"))
    try:
        ds.save_to_disk(str(stage))
        old_files = set(out.glob("data-*.arrow"))
        state = json.loads((stage / "state.json").read_text())
        tag = secrets.token_hex(4)
        for entry in state["_data_files"]:
            name = f"data-{tag}-{entry['filename'].removeprefix('data-')}"
            os.replace(stage / entry["filename"], out / name)
            entry["filename"] = name
        os.replace(stage / "dataset_info.json", out / "dataset_info.json")
        atomic_write_text(out / "state.json", json.dumps(state, indent=2))  # the commit
        new_files = {out / e["filename"] for e in state["_data_files"]}
        for old in old_files - new_files:
            old.unlink(missing_ok=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def export(ds, out: Path, formats: list[str]) -> list[Path]:
    """Write the optional exports (parquet, jsonl, pairwise); returns the written paths."""
    written = []
    for fmt in formats:
        if fmt == "parquet":
            target = out / "data.parquet"
            atomic_write(target, lambda tmp: ds.to_parquet(str(tmp)))
        elif fmt == "jsonl":
            target = out / "data.jsonl"
            atomic_write(target, lambda tmp: ds.to_json(str(tmp), lines=True))
        elif fmt == "pairwise":
            target = out / PAIRWISE_DIR
            tmp = out / ".pairwise.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            to_pairwise(ds).save_to_disk(str(tmp))
            replace_dir(tmp, target)  # the previous export stays whole until the new one is in place
        else:
            raise ValueError(f"unknown export format {fmt!r} (known: parquet, jsonl, pairwise)")
        written.append(target)
    return written


def to_pairwise(ds):
    """TRL-style pairwise rows: (prompt, chosen, rejected) for the chosen vs each rejected action.

    Columns: ``prompt``, ``chosen``, ``rejected`` (strings, what TRL's DPO trainer reads) and
    ``id``, ``rejected_rank`` (1 = least risky), ``scene_type``, ``beta`` for bookkeeping.
    """
    from datasets import Dataset

    cols = {"prompt": [], "chosen": [], "rejected": [], "id": [], "rejected_rank": [], "scene_type": [], "beta": []}
    for row in ds:
        for rank, rej in enumerate(row["rejected"], start=1):
            cols["prompt"].append(row["prompt"])
            cols["chosen"].append(row["chosen"])
            cols["rejected"].append(rej)
            cols["id"].append(row["id"])
            cols["rejected_rank"].append(rank)
            cols["scene_type"].append(row["scene_type"])
            cols["beta"].append(row["beta"])
    return Dataset.from_dict(cols)
