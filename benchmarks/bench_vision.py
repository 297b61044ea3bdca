"""Training steps with and without a visual prefix, packed vs naive, side by side in one run (DESIGN §5, #17).

    python benchmarks/bench_vision.py                      # CPU, about a minute
    python benchmarks/bench_vision.py --hidden 1024 --layers 8 --device cuda --steps 20

Same randomly initialised Llama (built from a config, no download), same LoRA (r=32 on the seven
projections), same synthetic samples (M candidates of ``--cand`` tokens after a ``--prompt``-token
prompt). With ``bev`` each sample also carries a 7 × 64 × 64 raster (``data_gen.bev`` of a fixed
scene) encoded by ``pldpo.training.vision.BevEncoder`` into ``--tokens`` prefix tokens, once per sample and
shared by every candidate and by the reference pass. One step = encoder + reference forward
(adapter disabled, frozen encoder copy, no grad) + policy forward + PL-DPO loss + backward +
AdamW step over LoRA and encoder. The four configurations are interleaved in blocks so machine-load
drift hits all alike.

Prints samples/s and tokens/s (real tokens of the batch layout, prefix slots included) per
configuration, and each one's slowdown from the visual prefix.
"""

from __future__ import annotations

import argparse
import time

import torch


def build(args):
    from peft import LoraConfig, get_peft_model
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    cfg = LlamaConfig(vocab_size=args.vocab, hidden_size=args.hidden, num_hidden_layers=args.layers,
                      num_attention_heads=args.heads, num_key_value_heads=args.heads,
                      intermediate_size=args.intermediate, max_position_embeddings=4096, attn_implementation="sdpa")
    model = LlamaForCausalLM(cfg).to(args.device)
    lora = LoraConfig(r=32, lora_alpha=32, lora_dropout=0.0, task_type="CAUSAL_LM",
                      target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    return get_peft_model(model, lora).train()


def make_samples(args):
    from data_gen.bev import render_bev
    from pldpo.training.data import Sample

    scene = {"schema": 1, "ego": {"speed": 6.0, "yaw_rate": 0.0, "speed_limit": 8.3}, "command": "left",
             "road": {"junction_ahead_m": 20.0, "in_junction": False, "lanes_left_open": False,
                      "lanes_right_open": True, "curvature": 0.0},
             "signal": {"state": "red", "elapsed_s": 2.0, "distance_m": 18.0, "stop_sign": False},
             "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
             "actors": [{"id": 1, "kind": "vehicle", "x": 14.0, "y": 0.0, "vx": 5.0, "vy": 0.0}]}
    raster = render_bev(scene)
    g = torch.Generator().manual_seed(0)
    out = []
    for i in range(args.batch):
        prompt = torch.randint(4, args.vocab, (args.prompt,), generator=g).tolist()
        cands = [torch.randint(4, args.vocab, (args.cand,), generator=g).tolist() for _ in range(args.m)]
        out.append(Sample(str(i), "turn", 0.35, prompt, cands, visual=raster))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--intermediate", type=int, default=688)
    p.add_argument("--vocab", type=int, default=2048)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--m", type=int, default=4, help="candidates per sample")
    p.add_argument("--prompt", type=int, default=200, help="prompt tokens")
    p.add_argument("--cand", type=int, default=30, help="tokens per candidate")
    p.add_argument("--tokens", type=int, default=16, help="visual prefix tokens L (a square)")
    p.add_argument("--steps", type=int, default=6, help="timed steps per configuration")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="CPU intra-op threads")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from pldpo.training.loss import pl_dpo_loss
    from pldpo.training.packing import collate, forward_logps
    from pldpo.training.vision import BevEncoder, frozen_copy, prefix_embeds

    model = build(args)
    torch.manual_seed(1)
    encoder = BevEncoder(args.hidden, args.tokens).to(args.device)
    ref_encoder = frozen_copy(encoder)
    params = [q for q in model.parameters() if q.requires_grad] + list(encoder.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)
    samples = make_samples(args)

    def step(packed: bool, vision: bool) -> int:
        L = args.tokens if vision else 0
        batch = collate(samples, 0, packed=packed, prefix_len=L).to(args.device)
        with torch.no_grad(), model.disable_adapter():
            ref = forward_logps(model, batch, prefix_embeds=prefix_embeds(ref_encoder, samples, args.device)
                                if vision else None).logps
        prefix = prefix_embeds(encoder, samples, args.device) if vision else None  # (B, L, H), once for all M
        out = forward_logps(model, batch, prefix_embeds=prefix)
        loss = pl_dpo_loss(out.logps, ref, batch.beta, mask=batch.mask,
                           chosen_nll=-out.logps[:, 0] / out.token_counts[:, 0], nll_weight=0.1).loss.mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return batch.num_tokens

    configs = [(packed, vision) for packed in (True, False) for vision in (False, True)]
    for c in configs:
        for _ in range(args.warmup):
            step(*c)
    elapsed = {c: 0.0 for c in configs}
    tokens = {c: 0 for c in configs}
    for _ in range(args.steps):  # interleaved: one step of each configuration per round
        for c in configs:
            t0 = time.perf_counter()
            tokens[c] += step(*c)
            elapsed[c] += time.perf_counter() - t0

    print(f"hidden {args.hidden}, layers {args.layers}, B={args.batch}, M={args.m}, prompt {args.prompt}, "
          f"candidate {args.cand} tokens, visual prefix L={args.tokens}, device {args.device}, "
          f"{args.steps} steps each")
    print(f"{'layout':<8} {'prefix':<8} {'samples/s':>10} {'tokens/s':>10} {'tokens/step':>12} {'vs text':>8}")
    for packed in (True, False):
        base = None
        for vision in (False, True):
            c = (packed, vision)
            sps = args.steps * args.batch / elapsed[c]
            tps = tokens[c] / elapsed[c]
            base = sps if base is None else base
            print(f"{'packed' if packed else 'naive':<8} {'bev' if vision else 'none':<8} {sps:>10.2f} {tps:>10.0f} "
                  f"{tokens[c] // args.steps:>12d} {sps / base:>7.2f}×")
    pv, nv = (True, True), (False, True)
    print(f"packed / naive with the visual prefix: {elapsed[nv] / elapsed[pv]:.2f}× samples/s")


if __name__ == "__main__":
    main()
