"""Scene model of DESIGN §6: versioned JSON loader, validation, zones and perception range.

A scene is what the ego perceives at one instant, in the ego frame: x forward [m],
y left [m] (a negative y is on the RIGHT), velocities [m/s] of each actor's own
(ground) motion expressed in the ego axes::

    {"schema": 1,
     "ego": {"speed": 6.9, "yaw_rate": 0.0, "speed_limit": 8.3},
     "command": "left",
     "road": {"junction_ahead_m": 20.0, "in_junction": false,
              "lanes_left_open": false, "lanes_right_open": true, "curvature": 0.0,
              "curvature_change_m": 20.0, "next_curvature": 0.0952},    # optional pair
     "signal": {"state": "red", "elapsed_s": 3.2, "distance_m": 18.0, "stop_sign": false},
     "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
     "actors": [{"id": 3, "kind": "pedestrian", "x": 5.0, "y": -2.0, "vx": 0.0, "vy": 1.4}]}

Field rules (``validate_scene`` enforces every one and names the field it rejects):

* ``schema`` must equal ``SCHEMA_VERSION``; every field listed above must be present, but the
  optional pair ``road.curvature_change_m`` / ``road.next_curvature``.
* Numbers are finite ints/floats (never bools, strings or NaN/inf). ``road.junction_ahead_m``
  may be ``null`` (no junction in sight); ``signal.distance_m`` / ``signal.elapsed_s`` may be
  ``null`` only when there is neither a light (``state == "none"``) nor a stop sign.
* ``ego.speed >= 0``, ``ego.speed_limit > 0``, distances ``>= 0``; weather values are CARLA
  percentages in [0, 100] and ``sun_altitude_deg`` in [-90, 90] (below 0 is night).
* ``road.curvature`` [1/m] is signed, positive curving to the left.
* Optional (a producer that cannot tell leaves both out): ``road.curvature_change_m`` [m], the
  distance along the ego lane (route) from the ego to where its curvature next changes (the end
  of the current curve or straight), and ``road.next_curvature`` [1/m], signed like
  ``curvature``, the curvature from there on; both ``null`` when the shape does not change
  within the perception range (50 m). Given together: one without the other, or a number
  beside a ``null``, is rejected. E.g. 3 m into a right turn of radius 6.5 m that ends in 7.2 m
  on a straight road: ``"curvature": -0.1538, "curvature_change_m": 7.2, "next_curvature": 0.0``.
* Extra keys are ignored (an optional top-level ``"id"`` string names the scene).

Zones (``zone_of``) split the plane around the ego; ``ALONGSIDE_X`` is half an ego length and
``CORRIDOR_HALF_WIDTH`` half a lane::

                 ahead-left  |  ahead  |  ahead-right      x >  ALONGSIDE_X
                 left        |   ego   |  right            |x| <= ALONGSIDE_X
                             behind                        x < -ALONGSIDE_X

    ahead:        x > ALONGSIDE_X and |y| <= CORRIDOR_HALF_WIDTH
    ahead-left:   x > ALONGSIDE_X and y >  CORRIDOR_HALF_WIDTH   (ahead-right: y < -half width)
    left / right: |x| <= ALONGSIDE_X, y > CORRIDOR_HALF_WIDTH / y < -CORRIDOR_HALF_WIDTH
                  (inside the ego footprint: ahead when x >= 0, else behind)
    behind:       x < -ALONGSIDE_X, any y

and by Euclidean distance d = sqrt(x² + y²) into bands near (d < 10 m), mid (10 <= d < 25 m)
and far (d >= 25 m). Perception keeps actors with -PERCEPTION_REAR_M <= x <= PERCEPTION_FORWARD_M
and |y| <= PERCEPTION_LATERAL_M.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

from data_gen.schema.vocab import (
    ACTOR_KINDS,
    COMMANDS,
    LIGHT_STATES,
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    SCHEMA_VERSION,
)

__all__ = [
    "SCHEMA_VERSION",
    "COMMANDS",
    "ACTOR_KINDS",
    "SIGNAL_STATES",
    "ZONES",
    "ALONGSIDE_X",
    "CORRIDOR_HALF_WIDTH",
    "NEAR_M",
    "MID_M",
    "PERCEPTION_FORWARD_M",
    "PERCEPTION_LATERAL_M",
    "PERCEPTION_REAR_M",
    "SceneError",
    "Actor",
    "Scene",
    "validate_scene",
    "load_scene",
    "zone_of",
    "band_of",
    "in_perception_range",
]

SIGNAL_STATES = LIGHT_STATES
ZONES = ("ahead", "behind", "left", "right", "ahead-left", "ahead-right")

ALONGSIDE_X = 2.5  # [m] half an ego length: |x| up to this is "alongside"
CORRIDOR_HALF_WIDTH = 1.75  # [m] half a lane: |y| up to this is the ego's own corridor
NEAR_M = 10.0  # [m] d < NEAR_M is "near"
MID_M = 25.0  # [m] NEAR_M <= d < MID_M is "mid", beyond is "far"

_isfinite = math.isfinite


class SceneError(ValueError):
    """A scene that breaks the DESIGN §6 contract; the message names the offending field."""


# --------------------------------------------------------------------------- #
# validation (plain Python, a few µs per scene: it runs on every render of a dict)
# --------------------------------------------------------------------------- #
def _get(d: Any, key: str, path: str) -> Any:
    try:
        return d[key]
    except KeyError:
        raise SceneError(f"{path}.{key}: missing field") from None
    except TypeError:
        raise SceneError(f"{path}: expected an object, got {type(d).__name__}") from None


def _num(d: Any, key: str, path: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    v = _get(d, key, path)
    t = type(v)
    if t is not float and t is not int:  # bool is a subclass of int but not `int` itself
        raise SceneError(f"{path}.{key}: expected a number, got {v!r}")
    if not _isfinite(v):
        raise SceneError(f"{path}.{key}: not a finite number ({v!r})")
    if v < lo or v > hi:
        raise SceneError(f"{path}.{key}: {v!r} outside [{lo:g}, {hi:g}]")
    return v


def _opt_num(d: Any, key: str, path: str, lo: float = -math.inf) -> float | None:
    if _get(d, key, path) is None:
        return None
    return _num(d, key, path, lo)


def _bool(d: Any, key: str, path: str) -> bool:
    v = _get(d, key, path)
    if type(v) is not bool:
        raise SceneError(f"{path}.{key}: expected true/false, got {v!r}")
    return v


def _choice(d: Any, key: str, path: str, allowed: tuple[str, ...]) -> str:
    v = _get(d, key, path)
    if v not in allowed or type(v) is not str:
        raise SceneError(f"{path}.{key}: {v!r} is not one of {', '.join(allowed)}")
    return v


def validate_scene(data: Any, source: str = "scene") -> None:
    """Check ``data`` against the DESIGN §6 contract; raise ``SceneError`` naming the field.

    ``source`` prefixes every message (a file name or a dataset row id).
    """
    if not isinstance(data, Mapping):
        raise SceneError(f"{source}: expected a JSON object, got {type(data).__name__}")
    version = _get(data, "schema", source)
    if type(version) is not int or version != SCHEMA_VERSION:
        raise SceneError(f"{source}.schema: unknown scene schema version {version!r} "
                         f"(this version of the toolkit reads {SCHEMA_VERSION})")
    p = source + ".ego"
    ego = _get(data, "ego", source)
    _num(ego, "speed", p, 0.0)
    _num(ego, "yaw_rate", p)
    _num(ego, "speed_limit", p, 1e-6)
    _choice(data, "command", source, COMMANDS)
    _check_road(_get(data, "road", source), source + ".road")
    _check_signal(_get(data, "signal", source), source + ".signal")
    p = source + ".weather"
    w = _get(data, "weather", source)
    _num(w, "precipitation", p, 0.0, 100.0)
    _num(w, "fog_density", p, 0.0, 100.0)
    _num(w, "wetness", p, 0.0, 100.0)
    _num(w, "sun_altitude_deg", p, -90.0, 90.0)
    _check_actors(_get(data, "actors", source), source)


def _check_road(road, p: str) -> None:
    _opt_num(road, "junction_ahead_m", p, 0.0)
    _bool(road, "in_junction", p)
    _bool(road, "lanes_left_open", p)
    _bool(road, "lanes_right_open", p)
    _num(road, "curvature", p)
    if "curvature_change_m" in road or "next_curvature" in road:
        change = _opt_num(road, "curvature_change_m", p, 0.0)
        after = _opt_num(road, "next_curvature", p)
        if (change is None) != (after is None):
            raise SceneError(f"{p}.next_curvature: curvature_change_m and next_curvature are null together "
                             f"(got {change!r} and {after!r})")


def _check_signal(sig, p: str) -> None:
    state = _choice(sig, "state", p, SIGNAL_STATES)
    stop_sign = _bool(sig, "stop_sign", p)
    if state == "none" and not stop_sign:
        _opt_num(sig, "elapsed_s", p, 0.0)
        _opt_num(sig, "distance_m", p, 0.0)
    else:
        _num(sig, "elapsed_s", p, 0.0)
        _num(sig, "distance_m", p, 0.0)


def _check_actors(actors, source: str) -> None:
    if not isinstance(actors, list):
        raise SceneError(f"{source}.actors: expected a list, got {type(actors).__name__}")
    for i, a in enumerate(actors):
        p = f"{source}.actors[{i}]"
        aid = _get(a, "id", p)
        if type(aid) not in (int, str):
            raise SceneError(f"{p}.id: expected an int or a string, got {aid!r}")
        _choice(a, "kind", p, ACTOR_KINDS)
        _num(a, "x", p)
        _num(a, "y", p)
        _num(a, "vx", p)
        _num(a, "vy", p)


# --------------------------------------------------------------------------- #
# geometry
# --------------------------------------------------------------------------- #
def zone_of(x: float, y: float) -> str:
    """Zone name of the point (x, y) [m] in the ego frame (see the module docstring)."""
    if x > ALONGSIDE_X:
        if y > CORRIDOR_HALF_WIDTH:
            return "ahead-left"
        if y < -CORRIDOR_HALF_WIDTH:
            return "ahead-right"
        return "ahead"
    if x < -ALONGSIDE_X:
        return "behind"
    if y > CORRIDOR_HALF_WIDTH:
        return "left"
    if y < -CORRIDOR_HALF_WIDTH:
        return "right"
    return "ahead" if x >= 0.0 else "behind"


def band_of(distance_m: float) -> str:
    """Distance band: near (d < 10 m), mid (10 <= d < 25 m), far (d >= 25 m)."""
    if distance_m < NEAR_M:
        return "near"
    if distance_m < MID_M:
        return "mid"
    return "far"


def in_perception_range(x: float, y: float) -> bool:
    """True when (x, y) lies in the perception box: -15 m <= x <= 50 m and |y| <= 15 m."""
    return -PERCEPTION_REAR_M <= x <= PERCEPTION_FORWARD_M and -PERCEPTION_LATERAL_M <= y <= PERCEPTION_LATERAL_M


class Actor(NamedTuple):
    """One perceived actor: position [m] and own velocity [m/s] in the ego frame."""

    id: int | str
    kind: str
    x: float
    y: float
    vx: float
    vy: float

    @property
    def distance(self) -> float:
        """Euclidean distance from the ego origin [m]."""
        return math.hypot(self.x, self.y)

    @property
    def speed(self) -> float:
        """Own ground speed [m/s]."""
        return math.hypot(self.vx, self.vy)

    @property
    def zone(self) -> str:
        return zone_of(self.x, self.y)

    @property
    def band(self) -> str:
        return band_of(self.distance)


class Scene:
    """A validated scene. ``Scene(data)`` validates; ``.data`` is the (unchanged) JSON dict.

    The narration renders straight from ``.data``; the properties are for readers.
    """

    __slots__ = ("data", "source")

    def __init__(self, data: Mapping, source: str = "scene"):
        validate_scene(data, source)
        self.data = data
        self.source = source

    @property
    def command(self) -> str:
        return self.data["command"]

    @property
    def ego(self) -> Mapping:
        return self.data["ego"]

    @property
    def road(self) -> Mapping:
        return self.data["road"]

    @property
    def signal(self) -> Mapping:
        return self.data["signal"]

    @property
    def weather(self) -> Mapping:
        return self.data["weather"]

    @property
    def actors(self) -> list[Actor]:
        """All actors of the scene, in file order."""
        return [Actor(a["id"], a["kind"], a["x"], a["y"], a["vx"], a["vy"]) for a in self.data["actors"]]

    def perceived_actors(self) -> list[Actor]:
        """Actors inside the perception range."""
        return [a for a in self.actors if in_perception_range(a.x, a.y)]

    def to_json(self) -> str:
        return json.dumps(self.data)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scene) and self.data == other.data

    def __repr__(self) -> str:
        return f"Scene(command={self.command!r}, actors={len(self.data['actors'])}, source={self.source!r})"


def load_scene(src: Mapping | str | os.PathLike) -> Scene:
    """Load and validate a scene from a dict, a JSON string or a ``.json`` file path.

    Raises ``SceneError`` (a ``ValueError``) naming the field, ``FileNotFoundError`` for a
    missing file.
    """
    if isinstance(src, Scene):
        return src
    if isinstance(src, Mapping):
        return Scene(src)
    if isinstance(src, os.PathLike) or (isinstance(src, str) and not src.lstrip().startswith("{")):
        path = Path(src)
        if not path.is_file():
            raise FileNotFoundError(f"scene file not found: {path}")
        text, source = path.read_text(encoding="utf-8"), str(path)
    else:
        text, source = str(src), "scene"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{source}: not valid JSON ({exc})") from None
    return Scene(data, source)
