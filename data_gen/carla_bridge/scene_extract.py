"""A CARLA world -> the scene JSON of DESIGN §6 (so narration can render it).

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

How: the CARLA objects are read into a plain JSON world snapshot
(``carla_client.snapshot_from_world``, the same function the Python 3.7 client of ``pldpo
serve`` runs), and the snapshot becomes the scene in ``snapshot.scene_from_snapshot`` -- one
conversion for the in-process agent and the served one. The part functions below
(``ego_state``, ``road_state``, ...) are that path for one part.
"""

from __future__ import annotations

from collections.abc import Iterable

from data_gen.carla_bridge import carla_client
from data_gen.carla_bridge.snapshot import (
    BICYCLE_TYPE_IDS,
    ROAD_OPTION_COMMANDS,
    ROAD_OPTION_VALUES,
    ExtractConfig,
    actor_kind,
    actors_part,
    command_from_road_option,
    ego_part,
    light_state_name,
    road_part,
    scene_from_snapshot,
    signal_part,
    weather_part,
)

__all__ = [
    "ExtractConfig",
    "BICYCLE_TYPE_IDS",
    "ROAD_OPTION_COMMANDS",
    "ROAD_OPTION_VALUES",
    "actor_kind",
    "command_from_road_option",
    "extract_scene",
    "ego_state",
    "light_state_name",
    "road_state",
    "signal_state",
    "weather_state",
    "actors_in_range",
    "world_snapshot",
]


def world_snapshot(world, vehicle, command=None, *, carla_map=None, config: ExtractConfig | None = None,
                   actors: Iterable | None = None) -> dict:
    """The JSON world snapshot of ``world`` around ``vehicle``, read as far as ``config`` needs."""
    cfg = config or ExtractConfig()
    return carla_client.snapshot_from_world(world, vehicle, carla_map, command=command,
                                            sampling=cfg.sampling(), actors=actors)


def ego_state(vehicle, config: ExtractConfig | None = None) -> dict:
    """``{"speed", "yaw_rate", "speed_limit"}`` of the ego vehicle (m/s, rad/s, m/s)."""
    return ego_part(carla_client.ego_snapshot(vehicle), config or ExtractConfig())


def road_state(carla_map, vehicle, config: ExtractConfig | None = None) -> dict:
    """Junction, lanes and curvature from ``carla_map.get_waypoint(ego location)``."""
    cfg = config or ExtractConfig()
    road = carla_client.road_snapshot(carla_map, vehicle.get_transform().location, cfg.sampling())
    return road_part(road, carla_client.ego_snapshot(vehicle), cfg)


def signal_state(world, vehicle, road: dict | None = None, config: ExtractConfig | None = None,
                 actors: Iterable | None = None) -> dict:
    """Light state / elapsed time / stop-line distance of the light affecting the ego, and stop signs."""
    cfg = config or ExtractConfig()
    pool = list(actors) if actors is not None else list(world.get_actors())
    snap = {"ego": carla_client.ego_snapshot(vehicle), "traffic_light": carla_client.light_snapshot(vehicle),
            "actors": carla_client.actors_snapshot(pool, vehicle, cfg.sampling()["actor_radius_m"])}
    return signal_part(snap, road or {"junction_ahead_m": None}, cfg)


def weather_state(weather) -> dict:
    """Scene weather of a ``carla.WeatherParameters`` (CARLA percentages, sun altitude [deg])."""
    return weather_part(carla_client.weather_snapshot(weather))


def actors_in_range(actors: Iterable, vehicle, config: ExtractConfig | None = None) -> list[dict]:
    """Scene actor dicts of the CARLA actors inside the perception box, nearest first."""
    cfg = config or ExtractConfig()
    snap = {"ego": carla_client.ego_snapshot(vehicle),
            "actors": carla_client.actors_snapshot(actors, vehicle, cfg.sampling()["actor_radius_m"])}
    return actors_part(snap, cfg)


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
    snap = world_snapshot(world, vehicle, carla_map=carla_map, config=cfg)
    return scene_from_snapshot(snap, command, cfg, validate=validate)
