"""CARLA world snapshot -> DESIGN §6 scene, against real offline ``carla`` objects.

Real: carla.Map built from tests/data/carla_junction.xodr (a junction with a straight and a
left-turn connection, two eastbound lanes and one westbound), carla.Transform / Location /
Vector3D / Rotation, carla.WeatherParameters, carla.TrafficLightState. Stand-ins: actors and
the world handle (they need a server).
"""

from __future__ import annotations

import importlib.util
import math
import random
import socket
from pathlib import Path

import pytest

carla = pytest.importorskip("carla")

from data_gen.carla_bridge import CarlaUnavailable, connect  # noqa: E402
from data_gen.carla_bridge.frames import (  # noqa: E402
    carla_world_to_gps,
    ego_to_lmdrive_local,
    lmdrive_gps_to_ego,
    lmdrive_local_to_ego,
    vector_to_ego,
    world_to_ego,
    yaw_rate_to_ego,
)
from data_gen.carla_bridge.scene_extract import (  # noqa: E402
    actor_kind,
    command_from_road_option,
    extract_scene,
    light_state_name,
    weather_state,
)
from data_gen.schema.scene import validate_scene  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "carla_standins", Path(__file__).parents[2] / "data" / "carla_standins.py")
standins = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(standins)


@pytest.fixture(scope="module")
def junction_map():
    return standins.load_map()


# ----------------------------------------------------------------------------- frames
def test_world_to_ego_hand_computed():
    """Ego at (10, 5) with yaw 90° faces CARLA +y (south); its left hand points east (+x).

    point (10, 6): d = (0, 1): x = 0·0 + 1·1 = 1, y = 0·1 − 1·0 = 0   -> 1 m ahead
    point (11, 5): d = (1, 0): x = 1·0 + 0 = 0,   y = 1·1 − 0 = 1     -> 1 m to the left
    """
    assert world_to_ego(10, 5, 90, 10, 6) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert world_to_ego(10, 5, 90, 11, 5) == pytest.approx((0.0, 1.0), abs=1e-12)
    # yaw 0 (facing east): a point at CARLA +y (south) is on the right -> negative y
    assert world_to_ego(0, 0, 0, 3, 2) == pytest.approx((3.0, -2.0))
    assert vector_to_ego(0, 0.0, 1.4) == pytest.approx((0.0, -1.4))
    # 10 deg/s clockwise (a right turn in CARLA) = -0.1745 rad/s in our left-positive convention
    assert yaw_rate_to_ego(10.0) == pytest.approx(-math.radians(10.0))


def test_world_to_ego_matches_carla_inverse_transform_with_y_flipped():
    rng = random.Random(3)
    for _ in range(50):
        ex, ey, yaw = rng.uniform(-200, 200), rng.uniform(-200, 200), rng.uniform(-180, 180)
        px, py = ex + rng.uniform(-50, 50), ey + rng.uniform(-50, 50)
        tf = carla.Transform(carla.Location(x=ex, y=ey, z=0.0), carla.Rotation(yaw=yaw))
        local = tf.inverse_transform(carla.Location(x=px, y=py, z=0.0))
        x, y = world_to_ego(ex, ey, yaw, px, py)
        assert x == pytest.approx(local.x, abs=1e-3)
        assert y == pytest.approx(-local.y, abs=1e-3)
        # a vector: the forward vector of the ego is (1, 0) in its own frame
        fwd = tf.get_forward_vector()
        assert vector_to_ego(yaw, fwd.x, fwd.y) == pytest.approx((1.0, 0.0), abs=1e-5)
        right = tf.get_right_vector()
        assert vector_to_ego(yaw, right.x, right.y) == pytest.approx((0.0, -1.0), abs=1e-5)


def test_lmdrive_frame_agrees_with_carla_frame():
    """The compass θ of an ego with CARLA yaw ψ is θ = radians(ψ) + π/2 (0 = north = CARLA −y)."""
    rng = random.Random(7)
    for _ in range(50):
        ex, ey, yaw = rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(-180, 180)
        px, py = ex + rng.uniform(-30, 30), ey + rng.uniform(-30, 30)
        gx, gy = carla_world_to_gps(ex, ey)
        qx, qy = carla_world_to_gps(px, py)
        theta = math.radians(yaw) + math.pi / 2
        assert lmdrive_gps_to_ego(gx, gy, theta, qx, qy) == pytest.approx(world_to_ego(ex, ey, yaw, px, py), abs=1e-9)
    # LMDrive waypoints: x right, forward negative y
    assert lmdrive_local_to_ego(0.5, -4.0) == (4.0, -0.5)
    assert ego_to_lmdrive_local(*lmdrive_local_to_ego(1.5, -2.0)) == (1.5, -2.0)


# ----------------------------------------------------------------------------- small readers
def test_actor_kinds_and_commands():
    assert actor_kind("vehicle.tesla.model3") == "vehicle"
    for bike in ("vehicle.bh.crossbike", "vehicle.diamondback.century", "vehicle.gazelle.omafiets"):
        assert actor_kind(bike) == "bicycle"
    assert actor_kind("vehicle.new.bike", {"base_type": "bicycle"}) == "bicycle"
    assert actor_kind("vehicle.kawasaki.ninja") == "vehicle"  # a motorcycle is traffic, not a cyclist
    assert actor_kind("walker.pedestrian.0012") == "pedestrian"
    assert actor_kind("static.prop.trafficcone01") == "static"
    for other in ("sensor.camera.rgb", "traffic.traffic_light", "traffic.stop", "spectator", "controller.ai.walker"):
        assert actor_kind(other) is None
    assert command_from_road_option(1) == "left"
    assert command_from_road_option("RoadOption.CHANGELANERIGHT") == "change_right"
    assert command_from_road_option("LANEFOLLOW") == "follow"
    assert command_from_road_option("straight") == "straight"
    with pytest.raises(ValueError, match="unknown route command"):
        command_from_road_option("backwards")
    assert light_state_name(carla.TrafficLightState.Red) == "red"
    assert light_state_name(carla.TrafficLightState.Unknown) == "none"
    assert light_state_name(2) == "green"


def test_weather_from_real_weather_parameters():
    w = carla.WeatherParameters(precipitation=30.0, fog_density=10.0, wetness=50.0, sun_altitude_angle=-10.0)
    assert weather_state(w) == {"precipitation": 30.0, "fog_density": 10.0, "wetness": 50.0,
                                "sun_altitude_deg": -10.0}
    noon = weather_state(carla.WeatherParameters.ClearNoon)
    assert noon["sun_altitude_deg"] == 45.0 and noon["precipitation"] == 0.0


# ----------------------------------------------------------------------------- full snapshot
def _world(junction_map, ego, extra=(), weather=None):
    return standins.StandInWorld(junction_map, [ego, *extra], weather)


def test_snapshot_on_the_approach(junction_map):
    """Ego in lane -1 of road 1 at x = 10 m, heading east at 5 m/s.

    junction at x = 50 -> 40 m ahead; left neighbour is the westbound lane
    (closed), right neighbour lane -2 is eastbound (open); straight road -> curvature 0.
    Actors (world -> ego): pedestrian (15, -0.25) -> (5, 2.0) walking CARLA +y 1.4 m/s ->
    vy = -1.4; car (22, 1.75) -> (12, 0); bicycle (30, 5.25) -> (20, -3.5); cone
    (40, -1.75) -> (30, 3.5); a car 60 m ahead, one 18.25 m to the side, a camera and the
    ego itself are left out.
    """
    ego = standins.StandInVehicle(actor_id=1, x=10.0, y=1.75, yaw=0.0, speed=5.0, speed_limit_kmh=30.0,
                                  yaw_rate_deg_s=-5.0)
    extra = [
        standins.StandInActor(3, "walker.pedestrian.0001", 15.0, -0.25, vx=0.0, vy=1.4),
        standins.StandInActor(7, "vehicle.audi.tt", 22.0, 1.75, vx=8.3),
        standins.StandInActor(8, "vehicle.diamondback.century", 30.0, 5.25, vx=4.0),
        standins.StandInActor(9, "static.prop.trafficcone01", 40.0, -1.75),
        standins.StandInActor(10, "vehicle.audi.tt", 70.0, 1.75),
        standins.StandInActor(11, "vehicle.audi.tt", 20.0, 20.0),
        standins.StandInActor(12, "sensor.camera.rgb", 10.0, 1.75),
    ]
    weather = carla.WeatherParameters(precipitation=20.0, wetness=60.0, sun_altitude_angle=30.0)
    scene = extract_scene(_world(junction_map, ego, extra, weather), ego, command=1, carla_map=junction_map)
    validate_scene(scene)
    assert scene["schema"] == 1
    assert scene["command"] == "left"
    assert scene["ego"] == {"speed": 5.0, "yaw_rate": round(math.radians(5.0), 4), "speed_limit": round(30 / 3.6, 3)}
    road = scene["road"]
    assert road["in_junction"] is False
    assert road["junction_ahead_m"] == pytest.approx(40.0, abs=0.05)
    assert road["lanes_left_open"] is False and road["lanes_right_open"] is True
    assert road["curvature"] == pytest.approx(0.0, abs=1e-6)
    assert scene["signal"] == {"state": "none", "elapsed_s": None, "distance_m": None, "stop_sign": False}
    assert scene["weather"] == {"precipitation": 20.0, "fog_density": 0.0, "wetness": 60.0, "sun_altitude_deg": 30.0}
    got = {a["id"]: a for a in scene["actors"]}
    assert list(got) == [3, 7, 8, 9]  # nearest first
    assert got[3] == {"id": 3, "kind": "pedestrian", "x": 5.0, "y": 2.0, "vx": 0.0, "vy": -1.4}
    assert got[7] == {"id": 7, "kind": "vehicle", "x": 12.0, "y": 0.0, "vx": 8.3, "vy": 0.0}
    assert got[8]["kind"] == "bicycle" and (got[8]["x"], got[8]["y"]) == (20.0, -3.5)
    assert got[9] == {"id": 9, "kind": "static", "x": 30.0, "y": 3.5, "vx": 0.0, "vy": 0.0}


def test_junction_distance_along_the_approach(junction_map):
    """junction_ahead_m = 50 − x for every ego position on the approach (incl. the lane's last metre)."""
    from data_gen.carla_bridge.scene_extract import road_state

    for i in range(0, 400):
        x = 10.0 + 0.0999 * i
        ego = standins.StandInVehicle(x=x, y=1.75 + 0.3 * math.sin(i), yaw=0.0)
        assert road_state(junction_map, ego)["junction_ahead_m"] == pytest.approx(50.0 - x, abs=0.05), x


def test_snapshot_second_lane_can_change_left(junction_map):
    ego = standins.StandInVehicle(x=35.0, y=5.25, yaw=0.0, speed=3.0)
    road = extract_scene(_world(junction_map, ego), ego, "follow", carla_map=junction_map)["road"]
    assert road["lanes_left_open"] is True and road["lanes_right_open"] is False
    assert road["junction_ahead_m"] == pytest.approx(15.0, abs=0.05)


def test_snapshot_inside_the_left_turn(junction_map):
    """On the left-turn arc (lane -1 radius 10 + 1.75 = 11.75 m), 60° into the turn.

    OpenDRIVE position: centre (50, 10) + 11.75·(sin 60°, −cos 60°) = (60.18, 4.125) -> CARLA
    (60.18, −4.125), heading 60° counter-clockwise -> CARLA yaw −60°. Curvature of a left
    turn is positive: κ = 1 / 11.75 = 0.0851 1/m.
    """
    x, y = 50 + 11.75 * math.sin(math.radians(60)), -(10 - 11.75 * math.cos(math.radians(60)))
    ego = standins.StandInVehicle(x=x, y=y, yaw=-60.0, speed=4.0)
    scene = extract_scene(_world(junction_map, ego), ego, "left", carla_map=junction_map)
    assert scene["road"]["in_junction"] is True
    assert scene["road"]["junction_ahead_m"] == 0.0
    assert scene["road"]["curvature"] == pytest.approx(1 / 11.75, rel=0.03)


def test_red_light_with_stop_line_and_stop_sign(junction_map):
    """A red light 3.2 s into its phase, stop line at x = 48 on the ego's lane -> 38 m ahead."""
    stop_wp = junction_map.get_waypoint(carla.Location(x=48.0, y=1.75, z=0.0))
    light = standins.StandInTrafficLight(50, carla.TrafficLightState.Red, 3.2, [stop_wp])
    ego = standins.StandInVehicle(x=10.0, y=1.75, traffic_light=light)
    sig = extract_scene(_world(junction_map, ego, [light]), ego, "straight", carla_map=junction_map)["signal"]
    assert sig == {"state": "red", "elapsed_s": 3.2, "distance_m": pytest.approx(38.0, abs=0.01), "stop_sign": False}

    off = standins.StandInTrafficLight(51, carla.TrafficLightState.Off, 9.0, [stop_wp])
    stop = standins.StandInActor(60, "traffic.stop", 30.0, 6.0)  # ego frame (20, -4.25): kerb ahead-right
    ego = standins.StandInVehicle(x=10.0, y=1.75, traffic_light=off)
    sig = extract_scene(_world(junction_map, ego, [off, stop]), ego, "straight", carla_map=junction_map)["signal"]
    assert sig == {"state": "none", "elapsed_s": 0.0, "distance_m": 20.0, "stop_sign": True}


def test_snapshot_renders_in_every_condition(junction_map):
    narration = pytest.importorskip("data_gen.narration")
    ego = standins.StandInVehicle(x=10.0, y=1.75, speed=6.0)
    ped = standins.StandInActor(3, "walker.pedestrian.0001", 25.0, 4.0, vx=0.0, vy=-1.2)
    scene = extract_scene(_world(junction_map, ego, [ped]), ego, "left", carla_map=junction_map)
    texts = {c: narration.render(scene, c) for c in ("template", "flat", "csn")}
    for cond, out in texts.items():
        assert isinstance(out.text, str) and out.text.strip(), cond
    assert "left" in texts["template"].instruction.lower()
    assert texts["csn"].text != texts["template"].text


def test_bad_location_is_a_clear_error(junction_map):
    class NoRoad:
        def get_waypoint(self, loc, project_to_road=True):
            return None

    ego = standins.StandInVehicle(x=500.0, y=500.0)
    with pytest.raises(ValueError, match="no road waypoint near the ego"):
        extract_scene(_world(junction_map, ego), ego, carla_map=NoRoad())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_without_server_is_a_clear_error():
    port = _free_port()
    with pytest.raises(CarlaUnavailable, match=f"no CARLA server answers at 127.0.0.1:{port}"):
        connect("127.0.0.1", port, timeout=0.5)
