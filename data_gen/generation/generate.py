"""Run a generation: batches in parallel, resumable, sharded; then the dataset and summary.

``generate_dataset(cfg, out, shard=(i, n))`` makes every batch b with b % n == i (all of them
by default), each written as a chunk the moment it is finished; a rerun with the same
config skips finished chunks (resume).  The chunks of this shard are then assembled into the
dataset (``dataset_io``), the optional exports written, and ``summary.json`` last.  Shards
of one config are disjoint and their union is the single run, row for row.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import datasets
import yaml
from tqdm import tqdm

from data_gen.generation.batches import generate_batch
from data_gen.generation.generation_config import GenerateConfig
from data_gen.generation.label_checks import (
    checks_from_json,
    checks_to_json,
    consistency_checks,
    format_checks,
    label_check_rows,
)
from data_gen.generation.perturbations import FAMILIES
from data_gen.generation.risk import LEVELS
from data_gen.output_dir import check_writable_dir, mark_output_dir, output_lock, remove_output_dir
from data_gen.schema import dataset_io
from data_gen.sim.scene_batch import SCENE_TYPES
from pldpo_core.config import ConfigError, save_config, to_dict

NOT_CONTENT = ("workers",)  # config fields that do not change the dataset


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` -> (i, N) with 0 <= i < N."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard i/N needs 0 <= i < N, got {text!r}")
    return i, n


def _content(cfg_dict: dict) -> dict:
    return {k: v for k, v in cfg_dict.items() if k not in NOT_CONTENT}


def prepare_output_dir(out: Path, cfg: GenerateConfig, run: dict, overwrite: bool, inputs=(),
                       run_file: str = "run.json") -> None:
    """Check a resumed directory holds the same run; write config and run identity (``run`` into ``run_file``).

    ``--overwrite`` deletes only a folder this toolkit made and that holds none of ``inputs``
    (``data_gen.output_dir``); a non-empty folder it did not make is never written into. A folder whose config
    (fields that change the dataset) or run identity differs, or that lacks ``run_file``, is refused.
    """
    cfg_path, run_path = out / "config.yaml", out / run_file
    if overwrite and out.exists():
        remove_output_dir(out, inputs)
    check_writable_dir(out, "--out")
    if cfg_path.exists():
        old = yaml.safe_load(cfg_path.read_text()) or {}
        old_run = json.loads(run_path.read_text()) if run_path.exists() else {}
        if _content(old) != _content(to_dict(cfg)) or old_run != run:
            raise ConfigError([f"{out} holds a different run (config or {run_file} differ); "
                               "pass another --out, or --overwrite to replace it"])
    mark_output_dir(out, "dataset")
    save_config(cfg, cfg_path)
    dataset_io.atomic_write_text(run_path, json.dumps(run))


def _watch_parent(parent_pid: int, period_s: float = 0.5) -> None:
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    os._exit(1)


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: the worker exits when its parent goes, even after a ``kill -9`` of it.

    Linux delivers SIGKILL on the parent's death (``prctl(PR_SET_PDEATHSIG)``); a watch thread
    that polls the parent id covers other systems and a parent that already died.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="watch-parent").start()


def _run_batch(args) -> tuple[int, list[dict], dict]:
    cfg, out, batch_index = args
    rows, stats = generate_batch(cfg, batch_index)
    dataset_io.write_chunk(out, batch_index, rows, stats)
    return batch_index, rows, stats


def generate_dataset(cfg: GenerateConfig, out: str | Path, *, shard: tuple[int, int] = (0, 1),
                     formats: tuple[str, ...] = (), overwrite: bool = False, progress: bool = True,
                     inputs: tuple = ()) -> dict:
    """Generate (or resume) the dataset of ``cfg`` into ``out``; returns the summary.

    ``inputs`` (e.g. the config file) are paths ``--overwrite`` must never delete. The folder
    is locked for the whole run (``data_gen.output_dir.output_lock``): a second run into it is refused.
    """
    out = Path(out)
    for fmt in formats:
        if fmt not in ("parquet", "jsonl", "pairwise"):
            raise ValueError(f"unknown --format {fmt!r} (known: parquet, jsonl, pairwise)")
    with output_lock(out, "pldpo generate", "--out"):
        prepare_output_dir(out, cfg, {"shard": list(shard)}, overwrite, inputs)
        return _generate_locked(cfg, out, shard, formats, progress)


def _make_batches(cfg: GenerateConfig, out: Path, todo: list[int], progress: bool) -> dict[int, tuple[list, dict]]:
    """Generate and write the chunks of ``todo`` (in worker processes when ``cfg.workers`` > 1); {batch: (rows,
    stats)} of what was made, the rows as written (the dataset is assembled from them, not re-read)."""
    bar = None
    if progress:
        total = sum(min(cfg.batch_size, cfg.num_samples - b * cfg.batch_size) for b in todo)
        bar = tqdm(total=total, unit="sample", desc="generate", smoothing=0.1)
    jobs = [(cfg, out, b) for b in todo]
    if cfg.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(jobs)), mp_context=get_context("fork"),
                                 initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
            results = list(_tick(pool.map(_run_batch, jobs), bar))
    else:
        results = list(_tick(map(_run_batch, jobs), bar))
    if bar is not None:
        bar.close()
    return {b: (rows, stats) for b, rows, stats in results}


def _tick(results, bar):
    for item in results:
        if bar is not None:
            bar.update(len(item[1]))
        yield item


def _save_all(rows: list[dict], out: Path, formats: tuple[str, ...], progress: bool) -> None:
    """The dataset and its exports, with the datasets progress bars off under ``--no-progress``."""
    quiet = not progress and datasets.is_progress_bar_enabled()
    if quiet:
        datasets.disable_progress_bars()
    try:
        ds = dataset_io.rows_to_dataset(rows)
        dataset_io.save_dataset(ds, out)
        dataset_io.export(ds, out, list(formats))
    finally:
        if quiet:
            datasets.enable_progress_bars()


def _generate_locked(cfg: GenerateConfig, out: Path, shard: tuple[int, int], formats: tuple[str, ...],
                     progress: bool) -> dict:
    num_batches = -(-cfg.num_samples // cfg.batch_size)
    mine = [b for b in range(num_batches) if b % shard[1] == shard[0]]
    todo = [b for b in mine if not dataset_io.chunk_done(out, b)]
    t0 = time.perf_counter()
    made = _make_batches(cfg, out, todo, progress)
    gen_seconds = time.perf_counter() - t0
    rows, stats = [], Counter()
    for b in mine:  # this run's batches as made, the resumed ones from their chunks
        r, st = made[b] if b in made else dataset_io.read_chunk(out, b)
        rows.extend(r)
        stats.update(st)
    checked, rows_checked = label_check_rows(rows)
    checks = _beside(lambda: checks_to_json(consistency_checks(checked)), lambda: _save_all(rows, out, formats, progress),
                     forked=cfg.workers > 1)
    summary = summarise(cfg, stats, shard=shard, resumed_batches=len(mine) - len(todo),
                        generated_samples=sum(len(r) for r, _ in made.values()), generate_seconds=gen_seconds,
                        wall_seconds=time.perf_counter() - t0)
    summary["label_checks_rows"], summary["label_checks"] = rows_checked, checks  # the dataset card's checks
    dataset_io.atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def _beside(compute, work, forked: bool):
    """``compute()`` (a JSON-able result) while ``work()`` runs: in a forked child (sharing the parent's memory
    as it is) when ``forked`` and the platform forks, else one after the other.  An error in either is raised
    here; the child's as a RuntimeError carrying its message."""
    if not forked or not hasattr(os, "fork"):
        result = compute()
        work()
        return result
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: compute, send, exit without running the parent's cleanup
        code = 0
        try:
            os.close(read_end)
            try:
                payload = {"ok": compute()}
            except BaseException as exc:  # noqa: BLE001  (sent to the parent, which raises it)
                payload, code = {"error": f"{type(exc).__name__}: {exc}"}, 1
            with os.fdopen(write_end, "w") as pipe:
                json.dump(payload, pipe)
        finally:
            os._exit(code)
    os.close(write_end)
    try:
        work()
    finally:
        with os.fdopen(read_end) as pipe:
            text = pipe.read()
        os.waitpid(pid, 0)
    payload = json.loads(text) if text else {"error": "the child process ended without a result"}
    if "error" in payload:
        raise RuntimeError(f"label checks failed: {payload['error']}")
    return payload["ok"]


def summarise(cfg: GenerateConfig, stats: Counter, **extra) -> dict:
    """Run summary: scene-type shares, K distribution, discards, risk statistics."""
    n = max(stats.get("samples", 0), 1)
    requested = dict(zip(SCENE_TYPES, cfg.shares()))
    k_dist = {k.split(":")[1]: v for k, v in sorted(stats.items()) if k.startswith("k:")}
    rank_means = []
    rank = 0
    while stats.get(f"rejected_count:{rank}"):
        rank_means.append(round(stats[f"rejected_risk_sum:{rank}"] / stats[f"rejected_count:{rank}"], 4))
        rank += 1
    n_rej = max(sum(stats.get(f"level:{lv}", 0) for lv in LEVELS), 1)
    gen_s = extra.get("generate_seconds", 0.0)
    return {
        "samples": stats.get("samples", 0),
        "scene_type_share": {t: round(stats.get(f"type:{t}", 0) / n, 4) for t in SCENE_TYPES},
        "scene_type_requested": {t: round(v, 4) for t, v in requested.items()},
        "k_distribution": k_dist,
        "short_of_k": stats.get("short_of_k", 0),
        "short_of_k_share": round(stats.get("short_of_k", 0) / n, 5),
        "discarded_candidates": stats.get("discarded_candidates", 0),
        "replaced_scenes": stats.get("replaced_scenes", 0),
        "dropped_samples": stats.get("dropped_samples", 0),
        "scene_redraws": stats.get("scene_redraws", 0),
        "type_mismatch_kept": stats.get("type_mismatch_kept", 0),
        "chosen_risk_mean": round(stats.get("chosen_risk_sum", 0.0) / n, 4),
        "rejected_risk_mean_by_rank": rank_means,
        "rejected_level_share": {lv: round(stats.get(f"level:{lv}", 0) / n_rej, 4) for lv in LEVELS},
        "rejected_family_count": {f: stats.get(f"family:{f}", 0) for f in FAMILIES},
        # rows whose rejected set lacks the scene type's characteristic mistake: it is the expert's action
        # (impossible: nothing to ignore), or it differs but is not riskier (missing)
        **{key: {t: stats.get(f"{key}:{t}", 0) for t in SCENE_TYPES if stats.get(f"{key}:{t}", 0)}
           for key in ("characteristic_impossible", "characteristic_missing")},
        # rows whose expert rollout decelerates harder than engine.HARD_DECEL (emergency stops)
        "expert_hard_brakes": stats.get("expert_hard_brakes", 0),
        "samples_per_second": round(extra.get("generated_samples", 0) / gen_s, 1) if gen_s > 0 else None,
        **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in extra.items()},
    }


def format_summary(summary: dict) -> str:
    """Human-readable summary printed by ``pldpo generate``."""
    share = summary["scene_type_share"]
    req = summary["scene_type_requested"]
    lines = [f"samples: {summary['samples']}  (shard {summary['shard'][0]}/{summary['shard'][1]}, "
             f"{summary['wall_seconds']} s wall, {summary['samples_per_second']} samples/s generating)",
             "scene types (got / requested): " + ", ".join(f"{t} {share[t]:.3f}/{req[t]:.3f}" for t in share),
             f"K distribution: {summary['k_distribution']}  short of K: {summary['short_of_k']} "
             f"({100 * summary['short_of_k_share']:.2f}%)",
             f"discarded candidates (not riskier than the expert): {summary['discarded_candidates']}; "
             f"replaced scenes: {summary['replaced_scenes']}; dropped: {summary['dropped_samples']}",
             f"risk: chosen mean {summary['chosen_risk_mean']}, rejected mean by rank "
             f"{summary['rejected_risk_mean_by_rank']}, levels {summary['rejected_level_share']}",
             f"families: {summary['rejected_family_count']}",
             f"characteristic mistake missing (by scene type): {summary.get('characteristic_missing', {})}, "
             f"impossible: {summary.get('characteristic_impossible', {})}; "
             f"expert emergency brakes (> 3.5 m/s²): {summary.get('expert_hard_brakes', 0)}"]
    if "label_checks" in summary:
        lines.append(format_checks(checks_from_json(summary["label_checks"]), summary.get("label_checks_rows", "")))
    return "\n".join(lines)
