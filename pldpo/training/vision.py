"""Visual prefix: a row's raster or precomputed visual tokens -> L prefix embeddings of the LM's width (DESIGN §5).

    from pldpo.training.vision import build_encoder, visual_inputs, save_encoder, load_encoder
    encoder = build_encoder(cfg.model, hidden=model.config.hidden_size)     # model.vision = bev | features
    x = visual_inputs([sample.visual for sample in samples])                   # (B, C, 64, 64) uint8 | (B, L, F)
    prefix = encoder(x)                                                        # (B, L, H) float32
    out = forward_packed(model, pack_samples(samples, pad, prefix_len=L), prefix_embeds=prefix)

Two kinds (``model.vision``):

* ``bev`` — :class:`BevEncoder`: the row's ``scene`` rendered by ``data_gen.bev.render_bev``
  (7 × 64 × 64 uint8; validated at data load, rendered batch by batch, nothing stored in the
  dataset) -> three
  stride-2 3×3 convolutions (64 -> 8 px) -> average pool to √L × √L cells -> a 2-layer MLP
  projector to the hidden size H, plus a learned position embedding per token.
* ``features`` — :class:`FeatureProjector`: the row's ``visual_features`` column, L × F numbers
  (stored float16; a list of L lists of F numbers, or a ``datasets`` ``Array2D``), an external
  VLA encoder's tokens -> a trainable ``Linear(F, H)`` (``model.vision_projector``), or the tokens
  as they are when F = H and the projector is off.

Trainable per stage (``pldpo.training.trainer``): ``pretrain`` every LM parameter + the encoder; ``sft`` LoRA +
the encoder; ``pldpo`` LoRA + the encoder (starting from the SFT encoder). The reference of ``sft`` and
``pldpo`` is the model with its adapter disabled fed by :func:`frozen_copy` of the encoder as the stage
started (for ``pldpo``: the SFT state), so the reference is exactly the SFT policy.

The encoder is saved beside the model or adapter as ``vision.safetensors`` (weights) and
``vision.json`` (:data:`VISION_FILE` spec: kind, tokens, channels, width, hidden, feature dim,
projector); :func:`encoder_for` loads it from the base model directory when it is there (the
PL-DPO stage starts from the SFT stage's ``merged/``, which carries the SFT encoder) and builds
a fresh, seeded one otherwise.

Evaluation (offline): :func:`load_vision_policy` gives (model, tokenizer, encoder, ref_encoder);
``pldpo.evaluation.action_check.check_actions(..., encoder=)`` and ``pldpo.evaluation.offline_eval.evaluate_offline(...,
encoder=, ref_encoder=)`` put each row's prefix (:func:`row_prefix`, once per row) before every prompt.
Condition :data:`VISION_ONLY` (``vision_only``) gives no scene text: every row's prompt is the fixed
:data:`VISION_ONLY_PROMPT`, so the command (the raster's route channel), the light and the actors reach
the policy through the prefix alone (:func:`condition_prompts`).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from data_gen.bev import CHANNELS, render_bev
from data_gen.narration import CONDITIONS, rerender_prompts
from data_gen.schema.scene import SceneError, validate_scene
from data_gen.schema.vocab import VISION_ONLY

__all__ = ["VISION_ONLY", "VISION_ONLY_PROMPT", "condition_prompts", "check_conditions", "VISION_FILE", "WEIGHTS_FILE", "FEATURES_COLUMN", "BevEncoder", "FeatureProjector", "build_encoder",
           "save_encoder", "load_encoder", "encoder_for", "frozen_copy", "row_visual", "visual_inputs",
           "prefix_embeds", "scene_prefix", "row_prefix", "load_policy_encoder",
           "VisualInputError"]

VISION_FILE = "vision.json"
WEIGHTS_FILE = "vision.safetensors"
FEATURES_COLUMN = "visual_features"  # L × F precomputed visual tokens of a row (model.vision = features)
VISION_ONLY_PROMPT = "Drive along the route."
SPEC_VERSION = 1


class VisualInputError(ValueError):
    """A row whose visual input cannot be built (no scene, malformed features); names the row and field."""


class BevEncoder(nn.Module):
    """(B, C, 64, 64) uint8 BEV raster -> (B, L, H) prefix tokens (module doc)."""

    def __init__(self, hidden: int, tokens: int = 16, channels: int = 7, width: int = 32):
        super().__init__()
        grid = math.isqrt(tokens)
        if grid * grid != tokens:
            raise ValueError(f"BevEncoder: tokens must be a square, got {tokens}")
        self.spec = {"kind": "bev", "tokens": tokens, "channels": channels, "width": width, "hidden": hidden}
        self.conv = nn.Sequential(
            nn.Conv2d(channels, width, 3, stride=2, padding=1), nn.GELU(),  # 64 -> 32
            nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.GELU(),  # 32 -> 16
            nn.Conv2d(2 * width, 2 * width, 3, stride=2, padding=1), nn.GELU(),  # 16 -> 8
        )
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.proj = nn.Sequential(nn.Linear(2 * width, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.pos = nn.Parameter(torch.zeros(tokens, hidden))
        nn.init.normal_(self.proj[2].weight, std=0.02)  # prefix tokens start at the scale of token embeddings
        nn.init.zeros_(self.proj[2].bias)

    @property
    def tokens(self) -> int:
        return self.spec["tokens"]

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        x = raster.to(self.pos.dtype) / 255.0  # (B, C, 64, 64) in [0, 1]
        f = self.pool(self.conv(x))  # (B, 2w, √L, √L)
        f = f.flatten(2).transpose(1, 2)  # (B, L, 2w), cells row-major (far-left first)
        return self.proj(f) + self.pos  # (B, L, H)


class FeatureProjector(nn.Module):
    """(B, L, F) precomputed visual tokens -> (B, L, H): a linear projector, or the identity (F = H)."""

    def __init__(self, hidden: int, feature_dim: int | None = None, projector: bool = True):
        super().__init__()
        feature_dim = feature_dim or hidden
        if not projector and feature_dim != hidden:
            raise ValueError(f"model.vision_projector=false needs vision_feature_dim ({feature_dim}) = the LM's "
                             f"hidden size ({hidden})")
        self.spec = {"kind": "features", "feature_dim": feature_dim, "hidden": hidden, "projector": projector}
        self.proj = nn.Linear(feature_dim, hidden) if projector else None

    tokens = None  # L comes from the data

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        if feats.shape[-1] != self.spec["feature_dim"]:
            raise VisualInputError(f"visual features are {feats.shape[-1]} wide, the projector expects "
                                   f"{self.spec['feature_dim']} (model.vision_feature_dim)")
        x = feats.float()  # (B, L, F)
        return self.proj(x) if self.proj is not None else x  # (B, L, H)


def _from_spec(spec: dict) -> nn.Module:
    if spec.get("version", SPEC_VERSION) != SPEC_VERSION:
        raise ValueError(f"{VISION_FILE}: spec version {spec.get('version')} is not {SPEC_VERSION}")
    if spec["kind"] == "bev":
        return BevEncoder(spec["hidden"], spec["tokens"], spec["channels"], spec["width"])
    if spec["kind"] == "features":
        return FeatureProjector(spec["hidden"], spec["feature_dim"], spec["projector"])
    raise ValueError(f"{VISION_FILE}: unknown kind {spec['kind']!r}")


def build_encoder(model_cfg, hidden: int) -> nn.Module | None:
    """A fresh encoder for ``model_cfg.vision`` (None for ``none``); seed torch first for a fixed init."""
    if model_cfg.vision == "none":
        return None
    if model_cfg.vision == "bev":

        return BevEncoder(hidden, model_cfg.vision_tokens, len(CHANNELS))
    return FeatureProjector(hidden, model_cfg.vision_feature_dim, model_cfg.vision_projector)


def save_encoder(encoder: nn.Module, directory: str | Path) -> None:
    """``vision.safetensors`` + ``vision.json`` in ``directory``."""

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in encoder.state_dict().items()}
    save_file(state, str(directory / WEIGHTS_FILE))
    (directory / VISION_FILE).write_text(json.dumps({"version": SPEC_VERSION, **encoder.spec}, indent=2) + "\n")


def load_encoder(directory: str | Path) -> nn.Module | None:
    """The encoder saved in ``directory``, or None when it holds no ``vision.json``."""

    directory = Path(directory)
    if not (directory / VISION_FILE).exists():
        return None
    encoder = _from_spec(json.loads((directory / VISION_FILE).read_text()))
    state = load_file(str(directory / WEIGHTS_FILE)) if (directory / WEIGHTS_FILE).exists() else {}
    encoder.load_state_dict(state, strict=True)
    return encoder


def encoder_for(model_cfg, hidden: int, base_dir: str | Path | None) -> nn.Module | None:
    """The encoder a run starts from: the one saved with the base model (checked against the config), else fresh."""
    if model_cfg.vision == "none":
        return None
    saved = load_encoder(base_dir) if base_dir is not None and Path(base_dir).is_dir() else None
    fresh = build_encoder(model_cfg, hidden)
    if saved is None:
        return fresh
    if saved.spec != fresh.spec:
        raise ValueError(f"{Path(base_dir) / VISION_FILE} holds a {saved.spec} encoder, the config asks for "
                         f"{fresh.spec} (model.vision / vision_tokens / vision_feature_dim / vision_projector)")
    return saved


def frozen_copy(encoder: nn.Module | None) -> nn.Module | None:
    """A detached copy in eval mode with every parameter frozen (the reference's encoder state)."""
    if encoder is None:
        return None
    ref = copy.deepcopy(encoder).eval()
    return ref.requires_grad_(False)


def row_visual(row: dict, kind: str, index: int = 0) -> str | np.ndarray:
    """The visual input of one row: its validated ``scene`` JSON text (``bev``: rendered to the raster batch by
    batch in :func:`visual_inputs`, so a sample holds ~1 KB instead of a 28 KB raster) or its (L, F) float16
    ``visual_features`` (``features``); :class:`VisualInputError` names the row and the field."""
    where = f"row {index} (id {row.get('id')!r})"
    if kind == "bev":

        scene = row.get("scene")
        if scene is None:
            raise VisualInputError(f"{where}: field 'scene' is missing (model.vision=bev renders it)")
        try:
            data = json.loads(scene) if isinstance(scene, str) else scene
            validate_scene(data, "scene")
        except (SceneError, ValueError) as exc:
            raise VisualInputError(f"{where}: field 'scene': {exc}") from None
        return scene if isinstance(scene, str) else json.dumps(scene, sort_keys=True)
    if kind == "features":
        feats = row.get(FEATURES_COLUMN)
        if feats is None:
            raise VisualInputError(f"{where}: field '{FEATURES_COLUMN}' is missing (model.vision=features)")
        try:
            arr = np.asarray(feats, dtype=np.float32)
        except (TypeError, ValueError):
            raise VisualInputError(f"{where}: field '{FEATURES_COLUMN}' must be L lists of F numbers") from None
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise VisualInputError(f"{where}: field '{FEATURES_COLUMN}' must be L × F, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise VisualInputError(f"{where}: field '{FEATURES_COLUMN}' holds a non-finite number")
        return arr.astype(np.float16)
    raise ValueError(f"unknown vision kind {kind!r}")


def visual_inputs(visuals: list, device: torch.device | str | None = None) -> torch.Tensor:
    """Stack per-sample inputs to (B, C, H, W) uint8 or (B, L, F) float16; they must share one shape. A scene
    (JSON text or dict) is rendered to its BEV raster here (``data_gen.bev.render_bev``, < 1 ms each)."""
    if any(isinstance(v, (str, dict)) for v in visuals):

        visuals = [render_bev(v) if isinstance(v, (str, dict)) else v for v in visuals]
    shapes = {v.shape for v in visuals}
    if len(shapes) != 1:
        raise VisualInputError(f"visual inputs of one batch differ in shape {sorted(shapes)}: every row needs "
                               f"the same L × F")
    return torch.from_numpy(np.stack(visuals)).to(device)


def prefix_embeds(encoder: nn.Module | None, samples, device) -> torch.Tensor | None:
    """(B, L, H) prefix of ``samples`` (their ``.visual``) through ``encoder``; None without an encoder."""
    if encoder is None:
        return None
    return encoder(visual_inputs([s.visual for s in samples], device))


def load_policy_encoder(model_path: str | Path, adapter_dir: str | Path | None = None) -> nn.Module | None:
    """The trained encoder of a policy: the one beside its adapter, else beside its model (eval mode), or None."""
    for d in (adapter_dir, model_path):
        if d is not None:
            encoder = load_encoder(d)
            if encoder is not None:
                return encoder.eval()
    return None


def check_conditions(conditions, encoder, extra: tuple[str, ...] = ()) -> None:
    """Raise a clear error unless every evaluation condition is known (a text condition, :data:`VISION_ONLY`, or one of
    ``extra``) and :data:`VISION_ONLY` comes with a visual ``encoder`` (it gives the policy no scene text)."""

    valid = (*CONDITIONS, VISION_ONLY, *extra)
    unknown = [c for c in conditions if c not in valid]
    if unknown or not conditions:
        raise ValueError(f"conditions {unknown or list(conditions)} invalid (valid: {', '.join(valid)})")
    if VISION_ONLY in conditions and encoder is None:
        raise ValueError(f"condition {VISION_ONLY!r} gives the policy no scene text, only its visual prefix: it "
                         f"needs a vision policy's encoder (pldpo.training.vision.load_vision_policy)")


def condition_prompts(rows: list[dict], condition: str, noise=None) -> list[str]:
    """The prompts of ``rows`` under an evaluation condition: ``template`` / ``flat`` / ``csn`` re-rendered from
    each row's ``scene`` (``data_gen.narration.rerender_prompts``, optional perception noise), ``prompt`` the
    stored prompt, :data:`VISION_ONLY` the fixed :data:`VISION_ONLY_PROMPT` for every row (no scene text; only a
    policy with a visual prefix can be scored under it, and it is trained on it when a share of its training
    rows carry that prompt, as the demo's vision stage does)."""
    if condition == VISION_ONLY:
        return [VISION_ONLY_PROMPT] * len(rows)
    if condition == "prompt":
        return [r["prompt"] for r in rows]

    return rerender_prompts([r["scene"] for r in rows], condition, noise, [r["id"] for r in rows])




@torch.no_grad()
def row_prefix(encoder: nn.Module, rows: list[dict], device=None, batch_size: int = 64) -> torch.Tensor:
    """(N, L, H) visual prefix of dataset rows, once per row: each row's ``scene`` (``bev``) or
    ``visual_features`` (``features``) through ``encoder`` (:func:`row_visual` names a bad row), in eval mode."""
    kind = encoder.spec["kind"]
    device = device if device is not None else next(encoder.parameters(), torch.zeros(0)).device
    was_training = encoder.training
    encoder.eval()
    out = []
    for start in range(0, len(rows), batch_size):
        chunk = rows[start:start + batch_size]
        visuals = [row_visual(r, kind, start + i) for i, r in enumerate(chunk)]
        out.append(encoder(visual_inputs(visuals, device)))
    encoder.train(was_training)
    return torch.cat(out) if out else torch.zeros(0)


@torch.no_grad()
def scene_prefix(encoder: nn.Module, scenes: list, device=None) -> torch.Tensor:
    """(N, L, H) visual prefix of perceived scene dicts (closed loop: the policy observes scenes): each scene's
    BEV raster through a ``bev`` encoder; pass it to ``pldpo.policy.generate_texts(prefix_embeds=)``."""
    if encoder.spec["kind"] != "bev":
        raise ValueError(f"scene_prefix needs a bev encoder; a {encoder.spec['kind']} encoder reads precomputed "
                         f"features, which closed loop does not have")
    return encoder(visual_inputs(list(scenes), device))


