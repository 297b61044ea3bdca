"""Build the embedded default model: a BPE tokenizer trained on a dataset and a small Llama.

    pldpo build-tiny-model --data runs/data --out runs/tiny

Trains a byte-level BPE tokenizer (``tokenizers``) on the dataset's prompts and action
texts, number-aware by default: every digit, sign, decimal point and bracket is a token of
its own, so ``13.1`` is ``1 3 . 1`` and numbers are compositional (``--numbers bpe`` keeps
plain BPE, which merges digit runs into number tokens). Builds a randomly initialised
``LlamaForCausalLM`` from a config (defaults: hidden 256, 4 layers, 4 heads, intermediate
512, vocabulary ≤ 2048: about 2.8 M parameters; the demo uses hidden 128 / intermediate
384, 0.93 M, chosen by the budget sweep in docs/base_policy.md) with unit-norm embedding rows, and
saves both with ``save_pretrained`` plus ``tiny_model.json`` (sizes, parameter count,
source dataset). Load it afterwards by path like any
model: ``model.name_or_path=runs/tiny``. Runs in seconds on CPU.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

from pldpo.training.data import load_rows

__all__ = ["TinyModelSpec", "train_tokenizer", "build_tiny_model"]

#: embedding init std = EMBED_STD_SCALE / √hidden (unit-norm rows; see build_tiny_model)
EMBED_STD_SCALE = 1.0

#: tokenizer number modes (see TinyModelSpec.numbers)
NUMBER_MODES = ("digits", "bpe")

SPECIAL_TOKENS = {"pad_token": "<pad>", "bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>"}


@dataclass
class TinyModelSpec:
    """Sizes of the embedded Llama."""

    vocab_size: int = 2048  # upper bound of the BPE vocabulary (the trained one may be smaller)
    hidden_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    intermediate_size: int = 512
    max_position_embeddings: int = 2048  # [tokens]
    seed: int = 0
    # digits = each digit / sign / decimal point / punctuation mark its own token; bpe = plain byte-level BPE
    numbers: str = "digits"

    def check(self) -> list[str]:
        problems = [] if self.numbers in NUMBER_MODES else [f"numbers must be one of {list(NUMBER_MODES)}, "
                                                             f"got {self.numbers!r}"]
        if self.hidden_size % self.num_heads:
            problems.append(f"hidden_size {self.hidden_size} must be a multiple of num_heads {self.num_heads}")
        return problems


def _corpus(rows):
    for row in rows:
        yield row["prompt"]
        yield row["chosen"]
        yield from row["rejected"]


def train_tokenizer(texts, vocab_size: int, numbers: str = "digits"):
    """Byte-level BPE with ``<s> … `` added as BOS, wrapped as a ``PreTrainedTokenizerFast``.

    ``numbers="digits"`` splits every digit and every punctuation mark (sign, decimal point,
    brackets, comma) into its own pre-token before BPE, so no merge can span them:
    ``(13.1,-0.4)`` -> ``( 1 3 . 1 , - 0 . 4 )``. ``"bpe"`` is plain byte-level BPE.
    """

    if numbers not in NUMBER_MODES:
        raise ValueError(f"numbers must be one of {list(NUMBER_MODES)}, got {numbers!r}")
    tok = Tokenizer(models.BPE(unk_token=SPECIAL_TOKENS["unk_token"]))
    byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.pre_tokenizer = byte_level if numbers == "bpe" else pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.Punctuation("isolated"), byte_level])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS.values()),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer=trainer)
    bos = SPECIAL_TOKENS["bos_token"]
    tok.post_processor = processors.TemplateProcessing(single=f"{bos} $A", pair=f"{bos} $A {bos} $B",
                                                       special_tokens=[(bos, tok.token_to_id(bos))])
    return PreTrainedTokenizerFast(tokenizer_object=tok, **SPECIAL_TOKENS)


def build_tiny_model(data_dir: str | Path, out_dir: str | Path, spec: TinyModelSpec | None = None) -> Path:
    """Train the tokenizer on ``data_dir``'s texts, build the Llama, save both to ``out_dir``."""


    spec = spec or TinyModelSpec()
    problems = spec.check()
    if problems:
        raise ValueError("; ".join(problems))
    rows = load_rows(data_dir)
    if not rows:
        raise ValueError(f"dataset {data_dir} is empty")
    tokenizer = train_tokenizer(_corpus(rows), spec.vocab_size, spec.numbers)
    config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=spec.hidden_size, num_hidden_layers=spec.num_layers,
        num_attention_heads=spec.num_heads, num_key_value_heads=spec.num_heads,
        intermediate_size=spec.intermediate_size, max_position_embeddings=spec.max_position_embeddings,
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id, tie_word_embeddings=True, initializer_range=0.02,
    )
    torch.manual_seed(spec.seed)
    model = LlamaForCausalLM(config)
    # The (tied) embedding stays frozen under LoRA, so it bounds every logit: |h·e| ≤ |h| |e| with
    # |h| = √d after the final RMSNorm. The usual std 0.02 gives |e| ≈ 0.02 √d and logits within about ±2.6
    # at d = 128, too flat for any peaked prediction (SFT stalls near 4.3 nats/token); std 1/√d gives unit
    # rows and logits up to √d ≈ 11 (SFT reaches ≈ 1.4 nats/token in 100 steps on a generated dataset).
    with torch.no_grad():
        model.get_input_embeddings().weight.normal_(0.0, EMBED_STD_SCALE / math.sqrt(spec.hidden_size))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    n_params = sum(p.numel() for p in model.parameters())
    meta = {"spec": asdict(spec), "vocab_size": len(tokenizer), "parameters": n_params,
            "source_dataset": str(data_dir), "rows": len(rows)}
    (out / "tiny_model.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out
