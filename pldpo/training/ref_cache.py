"""Reference log-probs computed once before training and cached on disk.

The reference policy is fixed (the model with its adapter disabled), so its
per-candidate log-probs ``log π_ref(y_c | x)`` can be computed once and read
back every step instead of a second forward pass.

The cache file is keyed by a SHA-256 over

* the tokenised samples (ids and token ids: changes with the dataset, the
  tokenizer, the chat template and the length budget / truncation),
* a content fingerprint of the base model (config, parameter names, shapes, dtypes and
  every byte of every base tensor; adapter weights excluded),
* the numerics of the forward pass: the batch layout (packed or naive), the attention
  implementation, bf16 autocast (``train.bf16``), the storage dtype (``model.dtype``), the
  device type and the torch version,

and stores the key inside; a file whose key differs is never reused (it is
recomputed and overwritten), so a stale cache cannot leak into a run. The file also holds the
model fingerprint on its own and a SHA-256 of its values (ids, log-probs, candidate counts): a
file whose values were edited after it was written, or that came from other model weights, is
named on stderr and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch

from pldpo.training.data import samples_fingerprint
from pldpo.training.model import reference_mode
from pldpo.training.packing import collate, forward_logps
from pldpo_core.config import atomic_write

__all__ = ["model_fingerprint", "cache_key", "values_hash", "RefCache"]

def model_fingerprint(model) -> str:
    """Content digest of the base weights (every value; LoRA tensors excluded) and the model config.

    Hashing all bytes costs about a second per GB; a sample of the values would miss an in-place
    edit between its points and reuse a stale cache.
    """
    h = hashlib.sha256()
    base = getattr(model, "module", model)
    config = getattr(base, "config", None)
    if config is not None:
        h.update(config.to_json_string(use_diff=False).encode())
    for name, p in base.named_parameters():
        if "lora_" in name:
            continue
        name = name.replace("base_model.model.", "").replace(".base_layer", "")
        h.update(f"{name}:{tuple(p.shape)}:{p.dtype}".encode())
        h.update(p.detach().reshape(-1).contiguous().cpu().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def cache_key(samples, model_fp: str, *, packed: bool, attn_implementation: str, bf16: bool, dtype: str,
              device_type: str = "cpu") -> str:
    """SHA-256 over everything that changes the cached numbers (see the module docstring)."""
    payload = json.dumps({"samples": samples_fingerprint(samples), "model": model_fp, "packed": packed,
                          "attn": attn_implementation, "bf16": bool(bf16), "dtype": dtype,
                          "device": device_type, "torch": torch.__version__}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def values_hash(ids, logps, counts) -> str | None:
    """SHA-256 of a cache file's contents (ids, float32 log-probs, candidate counts); None when malformed."""
    if not (isinstance(ids, list) and isinstance(logps, torch.Tensor) and isinstance(counts, torch.Tensor)):
        return None
    h = hashlib.sha256(json.dumps(ids).encode())
    h.update(logps.detach().float().contiguous().numpy().tobytes())
    h.update(counts.detach().long().contiguous().numpy().tobytes())
    return h.hexdigest()


class RefCache:
    """``{sample id: (M,) reference log-probs}`` in ``<dir>/ref_logps.pt``, valid only for its key."""

    FILE = "ref_logps.pt"

    def __init__(self, directory: str | Path, key: str, model_fp: str | None = None):
        self.path = Path(directory) / self.FILE
        self.key, self.model_fp = key, model_fp
        self.table: dict[str, torch.Tensor] = {}
        self.reused = False

    def load(self) -> bool:
        """Read the file when its key, model fingerprint and values hash match; returns whether it was reused."""
        if not self.path.exists():
            return False
        try:
            blob = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception:  # unreadable or truncated: recompute
            return False
        if not isinstance(blob, dict) or blob.get("key") != self.key:
            return False
        problem = None
        if self.model_fp is not None and blob.get("model") != self.model_fp:
            problem = "was computed from other model weights"
        elif blob.get("values_sha256") != values_hash(blob.get("ids"), blob.get("logps"), blob.get("num_candidates")):
            problem = "holds values that differ from their stored SHA-256 (edited after it was written)"
        if problem is not None:
            print(f"pldpo: note: reference cache {self.path} {problem}; recomputing it", file=sys.stderr)
            return False
        self.table = {i: row[:n] for i, row, n in zip(blob["ids"], blob["logps"], blob["num_candidates"].tolist())}
        self.reused = True
        return True

    def save(self) -> None:
        ids = list(self.table)
        M = max(len(v) for v in self.table.values())
        logps = torch.zeros(len(ids), M, dtype=torch.float32)
        counts = torch.zeros(len(ids), dtype=torch.long)
        for k, i in enumerate(ids):
            logps[k, : len(self.table[i])] = self.table[i]
            counts[k] = len(self.table[i])
        state = {"key": self.key, "model": self.model_fp, "ids": ids, "logps": logps, "num_candidates": counts,
                 "values_sha256": values_hash(ids, logps, counts)}
        atomic_write(self.path, lambda tmp: torch.save(state, tmp))

    @torch.no_grad()
    def compute(self, model, samples, pad_id: int, *, batch_size: int, packed: bool) -> None:
        """Reference log-probs of every sample (eval mode, adapter disabled)."""
        was_training = model.training
        model.eval()
        device = next(model.parameters()).device
        for start in range(0, len(samples), batch_size):
            chunk = samples[start:start + batch_size]
            with reference_mode(model):
                out = forward_logps(model, collate(chunk, pad_id, packed=packed).to(device))
            for b, s in enumerate(chunk):
                self.table[s.id] = out.logps[b, : s.num_candidates].float().cpu()
        model.train(was_training)

    def lookup(self, samples, M: int) -> torch.Tensor:
        """(B, M) reference log-probs of ``samples`` (0 at padded slots)."""
        out = torch.zeros(len(samples), M, dtype=torch.float32)
        for b, s in enumerate(samples):
            try:
                row = self.table[s.id]
            except KeyError:
                raise KeyError(f"sample {s.id!r} is not in the reference cache {self.path}") from None
            out[b, : len(row)] = row
        return out
