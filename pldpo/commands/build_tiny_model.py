"""``pldpo build-tiny-model``: its options. The tokenizer and model: :mod:`pldpo.training.tiny_model` (its docstring is this command's help)."""

from __future__ import annotations

import argparse
import json

from data_gen.output_dir import claim_output_dir
from pldpo.training import tiny_model
from pldpo.training.tiny_model import NUMBER_MODES, TinyModelSpec, build_tiny_model

HELP = tiny_model.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TinyModelSpec()
    parser.add_argument("--data", required=True, help="preference dataset directory (`pldpo generate` output)")
    parser.add_argument("--out", required=True, help="output directory for the model and tokenizer")
    parser.add_argument("--vocab-size", type=int, default=d.vocab_size)
    parser.add_argument("--hidden-size", type=int, default=d.hidden_size)
    parser.add_argument("--num-layers", type=int, default=d.num_layers)
    parser.add_argument("--num-heads", type=int, default=d.num_heads)
    parser.add_argument("--intermediate-size", type=int, default=d.intermediate_size)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--numbers", choices=NUMBER_MODES, default=d.numbers,
                        help="digits: each digit, sign and decimal point its own token (default); bpe: plain BPE")


def run(args: argparse.Namespace) -> int:
    spec = TinyModelSpec(vocab_size=args.vocab_size, hidden_size=args.hidden_size, num_layers=args.num_layers,
                         num_heads=args.num_heads, intermediate_size=args.intermediate_size, seed=args.seed,
                         numbers=args.numbers)
    with claim_output_dir(args.out, "model", inputs=[args.data]):  # locked; never a folder pldpo did not make
        out = build_tiny_model(args.data, args.out, spec)
    meta = json.loads((out / "tiny_model.json").read_text())
    print(f"tiny model: {meta['parameters'] / 1e6:.2f} M parameters, vocabulary {meta['vocab_size']} -> {out}")
    return 0
