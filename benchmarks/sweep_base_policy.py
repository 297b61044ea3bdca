"""Budget sweep of the embedded base policy: model size × tokenizer × steps × data size.

    python benchmarks/sweep_base_policy.py --data runs/data --out runs/sweep            # run the grid
    python benchmarks/sweep_base_policy.py --out runs/sweep --collect                   # table only

Each grid point builds a tiny Llama (``pldpo build-tiny-model``) and pretrains it
full-parameter (``configs/train/pretrain_tiny_cpu.yaml``: prompt + chosen action, every row
in flat / csn and, by default, a quarter of them in template text), with held-out evaluations at ``--eval-every`` that include the
generated-action check (greedy; ``pldpo.evaluation.action_check``). The table lists, per evaluation,
the held-out chosen NLL [nats/token; not comparable across tokenizers] and, per text
condition, turn-direction accuracy, stop-vs-go balanced accuracy and ADE [m].
Run points in parallel on separate cores with ``--only NAME``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SMALL = ["--hidden-size", "128", "--intermediate-size", "384"]  # the demo's 0.93 M model
#: name -> (build-tiny-model flags, rows used (None = all), steps, lr, extra train overrides)
ALL3 = ["data.prompt_condition_share={}"]  # every row in all three conditions (the points measured before that knob)
GRID = {
    "2.8M-bpe": (["--numbers", "bpe"], None, 800, 1e-3, ALL3),
    "2.8M-digits": ([], None, 800, 1e-3, ALL3),
    "0.93M-digits": (SMALL, None, 1500, 2e-3, ALL3),
    "0.93M-digits-half-data": (SMALL, 3000, 1500, 2e-3, ALL3),
    "0.93M-digits-4000": (SMALL, None, 4000, 2e-3, ALL3),
    "0.93M-digits-4000-grouped": (SMALL, None, 4000, 2e-3, [*ALL3, "train.group_by_length=true"]),
    # the config's defaults: lr 1.2e-3, a quarter of the rows as template text (README, "The base policy")
    "0.93M-digits-1300-defaults": (SMALL, None, 1300, 1.2e-3, []),
}


def run_point(name: str, data: Path, out: Path, eval_every: int, check_rows: int) -> None:
    flags, rows, steps, lr, extra = GRID[name]
    point = out / name
    point.mkdir(parents=True, exist_ok=True)
    if rows is not None:  # the first `rows` rows of the dataset
        import datasets

        sub = point / "data"
        if not sub.exists():
            datasets.load_from_disk(str(data)).select(range(rows)).save_to_disk(str(sub))
        data = sub
    subprocess.run([sys.executable, "-m", "pldpo.cli", "build-tiny-model", "--data", str(data),
                    "--out", str(point / "tiny"), *flags], check=True)
    subprocess.run([sys.executable, "-m", "pldpo.cli", "train", "--config",
                    str(REPO / "configs" / "train" / "pretrain_tiny_cpu.yaml"), "--overwrite",
                    f"model.name_or_path={point / 'tiny'}", f"data.path={data}", f"train.output_dir={point / 'run'}",
                    f"train.max_steps={steps}", "train.per_device_batch_size=16", f"train.lr={lr}",
                    f"train.eval_every={eval_every}", "train.save_every=0",
                    f"eval.action_check_samples={check_rows}", *extra], check=True)


def collect(out: Path) -> str:
    lines = ["| point | params | steps | held-out NLL | " + " | ".join(
        f"{c} turn / stop-go / ADE" for c in ("csn", "flat", "template")) + " | wall [s] |",
        "|---|---:|---:|---:|---|---|---|---:|"]
    for name in GRID:
        run = out / name / "run"
        if not (run / "metrics.jsonl").exists():
            continue
        params = json.loads((out / name / "tiny" / "tiny_model.json").read_text())["parameters"]
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
        for rec in (json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()):
            if "eval/nll_loss" not in rec:
                continue
            cells = []
            for c in ("csn", "flat", "template"):
                vals = [rec.get(f"eval/action/{c}/{k}") for k in ("turn_acc", "stop_go_bal_acc", "ade")]
                cells.append(" / ".join("–" if v is None else f"{v:.2f}" for v in vals))
            wall = f"{summary['wall_time_s']:.0f}" if rec["step"] == summary.get("steps") else ""
            lines.append(f"| {name} | {params / 1e6:.2f} M | {rec['step']} | {rec['eval/nll_loss']:.3f} | "
                         + " | ".join(cells) + f" | {wall} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="training dataset (pldpo generate output)")
    p.add_argument("--out", required=True)
    p.add_argument("--only", default=None, help="comma list of grid points (default: all)")
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--check-rows", type=int, default=150, help="held-out rows of the generated-action check")
    p.add_argument("--collect", action="store_true", help="print the table of existing runs only")
    a = p.parse_args()
    out = Path(a.out)
    if not a.collect:
        if not a.data:
            p.error("--data is required unless --collect")
        for name in (a.only.split(",") if a.only else GRID):
            run_point(name, Path(a.data), out, a.eval_every, a.check_rows)
    print(collect(out))


if __name__ == "__main__":
    main()
