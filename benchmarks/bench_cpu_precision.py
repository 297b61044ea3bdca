"""CPU pretraining throughput: fp32 against bf16 autocast, one against two torch threads.

    python benchmarks/bench_cpu_precision.py --model runs/demo/tiny_model/model --data runs/demo/data/dataset

Runs the demo's pretraining (configs/train/pretrain_tiny_cpu.yaml) for ``--steps`` steps in every
setting of ``train.bf16`` × ``train.cpu_threads``, one run after the other and the whole round
``--repeats`` times (settings interleaved, so a change in machine load touches all of them), and
prints each setting's samples/s (median of the trainer's ``train/samples_per_s`` windows, then
the median over repeats) and its ratio to fp32 with one thread. Settings are timed one at a time
because the thread count is what is measured: run it on an otherwise idle machine and read the
ratios. bf16 autocast is fast only on CPUs with bf16 matrix units (AMX or AVX512-BF16, see
``lscpu``); elsewhere it is emulated and slower.
"""

from __future__ import annotations

import statistics
import subprocess
from pathlib import Path

from pretrain_bench import logged_samples_per_s, pretrain_command, pretrain_parser

SETTINGS = [(False, 1), (True, 1), (False, 2), (True, 2)]  # (bf16, cpu_threads)


def main() -> None:
    p = pretrain_parser(__doc__, "runs/bench-cpu-precision", 80)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    rates: dict[tuple[bool, int], list[float]] = {s: [] for s in SETTINGS}
    for rep in range(a.repeats):
        for bf16, threads in SETTINGS:
            run = Path(a.out) / f"bf16-{bf16}-threads-{threads}"
            subprocess.run(pretrain_command(a.model, a.data, run, a.steps, a.batch_size,
                                            f"train.bf16={str(bf16).lower()}", f"train.cpu_threads={threads}",
                                            "train.log_every=10"),
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            rates[(bf16, threads)].append(logged_samples_per_s(run, skip_first=True))
            print(f"round {rep + 1}: bf16={bf16} threads={threads}: {rates[(bf16, threads)][-1]:.1f} samples/s",
                  flush=True)
    base = statistics.median(rates[(False, 1)])
    print("\n| bf16 autocast | torch threads | samples/s | × fp32, 1 thread |\n|---|---:|---:|---:|")
    for bf16, threads in SETTINGS:
        r = statistics.median(rates[(bf16, threads)])
        print(f"| {'yes' if bf16 else 'no'} | {threads} | {r:.1f} | {r / base:.2f} |")


if __name__ == "__main__":
    main()
