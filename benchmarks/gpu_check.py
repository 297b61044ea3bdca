"""GPU check: bf16 + 8-bit AdamW + gradient checkpointing (+ QLoRA) on a ~1B-class Llama, packed vs naive.

    python benchmarks/gpu_check.py --out runs/gpu_check        # one CUDA GPU, a few minutes

Builds a randomly initialised Llama from a config (TinyLlama-1.1B shapes: hidden 2048, 22 layers,
32 heads / 4 KV heads, intermediate 5632, vocabulary 32000; no download), saves it once in bf16 to a
temporary directory, and loads it back through ``pldpo.training.model`` the way training does:

1. ``bf16-packed``  bf16 base, LoRA r=32 on the seven projections, bf16 autocast, non-reentrant
   gradient checkpointing, bitsandbytes 8-bit AdamW, packed prefix-shared rows;
2. ``bf16-naive``   the same with naive padded rows;
3. ``qlora-packed`` 4-bit NF4 base (QLoRA), otherwise as 1.

Each training step is the full PL-DPO + NLL step (reference forward with the adapter disabled,
policy forward, loss, backward, optimiser step). Records samples/s, tokens/s, peak GPU memory
and the packed/naive ratio in ``OUT/gpu_check.json`` and prints a table. Refuses to run without
CUDA (QLoRA and the timings are GPU-only).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch


def build_checkpoint(directory: Path, args) -> None:
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    cfg = LlamaConfig(vocab_size=32000, hidden_size=2048, num_hidden_layers=args.layers, num_attention_heads=32,
                      num_key_value_heads=4, intermediate_size=5632, max_position_embeddings=4096,
                      bos_token_id=1, eos_token_id=2, pad_token_id=0, tie_word_embeddings=False)
    with torch.device("cuda"):
        model = LlamaForCausalLM(cfg).to(torch.bfloat16)
    model.save_pretrained(directory)
    del model
    torch.cuda.empty_cache()


def synthetic_samples(args):
    from pldpo.training.data import Sample

    g = torch.Generator().manual_seed(0)
    return [Sample(str(i), "turn", 0.35, torch.randint(3, 32000, (args.prompt,), generator=g).tolist(),
                   [torch.randint(3, 32000, (args.cand,), generator=g).tolist() for _ in range(args.m)])
            for i in range(args.batch)]


def run_mode(path: Path, name: str, *, four_bit: bool, packed: bool, args) -> dict:
    from pldpo.training.config import LoraConfig, ModelConfig, TrainConfig
    from pldpo.training.loss import pl_dpo_loss
    from pldpo.training.model import apply_lora, build_optimizer, load_base_model
    from pldpo.training.packing import collate, forward_logps

    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    model = load_base_model(ModelConfig(name_or_path=str(path), dtype="bfloat16", attn_implementation="sdpa",
                                        load_in_4bit=four_bit), gradient_checkpointing=True)
    if not four_bit:
        model = model.to("cuda")
    model = apply_lora(model, LoraConfig(), gradient_checkpointing=True, quantized=four_bit).train()
    opt = build_optimizer(model.parameters(), TrainConfig(optimizer="adamw_8bit", lr=1e-5))
    samples = synthetic_samples(args)

    def step() -> int:
        batch = collate(samples, 0, packed=packed).to("cuda")
        with torch.autocast("cuda", dtype=torch.bfloat16):
            with torch.no_grad(), model.disable_adapter():
                ref = forward_logps(model, batch).logps
            out = forward_logps(model, batch)
            nll = -out.logps[:, 0] / out.token_counts[:, 0]
            loss = pl_dpo_loss(out.logps, ref, batch.beta, mask=batch.mask, chosen_nll=nll,
                               nll_weight=0.1).loss.mean()
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            raise RuntimeError(f"{name}: non-finite loss")
        return batch.num_tokens

    for _ in range(args.warmup):
        step()
    torch.cuda.synchronize()
    t0, tokens = time.perf_counter(), 0
    for _ in range(args.steps):
        tokens += step()
    torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    result = {"mode": name, "samples_per_s": args.steps * args.batch / wall, "tokens_per_s": tokens / wall,
              "step_s": wall / args.steps, "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30,
              "optimizer": type(opt).__name__,
              "parameters": sum(p.numel() for p in model.parameters())}
    model = opt = None  # free GPU memory before the next mode
    torch.cuda.empty_cache()
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/gpu_check")
    p.add_argument("--layers", type=int, default=22)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--m", type=int, default=4)
    p.add_argument("--prompt", type=int, default=200)
    p.add_argument("--cand", type=int, default=30)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--skip-qlora", action="store_true")
    args = p.parse_args()
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA GPU visible. This check measures bf16 autocast, 8-bit AdamW, gradient "
              "checkpointing and QLoRA (4-bit, GPU-only) on a ~1B model; run it on a GPU machine. "
              "For CPU figures use benchmarks/bench_packing.py.", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        build_checkpoint(Path(tmp), args)
        modes = [("bf16-packed", False, True), ("bf16-naive", False, False)]
        if not args.skip_qlora:
            modes.append(("qlora-packed", True, True))
        for name, four_bit, packed in modes:
            try:
                results.append(run_mode(Path(tmp), name, four_bit=four_bit, packed=packed, args=args))
            except Exception as exc:  # record and go on: one failing mode must not hide the others
                results.append({"mode": name, "error": f"{type(exc).__name__}: {exc}"})
            print(json.dumps(results[-1]), flush=True)
    by = {r["mode"]: r for r in results}
    summary = {"device": torch.cuda.get_device_name(0), "batch": args.batch, "m": args.m, "prompt": args.prompt,
               "cand": args.cand, "results": results}
    if "samples_per_s" in by.get("bf16-packed", {}) and "samples_per_s" in by.get("bf16-naive", {}):
        summary["packed_over_naive"] = by["bf16-packed"]["samples_per_s"] / by["bf16-naive"]["samples_per_s"]
    (out / "gpu_check.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\n{summary['device']}: B={args.batch} M={args.m} prompt={args.prompt} candidates={args.cand}")
    for r in results:
        if "error" in r:
            print(f"  {r['mode']:<13} ERROR {r['error']}")
        else:
            print(f"  {r['mode']:<13} {r['samples_per_s']:7.2f} samples/s {r['tokens_per_s']:9.0f} tokens/s "
                  f"peak {r['peak_mem_gib']:6.2f} GiB  ({r['optimizer']})")
    if "packed_over_naive" in summary:
        print(f"  packed / naive: {summary['packed_over_naive']:.2f}x")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
