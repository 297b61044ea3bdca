"""Small stand-ins for the CARLA objects that need a live server (actors, world).

Everything geometric is a real ``carla`` object (Transform, Location, Vector3D, Map,
WeatherParameters, TrafficLightState); only the server-side actor/world handles are
replaced, with the methods the bridge calls.
"""

from __future__ import annotations

from pathlib import Path

import carla

MAP_PATH = Path(__file__).with_name("carla_junction.xodr")


def load_map() -> carla.Map:
    """The junction test map (see the comment in carla_junction.xodr)."""
    return carla.Map("pldpo_junction", MAP_PATH.read_text())


class StandInActor:
    def __init__(self, actor_id, type_id, x=0.0, y=0.0, yaw=0.0, vx=0.0, vy=0.0, attributes=None):
        self.id = actor_id
        self.type_id = type_id
        self.attributes = dict(attributes or {})
        self.transform = carla.Transform(carla.Location(x=x, y=y, z=0.0), carla.Rotation(yaw=yaw))
        self.velocity = carla.Vector3D(vx, vy, 0.0)

    def get_transform(self):
        return self.transform

    def get_location(self):
        return self.transform.location

    def get_velocity(self):
        return self.velocity


class StandInVehicle(StandInActor):
    def __init__(self, actor_id=1, x=10.0, y=1.75, yaw=0.0, speed=5.0, speed_limit_kmh=30.0,
                 yaw_rate_deg_s=0.0, traffic_light=None, type_id="vehicle.lincoln.mkz_2017"):
        import math

        psi = math.radians(yaw)
        super().__init__(actor_id, type_id, x, y, yaw, speed * math.cos(psi), speed * math.sin(psi))
        self.speed_limit_kmh = speed_limit_kmh
        self.angular_velocity = carla.Vector3D(0.0, 0.0, yaw_rate_deg_s)
        self.traffic_light = traffic_light
        self.applied = []

    def get_speed_limit(self):
        return self.speed_limit_kmh

    def get_angular_velocity(self):
        return self.angular_velocity

    def get_traffic_light(self):
        return self.traffic_light

    def apply_control(self, control):
        self.applied.append(control)

    def move(self, x, y, yaw, speed):
        """Place the vehicle (the test plays the simulator)."""
        import math

        psi = math.radians(yaw)
        self.transform = carla.Transform(carla.Location(x=x, y=y, z=0.0), carla.Rotation(yaw=yaw))
        self.velocity = carla.Vector3D(speed * math.cos(psi), speed * math.sin(psi), 0.0)


class StandInTrafficLight(StandInActor):
    def __init__(self, actor_id, state, elapsed, stop_waypoints=(), x=50.0, y=5.0):
        super().__init__(actor_id, "traffic.traffic_light", x, y)
        self.state = state
        self.elapsed = elapsed
        self.stop_waypoints = list(stop_waypoints)

    def get_state(self):
        return self.state

    def get_elapsed_time(self):
        return self.elapsed

    def get_stop_waypoints(self):
        return self.stop_waypoints


class StandInWorld:
    def __init__(self, carla_map, actors=(), weather=None):
        self.map = carla_map
        self.actors = list(actors)
        self.weather = weather if weather is not None else carla.WeatherParameters.ClearNoon
        self.map_calls = 0

    def get_map(self):
        self.map_calls += 1
        return self.map

    def get_actors(self):
        return list(self.actors)

    def get_weather(self):
        return self.weather
