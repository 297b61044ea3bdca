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

Offline (the run's held-out split, re-rendered per condition). The settings come from the
training run's resolved config (``RUN/config.yaml``): ``data.path``, ``data.eval_fraction``,
``data.max_length``, ``loss.beta_by_scene``, ``model.use_chat_template`` and ``eval.*``
(``conditions``, ``batch_size``, ``noise``, ``max_samples``); KEY=VALUE pairs
override them:

    pldpo evaluate offline --run runs/demo/pldpo --out runs/eval/offline
    pldpo evaluate offline --run runs/demo/pldpo --out runs/eval/noisy eval.conditions=[csn] \\
        eval.noise.distance_sigma_m=1.0 eval.noise.speed_noise_pct=10 eval.noise.miss_rate=0.1

``--adapter DIR`` instead of ``--run`` reads the config of the run the adapter sits in (its
parent folder), or the defaults when there is none.

Outputs: closed loop writes results.json (one row per configuration: config, ds_mean,
ds_ci_low, ds_ci_high, rc_mean, is_mean, n, interventions, per-route rows), results.md,
ds.png and decomposition.png, interventions.json and the resolved suite.yaml; offline
writes offline.json and offline.md. ``--model`` defaults to the adapter's base model.
Overrides are KEY=VALUE pairs after the options (a suite field for closed loop, e.g.
``blocked_time_s=20``; a training-config field offline); ``--set KEY=VALUE`` is deprecated.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data_gen.narration import NoiseConfig
from data_gen.output_dir import claim_output_dir
from data_gen.schema.vocab import PROMPT_CONDITIONS, VISION_ONLY
from pldpo import CONFIGS
from pldpo.evaluation.route_plot import write_route_plots
from pldpo.safety import SupervisorConfig
from pldpo.training.config import load_train_config
from pldpo.training.inputs import (
    adapter_base_model,
    check_model_dir,
)
from pldpo_core.config import (
    add_override_arguments,
    atomic_write_text,
    override_args,
    save_config,
)

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="mode", metavar="MODE", required=True)

    off = sub.add_parser("offline", help="ranking metrics of the implicit reward per text condition",
                         description="Ranking metrics of the implicit reward per text condition and scene type; "
                                     "the settings are the training run's (RUN/config.yaml), KEY=VALUE overrides.")
    off.add_argument("--run", default=None, help="training run folder (train.output_dir): its config.yaml and adapter/")
    _model_args(off)
    off.add_argument("--out", required=True, help="output directory (offline.json, offline.md)")
    for flag in _OFFLINE_FLAGS:  # removed: the run's config holds these (a clear message, not argparse's)
        off.add_argument(flag, dest="removed_" + flag.strip("-").replace("-", "_"), default=None,
                         help=argparse.SUPPRESS)
    add_override_arguments(off, "run-config overrides, e.g. eval.conditions=[template,csn] data.eval_fraction=0")

    cl = sub.add_parser("closed-loop", help="drive a suite of routes, Leaderboard scores",
                        description="Drive a route suite in the built-in simulator; DS, RC, IS with 95 % CIs.")
    cl.add_argument("--suite", default=str(CONFIGS / "eval" / "paper16.yaml"),
                    help="suite YAML (pldpo.evaluation.closed_loop.EvalSuite; default: configs/eval/paper16.yaml)")
    cl.add_argument("--agent", choices=("expert", "noop", "straight", "ignore_hazards", "policy"), default="policy",
                    help="policy (a model), or a reference: expert, noop, straight (constant heading and speed), "
                         "ignore_hazards (the expert blind to leaders, crossers and lights)")
    _model_args(cl)
    cl.add_argument("--condition", default="csn", choices=(*PROMPT_CONDITIONS, VISION_ONLY),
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
    cl.add_argument("--route-length", type=float, default=None,
                    help="cut every route to at most this many metres (default: the suite's lengths)")
    cl.add_argument("--max-new-tokens", type=int, default=96, help="generation budget of one action")
    cl.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    cl.add_argument("--plot", action="store_true",
                    help="also write a top-down picture per route run into OUT/routes/ (lanes, route, ego speed, "
                         "actors, infractions, takeovers)")
    cl.add_argument("--no-progress", action="store_true", help="no progress bar")
    cl.add_argument("--chat-template", action="store_true",
                    help="prompts in the tokenizer's chat template (default: as the adapter's run was trained, "
                         "model.use_chat_template of its config.yaml)")
    _noise_args(cl)
    cl.add_argument("--out", required=True, help="output directory")
    add_override_arguments(cl, "suite overrides, e.g. blocked_time_s=20 repetitions=3")


#: ``evaluate offline`` flags that were copies of run-config fields -> the field to override instead.
_OFFLINE_FLAGS: dict[str, str] = {
    "--data": "data.path", "--conditions": "eval.conditions", "--eval-fraction": "data.eval_fraction",
    "--max-samples": "eval.max_samples", "--max-length": "data.max_length", "--batch-size": "eval.batch_size",
    "--noise-distance": "eval.noise.distance_sigma_m", "--noise-speed": "eval.noise.speed_noise_pct",
    "--noise-miss": "eval.noise.miss_rate", "--noise-seed": "eval.noise.seed",
}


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
    """--model, else the adapter's base model; each checked to be loadable from here (pldpo.training.inputs)."""

    base = adapter_base_model(args.adapter) if args.adapter else None
    if args.model:
        check_model_dir(args.model, "--model", need_tokenizer=True)
        return args.model
    if base:
        check_model_dir(base, f"the base model of --adapter {args.adapter}", need_tokenizer=True)
        return base
    raise ValueError("give --model (the base model directory) or an --adapter that names its base model")


def _load(args, need_adapter: bool):
    """(model, tokenizer, encoder, ref_encoder) of the evaluated policy (``pldpo.training.vision.load_vision_policy``);
    the encoders are None for a text-only policy."""
    from pldpo.policy import load_vision_policy  # start-up time (torch)

    if need_adapter and not args.adapter:
        raise ValueError("this evaluation needs the trained adapter: give --adapter DIR")
    return load_vision_policy(_base_model(args), args.adapter, dtype=args.dtype, device=args.device)


def _generator(model, tok, encoder, use_adapter: bool, max_new_tokens: int, chat: bool = False):
    """Greedy action texts from prompts (text policy) or prompts + scenes (vision policy: BEV prefix)."""
    from pldpo.evaluation.agents import LMGenerator  # start-up time (torch)
    from pldpo.policy import VisionLMGenerator  # start-up time (torch)

    kwargs = {"use_adapter": use_adapter, "max_new_tokens": max_new_tokens, "use_chat_template": chat}
    if encoder is None:
        return LMGenerator(model, tok, **kwargs)
    return VisionLMGenerator(model, tok, encoder, **kwargs)


def _uses_chat_template(args) -> bool:
    """``--chat-template``, else the ``model.use_chat_template`` of the adapter's run (``config.yaml`` beside it)."""
    if args.chat_template:
        return True
    saved = Path(args.adapter).parent / "config.yaml" if args.adapter else None
    if saved is None or not saved.is_file():
        return False
    return load_train_config(saved).model.use_chat_template


def run(args: argparse.Namespace) -> int:
    if args.mode == "offline":
        return _run_offline(args)
    return _run_closed_loop(args)


def _legacy_offline_overrides(args) -> list[str]:
    """The removed ``evaluate offline`` flags as run-config overrides, each reported as deprecated."""
    import sys

    out = []
    for flag, key in _OFFLINE_FLAGS.items():
        value = getattr(args, "removed_" + flag.strip("-").replace("-", "_"))
        if value is None:
            continue
        if flag == "--conditions":
            value = "[" + value + "]"
        print(f"pldpo evaluate offline: {flag} is deprecated: the settings are the run's config; "
              f"give {key}={value} instead", file=sys.stderr)
        out.append(f"{key}={value}")
    return out


def offline_run_config(args):
    """(RunConfig, adapter dir or None) of ``evaluate offline``: ``--run``'s resolved config (else the config
    of the run ``--adapter`` sits in, else the defaults) with the command's KEY=VALUE overrides."""

    run = Path(args.run) if args.run else (Path(args.adapter).parent if args.adapter else None)
    if args.run and not (run / "config.yaml").is_file():
        raise ValueError(f"--run {run}: no config.yaml there (give a training run's train.output_dir)")
    path = run / "config.yaml" if run is not None and (run / "config.yaml").is_file() else None
    cfg = load_train_config(path, _legacy_offline_overrides(args) + override_args(args, "pldpo evaluate offline"))
    adapter = args.adapter
    if adapter is None and args.run and (run / "adapter").is_dir():
        adapter = str(run / "adapter")
    if adapter is None and args.run and not (run / "model").is_dir():  # never the bare base in the run's name
        raise ValueError(f"--run {run} holds no adapter/ (nor a pretrain model/): the run has not finished; "
                         f"evaluate a checkpoint with --adapter {run}/checkpoints/step-NNNNNN/adapter")
    if args.model is None and adapter is None:  # a pretrain run saved its full model; else the config's base
        args.model = str(run / "model") if args.run and (run / "model").is_dir() else cfg.model.name_or_path
    return cfg, adapter


def offline_spec(cfg):
    """The ``OfflineEvalSpec`` of a run config: the trainer's β, length budget and chat template, ``eval.*``."""
    from pldpo.evaluation.offline_eval import OfflineEvalSpec  # start-up time (torch)

    e = cfg.eval
    return OfflineEvalSpec(conditions=list(e.conditions), beta_by_scene=dict(cfg.loss.beta_by_scene),
                           max_length=cfg.data.max_length, batch_size=e.batch_size,
                           noise=e.noise, packed=cfg.train.packed,
                           use_chat_template=cfg.model.use_chat_template)


def _run_offline(args) -> int:
    cfg, args.adapter = offline_run_config(args)
    _base_model(args)  # model and adapter paths are checked before the data is read
    with claim_output_dir(args.out, "evaluate offline", inputs=[args.model, args.adapter, args.run, cfg.data.path]):
        return _offline_outputs(args, cfg)  # the folder is locked, and never a user's or an input


def _offline_outputs(args, cfg) -> int:
    from pldpo.evaluation.offline_eval import (  # start-up time (torch)
        evaluate_offline,
        format_offline_markdown,
        load_eval_rows,
    )

    spec = offline_spec(cfg)
    rows = load_eval_rows(cfg.data.path, eval_fraction=cfg.data.eval_fraction or None, max_rows=cfg.eval.max_samples)
    model, tok, encoder, ref_encoder = _load(args, need_adapter=False)
    report = evaluate_offline(model, tok, rows, spec, progress=True, encoder=encoder, ref_encoder=ref_encoder)
    report["model"], report["adapter"], report["data"] = _base_model(args), args.adapter, str(cfg.data.path)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "offline.json", json.dumps(report, indent=2) + "\n")
    md = format_offline_markdown(report)
    atomic_write_text(out / "offline.md", md)
    print(md)
    print(f"wrote {out / 'offline.json'} and {out / 'offline.md'}")
    return 0


def _noise_config(args):

    given = any(v is not None for v in (args.noise_distance, args.noise_speed, args.noise_miss))
    if not given:
        return None  # PolicyAgent's csn+noise default (σ 1 m, ±10 %, 10 % missed)
    cfg = NoiseConfig(distance_sigma_m=args.noise_distance or 0.0, speed_noise_pct=args.noise_speed or 0.0,
                      miss_rate=args.noise_miss or 0.0, seed=args.noise_seed)
    problems = cfg.check()
    if problems:
        raise ValueError("invalid perception noise: " + "; ".join(problems))
    return cfg


_REFERENCE_AGENTS = ("expert", "noop", "straight", "ignore_hazards")


def _named_agent(args, noise):
    """(agent, safety, name) of ``--agent``: a reference agent, or the policy under ``--condition``."""
    from pldpo.evaluation.agents import (  # start-up time (torch)
        ExpertAgent,
        IgnoreHazardsAgent,
        NoopAgent,
        PolicyAgent,
        StraightAgent,
    )

    references = dict(zip(_REFERENCE_AGENTS, (ExpertAgent, NoopAgent, StraightAgent, IgnoreHazardsAgent)))
    if args.agent in references:
        return references[args.agent](), "none", args.agent
    model, tok, encoder, _ = _load(args, need_adapter=False)
    gen = _generator(model, tok, encoder, args.adapter is not None, args.max_new_tokens, _uses_chat_template(args))
    agent, safety = PolicyAgent(gen, args.condition, noise=noise), args.safety
    name = ("pldpo" if args.adapter else "base") + ("" if args.condition == "template" else f"+{args.condition}")
    agent.name = name = name + ("" if safety == "none" else f"+{safety}")
    return agent, safety, name


def _configuration_rows(args, suite, routes, noise, log: dict) -> tuple[list[dict], str]:
    """(results rows, title) of ``--configurations``: the table's rows stepped together."""
    from pldpo.evaluation.comparisons import (  # start-up time (torch)
        run_configurations,
        select_configurations,
    )

    configs = select_configurations(args.configurations)
    model, tok, encoder, _ = _load(args, need_adapter=any(c.adapter for c in configs))
    chat = _uses_chat_template(args)  # read once: the run's config.yaml beside the adapter

    def factory(adapter: bool):
        return _generator(model, tok, encoder, adapter, args.max_new_tokens, chat)

    rows = run_configurations(suite, configs, factory, repetitions=args.repetitions, noise=noise, routes=routes,
                              progress=not args.no_progress, log=log)
    return rows, f"Closed-loop evaluation: {suite.name}, {len(configs)} configurations"


def _run_closed_loop(args) -> int:
    from pldpo.evaluation.closed_loop import cut_routes, load_suite  # start-up time (torch)

    suite = cut_routes(load_suite(args.suite, override_args(args, "pldpo evaluate closed-loop")), args.route_length)
    if args.repetitions is not None and args.repetitions < 1:
        raise ValueError(f"--repetitions must be >= 1, got {args.repetitions}")
    if args.configurations is not None and args.plot:
        raise ValueError("--plot draws the routes of one agent; run it without --configurations "
                         "(e.g. --agent policy --adapter DIR --condition csn --plot)")
    routes = [r.strip() for r in args.routes.split(",")] if args.routes else None
    noise = _noise_config(args)
    out = Path(args.out)
    with claim_output_dir(out, "evaluate closed-loop", inputs=[args.model, args.adapter, args.suite]):
        return _closed_loop_outputs(args, suite, routes, noise, out)  # locked; never a user's folder


def _closed_loop_outputs(args, suite, routes, noise, out: Path) -> int:
    from pldpo.evaluation.closed_loop import run_suite  # start-up time (torch)
    from pldpo.evaluation.comparisons import result_row, write_experiment_outputs  # start-up time (torch)

    out.mkdir(parents=True, exist_ok=True)
    save_config(suite, out / "suite.yaml")
    log: dict = {}
    drives: list | None = [] if args.plot else None
    if args.configurations is not None:
        rows, title = _configuration_rows(args, suite, routes, noise, log)
    else:
        agent, safety, name = _named_agent(args, noise)
        log[name] = []
        results = run_suite(suite, agent, repetitions=args.repetitions, safety=safety, routes=routes,
                            supervisor_config=SupervisorConfig(passive_clamp=args.passive_clamp),
                            progress=not args.no_progress, log=log[name], drives=drives)
        rows = [result_row(name, results, suite, label=args.agent)]
        title = f"Closed-loop evaluation: {suite.name}, agent {name}"
    paths = write_experiment_outputs(rows, out, title=title, plots=not args.no_plots)
    if drives:
        pictures = write_route_plots(drives, out / "routes", prefix=name)
        paths["routes"] = out / "routes"
        print(f"wrote {len(pictures)} route pictures to {out / 'routes'}")
    atomic_write_text(out / "interventions.json", json.dumps(log, indent=1) + "\n")
    print(paths["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0
