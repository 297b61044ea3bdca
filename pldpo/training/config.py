"""Typed training / evaluation configuration (mirrored by ``configs/train/*.yaml``).

    from pldpo.training.config import load_train_config
    cfg = load_train_config("configs/train/tiny_cpu.yaml", ["lora.r=16", "train.output_dir=runs/x"])

Groups: ``model``, ``lora``, ``loss``, ``data``, ``train``, ``eval``; plus the
top-level ``stage`` (``pretrain`` = full-parameter NLL on the chosen action, the stand-in
for a VLA's own driving training, no LoRA; ``sft`` = LoRA NLL on the chosen action only;
``pldpo`` = LoRA PL-DPO + λ·NLL). Defaults are the paper's full-size settings (DESIGN §3-4);
``configs/train/tiny_cpu.yaml`` scales them down for the embedded model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from data_gen.narration import NoiseConfig
from data_gen.schema.vocab import PAPER_BETA, TEXT_CONDITIONS
from pldpo_core.config import load_config

#: Paper β per scene type (DESIGN §3), ``data_gen.schema.vocab.PAPER_BETA`` under the trainer's name.
PAPER_BETA_BY_SCENE: dict[str, float] = PAPER_BETA

#: LoRA targets of a LLaMA-class model: all attention and MLP projections.
LLAMA_PROJECTIONS: list[str] = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def _positive(name: str, value: float | int) -> list[str]:
    return [] if value > 0 else [f"{name} must be > 0, got {value}"]


def _unknown_conditions(name: str, conditions: list[str]) -> list[str]:
    unknown = [c for c in conditions if c not in TEXT_CONDITIONS]
    return [f"{name} has unknown entries {unknown} (valid: {', '.join(TEXT_CONDITIONS)})"] if unknown else []


@dataclass
class ModelConfig:
    # local directory or hub id of a causal LM, loaded with transformers Auto classes
    name_or_path: str = "runs/demo/tiny_model"
    # tokenizer path when it differs from the model (null = same as name_or_path)
    tokenizer: str | None = None
    # storage dtype of the base weights: float32 | bfloat16 | float16
    dtype: Literal["float32", "bfloat16", "float16"] = "bfloat16"
    # attention implementation passed to from_pretrained: eager | sdpa | flash_attention_2
    attn_implementation: Literal["eager", "sdpa", "flash_attention_2"] = "sdpa"
    # QLoRA: load the base model in 4-bit NF4 (bitsandbytes, GPU only)
    load_in_4bit: bool = False
    # apply the tokenizer's chat template to the prompt (needs a tokenizer with one)
    use_chat_template: bool = False
    # allow custom modelling code from the model directory
    trust_remote_code: bool = False
    # visual prefix before the prompt (pldpo.training.vision): none = text only | bev = the row's scene rendered as a
    # BEV raster (data_gen.bev) through a small conv encoder | features = the row's precomputed
    # `visual_features` (L × F, an external VLA encoder's tokens), optionally through a linear projector
    vision: Literal["none", "bev", "features"] = "none"
    # bev: prefix tokens L (a square: the encoder pools its feature map to √L × √L)
    vision_tokens: int = 16
    # features: width F of the precomputed tokens (null = the LM's hidden size)
    vision_feature_dim: int | None = None
    # features: a trainable linear F -> hidden projector (false = tokens go in as they are; needs F = hidden)
    vision_projector: bool = True

    def check(self) -> list[str]:
        problems = _positive("vision_tokens", self.vision_tokens)
        if self.vision_tokens > 0 and math.isqrt(self.vision_tokens) ** 2 != self.vision_tokens:
            problems.append(f"vision_tokens must be a square (1, 4, 9, 16, ...), got {self.vision_tokens}")
        if self.vision_feature_dim is not None and self.vision_feature_dim <= 0:
            problems.append(f"vision_feature_dim must be > 0 or null, got {self.vision_feature_dim}")
        return problems


@dataclass
class LoraConfig:
    # adapter rank r
    r: int = 32
    # scaling numerator α (effective scale α / r)
    alpha: int = 32
    # dropout on the adapter input
    dropout: float = 0.05
    # module names to adapt (LLaMA: all attention and MLP projections)
    target_modules: list[str] = field(default_factory=lambda: list(LLAMA_PROJECTIONS))

    def check(self) -> list[str]:
        problems = _positive("r", self.r) + _positive("alpha", self.alpha)
        if not 0.0 <= self.dropout < 1.0:
            problems.append(f"dropout must be in [0, 1), got {self.dropout}")
        if not self.target_modules:
            problems.append("target_modules must name at least one module")
        return problems


@dataclass
class LossConfig:
    # pl = listwise Plackett-Luce DPO; dpo_pairs = chosen vs each rejected, averaged (pairwise baseline)
    type: Literal["pl", "dpo_pairs"] = "pl"
    # β per scene type (DESIGN §3); a scene type missing here is an error at data load
    beta_by_scene: dict[str, float] = field(default_factory=lambda: dict(PAPER_BETA_BY_SCENE))
    # λ, weight of the NLL term on the chosen action
    nll_weight: float = 0.1
    # normalisation of the chosen NLL: token mean (default) or sum over completion tokens
    nll_reduction: Literal["mean", "sum"] = "mean"

    def check(self) -> list[str]:
        problems = []
        if not self.beta_by_scene:
            problems.append("beta_by_scene must list at least one scene type")
        for scene, beta in self.beta_by_scene.items():
            if not (isinstance(beta, (int, float)) and not isinstance(beta, bool) and math.isfinite(beta) and beta > 0):
                problems.append(f"beta_by_scene.{scene} must be > 0, got {beta}")
        if self.nll_weight < 0:
            problems.append(f"nll_weight must be >= 0, got {self.nll_weight}")
        return problems


@dataclass
class DataConfig:
    # preference dataset directory written by `pldpo generate` (datasets.save_to_disk)
    path: str = "runs/demo/data"
    # share of samples held out for evaluation (split by a hash of the prompt: no seed, the same split for
    # every stage on this dataset, rows sharing a prompt on one side)
    eval_fraction: float = 0.05
    # length budget in tokens of prompt + all candidates of one sample (packed row)
    max_length: int = 1024
    # what to do with a malformed row: error (name the row and field) | skip (count it)
    on_bad_row: Literal["error", "skip"] = "error"
    # use at most this many training samples (null = all)
    max_samples: int | None = None
    # left-truncation never cuts the last N prompt tokens (the causal instruction comes last)
    protect_prompt_tokens: int = 32
    # also protect the prompt from the last occurrence of this text on (null = only protect_prompt_tokens)
    protect_from: str | None = None
    # re-render every training row's prompt from its `scene` under each listed text condition
    # (template | flat | csn; one sample per row and condition); empty = the stored prompt
    prompt_conditions: list[str] = field(default_factory=list)
    # share of the training rows re-rendered under a listed condition (default 1 = every row), e.g.
    # {template: 0.25}: template prompts do not determine the action (no distances, no states), so a full
    # share of them slows the learning of the conditions that do; picked by a hash of (row id, condition)
    prompt_condition_share: dict[str, float] = field(default_factory=dict)
    # every training sample whose expert stops while the ego moves (chosen target speed <= 0.5 m/s at an ego
    # speed above 1 m/s: the action check's stop rows) appears this many times per epoch (1 = once, like every
    # other sample); stops are about 4 % of the generated rows. Reads the rows' scene and chosen_action
    stop_repeat: int = 1

    def check(self) -> list[str]:
        problems = _positive("max_length", self.max_length) + _positive("stop_repeat", self.stop_repeat)
        for c, v in self.prompt_condition_share.items():
            if c not in self.prompt_conditions:
                problems.append(f"prompt_condition_share names {c!r}, which is not in prompt_conditions "
                                f"{self.prompt_conditions}")
            if not 0.0 < v <= 1.0:
                problems.append(f"prompt_condition_share.{c} must be in (0, 1], got {v}")
        if not 0.0 <= self.eval_fraction < 1.0:
            problems.append(f"eval_fraction must be in [0, 1), got {self.eval_fraction}")
        if self.max_samples is not None and self.max_samples <= 0:
            problems.append(f"max_samples must be > 0 or null, got {self.max_samples}")
        if self.protect_prompt_tokens < 0:
            problems.append(f"protect_prompt_tokens must be >= 0, got {self.protect_prompt_tokens}")
        if self.protect_from == "":
            problems.append("protect_from must be a non-empty text or null")
        problems += _unknown_conditions("prompt_conditions", self.prompt_conditions)
        if len(set(self.prompt_conditions)) != len(self.prompt_conditions):
            problems.append(f"prompt_conditions lists a condition twice: {self.prompt_conditions}")
        return problems


@dataclass
class TrainConfig:
    # where checkpoints, metrics.jsonl, the final adapter and the resolved config go
    output_dir: str = "runs/pldpo"
    # peak learning rate
    lr: float = 1e-5
    # samples per device per micro-batch
    per_device_batch_size: int = 4
    # micro-batches per optimiser step (effective batch = per_device × accumulation × processes)
    gradient_accumulation_steps: int = 8
    # passes over the training split
    epochs: float = 3.0
    # stop after this many optimiser steps (null = run all epochs)
    max_steps: int | None = None
    # linear warm-up share of all optimiser steps, then cosine decay to 0
    warmup_ratio: float = 0.03
    # AdamW weight decay
    weight_decay: float = 0.0
    # gradient clipping threshold (global L2 norm)
    max_grad_norm: float = 1.0
    # adamw_8bit (bitsandbytes; falls back to adamw with a warning) | adamw
    optimizer: Literal["adamw_8bit", "adamw"] = "adamw_8bit"
    # bf16 autocast for the forward pass
    bf16: bool = True
    # non-reentrant activation checkpointing
    gradient_checkpointing: bool = True
    # prompt-shared packed rows (false = the naive padded reference path)
    packed: bool = True
    # compute reference log-probs once before training and cache them on disk
    precompute_ref: bool = False
    # directory of the reference log-prob cache (null = <output_dir>/ref_cache)
    ref_cache_dir: str | None = None
    # batch samples of similar packed length together (windows of 32 micro-batches sorted by length,
    # then shuffled): less padding when prompts differ in length, e.g. mixed text conditions
    group_by_length: bool = False
    # seed for data order, dropout and initialisation
    seed: int = 0
    # CPU intra-op threads per process (null = torch default); 1 is fastest for tiny models on shared cores
    cpu_threads: int | None = None
    # log every N optimiser steps
    log_every: int = 10
    # evaluate on the held-out split every N optimiser steps (0 = only at the end)
    eval_every: int = 0
    # checkpoint every N optimiser steps (0 = only at the end)
    save_every: int = 0
    # keep at most this many checkpoints (oldest removed first)
    save_total_limit: int = 2
    # also write a merged full model (+ tokenizer) to <output_dir>/merged; null = yes for stage sft
    # (its merged model is the next stage's base and reference policy), no for pldpo
    merge_adapter: bool | None = None

    def check(self) -> list[str]:
        problems = _positive("lr", self.lr) + _positive("per_device_batch_size", self.per_device_batch_size)
        problems += _positive("gradient_accumulation_steps", self.gradient_accumulation_steps)
        problems += _positive("epochs", self.epochs) + _positive("max_grad_norm", self.max_grad_norm)
        problems += _positive("log_every", self.log_every) + _positive("save_total_limit", self.save_total_limit)
        if not 0.0 <= self.warmup_ratio < 1.0:
            problems.append(f"warmup_ratio must be in [0, 1), got {self.warmup_ratio}")
        if self.weight_decay < 0:
            problems.append(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.max_steps is not None and self.max_steps <= 0:
            problems.append(f"max_steps must be > 0 or null, got {self.max_steps}")
        if self.cpu_threads is not None and self.cpu_threads <= 0:
            problems.append(f"cpu_threads must be > 0 or null, got {self.cpu_threads}")
        for name in ("eval_every", "save_every"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        return problems


@dataclass
class EvalConfig:
    # text conditions compared offline
    conditions: list[str] = field(default_factory=lambda: list(TEXT_CONDITIONS))
    # evaluation micro-batch size
    batch_size: int = 8
    # perception noise on the evaluated prompts (data_gen.narration.NoiseConfig: distance_sigma_m [m],
    # speed_noise_pct [%], miss_rate, seed); all zeros = none
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    # held-out rows scored, the first N of the held-out split (null = all): by the trainer's evaluations and by
    # `pldpo evaluate offline`
    max_samples: int | None = None
    # held-out rows whose greedy action is generated under each of `conditions` at every evaluation
    # and compared with the expert's (pldpo.evaluation.action_check: turn direction, stop vs go, ADE); 0 = off
    action_check_samples: int = 0

    def check(self) -> list[str]:
        problems = _positive("batch_size", self.batch_size) + _unknown_conditions("conditions", self.conditions)
        if self.action_check_samples < 0:
            problems.append(f"action_check_samples must be >= 0, got {self.action_check_samples}")
        if self.max_samples is not None and self.max_samples <= 0:
            problems.append(f"max_samples must be > 0 or null, got {self.max_samples}")
        return problems

    def perception_noise(self):
        """The perception noise of the evaluated prompts, None when there is none."""
        return None if self.noise.is_identity else self.noise


@dataclass
class RunConfig:
    # pretrain = full-parameter NLL on the chosen action (no LoRA); sft = LoRA NLL on the chosen
    # action only; pldpo = LoRA PL-DPO + λ·NLL
    stage: Literal["pretrain", "sft", "pldpo"] = "pldpo"
    model: ModelConfig = field(default_factory=ModelConfig)
    lora: LoraConfig = field(default_factory=LoraConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def check(self) -> list[str]:
        problems = []
        if self.model.vision != "none" and self.train.precompute_ref:
            problems.append("train.precompute_ref is not supported with model.vision (the cache key does not cover "
                            "the visual encoder yet): set train.precompute_ref=false")
        return problems


def load_train_config(path: str | None = None, overrides: list[str] | tuple[str, ...] = ()) -> RunConfig:
    """Load a training YAML, apply ``key.sub=value`` overrides, validate everything at once."""
    return load_config(RunConfig, path, overrides)
