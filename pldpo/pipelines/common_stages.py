"""The stages the demo and the experiment both run: generate datasets, build the tiny model, train, the vision
policy, and the closed-loop suite with its references. Each writes into a :class:`~pldpo.pipelines.runner.Stage`
folder given by its caller.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import datasets

from data_gen.generation.generate import format_summary, generate_dataset
from data_gen.generation.generation_config import GenerateConfig
from pldpo import CONFIGS
from pldpo.evaluation.action_check import check_actions
from pldpo.evaluation.agents import ExpertAgent, LMGenerator, NoopAgent
from pldpo.evaluation.closed_loop import cut_routes, load_suite, run_suite
from pldpo.evaluation.comparisons import result_row
from pldpo.pipelines.runner import Stage
from pldpo.policy import load_policy
from pldpo.training.config import load_train_config
from pldpo.training.data import split_train_eval
from pldpo.training.tiny_model import TinyModelSpec, build_tiny_model
from pldpo.training.trainer import train
from pldpo.training.vision import VISION_ONLY_PROMPT
from pldpo_core.config import load_config, save_config

__all__ = ["TEST_SEED_OFFSET", "TRAIN_EVAL_ROWS", "generate_datasets", "build_tiny_model_stage", "run_training",
           "final_metrics", "train_vision_policy", "closed_loop_suite", "policy_generators", "drive_references"]

TEST_SEED_OFFSET = 1000  # the test dataset's seed = data.seed + this
TRAIN_EVAL_ROWS = 300  # held-out rows scored by a training stage's evaluations (the offline stage checks fresh rows)


def generate_datasets(out: Path, datasets_to_make: list[tuple[str, int, int]], prompt_condition: str,
                      quiet: tuple[str, ...] = ("test",)) -> dict[str, dict]:
    """Generate town01 datasets ``out/<name>`` for each (name, samples, seed) with more than 0 samples; returns
    their summaries by name. The summaries of the ``quiet`` ones are not printed, nor their progress."""
    summaries = {}
    for name, n, seed in datasets_to_make:
        if not n:
            continue
        gen = load_config(GenerateConfig, CONFIGS / "data" / "town01.yaml",
                          [f"num_samples={n}", f"seed={seed}", "batch_size=128", f"prompt_condition={prompt_condition}"])
        summaries[name] = generate_dataset(gen, out / name, overwrite=True, progress=name not in quiet)
        if name not in quiet:
            print(format_summary(summaries[name]))
    return summaries


def build_tiny_model_stage(spec: TinyModelSpec, data_dir: Path, stage: Stage) -> None:
    """The tokenizer and small Llama (``pldpo.training.tiny_model``) at ``stage.dir/model``."""
    build_tiny_model(data_dir, stage.dir / "model", spec)
    meta = json.loads((stage.dir / "model" / "tiny_model.json").read_text())
    print(f"tiny Llama: {meta['parameters']:,} parameters, vocabulary {meta['vocab_size']}")
    stage.finish(parameters=meta["parameters"])


def run_training(config_file: str, overrides: list[str]) -> dict:
    """``pldpo train`` with the shipped ``configs/train/<config_file>`` and ``overrides``; returns its summary."""
    return train(load_train_config(str(CONFIGS / "train" / config_file), overrides), action_check=check_actions)


def final_metrics(summary: dict) -> dict:
    """The numbers of a training summary worth keeping in ``stage.json``: final eval metrics, steps, wall time."""
    keep = {k: v for k, v in (summary.get("final_eval") or {}).items() if isinstance(v, (int, float))}
    keep.update({k: summary[k] for k in ("steps", "wall_time_s", "status") if k in summary})
    return keep


def _vision_only_rows(data_dir: Path, out: Path, share: float) -> int:
    """A copy of the training dataset in which a ``share`` of the rows (by a hash of the id) carry the fixed
    ``vision_only`` prompt (no scene text), the rest their stored (mixed) prompt; returns how many changed.
    The trainer splits by prompt: every vision_only row is on the training side (checked)."""
    if split_train_eval([{"prompt": VISION_ONLY_PROMPT}], 0.1)[1]:
        raise AssertionError("the vision_only prompt falls in the held-out split")
    ds = datasets.load_from_disk(str(data_dir))

    def picked(row_id: str) -> bool:
        digest = hashlib.sha256(f"pldpo-vision-only:{row_id}".encode()).digest()
        return int.from_bytes(digest[:8], "big") / 2**64 < share

    flags = [picked(i) for i in ds["id"]]
    prompts = [VISION_ONLY_PROMPT if f else p for f, p in zip(flags, ds["prompt"])]
    ds = ds.remove_columns("prompt").add_column("prompt", prompts)
    ds.save_to_disk(str(out))
    return sum(flags)


def train_vision_policy(v, base: Path, data_dir: Path, out: Path, threads: int | None = None) -> tuple[dict, int, float]:
    """LoRA SFT + a fresh BEV encoder from ``base`` on ``data_dir`` with a ``v.vision_only_share`` of its rows
    given the vision_only prompt (``v``: a ``pldpo.pipelines.demo.DemoVision``); the adapter and encoder go to
    ``out/train/adapter``. Returns (training summary, rows given the vision_only prompt, seconds);
    ``threads`` = torch CPU threads of the training (None: the config's)."""
    t0 = time.perf_counter()
    changed = _vision_only_rows(data_dir, out / "data", v.vision_only_share)
    overrides = [f"model.name_or_path={base}", f"data.path={out / 'data'}", f"train.output_dir={out / 'train'}",
                 f"train.max_steps={v.max_steps}", f"train.lr={v.lr}", f"train.per_device_batch_size={v.batch_size}",
                 "train.save_every=0", "train.eval_every=0", "train.merge_adapter=false", "data.prompt_conditions=[]",
                 "eval.action_check_samples=0", f"eval.max_samples={TRAIN_EVAL_ROWS}", "model.vision=bev",
                 f"model.vision_tokens={v.tokens}", *([f"train.cpu_threads={threads}"] if threads else [])]
    summary = run_training("sft_tiny_cpu.yaml", overrides)
    return summary, changed, time.perf_counter() - t0


def closed_loop_suite(policy_period_s: float, repetitions: int, route_length_m: float, stage: Stage):
    """``configs/eval/paper16.yaml`` with the given query period and repetitions, routes cut to ``route_length_m``;
    saved as ``stage.dir/suite.yaml``."""
    suite = load_suite(str(CONFIGS / "eval" / "paper16.yaml"),
                       [f"policy_period_s={policy_period_s}", f"repetitions={repetitions}"])
    suite = cut_routes(suite, route_length_m)
    save_config(suite, stage.dir / "suite.yaml")
    return suite


def policy_generators(base: Path, adapter: Path):
    """The generator factory of ``run_configurations``: one loaded policy, its adapter on or off per call."""
    model, tok = load_policy(str(base), adapter_dir=str(adapter), dtype="float32")

    def factory(use_adapter: bool):
        return LMGenerator(model, tok, use_adapter=use_adapter)

    return factory


def drive_references(suite, routes: list[str] | None, drives: dict | None = None) -> list[dict]:
    """results rows of the rule-based expert (upper reference) and a do-nothing agent (lower reference) on
    ``suite``; with ``drives`` their recorded drives are kept there by name."""
    rows = []
    for name, agent in (("expert", ExpertAgent()), ("noop", NoopAgent())):
        kept = None if drives is None else drives.setdefault(name, [])
        results = run_suite(suite, agent, routes=routes, progress=True, drives=kept)
        rows.append(result_row(name, results, suite, label=f"{name} (reference)"))
    return rows
