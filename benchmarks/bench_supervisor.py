"""Per-step cost of the runtime safety supervisors (DESIGN §9; paper: < 0.1 ms per step).

    python benchmarks/bench_supervisor.py [--steps 20000]

Replays a synthetic closed-loop trace (straight driving, a left command before and inside
a junction, a stuck phase) through ``SemanticSupervisor.step`` and ``TTCMonitor.step``
(8 actors) and prints median / p99 µs per step, each call timed on its own with
``time.perf_counter_ns``, next to the floor of 20 µs and the paper's 100 µs.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time

from pldpo.safety import SemanticSupervisor, TTCMonitor

FLOOR_US = 20.0  # [µs] project floor, median per step
PAPER_US = 100.0  # [µs] paper claim


def synthetic_trace(steps: int, seed: int = 0) -> list[tuple]:
    rng = random.Random(seed)
    trace = []
    for t in range(steps):
        phase = (t // 200) % 4
        heading = {0: 0.0, 1: 0.0, 2: -40.0, 3: 0.0}[phase] + rng.gauss(0.0, 3.0)
        rad = math.radians(heading)
        wps = [(2.0 * k * math.cos(rad), -2.0 * k * math.sin(rad)) for k in range(1, 6)]
        command = "left" if phase in (1, 2) else "straight"
        in_junction = phase == 2
        speed = 0.0 if phase == 3 else 6.0 + rng.random()
        trace.append((wps, command, in_junction, 0.4, speed))
    return trace


def time_calls(fn, args_list) -> list[float]:
    out = []
    clock = time.perf_counter_ns
    for args in args_list:
        t0 = clock()
        fn(*args)
        out.append((clock() - t0) / 1e3)
    return out


def report(name: str, us: list[float]) -> float:
    us = sorted(us)
    med = statistics.median(us)
    p99 = us[int(0.99 * (len(us) - 1))]
    print(f"{name:<28s} median {med:6.2f} µs   p99 {p99:6.2f} µs   "
          f"floor/median {FLOOR_US / med:5.1f}x   paper/median {PAPER_US / med:6.1f}x")
    return med


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    args = parser.parse_args()
    trace = synthetic_trace(args.steps)
    sup = SemanticSupervisor()
    time_calls(sup.step, trace[:1000])  # warm-up
    sup.reset()
    med = report("SemanticSupervisor.step", time_calls(sup.step, trace))
    print(f"  interventions on the trace: {sup.summary()}")
    rng = random.Random(1)
    actors = [{"kind": "vehicle", "x": rng.uniform(-20, 50), "y": rng.uniform(-10, 10),
               "vx": rng.uniform(0, 10), "vy": 0.0} for _ in range(8)]
    mon = TTCMonitor()
    ttc_args = [(row[4], actors) for row in trace]
    report("TTCMonitor.step (8 actors)", time_calls(mon.step, ttc_args))
    print(f"floor {FLOOR_US:.0f} µs median: {'PASS' if med <= FLOOR_US else 'FAIL'}")
    return 0 if med <= FLOOR_US else 1


if __name__ == "__main__":
    raise SystemExit(main())
