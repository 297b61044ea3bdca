"""Profile ``pldpo collect`` beside ``pldpo generate`` of the same size: samples/s of each and CPU seconds of
collection's parts (cProfile on the process-time clock).

Parts: the policy's greedy driving queries (every 0.5 s on every route), its sampling at the branch points,
taking the branch points (classifying every run's state), ranking them (the expert and perturbation plans,
the rollouts, risk), narration, row assembly, the world's steps between queries, and writing. The profiler
inflates every part; the two samples/s figures are measured without it, one run after the other.

    python benchmarks/profile_collection.py --policy runs/experiment/pretrain/model [--num-samples 256]
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import tempfile
import time
from pathlib import Path

import torch
from profile_generation import cumulative, from_caller  # this folder: the scripts run as files

from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo.collection.collect import collect_dataset
from pldpo.collection.config import CollectConfig
from pldpo_core.config import load_config

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "data", "town01.yaml")


def parts(stats: dict) -> dict[str, float]:
    """CPU seconds [s] per part from ``pstats.Stats(...).stats``."""
    def cum(name: str, file: str) -> float:
        return cumulative(stats, name, file)

    return {
        "policy: greedy driving queries": cum("__call__", "agents.py"),
        "policy: samples at the branch points": cum("sample", "collect.py"),
        "taking the branch points (classify every run)": cum("due", "collect.py"),
        "ranking: plans, rollouts, risk": cum("rank_branch_points", "on_policy.py"),
        "narration (prompt text, twice a row)": cum("render", "core.py"),
        "row assembly (without its narration)": cum("make_row", "batches.py") - from_caller(stats, "render", "core.py",
                                                                                                     "make_row"),
        "world steps between queries": cum("step", "route_drive.py"),
        "writing (chunks, dataset, card figures)": cum("write_chunk", "dataset_io.py")
        + cum("save_dataset", "dataset_io.py"),
    }


def _timed(fn, *args, **kw) -> float:
    t0 = time.perf_counter()
    fn(*args, **kw)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a model folder or training run (pldpo collect --policy)")
    parser.add_argument("--num-samples", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("overrides", nargs="*", help="collect settings, e.g. runs=32 hazard_every_s=0.5")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = args.num_samples
    cfg = load_config(GenerateConfig, CONFIG, ["workers=1", f"num_samples={n}", f"batch_size={n}"])
    ccfg = load_config(CollectConfig, None, args.overrides)
    with tempfile.TemporaryDirectory() as tmp:
        gen_s = _timed(generate_dataset, cfg, Path(tmp) / "gen", progress=False)
        col_s = _timed(collect_dataset, cfg, ccfg, args.policy, Path(tmp) / "col", progress=False)
        shutil.rmtree(Path(tmp) / "col")
        profile = cProfile.Profile(time.process_time)
        t0 = time.process_time()
        profile.runcall(collect_dataset, cfg, ccfg, args.policy, Path(tmp) / "col", progress=False)
        total = time.process_time() - t0
    print(f"{n} samples: generate {n / gen_s:.1f} samples/s, collect {n / col_s:.2f} samples/s "
          f"({gen_s / col_s:.4f}x); {args.threads} torch thread(s)")
    print(f"collection profiled: {total:.2f} s CPU")
    for name, seconds in parts(pstats.Stats(profile).stats).items():
        print(f"{name:48s} {seconds:6.2f} s")


if __name__ == "__main__":
    main()
