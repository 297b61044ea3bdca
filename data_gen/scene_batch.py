"""A batch of driving scenes as arrays, and its export to the scene JSON of DESIGN §6.

Scenes are an array dimension S, actor slots a dimension A (``kind == NONE`` marks an empty
slot), so the simulator, the expert and the scorer process a whole batch per numpy call.
Ego frame at scene time: x forward [m], y left [m]; speeds in m/s.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from data_gen import road

SCHEMA_VERSION = 1
ACTOR_KINDS = ("vehicle", "pedestrian", "bicycle", "static")
VEHICLE, PEDESTRIAN, BICYCLE, STATIC = range(4)
NONE = -1  # empty actor slot
COMMANDS = ("follow", "straight", "left", "right", "change_left", "change_right")
FOLLOW, STRAIGHT_CMD, LEFT_CMD, RIGHT_CMD = range(4)
LIGHT_STATES = ("none", "green", "yellow", "red")
NO_LIGHT, GREEN, YELLOW, RED = range(4)
SCENE_TYPES = ("turn", "normal", "braking", "speed_adjust", "junction", "pedestrian", "red_light")

EGO_LENGTH = 4.6  # [m]
EGO_WIDTH = 1.9  # [m]
PERCEPTION_RANGE = 50.0  # [m] forward, clear day
PERCEPTION_BEHIND = 30.0  # [m]
PERCEPTION_LATERAL = 15.0  # [m]
JUNCTION_VISIBLE = 100.0  # [m] a junction farther than this is reported as none (null)


def perception_range(fog, sun_altitude) -> np.ndarray:
    """[m] forward perception range: 50 m on a clear day, halved by fog density 100, ×0.7 at night."""
    night = np.where(np.asarray(sun_altitude) < 0.0, 0.7, 1.0)
    return PERCEPTION_RANGE * (1.0 - 0.5 * np.asarray(fog) / 100.0) * night


@dataclass
class SceneBatch:
    """S scenes; (S,) arrays unless marked (S, A) or (S, 3)."""

    town: str  # town family of every scene in the batch
    route: np.ndarray  # route index within the town
    ego_v: np.ndarray  # [m/s] ego speed
    speed_limit: np.ndarray  # [m/s]
    command: np.ndarray  # index into COMMANDS
    k_a: np.ndarray  # [1/m] curvature of the road ahead (approach piece)
    l_a: np.ndarray  # [m] distance to the junction entry / stop line (road.NO_JUNCTION if none)
    branches: np.ndarray  # (S, 3) bool: STRAIGHT, LEFT, RIGHT exits exist (no junction: straight only)
    lanes_left: np.ndarray  # same-direction lanes left of the ego lane
    lanes_right: np.ndarray  # same-direction lanes right of the ego lane
    oncoming_lanes: np.ndarray  # lanes of the opposite direction (0 on a one-way road)
    light: np.ndarray  # index into LIGHT_STATES
    light_elapsed: np.ndarray  # [s] time the light has been in its state
    precipitation: np.ndarray  # [0, 100]
    fog: np.ndarray  # fog density [0, 100]
    wetness: np.ndarray  # [0, 100]
    sun_altitude: np.ndarray  # [deg], < 0 at night
    kind: np.ndarray  # (S, A) index into ACTOR_KINDS, NONE for an empty slot
    ax: np.ndarray  # (S, A) [m]
    ay: np.ndarray  # (S, A) [m]
    ayaw: np.ndarray  # (S, A) [rad] heading
    av: np.ndarray  # (S, A) [m/s] speed along the heading
    alength: np.ndarray  # (S, A) [m]
    awidth: np.ndarray  # (S, A) [m]
    idm: np.ndarray  # (S, A) bool: speed controlled by IDM (else constant velocity)
    av_des: np.ndarray  # (S, A) [m/s] IDM desired speed
    akappa: np.ndarray  # (S, A) [1/m] curvature the actor follows (yaw rate = v·kappa)
    obeys_light: np.ndarray  # (S, A) bool: stops at the ego approach's stop line when not green

    def __len__(self) -> int:
        return int(self.ego_v.shape[0])

    def take(self, idx) -> SceneBatch:
        """Sub-batch of scenes ``idx``."""
        return SceneBatch(**{f.name: (getattr(self, f.name) if f.name == "town" else getattr(self, f.name)[idx])
                             for f in fields(self)})

    @staticmethod
    def concat(batches: list[SceneBatch]) -> SceneBatch:
        return SceneBatch(**{f.name: (batches[0].town if f.name == "town"
                                      else np.concatenate([getattr(b, f.name) for b in batches]))
                             for f in fields(SceneBatch)})

    def put(self, idx, other: SceneBatch) -> None:
        """Overwrite scenes ``idx`` with ``other`` (same actor slot count)."""
        for f in fields(self):
            if f.name != "town":
                getattr(self, f.name)[idx] = getattr(other, f.name)

    # ---------------------------------------------------------------- derived
    @property
    def has_junction(self) -> np.ndarray:
        return self.l_a < road.NO_JUNCTION

    @property
    def turn(self) -> np.ndarray:
        """Branch the command takes at the junction (road.STRAIGHT / LEFT / RIGHT)."""
        return np.select([self.command == LEFT_CMD, self.command == RIGHT_CMD], [road.LEFT, road.RIGHT],
                         road.STRAIGHT)

    @property
    def left_width(self) -> np.ndarray:
        """[m] drivable width left of the ego lane centre (same-direction + oncoming lanes)."""
        return road.LANE_WIDTH * (0.5 + self.lanes_left + self.oncoming_lanes) + road.SHOULDER

    @property
    def right_width(self) -> np.ndarray:
        """[m] drivable width right of the ego lane centre."""
        return road.LANE_WIDTH * (0.5 + self.lanes_right) + road.SHOULDER

    @property
    def friction(self) -> np.ndarray:
        """Tyre-road friction coefficient μ: 1.0 dry, 0.6 soaked (linear in wetness)."""
        return 1.0 - 0.4 * self.wetness / 100.0

    @property
    def perception_range(self) -> np.ndarray:
        return perception_range(self.fog, self.sun_altitude)

    @property
    def perceived(self) -> np.ndarray:
        """(S, A) bool: actor present and inside the (weather-reduced) perception box."""
        rng = self.perception_range[:, None]
        return ((self.kind != NONE) & (self.ax <= rng) & (self.ax >= -PERCEPTION_BEHIND)
                & (np.abs(self.ay) <= PERCEPTION_LATERAL))

    def route_path(self) -> road.Path:
        """The path the command asks for, shape (S,)."""
        return road.junction_path(self.k_a, self.l_a, self.turn)

    # ---------------------------------------------------------------- JSON
    def to_dicts(self) -> list[dict]:
        """One scene dict per scene, DESIGN §6 (schema 1), perceived actors only."""
        seen = self.perceived
        vx = self.av * np.cos(self.ayaw)
        vy = self.av * np.sin(self.ayaw)
        rows = []
        cols = [np.round(a, 2).tolist() for a in (self.ax, self.ay, vx, vy)]
        for i in range(len(self)):
            actors = [{"id": int(j + 1), "kind": ACTOR_KINDS[int(self.kind[i, j])],
                       "x": cols[0][i][j], "y": cols[1][i][j], "vx": cols[2][i][j] + 0.0, "vy": cols[3][i][j] + 0.0}
                      for j in np.flatnonzero(seen[i])]
            junction = float(self.l_a[i])
            rows.append({
                "schema": SCHEMA_VERSION,
                "ego": {"speed": round(float(self.ego_v[i]), 2), "yaw_rate": round(float(self.ego_v[i] * self.k_a[i]), 3),
                        "speed_limit": round(float(self.speed_limit[i]), 2)},
                "command": COMMANDS[int(self.command[i])],
                "road": {"junction_ahead_m": round(junction, 1) if junction <= JUNCTION_VISIBLE else None,
                         "in_junction": False,
                         "lanes_left_open": bool(self.lanes_left[i] > 0),
                         "lanes_right_open": bool(self.lanes_right[i] > 0),
                         "curvature": round(float(self.k_a[i]), 4)},
                "signal": {"state": LIGHT_STATES[int(self.light[i])],
                           "elapsed_s": round(float(self.light_elapsed[i]), 1),
                           "distance_m": round(junction, 1) if self.light[i] != NO_LIGHT else None,
                           "stop_sign": False},
                "weather": {"precipitation": round(float(self.precipitation[i]), 1),
                            "fog_density": round(float(self.fog[i]), 1),
                            "wetness": round(float(self.wetness[i]), 1),
                            "sun_altitude_deg": round(float(self.sun_altitude[i]), 1)},
                "actors": actors,
            })
        return rows


def make_scene(*, ego_v: float, speed_limit: float = 8.33, command: str = "follow", junction_m: float | None = None,
               t_junction: bool = False, light: str = "none", light_elapsed: float = 0.0, curvature: float = 0.0,
               lanes_left: int = 0, lanes_right: int = 0, oncoming_lanes: int = 1, wetness: float = 0.0,
               fog: float = 0.0, precipitation: float = 0.0, sun_altitude: float = 45.0, actors: tuple = (),
               town: str = "town01", route: int = 0) -> SceneBatch:
    """One hand-specified scene (tests, examples, converters from other simulators).

    ``actors``: dicts with ``kind`` (ACTOR_KINDS), ``x``, ``y`` [m] and optional ``yaw`` [rad],
    ``v`` [m/s], ``v_des`` [m/s] (IDM desired speed, default v), ``idm`` (default: vehicles
    and cyclists moving along), ``kappa`` [1/m], ``obeys_light``, ``length``, ``width``.
    """
    sizes = {"vehicle": (4.6, 1.9), "pedestrian": (0.6, 0.6), "bicycle": (1.8, 0.7), "static": (4.2, 1.8)}
    n = max(len(actors), 1)
    kind = np.full((1, n), NONE)
    cols = {k: np.zeros((1, n)) for k in ("ax", "ay", "ayaw", "av", "alength", "awidth", "av_des", "akappa")}
    idm = np.zeros((1, n), bool)
    obeys = np.zeros((1, n), bool)
    for j, a in enumerate(actors):
        k = ACTOR_KINDS.index(a["kind"])
        kind[0, j] = k
        length, width = sizes[a["kind"]]
        cols["ax"][0, j], cols["ay"][0, j] = a["x"], a["y"]
        cols["ayaw"][0, j] = a.get("yaw", 0.0)
        cols["av"][0, j] = a.get("v", 0.0)
        cols["av_des"][0, j] = a.get("v_des", a.get("v", 0.0))
        cols["akappa"][0, j] = a.get("kappa", 0.0)
        cols["alength"][0, j], cols["awidth"][0, j] = a.get("length", length), a.get("width", width)
        idm[0, j] = a.get("idm", k in (VEHICLE, BICYCLE))
        obeys[0, j] = a.get("obeys_light", k in (VEHICLE, BICYCLE))
    has_j = junction_m is not None
    branches = np.array([[not (has_j and t_junction), has_j, has_j]])
    arr = lambda v: np.array([v], dtype=float)  # noqa: E731
    return SceneBatch(
        town=town, route=np.array([route]), ego_v=arr(ego_v), speed_limit=arr(speed_limit),
        command=np.array([COMMANDS.index(command)]), k_a=arr(curvature),
        l_a=arr(junction_m if has_j else road.NO_JUNCTION), branches=branches,
        lanes_left=np.array([lanes_left]), lanes_right=np.array([lanes_right]), oncoming_lanes=np.array([oncoming_lanes]),
        light=np.array([LIGHT_STATES.index(light)]), light_elapsed=arr(light_elapsed), precipitation=arr(precipitation),
        fog=arr(fog), wetness=arr(wetness), sun_altitude=arr(sun_altitude), kind=kind, idm=idm, obeys_light=obeys, **cols)
