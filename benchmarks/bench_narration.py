"""Median time per narration render for each text condition, over seeded random scenes.

    python benchmarks/bench_narration.py --scenes 10000

Scenes come from the small sampler below (every command, 0-12 actors of every kind, lights,
stop signs, weather), not from the simulator, so this measures the narration alone. Each
scene is rendered once per condition from its JSON dict (validation included) and timed
with ``time.perf_counter_ns``; the figure is the median [µs], with the 90th percentile and
the ratio to csn side by side. Floor: csn median <= 100 µs (the method's paper claims < 1 ms).
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import time

from data_gen.narration import CONDITIONS, NoiseConfig, render
from data_gen.schema.scene import ACTOR_KINDS, COMMANDS, validate_scene

CSN_FLOOR_US = 100.0  # [µs] required csn median


def sample_scene(rng: random.Random, i: int) -> dict:
    """One random DESIGN §6 scene (ego frame, m and m/s)."""
    limit = rng.choice((8.3, 11.1, 13.9, 16.7))
    state = rng.choice(("red", "yellow", "green", "none", "none"))
    stop_sign = state == "none" and rng.random() < 0.2
    has_signal = state != "none" or stop_sign
    actors = []
    for k in range(rng.randint(0, 12)):
        kind = rng.choice(ACTOR_KINDS)
        speed = {"vehicle": 12.0, "pedestrian": 1.8, "bicycle": 6.0, "static": 0.0}[kind] * rng.random()
        heading = rng.uniform(-3.1416, 3.1416)
        actors.append({"id": k, "kind": kind, "x": rng.uniform(-20, 60), "y": rng.uniform(-18, 18),
                       "vx": speed * math.cos(heading), "vy": speed * math.sin(heading)})
    return {
        "schema": 1,
        "id": f"bench-{i:06d}",
        "ego": {"speed": rng.uniform(0, 1.3 * limit), "yaw_rate": rng.uniform(-0.3, 0.3), "speed_limit": limit},
        "command": rng.choice(COMMANDS),
        "road": {"junction_ahead_m": rng.choice((None, rng.uniform(0, 60))), "in_junction": rng.random() < 0.1,
                 "lanes_left_open": rng.random() < 0.5, "lanes_right_open": rng.random() < 0.5,
                 "curvature": rng.choice((0.0, rng.uniform(-0.05, 0.05)))},
        "signal": {"state": state, "elapsed_s": rng.uniform(0, 20) if has_signal else None,
                   "distance_m": rng.uniform(0, 50) if has_signal else None, "stop_sign": stop_sign},
        "weather": {"precipitation": rng.choice((0, 0, 50, 90)), "fog_density": rng.choice((0, 0, 40)),
                    "wetness": rng.choice((0, 0, 60)), "sun_altitude_deg": rng.choice((45, 10, -20))},
        "actors": actors,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=10_000, help="number of sampled scenes (>= 10000 for the floor)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    scenes = [sample_scene(rng, i) for i in range(args.scenes)]
    for s in scenes[:100]:
        validate_scene(s)
    rows = {}
    noise = NoiseConfig(distance_sigma_m=1.0, speed_noise_pct=10.0, miss_rate=0.1, seed=1)
    cases = [(c, None) for c in CONDITIONS] + [("csn", noise)]
    clock = time.perf_counter_ns
    for cond, nz in cases:
        for s in scenes[:200]:  # warm-up
            render(s, cond, noise=nz)
        times = []
        for s in scenes:
            t0 = clock()
            render(s, cond, noise=nz)
            times.append(clock() - t0)
        times.sort()
        rows[cond + ("+noise" if nz else "")] = (statistics.median(times) / 1e3, times[int(0.9 * len(times))] / 1e3)
    csn = rows["csn"][0]
    mean_actors = sum(len(s["actors"]) for s in scenes) / len(scenes)
    print(f"narration render time over {len(scenes)} scenes (mean {mean_actors:.1f} actors), Python {sys.version.split()[0]}")
    print(f"{'condition':<12} {'median µs':>10} {'p90 µs':>8} {'/ csn':>7}")
    for name, (med, p90) in rows.items():
        print(f"{name:<12} {med:>10.1f} {p90:>8.1f} {med / csn:>7.2f}")
    ok = csn <= CSN_FLOOR_US
    print(f"csn median {csn:.1f} µs {'<=' if ok else '>'} floor {CSN_FLOOR_US:.0f} µs: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
