"""One notion of conflict, shared by the narration, the expert and the scene-type labels.

Plain Python (no numpy), so the narration can use it per actor; the numpy code imports the
constants and applies the same formulas to arrays.

**Horizon.** An actor is in conflict with the intended path when it is in it now or its own
motion carries it into the path within ``CONFLICT_HORIZON_S`` = 6 s (the expert's yield
horizon, the scene labels' crossing horizon and the narration's look-ahead are this one number).

**The lane's geometry.** The road ahead of the ego is a constant-curvature arc of curvature
k [1/m] (scene ``road.curvature``, positive to the left) from the ego origin, heading 0.
``path_frame(x, y, k)`` gives a point's arc length s [m] along that centre line and its
signed lateral offset lat [m] (left +): with the circle's centre at (0, 1/k),

    s   = atan2(x·k, 1 − y·k) / k,        lat = 1/k − sign(k)·hypot(x, y − 1/k)

and s = x, lat = y on a straight road (k = 0), so zones and conflict boxes measured in (s, lat)
follow the curve: a car parked in the ego lane 30 m into a 100 m-radius left curve sits at
(x, y) ≈ (29.6, 4.5) but at lat ≈ 0, ahead in the lane. ``path_velocity`` turns an actor's
velocity into (along, lateral) components at its arc length: an oncoming car that follows the
curve has lateral speed 0, so it is not a crosser.

**Left turns.** Before a junction, a left turn yields at the junction entry to oncoming
vehicles and cyclists that reach the far side of the junction box within ``ONCOMING_GAP_S``:

    oncoming:  a vehicle or cyclist moving (speed >= STATIONARY_SPEED_MS) against the lane,
               v_along < ONCOMING_COS · speed (cos of its heading relative to the lane < −0.7)
    yield to:  x > j − ONCOMING_PASSED_M   and   (x − (j + JUNCTION_BOX_M)) / speed < ONCOMING_GAP_S

with j = distance to the junction entry [m] (``oncoming_yield``).

**Weather.** Wet road, fog and night each lower the speed the expert drives by a factor of
the speed limit (``WEATHER_SPEED_FACTOR``); several conditions take the smallest factor.
The narration states the resulting speed only where the ego is above it.
"""

from __future__ import annotations

import math

__all__ = [
    "CONFLICT_HORIZON_S",
    "STATIONARY_SPEED_MS",
    "ONCOMING_GAP_S",
    "ONCOMING_COS",
    "ONCOMING_PASSED_M",
    "JUNCTION_BOX_M",
    "WET_PCT",
    "FOG_PCT",
    "NIGHT_SUN_DEG",
    "WEATHER_SPEED_FACTOR",
    "weather_conditions",
    "weather_speed_factor",
    "path_frame",
    "path_velocity",
    "oncoming_yield",
]

CONFLICT_HORIZON_S = 6.0  # [s] look-ahead of every conflict test (narration, expert yield, scene labels)
STATIONARY_SPEED_MS = 0.5  # [m/s] below this an actor counts as stopped
ONCOMING_GAP_S = 5.0  # [s] gap in oncoming traffic a left turn accepts (= expert.ONCOMING_GAP)
ONCOMING_COS = -0.7  # cos(actor heading − lane heading) below this is oncoming traffic
ONCOMING_PASSED_M = 2.0  # [m] an oncoming actor this far before the junction entry has passed it
JUNCTION_BOX_M = 14.0  # [m] length of the junction box (= road.JUNCTION_BOX)

# weather conditions: thresholds on the scene's CARLA-style weather percentages
WET_PCT = 30.0  # [%] wetness or precipitation from which the road counts as wet
FOG_PCT = 30.0  # [%] fog density from which fog is reported
NIGHT_SUN_DEG = 0.0  # [deg] sun altitude below this is night
WEATHER_SPEED_FACTOR: dict[str, float] = {  # [× speed limit] speed the expert drives in each condition
    "wet": 0.8,
    "fog": 0.7,
    "night": 0.8,
}

_inf = math.inf


def weather_conditions(weather: dict) -> tuple[str, ...]:
    """Conditions ("wet", "fog", "night", in that order) of a scene's ``weather`` dict."""
    out = []
    if weather["wetness"] >= WET_PCT or weather["precipitation"] >= WET_PCT:
        out.append("wet")
    if weather["fog_density"] >= FOG_PCT:
        out.append("fog")
    if weather["sun_altitude_deg"] < NIGHT_SUN_DEG:
        out.append("night")
    return tuple(out)


def weather_speed_factor(conditions) -> float:
    """Smallest ``WEATHER_SPEED_FACTOR`` of ``conditions`` [× limit]; 1.0 for none.

    e.g. ("wet", "night") -> min(0.8, 0.8) = 0.8; ("wet", "fog") -> 0.7.
    """
    f = 1.0
    for c in conditions:
        f = min(f, WEATHER_SPEED_FACTOR[c])
    return f


def path_frame(x: float, y: float, k: float) -> tuple[float, float]:
    """(s, lat) [m] of the point (x, y) [m] on the arc of curvature ``k`` [1/m] (module doc).

    e.g. k = 0.01, (x, y) = (50·sin 0.5, 100·(1 − cos 0.5)) = (47.94, 12.24) -> (50.0, 0.0).
    """
    if k == 0.0:
        return x, y
    r = 1.0 / k
    return math.atan2(x * k, 1.0 - y * k) * r, r - math.copysign(math.hypot(x, y - r), k)


def path_velocity(vx: float, vy: float, s: float, k: float) -> tuple[float, float]:
    """(along, lateral) [m/s] of the velocity (vx, vy) at arc length ``s``: rotated by −k·s."""
    if k == 0.0:
        return vx, vy
    c, sn = math.cos(k * s), math.sin(k * s)
    return vx * c + vy * sn, -vx * sn + vy * c


def oncoming_yield(kind: str, s: float, v_along: float, v_lat: float, junction_m: float | None,
                   in_junction: bool) -> bool:
    """True when a left turn before the junction yields to this actor (module doc, "Left turns").

    ``s`` [m] is the actor's arc length, ``v_along`` / ``v_lat`` [m/s] its velocity in the lane
    frame. e.g. junction in 15 m, car at s = 40 m doing 8 m/s towards the ego:
    (40 − 29) / 8 = 1.4 s < 5 s -> yield; at s = 80 m: 6.4 s -> no.
    """
    if in_junction or junction_m is None or (kind != "vehicle" and kind != "bicycle"):
        return False
    speed = math.hypot(v_along, v_lat)
    if speed < STATIONARY_SPEED_MS or v_along >= ONCOMING_COS * speed:
        return False
    return s > junction_m - ONCOMING_PASSED_M and (s - junction_m - JUNCTION_BOX_M) / speed < ONCOMING_GAP_S
