"""A batch of driving scenes as arrays, and its export to the scene JSON of DESIGN §6.

Scenes are an array dimension S, actor slots a dimension A (``kind == NONE`` marks an empty
slot), so the simulator, the expert and the scorer process a whole batch per numpy call.

Scene frame: any fixed frame (a route leg's frame when the scene is a branch point of a drive,
the ego frame at scene time for hand-made scenes); the ego's pose in it is ``ego_x, ego_y,
ego_yaw`` at scene time ``t0`` [s], and ``to_dicts`` exports the DESIGN §6 scene in the ego
frame (x forward [m], y left [m]; speeds in m/s).  The road is one window of the route
(``road.Path``): approach, junction, next road, starting at (x0, y0, th0).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from data_gen.schema.vocab import (  # noqa: F401  (re-exported: the simulator's codes)
    ACTOR_KINDS,
    ACTOR_SIZE,
    BICYCLE,
    COMMANDS,
    FOLLOW,
    GREEN,
    LEFT_CMD,
    LIGHT_STATES,
    NO_LIGHT,
    NONE,
    PEDESTRIAN,
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    RED,
    RIGHT_CMD,
    SCENE_TYPES,
    SCHEMA_VERSION,
    STATIC,
    STRAIGHT_CMD,
    VEHICLE,
    YELLOW,
)
from data_gen.sim import road
from data_gen.sim.lights import light_phase

EGO_LENGTH = 4.6  # [m]
EGO_WIDTH = 1.9  # [m]
PERCEPTION_RANGE = PERCEPTION_FORWARD_M  # [m] forward, clear day
PERCEPTION_BEHIND = PERCEPTION_REAR_M  # [m]
PERCEPTION_LATERAL = PERCEPTION_LATERAL_M  # [m]
JUNCTION_VISIBLE = 100.0  # [m] a junction farther than this is reported as none (null)
ROAD_LOOKAHEAD = 50.0  # [m] a change of the lane's shape farther than this is reported as none (null)
JUNCTION_EXIT_ZONE = 6.0  # [m] the junction area reaches this far past the end of the turn arc (crosswalk)
COMMAND_DISTANCE = 40.0  # [m] the junction's command is given this far before its entry
PHASES = ("road", "approach", "junction", "exit")  # drive phase of the ego (``SceneBatch.phase``)
ROAD_PHASE, APPROACH_PHASE, JUNCTION_PHASE, EXIT_PHASE = range(4)
APPROACH_RANGE = 45.0  # [m] a junction entry this close ahead makes the approach phase
EXIT_RANGE = 15.0  # [m] the exit phase lasts this far past the end of the junction piece
LIGHT_EGO, LIGHT_CROSS = 0, 1  # light group of an actor's stop line: the ego approach's or the cross road's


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
    obeys_light: np.ndarray  # (S, A) bool: stops at its stop line (aline_x, aline_y) when not green
    # ---- optional (None: the defaults of a hand-made scene, ego at the origin at t = 0)
    ego_x: np.ndarray | None = None  # [m] ego pose in the scene frame at scene time
    ego_y: np.ndarray | None = None  # [m]
    ego_yaw: np.ndarray | None = None  # [rad]
    t0: np.ndarray | None = None  # [s] scene time on the world clock (lights: ``light`` is the state at t = 0)
    x0: np.ndarray | None = None  # [m] start pose of the road window (road.Path)
    y0: np.ndarray | None = None  # [m]
    th0: np.ndarray | None = None  # [rad]
    k_c: np.ndarray | None = None  # [1/m] curvature of the road after the junction
    l_c: np.ndarray | None = None  # [m] length of that road (0: straight on)
    junction: np.ndarray | None = None  # bool: the window has a junction (default l_a < NO_JUNCTION)
    next_junction: np.ndarray | None = None  # bool: a junction follows the next road (after l_c m)
    stop_sign: np.ndarray | None = None  # bool: the ego approach has a stop sign at l_a
    route_turn: np.ndarray | None = None  # road.STRAIGHT / LEFT / RIGHT the route takes (default: the command's)
    route_s: np.ndarray | None = None  # [m] route arc length at the window start
    aline_x: np.ndarray | None = None  # (S, A) [m] stop line point of each light-obeying actor
    aline_y: np.ndarray | None = None  # (S, A) [m]
    alight: np.ndarray | None = None  # (S, A) LIGHT_EGO / LIGHT_CROSS: which light that line shows
    alane: np.ndarray | None = None  # (S, A) [m] lane offset from the route (left +) an actor keeps; NaN: none
    atrigger: np.ndarray | None = None  # (S, A) [m] a waiting actor starts (at av_des) once the ego is this close

    def __post_init__(self) -> None:
        n, a = len(self.ego_v), self.kind.shape[1]
        zeros = lambda: np.zeros(n)  # noqa: E731
        for name in ("ego_x", "ego_y", "ego_yaw", "t0", "x0", "y0", "th0", "k_c", "l_c", "route_s"):
            if getattr(self, name) is None:
                setattr(self, name, zeros())
        if self.junction is None:
            self.junction = np.asarray(self.l_a) < road.NO_JUNCTION
        if self.next_junction is None:
            self.next_junction = np.zeros(n, bool)
        if self.stop_sign is None:
            self.stop_sign = np.zeros(n, bool)
        if self.route_turn is None:
            self.route_turn = np.select([self.command == LEFT_CMD, self.command == RIGHT_CMD], [road.LEFT, road.RIGHT],
                                        road.STRAIGHT)
        if self.aline_x is None or self.aline_y is None:
            lx, ly, _ = self.route_path().pose(self.l_a)
            self.aline_x = np.broadcast_to(lx[:, None], (n, a)).copy()
            self.aline_y = np.broadcast_to(ly[:, None], (n, a)).copy()
        if self.alight is None:
            self.alight = np.zeros((n, a), int)
        if self.alane is None:
            self.alane = np.full((n, a), np.nan)
        if self.atrigger is None:
            self.atrigger = np.zeros((n, a))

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
        for key in [k for k in self.__dict__ if k.startswith("_")]:  # derived caches (route_path, branch_paths)
            del self.__dict__[key]
        for f in fields(self):
            if f.name != "town":
                getattr(self, f.name)[idx] = getattr(other, f.name)

    # ---------------------------------------------------------------- derived
    @property
    def has_junction(self) -> np.ndarray:
        return self.junction

    @property
    def turn(self) -> np.ndarray:
        """Branch the route takes at the junction (road.STRAIGHT / LEFT / RIGHT)."""
        return self.route_turn

    def path_of(self, turn) -> road.Path:
        """The window's path taking ``turn`` at its junction (any shape broadcasting against (S,))."""
        shape = np.shape(turn)
        ex = (slice(None),) + (None,) * (len(shape) - 1)
        g = lambda v: np.asarray(v)[ex]  # noqa: E731
        return road.junction_path(g(self.k_a), g(self.l_a), turn, g(self.k_c), np.where(turn == self.route_turn[ex],
                                  g(self.l_c), 0.0), g(self.x0), g(self.y0), g(self.th0), g(self.junction))

    @property
    def ego_s(self) -> np.ndarray:
        """[m] arc length of the ego on the route window at scene time."""
        return self.route_path().project(self.ego_x, self.ego_y)[0]

    def phase_at(self, s) -> np.ndarray:
        """Drive phase (index into PHASES) of an ego centre at window arc length ``s`` [m]."""
        j_end = self.l_a + np.where(self.junction, self.route_path().l_b, 0.0)
        s = np.asarray(s)
        j = self.junction.reshape(self.junction.shape + (1,) * (s.ndim - 1))
        la = self.l_a.reshape(j.shape)
        je = j_end.reshape(j.shape)
        return np.select([j & (s >= je + EXIT_RANGE), j & (s >= je), j & (s >= la), j & (la - s <= APPROACH_RANGE)],
                         [ROAD_PHASE, EXIT_PHASE, JUNCTION_PHASE, APPROACH_PHASE], ROAD_PHASE)

    @property
    def phase(self) -> np.ndarray:
        return self.phase_at(self.ego_s)

    def in_junction_at(self, s) -> np.ndarray:
        """bool: an ego centred at arc length ``s`` overlaps the junction area (entry to the exit zone)."""
        s = np.asarray(s)
        j = self.junction.reshape(self.junction.shape + (1,) * (s.ndim - 1))
        la = self.l_a.reshape(j.shape)
        je = (self.l_a + np.where(self.junction, self.route_path().l_b, 0.0)).reshape(j.shape)
        return j & (s + 0.5 * EGO_LENGTH > la) & (s < je + JUNCTION_EXIT_ZONE)

    def junction_ahead(self, s=None) -> np.ndarray:
        """[m] from the ego centre to the next junction entry (0 inside, inf when none ahead)."""
        s = self.ego_s if s is None else s
        j_end = self.l_a + np.where(self.junction, self.route_path().l_b, 0.0)
        nxt = np.where(self.next_junction, j_end + self.l_c - s, np.inf)
        return np.where(self.junction & (s < self.l_a), self.l_a - s,
                        np.where(self.in_junction_at(s), 0.0, np.maximum(nxt, 0.0)))

    def command_at(self, s) -> np.ndarray:
        """Route command (index into COMMANDS) at window arc length ``s``: the junction's turn from
        COMMAND_DISTANCE m before its entry to the end of its exit zone, else follow."""
        code = np.select([self.route_turn == road.LEFT, self.route_turn == road.RIGHT], [LEFT_CMD, RIGHT_CMD],
                         STRAIGHT_CMD)
        j_end = self.l_a + np.where(self.junction, self.route_path().l_b, 0.0)
        on = self.junction & (self.l_a - s <= COMMAND_DISTANCE) & (s < j_end + JUNCTION_EXIT_ZONE)
        return np.where(on, code, FOLLOW)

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

    def ego_frame(self):
        """(S, A) actor positions and velocities in the ego frame at scene time: x, y, vx, vy."""
        c, sn = np.cos(self.ego_yaw)[:, None], np.sin(self.ego_yaw)[:, None]
        dx, dy = self.ax - self.ego_x[:, None], self.ay - self.ego_y[:, None]
        rel = self.ayaw - self.ego_yaw[:, None]
        return dx * c + dy * sn, -dx * sn + dy * c, self.av * np.cos(rel), self.av * np.sin(rel)

    @property
    def perceived(self) -> np.ndarray:
        """(S, A) bool: actor present and inside the (weather-reduced) perception box."""
        rng = self.perception_range[:, None]
        fx, fy, _, _ = self.ego_frame()
        return (self.kind != NONE) & (fx <= rng) & (fx >= -PERCEPTION_BEHIND) & (np.abs(fy) <= PERCEPTION_LATERAL)

    def route_path(self) -> road.Path:
        """The path the route takes through the window, shape (S,) (cached; ``put`` clears it)."""
        cached = self.__dict__.get("_route_path")
        if cached is None:
            cached = road.junction_path(self.k_a, self.l_a, self.route_turn, self.k_c, self.l_c, self.x0, self.y0,
                                        self.th0, self.junction)
            self.__dict__["_route_path"] = cached
        return cached

    def branch_paths(self) -> tuple[road.Path, road.Path, road.Path]:
        """The window's path along each junction branch (STRAIGHT, LEFT, RIGHT), the next road the route's,
        shape (S,) each (cached; ``put`` clears it): ``road.excess_beyond``'s paths."""
        cached = self.__dict__.get("_branch_paths")
        if cached is None:
            cached = tuple(road.junction_path(self.k_a, self.l_a, turn, self.k_c, self.l_c, self.x0, self.y0, self.th0,
                                              self.junction) for turn in (road.STRAIGHT, road.LEFT, road.RIGHT))
            self.__dict__["_branch_paths"] = cached
        return cached

    # ---------------------------------------------------------------- JSON
    def light_now(self):
        """(state, elapsed [s]) of the ego approach's light at scene time t0."""
        return light_phase(self.light, self.light_elapsed, self.t0)

    def _signal_dict(self, i: int, junction: float, in_junction: bool, to_line: float, light, elapsed) -> dict:
        """The ``signal`` of scene ``i``'s JSON: the junction's light and stop sign are shown from
        JUNCTION_VISIBLE m (``junction`` [m] ahead) until the ego's front is 1 m past the line
        (``to_line`` [m]) or in the junction; a light without a junction always."""
        signal_on = bool(self.junction[i]) and not in_junction and to_line > -1.0 and junction <= JUNCTION_VISIBLE
        signal_on = signal_on or (bool(self.light[i] != NO_LIGHT) and not self.junction[i])
        return {"state": LIGHT_STATES[int(light)] if signal_on else "none",
                "elapsed_s": round(float(elapsed), 1) if signal_on else 0.0,
                "distance_m": round(junction, 1) if signal_on and (light != NO_LIGHT or self.stop_sign[i]) else None,
                "stop_sign": bool(self.stop_sign[i]) and signal_on}

    def to_dicts(self, yaw_rate: np.ndarray | None = None) -> list[dict]:
        """One scene dict per scene, DESIGN §6 (schema 1), perceived actors only, in the ego frame.

        ``road.in_junction`` is true while the ego overlaps the junction area, ``road.phase``
        names the drive phase (PHASES); ``road.curvature_change_m`` [m] / ``road.next_curvature``
        [1/m] say where along the route the curvature next changes and to what
        (``road.Path.curvature_change``; null when not within ROAD_LOOKAHEAD); ``yaw_rate``
        [rad/s] defaults to v·κ of the road."""
        seen = self.perceived
        rows = []
        cols = [np.round(a, 2).tolist() for a in self.ego_frame()]
        s_ego = self.ego_s
        ahead = self.junction_ahead(s_ego)
        in_j = self.in_junction_at(s_ego)
        phase = self.phase_at(s_ego)
        curv = self.route_path().curvature_at(s_ego)
        change_m, next_k = self.route_path().curvature_change(s_ego, ROAD_LOOKAHEAD)
        yaw_rate = self.ego_v * curv if yaw_rate is None else yaw_rate
        light, elapsed = self.light_now()
        to_line = self.l_a - s_ego - 0.5 * EGO_LENGTH
        for i in range(len(self)):
            actors = [{"id": int(j + 1), "kind": ACTOR_KINDS[int(self.kind[i, j])],
                       "x": cols[0][i][j], "y": cols[1][i][j], "vx": cols[2][i][j] + 0.0, "vy": cols[3][i][j] + 0.0}
                      for j in np.flatnonzero(seen[i])]
            junction = float(ahead[i])
            rows.append({
                "schema": SCHEMA_VERSION,
                "ego": {"speed": round(float(self.ego_v[i]), 2), "yaw_rate": round(float(yaw_rate[i]), 3),
                        "speed_limit": round(float(self.speed_limit[i]), 2)},
                "command": COMMANDS[int(self.command[i])],
                "road": {"junction_ahead_m": round(junction, 1) if junction <= JUNCTION_VISIBLE else None,
                         "in_junction": bool(in_j[i]),
                         "lanes_left_open": bool(self.lanes_left[i] > 0),
                         "lanes_right_open": bool(self.lanes_right[i] > 0),
                         "curvature": round(float(curv[i]), 4),
                         "curvature_change_m": round(float(change_m[i]), 1) if change_m[i] <= ROAD_LOOKAHEAD else None,
                         "next_curvature": round(float(next_k[i]), 4) if change_m[i] <= ROAD_LOOKAHEAD else None,
                         "phase": PHASES[int(phase[i])]},
                "signal": self._signal_dict(i, junction, bool(in_j[i]), float(to_line[i]), light[i], elapsed[i]),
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
    n = max(len(actors), 1)
    kind = np.full((1, n), NONE)
    cols = {k: np.zeros((1, n)) for k in ("ax", "ay", "ayaw", "av", "alength", "awidth", "av_des", "akappa")}
    idm = np.zeros((1, n), bool)
    obeys = np.zeros((1, n), bool)
    for j, a in enumerate(actors):
        k = ACTOR_KINDS.index(a["kind"])
        kind[0, j] = k
        length, width = ACTOR_SIZE[a["kind"]]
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
