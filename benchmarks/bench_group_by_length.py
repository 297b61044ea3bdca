"""Throughput of `train.group_by_length` against the plain epoch permutation, side by side.

    python benchmarks/bench_group_by_length.py --model runs/demo/tiny_model/model --data runs/demo/data

Runs the same pretraining (configs/train/pretrain_tiny_cpu.yaml, rows in template / flat / csn
text, so prompt lengths differ about 2x) twice *at the same time*, one process per setting
with one CPU thread each, so both see the same machine load; prints the samples/s of each (the
median of the trainer's `train/samples_per_s` over its logging windows: a grouped run's windows
differ in length by design, and whichever run ends first leaves the other the machine) and their
ratio. On a shared machine read the ratio, not the absolute numbers.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from pretrain_bench import logged_samples_per_s, pretrain_command, pretrain_parser


def main() -> None:
    a = pretrain_parser(__doc__, "runs/bench-group-by-length", 150).parse_args()
    procs = {}
    for grouped in (False, True):
        run = Path(a.out) / ("grouped" if grouped else "plain")
        procs[grouped] = (run, subprocess.Popen(
            pretrain_command(a.model, a.data, run, a.steps, a.batch_size, "train.cpu_threads=1",
                             f"train.group_by_length={str(grouped).lower()}"),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    rate = {}
    for grouped, (run, proc) in procs.items():
        if proc.wait() != 0:
            raise SystemExit(f"training run {run} failed (exit {proc.returncode}); rerun it by hand to see why")
        rate[grouped] = logged_samples_per_s(run)
    print("| batching | samples/s |\n|---|---:|")
    print(f"| epoch permutation | {rate[False]:.1f} |\n| group_by_length | {rate[True]:.1f} |")
    print(f"group_by_length / permutation: {rate[True] / rate[False]:.2f}x")


if __name__ == "__main__":
    main()
