"""The facts a narration states, extracted once per scene and shared by every condition.

``extract_facts(scene)`` turns a validated scene dict (DESIGN §6) into a ``Facts`` record whose
numbers are already formatted (distances to whole metres, speeds to whole km/h, times to
0.1 s), so the flat and csn renderers print the very same number strings.

Relevance and conflict typing (DESIGN §7), per actor inside the perception range:

* Lane frame: on a curved road (``road.curvature`` k != 0) every actor's position and velocity
  are first taken into the lane frame of ``data_gen.sim.conflict.path_frame`` (x := arc length along
  the ego lane, y := signed offset from its centre line, velocity rotated alike), so the zones,
  conflict boxes and motions below follow the curve; on a straight road the frame is the ego
  frame. Stated distances stay Euclidean, d = sqrt(x² + y²) in the ego frame.
* The intent's conflict zones are ``CONFLICT_ZONES[command]`` (left turn: ahead-left, ahead,
  left; right turn: ahead-right, ahead, right; straight/follow: ahead; lane change: the
  target side, its ahead- zone and ahead).
* A turn's path bends at the junction, so its side zone (ahead-left / ahead-right) is only the
  *turn stretch* around the junction, not the whole perception range:

      x_min = max(ALONGSIDE_X, j - TURN_ZONE_BEFORE_M),   x_max = min(PERCEPTION_FORWARD_M, j + reach)
      reach = TURN_REACH_M[command] = turn radius + LANE_WIDTH / 2   (left 12.25 m, right 8.25 m)

  with j = road.junction_ahead_m [m] (0 inside a junction; NO_JUNCTION_ASSUMED_M = 50 m when it
  is null: no junction is reported within the perception range, and the nearest it can be is
  the range's edge). The radii are those of ``data_gen.sim.road``: beyond x_max the turn's exit lane
  has been crossed, before x_min the ego still drives its straight approach. An actor in the
  side zone outside this stretch is not in conflict with the turn (it may still be explanatory
  below). The ahead zone (the straight approach) and the alongside zone keep their full extent.
* A turn that is complete (``Facts.turn == "complete"``: in the junction, and the scene's
  ``road.curvature_change_m`` shows no curve to the turn side now or ahead) follows its exit
  lane: its conflict zone is follow's (ahead), with no turn stretch.
* An actor is *in conflict* when it is in a conflict zone now, or when its own motion
  p(t) = (x + vx·t, y + vy·t) enters one for some 0 < t <= CONFLICT_HORIZON_S = 6 s
  (``data_gen.sim.conflict``, the expert's yield horizon; segment / box clipping, so a fast crosser
  cannot jump over the path). Actors behind the ego are never linked to the intent: the
  intended path lies ahead.
* Left turn before the junction: an oncoming vehicle or cyclist the expert yields to
  (``data_gen.sim.conflict.oncoming_yield``: it reaches the far side of the junction box within
  ONCOMING_GAP_S = 5 s and has not passed the entry) is temporal wherever it is, so the text
  names the car the turn waits for ("YIELD to the vehicle oncoming, ahead-left at 38 m …").
* Conflict type of an actor in a conflict zone now: *blocking* when it is stationary (speed <
  STATIONARY_SPEED, or kind static), or when it drives along the ego corridor (zone ahead,
  |vy| < CROSSING_SPEED, vx > 0) and the ego closes on it (closing speed > CLOSING_EPS: a
  slower lead). A lead that does not close (it is faster than the ego or keeps the gap, so its
  time-to-conflict is infinite) is no conflict: it is *explanatory* ("Keep the gap BECAUSE the
  vehicle driving in the lane, ahead at 20 m (35 km/h) is pulling away", or "… holds its
  distance" when |closing| <= CLOSING_EPS); only the nearest one, MAX_LEAD, is stated. Every
  other actor in conflict (crossing, oncoming, entering) is *temporal*. A red light, a stop
  sign and a closed target lane are blocking too.
* *Explanatory* context: a yellow light, speed above the limit, a curve taken above
  COMFORT_LATERAL_ACC that lasts at least CURVE_REASON_HORIZON_S at the ego speed v
  (``road.curvature_change_m`` >= v · 4 s, or not known to end within the perception range: a
  curve that ends sooner does not slow the action, whose target speed is the plan's at 4 s), the
  weather speed (wet road, fog, night: the smallest
  ``data_gen.sim.conflict.WEATHER_SPEED_FACTOR`` × the limit, stated only when the ego is faster
  than it), a lead that does not close, and near (< 10 m) actors in a side zone that are not
  in conflict.
* Urgency ranking: blocking by distance [m]; temporal by time-to-conflict
  ttc = d / closing speed, closing = ((v_ego - vx)·x - vy·y) / d [m/s] (actors that do not
  close rank after, by distance); leads and side actors by distance. At most MAX_BLOCKING,
  MAX_TEMPORAL, MAX_LEAD and MAX_SIDE actors are kept (the most urgent).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from data_gen.schema.scene import (
    ALONGSIDE_X,
    CORRIDOR_HALF_WIDTH,
    NEAR_M,
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    zone_of,
)
from data_gen.sim.conflict import (
    CONFLICT_HORIZON_S,
    FOG_PCT,
    NIGHT_SUN_DEG,
    WET_PCT,
    oncoming_yield,
    path_frame,
    path_velocity,
    weather_conditions,
    weather_speed_factor,
)

__all__ = [
    "Facts",
    "ActorFact",
    "extract_facts",
    "CONFLICT_ZONES",
    "STATIONARY_SPEED",
    "CROSSING_SPEED",
    "CONFLICT_HORIZON_S",
    "TURN_ZONE_BEFORE_M",
    "TURN_REACH_M",
    "NO_JUNCTION_ASSUMED_M",
    "turn_stretch",
    "TTC_SHOWN_MAX_S",
    "MS_TO_KMH",
    "WET_PCT",
    "FOG_PCT",
    "NIGHT_SUN_DEG",
]

MS_TO_KMH = 3.6  # [km/h per m/s]
STATIONARY_SPEED = 0.5  # [m/s] below this an actor counts as stopped
CROSSING_SPEED = 0.5  # [m/s] |vy| at or above this is lateral (crossing) motion
CLOSING_EPS = 0.1  # [m/s] closing speeds at or below this give no time-to-conflict
TTC_SHOWN_MAX_S = 20.0  # [s] longer times-to-conflict are not stated
# CONFLICT_HORIZON_S (6 s) and the weather thresholds WET_PCT, FOG_PCT, NIGHT_SUN_DEG come from
# data_gen.sim.conflict, shared with the expert and the scene labels
CURVE_MIN_CURVATURE = 0.005  # [1/m] |curvature| from which a curve is reported (radius <= 200 m)
COMFORT_LATERAL_ACC = 2.0  # [m/s^2] v² |curvature| above this makes the curve a reason to slow ...
CURVE_REASON_HORIZON_S = 4.0  # [s] ... while it lasts this long at the ego's speed (= data_gen.sim.expert.PLAN_HORIZON:
#                               a curve that ends sooner is behind the action's target speed)
MAX_BLOCKING = 3  # most urgent blocking actors stated
MAX_TEMPORAL = 3  # most urgent temporal actors stated
MAX_LEAD = 1  # nearest explanatory lead (pulling away in the ego corridor) stated
MAX_SIDE = 2  # nearest explanatory side actors stated

# the turn stretch (module docstring); radii and lane width mirror data_gen.sim.road (a test checks
# they agree) so the narration stays free of numpy
LANE_WIDTH_M = 3.5  # [m] = data_gen.sim.road.LANE_WIDTH
LEFT_TURN_RADIUS_M = 10.5  # [m] = data_gen.sim.road.LEFT_TURN_RADIUS, centre line of a left turn
RIGHT_TURN_RADIUS_M = 6.5  # [m] = data_gen.sim.road.RIGHT_TURN_RADIUS
TURN_ZONE_BEFORE_M = 5.0  # [m] the turn stretch starts this far before the junction entry (corner, crosswalk)
TURN_REACH_M = {  # [m] the turn stretch ends this far past the junction entry: far edge of the exit lane
    "left": LEFT_TURN_RADIUS_M + LANE_WIDTH_M / 2,
    "right": RIGHT_TURN_RADIUS_M + LANE_WIDTH_M / 2,
}
NO_JUNCTION_ASSUMED_M = PERCEPTION_FORWARD_M  # [m] junction distance assumed when junction_ahead_m is null

CONFLICT_ZONES: dict[str, tuple[str, ...]] = {
    "left": ("ahead-left", "ahead", "left"),
    "right": ("ahead-right", "ahead", "right"),
    "straight": ("ahead",),
    "follow": ("ahead",),
    "change_left": ("left", "ahead-left", "ahead"),
    "change_right": ("right", "ahead-right", "ahead"),
}
_SIDE_ZONES = frozenset(("left", "right", "ahead-left", "ahead-right"))

# zone -> box (x_min, x_max, y_min, y_max) [m], clipped to the perception range
_W = CORRIDOR_HALF_WIDTH
_BOX = {
    "ahead": (ALONGSIDE_X, PERCEPTION_FORWARD_M, -_W, _W),
    "ahead-left": (ALONGSIDE_X, PERCEPTION_FORWARD_M, _W, PERCEPTION_LATERAL_M),
    "ahead-right": (ALONGSIDE_X, PERCEPTION_FORWARD_M, -PERCEPTION_LATERAL_M, -_W),
    "left": (-ALONGSIDE_X, ALONGSIDE_X, _W, PERCEPTION_LATERAL_M),
    "right": (-ALONGSIDE_X, ALONGSIDE_X, -PERCEPTION_LATERAL_M, -_W),
}
_CONFLICT = {cmd: (frozenset(zones), tuple(_BOX[z] for z in zones)) for cmd, zones in CONFLICT_ZONES.items()}
_TURN_SIDE = {"left": "ahead-left", "right": "ahead-right"}  # the side zone a turn limits to its stretch


def turn_stretch(command: str, junction_ahead_m: float | None, in_junction: bool) -> tuple[float, float]:
    """(x_min, x_max) [m] of a turn's side conflict zone (module docstring); x_min > x_max when empty.

    e.g. right turn, junction in 15 m: (max(2.5, 15 - 5), min(50, 15 + 6.5 + 1.75)) = (10, 23.25).
    """
    j = 0.0 if in_junction else NO_JUNCTION_ASSUMED_M if junction_ahead_m is None else junction_ahead_m
    return max(ALONGSIDE_X, j - TURN_ZONE_BEFORE_M), min(PERCEPTION_FORWARD_M, j + TURN_REACH_M[command])

NOUN = {"vehicle": "vehicle", "pedestrian": "pedestrian", "bicycle": "cyclist", "static": "obstacle"}
_STOPPED = {"vehicle": "stopped", "pedestrian": "standing", "bicycle": "stopped", "static": ""}

_inf = math.inf
_sqrt = math.sqrt


class ActorFact:
    """One stated actor; every number is a formatted string (m, km/h, s)."""

    __slots__ = ("id", "kind", "noun", "zone", "dist", "speed", "motion", "ttc", "moving", "urgency")

    def __init__(self, aid, kind, zone, dist, speed, motion, ttc, moving, urgency):
        self.id = aid
        self.kind = kind
        self.noun = NOUN[kind]
        self.zone = zone
        self.dist = dist  # "9"   [m]
        self.speed = speed  # "14" [km/h] or None when stationary
        self.motion = motion  # "crossing from the left", "stopped", ...
        self.ttc = ttc  # "1.8" [s] or None
        self.moving = moving
        self.urgency = urgency  # sort key (float tuple), smaller = more urgent

    def __repr__(self) -> str:
        return f"ActorFact({self.kind} {self.zone} {self.dist} m {self.motion!r} ttc={self.ttc})"


class Facts:
    """Everything a narration may state about one scene (formatted numbers, states, zones).

    ``blocking`` / ``temporal`` / ``explanatory`` hold tagged tuples in urgency order:
    ``("actor", ActorFact)``, ``("lead", ActorFact, opening)`` (explanatory only: a lead that does
    not close; ``opening`` when its gap grows by more than CLOSING_EPS),
    ``("red", dist)``, ``("stop_sign", dist)``, ``("lane_closed", side)``,
    ``("yellow", dist, elapsed)``, ``("over_limit", speed, limit)``, ``("curve", side, radius, remaining)``
    (``remaining`` [m] the curve goes on for, None when not known or beyond the perception range),
    ``("weather", target, pct, conditions)`` (the weather speed ``target`` [km/h] = ``pct`` [%] of the
    limit, stated only when the ego is faster; ``conditions`` e.g. ("wet", "night")).
    ``weather`` is that tuple or None; ``wet`` / ``fog`` / ``night`` state the conditions whatever the speed.
    ``curve`` is (side, radius) or None (straight); ``change`` is (distance, shape after it) when the
    scene says where the lane's shape changes (``road.curvature_change_m``), else None; ``turn``
    is the state of a turn command inside the junction: "turning" (on a curve to the turn side),
    "ahead" (the turn's curve starts in ``change[0]`` m), "complete" (no more curve to the turn
    side ahead: the ego follows the exit lane) or None (not in a junction turn, or the scene does
    not say what the lane ahead does).
    """

    __slots__ = (
        "command", "speed", "limit", "junction", "in_junction", "left_open", "right_open", "curve", "change", "turn",
        "wet", "fog", "night", "weather", "signal", "signal_dist", "signal_elapsed", "stop_sign",
        "blocking", "temporal", "explanatory",
    )

    def __repr__(self) -> str:
        return (f"Facts({self.command}, blocking={self.blocking}, temporal={self.temporal}, "
                f"explanatory={self.explanatory})")


def _entry_time(x: float, y: float, vx: float, vy: float, boxes) -> float:
    """First t in [0, CONFLICT_HORIZON_S] at which (x + vx t, y + vy t) lies in one of ``boxes``.

    Liang-Barsky clipping of the motion segment against each axis-aligned box; inf if none.
    """
    best = _inf
    for x0, x1, y0, y1 in boxes:
        span = _clip_axis(x, vx, x0, x1, 0.0, CONFLICT_HORIZON_S)
        if span is not None:
            span = _clip_axis(y, vy, y0, y1, *span)
            if span is not None and span[0] < best:
                best = span[0]
    return best


def _clip_axis(p: float, v: float, lo: float, hi: float, t0: float, t1: float):
    """Narrow [t0, t1] to the times at which p + v t lies in [lo, hi]; None when empty."""
    if v == 0.0:
        return (t0, t1) if lo <= p <= hi else None
    ta, tb = (lo - p) / v, (hi - p) / v
    if ta > tb:
        ta, tb = tb, ta
    t0, t1 = max(t0, ta), min(t1, tb)
    return (t0, t1) if t0 <= t1 else None


def _motion(kind: str, y: float, vx: float, vy: float, moving: bool) -> str:
    if not moving:
        return _STOPPED[kind]
    if vy <= -CROSSING_SPEED:
        return "crossing from the left" if y > -_W else "moving away to the right"
    if vy >= CROSSING_SPEED:
        return "crossing from the right" if y < _W else "moving away to the left"
    return "oncoming" if vx < 0.0 else "driving in the lane" if kind == "vehicle" else "moving ahead"


def _shape(k: float):
    """(side, radius [m] as text) of a curve of curvature ``k`` [1/m], None when it reads as straight."""
    return (("left" if k > 0 else "right"), f"{1.0 / abs(k):.0f}") if abs(k) >= CURVE_MIN_CURVATURE else None


def extract_facts(scene: dict) -> Facts:
    """Facts of a *validated* scene dict (see the module docstring for the rules)."""
    f = Facts()
    _ego_road_signal(f, scene)
    blocking, explanatory = _context_links(f, scene)
    block_actors, temporal, lead, side = _actor_links(f, scene)
    if block_actors:
        block_actors.sort(key=_urgency)
        blocking.extend((fa.urgency[0], ("actor", fa)) for fa in block_actors[:MAX_BLOCKING])
    if len(blocking) > 1:
        blocking.sort(key=_first)
    f.blocking = [item for _, item in blocking]
    if len(temporal) > 1:
        temporal.sort(key=_urgency)
    f.temporal = [("actor", fa) for fa in temporal[:MAX_TEMPORAL]]
    if len(lead) > 1:
        lead.sort(key=_first)
    explanatory.extend(item for _, item in lead[:MAX_LEAD])
    if len(side) > 1:
        side.sort(key=_urgency)
    explanatory.extend(("actor", fa) for fa in side[:MAX_SIDE])
    f.explanatory = explanatory
    return f


def _ego_road_signal(f: Facts, scene: dict) -> None:
    """The stated quantities of the ego, the road (shape, the change ahead, the turn's progress), the weather and
    the signal."""
    command = scene["command"]
    ego = scene["ego"]
    road = scene["road"]
    sig = scene["signal"]
    f.command = command
    f.speed = str(round(ego["speed"] * MS_TO_KMH))
    f.limit = str(round(ego["speed_limit"] * MS_TO_KMH))
    j = road["junction_ahead_m"]
    f.junction = None if j is None else f"{j:.0f}"
    f.in_junction = road["in_junction"]
    f.left_open = road["lanes_left_open"]
    f.right_open = road["lanes_right_open"]
    f.curve = _shape(road["curvature"])
    change_m = road.get("curvature_change_m")
    f.change = None
    if change_m is not None:
        after = _shape(road["next_curvature"])
        if after != f.curve:  # a change the text can show (a flatter curve than 200 m reads as straight)
            f.change = (f"{change_m:.0f}", after)
    f.turn = None
    if (command == "left" or command == "right") and f.in_junction:
        if f.curve is not None and f.curve[0] == command:
            f.turn = "turning"
        elif f.change is not None and f.change[1] is not None and f.change[1][0] == command:
            f.turn = "ahead"
        elif "curvature_change_m" in road:
            f.turn = "complete"  # the lane ahead holds no more of the turn
    conditions = weather_conditions(scene["weather"])
    f.wet = "wet" in conditions
    f.fog = "fog" in conditions
    f.night = "night" in conditions
    f.weather = None
    if conditions:
        factor = weather_speed_factor(conditions)
        target_kmh = round(factor * ego["speed_limit"] * MS_TO_KMH)
        if int(f.speed) > target_kmh:
            f.weather = ("weather", str(target_kmh), f"{100 * factor:.0f}", conditions)
    f.signal = sig["state"]
    f.stop_sign = sig["stop_sign"]
    sd = sig["distance_m"]
    f.signal_dist = None if sd is None else f"{sd:.0f}"
    se = sig["elapsed_s"]
    f.signal_elapsed = None if se is None else f"{se:.1f}"


def _context_links(f: Facts, scene: dict) -> tuple[list, list]:
    """(blocking as (urgency key, item), explanatory items) that are no actor: the light or stop sign, a closed
    target lane, the speed limit, a curve too fast for comfort, the weather."""
    blocking: list = []
    explanatory: list = []
    sd = scene["signal"]["distance_m"]
    if f.signal == "red":
        blocking.append((sd, ("red", f.signal_dist)))
    elif f.signal == "yellow":
        explanatory.append(("yellow", f.signal_dist, f.signal_elapsed))
    if f.stop_sign:
        blocking.append((sd, ("stop_sign", f.signal_dist)))
    if f.command == "change_left" and not f.left_open:
        blocking.append((-1.0, ("lane_closed", "left")))
    elif f.command == "change_right" and not f.right_open:
        blocking.append((-1.0, ("lane_closed", "right")))
    if int(f.speed) > int(f.limit):
        explanatory.append(("over_limit", f.speed, f.limit))
    v_ego = scene["ego"]["speed"]
    k = scene["road"]["curvature"]
    change_m = scene["road"].get("curvature_change_m")
    if f.curve is not None and v_ego * v_ego * abs(k) > COMFORT_LATERAL_ACC and (
            change_m is None or change_m >= v_ego * CURVE_REASON_HORIZON_S):
        explanatory.append(("curve", f.curve[0], f.curve[1], None if f.change is None else f.change[0]))
    if f.weather is not None:
        explanatory.append(f.weather)
    return blocking, explanatory


class _Intent(NamedTuple):
    """The intent's conflict geometry (module doc): its zones, the boxes an actor's motion may enter,
    the turn's side zone and its stretch [tx0, tx1] [m] (x_min > x_max: empty)."""

    zones: frozenset
    boxes: tuple
    turn_side: str | None
    tx0: float
    tx1: float
    left_before: bool  # a left turn before its junction: oncoming traffic it yields to is temporal
    junction_ahead_m: float | None


class _Seen(NamedTuple):
    """A perceived actor as the conflict typing sees it: lane frame x, y [m] and vx, vy [m/s], the stated
    (ego-frame) distance d and the lane-frame one dp [m], speed [m/s], closing speed [m/s] (module doc)."""

    x: float
    y: float
    vx: float
    vy: float
    d: float
    dp: float
    zone: str
    speed: float
    moving: bool
    closing: float


def _intent_of(f: Facts, scene: dict) -> _Intent:
    """The conflict geometry of the scene's intent; a completed turn follows its exit lane (follow's zone)."""
    command = f.command
    j = scene["road"]["junction_ahead_m"]
    zones, boxes = _CONFLICT["follow" if f.turn == "complete" else command]
    turn_side = None if f.turn == "complete" else _TURN_SIDE.get(command)
    tx0 = tx1 = 0.0
    if turn_side is not None:
        tx0, tx1 = turn_stretch(command, j, f.in_junction)
        side_y0, side_y1 = _BOX[turn_side][2:]
        along = _BOX[command]  # the alongside zone ("left" / "right")
        boxes = (_BOX["ahead"], (tx0, tx1, side_y0, side_y1), along) if tx0 <= tx1 else (_BOX["ahead"], along)
    return _Intent(zones, boxes, turn_side, tx0, tx1, command == "left" and not f.in_junction, j)


def _seen(a: dict, k: float, v_ego: float) -> _Seen | None:
    """Actor ``a`` in the lane frame of curvature ``k`` [1/m]; None outside the perception range or behind."""
    x = a["x"]
    y = a["y"]
    if x > PERCEPTION_FORWARD_M or x < -PERCEPTION_REAR_M or y > PERCEPTION_LATERAL_M or y < -PERCEPTION_LATERAL_M:
        return None
    d = _sqrt(x * x + y * y)  # stated distance [m]
    vx = a["vx"]
    vy = a["vy"]
    if k != 0.0:  # lane frame: zones, motion and conflict boxes follow the curve
        x, y = path_frame(x, y, k)
        vx, vy = path_velocity(vx, vy, x, k)
    zone = zone_of(x, y)
    if zone == "behind":
        return None
    speed = _sqrt(vx * vx + vy * vy)
    moving = a["kind"] != "static" and speed >= STATIONARY_SPEED
    dp = _sqrt(x * x + y * y)
    closing = ((v_ego - vx) * x - vy * y) / dp if moving and dp > 0.0 else 0.0
    return _Seen(x, y, vx, vy, d, dp, zone, speed, moving, closing)


def _conflict_type(g: _Intent, s: _Seen, kind: str) -> int | None:
    """0 blocking, 1 temporal, 2 explanatory side actor, 3 explanatory lead (module doc); None: no bearing."""
    if s.zone in g.zones and (s.zone != g.turn_side or g.tx0 <= s.x <= g.tx1):
        if not s.moving:
            return 0
        if s.zone == "ahead" and s.vx > 0.0 and -CROSSING_SPEED < s.vy < CROSSING_SPEED:
            return 0 if s.closing > CLOSING_EPS else 3  # a lead the ego closes on blocks; else explanatory
        return 1
    if s.moving and _entry_time(s.x, s.y, s.vx, s.vy, g.boxes) < _inf:
        return 1
    if g.left_before and s.moving and oncoming_yield(kind, s.x, s.vx, s.vy, g.junction_ahead_m, False):
        return 1  # oncoming traffic a left turn yields to (the expert's gap rule)
    if s.zone in _SIDE_ZONES and s.d < NEAR_M:
        return 2
    return None


def _actor_fact(a: dict, s: _Seen, ctype: int) -> ActorFact:
    """The stated fact of a typed actor; its time to conflict ttc = dp / closing [s] (stated up to
    TTC_SHOWN_MAX_S) ranks temporal actors, the distance the others."""
    ttc_s = None
    ttc = _inf
    if s.closing > CLOSING_EPS:
        ttc = s.dp / s.closing
        if ttc <= TTC_SHOWN_MAX_S:
            ttc_s = f"{ttc:.1f}"
    kind = a["kind"]
    return ActorFact(a["id"], kind, s.zone, f"{s.d:.0f}", f"{s.speed * MS_TO_KMH:.0f}" if s.moving else None,
                     _motion(kind, s.y, s.vx, s.vy, s.moving), ttc_s, s.moving,
                     (ttc, s.d) if ctype == 1 else (s.d, 0.0))


def _actor_links(f: Facts, scene: dict) -> tuple[list, list, list, list]:
    """The perceived actors that bear on the intent, by conflict type: (blocking, temporal, lead as (distance,
    item), explanatory side actors); a completed turn follows its exit lane (the conflict zone is the lane ahead)."""
    g = _intent_of(f, scene)
    v_ego = scene["ego"]["speed"]
    k = scene["road"]["curvature"]
    block_actors: list = []
    temporal: list = []
    lead: list = []
    side: list = []
    for a in scene["actors"]:
        s = _seen(a, k, v_ego)
        if s is None:
            continue
        ctype = _conflict_type(g, s, a["kind"])
        if ctype is None:
            continue
        fact = _actor_fact(a, s, ctype)
        if ctype == 3:
            lead.append((s.d, ("lead", fact, s.closing < -CLOSING_EPS)))  # opening: the gap grows
        else:
            (block_actors, temporal, side)[ctype].append(fact)
    return block_actors, temporal, lead, side


def _urgency(fa: ActorFact):
    return fa.urgency


def _first(pair):
    return pair[0]
