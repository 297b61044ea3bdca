"""Rankings per second: the pldpo listwise trainer vs TRL's ``DPOTrainer`` fed the same rankings as pairs.

    pip install -e ".[bench]"                     # TRL (trl>=1.0) is an optional extra
    python benchmarks/bench_vs_trl.py --json bench_vs_trl.json          # CPU defaults, ~2 min on 2 cores
    python benchmarks/bench_vs_trl.py --hidden 1024 --layers 8 --batch 8 --vocab 32000 --bf16   # on a GPU
    python benchmarks/bench_vs_trl.py --model runs/smollm2 --batch 1 --warmup 1 --steps 2 --runs trl,pl

One side-by-side run on one machine. The parent process builds everything once
(untimed): a byte-level BPE tokenizer and a randomly initialised Llama from a
``LlamaConfig`` (no download), or with ``--model DIR`` a saved model and its own tokenizer
(e.g. the SmolLM2-135M-Instruct import of docs/real_checkpoint.md; the size options are then
unused), N synthetic rankings with M candidates (1 chosen +
M−1 rejected; prompt P tokens with BOS, candidates R tokens with EOS), written as a
dataset in the preference schema v1 (``scene_type`` "turn", β = 0.35) for pldpo and
as M−1 pairwise rows per ranking (prompt, chosen, rejected_j) for TRL. Each trainer
then runs in its own fresh subprocess, back to back, on the same rankings:

=========  ======================================================================================
run        what it is
=========  ======================================================================================
``trl``    ``trl.DPOTrainer(model, args=DPOConfig(...), processing_class=tokenizer,
           peft_config=LoraConfig(...)).train()``: reference = adapter disabled (TRL's default
           with PEFT), sigmoid loss, ``per_device_train_batch_size`` = B·(M−1) pairs
``pl``     ``pldpo.training.trainer.train(cfg)``: stage pldpo, packed prefix-shared rows (DESIGN §5),
           Plackett-Luce loss, reference = adapter disabled, batch B rankings
``pairs``  the same packed pass with ``loss.type=dpo_pairs`` (pairwise loss, TRL's objective)
``naive``  ``loss.type=pl`` with ``train.packed=false`` (one padded row per candidate)
=========  ======================================================================================

The same on every side: the weights, LoRA (r = 32, α = 32, dropout 0, q/k/v/o/gate/up/down),
torch AdamW (lr 1e-5, no weight decay, grad-norm clip 1.0), β = 0.35, float32 on CPU
(``--bf16``: bf16 weights + bf16 autocast), sdpa attention, no gradient checkpointing
(``--grad-ckpt`` turns it on for both), one optimiser step per B rankings, no evaluation,
``--threads`` CPU threads. λ·NLL is off (``loss.nll_weight=0``) so that ``pairs`` optimises
exactly TRL's objective (the NLL term would reuse the policy forward anyway).

What is timed: a global torch optimiser step hook (:class:`StepClock`) stamps wall time
and process CPU time after every AdamW step, in both trainers alike. Steps
``warmup+1 … warmup+steps`` are timed; each covers fetching/collating the batch, the
reference forward, the policy forward and backward, the loss, clipping, the AdamW step and
the trainer's own per-step logging. Model loading, tokenisation, TRL's dataset preparation,
the warm-up steps, checkpoint and adapter saving are outside. Reported: rankings/s =
B / median wall step, and rankings per CPU-second (timed rankings / process CPU time).
On a machine shared with other jobs the wall figures swing several-fold between runs;
with one thread per run (the default) CPU time is what other processes' load does not
inflate, so compare the CPU column there. On a GPU the wall figures are the ones (the
hook synchronises CUDA before each stamp).

Tokens per ranking (real tokens, padding excluded; each side runs the policy forward
and a reference forward over the same tokens, so "processed" is twice the forward):

    pldpo packed   P + Σ_c R_c                 (= P + M·R)
    pldpo naive    Σ_c (P + R_c)               (= M·(P + R))
    TRL pairs      Σ_{j≥2} (2P + R_1 + R_j)    (= (M−1)·2·(P + R))

With the defaults (P = 200, R = 30, M = 4): 2×320, 2×920 and 2×1380 tokens.
pldpo materialises the logits of every packed position, TRL's fused LM head only those
of completion tokens; with a large ``--vocab`` relative to ``--hidden`` that narrows
the gap.

Peak memory: CPU = peak RSS of the run's process (``ru_maxrss``) minus its RSS after
the imports (weights + activations + optimiser state + data); GPU =
``torch.cuda.max_memory_allocated`` of the run.

Measured with the defaults (1 thread per run, float32, 3.5 M-parameter Llama, vocabulary
560, 4 rankings per step, 2 + 8 steps; about 1.5-2 min) on a shared, noisy 2-core CPU
machine, two runs: rankings per CPU-second TRL 2.1 / 2.1, pldpo PL packed 9.2 / 9.3
(4.3× / 4.6× TRL), pairs loss packed 9.1 / 8.9, PL naive 3.4 / 3.5 (1.6× / 1.7× TRL;
packing alone 2.7×); wall-clock PL packed / TRL 3.3× / 4.6×. With torch's default two
threads per run (earlier, shorter runs) the wall ratio swung between 0.6× and 2.1×:
other jobs' load, not the trainers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

RUNS = ("trl", "pl", "pairs", "naive")
RUN_LABELS = {
    "trl": "TRL DPOTrainer, pairs, sigmoid",
    "pl": "pldpo PL loss, packed",
    "pairs": "pldpo pairs loss, packed",
    "naive": "pldpo PL loss, naive padded",
}
SCENE_TYPE = "turn"  # every synthetic ranking; β from the paper table (DESIGN §3)
BETA = 0.35  # [-] β of SCENE_TYPE, given to TRL as its single β
LORA_R = 32
LORA_ALPHA = 32
LR = 1e-5  # [1/step] same peak learning rate on both sides (irrelevant to speed)
TOKENIZER_CORPUS = 4000  # texts of each kind the benchmark's tokenizer is trained on
TOKENIZER_VOCAB = 2048  # upper bound of its BPE vocabulary (numbers split into digit groups: ~550 are used)
WORKER_TIMEOUT = 3600  # [s] one trainer run
HEAD_DIM = 64  # attention head size of the benchmark model
MIN_PROMPT_TOKENS = 72  # the longest header + instruction of the generator is 65 tokens
MIN_CANDIDATE_TOKENS = 20  # "waypoints:" + one waypoint + speed + EOS is at most 17 tokens
INSTALL_HINT = 'TRL is not installed: this benchmark needs the optional extra, run  pip install -e ".[bench]"'


@dataclass
class BenchSettings:
    """Knobs of one benchmark run (saved as ``settings.json`` in the work directory)."""

    batch: int = 4  # rankings per optimiser step on every side (TRL: batch·(M−1) pairs)
    steps: int = 8  # timed optimiser steps per run
    warmup: int = 2  # untimed optimiser steps before them (the first one is slow everywhere)
    candidates: int = 4  # M = 1 chosen + M−1 rejected
    prompt_tokens: int = 200  # P, BOS included
    candidate_tokens: int = 30  # R (approximate: whole waypoints), EOS included
    hidden: int = 256  # model width
    layers: int = 4
    vocab: int = 0  # rows of the model's embedding / LM head (0 = the tokenizer's size; extra rows unused)
    bf16: bool = False  # bf16 weights + autocast (GPU)
    grad_ckpt: bool = False  # non-reentrant gradient checkpointing on both sides
    threads: int = 1  # CPU threads per run (torch + OpenMP/MKL); 0 = torch's default (all cores)
    seed: int = 0
    model: str = ""  # a saved model folder (with its tokenizer) instead of the random Llama; "" = build one

    @property
    def rankings(self) -> int:
        """N: every run sees each ranking once."""
        return self.batch * (self.warmup + self.steps)

    @property
    def heads(self) -> int:
        """Attention heads of head size 64 (at least 1)."""
        return max(1, self.hidden // HEAD_DIM)

    @property
    def intermediate(self) -> int:
        """LLaMA's MLP width ≈ 8/3 · hidden, rounded up to a multiple of 64."""
        return -(-8 * self.hidden // (3 * 64)) * 64

    def check(self) -> list[str]:
        problems = [f"{name} must be >= 1, got {getattr(self, name)}"
                    for name in ("batch", "steps", "hidden", "layers") if getattr(self, name) < 1]
        if self.warmup < 1:
            problems.append(f"warmup must be >= 1 (the step clock starts at the end of a step), got {self.warmup}")
        if self.candidates < 2:
            problems.append(f"candidates must be >= 2 (1 chosen + at least 1 rejected), got {self.candidates}")
        if self.prompt_tokens < MIN_PROMPT_TOKENS:
            problems.append(f"prompt_tokens must be >= {MIN_PROMPT_TOKENS} (header + instruction), "
                            f"got {self.prompt_tokens}")
        if self.candidate_tokens < MIN_CANDIDATE_TOKENS:
            problems.append(f"candidate_tokens must be >= {MIN_CANDIDATE_TOKENS} (one waypoint + speed + EOS), "
                            f"got {self.candidate_tokens}")
        if self.threads < 0:
            problems.append(f"threads must be >= 0 (0 = torch's default), got {self.threads}")
        if self.vocab < 0:
            problems.append(f"vocab must be >= 0 (0 = the tokenizer's size), got {self.vocab}")
        if self.hidden % HEAD_DIM:
            problems.append(f"hidden must be a multiple of 64 (head size), got {self.hidden}")
        if self.model and not (Path(self.model) / "config.json").is_file():
            problems.append(f"model {self.model}: not a saved model folder (no config.json in it)")
        return problems


# ------------------------------------------------------------------------------------------------ #
# Synthetic rankings
# ------------------------------------------------------------------------------------------------ #
KINDS = ("pedestrian", "cyclist", "vehicle", "parked car", "truck")
ZONES = ("ahead", "ahead-left", "ahead-right", "left", "right", "behind")
FILLERS = (" clear", " dry", " road", " lane", " ahead", " the")  # prompt words the tokenizer learns as one token
ACTION_WORDS = (" keep", " lane", " slow", " go")  # one-token meta-action words that end a candidate exactly at R


def _header(rng: np.random.Generator) -> str:
    return (f"[EGO] speed {rng.integers(5, 50)} km/h, limit {rng.choice([30, 40, 50])} km/h. "
            f"[ROAD] junction in {rng.integers(5, 60)} m, curvature {rng.uniform(-0.05, 0.05):.3f}. "
            f"[SIGNAL] {rng.choice(['green', 'red', 'amber'])} light at {rng.integers(8, 60)} m "
            f"for {rng.uniform(0, 9):.1f} s.")


def _actor(rng: np.random.Generator) -> str:
    return (f" A {rng.choice(KINDS)} at {rng.uniform(2, 50):.1f} m {rng.choice(ZONES)}, "
            f"moving at {rng.integers(0, 40)} km/h.")


def _instruction(rng: np.random.Generator) -> str:
    side = rng.choice(["left", "right"])
    return (f" Turn {side} at the junction in {rng.integers(5, 40)} m, YIELD to the {rng.choice(KINDS)} "
            f"crossing from the {side} BEFORE turning.")


def _waypoint(rng: np.random.Generator, k: int, speed: float) -> tuple[float, float]:
    return round(0.5 * k * speed, 1) + 0.0, round(float(rng.uniform(-0.6, 0.6)) * k / 5, 1) + 0.0  # no "-0.0"


def _action_text(points: list[tuple[float, float]], speed: float, words: tuple[str, ...] = ()) -> str:
    return ("waypoints:" + "".join(f" ({x:.1f},{y:.1f})" for x, y in points) + f" speed: {speed:.1f}"
            + "".join(words))


def tokenizer_corpus(n: int, seed: int) -> list[str]:
    """Texts from the same generators as the rankings, to train the benchmark's tokenizer on."""
    rng = np.random.default_rng(seed + 7919)
    texts = ["".join(FILLERS + ACTION_WORDS) * 50]
    for _ in range(n):
        speed = float(rng.uniform(0, 12))
        texts += [_header(rng) + _actor(rng) + _instruction(rng),
                  _action_text([_waypoint(rng, k, speed) for k in range(1, 6)], speed)]
    return texts


def build_tokenizer(settings: BenchSettings):
    """Byte-level BPE trained on the synthetic corpus (``pldpo.training.tiny_model.train_tokenizer``), or
    ``settings.model``'s own tokenizer."""
    from pldpo.training.model import load_tokenizer
    from pldpo.training.tiny_model import train_tokenizer

    if settings.model:
        return load_tokenizer(settings.model)
    return train_tokenizer(tokenizer_corpus(TOKENIZER_CORPUS, settings.seed), TOKENIZER_VOCAB)


class _Counter:
    """Token counts of text pieces that start at a pre-token boundary (a leading space or the text start).

    Byte-level BPE splits text before each space, so the token count of a text
    joined from such pieces is the sum of the pieces' counts.
    """

    def __init__(self, tokenizer):
        self.tokenizer = tokenizer
        self.bos = 1 if tokenizer("x")["input_ids"][0] == tokenizer.bos_token_id else 0

    def __call__(self, piece: str) -> int:
        return len(self.tokenizer(piece, add_special_tokens=False)["input_ids"])


def _prompt(rng: np.random.Generator, count: _Counter, target: int) -> str:
    """≈ ``target`` tokens (BOS included): header, actor sentences, one-token fillers, the instruction last."""
    head, tail = _header(rng), _instruction(rng)
    budget = target - count.bos - count(head) - count(tail)
    body = []
    while True:
        actor = _actor(rng)
        n = count(actor)
        if n > budget:
            break
        body.append(actor)
        budget -= n
    ones = _one_token_words(count, FILLERS)
    if budget < 0:
        raise ValueError(f"prompt_tokens={target} is too small for the header and instruction "
                         f"({target - budget} tokens)")
    body += [ones[int(rng.integers(len(ones)))] for _ in range(budget)]
    return head + "".join(body) + tail


def _one_token_words(count: _Counter, words: tuple[str, ...]) -> list[str]:
    ones = [w for w in words if count(w) == 1]
    if not ones:
        raise RuntimeError(f"the benchmark tokenizer splits every one of {words}; cannot size texts exactly")
    return ones


def _candidate(rng: np.random.Generator, count: _Counter, target: int) -> tuple[str, list[float]]:
    """Action text of ``target`` tokens (EOS included): whole waypoints that fit, the speed, meta-action words."""
    speed = round(float(rng.uniform(0, 12)), 1)
    budget = target - 1 - count("waypoints:") - count(f" speed: {speed:.1f}")
    points: list[tuple[float, float]] = []
    while True:
        point = _waypoint(rng, len(points) + 1, speed)
        n = count(f" ({point[0]:.1f},{point[1]:.1f})")
        if points and n > budget:
            break
        points.append(point)
        budget -= n
    if budget < 0:
        raise ValueError(f"candidate_tokens={target} is too small for one waypoint and the speed "
                         f"({target - budget} tokens)")
    ones = _one_token_words(count, ACTION_WORDS)
    words = tuple(ones[int(rng.integers(len(ones)))] for _ in range(budget))
    return _action_text(points, speed, words), [c for p in points for c in p] + [speed]


def make_rankings(tokenizer, settings: BenchSettings) -> list[dict]:
    """N rankings in the preference dataset schema v1, candidates in rank order (chosen first)."""
    rng = np.random.default_rng(settings.seed)
    count = _Counter(tokenizer)
    rows = []
    for i in range(settings.rankings):
        prompt = _prompt(rng, count, settings.prompt_tokens)
        texts, actions = [], []
        while len(texts) < settings.candidates:
            text, action = _candidate(rng, count, settings.candidate_tokens)
            if text not in texts:  # the trainer rejects duplicate candidates
                texts.append(text)
                actions.append(action)
        M = settings.candidates
        risks = [0.0] + [round(0.2 + 0.6 * j / (M - 1), 3) for j in range(1, M)]
        scene = {"schema": 1, "ego": {"speed": 6.9, "yaw_rate": 0.0, "speed_limit": 8.3}, "command": "left",
                 "road": {"junction_ahead_m": 20.0, "in_junction": False, "lanes_left_open": False,
                          "lanes_right_open": True, "curvature": 0.0},
                 "signal": {"state": "green", "elapsed_s": 3.2, "distance_m": 18.0, "stop_sign": False},
                 "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
                 "actors": []}
        rows.append({
            "id": f"bench-{i:06d}", "schema_version": 1, "town": "town01", "route": i % 4, "seed": i,
            "scene_type": SCENE_TYPE, "beta": BETA, "scene": json.dumps(scene), "prompt": prompt,
            "chosen": texts[0], "rejected": texts[1:], "chosen_risk": risks[0], "rejected_risk": risks[1:],
            "rejected_level": ["medium" if r < 0.5 else "high" for r in risks[1:]],
            "rejected_family": ["over_speed"] * (M - 1),
            "risk_components": json.dumps([{"progress": 1.0 - r, "comfort": r} for r in risks]),
            "action_format": "waypoints", "chosen_action": actions[0], "rejected_actions": actions[1:],
        })
    return rows


def to_pairs(rows: list[dict]) -> list[dict]:
    """TRL's pairwise rows: the chosen candidate against each rejected one (M−1 rows per ranking)."""
    return [{"prompt": r["prompt"], "chosen": r["chosen"], "rejected": rej} for r in rows for rej in r["rejected"]]


def token_counts(prompt_lens, cand_lens) -> dict[str, float]:
    """Mean real tokens per ranking of one forward pass, per layout (see the module docstring).

    ``prompt_lens[i]`` = P_i (BOS included), ``cand_lens[i][c]`` = R_ic (EOS included), c = 0 chosen.
    """
    packed = naive = pairs = 0
    for P, R in zip(prompt_lens, cand_lens, strict=True):
        packed += P + sum(R)
        naive += sum(P + r for r in R)
        pairs += sum(2 * P + R[0] + r for r in R[1:])
    n = len(prompt_lens)
    return {"packed": packed / n, "naive": naive / n, "pairs": pairs / n}


def measure_tokens(rows: list[dict], tokenizer) -> tuple[list[int], list[list[int]]]:
    """P_i and R_ic as pldpo tokenises them: prompt with special tokens, each candidate + EOS."""
    prompt_lens = [len(tokenizer(r["prompt"])["input_ids"]) for r in rows]
    cand_lens = [[len(tokenizer(c, add_special_tokens=False)["input_ids"]) + 1 for c in [r["chosen"], *r["rejected"]]]
                 for r in rows]
    return prompt_lens, cand_lens


def build_model(tokenizer, settings: BenchSettings, out: Path) -> int:
    """Randomly initialised Llama from a ``LlamaConfig``, saved with the tokenizer; returns its parameter count."""
    import torch
    from transformers import AutoModelForCausalLM, LlamaConfig, LlamaForCausalLM

    if settings.model:  # the saved model as it is: linked, not copied
        out.symlink_to(Path(settings.model).resolve(), target_is_directory=True)
        return sum(p.numel() for p in AutoModelForCausalLM.from_pretrained(str(out)).parameters())
    config = LlamaConfig(
        vocab_size=max(len(tokenizer), settings.vocab), hidden_size=settings.hidden, num_hidden_layers=settings.layers,
        num_attention_heads=settings.heads, num_key_value_heads=settings.heads,
        intermediate_size=settings.intermediate,
        max_position_embeddings=max(2048, 2 * (settings.prompt_tokens + settings.candidates * settings.candidate_tokens)),
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id, tie_word_embeddings=False, initializer_range=0.02,
    )
    torch.manual_seed(settings.seed)
    model = LlamaForCausalLM(config)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    return sum(p.numel() for p in model.parameters())


def prepare(settings: BenchSettings, workdir: Path) -> dict:
    """Tokenizer, model, both datasets and ``settings.json`` under ``workdir``; returns the data facts."""
    import datasets
    import transformers

    datasets.disable_progress_bars()
    transformers.utils.logging.disable_progress_bar()
    workdir.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tokenizer(settings)
    rows = make_rankings(tokenizer, settings)
    datasets.Dataset.from_list(rows).save_to_disk(str(workdir / "data"))
    datasets.Dataset.from_list(to_pairs(rows)).save_to_disk(str(workdir / "pairs"))
    n_params = build_model(tokenizer, settings, workdir / "model")
    prompt_lens, cand_lens = measure_tokens(rows, tokenizer)
    (workdir / "settings.json").write_text(json.dumps(asdict(settings), indent=2) + "\n")
    return {"parameters": n_params, "vocab": max(len(tokenizer), settings.vocab), "tokenizer_vocab": len(tokenizer),
            "model": settings.model or f"random Llama {settings.layers} layers x {settings.hidden}",
            "rankings": len(rows),
            "mean_prompt_tokens": float(np.mean(prompt_lens)),
            "mean_candidate_tokens": float(np.mean([r for R in cand_lens for r in R])),
            "forward_tokens_per_ranking": token_counts(prompt_lens, cand_lens)}


# ------------------------------------------------------------------------------------------------ #
# Workers (one fresh process per run)
# ------------------------------------------------------------------------------------------------ #
def _rss_mib() -> float:
    """Current resident set size [MiB]."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mib() -> float:
    """Peak resident set size of this process so far [MiB] (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


def _memory(baseline_rss: float) -> dict:
    import torch

    if torch.cuda.is_available():
        return {"peak_memory_mib": torch.cuda.max_memory_allocated() / 2**20, "memory_kind": "cuda_max_allocated"}
    return {"peak_memory_mib": _peak_rss_mib() - baseline_rss, "memory_kind": "peak_rss_above_baseline",
            "peak_rss_mib": _peak_rss_mib(), "baseline_rss_mib": baseline_rss}


class StepClock:
    """Wall and process-CPU time after every optimiser step, via torch's global optimiser step hook.

    Both trainers step a ``torch.optim.AdamW`` once per B rankings, so the same
    clock times both. The interval between stamps k−1 and k covers everything of
    step k: the next batch, reference forward, policy forward + backward, loss,
    clipping, the AdamW step and the trainer's logging. ``time.process_time`` is
    CPU time of all threads of the process: on a shared CPU it is the measure
    that other processes' load does not inflate (up to OpenMP spin-waiting).
    """

    def __init__(self):
        import torch
        from torch.optim.optimizer import register_optimizer_step_post_hook

        self.stamps: list[tuple[float, float]] = []
        self._cuda = torch.cuda.is_available()
        self._handle = register_optimizer_step_post_hook(self._stamp)

    def _stamp(self, optimizer, args, kwargs) -> None:
        if self._cuda:
            import torch

            torch.cuda.synchronize()
        self.stamps.append((time.perf_counter(), time.process_time()))

    def timing(self, settings: BenchSettings) -> dict:
        """Rankings/s of steps ``warmup+1 … warmup+steps``: median wall step, and per CPU-second overall."""
        self._handle.remove()
        s = settings
        if len(self.stamps) != s.warmup + s.steps:
            raise RuntimeError(f"the trainer made {len(self.stamps)} optimiser steps, expected {s.warmup + s.steps}")
        timed = self.stamps[s.warmup - 1:]
        wall = [b[0] - a[0] for a, b in zip(timed, timed[1:])]
        cpu = timed[-1][1] - timed[0][1]
        return {"step_seconds": wall, "timed_seconds": float(sum(wall)), "timed_cpu_seconds": cpu,
                "timed_rankings": s.batch * s.steps,
                "rankings_per_s": s.batch / float(np.median(wall)),
                "rankings_per_s_mean": s.batch * s.steps / float(sum(wall)),
                "rankings_per_cpu_s": s.batch * s.steps / cpu}


def _lora_targets() -> list[str]:
    from pldpo.training.config import LLAMA_PROJECTIONS

    return list(LLAMA_PROJECTIONS)


def run_ours(variant: str, settings: BenchSettings, workdir: Path) -> dict:
    """``pldpo.training.trainer.train`` on the schema dataset (stage pldpo, reference = adapter disabled)."""
    import torch

    from pldpo.training.config import load_train_config
    from pldpo.training.trainer import train

    baseline = _rss_mib()
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    out = workdir / f"out_{variant}"
    s = settings
    overrides = [
        "stage=pldpo", f"model.name_or_path={workdir / 'model'}",
        f"model.dtype={'bfloat16' if s.bf16 else 'float32'}", "model.attn_implementation=sdpa",
        f"lora.r={LORA_R}", f"lora.alpha={LORA_ALPHA}", "lora.dropout=0.0",
        f"loss.type={'dpo_pairs' if variant == 'pairs' else 'pl'}", "loss.nll_weight=0.0",
        f"data.path={workdir / 'data'}", "data.eval_fraction=0.0",
        f"data.max_length={4 * (s.prompt_tokens + s.candidates * s.candidate_tokens)}",
        f"train.output_dir={out}", f"train.lr={LR:.1e}", f"train.per_device_batch_size={s.batch}",
        "train.gradient_accumulation_steps=1", "train.epochs=1", f"train.max_steps={s.warmup + s.steps}",
        "train.warmup_ratio=0.0", "train.weight_decay=0.0", "train.max_grad_norm=1.0", "train.optimizer=adamw",
        f"train.bf16={str(s.bf16).lower()}", f"train.gradient_checkpointing={str(s.grad_ckpt).lower()}",
        f"train.packed={str(variant != 'naive').lower()}", "train.precompute_ref=false",
        f"train.seed={s.seed}", "train.log_every=1", "train.eval_every=0", "train.save_every=0",
        "train.merge_adapter=false",
    ]
    cfg = load_train_config(None, overrides)
    if cfg.lora.target_modules != _lora_targets():
        raise RuntimeError(f"pldpo LoRA targets {cfg.lora.target_modules} differ from {_lora_targets()}")
    clock = StepClock()
    summary = train(cfg)
    if summary["samples_seen"] != s.rankings:
        raise RuntimeError(f"pldpo trained on {summary['samples_seen']} rankings, expected {s.rankings} ({out})")
    return {"run": variant, **clock.timing(s),
            "forward_tokens_per_ranking": summary["tokens_seen"] / summary["samples_seen"],
            "steps": summary["steps"], **_memory(baseline)}


def _checkpointing_args(config_cls, enabled: bool) -> dict:
    """Checkpointing switch under its current name (transformers 5.x: ``activation_checkpointing``)."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(config_cls)}
    prefix = "activation_checkpointing" if "activation_checkpointing" in names else "gradient_checkpointing"
    return {prefix: enabled, f"{prefix}_kwargs": {"use_reentrant": False}}


def run_trl(settings: BenchSettings, workdir: Path) -> dict:
    """``trl.DPOTrainer(...).train()`` with a PEFT adapter (reference = adapter disabled) on the pairwise rows."""
    import datasets
    import peft
    import torch
    import trl
    from transformers import AutoModelForCausalLM

    from pldpo.training.model import load_tokenizer

    baseline = _rss_mib()
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    s, M = settings, settings.candidates
    dtype = torch.bfloat16 if s.bf16 else torch.float32
    model = AutoModelForCausalLM.from_pretrained(str(workdir / "model"), dtype=dtype, attn_implementation="sdpa")
    model.config.use_cache = False
    tokenizer = load_tokenizer(str(workdir / "model"))
    pairs = datasets.load_from_disk(str(workdir / "pairs"))
    args = trl.DPOConfig(
        output_dir=str(workdir / "out_trl"), per_device_train_batch_size=s.batch * (M - 1),
        gradient_accumulation_steps=1, max_steps=s.warmup + s.steps, learning_rate=LR,
        lr_scheduler_type="cosine", warmup_steps=0, optim="adamw_torch", weight_decay=0.0, max_grad_norm=1.0,
        beta=BETA, loss_type=["sigmoid"], max_length=None, precompute_ref_log_probs=False,
        **_checkpointing_args(trl.DPOConfig, s.grad_ckpt),
        bf16=s.bf16, fp16=False, use_cpu=not torch.cuda.is_available(), logging_steps=1,
        save_strategy="no", eval_strategy="no", report_to="none", dataloader_num_workers=0, seed=s.seed,
        disable_tqdm=True,
    )
    lora = peft.LoraConfig(r=LORA_R, lora_alpha=LORA_ALPHA, lora_dropout=0.0, target_modules=_lora_targets(),
                           bias="none", task_type="CAUSAL_LM")
    trainer = trl.DPOTrainer(model=model, args=args, train_dataset=pairs, processing_class=tokenizer,
                             peft_config=lora)
    ds = trainer.train_dataset
    if len(ds) != s.rankings * (M - 1):
        raise RuntimeError(f"TRL kept {len(ds)} of {s.rankings * (M - 1)} pairs after its dataset preparation")
    forward = sum(2 * len(p) + len(c) + len(r) for p, c, r in
                  zip(ds["prompt_ids"], ds["chosen_ids"], ds["rejected_ids"], strict=True))
    clock = StepClock()
    trainer.train()
    return {"run": "trl", **clock.timing(s), "forward_tokens_per_ranking": forward / s.rankings,
            "steps": trainer.state.global_step, "trl_version": trl.__version__, **_memory(baseline)}


def worker(run: str, workdir: Path) -> int:
    import torch

    settings = BenchSettings(**json.loads((workdir / "settings.json").read_text()))
    if settings.threads:
        torch.set_num_threads(settings.threads)
    result = run_trl(settings, workdir) if run == "trl" else run_ours(run, settings, workdir)
    (workdir / f"result_{run}.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


# ------------------------------------------------------------------------------------------------ #
# Driver
# ------------------------------------------------------------------------------------------------ #
def _spawn(run: str, workdir: Path, threads: int) -> dict:
    log = workdir / f"log_{run}.txt"
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false", TQDM_DISABLE="1")
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    with log.open("w") as fh:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", run,
                               "--workdir", str(workdir)], stdout=fh, stderr=subprocess.STDOUT, env=env,
                              timeout=WORKER_TIMEOUT, check=False)
    if proc.returncode != 0:
        tail = "\n".join(log.read_text().splitlines()[-25:])
        raise RuntimeError(f"run {run!r} failed (exit {proc.returncode}); last lines of {log}:\n{tail}")
    return json.loads((workdir / f"result_{run}.json").read_text())


RATIOS = {  # name: (numerator run, denominator run, label)
    "pl_vs_trl": ("pl", "trl", "pldpo PL packed / TRL"),
    "pairs_vs_trl": ("pairs", "trl", "pldpo pairs packed / TRL"),
    "naive_vs_trl": ("naive", "trl", "pldpo PL naive / TRL"),
    "packing_pl_vs_naive": ("pl", "naive", "packing: PL packed / PL naive"),
    "loss_pl_vs_pairs": ("pl", "pairs", "loss: PL / pairs (both packed)"),
}


def ratios(results: dict[str, dict], key: str = "rankings_per_s") -> dict[str, float]:
    """Speed ratios between the runs present; ``key`` = ``rankings_per_s`` (wall) or ``rankings_per_cpu_s``."""
    return {name: results[a][key] / results[b][key] for name, (a, b, _) in RATIOS.items()
            if a in results and b in results}


def format_table(results: dict[str, dict], facts: dict) -> str:
    """The printed report: one row per run, then the ratios (wall clock and CPU time)."""
    gpu = next(iter(results.values()))["memory_kind"] == "cuda_max_allocated"
    mem_head = "peak GPU [MiB]" if gpu else "peak RSS+ [MiB]"
    head = (f"{'run':<32}{'rankings/s':>11}{'/CPU-s':>8}{'wall [s]':>10}{'CPU [s]':>9}{'tokens/ranking':>16}"
            f"{mem_head:>17}{'vs TRL':>8}")
    lines = [head, "-" * len(head)]
    for run in RUNS:
        if run not in results:
            continue
        r = results[run]
        vs = f"{r['rankings_per_s'] / results['trl']['rankings_per_s']:.2f}x" if "trl" in results else "-"
        lines.append(f"{RUN_LABELS[run]:<32}{r['rankings_per_s']:>11.2f}{r['rankings_per_cpu_s']:>8.2f}"
                     f"{r['timed_seconds']:>10.1f}{r['timed_cpu_seconds']:>9.1f}"
                     f"{2 * r['forward_tokens_per_ranking']:>16.0f}{r['peak_memory_mib']:>17.0f}{vs:>8}")
    f = facts["forward_tokens_per_ranking"]
    lines += [
        "",
        "rankings/s = batch / median wall time of the timed optimiser steps; /CPU-s = timed rankings per second",
        "  of process CPU time (all threads; on a shared CPU the figure other processes' load does not inflate)",
        "tokens/ranking = policy forward + reference forward over the same real tokens (no padding);",
        f"  closed form from the data: packed 2x{f['packed']:.0f}, naive 2x{f['naive']:.0f}, "
        f"TRL pairs 2x{f['pairs']:.0f} (P = {facts['mean_prompt_tokens']:.1f}, R = {facts['mean_candidate_tokens']:.1f})",
    ]
    if not gpu:
        lines.append("peak RSS+ = peak resident memory of the run's process minus its RSS after the imports")
    wall, cpu = ratios(results), ratios(results, "rankings_per_cpu_s")
    if wall:
        lines += ["", f"{'ratio of rankings/s':<34}{'wall':>7}{'CPU':>7}"]
        lines += [f"{RATIOS[k][2]:<34}{wall[k]:6.2f}x{cpu[k]:6.2f}x" for k in wall]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    d = BenchSettings()
    p = argparse.ArgumentParser(description=__doc__.split("\nOne side-by-side")[0],
                                formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=d.batch, help="rankings per optimiser step (TRL: batch*(M-1) pairs)")
    p.add_argument("--steps", type=int, default=d.steps, help="timed optimiser steps per run")
    p.add_argument("--warmup", type=int, default=d.warmup, help="untimed optimiser steps first (>= 1)")
    p.add_argument("--candidates", type=int, default=d.candidates, help="M candidates per ranking")
    p.add_argument("--prompt-tokens", type=int, default=d.prompt_tokens, help="P, prompt tokens (BOS included)")
    p.add_argument("--candidate-tokens", type=int, default=d.candidate_tokens,
                   help="R, tokens per candidate (EOS included)")
    p.add_argument("--hidden", type=int, default=d.hidden, help="model width (multiple of 64)")
    p.add_argument("--layers", type=int, default=d.layers, help="decoder layers")
    p.add_argument("--vocab", type=int, default=d.vocab,
                   help="model vocabulary rows (0 = tokenizer size); e.g. 32000 for a LLaMA-sized LM head")
    p.add_argument("--bf16", action="store_true", help="bf16 weights + autocast on both sides (GPU)")
    p.add_argument("--grad-ckpt", action="store_true", help="gradient checkpointing on both sides")
    p.add_argument("--threads", type=int, default=d.threads,
                   help="CPU threads per run; 1 (default) gives reproducible CPU-time figures on a shared\n"
                        "machine, 0 = torch's default (all cores)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--model", default=d.model, help="saved model folder with its tokenizer (default: a random Llama)")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated subset of {','.join(RUNS)}, in order")
    p.add_argument("--workdir", default=None, help="keep model, data and logs here (default: a temporary dir)")
    p.add_argument("--json", default=None, metavar="OUT", help="write settings, results and ratios to OUT")
    p.add_argument("--worker", choices=RUNS, default=None, help=argparse.SUPPRESS)
    return p


def settings_from_args(args: argparse.Namespace) -> BenchSettings:
    s = BenchSettings(batch=args.batch, steps=args.steps, warmup=args.warmup, candidates=args.candidates,
                      prompt_tokens=args.prompt_tokens, candidate_tokens=args.candidate_tokens, hidden=args.hidden,
                      layers=args.layers, vocab=args.vocab, bf16=args.bf16, grad_ckpt=args.grad_ckpt,
                      threads=args.threads, seed=args.seed, model=args.model)
    problems = s.check()
    if problems:
        raise ValueError("; ".join(problems))
    return s


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        return worker(args.worker, Path(args.workdir))
    runs = [r for r in args.runs.split(",") if r]
    unknown = [r for r in runs if r not in RUNS]
    if unknown:
        print(f"error: --runs has unknown entries {unknown} (valid: {', '.join(RUNS)})", file=sys.stderr)
        return 2
    if "trl" in runs:
        try:
            import trl
        except ImportError:
            print(INSTALL_HINT, file=sys.stderr)
            return 2
        if int(trl.__version__.split(".")[0]) < 1:
            print(f"TRL {trl.__version__} is too old (needs trl>=1.0): pip install -e \".[bench]\"", file=sys.stderr)
            return 2
    try:
        settings = settings_from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    import torch

    with tempfile.TemporaryDirectory(prefix="bench_vs_trl_") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        t0 = time.perf_counter()
        facts = prepare(settings, workdir)
        threads = settings.threads or torch.get_num_threads()
        device = torch.cuda.get_device_name() if torch.cuda.is_available() else f"CPU, {threads} thread(s) per run"
        print(f"model: {facts['model']} ({facts['parameters'] / 1e6:.1f} M "
              f"parameters, vocabulary {facts['vocab']}); {facts['rankings']} rankings, M = {settings.candidates}, "
              f"batch {settings.batch} rankings, {settings.warmup} + {settings.steps} steps; {device}; "
              f"prepared in {time.perf_counter() - t0:.0f} s", flush=True)
        results = {}
        for run in runs:
            t = time.perf_counter()
            results[run] = _spawn(run, workdir, settings.threads)
            print(f"  {RUN_LABELS[run]:<32} {results[run]['rankings_per_s']:7.2f} rankings/s, "
                  f"{results[run]['rankings_per_cpu_s']:.2f} per CPU-s "
                  f"(process {time.perf_counter() - t:.0f} s)", flush=True)
        print()
        print(format_table(results, facts))
        if args.json:
            report = {"settings": asdict(settings), "device": device, "data": facts, "results": results,
                      "ratios": ratios(results), "ratios_cpu": ratios(results, "rankings_per_cpu_s"),
                      "total_seconds": time.perf_counter() - t0}
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
            print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
