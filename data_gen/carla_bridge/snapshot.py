"""World snapshot (plain JSON, ``carla_client.snapshot_from_world``) -> the scene JSON of DESIGN §6.

The one CARLA -> scene conversion: ``extract_scene`` (in-process) and ``pldpo serve``
(snapshots from the Python 3.7 client) both call :func:`scene_from_snapshot`. A snapshot is
in CARLA's world frame (x, y [m], yaw [deg] clockwise, velocities [m/s]); the rules of each
scene part are in ``scene_extract``'s module docstring.

    scene = scene_from_snapshot(snapshot, command="left")
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# the sampling defaults are the client's (it reads the lane that far; the config must agree)
from data_gen.carla_bridge.carla_client import CURVATURE_DS, JUNCTION_LOOKAHEAD, JUNCTION_STEP
from data_gen.carla_bridge.frames import vector_to_ego, world_to_ego, yaw_rate_to_ego
from data_gen.schema.scene import (
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    SCHEMA_VERSION,
    validate_scene,
)

__all__ = [
    "BICYCLE_TYPE_IDS",
    "ExtractConfig",
    "actor_kind",
    "command_from_road_option",
    "light_state_name",
    "route_command",
    "scene_from_snapshot",
]

KMH_PER_MPS = 3.6  # [km/h per m/s]
DEFAULT_SPEED_LIMIT = 30.0 / KMH_PER_MPS  # [m/s] CARLA's town default (30 km/h)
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

LIGHT_STATES = {"red": "red", "yellow": "yellow", "green": "green", "off": "none", "unknown": "none"}
#: integer values of carla.TrafficLightState (0.9.x): Red, Yellow, Green, Off, Unknown
LIGHT_STATE_VALUES = {0: "red", 1: "yellow", 2: "green", 3: "none", 4: "none"}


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

    def sampling(self) -> dict:
        """How the snapshot must be read for this config (``carla_client.SAMPLING`` keys)."""
        box = math.hypot(max(self.forward_range_m, self.rear_range_m), self.lateral_range_m)
        return {"junction_lookahead_m": self.junction_lookahead_m, "junction_step_m": self.junction_step_m,
                "curvature_ds": self.curvature_ds,
                "actor_radius_m": math.ceil(max(box, math.hypot(self.stop_sign_range_m, STOP_SIGN_HALF_WIDTH)))}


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
        if name.lstrip("-").isdigit() and int(name) in ROAD_OPTION_VALUES:
            return ROAD_OPTION_VALUES[int(name)]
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
        if key.isdigit():
            return LIGHT_STATE_VALUES.get(int(key), "none")
    else:
        key = getattr(state, "name", None)
        if isinstance(key, str):
            key = key.lower()
        else:
            return LIGHT_STATE_VALUES.get(int(state), "none")
    return LIGHT_STATES.get(key, "none")


def route_command(points, x: float, y: float, lookahead: float) -> str:
    """First manoeuvre among route ``points`` ``[(x, y, command), ...]`` within ``lookahead`` m, else follow.

    Route length is measured from the ego at (x, y) along the points; a dense leaderboard plan
    labels only the points *inside* a junction LEFT/RIGHT, so the command is known before it.
    """
    travelled, px, py = 0.0, x, y
    for qx, qy, cmd in points:
        travelled += math.hypot(qx - px, qy - py)
        if travelled > lookahead:
            break
        if cmd != "follow":
            return cmd
        px, py = qx, qy
    return "follow"


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _finite(x, default: float = 0.0) -> float:
    if x is None:
        return default
    x = float(x)
    return x if math.isfinite(x) else default


# --------------------------------------------------------------------------- #
# scene parts
# --------------------------------------------------------------------------- #
def ego_part(ego: dict, cfg: ExtractConfig) -> dict:
    """``{"speed", "yaw_rate", "speed_limit"}`` (m/s, rad/s, m/s) of the snapshot's ego."""
    fwd, _ = vector_to_ego(ego["yaw"], ego["vx"], ego["vy"])
    speed = max(0.0, _finite(fwd))
    yaw_rate = yaw_rate_to_ego(_finite(ego.get("yaw_rate_deg_s")))
    limit_kmh = _finite(ego.get("speed_limit_kmh"))
    limit = limit_kmh / KMH_PER_MPS if limit_kmh > 0 else cfg.default_speed_limit
    return {"speed": round(speed, 3), "yaw_rate": round(yaw_rate, 4), "speed_limit": round(limit, 3)}


def _lane_open(road: dict, neighbour: dict | None, allowed: tuple[str, ...]) -> bool:
    if neighbour is None or "driving" not in neighbour["lane_type"].lower():
        return False
    if neighbour["lane_id"] * road["lane_id"] <= 0:  # opposite direction (or the centre line)
        return False
    return road["lane_change"] in allowed


def junction_distance(road: dict, cfg: ExtractConfig) -> float | None:
    """Distance [m] along the sampled lane to the end of the last lane before the junction (None: none)."""
    if road["is_junction"]:
        return 0.0
    travelled, px, py = 0.0, road["x"], road["y"]
    for p in road["ahead"]:
        step = math.hypot(p["x"] - px, p["y"] - py)
        travelled += step if step > 0 else cfg.junction_step_m
        px, py = p["x"], p["y"]
    junction = road.get("junction")
    if junction is None:
        return None
    end = junction["lane_end"] or junction  # without next_until_lane_end: the junction waypoint
    travelled += math.hypot(end["x"] - px, end["y"] - py)
    return round(travelled, 2) if travelled <= cfg.junction_lookahead_m else None


def curvature(road: dict) -> float:
    """κ = 2 sin(Δθ/2) / chord to the successor the lane bends least into [1/m, left +]."""
    if not road["successors"]:
        return 0.0
    nxt = min(road["successors"], key=lambda a: abs(_wrap_deg(a["yaw"] - road["yaw"])))
    dtheta = -math.radians(_wrap_deg(nxt["yaw"] - road["yaw"]))
    chord = math.hypot(nxt["x"] - road["x"], nxt["y"] - road["y"])
    return round(2.0 * math.sin(dtheta / 2.0) / chord, 5) if chord > 1e-3 else 0.0  # exact for a circular arc


def road_part(road: dict | None, ego: dict, cfg: ExtractConfig) -> dict:
    """Junction, lanes and curvature of the snapshot's lane waypoint."""
    if road is None:
        raise ValueError(f"no road waypoint near the ego at ({ego['x']:.1f}, {ego['y']:.1f})")
    return {
        "junction_ahead_m": junction_distance(road, cfg),
        "in_junction": bool(road["is_junction"]),
        "lanes_left_open": _lane_open(road, road["left_lane"], ("Left", "Both")),
        "lanes_right_open": _lane_open(road, road["right_lane"], ("Right", "Both")),
        "curvature": curvature(road),
    }


def stop_line_distance(light: dict, ego: dict) -> float | None:
    """Forward distance [m] from the ego to the affecting light's stop line (None if unknown)."""
    ex, ey, yaw = ego["x"], ego["y"], ego["yaw"]
    best = None
    for p in light["stop_points"]:
        x, y = world_to_ego(ex, ey, yaw, p["x"], p["y"])
        if x >= -1.0 and abs(y) <= 4.0 and (best is None or x < best):
            best = max(0.0, x)
    tv = light.get("trigger")
    if best is None and tv is not None:  # the trigger volume's centre, given in the light's frame
        psi = math.radians(tv["yaw"])
        wx = tv["x"] + tv["tx"] * math.cos(psi) - tv["ty"] * math.sin(psi)
        wy = tv["y"] + tv["tx"] * math.sin(psi) + tv["ty"] * math.cos(psi)
        best = max(0.0, world_to_ego(ex, ey, yaw, wx, wy)[0])
    return None if best is None else round(best, 2)


def signal_part(snapshot: dict, road: dict, cfg: ExtractConfig) -> dict:
    """Light state / elapsed time / stop-line distance of the light affecting the ego, and stop signs."""
    ego, light = snapshot["ego"], snapshot.get("traffic_light")
    state, elapsed, distance = "none", None, None
    if light is not None:
        state = light_state_name(light["state"])
        if state != "none":
            elapsed = round(max(0.0, _finite(light["elapsed_s"])), 2)
            distance = stop_line_distance(light, ego)
            if distance is None:
                distance = road["junction_ahead_m"] if road["junction_ahead_m"] is not None else 0.0
    stop_distance = None
    for a in snapshot["actors"]:
        if not a["type_id"].startswith("traffic.stop"):
            continue
        x, y = world_to_ego(ego["x"], ego["y"], ego["yaw"], a["x"], a["y"])
        if 0.0 <= x <= cfg.stop_sign_range_m and abs(y) <= STOP_SIGN_HALF_WIDTH:
            stop_distance = x if stop_distance is None else min(stop_distance, x)
    stop_sign = stop_distance is not None
    if stop_sign and state == "none":
        elapsed, distance = 0.0, round(stop_distance, 2)
    return {"state": state, "elapsed_s": elapsed, "distance_m": distance, "stop_sign": stop_sign}


def weather_part(weather: dict) -> dict:
    """Scene weather (CARLA percentages clipped to [0, 100], sun altitude [deg] to [−90, 90])."""

    def pct(name: str) -> float:
        return round(min(100.0, max(0.0, _finite(weather[name]))), 2)

    sun = min(90.0, max(-90.0, _finite(weather["sun_altitude_angle"], 45.0)))
    return {"precipitation": pct("precipitation"), "fog_density": pct("fog_density"),
            "wetness": pct("wetness"), "sun_altitude_deg": round(sun, 2)}


def actors_part(snapshot: dict, cfg: ExtractConfig) -> list[dict]:
    """Scene actor dicts of the snapshot's actors inside the perception box, nearest first."""
    ego = snapshot["ego"]
    ex, ey, yaw = ego["x"], ego["y"], ego["yaw"]
    out = []
    for a in snapshot["actors"]:
        kind = actor_kind(a["type_id"], {"base_type": a.get("base_type")})
        if kind is None or a["id"] == ego["id"]:
            continue
        x, y = world_to_ego(ex, ey, yaw, a["x"], a["y"])
        if not (-cfg.rear_range_m <= x <= cfg.forward_range_m and abs(y) <= cfg.lateral_range_m):
            continue
        vx, vy = vector_to_ego(yaw, a["vx"], a["vy"]) if kind != "static" else (0.0, 0.0)
        out.append({"id": int(a["id"]), "kind": kind, "x": round(x, 2), "y": round(y, 2),
                    "vx": round(_finite(vx), 2), "vy": round(_finite(vy), 2)})
    out.sort(key=lambda d: (math.hypot(d["x"], d["y"]), d["id"]))
    return out


def check_sampling(snapshot: dict, cfg: ExtractConfig) -> None:
    """A snapshot read less far than ``cfg`` needs is an error naming the field (the scene would be wrong)."""
    got = snapshot.get("sampling") or {}
    for key, need in cfg.sampling().items():
        have = got.get(key)
        ok = have is not None and (have == need if key in ("junction_step_m", "curvature_ds") else have >= need)
        if not ok:
            raise ValueError(f"snapshot.sampling.{key}: the server's extract config needs {need}, got {have}")


def scene_from_snapshot(snapshot: dict, command=None, config: ExtractConfig | None = None,
                        validate: bool = True) -> dict:
    """The DESIGN §6 scene of a world snapshot; ``command`` overrides the snapshot's ``command``."""
    cfg = config or ExtractConfig()
    check_sampling(snapshot, cfg)
    command = command if command is not None else snapshot.get("command", "follow")
    road = road_part(snapshot["road"], snapshot["ego"], cfg)
    scene = {
        "schema": SCHEMA_VERSION,
        "ego": ego_part(snapshot["ego"], cfg),
        "command": command_from_road_option(command),
        "road": road,
        "signal": signal_part(snapshot, road, cfg),
        "weather": weather_part(snapshot["weather"]),
        "actors": actors_part(snapshot, cfg),
    }
    if validate:
        validate_scene(scene, "carla snapshot")
    return scene


def route_points(snapshot: dict) -> list[tuple[float, float, str]]:
    """The snapshot's route points as ``(x, y, scene command)``."""
    return [(p["x"], p["y"], command_from_road_option(p["option"])) for p in snapshot.get("route") or []]
