"""Causal Scene Narration (DESIGN §7): ``[EGO] … [ROAD] … [SIGNAL] …`` then the causal instruction.

The instruction comes last so a prompt cut from the left keeps it. It links the intent to
the facts by conflict type, in priority order blocking > temporal > explanatory::

    <intent> BUT <blocker> [and <blocker>].           # blocking
    [<intent>,] YIELD to <actor> [and <actor>] BEFORE <manoeuvre>.   # temporal
    <action> BECAUSE <reason> [and <reason>].         # explanatory

Weather (wet road, fog, night) is a reason only while the ego is faster than the weather speed
(``data_gen.sim.conflict.WEATHER_SPEED_FACTOR`` × the limit), and the action then names that
speed: "Reduce speed to 24 km/h BECAUSE the road is wet (80 % of the limit)".

A lead in the ego corridor that the ego closes on blocks ("… is in the path"); one pulling
away only explains ("Keep the gap BECAUSE the vehicle driving in the lane, ahead at 20 m
(35 km/h) is pulling away").

The ``[ROAD]`` shape says how far the current straight or curve goes on when the scene tells
(``road.curvature_change_m``): "straight for 2 m, then curve to the right, radius 7 m", "curve
to the right, radius 7 m, for 6 m more, then straight"; inside the junction a turn's intent
follows it: "Start the right turn in 2 m", "Keep turning right through the junction", "The
right turn is complete, follow the exit lane".

e.g. "Turn right at the junction in 15 m, YIELD to the cyclist crossing from the left,
ahead-right at 9 m (14 km/h, 1.8 s to conflict) BEFORE turning. Reduce speed to 24 km/h BECAUSE
the road is wet (80 % of the limit)." Every quantity is a number with its unit (m, km/h, s); no vague qualifier.
"""

from __future__ import annotations

from data_gen.narration.facts import ActorFact, Facts

__all__ = ["render_csn", "context_csn", "instruction_csn", "intent_phrase"]


def intent_phrase(f: Facts) -> str:
    """The navigation intent with its distance, e.g. "Turn left at the junction in 15 m"."""
    c = f.command
    if c == "left" or c == "right":
        if f.in_junction:
            turn = f.turn
            if turn == "complete":
                return f"The {c} turn is complete, follow the exit lane"
            if turn == "ahead":
                return f"Start the {c} turn in {f.change[0]} m"
            if turn == "turning":
                return f"Keep turning {c} through the junction"
            return f"Turn {c} through the junction"
        if f.junction is not None:
            return f"Turn {c} at the junction in {f.junction} m"
        return f"Turn {c} at the next junction"
    if c == "straight":
        if f.in_junction:
            return "Go straight through the junction"
        if f.junction is not None:
            return f"Go straight through the junction in {f.junction} m"
        return "Go straight"
    if c == "follow":
        return "Follow the lane"
    return "Change to the left lane" if c == "change_left" else "Change to the right lane"


def _manoeuvre(f: Facts) -> str:
    c = f.command
    if c == "left" or c == "right":
        return "proceeding" if f.turn == "complete" else "turning"
    if c == "straight" and f.junction is not None and not f.in_junction:
        return "entering the junction"
    if c == "change_left" or c == "change_right":
        return "changing lanes"
    return "proceeding"


def actor_phrase(a: ActorFact) -> str:
    """"the stopped vehicle ahead at 12 m" / "the cyclist crossing from the left, ahead-right at 9 m
    (14 km/h, 1.8 s to conflict)"."""
    if not a.moving:
        return f"the {a.motion} {a.noun} {a.zone} at {a.dist} m" if a.motion else f"the {a.noun} {a.zone} at {a.dist} m"
    if a.ttc is None:
        return f"the {a.noun} {a.motion}, {a.zone} at {a.dist} m ({a.speed} km/h)"
    return f"the {a.noun} {a.motion}, {a.zone} at {a.dist} m ({a.speed} km/h, {a.ttc} s to conflict)"


def _blocker(item: tuple) -> str:
    tag = item[0]
    if tag == "actor":
        return actor_phrase(item[1]) + (" is in the path" if item[1].moving else " blocks the path")
    if tag == "red":
        return f"the red light at {item[1]} m requires a stop"
    if tag == "stop_sign":
        return f"the stop sign at {item[1]} m requires a full stop"
    return f"the {item[1]} lane is closed"  # lane_closed


_ACTION = {"yellow": "Prepare to stop", "curve": "Reduce speed", "lead": "Keep the gap", "actor": "Keep the lateral gap"}
_CONDITION = {"wet": "the road is wet", "fog": "fog limits visibility", "night": "it is night"}


def _reason(item: tuple, speed_stated: bool = False) -> str:
    tag = item[0]
    if tag == "actor":
        return actor_phrase(item[1]) + " is beside the path"
    if tag == "lead":
        return actor_phrase(item[1]) + (" is pulling away" if item[2] else " holds its distance")
    if tag == "weather":  # ("weather", target km/h, pct of the limit, conditions)
        speed = "" if speed_stated else f": {item[1]} km/h"
        return f"{_join([_CONDITION[c] for c in item[3]])} ({item[2]} % of the limit{speed})"
    if tag == "yellow":
        return f"the light at {item[1]} m is yellow for {item[2]} s"
    if tag == "over_limit":
        return f"the speed {item[1]} km/h is above the limit {item[2]} km/h"
    more = "" if item[3] is None else f" for {item[3]} m more"
    return f"the road curves {item[1]} with radius {item[2]} m{more}"  # curve


def _join(parts: list[str]) -> str:
    if len(parts) == 1:
        return parts[0]
    return ", ".join(parts[:-1]) + " and " + parts[-1]


def _shape(curve: tuple | None) -> str:
    return "straight" if curve is None else f"curve to the {curve[0]}, radius {curve[1]} m"


def context_csn(f: Facts) -> str:
    """The ``[EGO] [ROAD] [SIGNAL]`` parts."""
    if f.in_junction:
        junction = "in the junction"
    elif f.junction is not None:
        junction = f"junction in {f.junction} m"
    else:
        junction = "no junction ahead"
    lanes = (f"left lane {'open' if f.left_open else 'closed'}, "
             f"right lane {'open' if f.right_open else 'closed'}")
    shape = _shape(f.curve)
    if f.change is not None:
        dist, after = f.change
        shape = (f"straight for {dist} m" if f.curve is None else f"{shape}, for {dist} m more") + f", then {_shape(after)}"
    weather = []
    if f.wet:
        weather.append("wet road")
    if f.fog:
        weather.append("fog")
    if f.night:
        weather.append("night")
    sky = ", ".join(weather) if weather else "dry, clear"
    s = f.signal
    if s == "none":
        light = "no traffic light"
    else:
        light = f"{s} light at {f.signal_dist} m, {s} for {f.signal_elapsed} s"
    if f.stop_sign:
        light += f", stop sign at {f.signal_dist} m"
    return (f"[EGO] speed {f.speed} km/h, limit {f.limit} km/h. [ROAD] {junction}, {lanes}, {shape}, {sky}. "
            f"[SIGNAL] {light}.")


def instruction_csn(f: Facts) -> str:
    """The causal instruction (blocking > temporal > explanatory)."""
    intent = intent_phrase(f)
    out = []
    if f.blocking:
        out.append(f"{intent} BUT {_join([_blocker(b) for b in f.blocking])}.")
    if f.temporal:
        yields = _join([actor_phrase(t[1]) for t in f.temporal])
        lead = f"{intent}, YIELD" if not f.blocking else "YIELD"
        out.append(f"{lead} to {yields} BEFORE {_manoeuvre(f)}.")
    if not out:
        out.append(f"{intent}.")
    if f.explanatory:
        first = f.explanatory[0]
        tag = first[0]
        stated = False  # the action names the weather speed, so its reason need not repeat it
        if f.weather is not None and (tag == "over_limit" or tag == "curve" or tag == "weather"):
            action = f"Reduce speed to {f.weather[1]} km/h"  # the weather speed is below the limit
            stated = True
        elif tag == "over_limit":
            action = f"Reduce speed to {first[2]} km/h"
        else:
            action = _ACTION[tag]
        out.append(f"{action} BECAUSE {_join([_reason(e, stated) for e in f.explanatory])}.")
    return " ".join(out)


def render_csn(f: Facts) -> tuple[str, str]:
    """(notice, instruction): the context parts and the causal instruction."""
    return context_csn(f), instruction_csn(f)
