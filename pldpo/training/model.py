"""Model loading, LoRA, the 8-bit optimiser and the QLoRA guard (DESIGN §4, §10).

    from pldpo.training.model import apply_lora, load_base_model
    model = apply_lora(load_base_model(cfg.model), cfg.lora)       # a trained policy: pldpo.policy.load_policy

Public API:

* ``load_tokenizer(path) -> PreTrainedTokenizerBase`` — pad token set (to EOS when missing).
* ``load_base_model(cfg: ModelConfig, *, gradient_checkpointing=False) -> PreTrainedModel``.
* ``apply_lora(model, lora: LoraConfig, *, gradient_checkpointing=False, quantized=False) -> PeftModel``.
* ``reference_mode(model)`` — context manager: the reference policy = the same
  model with its adapter disabled (never a second copy; a model without an
  adapter is its own reference).
* ``build_optimizer(params, train: TrainConfig) -> torch.optim.Optimizer`` —
  bitsandbytes ``AdamW8bit`` for ``adamw_8bit`` (torch AdamW with a warning when unusable).
"""

from __future__ import annotations

import contextlib
import warnings

import peft
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, BitsAndBytesConfig

from pldpo.training.config import LoraConfig, ModelConfig, TrainConfig

__all__ = [
    "DTYPES",
    "load_tokenizer",
    "load_base_model",
    "apply_lora",
    "reference_mode",
    "build_optimizer",
    "require_gpu_for_4bit",
]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def load_tokenizer(path: str, *, trust_remote_code: bool = False):
    """Tokenizer by local path or hub id; a missing pad token becomes EOS."""

    tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=trust_remote_code)
    if tokenizer.eos_token_id is None:
        raise ValueError(f"tokenizer {path} has no EOS token; completions are tokenised as text + EOS")
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.eos_token
    return tokenizer


def require_gpu_for_4bit() -> None:
    """QLoRA needs CUDA: 4-bit bitsandbytes layers crash or drop gradients on CPU (DESIGN §10)."""
    if not torch.cuda.is_available():
        raise ValueError(
            "model.load_in_4bit (QLoRA) needs a CUDA GPU: bitsandbytes 4-bit layers are unreliable on CPU "
            "(crashes, silently lost gradients). Set model.load_in_4bit=false to train in "
            "float32/bfloat16 on this machine."
        )


def load_base_model(cfg: ModelConfig, *, gradient_checkpointing: bool = False):
    """Causal LM by local path or hub id with the configured dtype, attention and optional 4-bit base."""

    kwargs = {"dtype": DTYPES[cfg.dtype], "attn_implementation": cfg.attn_implementation,
              "trust_remote_code": cfg.trust_remote_code}
    if cfg.load_in_4bit:
        require_gpu_for_4bit()

        compute = torch.bfloat16 if cfg.dtype == "float32" else DTYPES[cfg.dtype]
        kwargs["quantization_config"] = BitsAndBytesConfig(
            load_in_4bit=True, bnb_4bit_quant_type="nf4", bnb_4bit_use_double_quant=True,
            bnb_4bit_compute_dtype=compute)
        kwargs["device_map"] = {"": torch.cuda.current_device()}
    try:
        model = AutoModelForCausalLM.from_pretrained(cfg.name_or_path, **kwargs)
    except OSError as exc:
        raise FileNotFoundError(f"cannot load model.name_or_path={cfg.name_or_path!r}: {exc}") from None
    if gradient_checkpointing:
        enable_checkpointing(model)
    model.config.use_cache = False
    return model


def enable_checkpointing(model) -> None:
    """Non-reentrant activation checkpointing (the reentrant variant drops LoRA gradients, DESIGN §10)."""
    kwargs = {"use_reentrant": False}
    if hasattr(model, "activation_checkpointing_enable"):  # transformers >= 5.x name
        model.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
    else:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)


def apply_lora(model, lora: LoraConfig, *, gradient_checkpointing: bool = False, quantized: bool = False):
    """Wrap ``model`` with fresh LoRA adapters (r, α, dropout, target modules from ``lora``)."""

    present = {name.rsplit(".", 1)[-1] for name, _ in model.named_modules()}
    missing = [m for m in lora.target_modules if m not in present]
    if missing:
        linear = sorted({n.rsplit(".", 1)[-1] for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)})
        raise ValueError(f"lora.target_modules {missing} not found in the model; its linear layers are {linear}")
    if quantized:
        model = peft.prepare_model_for_kbit_training(
            model, use_gradient_checkpointing=gradient_checkpointing,
            gradient_checkpointing_kwargs={"use_reentrant": False})
    config = peft.LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout,
                             target_modules=list(lora.target_modules), bias="none", task_type="CAUSAL_LM")
    return peft.get_peft_model(model, config)




def reference_mode(model):
    """Context manager: inside it, ``model`` is the reference policy (adapter disabled)."""
    base = getattr(model, "module", model)  # unwrap DDP-style wrappers
    if hasattr(base, "disable_adapter"):
        return base.disable_adapter()
    return contextlib.nullcontext()


def build_optimizer(params, train: TrainConfig) -> torch.optim.Optimizer:
    """AdamW over trainable ``params``: 8-bit (bitsandbytes) for ``adamw_8bit``, else torch AdamW."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("no trainable parameters (did LoRA find its target modules?)")
    if train.optimizer == "adamw_8bit":
        try:
            import bitsandbytes as bnb

            return bnb.optim.AdamW8bit(params, lr=train.lr, weight_decay=train.weight_decay)
        except Exception as exc:  # import error, missing native library, unsupported device
            warnings.warn(f"bitsandbytes AdamW8bit is unusable here ({exc}); falling back to torch AdamW",
                          RuntimeWarning, stacklevel=2)
    return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay)
