"""Closed-loop drives along whole routes in the one world (DESIGN §8): the runs, their traffic, infractions.

    drive = RouteDrive(runs)                  # runs: [(route_cfg, seed)], route_cfg like pldpo's RouteConfig
    while not drive.done:
        drive.step(controls)                  # (B, 3) [steer (left +), throttle, brake]

B runs (route × repetition) are one ``world.World`` of B scenes with one candidate each: the
scene of run b is the window of its route around the ego (``towns.Route.window``: this
leg, its junction, the next road, in the town frame), and ``simulator.step`` moves the ego
(kinematic bicycle) and the traffic (IDM, lane keeping, lights, start triggers), the same
code a data-generation rollout runs.  What this module adds is the bookkeeping of a long
drive: moving the window on when the ego leaves a leg, spawning each leg's actors (IDM
traffic ahead in the ego lane and the other lanes of its direction, oncoming traffic in its own lane, cross traffic at the
junction that waits until the ego comes near and stops at its own light, pedestrians that
start crossing when the ego approaches, parked cars), removing actors left far behind, and
the infractions:

* collisions: the ego and actor rectangles overlap (``simulator.overlap``, the test the
  risk score uses); the actor is removed afterwards (one infraction per contact);
* red light: the ego's front crosses the stop line of its approach while the light is red;
* stop sign: it crosses a stop-sign line without having stood at it (``WorldState.stopped``);
* off route: the share of driven distance with |lateral offset| > OFF_ROUTE_M.

A run ends completed (route length reached on the route), blocked (v < 0.1 m/s for the
blocked time), deviating (|lateral| > deviation) or timed out.  ``RouteDrive.record`` keeps
the ego trajectory, actor tracks and every event for the route picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from data_gen.schema.vocab import COLLISION_INFRACTION
from data_gen.sim import road
from data_gen.sim.lights import CYCLE, light_at
from data_gen.sim.scenario import snapshot
from data_gen.sim.scene_batch import (
    ACTOR_KINDS,
    ACTOR_SIZE,
    EGO_LENGTH,
    GREEN,
    JUNCTION_EXIT_ZONE,
    LIGHT_CROSS,
    LIGHT_EGO,
    NO_LIGHT,
    NONE,
    PEDESTRIAN,
    RED,
    STATIC,
    VEHICLE,
    SceneBatch,
)
from data_gen.sim.simulator import (
    DT,
    EGO_MAX_ACCEL,
    EGO_MAX_BRAKE,
    MAX_STEER,
    TRAFFIC_EVERY,
    initial_state,
    overlap,
)
from data_gen.sim.towns import Route, TownFamily, build_route, get_town
from data_gen.sim.world import World

__all__ = ["WEATHER_PRESETS", "RouteDrive", "accel_steer_of_controls"]

WEATHER_PRESETS: dict[str, dict[str, float]] = {
    "clear": {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": 45.0},
    "rain": {"precipitation": 80.0, "fog_density": 10.0, "wetness": 80.0, "sun_altitude_deg": 30.0},
    "fog": {"precipitation": 0.0, "fog_density": 90.0, "wetness": 10.0, "sun_altitude_deg": 30.0},
    "night": {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": -30.0},
}
MAX_ACTORS = 24  # actor slots per run
LANE = road.LANE_WIDTH  # [m]
OFF_ROUTE_M = LANE  # [m] |lateral| beyond this counts as off-route driving
DESPAWN_M = 90.0  # [m] actors farther than this from the ego (and not ahead on its window) are removed
SPAWN_AHEAD_MIN = 25.0  # [m] traffic of the next leg spawns at least this far along it
PED_TRIGGER_S = (3.0, 4.5)  # [s] a waiting pedestrian starts crossing when the ego is this far at the speed limit
PED_SPEED = (1.0, 1.6)  # [m/s]
CROSS_TRIGGER = (45.0, 70.0)  # [m] cross traffic starts towards the junction when the ego is this close
CROSS_START = (22.0, 40.0)  # [m] from the junction centre where cross traffic waits
ONCOMING_AT_LEFT_TURN = 1.0  # expected oncoming cars from the opposite approach of a left turn (× density)
PARKED_OFFSET = 0.5 * LANE + road.SHOULDER + 1.2  # [m] right of the rightmost lane centre
RECORD_ACTORS_EVERY = 5  # steps between recorded actor positions
LOST_LANE_M = 3.0  # [m] lane traffic farther than this from its lane inside the window leaves the map


def accel_steer_of_controls(controls: np.ndarray, mu: np.ndarray):
    """(accel [m/s^2], wheel angle [rad]) of (B, 3) [steer (left +), throttle, brake] controls:
    a = throttle · EGO_MAX_ACCEL − brake · EGO_MAX_BRAKE · μ, δ = steer · MAX_STEER."""
    c = np.asarray(controls, dtype=float)
    steer = np.clip(c[:, 0], -1.0, 1.0) * MAX_STEER
    throttle, brake = np.clip(c[:, 1], 0.0, 1.0), np.clip(c[:, 2], 0.0, 1.0)
    return throttle * EGO_MAX_ACCEL - brake * EGO_MAX_BRAKE * mu, steer


@dataclass
class Event:
    """An infraction (kind = a Leaderboard infraction name) or another marker of a drive."""

    kind: str
    step: int
    x: float
    y: float
    detail: str = ""


@dataclass
class Record:
    """What a route picture needs (town frame)."""

    ego: list = field(default_factory=list)  # (x, y, v) per step
    actors: list = field(default_factory=list)  # (step, kind, x, y) every RECORD_ACTORS_EVERY steps
    events: list[Event] = field(default_factory=list)


@dataclass(frozen=True)
class _Leg:
    """Where the actors of leg ``index`` of a run spawn: its road (town frame) and the run's draws."""

    route: Route
    index: int
    cfg: object  # the run's route config (densities: ``vehicles_per_100m`` …, None = the town's)
    town: TownFamily
    rng: np.random.Generator  # the run's generator (its draw order fixes the actors)
    path: road.Path  # the leg's window
    lo: float  # [m] nothing spawns before this arc length
    l_a: float  # [m] approach length, to the junction entry
    line: tuple[float, float, float]  # (x, y, heading) at the junction entry (the stop line)
    lanes: int  # lanes per direction
    limit: float  # [m/s] speed limit
    k_a: float  # [1/m] approach curvature
    lit: bool  # the junction has a traffic light
    junction: bool
    left_turn: bool  # the route turns left at the junction

    @classmethod
    def of(cls, route: Route, leg: int, cfg, rng, ahead_of: float | None) -> _Leg:
        """Leg ``leg``; ``ahead_of`` [m]: arc length before which nothing spawns (None: SPAWN_AHEAD_MIN)."""
        w = route.window(leg)
        path = road.junction_path(**w)
        l_a = float(route.l_a[leg])
        junction = bool(route.junction[leg])
        return cls(route, leg, cfg, get_town(cfg.town), rng, path,
                   lo=SPAWN_AHEAD_MIN if ahead_of is None else ahead_of + SPAWN_AHEAD_MIN, l_a=l_a,
                   line=tuple(float(v) for v in path.pose(l_a)), lanes=int(route.lanes[leg]),
                   limit=float(route.speed_limit[leg]), k_a=float(w["k_a"]), lit=bool(route.has_light[leg]),
                   junction=junction, left_turn=junction and int(route.turn[leg]) == road.LEFT)

    def pose(self, s: float, lat: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length s [m] along the leg, lat [m] left of the ego lane centre."""
        x, y, th = (float(v) for v in self.path.pose(s))
        return x - lat * math.sin(th), y + lat * math.cos(th), th

    def count(self, per_100m: float) -> int:
        """A Poisson number of actors at ``per_100m`` over the spawn span (lo … the junction entry)."""
        return self.rng.poisson(per_100m * max(self.l_a - self.lo, 0.0) / 100.0)

    def density(self, name: str, default: float) -> float:
        """The run's density ``name`` [1/100 m]; ``default`` where the config lacks it or leaves it None."""
        value = getattr(self.cfg, name, None)
        return default if value is None else value


def _route_for(cfg) -> Route:
    town = get_town(cfg.town)
    n = 24
    route = build_route(town, cfg.index, num_segments=n)
    while route.length < cfg.length_m + 150.0 and n < 400:
        n *= 2
        route = build_route(town, cfg.index, num_segments=n)
    return route


class RouteDrive:
    """B closed-loop runs along routes in one world (see the module doc)."""

    def __init__(self, runs, *, dt: float = DT, blocked_time_s: float = 30.0, deviation_m: float = 10.0,
                 timeout_min_speed: float = 1.0, record: bool = False):
        if not runs:
            raise ValueError("RouteDrive needs at least one run")
        if abs(dt - DT) > 1e-12:
            raise ValueError(f"the world steps at dt = {DT} s (20 Hz); got dt = {dt}")
        self.runs = list(runs)
        self.B = B = len(self.runs)
        self.dt = DT
        self.blocked_time_s, self.deviation_m = blocked_time_s, deviation_m
        self.routes = [_route_for(cfg) for cfg, _ in self.runs]
        self.length = np.array([float(cfg.length_m) for cfg, _ in self.runs])
        self.rngs = [np.random.default_rng([int(cfg.seed), int(seed), 7]) for cfg, seed in self.runs]
        self.weather = [dict(WEATHER_PRESETS[cfg.weather]) for cfg, _ in self.runs]
        self.red_always = np.array([getattr(cfg, "lights", "cycle") == "red" for cfg, _ in self.runs])
        self.light_offset = [rng.uniform(0.0, CYCLE, len(r.k_a)) for rng, r in zip(self.rngs, self.routes)]
        self.leg = np.zeros(B, dtype=np.int64)
        scenes = self._windows(np.arange(B))
        self.world = World(scenes, initial_state(scenes, 1))
        for b in range(B):
            self._spawn(b, 0, ahead_of=0.0)
            self._spawn(b, 1, ahead_of=None)
        self.world.state = self._with_actors(self.world.state)
        self.timeout = self.length / timeout_min_speed + 30.0
        self.progress = np.zeros(B)
        self.driven = np.zeros(B)
        self.off_route = np.zeros(B)
        self.still_time = np.zeros(B)
        self.active = np.ones(B, dtype=bool)
        self.termination = ["completed"] * B
        self.steps = np.zeros(B, dtype=np.int64)
        self.events: list[list[Event]] = [[] for _ in range(B)]
        self.yaw_rate = np.zeros(B)
        self.crossed_line = np.zeros(B, dtype=bool)  # the current window's stop line is behind the front
        self.recording = record
        self.record = [Record() for _ in range(B)]
        self._update_route_coords()

    # ------------------------------------------------------------ windows and actors
    def _windows(self, runs) -> SceneBatch:
        """Empty-actor scenes of the current window of each run in ``runs``."""
        rows = []
        for b in runs:
            r, i = self.routes[b], int(self.leg[b])
            w = r.window(i)
            nxt = min(i + 1, len(r.k_a) - 1)
            wx = self.weather[b]
            lanes = int(r.lanes[i])
            lit = bool(r.has_light[i])
            rows.append(dict(
                route=self.runs[b][0].index, ego_v=0.0, speed_limit=float(r.speed_limit[i]), command=0, k_a=w["k_a"],
                l_a=w["l_a"], lanes_left=lanes - 1, lanes_right=0, oncoming_lanes=lanes, light=GREEN if lit else NO_LIGHT,
                light_elapsed=float(self.light_offset[b][i]) if lit else 0.0, precipitation=wx["precipitation"],
                fog=wx["fog_density"], wetness=wx["wetness"], sun_altitude=wx["sun_altitude_deg"], k_c=w["k_c"],
                l_c=w["l_c"], x0=w["x0"], y0=w["y0"], th0=w["th0"], junction=bool(w["has_junction"]),
                next_junction=bool(r.junction[nxt]) and nxt != i, stop_sign=bool(r.stop_sign[i]),
                route_turn=int(w["turn"]), route_s=float(r.s0[i]), t_junction=bool(r.t_junction[i])))
        n, a = len(rows), MAX_ACTORS
        col = lambda k, dt=float: np.array([row[k] for row in rows], dtype=dt)  # noqa: E731
        branches = np.zeros((n, 3), bool)
        j, t = col("junction", bool), col("t_junction", bool)
        branches[:, road.STRAIGHT] = ~j | ~t
        branches[:, road.LEFT] = j
        branches[:, road.RIGHT] = j
        zeros = lambda: np.zeros((n, a))  # noqa: E731
        scenes = SceneBatch(
            town=self.runs[0][0].town, route=col("route", int), ego_v=col("ego_v"), speed_limit=col("speed_limit"),
            command=col("command", int), k_a=col("k_a"), l_a=col("l_a"), branches=branches,
            lanes_left=col("lanes_left", int), lanes_right=col("lanes_right", int),
            oncoming_lanes=col("oncoming_lanes", int), light=col("light", int), light_elapsed=col("light_elapsed"),
            precipitation=col("precipitation"), fog=col("fog"), wetness=col("wetness"), sun_altitude=col("sun_altitude"),
            kind=np.full((n, a), NONE), ax=zeros(), ay=zeros(), ayaw=zeros(), av=zeros(), alength=zeros(),
            awidth=zeros(), idm=np.zeros((n, a), bool), av_des=zeros(), akappa=zeros(),
            obeys_light=np.zeros((n, a), bool), k_c=col("k_c"), l_c=col("l_c"), x0=col("x0"), y0=col("y0"),
            th0=col("th0"), junction=j, next_junction=col("next_junction", bool), stop_sign=col("stop_sign", bool),
            route_turn=col("route_turn", int), route_s=col("route_s"), aline_x=zeros(), aline_y=zeros(),
            alight=np.zeros((n, a), int), alane=np.full((n, a), np.nan), atrigger=zeros())
        for k, b in enumerate(runs):
            if self.red_always[b] and scenes.light[k] != NO_LIGHT:
                scenes.light[k], scenes.light_elapsed[k] = RED, 0.0
        return scenes

    def _free_slot(self, b: int) -> int | None:
        free = np.flatnonzero(self.world.scenes.kind[b] == NONE)
        return int(free[0]) if len(free) else None

    def _put(self, b, kind, x, y, yaw, v, v_des, *, idm=False, obey=False, line=(0.0, 0.0), light=0, lane=np.nan,
             trigger=0.0, kappa=0.0) -> None:
        k = self._free_slot(b)
        if k is None:
            return
        sc = self.world.scenes
        sc.kind[b, k] = kind
        sc.ax[b, k], sc.ay[b, k], sc.ayaw[b, k], sc.av[b, k], sc.av_des[b, k] = x, y, yaw, v, v_des
        sc.alength[b, k], sc.awidth[b, k] = ACTOR_SIZE[ACTOR_KINDS[kind]]
        sc.idm[b, k], sc.obeys_light[b, k] = idm, obey
        sc.aline_x[b, k], sc.aline_y[b, k], sc.alight[b, k] = line[0], line[1], light
        sc.alane[b, k], sc.atrigger[b, k], sc.akappa[b, k] = lane, trigger, kappa
        self._new_slots.append((b, k))

    def _spawn(self, b: int, leg: int, ahead_of: float | None) -> None:
        """Actors of route leg ``leg`` of run ``b`` (its road and junction), in the town frame.

        ``ahead_of``: arc length on the leg before which nothing spawns (None: SPAWN_AHEAD_MIN)."""
        if not hasattr(self, "_new_slots"):
            self._new_slots = []
        r = self.routes[b]
        if leg >= len(r.k_a):
            return
        site = _Leg.of(r, leg, self.runs[b][0], self.rngs[b], ahead_of)
        self._spawn_same_direction(b, site)
        self._spawn_oncoming(b, site)
        self._spawn_pedestrians(b, site)
        self._spawn_parked(b, site)
        if site.left_turn:
            self._spawn_left_turn_oncoming(b, site)
        if site.junction and site.rng.random() < min(1.0, 0.5 + 0.3 * site.town.traffic_density):
            self._spawn_cross_traffic(b, site)

    def _spawn_same_direction(self, b: int, site: _Leg) -> None:
        """IDM traffic ahead in the ego lane and the other lanes of its direction, stopping at their light;
        not beside the ego before a left turn (it turns from its right-hand lane, traffic beside it
        would cross its turn)."""
        rng, lx, ly = site.rng, site.line[0], site.line[1]
        for _ in range(site.count(site.density("vehicles_per_100m", site.town.traffic_density))):
            s = rng.uniform(site.lo, site.l_a)
            x, y, th = site.pose(s, 0.0)
            v = site.limit * rng.uniform(0.6, 0.9)
            self._put(b, VEHICLE, x, y, th, v, v, idm=True, obey=True, line=(lx, ly), lane=0.0, kappa=site.k_a)
        for lane in range(1, site.lanes if not site.left_turn else 1):
            for _ in range(site.count(site.density("vehicles_per_100m", site.town.traffic_density))):
                s = rng.uniform(site.lo, site.l_a)
                lat = LANE * lane
                x, y, th = site.pose(s, lat)
                line_x, line_y, _ = site.pose(site.l_a, lat)
                v = site.limit * rng.uniform(0.6, 0.95)
                self._put(b, VEHICLE, x, y, th, v, v, idm=True, obey=True, line=(line_x, line_y), lane=lat,
                          kappa=site.k_a)

    def _spawn_oncoming(self, b: int, site: _Leg) -> None:
        """Oncoming traffic in its own lane, towards the previous junction (the one the ego crosses
        before this leg), stopping at its light there: the ego approach's phase when the route goes
        straight (it is the opposite approach), the cross road's when the route turns (it comes from
        the side)."""
        r, leg, rng = site.route, site.index, site.rng
        onc_lat = LANE * site.lanes
        prev_lit = leg >= 1 and bool(r.has_light[leg - 1])
        onc_light = LIGHT_EGO if leg >= 1 and int(r.turn[leg - 1]) == road.STRAIGHT else LIGHT_CROSS
        onc_line = site.pose(1.0, onc_lat)[:2]
        for _ in range(site.count(site.density("oncoming_per_100m", site.town.traffic_density))):
            s = rng.uniform(site.lo, site.l_a)
            x, y, th = site.pose(s, onc_lat)
            v = site.limit * rng.uniform(0.7, 0.9)
            self._put(b, VEHICLE, x, y, th + math.pi, v, v, idm=True, lane=onc_lat, kappa=-site.k_a,
                      obey=prev_lit, line=onc_line, light=onc_light)

    def _spawn_pedestrians(self, b: int, site: _Leg) -> None:
        """Pedestrians waiting at either kerb; one starts crossing when the ego is PED_TRIGGER_S at the
        speed limit (plus its kerb offset) away."""
        rng, lo, lanes = site.rng, site.lo, site.lanes
        for _ in range(site.count(site.density("pedestrians_per_100m", site.town.pedestrian_density))):
            s = rng.uniform(lo, max(site.l_a - 3.0, lo + 1.0))
            right = rng.random() < 0.5
            kerb = -(0.5 * LANE + road.SHOULDER + 1.0) if right else LANE * (lanes - 0.5 + lanes) + road.SHOULDER + 1.0
            x, y, th = site.pose(s, kerb)
            walk = th + (math.pi / 2 if right else -math.pi / 2)
            trigger = site.limit * rng.uniform(*PED_TRIGGER_S) + abs(kerb)
            self._put(b, PEDESTRIAN, x, y, walk, 0.0, rng.uniform(*PED_SPEED), trigger=trigger)

    def _spawn_parked(self, b: int, site: _Leg) -> None:
        """Parked cars on the right shoulder, not within 15 m of the junction."""
        for _ in range(site.count(getattr(site.cfg, "parked_per_100m", 1.0))):
            s = site.rng.uniform(site.lo, max(site.l_a - 15.0, site.lo + 1.0))
            x, y, th = site.pose(s, -PARKED_OFFSET)
            self._put(b, STATIC, x, y, th, 0.0, 0.0)

    def _spawn_left_turn_oncoming(self, b: int, site: _Leg) -> None:
        """Before a left turn: oncoming traffic from the opposite approach, straight through the junction
        into the approach's oncoming lane (same light phase as the ego); the expert yields to it."""
        rng, (lx, ly, lth) = site.rng, site.line
        for _ in range(rng.poisson(ONCOMING_AT_LEFT_TURN * (0.5 + 0.5 * site.town.traffic_density))):
            c_, s_ = math.cos(lth), math.sin(lth)
            f, lat = road.JUNCTION_BOX + rng.uniform(*CROSS_START), LANE * site.lanes
            x, y = lx + f * c_ - lat * s_, ly + f * s_ + lat * c_
            f_line = road.JUNCTION_BOX + 1.0
            line = (lx + f_line * c_ - lat * s_, ly + f_line * s_ + lat * c_)
            v = site.limit * rng.uniform(0.6, 0.9)
            self._put(b, VEHICLE, x, y, lth + math.pi, 0.0, v, idm=True, obey=site.lit, line=line, light=LIGHT_EGO,
                      trigger=rng.uniform(*CROSS_TRIGGER))

    def _spawn_cross_traffic(self, b: int, site: _Leg) -> None:
        """Cross traffic at the junction from the right, the left or both: it waits out of sight and
        starts when the ego comes within CROSS_TRIGGER."""
        rng, (lx, ly, lth) = site.rng, site.line
        for from_right in ((True,), (False,), (True, False))[rng.integers(0, 3)]:
            x, y, yaw, line_x, line_y = (float(v) for v in road.cross_lane(lx, ly, lth, from_right,
                                                                           rng.uniform(*CROSS_START), site.lanes))
            v = site.limit * rng.uniform(0.6, 0.9)
            self._put(b, VEHICLE, x, y, yaw, 0.0, v, idm=True, obey=site.lit, line=(line_x, line_y),
                      light=LIGHT_CROSS, trigger=rng.uniform(*CROSS_TRIGGER))

    def _with_actors(self, st):
        """The state with the newly spawned slots set from their scene values."""
        sc = self.world.scenes
        for b, k in getattr(self, "_new_slots", []):
            st.ax[b, :, k], st.ay[b, :, k], st.ayaw[b, :, k] = sc.ax[b, k], sc.ay[b, k], sc.ayaw[b, k]
            st.av[b, :, k], st.ak[b, :, k] = sc.av[b, k], sc.akappa[b, k]
            st.act_a[b, :, k], st.started[b, :, k], st.held[b, :, k] = 0.0, sc.atrigger[b, k] <= 0.0, False
        self._new_slots = []
        return st

    def _next_leg(self, runs) -> None:
        """Move the window of ``runs`` to their next leg; spawn the leg after it; drop far actors."""
        sc, st = self.world.scenes, self.world.state
        self.leg[runs] += 1
        fresh = self._windows(runs)
        keep = {f: getattr(sc, f)[runs].copy() for f in ("kind", "ax", "ay", "ayaw", "av", "alength", "awidth", "idm",
                                                       "av_des", "akappa", "obeys_light", "aline_x", "aline_y",
                                                       "alight", "alane", "atrigger")}
        for f, v in keep.items():
            getattr(fresh, f)[:] = v
        sc.put(runs, fresh)
        st.stopped[runs] = False
        self.crossed_line[runs] = False
        path = sc.take(runs).route_path()
        lx, ly, lth = path.pose(sc.l_a[runs])
        for k, b in enumerate(runs):
            d = np.hypot(st.ax[b, 0] - st.ex[b, 0], st.ay[b, 0] - st.ey[b, 0])
            far = (sc.kind[b] != NONE) & (d > DESPAWN_M)
            sc.kind[b, far] = NONE
            # lane traffic of the ego's direction stops at the new junction's line, in its own lane
            heading = np.cos(st.ayaw[b, 0] - lth[k]) > 0.0  # the ego's direction (not oncoming traffic)
            lane = (sc.kind[b] != NONE) & np.isfinite(sc.alane[b]) & sc.obeys_light[b] & heading
            off = np.nan_to_num(sc.alane[b])
            sc.aline_x[b, lane] = (lx[k] - off * np.sin(lth[k]))[lane]
            sc.aline_y[b, lane] = (ly[k] + off * np.cos(lth[k]))[lane]
            self._spawn(int(b), int(self.leg[b]) + 1, ahead_of=None)
        self.world.state = self._with_actors(st)

    # ------------------------------------------------------------ route coordinates
    def _update_route_coords(self) -> None:
        sc, st = self.world.scenes, self.world.state
        s, lat = sc.route_path().project(st.ex[:, 0], st.ey[:, 0])
        self.es, self.ed = s, lat  # window arc length and lateral offset of the ego
        self.route_s = sc.route_s + s

    @property
    def ev(self) -> np.ndarray:
        return self.world.state.ev[:, 0]

    @property
    def mu(self) -> np.ndarray:
        return self.world.scenes.friction

    def route_info(self):
        """(command code, in_junction, junction_ahead_m) per run (scene_batch COMMANDS)."""
        sc = self.world.scenes
        return sc.command_at(self.es), sc.in_junction_at(self.es), sc.junction_ahead(self.es)

    # ------------------------------------------------------------ observation
    def snapshots(self) -> SceneBatch:
        """All runs as scenes at the current time (``scenario.snapshot``)."""
        return snapshot(self.world.scenes, self.world.state)

    def observe(self, b: int) -> dict:
        """The DESIGN §6 scene dict of run ``b`` now (ego frame, perception limited by weather)."""
        return self.observe_all([b])[0]

    def observe_all(self, runs) -> list[dict]:
        runs = np.asarray(runs, dtype=int)
        snap = snapshot(self.world.scenes.take(runs), self.world.state.take(runs))
        return snap.to_dicts(yaw_rate=self.yaw_rate[runs])

    def actors_ego_frame(self, b: int) -> list[tuple]:
        """Actors of run b as (x, y, vx, vy, half length, half width) in the ego frame (TTC monitor input)."""
        sc, st = self.world.scenes, self.world.state
        c, sn = math.cos(st.eyaw[b, 0]), math.sin(st.eyaw[b, 0])
        out = []
        for k in np.flatnonzero(sc.kind[b] != NONE):
            dx, dy = st.ax[b, 0, k] - st.ex[b, 0], st.ay[b, 0, k] - st.ey[b, 0]
            fx = dx * c + dy * sn
            if -10.0 <= fx <= 60.0:
                rel = st.ayaw[b, 0, k] - st.eyaw[b, 0]
                v = st.av[b, 0, k]
                out.append((fx, -dx * sn + dy * c, v * math.cos(rel), v * math.sin(rel), 0.5 * sc.alength[b, k],
                            0.5 * sc.awidth[b, k]))
        return out

    # ------------------------------------------------------------ stepping
    def step(self, controls: np.ndarray) -> None:
        """Advance every run one physics step under (B, 3) [steer (left +), throttle, brake]."""
        accel, steer = accel_steer_of_controls(controls, self.mu)
        self.step_accel(accel, steer)

    def step_accel(self, accel: np.ndarray, steer: np.ndarray) -> None:
        """Advance one step under (B,) acceleration [m/s^2] and wheel angle [rad] (inactive runs stand)."""
        sc = self.world.scenes
        old = self.world.state
        if self.red_always.any():  # test mode: these lights never leave red
            red = self.red_always & (sc.light == RED)
            sc.light_elapsed[red] = -old.t
        accel = np.where(self.active, accel, -EGO_MAX_BRAKE)[:, None]
        steer = np.where(self.active, steer, 0.0)[:, None]
        new = self.world.step(accel, steer)
        new.ev[~self.active] = 0.0
        self.yaw_rate = (new.eyaw[:, 0] - old.eyaw[:, 0]) / DT
        self.steps += self.active
        old_s = self.es
        self._update_route_coords()
        step_len = np.hypot(new.ex[:, 0] - old.ex[:, 0], new.ey[:, 0] - old.ey[:, 0])
        self.driven += step_len
        off = np.abs(self.ed) > OFF_ROUTE_M
        self.off_route += np.where(off, step_len, 0.0)
        self.progress = np.where(self.active & ~off, np.maximum(self.progress, np.minimum(self.route_s, self.length)),
                                 self.progress)
        if new.n % TRAFFIC_EVERY == 0:
            self._drop_lost_traffic()
        self._infractions(old_s, new)
        if self.recording:
            self._record(new)
        self._terminations()
        # window: past the junction's exit zone (or the end of a road without one) -> the next leg
        j_end = sc.l_a + np.where(sc.junction, sc.route_path().l_b + JUNCTION_EXIT_ZONE, 0.0)
        nxt = np.flatnonzero(self.active & (self.es > j_end))
        if len(nxt):
            self._next_leg(nxt)
            self._update_route_coords()

    def _drop_lost_traffic(self) -> None:
        """Lane traffic more than LOST_LANE_M off its lane inside the window (a car of another
        road that crossed the junction onto this one) leaves the map: it drives off on a road the
        window does not model, and must not wander into the ego's lanes."""
        sc, st = self.world.scenes, self.world.state
        follow = (sc.kind != NONE) & np.isfinite(sc.alane) & sc.idm
        i_b, i_a = np.nonzero(follow)
        if not len(i_b):
            return
        path = sc.route_path()[i_b]
        s, lat = path.project(st.ax[i_b, 0, i_a], st.ay[i_b, 0, i_a])
        inside = (s > 0.5) & (s < path.l_a + path.l_b + path.l_c)
        lost = inside & (np.abs(lat - sc.alane[i_b, i_a]) > LOST_LANE_M)
        sc.kind[i_b[lost], i_a[lost]] = NONE

    def _infractions(self, old_s, st) -> None:
        sc = self.world.scenes
        hit = overlap(sc, st)[:, 0] & self.active[:, None]
        for b, k in zip(*np.nonzero(hit)):
            kind = COLLISION_INFRACTION[ACTOR_KINDS[int(sc.kind[b, k])]]
            self._event(b, kind, f"actor {k}")
            sc.kind[b, k] = NONE
        front_old, front_new = old_s + 0.5 * EGO_LENGTH, self.es + 0.5 * EGO_LENGTH
        crossed = (sc.junction & ~self.crossed_line & (front_old < sc.l_a) & (front_new >= sc.l_a) & self.active
                   & (np.abs(self.ed) < 3.0))
        light = light_at(sc.light, sc.light_elapsed, sc.t0 + st.t)
        for b in np.flatnonzero(crossed & (light == RED)):
            self._event(b, "red_light", f"junction at {self.routes[b].s0[self.leg[b]] + sc.l_a[b]:.0f} m")
        for b in np.flatnonzero(crossed & sc.stop_sign & ~st.stopped[:, 0]):
            self._event(b, "stop_sign", f"junction at {self.routes[b].s0[self.leg[b]] + sc.l_a[b]:.0f} m")
        self.crossed_line |= crossed

    def _event(self, b: int, kind: str, detail: str = "") -> None:
        st = self.world.state
        self.events[b].append(Event(kind, int(self.steps[b]), float(st.ex[b, 0]), float(st.ey[b, 0]), detail))

    def mark(self, b: int, kind: str, detail: str = "") -> None:
        """Record a non-infraction marker (e.g. a supervisor takeover) at the ego's position."""
        if self.recording:
            st = self.world.state
            self.record[b].events.append(Event(kind, int(self.steps[b]), float(st.ex[b, 0]), float(st.ey[b, 0]),
                                               detail))

    def _record(self, st) -> None:
        sc = self.world.scenes
        for b in np.flatnonzero(self.active):
            self.record[b].ego.append((float(st.ex[b, 0]), float(st.ey[b, 0]), float(st.ev[b, 0])))
            if self.steps[b] % RECORD_ACTORS_EVERY == 0:
                for k in np.flatnonzero(sc.kind[b] != NONE):
                    self.record[b].actors.append((int(self.steps[b]), int(sc.kind[b, k]), int(k),
                                                  float(st.ax[b, 0, k]), float(st.ay[b, 0, k])))

    def _terminations(self) -> None:
        self.still_time = np.where(self.ev < 0.1, self.still_time + DT, 0.0)
        t = self.world.state.t
        for b in np.flatnonzero(self.active):
            if self.route_s[b] >= self.length[b] - 1.0 and abs(self.ed[b]) <= OFF_ROUTE_M:
                self.end(b, "completed")
            elif abs(self.ed[b]) > self.deviation_m:
                self.end(b, "route_deviation")
            elif self.still_time[b] >= self.blocked_time_s:
                self.end(b, "blocked")
            elif t >= self.timeout[b] - 1e-9:
                self.end(b, "timeout")

    def end(self, b: int, reason: str) -> None:
        self.active[b] = False
        self.termination[b] = reason
        if reason == "completed":
            self.progress[b] = self.length[b]
        self.world.state.ev[b] = 0.0

    @property
    def done(self) -> bool:
        return not self.active.any()

    def infractions(self, b: int) -> list[Event]:
        """The infraction events of run ``b`` (Leaderboard names in ``kind``)."""
        return list(self.events[b])

    def route_centreline(self, b: int, spacing: float = 1.0) -> np.ndarray:
        """(N, 3) town-frame centre line of run b's route up to its length (+ 20 m)."""
        line = self.routes[b].centreline(spacing)
        return line[: int((self.length[b] + 20.0) / spacing)]
