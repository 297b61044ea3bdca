"""Benchmark: generate the paper-size dataset (51,124 samples, 67 routes, town01).

Prints wall time and samples/min, measured end to end (generation on all workers, dataset
assembly and save), and the CPU seconds spent (this process + its workers) with the wall
time that CPU work needs on idle cores: a shared machine's load shows as wall >> cpu/workers.
Floor on a 2-core CPU machine: <= 120 s wall.

    python benchmarks/generate_paper_size.py --out runs/bench-paper [--workers 2] [--num-samples 51124]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import time

from data_gen.generation.generate import format_summary, generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo_core.config import load_config

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "data", "town01.yaml")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench-paper")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--num-samples", type=int, default=51124)
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    cfg = load_config(GenerateConfig, CONFIG, [f"workers={args.workers}", f"num_samples={args.num_samples}"])
    t0 = time.perf_counter()
    summary = generate_dataset(cfg, args.out, progress=False)
    wall = time.perf_counter() - t0
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum(u.ru_utime + u.ru_stime for u in usage)
    print(format_summary(summary))
    print(f"paper-size generation: {summary['samples']} samples, {wall:.1f} s wall, "
          f"{60.0 * summary['samples'] / wall:,.0f} samples/min, workers={args.workers}")
    print(f"cpu: {cpu:.1f} s in all processes ({1000.0 * cpu / max(summary['samples'], 1):.2f} ms per sample); "
          f"load average during the run: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
