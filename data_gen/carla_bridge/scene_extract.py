"""A CARLA world snapshot -> the scene JSON of DESIGN §6 (so narration can render it).

    from data_gen.carla_bridge import extract_scene
    scene = extract_scene(world, ego_vehicle, command="left")     # a dict, schema 1
    from data_gen.narration import render
    print(render(scene, "csn").text)

What is read, and how (CARLA 0.9.10+ Python API; see ``frames`` for the axes):

* ego: ``speed`` = |v| projected on the heading [m/s] (never negative: reversing reads 0),
  ``yaw_rate`` = −radians(``get_angular_velocity().z``) [rad/s, left +],
  ``speed_limit`` = ``get_speed_limit()`` [km/h] / 3.6 [m/s] (a missing or 0 limit falls
  back to ``ExtractConfig.default_speed_limit``).
* road, from ``Map.get_waypoint(ego location)`` (a driving lane):
  ``in_junction`` = ``waypoint.is_junction``; ``junction_ahead_m`` = distance along the
  lane (``waypoint.next(step)``, first successor) to the end of the last lane before the
  first junction waypoint, within ``junction_lookahead_m``; ``0`` inside a junction,
  ``null`` when none is found;
  ``lanes_left_open`` / ``lanes_right_open`` = the neighbour lane (``get_left_lane`` /
  ``get_right_lane``) exists, is a ``Driving`` lane of the same direction (lane ids of the
  same sign) and the lane marking permits the change (``lane_change`` is Left/Right/Both);
  ``curvature`` κ = 2 sin(Δθ/2) / chord between the lane waypoint and the one
  ``curvature_ds`` metres ahead (exact on a circular arc), Δθ = −radians(Δyaw) [1/m, left +]
  (CARLA yaw grows clockwise; ``next(d)`` steps d along the road's reference line, so the
  chord, not d, is the lane's own arc length).
* signal: the light affecting the ego (``vehicle.get_traffic_light()``): state
  red/yellow/green (Off/Unknown -> "none"), ``get_elapsed_time()`` [s] in that state, and
  the distance to its stop line: the nearest ``get_stop_waypoints()`` ahead of the ego
  (0.9.11+), else the light's trigger volume, else the junction ahead. ``stop_sign`` is true
  when a ``traffic.stop`` actor lies within ``stop_sign_range_m`` ahead in the ego's
  corridor (its distance and elapsed 0 are used when no light applies).
* weather: ``world.get_weather()``: precipitation, fog_density, wetness [0..100],
  ``sun_altitude_angle`` [deg] (clipped to [−90, 90]).
* actors: every ``vehicle.*`` (the bicycle blueprints -> "bicycle"), ``walker.pedestrian.*``
  (-> "pedestrian") and ``static.*`` (-> "static") actor other than the ego inside the
  perception box of ``data_gen.schema.scene`` (50 m forward, 15 m lateral, 15 m behind), with its
  own velocity rotated into the ego axes, nearest first.

The result passes ``data_gen.schema.scene.validate_scene``. Nothing here needs a running server
beyond the objects passed in, so the extraction is tested with real ``carla.Map`` /
``carla.Transform`` / ``carla.WeatherParameters`` objects and small actor stand-ins.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from data_gen.carla_bridge.frames import vector_to_ego, world_to_ego, yaw_rate_to_ego
from data_gen.schema.scene import (
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    SCHEMA_VERSION,
    validate_scene,
)

__all__ = [
    "ExtractConfig",
    "BICYCLE_TYPE_IDS",
    "actor_kind",
    "command_from_road_option",
    "extract_scene",
    "ego_state",
    "road_state",
    "signal_state",
    "weather_state",
    "actors_in_range",
]

KMH_PER_MPS = 3.6  # [km/h per m/s]
DEFAULT_SPEED_LIMIT = 30.0 / KMH_PER_MPS  # [m/s] CARLA's town default (30 km/h)
JUNCTION_LOOKAHEAD = 50.0  # [m] how far along the lane a junction is searched
JUNCTION_STEP = 1.0  # [m] waypoint step of that search
CURVATURE_DS = 5.0  # [m] arc length over which the lane curvature is measured
STOP_SIGN_RANGE = 30.0  # [m] a stop sign this far ahead (in the corridor) counts
STOP_SIGN_HALF_WIDTH = 6.0  # [m] |y| of a stop sign actor (at the kerb) that still counts

#: CARLA blueprints of pedal bicycles (vehicle.* actors that are cyclists, not cars).
BICYCLE_TYPE_IDS = frozenset({"vehicle.bh.crossbike", "vehicle.diamondback.century", "vehicle.gazelle.omafiets"})

#: CARLA RoadOption (agents.navigation.local_planner) name -> scene command.
ROAD_OPTION_COMMANDS = {
    "LEFT": "left",
    "RIGHT": "right",
    "STRAIGHT": "straight",
    "LANEFOLLOW": "follow",
    "CHANGELANELEFT": "change_left",
    "CHANGELANERIGHT": "change_right",
    "VOID": "follow",
}
#: RoadOption integer values (also LMDrive's logged ``command``) -> scene command.
ROAD_OPTION_VALUES = {-1: "follow", 1: "left", 2: "right", 3: "straight", 4: "follow",
                      5: "change_left", 6: "change_right"}

_LIGHT_STATES = {"red": "red", "yellow": "yellow", "green": "green", "off": "none", "unknown": "none"}
#: integer values of carla.TrafficLightState (0.9.x): Red, Yellow, Green, Off, Unknown
_LIGHT_STATE_VALUES = {0: "red", 1: "yellow", 2: "green", 3: "none", 4: "none"}


@dataclass
class ExtractConfig:
    """Settings of the CARLA -> scene extraction."""

    # forward perception range [m]
    forward_range_m: float = PERCEPTION_FORWARD_M
    # lateral perception range |y| [m]
    lateral_range_m: float = PERCEPTION_LATERAL_M
    # rear perception range [m]
    rear_range_m: float = PERCEPTION_REAR_M
    # speed limit used when the vehicle reports none [m/s]
    default_speed_limit: float = DEFAULT_SPEED_LIMIT
    # how far along the lane a junction is searched [m]
    junction_lookahead_m: float = JUNCTION_LOOKAHEAD
    # step of the junction search [m]
    junction_step_m: float = JUNCTION_STEP
    # arc length of the curvature estimate [m]
    curvature_ds: float = CURVATURE_DS
    # stop sign search range ahead [m]
    stop_sign_range_m: float = STOP_SIGN_RANGE

    def check(self) -> list[str]:
        problems = []
        for name in ("forward_range_m", "lateral_range_m", "default_speed_limit", "junction_lookahead_m",
                     "junction_step_m", "curvature_ds", "stop_sign_range_m"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.rear_range_m < 0:
            problems.append(f"rear_range_m must be >= 0, got {self.rear_range_m}")
        return problems


# --------------------------------------------------------------------------- #
# small readers
# --------------------------------------------------------------------------- #
def actor_kind(type_id: str, attributes: dict | None = None) -> str | None:
    """Scene kind of a CARLA blueprint id, or None for actors a scene does not hold.

    vehicle.* -> vehicle (bicycles -> bicycle), walker.pedestrian.* -> pedestrian,
    static.* -> static; sensors, traffic lights/signs and the spectator -> None.
    """
    if type_id.startswith("vehicle."):
        if type_id in BICYCLE_TYPE_IDS or (attributes or {}).get("base_type") == "bicycle":
            return "bicycle"
        return "vehicle"
    if type_id.startswith("walker.pedestrian"):
        return "pedestrian"
    if type_id.startswith("static."):
        return "static"
    return None


def command_from_road_option(option) -> str:
    """Scene command of a CARLA ``RoadOption`` (enum, its name, its int value) or a scene command."""
    if isinstance(option, str):
        name = option.split(".")[-1]
        if name.upper() in ROAD_OPTION_COMMANDS:
            return ROAD_OPTION_COMMANDS[name.upper()]
        if name.lower() in ROAD_OPTION_COMMANDS.values():
            return name.lower()
        raise ValueError(f"unknown route command {option!r}")
    name = getattr(option, "name", None)
    if isinstance(name, str) and name.upper() in ROAD_OPTION_COMMANDS:
        return ROAD_OPTION_COMMANDS[name.upper()]
    value = getattr(option, "value", option)
    try:
        return ROAD_OPTION_VALUES[int(value)]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"unknown route command {option!r}") from None


def light_state_name(state) -> str:
    """'red' | 'yellow' | 'green' | 'none' of a carla.TrafficLightState, its name or int value."""
    if isinstance(state, str):
        key = state.split(".")[-1].lower()
    else:
        key = getattr(state, "name", None)
        if isinstance(key, str):
            key = key.lower()
        else:
            return _LIGHT_STATE_VALUES.get(int(state), "none")
    return _LIGHT_STATES.get(key, "none")


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _finite(x: float, default: float = 0.0) -> float:
    x = float(x)
    return x if math.isfinite(x) else default


# --------------------------------------------------------------------------- #
# scene parts
# --------------------------------------------------------------------------- #
def ego_state(vehicle, config: ExtractConfig | None = None) -> dict:
    """``{"speed", "yaw_rate", "speed_limit"}`` of the ego vehicle (m/s, rad/s, m/s)."""
    cfg = config or ExtractConfig()
    tf = vehicle.get_transform()
    v = vehicle.get_velocity()
    fwd, _ = vector_to_ego(tf.rotation.yaw, v.x, v.y)
    speed = max(0.0, _finite(fwd))
    omega = getattr(vehicle, "get_angular_velocity", None)
    yaw_rate = yaw_rate_to_ego(_finite(omega().z)) if omega is not None else 0.0
    limit_kmh = _finite(vehicle.get_speed_limit()) if hasattr(vehicle, "get_speed_limit") else 0.0
    limit = limit_kmh / KMH_PER_MPS if limit_kmh > 0 else cfg.default_speed_limit
    return {"speed": round(speed, 3), "yaw_rate": round(yaw_rate, 4), "speed_limit": round(limit, 3)}


def _lane_open(wp, neighbour, allowed: tuple[str, ...]) -> bool:
    if neighbour is None:
        return False
    if "driving" not in str(neighbour.lane_type).lower():
        return False
    if neighbour.lane_id * wp.lane_id <= 0:  # opposite direction (or the centre line)
        return False
    change = str(wp.lane_change).split(".")[-1]
    return change in allowed


def road_state(carla_map, vehicle, config: ExtractConfig | None = None) -> dict:
    """Junction, lanes and curvature from ``carla_map.get_waypoint(ego location)``."""
    cfg = config or ExtractConfig()
    loc = vehicle.get_transform().location
    wp = carla_map.get_waypoint(loc, project_to_road=True)
    if wp is None:
        raise ValueError(f"no road waypoint near the ego at ({loc.x:.1f}, {loc.y:.1f})")
    in_junction = bool(wp.is_junction)
    junction_ahead = 0.0 if in_junction else None
    if not in_junction:
        travelled, cur = 0.0, wp
        while travelled < cfg.junction_lookahead_m:
            nxt = cur.next(cfg.junction_step_m)
            if not nxt:
                break
            if nxt[0].is_junction:
                # the junction starts where the current lane ends (``next_until_lane_end``, 0.9.8+)
                until_end = getattr(cur, "next_until_lane_end", None)
                try:
                    ends = until_end(cfg.junction_step_m) if until_end is not None else [nxt[0]]
                except RuntimeError:  # CARLA raises "distance > 0.0" at the very end of the lane
                    ends = [cur]
                last = ends[-1] if ends else cur
                travelled += last.transform.location.distance(cur.transform.location)
                if travelled <= cfg.junction_lookahead_m:
                    junction_ahead = round(travelled, 2)
                break
            step = nxt[0].transform.location.distance(cur.transform.location)
            cur = nxt[0]
            travelled += step if step > 0 else cfg.junction_step_m
    curvature = 0.0
    ahead = wp.next(cfg.curvature_ds)
    if ahead:
        # the successor the lane bends least into: a straight-ahead estimate at forks
        nxt = min(ahead, key=lambda a: abs(_wrap_deg(a.transform.rotation.yaw - wp.transform.rotation.yaw)))
        dtheta = -math.radians(_wrap_deg(nxt.transform.rotation.yaw - wp.transform.rotation.yaw))
        chord = nxt.transform.location.distance(wp.transform.location)
        if chord > 1e-3:
            curvature = 2.0 * math.sin(dtheta / 2.0) / chord  # exact for a circular arc
    return {
        "junction_ahead_m": junction_ahead,
        "in_junction": in_junction,
        "lanes_left_open": _lane_open(wp, wp.get_left_lane(), ("Left", "Both")),
        "lanes_right_open": _lane_open(wp, wp.get_right_lane(), ("Right", "Both")),
        "curvature": round(curvature, 5),
    }


def _stop_line_distance(light, ego_tf) -> float | None:
    """Forward distance [m] from the ego to the affecting light's stop line (None if unknown)."""
    ex, ey, yaw = ego_tf.location.x, ego_tf.location.y, ego_tf.rotation.yaw
    best = None
    get_stops = getattr(light, "get_stop_waypoints", None)
    if get_stops is not None:
        for swp in get_stops():
            sl = swp.transform.location
            x, y = world_to_ego(ex, ey, yaw, sl.x, sl.y)
            if x >= -1.0 and abs(y) <= 4.0 and (best is None or x < best):
                best = max(0.0, x)
    if best is None and hasattr(light, "trigger_volume"):
        ltf = light.get_transform()
        tv = light.trigger_volume.location  # in the light's local frame
        psi = math.radians(ltf.rotation.yaw)
        wx = ltf.location.x + tv.x * math.cos(psi) - tv.y * math.sin(psi)
        wy = ltf.location.y + tv.x * math.sin(psi) + tv.y * math.cos(psi)
        x, _ = world_to_ego(ex, ey, yaw, wx, wy)
        best = max(0.0, x)
    return None if best is None else round(best, 2)


def signal_state(world, vehicle, road: dict | None = None, config: ExtractConfig | None = None,
                 actors: Iterable | None = None) -> dict:
    """Light state / elapsed time / stop-line distance of the light affecting the ego, and stop signs."""
    cfg = config or ExtractConfig()
    tf = vehicle.get_transform()
    junction = (road or {}).get("junction_ahead_m")
    light = vehicle.get_traffic_light() if hasattr(vehicle, "get_traffic_light") else None
    state, elapsed, distance = "none", None, None
    if light is not None:
        state = light_state_name(light.get_state())
        if state != "none":
            elapsed = round(max(0.0, _finite(light.get_elapsed_time())), 2)
            distance = _stop_line_distance(light, tf)
            if distance is None:
                distance = junction if junction is not None else 0.0
    stop_distance = None
    pool = actors if actors is not None else world.get_actors()
    for a in pool:
        if not a.type_id.startswith("traffic.stop"):
            continue
        al = a.get_transform().location
        x, y = world_to_ego(tf.location.x, tf.location.y, tf.rotation.yaw, al.x, al.y)
        if 0.0 <= x <= cfg.stop_sign_range_m and abs(y) <= STOP_SIGN_HALF_WIDTH:
            stop_distance = x if stop_distance is None else min(stop_distance, x)
    stop_sign = stop_distance is not None
    if stop_sign and state == "none":
        elapsed, distance = 0.0, round(stop_distance, 2)
    return {"state": state, "elapsed_s": elapsed, "distance_m": distance, "stop_sign": stop_sign}


def weather_state(weather) -> dict:
    """Scene weather of a ``carla.WeatherParameters`` (CARLA percentages, sun altitude [deg])."""

    def pct(name: str) -> float:
        return round(min(100.0, max(0.0, _finite(getattr(weather, name)))), 2)

    sun = min(90.0, max(-90.0, _finite(weather.sun_altitude_angle, 45.0)))
    return {"precipitation": pct("precipitation"), "fog_density": pct("fog_density"),
            "wetness": pct("wetness"), "sun_altitude_deg": round(sun, 2)}


def actors_in_range(actors: Iterable, vehicle, config: ExtractConfig | None = None) -> list[dict]:
    """Scene actor dicts of the CARLA actors inside the perception box, nearest first."""
    cfg = config or ExtractConfig()
    tf = vehicle.get_transform()
    ex, ey, yaw = tf.location.x, tf.location.y, tf.rotation.yaw
    out = []
    for a in actors:
        if a.id == vehicle.id:
            continue
        kind = actor_kind(a.type_id, getattr(a, "attributes", None))
        if kind is None:
            continue
        loc = a.get_transform().location
        x, y = world_to_ego(ex, ey, yaw, loc.x, loc.y)
        if not (-cfg.rear_range_m <= x <= cfg.forward_range_m and abs(y) <= cfg.lateral_range_m):
            continue
        vel = a.get_velocity() if kind != "static" else None
        vx, vy = vector_to_ego(yaw, vel.x, vel.y) if vel is not None else (0.0, 0.0)
        out.append({"id": int(a.id), "kind": kind, "x": round(x, 2), "y": round(y, 2),
                    "vx": round(_finite(vx), 2), "vy": round(_finite(vy), 2)})
    out.sort(key=lambda d: (math.hypot(d["x"], d["y"]), d["id"]))
    return out


def extract_scene(world, vehicle, command="follow", *, carla_map=None, config: ExtractConfig | None = None,
                  validate: bool = True) -> dict:
    """The DESIGN §6 scene dict of ``world`` around ``vehicle``.

    world    : a ``carla.World`` (or anything with ``get_actors()``, ``get_weather()`` and,
               unless ``carla_map`` is given, ``get_map()``)
    vehicle  : the ego ``carla.Vehicle``
    command  : route command: a scene command string or a CARLA ``RoadOption``
    carla_map: the ``carla.Map`` (fetch it once per route: ``get_map()`` is expensive)
    """
    cfg = config or ExtractConfig()
    carla_map = carla_map if carla_map is not None else world.get_map()
    actors = list(world.get_actors())
    road = road_state(carla_map, vehicle, cfg)
    scene = {
        "schema": SCHEMA_VERSION,
        "ego": ego_state(vehicle, cfg),
        "command": command_from_road_option(command),
        "road": road,
        "signal": signal_state(world, vehicle, road, cfg, actors=actors),
        "weather": weather_state(world.get_weather()),
        "actors": actors_in_range(actors, vehicle, cfg),
    }
    if validate:
        validate_scene(scene, "carla snapshot")
    return scene
