"""Model loading, LoRA, the 8-bit optimiser and the QLoRA guard (DESIGN §4, §10).

    from pldpo.training.model import load_policy
    model, tokenizer = load_policy("runs/tiny", adapter_dir="runs/pldpo/adapter", dtype="float32")

Public API:

* ``load_tokenizer(path) -> PreTrainedTokenizerBase`` — pad token set (to EOS when missing).
* ``load_base_model(cfg: ModelConfig, *, gradient_checkpointing=False) -> PreTrainedModel``.
* ``apply_lora(model, lora: LoraConfig, *, gradient_checkpointing=False, quantized=False) -> PeftModel``.
* ``load_policy(model_path, adapter_dir=None, *, dtype="float32", attn_implementation="sdpa",
  device=None) -> (model, tokenizer)`` — for evaluation: base + trained adapter
  (``PeftModel.from_pretrained``), eval mode; without an adapter, the plain base model.
* ``reference_mode(model)`` — context manager: the reference policy = the same
  model with its adapter disabled (never a second copy; a model without an
  adapter is its own reference).
* ``build_optimizer(params, train: TrainConfig) -> torch.optim.Optimizer`` —
  bitsandbytes ``AdamW8bit`` for ``adamw_8bit`` (torch AdamW with a warning when unusable).
"""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import torch

from pldpo.training.adapter_base import check_adapter_base, load_errors
from pldpo.training.config import LoraConfig, ModelConfig, TrainConfig

__all__ = [
    "DTYPES",
    "load_tokenizer",
    "load_base_model",
    "apply_lora",
    "load_policy",
    "reference_mode",
    "build_optimizer",
    "require_gpu_for_4bit",
]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def load_tokenizer(path: str, *, trust_remote_code: bool = False):
    """Tokenizer by local path or hub id; a missing pad token becomes EOS."""
    from transformers import AutoTokenizer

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
    from transformers import AutoModelForCausalLM

    kwargs = {"dtype": DTYPES[cfg.dtype], "attn_implementation": cfg.attn_implementation,
              "trust_remote_code": cfg.trust_remote_code}
    if cfg.load_in_4bit:
        require_gpu_for_4bit()
        from transformers import BitsAndBytesConfig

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
    import peft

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


def load_policy(model_path: str, adapter_dir: str | None = None, *, dtype: str = "float32",
                attn_implementation: str = "sdpa", device: str | torch.device | None = None,
                allow_vision: bool = False):
    """(model, tokenizer) for scoring: base model + trained adapter, in eval mode.

    ``model_path`` is the base the adapter was trained on (for a PL-DPO run on
    top of SFT: the SFT stage's ``merged`` directory). With ``adapter_dir`` the
    model is a ``PeftModel`` and :func:`reference_mode` gives the reference.

    A policy trained with a visual prefix (``vision.json`` beside the adapter or model) needs its
    prefix in every forward: a caller that feeds it (``pldpo.training.vision.load_policy_encoder``, then
    ``prefix_embeds=``) passes ``allow_vision=True``; any other caller gets a clear error instead of
    text-only scores of a vision policy.
    """
    from pldpo.training.vision import VISION_FILE

    where = [d for d in (adapter_dir, model_path) if d is not None and (Path(d) / VISION_FILE).exists()]
    if where and not allow_vision:
        raise ValueError(f"{where[0]} holds a visual encoder ({VISION_FILE}: trained with model.vision): this "
                         f"evaluation path feeds text only. Load it with load_policy(..., allow_vision=True) and "
                         f"pldpo.training.vision.load_policy_encoder, and pass the visual prefix (prefix_embeds=)")
    cfg = ModelConfig(name_or_path=model_path, dtype=dtype, attn_implementation=attn_implementation)
    check_adapter_base(adapter_dir, model_path)  # vocabulary, hidden size, the base's identity
    with load_errors(model_path, adapter_dir):  # a truncated weight file: one line naming it
        model = load_base_model(cfg)
        if adapter_dir is not None:
            from peft import PeftModel

            model = PeftModel.from_pretrained(model, adapter_dir)
    if device is not None:
        model = model.to(device)
    model.eval()
    return model, load_tokenizer(model_path)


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
