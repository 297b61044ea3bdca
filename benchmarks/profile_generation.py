"""Profile a 1-worker generation: CPU seconds of each part (cProfile on the process-time clock).

Parts: the drive to the branch points, planning the expert and the perturbations, the rollouts,
risk scoring and acceptance, narration (prompt text), row assembly, chunk writing, and the
dataset assembly (read the chunks, save, label checks).  The profiler's own cost inflates every
part; compare two trees by running this in both, at the same time on the same machine.

    python benchmarks/profile_generation.py --out runs/profile-gen [--num-samples 3072]
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import time

from data_gen.generation.generate import generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo_core.config import load_config

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "data", "town01.yaml")


def cumulative(stats: dict, name: str, file: str) -> float:
    """CPU seconds [s] spent in function ``name`` of a file ending in ``file``, callees included."""
    return sum(v[3] for k, v in stats.items() if k[2] == name and k[0].endswith(file))


def from_caller(stats: dict, name: str, file: str, caller: str) -> float:
    """The part of :func:`cumulative` spent in calls from function ``caller``."""
    return sum(ct for k, v in stats.items() if k[2] == name and k[0].endswith(file)
               for ck, (_, _, _, ct) in v[4].items() if ck[2] == caller)


def parts(stats: dict) -> dict[str, float]:
    """CPU seconds [s] per part from ``pstats.Stats(...).stats``."""
    def cum(name: str, file: str) -> float:
        return cumulative(stats, name, file)

    return {
        "drive to the branch points": cum("draw_matching_scenes", "batches.py"),
        "expert and perturbation planning": (cum("draw_perturbations", "batches.py")
                                             + from_caller(stats, "plan", "expert.py", "_expert_round")),
        "rollouts": cum("rollout", "rollout.py"),
        "risk scoring and acceptance": sum(cum(f, "risk.py") for f in ("components", "severity", "level"))
        + cum("accept_riskier", "batches.py"),
        "narration (prompt text)": cum("render", "core.py"),
        "row assembly": cum("_collect", "batches.py") + cum("make_row", "batches.py") - cum("render", "core.py"),
        "chunk writing": cum("write_chunk", "dataset_io.py"),
        "dataset assembly, save, label checks": (cum("read_chunk", "dataset_io.py") + cum("_save_all", "generate.py")
                                                 + cum("label_check_rows", "label_checks.py")
                                                 + cum("consistency_checks", "label_checks.py")),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/profile-gen")
    parser.add_argument("--num-samples", type=int, default=3072)
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    cfg = load_config(GenerateConfig, CONFIG, ["workers=1", f"num_samples={args.num_samples}"])
    profile = cProfile.Profile(time.process_time)
    t0 = time.process_time()
    profile.runcall(generate_dataset, cfg, args.out, progress=False)
    total = time.process_time() - t0
    print(f"{args.num_samples} samples, {total:.2f} s CPU profiled")
    for name, seconds in parts(pstats.Stats(profile).stats).items():
        print(f"{name:40s} {seconds:6.2f} s")


if __name__ == "__main__":
    main()
