"""``render(scene, condition)``: one scene -> the prompt text the model sees, in one of three conditions.

    from data_gen.narration import render
    n = render(scene_dict, "csn")          # or a data_gen.schema.scene.Scene
    n.text         # the prompt: notice + " " + instruction (instruction last, so a left cut keeps it)
    n.instruction  # the part the trainer must protect
    n.notice       # everything before it (template: the vague notice or ""; flat: fact
                   # fragments; csn: the [EGO] [ROAD] [SIGNAL] parts)

A dict is validated on every call (``data_gen.schema.scene.validate_scene``, a few µs); a ``Scene``
was validated when it was built.
"""

from __future__ import annotations

from typing import NamedTuple

from data_gen.narration.csn import render_csn
from data_gen.narration.facts import extract_facts
from data_gen.narration.flat import render_flat
from data_gen.narration.noise import NoiseConfig, apply_noise
from data_gen.narration.template import render_template
from data_gen.schema.scene import Scene, validate_scene
from data_gen.schema.vocab import TEXT_CONDITIONS

__all__ = ["CONDITIONS", "Narration", "render"]

CONDITIONS = TEXT_CONDITIONS  # the text conditions (data_gen.schema.vocab)


class Narration(NamedTuple):
    """One rendering: ``text == (notice + " " + instruction)`` (just the instruction without notice)."""

    condition: str
    instruction: str
    notice: str
    text: str


def render(scene: dict | Scene, condition: str = "csn", *, noise: NoiseConfig | None = None,
           seed: int | str | None = None) -> Narration:
    """Render ``scene`` as ``condition`` text.

    ``noise`` perturbs the perceived actors first (``apply_noise(scene, noise, key=seed)``);
    ``seed`` also draws the template paraphrase (default: fixed by the scene's content).
    Raises ``SceneError`` naming the field of an invalid scene, ``ValueError`` for an
    unknown condition.
    """
    if isinstance(scene, Scene):
        data = scene.data
    else:
        validate_scene(scene)
        data = scene
    if noise is not None:
        data = apply_noise(data, noise, key=0 if seed is None else seed)
    facts = extract_facts(data)
    if condition == "csn":
        notice, instruction = render_csn(facts)
    elif condition == "flat":
        notice, instruction = render_flat(facts)
    elif condition == "template":
        notice, instruction = render_template(facts, data, seed)
    else:
        raise ValueError(f"unknown narration condition {condition!r}; choose one of {', '.join(CONDITIONS)}")
    return Narration(condition, instruction, notice, f"{notice} {instruction}" if notice else instruction)
