"""The training loop: full-parameter pretraining, LoRA SFT or PL-DPO + λ·NLL on ``accelerate`` (DESIGN §2, §4, §5).

    from pldpo.training.config import load_train_config
    from pldpo.training.trainer import train
    summary = train(load_train_config("configs/train/tiny_cpu.yaml", ["train.output_dir=runs/x"]))

One optimiser step (``per_device_batch_size`` B samples × ``gradient_accumulation_steps``
micro-batches × processes)::

    for each micro-batch:                       # packed rows (B, T), T ≈ P + Σ_c R_c
        ref    = log π_ref(y_c | x)             # (B, M) adapter disabled, no grad (or the on-disk cache)
        policy = log π_θ(y_c | x)               # (B, M) same packed batch, adapter enabled
        loss   = mean_b [ L_PL(β_b (policy − ref)) + λ · NLL_b ]       # stage pldpo
               = mean_b NLL_b                                          # stages pretrain, sft (chosen only)
        backward(loss / accumulation)
    clip global grad norm; AdamW step; warm-up + cosine lr; zero grads

With ``model.vision`` (``pldpo.training.vision``) each micro-batch's visual prefix (B, L, H) is encoded once and
fills the first L slots of every row: the policy pass uses the trainable encoder, the reference pass a
frozen copy of the encoder as the stage started (for PL-DPO the SFT encoder).

Data order: epoch e visits the training split in ``randperm(N, seed, e)``
order; global micro-batch k takes block k of B × processes samples, so the
data position is just k and a resumed run sees exactly the samples an
uninterrupted one would. With ``train.group_by_length`` the epoch's order is
:func:`length_grouped`: windows of ``LENGTH_GROUP_WINDOW`` global micro-batches of that
permutation are sorted by packed length and the micro-batches are shuffled again, so a
micro-batch holds samples of similar length (less padding; a function of seed and epoch only,
so resume stays exact).

Outputs under ``train.output_dir``: ``config.yaml`` (resolved config),
``metrics.jsonl`` (one JSON object per log/eval step), ``tensorboard/`` (when
installed), ``checkpoints/step-NNNNNN/`` (adapter, optimizer, scheduler, RNG,
``trainer_state.json``), ``adapter/`` (final PEFT adapter, loadable with
``PeftModel.from_pretrained``), ``merged/`` (optional full model) and
``summary.json``. Stage ``pretrain`` trains every parameter (no adapter) and writes the
full model and tokenizer to ``model/`` instead of ``adapter/``; with ``eval.action_check_samples``
the final generated-action check is also written to ``action_check.json``. A non-finite loss or gradient stops the run before the
optimiser step (:class:`NonFiniteLossError`); checkpoints already written stay intact.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState, GradientState
from accelerate.utils import gather_object, set_seed
from tqdm.auto import tqdm

from data_gen.narration import rerender_prompts
from data_gen.output_dir import mark_output_dir, output_lock
from data_gen.schema.actions import expert_stops
from data_gen.schema.dataset_io import check_split_disjoint
from pldpo.training.adapter_base import record_base
from pldpo.training.checkpoint import resume_checkpoint, write_manifest
from pldpo.training.config import RunConfig
from pldpo.training.data import REQUIRED_COLUMNS, SkipCounter, load_rows, prepare_samples, split_train_eval
from pldpo.training.loss import dpo_pairs_loss, pl_dpo_loss
from pldpo.training.metrics import aggregate, ranking_metrics
from pldpo.training.model import apply_lora, build_optimizer, load_base_model, load_tokenizer, reference_mode
from pldpo.training.packing import collate, forward_logps
from pldpo.training.ref_cache import RefCache, cache_key, model_fingerprint
from pldpo.training.run_dir import (
    RunDirError,
    absolute_base_model,
    check_run_dir,
    load_scheduler,
    replace_dir,
    save_run_identity,
    save_scheduler,
)
from pldpo.training.vision import (
    FEATURES_COLUMN,
    VISION_FILE,
    encoder_for,
    frozen_copy,
    prefix_embeds,
    save_encoder,
)
from pldpo_core.config import atomic_write_text, save_config

#: the generated-action check a caller passes in: (model, tokenizer, rows, **settings) -> report by condition, as
#: ``pldpo.evaluation.action_check.check_actions``
ActionCheck = Callable[..., dict]

__all__ = ["NonFiniteLossError", "Trainer", "train", "latest_checkpoint", "lr_factor"]

CHECKPOINT_DIR = "checkpoints"
NLL_STAGES = ("pretrain", "sft")  # stages trained on the chosen action's NLL only
STATE_FILE = "trainer_state.json"


class NonFiniteLossError(RuntimeError):
    """The loss or the gradient norm became NaN/inf; the run stopped before the optimiser step."""


def lr_factor(step: int, total_steps: int, warmup_steps: int) -> float:
    """Multiplier of the peak lr after ``step`` optimiser steps: linear warm-up, then cosine decay to 0."""
    if step < warmup_steps:
        return (step + 1) / (warmup_steps + 1)
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


LENGTH_GROUP_WINDOW = 32  # global micro-batches sorted together by train.group_by_length


def length_grouped(perm: torch.Tensor, lengths: list[int], batch: int, generator: torch.Generator,
                   window: int = LENGTH_GROUP_WINDOW) -> torch.Tensor:
    """``perm`` reordered so each run of ``batch`` indices has similar ``lengths`` (same indices).

    Each window of ``window × batch`` consecutive indices of ``perm`` is sorted by length
    (descending, stable); the complete blocks of ``batch`` are then shuffled with ``generator``
    and the incomplete tail (fewer than ``batch``) stays last. e.g. perm = [0, 1, 2, 3],
    lengths = [5, 9, 1, 7], batch = 2, window = 2: sorted [1, 3, 0, 2] -> blocks [1, 3], [0, 2]
    in a shuffled order.
    """
    idx = perm.tolist()
    span = window * batch
    ordered = []
    for start in range(0, len(idx), span):
        ordered += sorted(idx[start:start + span], key=lambda i: -lengths[i])
    n_full = len(ordered) // batch
    blocks = [ordered[b * batch:(b + 1) * batch] for b in range(n_full)]
    out = [i for b in torch.randperm(n_full, generator=generator).tolist() for i in blocks[b]]
    return torch.tensor(out + ordered[n_full * batch:], dtype=perm.dtype)


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    """The newest complete checkpoint under ``output_dir/checkpoints`` (one with a trainer state)."""
    root = Path(output_dir) / CHECKPOINT_DIR
    done = sorted(p for p in root.glob("step-*") if p.is_dir() and not p.name.endswith(".tmp")
                  and (p / STATE_FILE).exists())
    return done[-1] if done else None


def _columns(cfg: RunConfig) -> tuple[str, ...]:
    """Dataset columns this run reads: the required ones, plus ``scene`` when re-rendering prompts, and
    ``scene`` and ``chosen_action`` when checking generated actions or repeating the stop rows."""
    needs_action = bool(cfg.eval.action_check_samples) or cfg.data.stop_repeat > 1
    extra = ("scene", "chosen_action") if needs_action else ("scene",) if cfg.data.prompt_conditions else ()
    vision = {"none": (), "bev": ("scene",), "features": (FEATURES_COLUMN,)}[cfg.model.vision]
    return tuple(dict.fromkeys(REQUIRED_COLUMNS + extra + vision))


def _logps(model, batch, prefix):
    """``forward_logps`` with the visual prefix (B, L, H) when there is one (text-only calls are unchanged)."""
    return forward_logps(model, batch) if prefix is None else forward_logps(model, batch, prefix_embeds=prefix)


def rerender_rows(rows: list[dict], indices: list[int], conditions: list[str], source: str,
                  share: dict[str, float] | None = None) -> tuple[list[dict], list[int]]:
    """``rows`` extended by one copy of each ``rows[indices]`` per text condition, its prompt re-rendered from the
    row's ``scene`` (id ``<id>/<condition>``); returns (rows, indices of the copies, row-major).

    ``share[c]`` < 1 keeps condition c's copy of a row only when ``u(id, c) < share[c]``, u uniform in [0, 1)
    from the SHA-256 of ``"<id>/<c>"``: the same rows on every run and resume, independent of the order."""

    share = share or {}
    picked = [rows[i] for i in indices]
    scenes, ids = [r["scene"] for r in picked], [r["id"] for r in picked]
    out, new_idx = list(rows), []
    by_condition = {c: rerender_prompts(scenes, c, ids=ids) for c in conditions}
    for k, row in enumerate(picked):
        for c in conditions:
            if c in share and _unit_hash(f"{row['id']}/{c}") >= share[c]:
                continue
            new_idx.append(len(out))
            out.append({**row, "id": f"{row['id']}/{c}", "prompt": by_condition[c][k]})
    if not new_idx:
        raise ValueError(f"{source}: no training rows to re-render under data.prompt_conditions")
    return out, new_idx


def repeat_stop_samples(samples: list, rows: list[dict], repeat: int) -> list:
    """``samples`` followed by ``repeat − 1`` more copies of those whose row's expert stops while the ego moves
    (``data_gen.schema.actions.expert_stops``): each stop sample is seen ``repeat`` times per epoch."""
    stops = {r["id"] for r in rows if expert_stops(r)}
    return samples + [s for s in samples if s.id in stops] * (repeat - 1)


def _unit_hash(text: str) -> float:
    """A number in [0, 1) fixed by ``text`` (the first 8 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2.0 ** 64


def _chosen_nll(out, reduction: str) -> torch.Tensor:
    """(B,) NLL of the chosen candidate: −log π(y_1|x), token-mean or sum."""
    nll = -out.logps[:, 0]
    return nll / out.token_counts[:, 0].clamp(min=1).to(nll.dtype) if reduction == "mean" else nll


class Trainer:
    """Sets up data, model and optimiser from a :class:`RunConfig`; :meth:`train` runs the loop."""

    def __init__(self, cfg: RunConfig, *, resume: bool = False, overwrite: bool = False,
                 action_check: ActionCheck | None = None):
        if cfg.eval.action_check_samples and action_check is None:
            raise ValueError(f"eval.action_check_samples={cfg.eval.action_check_samples} needs the generated-action "
                             "check: pass action_check=pldpo.evaluation.action_check.check_actions (as `pldpo train` "
                             "does), or set eval.action_check_samples=0")
        self.cfg, self.resume, self.action_check = cfg, resume, action_check
        t = cfg.train
        if t.cpu_threads:
            torch.set_num_threads(t.cpu_threads)
        self.out = Path(t.output_dir)
        self.accelerator = Accelerator(cpu=not torch.cuda.is_available(),
                                       mixed_precision="bf16" if t.bf16 else "no",
                                       gradient_accumulation_steps=t.gradient_accumulation_steps)
        set_seed(t.seed)
        self.start_time = time.time()
        self._claim_output_dir(overwrite)  # before anything is loaded or written: never mix two runs
        self._setup_data()
        self._setup_schedule()
        base, model = self._setup_model()
        encoder = self._setup_vision(base)
        self._setup_optimizer(model, encoder)
        self.loss_fn = pl_dpo_loss if cfg.loss.type == "pl" else dpo_pairs_loss
        self.step = 0
        self.samples_seen = 0
        self.tokens_seen = 0
        self.resumed_from: str | None = None
        self.ref_cache: RefCache | None = None

    def _setup_data(self) -> None:
        """Tokenizer, rows (re-rendered under ``data.prompt_conditions``), train / eval samples, action-check rows."""
        cfg = self.cfg
        self.tokenizer = load_tokenizer(cfg.model.tokenizer or cfg.model.name_or_path,
                                        trust_remote_code=cfg.model.trust_remote_code)
        self.pad_id = self.tokenizer.pad_token_id
        rows = load_rows(cfg.data.path, _columns(cfg), why=" (needed by data.prompt_conditions / "
                         "eval.action_check_samples / model.vision)")
        train_idx, eval_idx = split_train_eval(rows, cfg.data.eval_fraction)  # data-derived: same for every stage
        check_split_disjoint(rows, train_idx, eval_idx, str(cfg.data.path))  # an id on both sides is refused
        if cfg.data.max_samples is not None:
            train_idx = train_idx[: cfg.data.max_samples]
        eval_idx = eval_idx[: cfg.eval.max_samples]  # None: all
        self.action_rows = [rows[i] for i in eval_idx[: cfg.eval.action_check_samples]]
        if cfg.data.prompt_conditions:
            rows, train_idx = rerender_rows(rows, train_idx, cfg.data.prompt_conditions, str(cfg.data.path),
                                            cfg.data.prompt_condition_share)
        self.skipped = {"train": SkipCounter(), "eval": SkipCounter()}
        common = {"use_chat_template": cfg.model.use_chat_template, "source": str(cfg.data.path)}
        self.prefix_len = self._prefix_len(rows, train_idx + eval_idx)
        if cfg.model.vision != "none":
            common.update(vision=cfg.model.vision, prefix_len=self.prefix_len)
        self.train_samples, _ = prepare_samples(rows, self.tokenizer, cfg.data, cfg.loss.beta_by_scene,
                                                indices=train_idx, chosen_only=cfg.stage in NLL_STAGES,
                                                skipped=self.skipped["train"], **common)
        if cfg.data.stop_repeat > 1:
            self.train_samples = repeat_stop_samples(self.train_samples, [rows[i] for i in train_idx],
                                                     cfg.data.stop_repeat)
        # eval scores every candidate (ranking metrics are meaningful after SFT too), except in pretraining:
        # without an adapter there is no reference, so only the chosen NLL is measured
        self.eval_samples, _ = prepare_samples(rows, self.tokenizer, cfg.data, cfg.loss.beta_by_scene,
                                               indices=eval_idx, chosen_only=cfg.stage == "pretrain",
                                               skipped=self.skipped["eval"], **common)

    def _setup_schedule(self) -> None:
        """Steps per epoch, total and warm-up steps, and the logged term names (identical on every process)."""
        cfg, t = self.cfg, self.cfg.train
        B, W = t.per_device_batch_size, self.accelerator.num_processes
        self.micro_per_epoch = len(self.train_samples) // (B * W)
        self._order = None  # (epoch, order) of the last epoch asked for (_epoch_order)
        self.steps_per_epoch = self.micro_per_epoch // t.gradient_accumulation_steps
        if self.steps_per_epoch < 1:
            raise ValueError(
                f"the training split has {len(self.train_samples)} usable samples, fewer than one optimiser "
                f"step needs (per_device_batch_size {B} × gradient_accumulation_steps "
                f"{t.gradient_accumulation_steps} × {W} processes); skipped: {self.skipped['train'].as_dict()}")
        max_m = max(s.num_candidates for s in self.train_samples + self.eval_samples)
        self.term_names = ["loss", "nll_loss"] if cfg.stage in NLL_STAGES else (
            ["loss", "pl_loss", "nll_loss", "top1_acc", "full_order_acc", "kendall_tau", "margin"]
            + [f"reward_rank{c + 1}" for c in range(max_m)])
        self.total_steps = t.max_steps or max(1, math.ceil(t.epochs * self.steps_per_epoch))
        self.warmup_steps = int(t.warmup_ratio * self.total_steps)

    def _setup_model(self):
        """(base, trainable model): every parameter in pretraining, else LoRA on the base; the model's
        fingerprint when the reference log-probs are precomputed (the cache key)."""
        cfg, gc = self.cfg, self.cfg.train.gradient_checkpointing
        base = load_base_model(cfg.model, gradient_checkpointing=gc)
        if cfg.stage == "pretrain":  # every parameter trains; no adapter, so no reference either
            if cfg.model.load_in_4bit:
                raise ValueError("stage pretrain trains every parameter: model.load_in_4bit must be false")
            model = base
            model.requires_grad_(True)
        else:
            model = apply_lora(base, cfg.lora, gradient_checkpointing=gc, quantized=cfg.model.load_in_4bit)
        self.model_fp = model_fingerprint(model) if (cfg.stage == "pldpo" and cfg.train.precompute_ref) else None
        return base, model

    def _setup_vision(self, base):
        """The visual prefix encoder (``model.vision``; None without one): it trains in every stage; the reference
        (stages sft, pldpo) uses a frozen copy of the state it started from (the SFT encoder, saved with SFT's
        merged/)."""
        cfg = self.cfg
        encoder = encoder_for(cfg.model, base.get_input_embeddings().embedding_dim, cfg.model.name_or_path)
        self.vision_info = None
        if encoder is not None:
            encoder.requires_grad_(True)
            saved = (Path(cfg.model.name_or_path) / VISION_FILE).exists()
            self.vision_info = {**encoder.spec, "prefix_len": self.prefix_len,
                                "start": str(Path(cfg.model.name_or_path) / VISION_FILE) if saved else "fresh"}
            if not saved and cfg.stage == "pldpo":
                self.accelerator.print(f"model.vision={cfg.model.vision}: no {VISION_FILE} in {cfg.model.name_or_path}; "
                                       f"the encoder starts fresh and the reference uses that fresh state")
        self.ref_encoder = frozen_copy(encoder) if cfg.stage != "pretrain" else None
        return encoder

    def _setup_optimizer(self, model, encoder) -> None:
        """Optimiser and LR schedule over the model's (and encoder's) trainable tensors, prepared by accelerate;
        checkpoints hold those tensors only, not a copy of the frozen base."""
        acc = self.accelerator
        params = list(model.parameters()) + (list(encoder.parameters()) if encoder is not None else [])
        optimizer = build_optimizer(params, self.cfg.train)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, self.total_steps, self.warmup_steps))
        if encoder is not None and any(True for _ in encoder.parameters()):
            self.model, self.encoder, self.optimizer = acc.prepare(model, encoder, optimizer)
        else:
            self.model, self.optimizer = acc.prepare(model, optimizer)
            self.encoder = encoder.to(acc.device) if encoder is not None else None
        if self.ref_encoder is not None:
            self.ref_encoder.to(acc.device)
        # the scheduler is checkpointed as JSON by save_checkpoint (never registered: accelerate would pickle it)
        self._trainable = {n for n, p in self.model.named_parameters() if p.requires_grad}
        if self.encoder is not None:  # its tensors are accelerate's second model in a checkpoint
            self._trainable |= set(acc.unwrap_model(self.encoder).state_dict())
        acc.register_save_state_pre_hook(self._keep_trainable_weights)

    # ------------------------------------------------------------------------------------------- #
    def _claim_output_dir(self, overwrite: bool) -> None:
        """Refuse a folder holding another run or someone's files; ``overwrite`` deletes ours (``pldpo.training.run_dir``)."""
        acc, cfg = self.accelerator, self.cfg
        inputs = [cfg.data.path, cfg.model.name_or_path, cfg.model.tokenizer, cfg.train.ref_cache_dir]
        check_run_dir(self.out, cfg, resume=self.resume, overwrite=overwrite, inputs=inputs)
        acc.wait_for_everyone()  # every process has checked before the main one deletes anything
        if overwrite and acc.is_main_process and self.out.exists():
            shutil.rmtree(self.out)
        acc.wait_for_everyone()

    def _count(self, window: _Window) -> None:
        """Add the window's samples and tokens not counted yet to ``samples_seen`` / ``tokens_seen`` (collective)."""
        acc = self.accelerator
        vec = torch.tensor([window.samples - window.counted_samples, window.tokens - window.counted_tokens],
                           dtype=torch.float64, device=acc.device)
        if acc.num_processes > 1:
            vec = acc.reduce(vec, reduction="sum")
        self.samples_seen += int(vec[0])
        self.tokens_seen += int(vec[1])
        window.counted_samples, window.counted_tokens = window.samples, window.tokens

    def _prefix_len(self, rows: list[dict], indices: list[int]) -> int:
        """L, the visual prefix slots of every packed row (0 = text only); precomputed features must share one L."""
        model_cfg = self.cfg.model
        if model_cfg.vision == "bev":
            return model_cfg.vision_tokens
        if model_cfg.vision == "features":
            lengths = {len(rows[i][FEATURES_COLUMN]) for i in indices if rows[i].get(FEATURES_COLUMN) is not None}
            if len(lengths) > 1:
                raise ValueError(f"{self.cfg.data.path}: rows' {FEATURES_COLUMN} have different token counts "
                                 f"{sorted(lengths)}: every row needs the same L")
            return lengths.pop() if lengths else 0
        return 0

    def _params(self) -> list:
        """Every parameter the optimiser sees (the LM's, plus the visual encoder's)."""
        extra = list(self.encoder.parameters()) if self.encoder is not None else []
        return list(self.model.parameters()) + extra if extra else self.model.parameters()

    def _keep_trainable_weights(self, models, weights, output_dir):
        for i, sd in enumerate(weights):
            weights[i] = {k: v for k, v in sd.items() if k in self._trainable}

    def _epoch_order(self, epoch: int) -> torch.Tensor:
        """The training split's order in ``epoch`` (module docstring), cached for the current epoch."""
        if self._order is None or self._order[0] != epoch:
            g = torch.Generator().manual_seed(self.cfg.train.seed * 1_000_003 + epoch)
            perm = torch.randperm(len(self.train_samples), generator=g)
            if self.cfg.train.group_by_length:
                lengths = [len(s.prompt_ids) + sum(len(c) for c in s.completion_ids) for s in self.train_samples]
                perm = length_grouped(perm, lengths, self.cfg.train.per_device_batch_size
                                      * self.accelerator.num_processes, g)
            self._order = (epoch, perm)
        return self._order[1]

    def _micro_batch(self, k: int):
        """This process's samples of global micro-batch ``k`` (epoch-seeded order)."""
        B, W, r = self.cfg.train.per_device_batch_size, self.accelerator.num_processes, self.accelerator.process_index
        epoch, j = divmod(k, self.micro_per_epoch)
        block = self._epoch_order(epoch)[j * B * W:(j + 1) * B * W][r * B:(r + 1) * B]
        return [self.train_samples[i] for i in block.tolist()]

    def _reference_logps(self, samples, batch) -> torch.Tensor:
        """(B, M) log π_ref: the cache, or the same batch with the adapter disabled (eval mode, no grad)."""
        if self.ref_cache is not None:
            return self.ref_cache.lookup(samples, batch.mask.shape[1]).to(batch.input_ids.device)
        was_training = self.model.training
        self.model.eval()
        with torch.no_grad(), reference_mode(self.accelerator.unwrap_model(self.model)):
            prefix = prefix_embeds(self.ref_encoder, samples, batch.input_ids.device)  # frozen start state
            ref = _logps(self.model, batch, prefix).logps.detach()
        self.model.train(was_training)
        return ref

    def _loss(self, samples, batch):
        """Per-sample loss terms of one micro-batch; returns (loss (B,), terms dict of (B,)/(B, M) tensors)."""
        cfg = self.cfg
        ref = self._reference_logps(samples, batch) if cfg.stage == "pldpo" else None
        prefix = prefix_embeds(self.encoder, samples, batch.input_ids.device)  # (B, L, H), once for all M
        pol = _logps(self.model, batch, prefix)
        nll = _chosen_nll(pol, cfg.loss.nll_reduction)
        if cfg.stage in NLL_STAGES:
            return nll, {"loss": nll.detach(), "nll_loss": nll.detach()}
        finite = bool(torch.isfinite(pol.logps[pol.mask]).all())
        if not finite:  # keep the collective backward going; the step is refused below
            poisoned = nll + float("nan")  # keeps the graph, so every process still runs its backward
            return poisoned, {"loss": poisoned.detach()}
        out = self.loss_fn(pol.logps, ref, batch.beta, mask=batch.mask, chosen_nll=nll,
                           nll_weight=cfg.loss.nll_weight)
        terms = {"loss": out.loss.detach(), "pl_loss": out.pl_loss.detach(), "nll_loss": out.nll_loss.detach()}
        terms.update(self._ranking_terms(out.rewards, batch.mask))
        return out.loss, terms

    @staticmethod
    def _ranking_terms(rewards, mask):
        m = ranking_metrics(rewards, mask)
        terms = {"top1_acc": m["top1"], "full_order_acc": m["full_order"], "kendall_tau": m["kendall_tau"],
                 "margin": m["margin"]}
        for c in range(rewards.shape[1]):  # mean reward per rank position over real candidates
            terms[f"reward_rank{c + 1}"] = (rewards[:, c], mask[:, c])
        return terms

    # ------------------------------------------------------------------------------------------- #
    def train(self) -> dict:
        acc, t = self.accelerator, self.cfg.train
        if acc.is_main_process:
            mark_output_dir(self.out, "train")
            save_config(self.cfg, self.out / "config.yaml")
            save_run_identity(self.out, self.cfg)  # what --resume checks: config hash, data, model
        if self.resume:
            self._load_checkpoint()
        if self.cfg.stage == "pldpo" and t.precompute_ref:
            self._prepare_ref_cache()
        logger = _MetricsLogger(self.out, acc.is_main_process, resume_step=self.step if self.resume else None)
        try:
            micro = self._loop(logger)
            final_eval = self.evaluate(action_report=self.out / "action_check.json")
            logger.log(self.step, self._epoch(micro), self.samples_seen, final_eval)
            self.save_checkpoint()
            paths = self._save_final()
        except NonFiniteLossError:
            self._write_summary("stopped: non-finite loss", logger, {}, {})
            raise
        finally:
            logger.close()
        return self._write_summary("completed", logger, final_eval, paths)

    def _loop(self, logger: _MetricsLogger) -> int:
        """Optimiser steps up to ``total_steps`` with their logs, evaluations and checkpoints; returns the
        micro-batches done."""
        acc, t = self.accelerator, self.cfg.train
        bar = tqdm(total=self.total_steps, initial=self.step, disable=not acc.is_main_process,
                   desc=f"{self.cfg.stage}", dynamic_ncols=True)
        self.model.train()
        micro = self.step * t.gradient_accumulation_steps
        window, t_window = _Window(), time.time()
        while self.step < self.total_steps:
            micro, lr, grad_norm = self._optimizer_step(micro, window)
            bar.update(1)
            if self.step % t.log_every == 0 or self.step == self.total_steps:
                record = self._window_record(window, time.time() - t_window, lr, grad_norm)
                logger.log(self.step, self._epoch(micro), self.samples_seen, record)
                bar.set_postfix(loss=f"{record.get('train/loss', float('nan')):.4f}")
                window, t_window = _Window(), time.time()
            if t.eval_every and self.step % t.eval_every == 0 and self.step < self.total_steps:
                logger.log(self.step, self._epoch(micro), self.samples_seen, self.evaluate())
            if t.save_every and self.step % t.save_every == 0 and self.step < self.total_steps:
                self._count(window)  # the checkpoint's counters include the steps since the last log
                self.save_checkpoint()
        bar.close()
        return micro

    def _optimizer_step(self, micro: int, window: _Window) -> tuple[int, float, float]:
        """One optimiser step over ``gradient_accumulation_steps`` micro-batches, refused before the update when
        the loss or gradient is not finite on any process; returns (micro-batches done, lr, grad norm)."""
        acc, t = self.accelerator, self.cfg.train
        for _ in range(t.gradient_accumulation_steps):
            samples = self._micro_batch(micro)
            batch = collate(samples, self.pad_id, packed=t.packed, prefix_len=self.prefix_len).to(acc.device)
            with acc.accumulate(self.model):
                loss, terms = self._loss(samples, batch)
                acc.backward(loss.mean())
            window.add(terms, len(samples), batch.num_tokens)
            micro += 1
        grad_norm = acc.clip_grad_norm_(self._params(), t.max_grad_norm)
        grad_norm = float(grad_norm) if grad_norm is not None else float("nan")
        bad = torch.tensor([0.0 if (window.last_finite and math.isfinite(grad_norm)) else 1.0], device=acc.device)
        if float(acc.reduce(bad, reduction="sum")) > 0:
            raise NonFiniteLossError(
                f"non-finite loss or gradient at optimiser step {self.step + 1} (grad norm {grad_norm}); "
                f"stopped before the update. Last good checkpoint: {latest_checkpoint(self.out)}. "
                f"Try a lower train.lr or train.max_grad_norm.")
        lr = self.scheduler.get_last_lr()[0]
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        return micro, lr, grad_norm

    def _window_record(self, window: _Window, elapsed: float, lr: float, grad_norm: float) -> dict:
        """The ``train/...`` log record of the steps since the last log (collective: every process calls it)."""
        stats = window.reduce(self.accelerator, self.term_names)
        self._count(window)
        del stats["_samples"], stats["_tokens"]
        record = {f"train/{k}": v for k, v in stats.items()}
        record.update({"train/lr": lr, "train/grad_norm": grad_norm,
                       "train/samples_per_s": window.samples_global / max(elapsed, 1e-9),
                       "train/tokens_per_s": window.tokens_global / max(elapsed, 1e-9)})
        return record

    def _epoch(self, micro: int) -> float:
        return micro / self.micro_per_epoch

    # ------------------------------------------------------------------------------------------- #
    @torch.no_grad()
    def evaluate(self, action_report: Path | None = None) -> dict:
        """Held-out loss and ranking metrics (overall and per scene type), keys ``eval/...``, plus the
        generated-action check (``eval/action/<condition>/<metric>``) when ``eval.action_check_samples``
        is set; ``action_report`` also receives its full per-scene-type report (JSON)."""
        acc, cfg = self.accelerator, self.cfg
        if not self.eval_samples:
            return {}
        actions = self._action_check(action_report) if self.action_rows else {}
        was_training = self.model.training
        self.model.eval()
        W, r = acc.num_processes, acc.process_index
        shard = self.eval_samples[r::W]
        bs = cfg.eval.batch_size
        n_batches = math.ceil(math.ceil(len(self.eval_samples) / W) / bs)  # equal on every rank
        rows = []
        for k in range(n_batches):
            chunk = shard[k * bs:(k + 1) * bs]
            real = len(chunk)
            chunk = chunk or self.eval_samples[:1]  # filler keeps collective forwards in step
            batch = collate(chunk, self.pad_id, packed=cfg.train.packed, prefix_len=self.prefix_len).to(acc.device)
            pol = _logps(self.model, batch, prefix_embeds(self.encoder, chunk, acc.device))
            nll = _chosen_nll(pol, cfg.loss.nll_reduction)
            if cfg.stage == "pretrain":
                rows += [{"id": chunk[b].id, "scene_type": chunk[b].scene_type, "nll_loss": float(nll[b])}
                         for b in range(real)]
                continue
            with reference_mode(acc.unwrap_model(self.model)):
                ref = _logps(self.model, batch, prefix_embeds(self.ref_encoder, chunk, acc.device))
            out = self.loss_fn(pol.logps, ref.logps, batch.beta, mask=batch.mask, chosen_nll=nll,
                               nll_weight=cfg.loss.nll_weight)
            m = ranking_metrics(out.rewards, batch.mask)
            for b in range(real):
                rows.append({"id": chunk[b].id, "scene_type": chunk[b].scene_type,
                             "loss": float(out.loss[b]), "pl_loss": float(out.pl_loss[b]),
                             "nll_loss": float(out.nll_loss[b]),
                             **{name: float(v[b]) for name, v in m.items()}})
        self.model.train(was_training)

        record = self._eval_record(gather_object(rows) if W > 1 else rows)
        record.update(actions)
        return record

    def _eval_record(self, rows: list[dict]) -> dict:
        """``eval/...`` metrics from the per-sample rows of every process: overall, and per scene type for the
        ranking metrics and the chosen NLL."""
        cfg = self.cfg
        rows = list({row["id"]: row for row in rows}.values())
        names = {"loss": "loss", "pl_loss": "pl_loss", "nll_loss": "nll_loss", "top1": "top1_acc",
                 "full_order": "full_order_acc", "kendall_tau": "kendall_tau", "margin": "margin"}
        if cfg.stage == "pretrain":
            names = {"nll_loss": "nll_loss"}
        per = {k: torch.tensor([row[k] for row in rows], dtype=torch.float64) for k in names}
        record = {}
        for group, vals in aggregate(per, [row["scene_type"] for row in rows]).items():
            prefix = "eval/" if group == "all" else f"eval/{group}/"
            for k, name in names.items():
                if group == "all" or k in ("top1", "full_order", "kendall_tau", "margin", "nll_loss"):
                    record[prefix + name] = vals[k]
            record[prefix + "n"] = vals["n"]
        if cfg.stage in NLL_STAGES:  # the quantity trained is the chosen NLL: log it under the same name
            for key in [k for k in record if k.endswith("/loss") or k.endswith("/pl_loss")]:
                record.pop(key)
            record["eval/loss"] = record["eval/nll_loss"]
        return record

    def _action_check(self, report_path: Path | None) -> dict:
        """Greedy actions of the held-out rows per ``eval.conditions`` (main process only; the ``action_check``
        callback, e.g. ``pldpo.evaluation.action_check.check_actions``)."""
        acc, cfg = self.accelerator, self.cfg
        if not acc.is_main_process:
            return {}
        report = self.action_check(acc.unwrap_model(self.model), self.tokenizer, self.action_rows,
                                   conditions=cfg.eval.conditions, batch_size=cfg.eval.batch_size,
                                   use_chat_template=cfg.model.use_chat_template, noise=cfg.eval.perception_noise(),
                                   **({} if self.encoder is None else {"encoder": acc.unwrap_model(self.encoder),
                                                                       "vision": cfg.model.vision}))
        if report_path is not None:
            report_path.write_text(json.dumps(report, indent=2) + "\n")
        keys = ("parse_rate", "ade", "fde", "turn_acc", "stop_go_bal_acc")
        return {f"eval/action/{cond}/{k}": groups["all"][k] for cond, groups in report.items() for k in keys
                if groups["all"][k] is not None}

    # ------------------------------------------------------------------------------------------- #
    def _prepare_ref_cache(self) -> None:
        acc, t = self.accelerator, self.cfg.train
        directory = Path(t.ref_cache_dir) if t.ref_cache_dir else self.out / "ref_cache"
        key = cache_key(self.train_samples, self.model_fp, packed=t.packed,
                        attn_implementation=self.cfg.model.attn_implementation, bf16=t.bf16,
                        dtype=self.cfg.model.dtype, device_type=acc.device.type)
        cache = RefCache(directory, key, self.model_fp)
        if not cache.load():
            # every process computes all samples (forwards stay collective under sharded setups)
            cache.compute(self.model, self.train_samples, self.pad_id, batch_size=self.cfg.eval.batch_size,
                          packed=t.packed)
            acc.wait_for_everyone()
            if acc.is_main_process:
                cache.save()
            acc.wait_for_everyone()
        self.ref_cache = cache

    def save_checkpoint(self) -> Path:
        """``checkpoints/step-NNNNNN``: adapter (``adapter/`` + accelerate's copy of the trainable tensors),
        optimiser, scheduler, RNG of every process and ``trainer_state.json`` (step = data position); atomic
        (written to ``.tmp`` and renamed)."""
        acc = self.accelerator
        root = self.out / CHECKPOINT_DIR
        final = root / f"step-{self.step:06d}"
        tmp = root / f"step-{self.step:06d}.tmp"
        if acc.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        acc.wait_for_everyone()
        acc.save_state(str(tmp))
        acc.wait_for_everyone()  # every process has written its RNG state into tmp before it is renamed
        state_dict = acc.get_state_dict(self.model)  # collective under sharded setups
        if acc.is_main_process:
            # a stock PEFT adapter directory too, so any checkpoint can be evaluated directly
            acc.unwrap_model(self.model).save_pretrained(tmp / "adapter", state_dict=state_dict)
            self._save_vision(tmp / "adapter")
            record_base(tmp / "adapter", self.cfg.model.name_or_path)
            state = {"step": self.step, "micro_batch": self.step * self.cfg.train.gradient_accumulation_steps,
                     "samples_seen": self.samples_seen, "tokens_seen": self.tokens_seen,
                     "total_steps": self.total_steps, "num_processes": acc.num_processes}
            (tmp / STATE_FILE).write_text(json.dumps(state, indent=2) + "\n")
            save_scheduler(self.scheduler, tmp)
            save_config(self.cfg, tmp / "config.yaml")
            write_manifest(tmp)  # last: every file with its hash (pldpo.training.checkpoint)
            replace_dir(tmp, final)  # a checkpoint of the same step (a resumed run's last) stays whole until then
            done = sorted(p for p in root.glob("step-*") if not p.name.endswith(".tmp"))
            for old in done[: -self.cfg.train.save_total_limit]:
                shutil.rmtree(old, ignore_errors=True)
        acc.wait_for_everyone()
        return final

    def _load_checkpoint(self) -> None:
        ckpt = resume_checkpoint(self.out / CHECKPOINT_DIR)  # no pickles, every file as written; or refused
        if ckpt is None:
            self.accelerator.print(f"--resume: no checkpoint under {self.out / CHECKPOINT_DIR}; starting fresh")
            return
        state = json.loads((ckpt / STATE_FILE).read_text())
        if state["num_processes"] != self.accelerator.num_processes:
            raise ValueError(f"checkpoint {ckpt} was written by {state['num_processes']} processes; "
                             f"resume with the same number (now {self.accelerator.num_processes})")
        if state["step"] > self.total_steps:
            raise RunDirError(f"--resume: checkpoint {ckpt} is at step {state['step']}, past this run's "
                              f"{self.total_steps} steps (train.max_steps / train.epochs)")
        self.accelerator.load_state(str(ckpt), strict=False, load_kwargs={"weights_only": True})
        load_scheduler(self.scheduler, ckpt)
        self.step = state["step"]
        self.samples_seen, self.tokens_seen = state["samples_seen"], state["tokens_seen"]
        self.resumed_from = str(ckpt)
        self.accelerator.print(f"resumed from {ckpt} at step {self.step}")

    def _save_final(self) -> dict:
        acc, t = self.accelerator, self.cfg.train
        state_dict = acc.get_state_dict(self.model)
        paths = {}
        merge = t.merge_adapter if t.merge_adapter is not None else self.cfg.stage == "sft"
        if acc.is_main_process and self.cfg.stage == "pretrain":
            full = self.out / "model"
            staged = self.out / f".model.tmp-{os.getpid()}"  # written whole, then swapped in
            shutil.rmtree(staged, ignore_errors=True)
            acc.unwrap_model(self.model).save_pretrained(staged, state_dict=state_dict)
            self.tokenizer.save_pretrained(staged)
            save_config(self.cfg, staged / "pldpo_config.yaml")
            self._save_vision(staged)
            replace_dir(staged, full)
            paths["model"] = str(full)
        elif acc.is_main_process:
            model = acc.unwrap_model(self.model)
            adapter = self.out / "adapter"
            staged = self.out / f".adapter.tmp-{os.getpid()}"  # written whole, then swapped in
            shutil.rmtree(staged, ignore_errors=True)
            model.save_pretrained(staged, state_dict=state_dict)
            self.tokenizer.save_pretrained(staged)
            save_config(self.cfg, staged / "pldpo_config.yaml")
            self._save_vision(staged)
            absolute_base_model(staged)
            record_base(staged, self.cfg.model.name_or_path)
            replace_dir(staged, adapter)
            paths["adapter"] = str(adapter)
            if merge:
                if self.cfg.model.load_in_4bit:
                    acc.print("train.merge_adapter: a 4-bit base cannot be merged; skipped (load base + adapter)")
                else:
                    merged = self.out / "merged"
                    staged = self.out / f".merged.tmp-{os.getpid()}"
                    shutil.rmtree(staged, ignore_errors=True)
                    model.merge_and_unload().save_pretrained(staged)
                    self.tokenizer.save_pretrained(staged)
                    self._save_vision(staged)  # the next stage's base carries this stage's encoder
                    replace_dir(staged, merged)
                    paths["merged"] = str(merged)
        acc.wait_for_everyone()
        return paths

    def _save_vision(self, directory: Path) -> None:
        """``vision.safetensors`` + ``vision.json`` of the trained encoder beside a saved model / adapter."""
        if self.encoder is not None:
            save_encoder(self.accelerator.unwrap_model(self.encoder), directory)

    def _write_summary(self, status: str, logger, final_eval: dict, paths: dict) -> dict:
        summary = {
            "status": status, "stage": self.cfg.stage, "loss_type": self.cfg.loss.type,
            "steps": self.step, "total_steps": self.total_steps, "samples_seen": self.samples_seen,
            "tokens_seen": self.tokens_seen, "train_samples": len(self.train_samples),
            "eval_samples": len(self.eval_samples), "processes": self.accelerator.num_processes,
            "skipped": {split: c.as_dict() for split, c in self.skipped.items()},
            "skipped_examples": self.skipped["train"].examples + self.skipped["eval"].examples,
            "prompt_truncated": sum(s.prompt_tokens_cut > 0 for s in self.train_samples),
            "ref_cache": None if self.ref_cache is None else {"path": str(self.ref_cache.path),
                                                             "reused": self.ref_cache.reused},
            "resumed_from": self.resumed_from, **({"vision": self.vision_info} if self.vision_info else {}),
            "final_train": logger.last_train, "final_eval": final_eval,
            "wall_time_s": time.time() - self.start_time, **paths,
        }
        if self.accelerator.is_main_process:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "summary.json", json.dumps(summary, indent=2) + "\n")
        return summary

    def close(self) -> None:
        """End the accelerate run (destroys the process group: avoids aborts at exit) and reset its state."""

        self.accelerator.end_training()
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()


class _Window:
    """Sums of per-sample terms between two log steps (reduced over processes at log time)."""

    def __init__(self):
        self.sums: dict[str, float] = defaultdict(float)
        self.counts: dict[str, float] = defaultdict(float)
        self.samples = 0
        self.tokens = 0
        self.counted_samples = 0  # part of samples / tokens already added to the run's counters (Trainer._count)
        self.counted_tokens = 0
        self.last_finite = True
        self.samples_global = 0.0
        self.tokens_global = 0.0

    def add(self, terms: dict, n_samples: int, n_tokens: int) -> None:
        for k, v in terms.items():
            if isinstance(v, tuple):  # (values, mask)
                values, mask = v
                self.sums[k] += float(values[mask].sum())
                self.counts[k] += float(mask.sum())
            else:
                self.sums[k] += float(v.sum())
                self.counts[k] += float(v.numel())
        self.last_finite = self.last_finite and math.isfinite(float(terms["loss"].sum()))
        self.samples += n_samples
        self.tokens += n_tokens

    def reduce(self, acc, keys: list[str]) -> dict:
        vec = torch.tensor([self.sums[k] for k in keys] + [self.counts[k] for k in keys]
                           + [self.samples, self.tokens], dtype=torch.float64, device=acc.device)
        if acc.num_processes > 1:
            vec = acc.reduce(vec, reduction="sum")
        n = len(keys)
        out = {k: float(vec[i] / vec[n + i]) if vec[n + i] > 0 else float("nan") for i, k in enumerate(keys)}
        self.samples_global, self.tokens_global = float(vec[2 * n]), float(vec[2 * n + 1])
        out["_samples"], out["_tokens"] = self.samples_global, self.tokens_global
        return out


class _MetricsLogger:
    """``metrics.jsonl`` (+ TensorBoard when installed) on the main process."""

    def __init__(self, out: Path, enabled: bool, resume_step: int | None):
        self.enabled, self.path, self.last_train = enabled, out / "metrics.jsonl", {}
        self.tb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():  # drop rows the resumed run will write again
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            atomic_write_text(self.path, "".join(line + "\n" for line in kept))
        elif resume_step is None and self.path.exists():
            self.path.unlink()
        try:
            from torch.utils.tensorboard import SummaryWriter  # optional dependency (the tensorboard extra)

            # a resumed run drops the killed run's points after its checkpoint, as metrics.jsonl does
            purge = resume_step + 1 if resume_step else None
            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=purge)
        except Exception:  # tensorboard not installed
            self.tb = None

    def log(self, step: int, epoch: float, samples_seen: int, record: dict) -> None:
        if not (self.enabled and record):
            return
        if any(k.startswith("train/") for k in record):
            self.last_train = dict(record)
        row = {"step": step, "epoch": round(epoch, 4), "samples_seen": samples_seen, **record}
        with self.path.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(cfg: RunConfig, *, resume: bool = False, overwrite: bool = False,
          action_check: ActionCheck | None = None) -> dict:
    """Run one training stage end to end; returns the run summary (also written to ``summary.json``).

    ``action_check`` is the generated-action check run at each evaluation when ``eval.action_check_samples`` > 0
    (its caller passes ``pldpo.evaluation.action_check.check_actions``: training does not import evaluation).

    A ``train.output_dir`` that holds a run needs ``resume`` (continue it, same config) or
    ``overwrite`` (delete it first; only a folder pldpo made), see :mod:`pldpo.training.run_dir`.
    The main process locks ``train.output_dir`` for the run (``data_gen.output_dir.output_lock``).
    """
    main = int(os.environ.get("RANK", "0")) == 0
    with output_lock(cfg.train.output_dir, "pldpo train", "train.output_dir") if main else contextlib.nullcontext():
        trainer = Trainer(cfg, resume=resume, overwrite=overwrite, action_check=action_check)
        try:
            return trainer.train()
        finally:
            trainer.close()
