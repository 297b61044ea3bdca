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

import hashlib
import json
import os
import secrets
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path

import datasets
import pyarrow as pa
from datasets.table import InMemoryTable

from data_gen.generation.batches import DATASET_SCHEMA_VERSION
from data_gen.output_dir import MARKER
from data_gen.schema.scene import validate_scene
from pldpo_core.config import (  # the one atomic writer, re-exported here
    atomic_write,
    atomic_write_text,
    replace_dir,
)

CHUNK_DIR = "chunks"
CHUNK_CHECK = "_chunk"  # key of a chunk's stats file holding its rows' count and SHA-256
PAIRWISE_DIR = "pairwise"


def chunk_paths(out: Path, batch_index: int) -> tuple[Path, Path]:
    base = out / CHUNK_DIR / f"batch-{batch_index:06d}"
    return base.with_suffix(".jsonl"), base.with_suffix(".stats.json")


def _rows_text(rows: list[dict]) -> str:
    return "".join(json.dumps(r) + "\n" for r in rows)


def write_chunk(out: Path, batch_index: int, rows: list[dict], stats: dict) -> None:
    """The batch's rows, then its stats with the rows' count and SHA-256 (the commit marker, written last)."""
    rows_path, stats_path = chunk_paths(out, batch_index)
    text = _rows_text(rows)
    atomic_write_text(rows_path, text)
    check = {"rows": len(rows), "sha256": hashlib.sha256(text.encode()).hexdigest()}
    atomic_write_text(stats_path, json.dumps({**stats, CHUNK_CHECK: check}))


def _chunk_problem(rows_path: Path, text: str, stats: dict) -> str | None:
    """Why a chunk's rows do not match its stats file (None when they do)."""
    check = stats.get(CHUNK_CHECK)
    lines = sum(1 for line in text.splitlines() if line.strip())
    if check is None:  # a chunk of an older version: its sample count is all there is to compare
        expected = stats.get("samples")
        return None if expected is None or expected == lines else f"{lines} rows, its stats say {expected}"
    if hashlib.sha256(text.encode()).hexdigest() != check["sha256"]:
        return f"{lines} rows, its stats say {check['rows']}; the content differs from when it was written"
    return None


def chunk_done(out: Path, batch_index: int) -> bool:
    """Whether the batch was written whole; a chunk whose rows do not match its stats is redone (and named)."""
    rows_path, stats_path = chunk_paths(out, batch_index)
    if not (rows_path.exists() and stats_path.exists()):
        return False
    try:
        problem = _chunk_problem(rows_path, rows_path.read_text(encoding="utf-8"), json.loads(stats_path.read_text()))
    except (UnicodeDecodeError, ValueError) as exc:
        problem = f"unreadable ({exc})"
    if problem is not None:
        print(f"pldpo: note: {rows_path}: {problem}; generating batch {batch_index} again", file=sys.stderr)
    return problem is None


def read_chunks(out: Path, batch_indices) -> tuple[list[dict], Counter]:
    """(rows, summed stats) of the finished batches ``batch_indices``, in that order (:func:`read_chunk`)."""
    rows, stats = [], Counter()
    for b in batch_indices:
        r, st = read_chunk(out, b)
        rows.extend(r)
        stats.update(st)
    return rows, stats


def read_chunk(out: Path, batch_index: int) -> tuple[list[dict], dict]:
    """(rows, stats) of a finished batch; a line that is not JSON, or rows that do not match the stats,
    is an error naming the chunk file and line."""
    rows_path, stats_path = chunk_paths(out, batch_index)
    text = rows_path.read_text(encoding="utf-8")
    stats = json.loads(stats_path.read_text())
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{rows_path}: line {n} is not valid JSON ({exc.msg}); delete the chunk to "
                             "generate its batch again") from None
    problem = _chunk_problem(rows_path, text, stats)
    if problem is not None:
        raise ValueError(f"{rows_path}: {problem}; delete it to generate its batch again")
    stats.pop(CHUNK_CHECK, None)
    return rows, stats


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
    feats = features()
    if rows and "source" in rows[0]:
        feats = datasets.Features({**feats, **{
            name: datasets.Sequence(datasets.Value(kind[5:-1])) if kind.startswith("list[") else datasets.Value(kind)
            for name, kind in ON_POLICY_COLUMNS.items()}})
    table = pa.Table.from_pylist(rows, schema=feats.arrow_schema)
    return datasets.Dataset(InMemoryTable(table), info=datasets.DatasetInfo(features=feats))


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
        try:
            ds.save_to_disk(str(stage))
        except OSError as exc:
            if exc.filename is not None and exc.strerror:
                raise
            # Arrow's write errors (a full disk) name no file: say which dataset it was
            raise ValueError(f"{out}: writing the dataset failed ({exc}); the previous dataset there is "
                             "unchanged") from None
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


# --------------------------------------------------------------------------------------------- #
# reading a dataset: every failure names the file, the row and the field
# --------------------------------------------------------------------------------------------- #
#: per-candidate list columns that must have one entry per ``rejected`` action
REJECTED_LISTS = ("rejected_risk", "rejected_level", "rejected_family", "rejected_actions")


def load_saved_dataset(path: str | os.PathLike):
    """``datasets.load_from_disk(path)`` (the first split of a DatasetDict); a file that does not load
    (a truncated ``.arrow``, an edited ``dataset_info.json`` / ``state.json``) is one error naming it."""
    path = Path(path)
    if not _bad_json(path / "state.json") and (path / "state.json").is_file() \
            and json.loads((path / "state.json").read_text()).get("_data_files") == []:
        raise ValueError(f"{path} holds 0 rows (no data files in its state.json)")  # datasets cannot load it
    try:
        ds = datasets.load_from_disk(str(path))
    except json.JSONDecodeError as exc:
        name = next((n for n in ("dataset_info.json", "state.json", "dataset_dict.json") if _bad_json(path / n)),
                    "its metadata")
        raise ValueError(f"{path / name if name != 'its metadata' else path}: not valid JSON ({exc.msg}, line "
                         f"{exc.lineno}); the dataset cannot be loaded") from None
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise ValueError(f"{path}: the saved dataset does not load ({_arrow_culprit(path)}{type(exc).__name__}: "
                         f"{exc}); regenerate it or restore its files") from None
    if isinstance(ds, datasets.DatasetDict):
        ds = ds["train"] if "train" in ds else next(iter(ds.values()))
    return ds


def _bad_json(path: Path) -> bool:
    try:
        json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return False
    except (OSError, ValueError):
        return True
    return False


def _arrow_culprit(path: Path) -> str:
    """``"data-x.arrow: "`` for the first Arrow file of ``path`` that does not read whole, else ``""``."""
    for arrow in sorted(path.glob("*.arrow")):
        try:
            with pa.memory_map(str(arrow)) as source:
                pa.ipc.open_stream(source).read_all()
        except (OSError, pa.ArrowInvalid):
            return f"{arrow.name} is truncated or damaged; "
    return ""


#: files and folders of a dataset directory (``pldpo generate`` / ``narrate`` / ``import-lmdrive`` output)
DATASET_FILES = frozenset({"state.json", "dataset_info.json", "dataset_dict.json", "data.jsonl", "data.parquet",
                           "config.yaml", "summary.json", "run.json", "scenes.jsonl", "narration.json", MARKER,
                           CHUNK_DIR, PAIRWISE_DIR})


def is_dataset_file(data: str | os.PathLike, path: str | os.PathLike) -> bool:
    """Whether ``path`` is (or lies inside) one of the files of the dataset directory ``data``."""
    data, path = Path(data).resolve(), Path(path).resolve()
    if data not in path.parents:
        return False
    top = path.relative_to(data).parts[0]
    return top in DATASET_FILES or top.endswith(".arrow") or top.startswith(".staging-")


def _where(source: str, index: int, row: dict) -> str:
    return f"{source}: row {index} (id {row.get('id')!r})"


def check_row_shape(row: dict, index: int, source: str, *, scene: bool = False) -> None:
    """Refuse a row of another schema version, or whose per-candidate lists do not match ``rejected``
    (one entry per rejected action; ``rejected_risk`` non-decreasing: least risky first). With ``scene``,
    its ``scene`` JSON must meet DESIGN §6 (``validate_scene``)."""
    version = row.get("schema_version")
    if version is not None and version != DATASET_SCHEMA_VERSION:
        raise ValueError(f"{_where(source, index, row)}: field 'schema_version' is {version!r}; this version of "
                         f"pldpo reads dataset schema {DATASET_SCHEMA_VERSION}")
    rejected = row.get("rejected")
    for name in REJECTED_LISTS:
        values = row.get(name)
        if values is None or not isinstance(rejected, (list, tuple)):
            continue
        if not isinstance(values, (list, tuple)) or len(values) != len(rejected):
            got = f"{len(values)} entries" if isinstance(values, (list, tuple)) else type(values).__name__
            raise ValueError(f"{_where(source, index, row)}: field '{name}' has {got} for {len(rejected)} "
                             "rejected actions (one per action, in the order of 'rejected')")
    risk = row.get("rejected_risk")
    if isinstance(risk, (list, tuple)) and any(b < a for a, b in zip(risk, risk[1:])):
        raise ValueError(f"{_where(source, index, row)}: field 'rejected_risk' {list(risk)} is not in rank order "
                         "(least risky first, as 'rejected' is)")
    if scene:
        text = row.get("scene")
        try:
            data = json.loads(text) if isinstance(text, str) else text
        except json.JSONDecodeError as exc:
            raise ValueError(f"{_where(source, index, row)}: field 'scene' is not valid JSON ({exc.msg})") from None
        validate_scene(data, f"{_where(source, index, row)}: field 'scene'")


def check_rows(rows: list[dict], source: str, *, scene: bool = False) -> list[dict]:
    """:func:`check_row_shape` of every row; 0 rows is an error too. Returns ``rows``."""
    if not rows:
        raise ValueError(f"{source} holds 0 rows; a preference dataset needs at least one "
                         "(make one with `pldpo generate`)")
    for i, row in enumerate(rows):
        check_row_shape(row, i, source, scene=scene)
    return rows


def check_split_disjoint(rows: list[dict], train_idx: list[int], eval_idx: list[int], source: str) -> None:
    """Refuse a sample id that is in both the train and the eval split (it would be scored on its own training)."""
    train_ids = {rows[i].get("id"): i for i in train_idx}
    for i in eval_idx:
        j = train_ids.get(rows[i].get("id"))
        if j is not None:
            raise ValueError(f"{source}: id {rows[i].get('id')!r} is in the train split (row {j}) and the eval "
                             f"split (row {i}); ids must be unique")
