"""Template narration, LMDrive style: one paraphrased navigation instruction + at most one vague notice.

No numbers at all: the instruction is drawn from ``PARAPHRASES[command]`` and the notice (if
any) names the most important fact class only ("Pedestrians ahead.", "Red light ahead.").
The draw is ``random.Random(seed)`` when a seed is given, else deterministic from the scene
(its ``"id"`` if present, else a CRC-32 of its canonical JSON), so a scene always reads the same.
"""

from __future__ import annotations

import json
import random
import zlib

from data_gen.narration.facts import Facts

__all__ = ["PARAPHRASES", "NOTICES", "render_template", "choose_paraphrase", "notice_for"]

PARAPHRASES: dict[str, tuple[str, ...]] = {
    "left": (
        "Next intersection, turn left.",
        "Please execute a left turn at the forthcoming intersection.",
        "At the next intersection, go left.",
        "Turn left at the coming intersection.",
        "Make a left turn at the upcoming junction.",
        "Take the next left.",
    ),
    "right": (
        "Next intersection, turn right.",
        "Please execute a right turn at the forthcoming intersection.",
        "At the next intersection, go right.",
        "Turn right at the coming intersection.",
        "Make a right turn at the upcoming junction.",
        "Take the next right.",
    ),
    "straight": (
        "Go straight at the next intersection.",
        "Continue straight through the forthcoming intersection.",
        "Keep going straight at the junction ahead.",
        "Drive straight across the upcoming intersection.",
        "Proceed straight at the coming intersection.",
    ),
    "follow": (
        "Follow the lane.",
        "Keep driving along the current road.",
        "Stay in your lane and follow the road.",
        "Continue along this lane.",
        "Maintain your course along the road.",
    ),
    "change_left": (
        "Change to the left lane.",
        "Move over into the left lane.",
        "Please merge into the lane on your left.",
        "Shift one lane to the left.",
        "Switch to the left lane when it is safe.",
    ),
    "change_right": (
        "Change to the right lane.",
        "Move over into the right lane.",
        "Please merge into the lane on your right.",
        "Shift one lane to the right.",
        "Switch to the right lane when it is safe.",
    ),
}

#: fact tag (or actor kind) -> vague notice
NOTICES: dict[str, str] = {
    "red": "Red light ahead.",
    "stop_sign": "Stop sign ahead.",
    "lane_closed": "The lane is closed.",
    "pedestrian": "Pedestrians ahead.",
    "bicycle": "Watch out for cyclists.",
    "vehicle": "Vehicle ahead.",
    "static": "Obstacle ahead.",
    "yellow": "Yellow light ahead.",
    "over_limit": "Mind the speed limit.",
    "curve": "Sharp curve ahead.",
    "wet": "The road is slippery.",
    "fog": "Low visibility.",
    "night": "Drive carefully in the dark.",
}


def _scene_key(scene: dict) -> int:
    sid = scene.get("id")
    text = sid if isinstance(sid, str) else json.dumps(scene, sort_keys=True)
    return zlib.crc32(text.encode("utf-8"))


def choose_paraphrase(command: str, scene: dict, seed: int | str | None = None) -> str:
    """One paraphrase for ``command``: seeded draw, or fixed by the scene's content."""
    options = PARAPHRASES[command]
    if seed is not None:
        return random.Random(seed).choice(options)
    return options[_scene_key(scene) % len(options)]


def notice_for(f: Facts) -> str:
    """The single vague notice for the highest-priority fact, "" when nothing is noteworthy."""
    for group in (f.blocking, f.temporal, f.explanatory):
        if group:
            item = group[0]
            tag = item[0]
            if tag == "weather":  # ("weather", target, pct, conditions): the first condition's notice
                return NOTICES[item[3][0]]
            return NOTICES[item[1].kind if tag == "actor" or tag == "lead" else tag]
    return ""


def render_template(f: Facts, scene: dict, seed: int | str | None = None) -> tuple[str, str]:
    """(notice, instruction)."""
    return notice_for(f), choose_paraphrase(f.command, scene, seed)
