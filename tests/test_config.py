"""Config system: dotted overrides, every problem at once, and every shipped YAML validates."""

import importlib
from pathlib import Path

import pytest
import yaml

from pldpo.training.config import PAPER_BETA_BY_SCENE, RunConfig, load_train_config
from pldpo_core.config import ConfigError, load_config, save_config, to_dict

ROOT = Path(__file__).resolve().parents[1]

#: configs/<folder> -> the dataclass its YAML files mirror
CONFIG_CLASSES = {
    "train": "pldpo.training.config:RunConfig",
    "data": "data_gen.generation.generation_config:GenerateConfig",
    "eval": "pldpo.evaluation.closed_loop:EvalSuite",
    "experiments": "pldpo.pipelines.experiment_config:ExperimentConfig",
    "experiments/on_policy.yaml": "pldpo.pipelines.on_policy_config:OnPolicyConfig",  # a file of its own class
}


def _cls(spec):
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def test_overrides_and_types():
    cfg = load_train_config(None, ["lora.r=16", "train.output_dir=runs/x", "train.lr=2e-4",
                                   "lora.target_modules=[q_proj,v_proj]", "train.bf16=false",
                                   "data.max_samples=null"])
    assert cfg.lora.r == 16 and cfg.train.output_dir == "runs/x" and cfg.train.lr == 2e-4
    assert cfg.lora.target_modules == ["q_proj", "v_proj"] and cfg.train.bf16 is False
    assert cfg.data.max_samples is None


def test_every_problem_reported_at_once_with_field_paths():
    with pytest.raises(ConfigError) as err:
        load_train_config(None, ["loss.beta_by_scene.turn=-1", "train.lr=abc", "lora.r=0",
                                 "nonsense=1", "stage=rl"])
    problems = err.value.problems
    text = str(err.value)
    assert "loss.beta_by_scene.turn must be > 0" in text
    assert "train.lr must be a number" in text
    assert "lora.r must be > 0" in text
    assert "nonsense is not a known field" in text
    assert "stage must be one of" in text
    assert len(problems) == 5


def test_bad_override_syntax_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="key.sub=value"):
        load_train_config(None, ["lora.r"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_train_config(str(tmp_path / "nope.yaml"))


def test_save_roundtrip(tmp_path):
    cfg = load_train_config(None, ["lora.r=8"])
    path = save_config(cfg, tmp_path / "resolved.yaml")
    again = load_config(RunConfig, path)
    assert to_dict(again) == to_dict(cfg)


def test_paper_defaults_file():
    cfg = load_train_config(str(ROOT / "configs/train/pldpo_nll_llama7b.yaml"))
    assert (cfg.lora.r, cfg.lora.alpha, cfg.lora.dropout) == (32, 32, 0.05)
    assert cfg.lora.target_modules == ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    assert cfg.train.optimizer == "adamw_8bit" and cfg.train.lr == 1e-5
    assert (cfg.train.per_device_batch_size, cfg.train.gradient_accumulation_steps) == (4, 8)
    assert cfg.train.epochs == 3 and cfg.train.warmup_ratio == 0.03
    assert cfg.train.bf16 and cfg.train.gradient_checkpointing
    assert cfg.loss.nll_weight == 0.1 and cfg.loss.type == "pl"
    assert cfg.loss.beta_by_scene == PAPER_BETA_BY_SCENE


def _yaml_files():
    return sorted(p for p in (ROOT / "configs").rglob("*.yaml"))


@pytest.mark.parametrize("path", _yaml_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_yaml_validates(path):
    folder = path.relative_to(ROOT / "configs").parts[0]
    if folder == "accelerate":
        data = yaml.safe_load(path.read_text())
        assert data["distributed_type"] in {"NO", "MULTI_GPU", "MULTI_CPU", "DEEPSPEED", "FSDP"}
        assert "num_processes" in data
        return
    assert folder in CONFIG_CLASSES, f"no config class registered for configs/{folder}"
    spec = CONFIG_CLASSES.get(path.relative_to(ROOT / "configs").as_posix(), CONFIG_CLASSES[folder])
    load_config(_cls(spec), path)


def test_lists_of_dataclasses_are_validated_with_indexed_paths(tmp_path):
    from dataclasses import dataclass, field

    @dataclass
    class Item:
        size: int = 1

        def check(self):
            return [] if self.size > 0 else [f"size must be > 0, got {self.size}"]

    @dataclass
    class Box:
        items: list[Item] = field(default_factory=list)

    with pytest.raises(ConfigError) as err:
        load_config(Box, None, ["items=[{size: 2}, {size: 0}, {size: -1}]"])
    assert err.value.problems == ["items[1].size must be > 0, got 0", "items[2].size must be > 0, got -1"]
