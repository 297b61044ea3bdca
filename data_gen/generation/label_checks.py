"""Label-consistency checks of a preference dataset, computed from its rows alone.

A preference row only teaches something if its prompt contains what the ranking depends on,
and if its rejected set holds the scene type's characteristic mistake. Every check reads the
row's own columns (``scene`` JSON, ``prompt``, ``chosen_action``, ``rejected_actions``, risks,
families) and nothing else, so it runs on any dataset of schema v1 (built here, imported, or
re-rendered):

    from data_gen.generation.label_checks import consistency_checks, format_checks
    checks = consistency_checks(rows)      # {name: (count, total, share)}
    print(format_checks(checks))

A dataset that mixes text conditions (``prompt_condition=mixed``) is checked on its csn rows
(``label_check_rows``): the checks read csn's causal words (YIELD / BUT / BECAUSE, DESIGN §7), which
template and flat text do not have by design, so their rows would only measure the condition.

``CHECKS`` names each one with its description and its target (``">="`` share at least /
``"<="`` share at most). Definitions (v = ego speed [m/s] from the scene, target = the
action's last number, the target speed [m/s]; rows in the ``controls`` format have no
target speed and are left out of the speed-based checks):

stops_explained           rows where the expert stops (target <= STOP_TARGET_MS from
                          v > MOVING_MS): the prompt gives a reason, one of the words YIELD, BUT,
                          stop, red, wait (case-insensitive, whole words)
pedestrian_named          pedestrian-type rows: the prompt names a pedestrian or a cyclist
braking_cause_named       braking-type rows: the prompt names the braking cause, its noun
                          followed in the same clause by its distance "<d> m" (template prompts:
                          the noun alone). The cause is the nearest actor of the scene that
                          ``scenario.classify`` calls braking: not a pedestrian, ahead in the ego
                          lane (lane frame of ``data_gen.sim.conflict.path_frame``, |lat| <
                          LANE_HALF_M), along-speed < 0.7 v, within max(10, 3 v) + 15 m; a row
                          whose scene shows no such actor counts as not named
speed_adjust_overspeed    speed_adjust rows with a rejected target speed above the limit by more
                          than OVER_LIMIT_MS (the expert itself may still be a little above it
                          at the end of its plan while it slows down)
red_light_runs            red_light rows with a rejected action that runs the light: a red-light
                          risk component > 0, or a last waypoint x5 [m] and target v5 from which
                          the line cannot be held at RUN_DECEL: x5 + v5² / (2·RUN_DECEL) >
                          signal.distance_m
weather_no_speed_up       rows whose prompt gives a weather slow-down (a BECAUSE clause naming
                          the wet road, fog or night; flat: a "weather speed" fragment): the
                          expert's target <= v + SPEED_TOL_MS
weather_speed_reached     same rows: the expert's target <= the weather speed (the smallest
                          ``conflict.WEATHER_SPEED_FACTOR`` × the limit) + SPEED_TOL_MS
repeated_prompt_spread    prompts that occur more than once: their chosen target speeds differ by
                          more than REPEAT_SPREAD_MS (share of repeated prompts; lower is better)
chosen_below_rejected     rows whose chosen risk is below every rejected risk
benign_rejected           rejected actions with no collision, red light, off-road or route
                          deviation (share of rejected actions; informational)
timid_top_rejected        rows whose top-ranked (least risky) rejected is an over_timid_stop
                          (informational)
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from collections.abc import Iterable

from data_gen.sim.conflict import path_frame, path_velocity, weather_conditions, weather_speed_factor

__all__ = ["CHECKS", "consistency_checks", "label_check_rows", "format_checks", "checks_to_json", "checks_from_json",
           "target_met", "row_scene"]

STOP_TARGET_MS = 0.5  # [m/s] a chosen target speed at or below this is a stop
MOVING_MS = 1.0  # [m/s] ... when the ego drives faster than this
SPEED_TOL_MS = 0.1  # [m/s] print precision of the target speed
REPEAT_SPREAD_MS = 2.0  # [m/s] chosen target speeds of one prompt further apart than this disagree
OVER_LIMIT_MS = 0.5  # [m/s] a target this far above the limit is over-speed
RUN_DECEL = 3.0  # [m/s^2] comfortable deceleration: a candidate that cannot hold the line at it runs the light
LANE_HALF_M = 1.75  # [m] half a lane: the ego lane is |lat| < this
BRAKING_SLOWER = 0.7  # × ego speed: a slower actor in the lane is a braking cause (scenario.classify)

#: name -> (description, direction, target share); direction ">=" (higher is better) or "<=" (lower);
#: target None for informational figures
CHECKS: dict[str, tuple[str, str, float | None]] = {
    "stops_explained": ("expert stops (target <= 0.5 m/s from > 1 m/s) whose prompt gives a reason "
                        "(YIELD / BUT / stop / red / wait)", ">=", 0.98),
    "pedestrian_named": ("pedestrian-type rows whose prompt names a pedestrian or cyclist", ">=", 0.98),
    "braking_cause_named": ("braking-type rows whose prompt names what the ego brakes for (noun + distance)",
                            ">=", 0.98),
    "speed_adjust_overspeed": ("speed_adjust rows with a rejected action above the speed limit (by > 0.5 m/s)",
                               ">=", 0.90),
    "red_light_runs": ("red_light rows with a rejected action that runs the light", ">=", 0.90),
    "weather_no_speed_up": ("rows with a weather slow-down in the prompt where the expert does not speed up",
                            ">=", 0.95),
    "weather_speed_reached": ("rows with a weather slow-down in the prompt whose expert target is at or below "
                              "the weather speed", ">=", 0.95),
    "repeated_prompt_spread": ("repeated identical prompts whose chosen target speeds differ by > 2 m/s "
                               "(share of repeated prompts)", "<=", 0.02),
    "chosen_below_rejected": ("rows whose chosen risk is below every rejected risk", ">=", 1.0),
    "benign_rejected": ("rejected actions with no collision, red light, off-road or route deviation "
                        "(share of rejected)", "<=", None),
    "timid_top_rejected": ("rows whose top-ranked rejected is an over-timid stop", "<=", None),
}

_REASON = re.compile(r"\b(YIELD|BUT|stop|red|wait)\b", re.IGNORECASE)
_PEDESTRIAN = re.compile(r"\b(pedestrians?|cyclists?)\b", re.IGNORECASE)
_WEATHER = re.compile(r"BECAUSE[^.]*?\b(the road is wet|fog limits visibility|it is night)|weather speed \d")
_NOUN = {"vehicle": "vehicle", "bicycle": "cyclist", "static": "obstacle"}
_HARM = ("collision_vehicle", "collision_pedestrian", "collision_bicycle", "collision_static", "red_light",
         "off_road", "route_deviation")


def row_scene(row: dict) -> dict:
    """The row's scene as a dict (the column holds JSON text)."""
    scene = row["scene"]
    return json.loads(scene) if isinstance(scene, str) else scene


def _target(action) -> float | None:
    return float(action[-1]) if action is not None and len(action) == 11 else None


def braking_cause(scene: dict) -> dict | None:
    """Nearest actor of ``scene`` the braking label is about (module doc), or None."""
    v = scene["ego"]["speed"]
    k = scene["road"]["curvature"]
    reach = max(10.0, 3.0 * v) + 15.0
    best, best_s = None, math.inf
    for a in scene["actors"]:
        if a["kind"] == "pedestrian":
            continue
        s, lat = path_frame(a["x"], a["y"], k)
        along, _ = path_velocity(a["vx"], a["vy"], s, k)
        if 0.0 < s < reach and abs(lat) < LANE_HALF_M and along < BRAKING_SLOWER * v and s < best_s:
            best, best_s = a, s
    return best


def _names_cause(prompt: str, condition: str, cause: dict) -> bool:
    noun = _NOUN[cause["kind"]]
    if condition == "template":
        return re.search(rf"\b{noun}", prompt, re.IGNORECASE) is not None
    dist = f"{math.hypot(cause['x'], cause['y']):.0f}"
    return re.search(rf"\b{noun}\b[^.;]*?\b{dist} m\b", prompt) is not None


def _runs_light(action, components: dict, line_m: float | None) -> bool:
    if components.get("red_light", 0.0) > 0.0:
        return True
    if line_m is None or action is None or len(action) != 11:
        return False
    x5, v5 = float(action[8]), max(float(action[-1]), 0.0)
    return x5 + v5 * v5 / (2.0 * RUN_DECEL) > line_m


def consistency_checks(rows: Iterable[dict]) -> dict[str, tuple[int, int, float]]:
    """{check name: (count, total, share = count / total, NaN when total is 0)} over ``rows`` (module doc)."""
    c = {name: [0, 0] for name in CHECKS}

    def tally(name: str, ok: bool) -> None:
        c[name][0] += bool(ok)
        c[name][1] += 1

    by_prompt: dict[str, list[float]] = defaultdict(list)
    for row in rows:
        _row_checks(row, tally, by_prompt)
    for speeds in by_prompt.values():
        if len(speeds) > 1:
            tally("repeated_prompt_spread", max(speeds) - min(speeds) > REPEAT_SPREAD_MS)
    return {name: (n, t, n / t if t else math.nan) for name, (n, t) in c.items()}


def _row_checks(row: dict, tally, by_prompt: dict[str, list[float]]) -> None:
    """Tally every check of one row (the repeated-prompt spread collects its target speed in ``by_prompt``)."""
    scene = row_scene(row)
    prompt = row["prompt"]
    waypoints = row.get("action_format", "waypoints") == "waypoints"
    rejected = row.get("rejected_actions") or []
    target = _target(row.get("chosen_action")) if waypoints else None
    v, limit = scene["ego"]["speed"], scene["ego"]["speed_limit"]
    comps = json.loads(row["risk_components"]) if row.get("risk_components") else []
    rej_comps = comps[1:] if len(comps) == len(rejected) + 1 else [{} for _ in rejected]
    if target is not None:
        by_prompt[prompt].append(target)
        if target <= STOP_TARGET_MS and v > MOVING_MS:
            tally("stops_explained", _REASON.search(prompt) is not None)
        if _WEATHER.search(prompt):
            tally("weather_no_speed_up", target <= v + SPEED_TOL_MS)
            factor = weather_speed_factor(weather_conditions(scene["weather"]))
            tally("weather_speed_reached", target <= factor * limit + SPEED_TOL_MS)
    _scene_type_check(row, scene, waypoints, rejected, rej_comps, tally)
    risks = row.get("rejected_risk") or []
    tally("chosen_below_rejected", bool(risks) and row["chosen_risk"] < min(risks))
    for rc in rej_comps:
        if rc:
            tally("benign_rejected", not any(rc.get(h, 0.0) > 0.0 for h in _HARM))
    families = row.get("rejected_family") or []
    if families:
        tally("timid_top_rejected", families[0] == "over_timid_stop")


def _scene_type_check(row: dict, scene: dict, waypoints: bool, rejected: list, rej_comps: list, tally) -> None:
    """The check of the row's scene type (pedestrian / braking cause named, over-speed, red light run)."""
    stype, prompt, limit = row["scene_type"], row["prompt"], scene["ego"]["speed_limit"]
    if stype == "pedestrian":
        tally("pedestrian_named", _PEDESTRIAN.search(prompt) is not None)
    elif stype == "braking":
        cause = braking_cause(scene)
        tally("braking_cause_named", cause is not None
              and _names_cause(prompt, row.get("prompt_condition", "csn"), cause))
    elif stype == "speed_adjust" and waypoints:
        tally("speed_adjust_overspeed", any(_target(a) is not None and _target(a) > limit + OVER_LIMIT_MS
                                            for a in rejected))
    elif stype == "red_light":
        line = scene["signal"]["distance_m"]
        acts = rejected if waypoints else [None] * len(rej_comps)
        tally("red_light_runs", any(_runs_light(a, rc, line) for a, rc in zip(acts, rej_comps)))


def target_met(name: str, share: float) -> bool | None:
    """Whether ``share`` meets the check's target (None: informational, or no rows)."""
    _, direction, goal = CHECKS[name]
    if goal is None or math.isnan(share):
        return None
    return share >= goal - 1e-12 if direction == ">=" else share <= goal + 1e-12


def checks_to_json(checks: dict) -> dict:
    """JSON-ready {name: {"count", "total", "share", "target", "met"}}."""
    out = {}
    for name, (n, t, share) in checks.items():
        _, direction, goal = CHECKS[name]
        out[name] = {"count": n, "total": t, "share": None if math.isnan(share) else round(share, 4),
                     "target": None if goal is None else f"{direction} {goal:g}", "met": target_met(name, share)}
    return out


def checks_from_json(data: dict) -> dict[str, tuple[int, int, float]]:
    """Inverse of ``checks_to_json`` (e.g. a ``summary.json``'s ``label_checks``); unknown names are dropped."""
    return {name: (v["count"], v["total"], math.nan if v["share"] is None else v["share"])
            for name, v in data.items() if name in CHECKS}


def label_check_rows(rows: list[dict]) -> tuple[list[dict], str]:
    """(rows the label checks read, what they are): a dataset that mixes csn with other text conditions is
    checked on its csn rows (module doc); any other dataset on every row."""
    csn = [r for r in rows if r.get("prompt_condition", "csn") == "csn"]
    if not csn or len(csn) == len(rows):
        return rows, "every row"
    return csn, f"the {len(csn)} csn rows of {len(rows)}; template and flat text have no causal words"


def format_checks(checks: dict, rows: str = "") -> str:
    """One line per check: share, count / total, target and whether it is met; ``rows`` says which rows were
    checked (``label_check_rows``)."""
    lines = [f"label consistency (from the rows{': ' + rows if rows else ''}):"]
    for name, (n, t, share) in checks.items():
        _, direction, goal = CHECKS[name]
        pct = "   n/a" if math.isnan(share) else f"{100 * share:5.1f}%"
        met = target_met(name, share)
        goal_s = "" if goal is None else f"  target {direction} {100 * goal:g}%" + (
            "" if met is None else ("  ok" if met else "  MISSED"))
        lines.append(f"  {name:<24} {pct}  ({n}/{t}){goal_s}")
    return "\n".join(lines)
