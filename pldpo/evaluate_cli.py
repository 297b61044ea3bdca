"""Evaluate driving policies: offline ranking checks per text condition, closed-loop routes.

Closed loop, the references (CPU, seconds):

    pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --agent expert --repetitions 1 --out runs/eval/expert
    pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --agent noop --repetitions 1 --out runs/eval/noop
    pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --agent ignore_hazards --repetitions 1 \
        --plot --out runs/eval/blind        # + runs/eval/blind/routes/*.png, one picture per route

A trained policy (base + adapter), or the paper's ten configurations (or a subset):

    pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --agent policy --model runs/demo/tiny_model \\
        --adapter runs/demo/pldpo/adapter --condition csn --safety semantic --repetitions 1 --out runs/eval/policy
    pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --model runs/demo/tiny_model \\
        --adapter runs/demo/pldpo/adapter --configurations all --repetitions 1 --out runs/eval/table

Offline (held-out split of the training data, re-rendered per condition):

    pldpo evaluate offline --model runs/demo/tiny_model --adapter runs/demo/pldpo/adapter \\
        --data runs/demo/data --conditions template,flat,csn --out runs/eval/offline

Outputs: closed loop writes results.json (one row per configuration: config, ds_mean,
ds_ci_low, ds_ci_high, rc_mean, is_mean, n, interventions, per-route rows), results.md,
ds.png and decomposition.png, interventions.json and the resolved suite.yaml; offline
writes offline.json and offline.md. ``--model`` defaults to the adapter's base model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data_gen.config_io import atomic_write_text
from data_gen.vocab import PROMPT_CONDITIONS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="mode", metavar="MODE", required=True)

    off = sub.add_parser("offline", help="ranking metrics of the implicit reward per text condition",
                         description="Ranking metrics of the implicit reward per text condition and scene type.")
    _model_args(off)
    off.add_argument("--data", required=True, help="preference dataset directory (needs the scene column)")
    off.add_argument("--conditions", default="template,flat,csn", help="comma list of template,flat,csn")
    off.add_argument("--eval-fraction", type=float, default=0.05,
                     help="the trainer's held-out share (data.eval_fraction), in [0, 1]; 0 = every row "
                          "(the split is keyed by the prompt, the same for every training stage)")
    off.add_argument("--max-samples", type=int, default=None, help="evaluate at most this many rows")
    off.add_argument("--max-length", type=int, default=1024, help="token budget of prompt + candidates")
    off.add_argument("--batch-size", type=int, default=8)
    _noise_args(off)
    off.add_argument("--out", required=True, help="output directory (offline.json, offline.md)")

    cl = sub.add_parser("closed-loop", help="drive a suite of routes, Leaderboard scores",
                        description="Drive a route suite in the built-in simulator; DS, RC, IS with 95 % CIs.")
    cl.add_argument("--suite", default="configs/eval/paper16.yaml", help="suite YAML (pldpo.closed_loop.EvalSuite)")
    cl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a suite field, e.g. --set blocked_time_s=20")
    cl.add_argument("--agent", choices=("expert", "noop", "straight", "ignore_hazards", "policy"), default="policy",
                    help="policy (a model), or a reference: expert, noop, straight (constant heading and speed), "
                         "ignore_hazards (the expert blind to leaders, crossers and lights)")
    _model_args(cl)
    cl.add_argument("--condition", default="csn", choices=PROMPT_CONDITIONS,
                    help="prompt text condition of --agent policy")
    cl.add_argument("--safety", default="none", choices=("none", "semantic", "ttc"),
                    help="runtime safety layer of --agent policy")
    cl.add_argument("--passive-clamp", action="store_true", help="also clamp steer ≤ 0.8, throttle ≤ 0.9")
    cl.add_argument("--configurations", nargs="?", const="all", default=None,
                    help="run the paper's configurations: 'all' or a comma list of ids "
                         "(base, base+csn, base+flat, base+semantic, pldpo, pldpo+ttc, pldpo+semantic, "
                         "pldpo+csn, pldpo+csn+semantic, pldpo+flat)")
    cl.add_argument("--repetitions", type=int, default=None, help="repetitions with distinct seeds (default: suite)")
    cl.add_argument("--routes", default=None, help="comma list of route names (default: all)")
    cl.add_argument("--max-new-tokens", type=int, default=96, help="generation budget of one action")
    cl.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    cl.add_argument("--plot", action="store_true",
                    help="also write a top-down picture per route run into OUT/routes/ (lanes, route, ego speed, "
                         "actors, infractions, takeovers)")
    cl.add_argument("--no-progress", action="store_true", help="no progress bar")
    _noise_args(cl)
    cl.add_argument("--out", required=True, help="output directory")


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="base model directory (default: the adapter's base model)")
    p.add_argument("--adapter", default=None, help="trained LoRA adapter directory")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    p.add_argument("--device", default=None, help="torch device (default: cpu)")


def _noise_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--noise-distance", type=float, default=None, help="perception noise: distance σ [m]")
    p.add_argument("--noise-speed", type=float, default=None, help="perception noise: speed ± [%%]")
    p.add_argument("--noise-miss", type=float, default=None, help="perception noise: actor miss rate")
    p.add_argument("--noise-seed", type=int, default=0, help="perception noise seed")


def _base_model(args) -> str:
    """--model, else the adapter's base model; each checked to be loadable from here (pldpo.inputs)."""
    from pldpo.inputs import adapter_base_model, check_model_dir

    base = adapter_base_model(args.adapter) if args.adapter else None
    if args.model:
        check_model_dir(args.model, "--model", need_tokenizer=True)
        return args.model
    if base:
        check_model_dir(base, f"the base model of --adapter {args.adapter}", need_tokenizer=True)
        return base
    raise ValueError("give --model (the base model directory) or an --adapter that names its base model")


def _load(args, need_adapter: bool):
    from pldpo.model import load_policy

    if need_adapter and not args.adapter:
        raise ValueError("this evaluation needs the trained adapter: give --adapter DIR")
    return load_policy(_base_model(args), adapter_dir=args.adapter, dtype=args.dtype, device=args.device)


def run(args: argparse.Namespace) -> int:
    if args.mode == "offline":
        return _run_offline(args)
    return _run_closed_loop(args)


def _run_offline(args) -> int:
    from pldpo.offline_eval import (
        OfflineEvalSpec,
        check_eval_fraction,
        evaluate_offline,
        format_offline_markdown,
        load_eval_rows,
    )

    check_eval_fraction(args.eval_fraction or None, "--eval-fraction")
    _base_model(args)  # model and adapter paths are checked before the data is read
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    spec = OfflineEvalSpec(conditions=conditions, max_length=args.max_length, batch_size=args.batch_size,
                           noise_distance_sigma=args.noise_distance or 0.0, noise_speed_pct=args.noise_speed or 0.0,
                           noise_miss_rate=args.noise_miss or 0.0, noise_seed=args.noise_seed)
    spec.noise()  # validate before loading anything
    rows = load_eval_rows(args.data, eval_fraction=args.eval_fraction if args.eval_fraction > 0 else None,
                          max_rows=args.max_samples)
    model, tok = _load(args, need_adapter=False)
    report = evaluate_offline(model, tok, rows, spec, progress=True)
    report["model"], report["adapter"], report["data"] = _base_model(args), args.adapter, str(args.data)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "offline.json", json.dumps(report, indent=2) + "\n")
    md = format_offline_markdown(report)
    atomic_write_text(out / "offline.md", md)
    print(md)
    print(f"wrote {out / 'offline.json'} and {out / 'offline.md'}")
    return 0


def _noise_config(args):
    from data_gen.narration import NoiseConfig

    given = any(v is not None for v in (args.noise_distance, args.noise_speed, args.noise_miss))
    if not given:
        return None  # PolicyAgent's csn+noise default (σ 1 m, ±10 %, 10 % missed)
    cfg = NoiseConfig(distance_sigma_m=args.noise_distance or 0.0, speed_noise_pct=args.noise_speed or 0.0,
                      miss_rate=args.noise_miss or 0.0, seed=args.noise_seed)
    problems = cfg.check()
    if problems:
        raise ValueError("invalid perception noise: " + "; ".join(problems))
    return cfg


def _run_closed_loop(args) -> int:
    from data_gen.config_io import save_config
    from pldpo.agents import (
        ExpertAgent,
        IgnoreHazardsAgent,
        LMGenerator,
        NoopAgent,
        PolicyAgent,
        StraightAgent,
    )
    from pldpo.closed_loop import load_suite, run_suite
    from pldpo.experiments import (
        result_row,
        run_configurations,
        select_configurations,
        write_experiment_outputs,
    )
    from pldpo.safety import SupervisorConfig

    suite = load_suite(args.suite, args.set)
    if args.repetitions is not None and args.repetitions < 1:
        raise ValueError(f"--repetitions must be >= 1, got {args.repetitions}")
    routes = [r.strip() for r in args.routes.split(",")] if args.routes else None
    noise = _noise_config(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(suite, out / "suite.yaml")
    progress = not args.no_progress
    log: dict = {}
    if args.configurations is not None and args.plot:
        raise ValueError("--plot draws the routes of one agent; run it without --configurations "
                         "(e.g. --agent policy --adapter DIR --condition csn --plot)")
    drives: list | None = [] if args.plot else None
    if args.configurations is not None:
        configs = select_configurations(args.configurations)
        model, tok = _load(args, need_adapter=any(c.adapter for c in configs))

        def factory(adapter: bool):
            return LMGenerator(model, tok, use_adapter=adapter, max_new_tokens=args.max_new_tokens)

        rows = run_configurations(suite, configs, factory, repetitions=args.repetitions, noise=noise, routes=routes,
                                  progress=progress, log=log)
        title = f"Closed-loop evaluation: {suite.name}, {len(configs)} configurations"
    else:
        sup_cfg = SupervisorConfig(passive_clamp=args.passive_clamp)
        if args.agent == "expert":
            agent, safety, name = ExpertAgent(), "none", "expert"
        elif args.agent == "noop":
            agent, safety, name = NoopAgent(), "none", "noop"
        elif args.agent == "straight":
            agent, safety, name = StraightAgent(), "none", "straight"
        elif args.agent == "ignore_hazards":
            agent, safety, name = IgnoreHazardsAgent(), "none", "ignore_hazards"
        else:
            model, tok = _load(args, need_adapter=False)
            gen = LMGenerator(model, tok, use_adapter=args.adapter is not None, max_new_tokens=args.max_new_tokens)
            agent, safety = PolicyAgent(gen, args.condition, noise=noise), args.safety
            name = ("pldpo" if args.adapter else "base") + ("" if args.condition == "template" else f"+{args.condition}")
            name += "" if safety == "none" else f"+{safety}"
            agent.name = name
        run_log: list = []
        results = run_suite(suite, agent, repetitions=args.repetitions, safety=safety, routes=routes,
                            supervisor_config=sup_cfg, progress=progress, log=run_log, drives=drives)
        log[name] = run_log
        rows = [result_row(name, results, suite, label=args.agent)]
        title = f"Closed-loop evaluation: {suite.name}, agent {name}"
    paths = write_experiment_outputs(rows, out, title=title, plots=not args.no_plots)
    if drives:
        from pldpo.route_plot import write_route_plots

        pictures = write_route_plots(drives, out / "routes", prefix=name)
        paths["routes"] = out / "routes"
        print(f"wrote {len(pictures)} route pictures to {out / 'routes'}")
    atomic_write_text(out / "interventions.json", json.dumps(log, indent=1) + "\n")
    print(paths["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0
