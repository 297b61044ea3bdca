"""Flat narration: exactly the facts csn states, as disconnected fragments, no connectives.

Same numbers, states and zones as ``csn`` (both read one ``Facts`` record), but no causal
link (no BUT / YIELD / BEFORE / BECAUSE), no ranking words, fragments separated by "; ".
The navigation command fragment comes last, as in csn. Where the scene says where the lane's
shape changes: "curve right radius 7 m; curve ends 6 m; next road straight", and inside a junction
whose turn is behind the ego "turn complete".
"""

from __future__ import annotations

from data_gen.narration.facts import ActorFact, Facts

__all__ = ["render_flat", "COMMAND_FRAGMENT"]

COMMAND_FRAGMENT = {
    "left": "command turn left",
    "right": "command turn right",
    "straight": "command go straight",
    "follow": "command follow lane",
    "change_left": "command change lane left",
    "change_right": "command change lane right",
}


def _actor(a: ActorFact) -> str:
    if not a.moving:
        return f"{a.noun} {a.motion} {a.zone} {a.dist} m" if a.motion else f"{a.noun} {a.zone} {a.dist} m"
    if a.ttc is None:
        return f"{a.noun} {a.motion} {a.zone} {a.dist} m {a.speed} km/h"
    return f"{a.noun} {a.motion} {a.zone} {a.dist} m {a.speed} km/h {a.ttc} s to conflict"


def _shape(curve: tuple | None) -> str:
    return "road straight" if curve is None else f"curve {curve[0]} radius {curve[1]} m"


def render_flat(f: Facts) -> tuple[str, str]:
    """(notice, instruction): the fact fragments and the command fragment."""
    parts = [f"speed {f.speed} km/h", f"limit {f.limit} km/h"]
    if f.speed and int(f.speed) > int(f.limit):
        parts.append("speed above limit")
    if f.in_junction:
        parts.append("in junction")
    elif f.junction is not None:
        parts.append(f"junction {f.junction} m")
    else:
        parts.append("no junction")
    parts.append("left lane open" if f.left_open else "left lane closed")
    parts.append("right lane open" if f.right_open else "right lane closed")
    parts.append(_shape(f.curve))
    if f.change is not None:
        parts.append(f"{'straight' if f.curve is None else 'curve'} ends {f.change[0]} m")
        parts.append("next " + _shape(f.change[1]))
    if f.turn == "complete":
        parts.append("turn complete")
    if f.wet:
        parts.append("road wet")
    if f.fog:
        parts.append("fog")
    if f.night:
        parts.append("night")
    if f.weather is not None:
        parts.append(f"weather speed {f.weather[1]} km/h {f.weather[2]} % of limit")
    s = f.signal
    if s == "none":
        parts.append("no traffic light")
    else:
        parts.append(f"light {s} {f.signal_dist} m")
        parts.append(f"{s} {f.signal_elapsed} s")
    if f.stop_sign:
        parts.append(f"stop sign {f.signal_dist} m")
    for group in (f.blocking, f.temporal, f.explanatory):
        for item in group:
            if item[0] == "actor" or item[0] == "lead":
                parts.append(_actor(item[1]))
    return "; ".join(parts) + ";", COMMAND_FRAGMENT[f.command] + "."
