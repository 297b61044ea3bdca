"""Scene loader (DESIGN §6): version, missing fields, non-finite numbers, zones, perception range."""

from __future__ import annotations

import copy
import json
import math
import re

import pytest

from data_gen.schema.scene import (
    Actor,
    Scene,
    SceneError,
    band_of,
    in_perception_range,
    load_scene,
    validate_scene,
    zone_of,
)

EXAMPLE = {
    "schema": 1,
    "ego": {"speed": 6.9, "yaw_rate": 0.0, "speed_limit": 8.3},
    "command": "left",
    "road": {"junction_ahead_m": 20.0, "in_junction": False, "lanes_left_open": False,
             "lanes_right_open": True, "curvature": 0.0},
    "signal": {"state": "red", "elapsed_s": 3.2, "distance_m": 18.0, "stop_sign": False},
    "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
    "actors": [{"id": 3, "kind": "pedestrian", "x": 5.0, "y": -2.0, "vx": 0.0, "vy": 1.4},
               {"id": 7, "kind": "vehicle", "x": 12.0, "y": 0.0, "vx": 8.3, "vy": 0.0}],
}


def scene(**edits):
    """A deep copy of EXAMPLE with dotted-path edits, e.g. scene(**{"ego.speed": 3.0})."""
    s = copy.deepcopy(EXAMPLE)
    for path, value in edits.items():
        *head, last = path.split(".")
        node = s
        for key in head:
            node = node[int(key)] if isinstance(node, list) else node[key]
        node[last] = value
    return s


def test_example_loads_from_dict_string_and_file(tmp_path):
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(EXAMPLE))
    a, b, c = load_scene(EXAMPLE), load_scene(json.dumps(EXAMPLE)), load_scene(p)
    assert a == b == c
    assert c.source == str(p)
    assert c.command == "left"
    assert c.actors[0] == Actor(3, "pedestrian", 5.0, -2.0, 0.0, 1.4)
    assert c.actors[0].zone == "ahead-right" and c.actors[0].band == "near"
    assert c.actors[1].zone == "ahead" and c.actors[1].band == "mid"
    assert json.loads(c.to_json()) == EXAMPLE


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_scene(tmp_path / "nope.json")


@pytest.mark.parametrize("version", [0, 2, "1", 1.0, True, None])
def test_unknown_schema_version_rejected(version):
    with pytest.raises(SceneError, match=r"scene\.schema: unknown scene schema version"):
        validate_scene(scene(schema=version))


@pytest.mark.parametrize("path", ["schema", "ego", "ego.speed", "ego.yaw_rate", "ego.speed_limit", "command",
                                  "road.junction_ahead_m", "road.in_junction", "road.curvature",
                                  "signal.state", "signal.elapsed_s", "signal.distance_m", "signal.stop_sign",
                                  "weather.wetness", "weather.sun_altitude_deg", "actors", "actors.1.vy",
                                  "actors.0.id", "actors.0.kind"])
def test_missing_field_named(path):
    s = scene()
    *head, last = path.split(".")
    node = s
    for key in head:
        node = node[int(key)] if isinstance(node, list) else node[key]
    del node[last]
    shown = "scene." + path.replace(".0.", "[0].").replace(".1.", "[1].")
    with pytest.raises(SceneError, match="^" + re.escape(shown) + ": missing field$"):
        validate_scene(s)


@pytest.mark.parametrize("path", ["ego.speed", "ego.yaw_rate", "road.curvature", "signal.elapsed_s",
                                  "weather.fog_density", "actors.1.x", "actors.0.vy"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_number_named(path, bad):
    field = path.replace("actors.1.", "actors[1].").replace("actors.0.", "actors[0].")
    with pytest.raises(SceneError, match=re.escape(f"scene.{field}: not a finite")):
        validate_scene(scene(**{path: bad}))


def test_nan_literal_in_json_file_rejected(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(EXAMPLE).replace('"speed": 6.9', '"speed": NaN'))
    with pytest.raises(SceneError, match=r"s\.json\.ego\.speed: not a finite number"):
        load_scene(p)


@pytest.mark.parametrize(("path", "value", "message"), [
    ("ego.speed", True, "expected a number"),
    ("ego.speed", "6.9", "expected a number"),
    ("ego.speed", -1.0, "outside"),
    ("ego.speed_limit", 0.0, "outside"),
    ("weather.wetness", 101, "outside"),
    ("command", "u_turn", "is not one of"),
    ("actors.0.kind", "tram", "is not one of"),
    ("road.in_junction", 0, "expected true/false"),
    ("signal.state", "blue", "is not one of"),
    ("signal.distance_m", None, "expected a number"),  # a red light needs its distance
    ("actors", {}, "expected a list"),
    ("actors.0.id", 1.5, "expected an int or a string"),
])
def test_bad_values_named(path, value, message):
    with pytest.raises(SceneError, match=message) as info:
        validate_scene(scene(**{path: value}))
    assert path.split(".")[-1] in str(info.value)


def test_nulls_allowed_without_junction_or_signal():
    s = scene(**{"road.junction_ahead_m": None, "signal.state": "none", "signal.elapsed_s": None,
                 "signal.distance_m": None})
    validate_scene(s)
    with pytest.raises(SceneError, match="signal.distance_m"):  # a stop sign needs its distance
        validate_scene(scene(**{"signal.state": "none", "signal.stop_sign": True, "signal.distance_m": None}))


def test_optional_road_ahead_pair():
    """road.curvature_change_m / road.next_curvature: both absent, both null, or a distance >= 0 and a curvature."""
    validate_scene(EXAMPLE)  # absent (a producer that cannot tell)
    validate_scene(scene(**{"road.curvature_change_m": None, "road.next_curvature": None}))
    validate_scene(scene(**{"road.curvature_change_m": 20.0, "road.next_curvature": 0.0952}))
    bad = [({"road.curvature_change_m": 20.0}, "road.next_curvature: missing field"),
           ({"road.next_curvature": 0.1}, "road.curvature_change_m: missing field"),
           ({"road.curvature_change_m": 20.0, "road.next_curvature": None}, "null together"),
           ({"road.curvature_change_m": None, "road.next_curvature": 0.1}, "null together"),
           ({"road.curvature_change_m": -1.0, "road.next_curvature": 0.1}, "road.curvature_change_m: -1.0 outside"),
           ({"road.curvature_change_m": 5.0, "road.next_curvature": math.inf}, "road.next_curvature: not a finite"),
           ({"road.curvature_change_m": "5", "road.next_curvature": 0.0}, "road.curvature_change_m: expected a number")]
    for edits, message in bad:
        with pytest.raises(SceneError, match=re.escape(message)):
            validate_scene(scene(**edits))


def test_extra_keys_ignored_and_non_object_rejected():
    validate_scene(scene(id="town01-r000-000001", extra={"a": 1}))
    with pytest.raises(SceneError, match="expected a JSON object"):
        validate_scene([1, 2])
    with pytest.raises(SceneError, match=r"scene\.ego: expected an object"):
        validate_scene(scene(ego=3))


@pytest.mark.parametrize(("x", "y", "zone"), [
    (10.0, 0.0, "ahead"), (2.51, 1.75, "ahead"), (2.51, -1.75, "ahead"),
    (2.51, 1.76, "ahead-left"), (2.51, -1.76, "ahead-right"),
    (2.5, 1.76, "left"), (-2.5, 1.76, "left"), (2.5, -1.76, "right"), (0.0, -10.0, "right"),
    (-2.51, 0.0, "behind"), (-2.51, 10.0, "behind"), (-2.51, -10.0, "behind"),
    (1.0, 0.0, "ahead"), (-1.0, 0.0, "behind"),  # inside the ego footprint
])
def test_zone_boundaries(x, y, zone):
    assert zone_of(x, y) == zone


@pytest.mark.parametrize(("d", "band"), [(0.0, "near"), (9.99, "near"), (10.0, "mid"), (24.99, "mid"),
                                         (25.0, "far"), (49.0, "far")])
def test_band_boundaries(d, band):
    assert band_of(d) == band


@pytest.mark.parametrize(("x", "y", "inside"), [
    (50.0, 0.0, True), (50.01, 0.0, False), (0.0, 15.0, True), (0.0, -15.0, True), (0.0, 15.01, False),
    (-15.0, 0.0, True), (-15.01, 0.0, False), (49.0, -14.9, True),
])
def test_perception_range(x, y, inside):
    assert in_perception_range(x, y) is inside


def test_perceived_actors_filters_by_range():
    s = Scene(scene(**{"actors.0.x": 51.0, "actors.1.y": -14.0}))
    assert [a.id for a in s.perceived_actors()] == [7]
