"""Closed-loop cost of a text policy: the HF generation loop against the plain-tensor greedy decoder, side by side.

    python benchmarks/bench_closed_loop.py --model runs/demo/pretrain/merged \
        [--adapter DIR] [--condition csn] [--length 100] [--repetitions 5] [--decoders hf,fast] \
        [--configurations base,base+csn,base+flat,base+semantic]

Drives one policy over ``configs/eval/paper16.yaml`` (every route cut to ``--length`` m, ``--repetitions``
seeds each) once per decoder (``pldpo.policy.generate_texts(decoder=...)``) in one process, and
prints for each: wall seconds, queries, prompts, ms per prompt, drive-metres per second, the share of the
wall time spent in the generator, and the ratio to the first decoder; then whether both decoders drove the
same runs (same route results). ``--configurations`` also times the experiment's way (the listed
configurations of one model stepped together, their queries decoded in one batch,
``pldpo.evaluation.closed_loop.run_lanes``) against one configuration after another, both with the fast
decoder. Torch threads: all cores unless ``--threads``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from pldpo.evaluation.agents import LMGenerator, PolicyAgent
from pldpo.evaluation.closed_loop import cut_routes, load_suite, run_suite
from pldpo.evaluation.comparisons import run_configurations, select_configurations
from pldpo.policy import load_policy

SUITE = Path(__file__).resolve().parents[1] / "pldpo" / "configs" / "eval" / "paper16.yaml"


class TimedGenerator:
    """An LMGenerator that counts its calls and prompts and the seconds spent in them."""

    def __init__(self, inner: LMGenerator):
        self.inner, self.calls, self.prompts, self.seconds = inner, 0, 0, 0.0

    def __call__(self, prompts: list[str]) -> list[str]:
        t = time.perf_counter()
        out = self.inner(prompts)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        self.prompts += len(prompts)
        return out


def drive_metres(results, suite) -> float:
    """Metres driven along the routes: Σ RC / 100 · route length."""
    length = {r.name: r.length_m for r in suite.routes}
    return sum(r.rc / 100.0 * length[r.route] for r in results)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="model folder (e.g. the demo's runs/demo/pretrain/merged)")
    ap.add_argument("--adapter", default=None, help="LoRA adapter folder (default: the model alone)")
    ap.add_argument("--condition", default="csn")
    ap.add_argument("--length", type=float, default=100.0, help="route length [m]")
    ap.add_argument("--repetitions", type=int, default=5)
    ap.add_argument("--decoders", default="hf,fast")
    ap.add_argument("--configurations", default="", help="also time these configurations together vs one by one")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    suite = load_suite(str(SUITE), [f"repetitions={args.repetitions}"])
    suite = cut_routes(suite, args.length)
    model, tok = load_policy(args.model, adapter_dir=args.adapter, dtype="float32")
    print(f"{suite.name}: {len(suite.routes)} routes x {args.repetitions} repetitions, {args.length:.0f} m, "
          f"condition {args.condition}, {torch.get_num_threads()} threads")
    print(f"{'decoder':>8} {'wall s':>8} {'queries':>8} {'prompts':>8} {'ms/prompt':>10} {'drive-m/s':>10} "
          f"{'in gen':>7} {'speed-up':>9}")
    first = None
    results_of = {}
    for decoder in args.decoders.split(","):
        gen = TimedGenerator(LMGenerator(model, tok, decoder=decoder))
        t = time.perf_counter()
        results = run_suite(suite, PolicyAgent(gen, args.condition))
        wall = time.perf_counter() - t
        first = first or wall
        results_of[decoder] = [r.to_dict() for r in results]
        print(f"{decoder:>8} {wall:8.1f} {gen.calls:8d} {gen.prompts:8d} {1000 * wall / max(gen.prompts, 1):10.2f} "
              f"{drive_metres(results, suite) / wall:10.1f} {gen.seconds / wall:7.0%} {first / wall:8.2f}x")
    names = list(results_of)
    if len(names) > 1:
        same = all(results_of[n] == results_of[names[0]] for n in names[1:])
        print(f"same route results for {', '.join(names)}: {'yes' if same else 'no'}")
    if args.configurations:
        configs = select_configurations(args.configurations)
        gens: dict = {}

        def factory(use: bool):
            gens[use] = TimedGenerator(LMGenerator(model, tok, use_adapter=use))
            return gens[use]

        t = time.perf_counter()
        for cfg in configs:
            run_configurations(suite, [cfg], factory)
        apart = time.perf_counter() - t
        t = time.perf_counter()
        run_configurations(suite, configs, factory)
        together = time.perf_counter() - t
        print(f"{len(configs)} configurations ({args.configurations}), fast decoder: one after another "
              f"{apart:.1f} s, stepped together {together:.1f} s ({apart / together:.2f}x)")


if __name__ == "__main__":
    main()
