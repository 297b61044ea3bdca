"""Render a scene (or a dataset's prompt column) as template / flat / csn text, optionally with perception noise.

One scene, printed:

    pldpo narrate scene.json --condition csn
    pldpo narrate scene.json --condition flat --noise-sigma 1.0 --miss-rate 0.1 --seed 3

A whole dataset (any dataset with a ``scene`` column, saved with ``save_to_disk``): re-render its
``prompt`` column and save a new dataset (written atomically; the input is never modified):

    pldpo narrate --data runs/data --condition csn --out runs/data_csn_noisy --noise-sigma 1.0 --seed 7
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data_gen.narration import CONDITIONS, NoiseConfig, render, rerender_dataset, save_dataset_atomic
from data_gen.output_dir import MARKER, check_removable, output_lock, overlapping_input
from data_gen.schema.dataset_io import check_rows, load_saved_dataset
from data_gen.schema.scene import Scene
from pldpo_core.config import read_text_file

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", nargs="?", help="scene JSON file (DESIGN §6) to render and print")
    parser.add_argument("--data", help="dataset directory (save_to_disk) with a 'scene' column to re-render")
    parser.add_argument("--out", help="output dataset directory for --data (must differ from --data)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out directory")
    parser.add_argument("--condition", choices=CONDITIONS, default="csn", help="text condition (default csn)")
    parser.add_argument("--noise-sigma", type=float, default=0.0, help="Gaussian actor range noise σ [m]")
    parser.add_argument("--speed-noise", type=float, default=0.0, help="multiplicative actor speed noise ±p [%%]")
    parser.add_argument("--miss-rate", type=float, default=0.0, help="probability q that an actor is missed")
    parser.add_argument("--seed", type=int, default=0, help="noise / paraphrase seed")


def run(args: argparse.Namespace) -> int:
    noise = NoiseConfig(args.noise_sigma, args.speed_noise, args.miss_rate, args.seed)
    problems = noise.check()
    if problems:
        raise ValueError("; ".join(problems))
    if (args.scene is None) == (args.data is None):
        raise ValueError("give either a SCENE.json file or --data DIR (not both)")
    if args.scene is not None:
        if args.out:
            raise ValueError("--out is only used with --data")
        scene = _read_scene(args.scene)
        print(render(scene, args.condition, noise=None if noise.is_identity else noise, seed=args.seed).text)
        return 0
    return _rerender(args, noise)


def _read_scene(path: str):
    """The scene of a JSON file; a missing, non-UTF-8 or malformed file is one error naming it (and the line)."""
    text = read_text_file(path, "scene file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"scene file {path}: line {exc.lineno} is not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ValueError(f"scene file {path} must hold a JSON object, got {type(data).__name__}")
    return Scene(data, str(path))


def _rerender(args: argparse.Namespace, noise: NoiseConfig) -> int:
    src = Path(args.data)
    if not src.is_dir():
        raise FileNotFoundError(f"dataset directory not found: {src}")
    if not args.out:
        raise ValueError("--data needs --out DIR (the input dataset is never modified in place)")
    out = Path(args.out)
    if overlapping_input(out, [src]) is not None:
        raise ValueError(f"--out {out} must not be --data {src}, contain it or lie inside it")
    if out.exists() and not args.overwrite:
        raise ValueError(f"--out {out} already exists (choose another directory or pass --overwrite)")
    if out.exists():
        check_removable(out, [src])  # --overwrite replaces only a folder pldpo made
    dataset = load_saved_dataset(src)  # a damaged file is named
    shape = [c for c in ("id", "schema_version", "rejected", "rejected_risk", "scene") if c in dataset.column_names]
    check_rows(dataset.select_columns(shape).to_list(), str(src), scene="scene" in shape)
    new = rerender_dataset(dataset, args.condition, None if noise.is_identity else noise)
    extra = {MARKER: json.dumps({"created_by": "pldpo", "kind": "dataset"}) + "\n",
             "narration.json": json.dumps({"condition": args.condition, "source": str(src),
                                           "noise": {"distance_sigma_m": noise.distance_sigma_m,
                                                     "speed_noise_pct": noise.speed_noise_pct,
                                                     "miss_rate": noise.miss_rate, "seed": noise.seed}},
                                          indent=2) + "\n"}
    for name in ("summary.json", "config.yaml"):
        if (src / name).is_file():
            extra[name] = (src / name).read_text(encoding="utf-8")
    with output_lock(out, "pldpo narrate", "--out"):  # one writer at a time
        path = save_dataset_atomic(new, out, overwrite=args.overwrite, extra_files=extra)
    print(f"re-rendered {len(new)} prompts as {args.condition} -> {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    import sys

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    sys.exit(run(p.parse_args()))
