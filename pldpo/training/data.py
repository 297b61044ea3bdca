"""Preference rows -> checked, tokenised, truncated samples (DESIGN §2-§5).

    from pldpo.training.data import load_rows, prepare_samples
    rows = load_rows("runs/data")                       # list of dicts, schema v1 columns
    samples, skipped = prepare_samples(rows, tokenizer, cfg.data, cfg.loss.beta_by_scene)

A sample is one Plackett-Luce list: the prompt ``x`` tokenised once and the M
candidates ``y(1) … y(M)`` (chosen first, then rejected by increasing risk),
each tokenised as ``completion + EOS``. The packed row of DESIGN §5 holds
``P + Σ_c R_c`` tokens (P prompt tokens, R_c tokens of candidate c); the
length budget ``data.max_length`` bounds that sum.

Truncation (DESIGN §5):

* completions are never cut;
* when ``P + Σ R_c > max_length`` the prompt is cut from the **left** (after a
  leading BOS, which is kept), because narration puts the causal instruction
  last; the last ``data.protect_prompt_tokens`` prompt tokens (and, when
  ``data.protect_from`` is set, everything from its last occurrence on) must
  survive;
* a sample that still does not fit is skipped and counted (``too_long``).

Bad rows (fewer than 2 candidates, empty or duplicate candidate text, missing
columns or values, duplicate ids, a scene type the β table does not know) raise
:class:`BadRowError` naming the row and the field, or are skipped and counted
with ``data.on_bad_row: skip``.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data_gen.schema.dataset_io import check_rows, load_saved_dataset
from pldpo.training.config import DataConfig

__all__ = [
    "REQUIRED_COLUMNS",
    "BadRowError",
    "Sample",
    "SkipCounter",
    "beta_for_scene",
    "check_row",
    "load_rows",
    "split_key",
    "split_train_eval",
    "tokenize_prompt",
    "tokenize_prompt_spans",
    "truncate_prompt",
    "prepare_samples",
    "tokenize_sample",
    "boundary_merges",
    "samples_fingerprint",
]

#: columns of schema v1 (see the dataset contract) the trainer reads
REQUIRED_COLUMNS = ("id", "prompt", "chosen", "rejected", "scene_type")
#: columns read too when present, to check the row's schema version and risk order (``check_rows``)
SHAPE_COLUMNS = ("schema_version", "rejected_risk")


class BadRowError(ValueError):
    """A malformed preference row; the message names the row, its id and the field."""

    def __init__(self, index: int, row_id: Any, field_name: str, message: str, reason: str, source: str = ""):
        self.index, self.row_id, self.field_name, self.reason = index, row_id, field_name, reason
        where = f"{source}: " if source else ""
        super().__init__(f"{where}row {index} (id {row_id!r}): field '{field_name}' {message}")


@dataclass
class Sample:
    """One tokenised Plackett-Luce list, ready for packing."""

    #: the row's ``id``
    id: str
    #: the row's ``scene_type``
    scene_type: str
    #: temperature β of this sample, from the config's β table
    beta: float
    #: prompt token ids (after truncation), P tokens, BOS included when the tokenizer adds one
    prompt_ids: list[int]
    #: candidate token ids, rank order (index 0 = chosen), each ends with EOS
    completion_ids: list[list[int]]
    #: prompt tokens cut from the left by the length budget
    prompt_tokens_cut: int = 0
    #: visual input (model.vision, pldpo.training.vision): the row's scene JSON text (rendered to its (C, 64, 64) uint8
    #: BEV raster batch by batch) or a raster, or (L, F) float16 precomputed visual tokens; None for text only
    visual: Any = None

    @property
    def num_candidates(self) -> int:
        return len(self.completion_ids)

    @property
    def packed_length(self) -> int:
        """Tokens of the packed row, ``P + Σ_c R_c``."""
        return len(self.prompt_ids) + sum(len(c) for c in self.completion_ids)


@dataclass
class SkipCounter:
    """Rows left out of training, by reason (reported in the run summary)."""

    counts: Counter = field(default_factory=Counter)
    #: first few messages, for the log
    examples: list[str] = field(default_factory=list)

    def add(self, reason: str, message: str) -> None:
        self.counts[reason] += 1
        if len(self.examples) < 10:
            self.examples.append(message)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))


def beta_for_scene(scene_type: str, beta_by_scene: dict[str, float]) -> float:
    """β of a scene type from the config table; an unknown type is an error listing the valid ones."""
    try:
        return float(beta_by_scene[scene_type])
    except (KeyError, TypeError):
        valid = ", ".join(sorted(beta_by_scene))
        raise ValueError(
            f"unknown scene type {scene_type!r}: loss.beta_by_scene knows {valid} "
            f"(add it to loss.beta_by_scene to train on it)"
        ) from None


def _nonempty_str(value: Any) -> bool:
    return isinstance(value, str) and value.strip() != ""


def _not_text(value: Any) -> str | None:
    """How a value that should be text is not (``"a float (nan)"``), or None when it is a string."""
    return None if isinstance(value, str) else f"must be text, got {type(value).__name__} {value!r}"


def check_row(row: dict, index: int, beta_by_scene: dict[str, float], source: str = "") -> None:
    """Raise :class:`BadRowError` when ``row`` cannot be a training sample (see module docstring)."""
    row_id = row.get("id")

    def bad(field_name: str, message: str, reason: str) -> BadRowError:
        return BadRowError(index, row_id, field_name, message, reason, source)

    for name in REQUIRED_COLUMNS:
        if name not in row or row[name] is None:
            raise bad(name, "is missing", "missing_field")
    if not _nonempty_str(row["id"]):
        raise bad("id", "must be a non-empty string", "missing_field")
    for name in ("prompt", "chosen", "scene_type"):  # e.g. a NaN from a spreadsheet, or a list
        if _not_text(row[name]):
            raise bad(name, _not_text(row[name]), "bad_type")
    if not _nonempty_str(row["prompt"]):
        raise bad("prompt", "is empty", "empty_prompt")
    if not _nonempty_str(row["chosen"]):
        raise bad("chosen", "is empty", "empty_candidate")
    rejected = row["rejected"]
    if not isinstance(rejected, (list, tuple)):
        raise bad("rejected", f"must be a list of action texts, got {type(rejected).__name__}", "missing_field")
    if len(rejected) < 1:
        raise bad("rejected", "is empty: a sample needs at least 2 candidates (chosen + 1 rejected)",
                  "too_few_candidates")
    for k, text in enumerate(rejected):
        if _not_text(text):
            raise bad(f"rejected[{k}]", _not_text(text), "bad_type")
        if not _nonempty_str(text):
            raise bad(f"rejected[{k}]", "is empty", "empty_candidate")
    seen: dict[str, str] = {}
    for name, text in [("chosen", row["chosen"])] + [(f"rejected[{k}]", t) for k, t in enumerate(rejected)]:
        key = text.strip()
        if key in seen:
            raise bad(name, f"duplicates {seen[key]} ({text!r})", "duplicate_candidate")
        seen[key] = name
    if row["scene_type"] not in beta_by_scene:
        valid = ", ".join(sorted(beta_by_scene))
        raise bad("scene_type", f"is {row['scene_type']!r}, not in loss.beta_by_scene (valid: {valid})",
                  "unknown_scene_type")


def load_rows(path: str | Path, columns: tuple[str, ...] = REQUIRED_COLUMNS, why: str = "",
              optional: tuple[str, ...] = ()) -> list[dict]:
    """Rows of a preference dataset directory (``datasets.save_to_disk``, else ``data.jsonl``).

    Only ``columns`` (and those of ``optional`` it has) are read from a saved dataset; one without them is an error naming the
    columns (plus ``why``, the reason the caller needs them). ``data.jsonl`` rows are returned
    as they are: their fields are checked row by row by the caller (:func:`check_row`).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset directory {path} does not exist (make one with `pldpo generate`)")
    if (path / "dataset_info.json").exists() or (path / "state.json").exists():
        ds = load_saved_dataset(path)  # a damaged file is named
        missing = [c for c in columns if c not in ds.column_names]
        if missing:
            raise ValueError(f"dataset {path} has no column(s) {missing} (has {ds.column_names}){why}")
        extra = [c for c in (*optional, *SHAPE_COLUMNS) if c in ds.column_names and c not in columns]
        return check_rows(ds.select_columns(list(dict.fromkeys(list(columns) + extra))).to_list(), str(path))
    jsonl = path / "data.jsonl"
    if jsonl.exists():
        rows = []
        with jsonl.open("rb") as fh:
            for n, raw in enumerate(fh):
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError as exc:
                    raise ValueError(f"{jsonl}: line {n + 1} is not valid UTF-8 (byte 0x{raw[exc.start]:02x} "
                                     f"at column {exc.start + 1})") from None
                if line.strip():
                    try:
                        rows.append(json.loads(line))
                    except json.JSONDecodeError as exc:
                        raise ValueError(f"{jsonl}: line {n + 1} is not valid JSON: {exc}") from None
                    if not isinstance(rows[-1], dict):
                        raise ValueError(f"{jsonl}: line {n + 1} must be a JSON object (one row), "
                                         f"got {type(rows[-1]).__name__}")
        return check_rows(rows, str(jsonl))  # schema version, risk lists against 'rejected', 0 rows
    raise FileNotFoundError(f"{path} holds neither a saved datasets.Dataset nor data.jsonl")


def split_key(row: dict) -> str:
    """What a row is split by: its prompt text (rows sharing a prompt stay on one side), else its id."""
    prompt = row.get("prompt")
    return f"prompt:{prompt}" if isinstance(prompt, str) else f"id:{row.get('id')}"


def split_train_eval(rows: list[dict], eval_fraction: float) -> tuple[list[int], list[int]]:
    """Indices of train and held-out rows, split by a hash of :func:`split_key`.

    The key comes from the data only (no seed): every stage trained on the same dataset (SFT,
    then PL-DPO with another ``train.seed``) and ``pldpo evaluate offline`` hold out the same
    rows, and rows that share a prompt are never split between train and eval. Stable under
    reordering.
    """
    train, held = [], []
    for i, row in enumerate(rows):
        digest = hashlib.sha256(f"pldpo-split:{split_key(row)}".encode()).digest()
        u = int.from_bytes(digest[:8], "big") / 2**64  # uniform in [0, 1)
        (held if u < eval_fraction else train).append(i)
    return train, held


def render_prompt(tokenizer, prompt: str, use_chat_template: bool) -> str:
    """The prompt text fed to the tokenizer (optionally wrapped in the tokenizer's chat template)."""
    if not use_chat_template:
        return prompt
    if not getattr(tokenizer, "chat_template", None):
        raise ValueError("model.use_chat_template is true but the tokenizer has no chat template")
    return tokenizer.apply_chat_template([{"role": "user", "content": prompt}], tokenize=False,
                                         add_generation_prompt=True)


def tokenize_prompt(tokenizer, text: str, *, use_chat_template: bool, protect_from: str | None) -> tuple[list[int], int]:
    """Token ids of the prompt and the number of leading ids that may be cut (the rest is protected).

    With ``protect_from`` set, tokens overlapping the last occurrence of that text
    and everything after it are protected (found through the fast tokenizer's
    offset mapping); otherwise the whole prompt is cuttable here and only
    ``protect_prompt_tokens`` applies (see :func:`truncate_prompt`). A chat template's
    header, which must survive too, is given by :func:`tokenize_prompt_spans`.
    """
    ids, _head, cuttable = tokenize_prompt_spans(tokenizer, text, use_chat_template=use_chat_template,
                                                 protect_from=protect_from)
    return ids, cuttable


_SENTINEL = "\u2063pldpo-user-content\u2063"


def chat_frame(tokenizer) -> tuple[str, str]:
    """(header, footer): the text a chat template puts before and after the user's content."""
    framed = render_prompt(tokenizer, _SENTINEL, True)
    if framed.count(_SENTINEL) != 1:
        raise ValueError("model.use_chat_template: the tokenizer's chat template does not show the user content once")
    header, footer = framed.split(_SENTINEL)
    return header, footer


def tokenize_prompt_spans(tokenizer, text: str, *, use_chat_template: bool,
                          protect_from: str | None) -> tuple[list[int], int, int]:
    """(ids, head, cuttable): left truncation may cut only ``ids[head:cuttable]``.

    ``head`` covers a chat template's header (role tag, system text, BOS) and ``cuttable``
    stops before its footer (end of turn, assistant tag) and before ``protect_from``: only the
    user content is ever cut.
    """
    rendered = render_prompt(tokenizer, text, use_chat_template)
    frame = chat_frame(tokenizer) if use_chat_template else None
    if frame is not None and not (rendered.startswith(frame[0]) and rendered.endswith(frame[1])):
        frame = None  # the template rewrites around the content: fall back to the plain rules
    # a chat template already contains BOS; a plain prompt gets the tokenizer's special tokens
    want_offsets = protect_from is not None or frame is not None
    enc = tokenizer(rendered, add_special_tokens=not use_chat_template, return_offsets_mapping=want_offsets)
    ids = list(enc["input_ids"])
    offsets = enc["offset_mapping"] if want_offsets else None
    head, cuttable = 0, len(ids)
    if frame is not None:
        start, end = len(frame[0]), len(rendered) - len(frame[1])
        head = next((k for k, (a, b) in enumerate(offsets) if a >= start and b > a), len(ids))
        cuttable = next((k for k, (a, b) in enumerate(offsets) if b > end and k >= head), len(ids))
    if protect_from is not None:
        start = rendered.rfind(protect_from)
        if start >= 0:
            cuttable = min(cuttable, next((k for k, (a, b) in enumerate(offsets) if b > start and b > a), len(ids)))
    return ids, head, cuttable


def truncate_prompt(prompt_ids: list[int], cuttable: int, budget: int, *, protect_tokens: int,
                    keep_first: bool, keep_head: int = 0) -> list[int] | None:
    """Cut ``prompt_ids`` from the left to at most ``budget`` tokens, or None when it cannot be done.

    ``keep_first`` keeps a leading BOS, ``keep_head`` the first N tokens (a chat template's
    header). Only tokens before index ``cuttable`` and before the last ``protect_tokens`` may go.
    """
    P = len(prompt_ids)
    if P <= budget:
        return list(prompt_ids)
    head = prompt_ids[:max(keep_head, 1 if keep_first else 0)]
    body = prompt_ids[len(head):]
    keep = budget - len(head)  # tokens of the body that fit
    n_cut = len(body) - keep
    protected_from = min(cuttable - len(head), len(body) - min(protect_tokens, len(body)))
    if keep <= 0 or n_cut > protected_from:
        return None
    return head + body[n_cut:]


def prepare_samples(
    rows: list[dict],
    tokenizer,
    data_cfg: DataConfig,
    beta_by_scene: dict[str, float],
    *,
    indices: list[int] | None = None,
    use_chat_template: bool = False,
    chosen_only: bool = False,
    skipped: SkipCounter | None = None,
    source: str = "",
    vision: str = "none",
    prefix_len: int = 0,
) -> tuple[list[Sample], SkipCounter]:
    """Check, tokenise and truncate ``rows[indices]``; returns samples and the skip counts.

    ``chosen_only`` keeps only the chosen candidate (SFT stage). Bad rows raise
    :class:`BadRowError` unless ``data_cfg.on_bad_row == "skip"``. ``vision`` (``bev`` |
    ``features``) attaches each row's visual input (``pldpo.training.vision.row_visual``: the raster of its
    ``scene``, rendered here, or its ``visual_features``); ``prefix_len`` visual prefix slots count
    against ``data.max_length``.
    """
    skipped = skipped if skipped is not None else SkipCounter()
    indices = list(range(len(rows))) if indices is None else indices
    if tokenizer.eos_token_id is None:
        raise ValueError("the tokenizer has no EOS token; completions are tokenised as text + EOS")
    samples: list[Sample] = []
    seen_ids: dict[str, int] = {}
    for i in indices:
        row = rows[i]
        try:
            check_row(row, i, beta_by_scene, source)
            if row["id"] in seen_ids:
                raise BadRowError(i, row["id"], "id", f"duplicates row {seen_ids[row['id']]}", "duplicate_id", source)
            visual = _row_visual(row, i, vision, source)
        except BadRowError as exc:
            if data_cfg.on_bad_row == "error":
                raise
            skipped.add(exc.reason, str(exc))
            continue
        seen_ids[row["id"]] = i
        sample = tokenize_sample(row, tokenizer, data_cfg, beta_by_scene, use_chat_template=use_chat_template,
                                 chosen_only=chosen_only, prefix_len=prefix_len)
        if isinstance(sample, str):
            skipped.add("too_long", f"row {i} (id {row['id']!r}): {sample}")
            continue
        sample.visual = visual
        samples.append(sample)
    return samples, skipped


def _row_visual(row: dict, index: int, vision: str, source: str):
    """The row's visual input (None for text only); a row that cannot give one is a :class:`BadRowError`."""
    if vision == "none":
        return None
    from pldpo.training.vision import (  # start-up time: torch, for vision rows only
        VisualInputError,
        row_visual,
    )

    try:
        return row_visual(row, vision, index)
    except VisualInputError as exc:
        raise BadRowError(index, row["id"], "scene" if vision == "bev" else "visual_features",
                          f"cannot give a visual input: {exc}", "bad_visual", source) from None


def tokenize_sample(row: dict, tokenizer, data_cfg: DataConfig, beta_by_scene: dict[str, float], *,
                    use_chat_template: bool, chosen_only: bool = False, prefix_len: int = 0) -> Sample | str:
    """A checked row as a :class:`Sample` (prompt cut to the length budget), or why it does not fit.

    Each candidate is tokenised on its own (``completion + EOS``) and follows the prompt's ids unchanged: the
    training rows hold exactly the ids a generation from the prompt continues (``generate_texts``), wherever a
    tokenizer would merge across the boundary of the joined text (:func:`boundary_merges`).
    """
    eos, bos = tokenizer.eos_token_id, tokenizer.bos_token_id
    candidates = [row["chosen"]] + ([] if chosen_only else list(row["rejected"]))
    completions = [tokenizer(c, add_special_tokens=False)["input_ids"] + [eos] for c in candidates]
    prompt_ids, head, cuttable = tokenize_prompt_spans(tokenizer, row["prompt"], use_chat_template=use_chat_template,
                                                       protect_from=data_cfg.protect_from)
    completion_tokens = sum(len(c) for c in completions)
    budget = data_cfg.max_length - completion_tokens - prefix_len
    keep_first = bos is not None and len(prompt_ids) > 0 and prompt_ids[0] == bos
    kept = truncate_prompt(prompt_ids, cuttable, budget, protect_tokens=data_cfg.protect_prompt_tokens,
                           keep_first=keep_first, keep_head=head)
    if kept is None:
        return (f"prompt {len(prompt_ids)} + candidates {completion_tokens} tokens exceed data.max_length="
                f"{data_cfg.max_length} even after cutting the unprotected prompt")
    return Sample(id=row["id"], scene_type=row["scene_type"], beta=beta_for_scene(row["scene_type"], beta_by_scene),
                  prompt_ids=kept, completion_ids=completions, prompt_tokens_cut=len(prompt_ids) - len(kept))


def boundary_merges(tokenizer, prompt: str, completion: str, *, use_chat_template: bool) -> bool:
    """Whether the tokenizer, given prompt + completion as one text, merges tokens across their boundary.

    True when ``tokenize(rendered prompt + completion)`` differs from the prompt's ids followed by the
    completion's own ids (what the trainer packs). SmolLM2's byte-level BPE never does for the narrated prompts
    (they end with a full stop, or with the chat template's ``assistant\\n``); a prompt ending in a letter
    without a template can (``... go straight`` + ``waypoints`` -> ``straightwaypoints``).
    """
    ids, _head, _cut = tokenize_prompt_spans(tokenizer, prompt, use_chat_template=use_chat_template, protect_from=None)
    rendered = render_prompt(tokenizer, prompt, use_chat_template)
    joint = tokenizer(rendered + completion, add_special_tokens=not use_chat_template)["input_ids"]
    return list(joint) != ids + list(tokenizer(completion, add_special_tokens=False)["input_ids"])


def samples_fingerprint(samples: list[Sample]) -> str:
    """SHA-256 over every sample's id and token ids: changes with the data, tokenizer, template or budget."""
    h = hashlib.sha256()
    for s in samples:
        h.update(s.id.encode())
        h.update(json.dumps([s.prompt_ids, s.completion_ids]).encode())
        if s.visual is not None:  # text-only fingerprints are unchanged
            h.update(s.visual.encode() if isinstance(s.visual, str) else s.visual.tobytes())
    return h.hexdigest()
