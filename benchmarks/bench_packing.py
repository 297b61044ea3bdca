"""Packed prefix-shared vs naive padded training steps, side by side in one run (DESIGN §5).

    python benchmarks/bench_packing.py                      # CPU, about a minute
    python benchmarks/bench_packing.py --hidden 1024 --layers 8 --device cuda
    python benchmarks/bench_packing.py --model runs/smollm2 --batch 1 --blocks 2 --steps 1   # a real checkpoint

Same randomly initialised Llama (built from a config, no download; ``--model DIR`` loads a saved
model instead, e.g. the SmolLM2-135M-Instruct import of docs/real_checkpoint.md, and draws the
token ids from its vocabulary), same LoRA
(r=32 on the seven projections), same synthetic samples: M candidates of
``--cand`` tokens after a ``--prompt``-token prompt. One training step = the
reference forward (adapter disabled, no grad) + the policy forward + PL-DPO
loss + backward + AdamW step. Steps of the two layouts are interleaved in
blocks so machine-load drift hits both alike.

Prints samples/s of each layout and their ratio (floor: packed ≥ 2.3× naive;
the token-count limit is M(P+R) / (P+MR) ≈ 2.9× at M=4, P=200, R=30), the
share of step time spent outside the model's forward and backward (floor
≤ 15 %), and the peak memory of each layout (CUDA: max allocated; CPU: peak
RSS growth of a fresh process over its first 3 steps, AdamW state included).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch
from peft import LoraConfig, get_peft_model
from transformers import AutoModelForCausalLM, LlamaConfig, LlamaForCausalLM


def build(args):
    torch.manual_seed(0)
    if args.model:
        model = AutoModelForCausalLM.from_pretrained(args.model, dtype=torch.float32, attn_implementation=args.attn)
        args.vocab = model.config.vocab_size
        return _with_lora(model.to(args.device))
    cfg = LlamaConfig(vocab_size=args.vocab, hidden_size=args.hidden, num_hidden_layers=args.layers,
                      num_attention_heads=args.heads, num_key_value_heads=args.heads,
                      intermediate_size=args.intermediate, max_position_embeddings=4096,
                      attn_implementation=args.attn)
    return _with_lora(LlamaForCausalLM(cfg).to(args.device))


def _with_lora(model):
    lora = LoraConfig(r=32, lora_alpha=32, lora_dropout=0.0, task_type="CAUSAL_LM",
                      target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    model = get_peft_model(model, lora).train()
    return model, torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)


def samples(args, seed=0):
    from pldpo.training.data import Sample

    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(args.batch):
        prompt = torch.randint(4, args.vocab, (args.prompt,), generator=g).tolist()
        cands = [torch.randint(4, args.vocab, (args.cand,), generator=g).tolist() for _ in range(args.m)]
        out.append(Sample(str(i), "turn", 0.35, prompt, cands))
    return out


class ModelTimer:
    """Wall time inside ``model(...)`` calls (forward hooks) and ``backward``."""

    def __init__(self, model, device):
        self.t, self.device, self._start = 0.0, device, None
        model.register_forward_pre_hook(lambda m, a: self._begin())
        model.register_forward_hook(lambda m, a, o: self._end())

    def sync(self):
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()

    def _begin(self):
        self.sync()
        self._start = time.perf_counter()

    def _end(self):
        self.sync()
        self.t += time.perf_counter() - self._start


def step(model, opt, batch_samples, packed, timer):
    from pldpo.training.loss import pl_dpo_loss
    from pldpo.training.packing import collate, forward_logps

    batch = collate(batch_samples, 0, packed=packed).to(timer.device)
    with torch.no_grad(), model.disable_adapter():
        ref = forward_logps(model, batch).logps
    out = forward_logps(model, batch)
    nll = -out.logps[:, 0] / out.token_counts[:, 0]
    loss = pl_dpo_loss(out.logps, ref, batch.beta, mask=batch.mask, chosen_nll=nll, nll_weight=0.1).loss.mean()
    timer.sync()
    t0 = time.perf_counter()
    loss.backward()
    timer.sync()
    timer.t += time.perf_counter() - t0
    opt.step()
    opt.zero_grad(set_to_none=True)
    return batch.num_tokens


class RssSampler:
    """[MiB] peak growth of the resident set over a baseline, sampled every 1 ms in a thread (Linux)."""

    def __init__(self):
        import threading

        self.page = os.sysconf("SC_PAGE_SIZE")
        self.base = self.peak = self.rss()
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def rss(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self.page

    def _run(self):
        while self.running:
            self.peak = max(self.peak, self.rss())
            time.sleep(0.001)

    def stop(self) -> float:
        self.running = False
        self.thread.join()
        return (max(self.peak, self.rss()) - self.base) / 2**20


def peak_memory_child(args, packed: bool) -> float:
    """[MiB] peak memory of ``--steps-mem`` steps of one layout, in a fresh process."""
    cmd = [sys.executable, __file__, "--memory-only", "packed" if packed else "naive",
           *[a for a in sys.argv[1:] if a != "--no-memory"]]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--m", type=int, default=4, help="candidates per sample")
    p.add_argument("--prompt", type=int, default=200, help="prompt tokens")
    p.add_argument("--cand", type=int, default=30, help="tokens per candidate")
    p.add_argument("--batch", type=int, default=2, help="samples per step")
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--intermediate", type=int, default=688)
    p.add_argument("--vocab", type=int, default=4096)
    p.add_argument("--model", default=None, help="a saved model folder instead of the random Llama (sizes above unused)")
    p.add_argument("--attn", default="sdpa", choices=["sdpa", "eager"])
    p.add_argument("--blocks", type=int, default=3, help="interleaved timing blocks per layout")
    p.add_argument("--steps", type=int, default=2, help="steps per block")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU intra-op threads (default 1: stable timings on shared cores; 0 = torch default)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurement")
    p.add_argument("--memory-only", choices=["packed", "naive"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    model, opt = build(args)
    timer = ModelTimer(model, args.device)
    data = samples(args)
    if args.memory_only:
        packed = args.memory_only == "packed"
        if args.device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        sampler = RssSampler()  # model built, no step yet: the baseline is the current RSS
        for _ in range(3):
            step(model, opt, data, packed, timer)
        if args.device.startswith("cuda"):
            peak = (torch.cuda.max_memory_allocated() - base) / 2**20
        else:
            peak = sampler.stop()
        print(json.dumps({"peak_mib": peak}))
        return 0

    n_params = sum(p.numel() for p in model.parameters())
    print(f"model: {args.model or 'random Llama'}, {n_params / 1e6:.1f} M parameters, device {args.device}, threads {torch.get_num_threads()}, "
          f"M={args.m}, prompt={args.prompt}, candidates={args.cand} tokens, batch={args.batch}")
    for packed in (True, False):  # warm-up
        step(model, opt, data, packed, timer)
    wall = {True: 0.0, False: 0.0}
    inside = {True: 0.0, False: 0.0}
    tokens = {True: 0, False: 0}
    n = {True: 0, False: 0}
    for _ in range(args.blocks):
        for packed in (True, False):
            timer.t = 0.0
            timer.sync()
            t0 = time.perf_counter()
            for _ in range(args.steps):
                tokens[packed] += step(model, opt, data, packed, timer)
            timer.sync()
            wall[packed] += time.perf_counter() - t0
            inside[packed] += timer.t
            n[packed] += args.steps * args.batch
    rate = {k: n[k] / wall[k] for k in wall}
    limit = args.m * (args.prompt + args.cand) / (args.prompt + args.m * args.cand)
    for k, name in ((True, "packed"), (False, "naive")):
        print(f"{name:>6}: {rate[k]:8.4f} samples/s  {tokens[k] / wall[k]:9.0f} tokens/s  "
              f"step time outside model forward/backward {100 * (1 - inside[k] / wall[k]):5.1f} %")
    ratio = rate[True] / rate[False]
    print(f"packed / naive: {ratio:.2f}x  (token-count limit {limit:.2f}x; floor 2.30x: "
          f"{'PASS' if ratio >= 2.3 else 'FAIL'})")
    share = 100 * (1 - inside[True] / wall[True])
    print(f"packed step time outside model forward/backward: {share:.1f} % (floor <= 15 %: "
          f"{'PASS' if share <= 15 else 'FAIL'})")
    if not args.no_memory:
        mem = {k: peak_memory_child(args, k) for k in (True, False)}
        print(f"peak memory of a step: packed {mem[True]:.0f} MiB, naive {mem[False]:.0f} MiB "
              f"({'CUDA max allocated' if args.device.startswith('cuda') else 'CPU peak RSS growth'})")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    sys.exit(main())
