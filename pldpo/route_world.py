"""The route-level world of the closed-loop evaluation (DESIGN §8): physics, actors, scoring.

    from pldpo.route_world import RouteWorld
    world = RouteWorld(suite, [(route, route.seed)])    # suite: pldpo.closed_loop.EvalSuite
    while not world.done:
        world.step(agent.controls(world))               # (B, 3) [steer (left +), throttle, brake]

**World.** :class:`RouteWorld` drives B runs (route × repetition) side by side as numpy
arrays. Geometry is the town's route centre line (``data_gen.towns.Route.centreline``, 1 m
spacing, cut to the route length); the ego is the simulator's kinematic bicycle
(``data_gen.simulator`` constants: wheelbase, steering lock, accel/brake limits, friction
μ = 1 − 0.4·wetness) at 20 Hz. Actors live in route coordinates (arc length s, lateral
offset d, left +): same-lane vehicles (IDM, ``data_gen.simulator.idm_accel``, stop at
non-green lights), oncoming vehicles in the left lane, pedestrians that cross the road
when the ego comes within ``PED_TRIGGER`` m, parked cars on the right shoulder. Lit
junctions cycle green 12 s → yellow 3 s → red 15 s (``data_gen.scenario``) from a seeded
offset. A collided actor is removed (one infraction per contact). A route that crosses
itself does so on a bridge: actors more than ``SAME_LEVEL_M`` away along the route are
neither perceived nor hit. ``observe(b)`` returns the
DESIGN §6 scene dict of run b (ego frame, perception range reduced by fog and night).
:data:`WEATHER_PRESETS` are the four weather presets a route can name;
:func:`controls_from_accel` turns an acceleration and a wheel angle into the world's
(steer, throttle, brake) controls (the inverse of :meth:`RouteWorld.step`'s actuators).

**Scoring.** Route completion = the furthest arc length reached on the route; a red light
is run when the ego's front crosses a stop line while the light is red; off-route driving
(|d| > ``OFF_ROUTE_M``) counts towards the off-route share; a run ends when completed,
blocked (v < 0.1 m/s for ``blocked_time_s``), deviating (|d| > ``deviation_m``) or timed out.
Scores: ``pldpo.leaderboard``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from data_gen import road
from data_gen.scenario import GREEN_TIME, RED_TIME, YELLOW_TIME
from data_gen.scene_batch import EGO_LENGTH, EGO_WIDTH, GREEN, RED, YELLOW
from data_gen.simulator import (
    EGO_MAX_ACCEL,
    EGO_MAX_BRAKE,
    MAX_STEER,
    WHEELBASE,
    G,
    WorldState,
    idm_accel,
)
from data_gen.towns import build_route, get_town
from pldpo.leaderboard import COLLISION_BY_KIND, Infraction, RouteResult, score_route
from pldpo.safety import ACTOR_HALF_EXTENT

if TYPE_CHECKING:  # annotations only: pldpo.closed_loop imports this module
    from pldpo.closed_loop import EvalSuite, RouteConfig

__all__ = ["WEATHER_PRESETS", "RouteWorld", "controls_from_accel"]

# ---------------------------------------------------------------- constants
WEATHER_PRESETS: dict[str, dict[str, float]] = {
    "clear": {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": 45.0},
    "rain": {"precipitation": 80.0, "fog_density": 10.0, "wetness": 80.0, "sun_altitude_deg": 30.0},
    "fog": {"precipitation": 0.0, "fog_density": 90.0, "wetness": 10.0, "sun_altitude_deg": 30.0},
    "night": {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": -30.0},
}
SPACING = 1.0  # [m] centre-line sample spacing
ROUTE_MARGIN = 80.0  # [m] centre line kept beyond the route end (look-ahead, traffic)
LANE = road.LANE_WIDTH  # [m]
ONCOMING_D = LANE  # [m] lateral offset of the oncoming lane centre (left of the ego lane)
PARKED_D = -(0.5 * LANE + 1.3)  # [m] lateral offset of cars parked on the right shoulder
PED_SIDEWALK = 0.5 * LANE + 3.0  # [m] |d| of a waiting pedestrian (right kerb; left: + a lane)
PED_TRIGGER = 25.0  # [m] a pedestrian starts crossing when the ego is this close (plus a random 0-10 m)
PED_SPEED = (1.0, 1.6)  # [m/s] walking speed range
PED_WAIT_MARGIN = 1.5  # [m] a pedestrian waits while the ego covers its crossing ± this
COMMAND_DISTANCE = 40.0  # [m] the turn command is given this far before a junction
JUNCTION_VISIBLE = 100.0  # [m] junction_ahead_m is null beyond this
SIGNAL_VISIBLE = 50.0  # [m] a light farther than this is not reported
PERCEPTION_FORWARD = 50.0  # [m] clear day; × (1 − 0.5 fog/100), × 0.7 at night
PERCEPTION_SIDE = 15.0  # [m] lateral and rear range
OFF_ROUTE_M = LANE  # [m] |d| beyond this counts as off-route driving
SAME_LEVEL_M = 70.0  # [m] actors farther along the route than this are on another level (a route that
#                      crosses itself passes over a bridge): never seen, never hit
DISC_R_CAR = 1.0  # [m] radius of each of the three discs of a car footprint
DISC_OFFSET_CAR = 1.5  # [m] disc centres at 0, ±this along the heading
DISC_R_PED = 0.35  # [m] pedestrian footprint radius
# IDM limits of the world's traffic, shared with pldpo.agents.ExpertAgent
EXPERT_ACCEL = 1.5  # [m/s^2] IDM maximum acceleration
EXPERT_BRAKE = 2.5  # [m/s^2] IDM comfortable deceleration
CORRIDOR = 0.5 * EGO_WIDTH + 1.0  # [m] half width of the ego's swept corridor with clearance

VEHICLE, PEDESTRIAN, STATIC = 0, 1, 2
KIND_NAMES = ("vehicle", "pedestrian", "static")
TURN_COMMAND = {road.STRAIGHT: "straight", road.LEFT: "left", road.RIGHT: "right"}


# ---------------------------------------------------------------- world
def _segment_lengths(route) -> np.ndarray:
    """Arc length of each segment as ``Route.centreline`` draws it (junctions: the turn arc / box)."""
    out = []
    for kind, length, turn in zip(route.kind, route.length, route.turn):
        if kind >= 2:  # junction4 / tjunction
            length = float(road.junction_path(0.0, 0.0, turn).l_b)
        out.append(float(length))
    return np.array(out)


def _route_geometry(cfg: RouteConfig):
    """Centre line (N, 3), arc length (N,), speed limit (N,), curvature (N,), junction table."""
    town = get_town(cfg.town)
    need = cfg.length_m + ROUTE_MARGIN
    n_seg = 24
    route = build_route(town, cfg.index, num_segments=n_seg)
    while _segment_lengths(route).sum() < need and n_seg < 400:
        n_seg *= 2
        route = build_route(town, cfg.index, num_segments=n_seg)
    poses = route.centreline(SPACING)
    counts = [len(np.arange(0.0, L, SPACING)) for L in _segment_lengths(route)]
    seg_of = np.repeat(np.arange(len(counts)), counts)
    ds = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
    s = np.concatenate([[0.0], np.cumsum(ds)])
    keep = s <= need
    poses, seg_of, s = poses[keep], seg_of[keep], s[keep]
    heading = np.unwrap(poses[:, 2])
    curv = np.gradient(heading, s)
    limit = route.speed_limit[seg_of]
    junctions = []
    for j in np.unique(seg_of):
        if route.kind[j] >= 2:
            idx = np.nonzero(seg_of == j)[0]
            s0, s1 = float(s[idx[0]]), float(s[idx[-1]])
            if s0 < cfg.length_m:
                junctions.append((s0, s1, int(route.turn[j]), bool(route.has_light[j])))
    return poses, s, limit, curv, junctions


def _interp_index(s_arr: np.ndarray, n: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(B, A) index into each run's padded arc-length row of the sample at or below s."""
    out = np.empty(s.shape, dtype=np.int64)
    for b in range(s.shape[0]):
        out[b] = np.clip(np.searchsorted(s_arr[b, :n[b]], s[b], side="right") - 1, 0, n[b] - 1)
    return out


class RouteWorld:
    """B closed-loop runs stepped together (see the module doc)."""

    def __init__(self, suite: EvalSuite, runs: Sequence[tuple[RouteConfig, int]]):
        if not runs:
            raise ValueError("RouteWorld needs at least one run")
        self.suite = suite
        self.runs = list(runs)
        self.B = B = len(runs)
        geo = [_route_geometry(cfg) for cfg, _ in runs]
        n = np.array([len(g[1]) for g in geo])
        N = int(n.max())
        self.n = n
        pad = lambda a, val=None: np.array([np.concatenate([x, np.full(N - len(x), x[-1] if val is None else val)])  # noqa: E731
                                           for x in a])
        self.cx = pad([g[0][:, 0] for g in geo])
        self.cy = pad([g[0][:, 1] for g in geo])
        self.cth = pad([np.unwrap(g[0][:, 2]) for g in geo])
        # extend padded arc length linearly so lookups past the end stay monotonic
        self.cs = np.array([np.concatenate([g[1], g[1][-1] + SPACING * np.arange(1, N - len(g[1]) + 1)]) for g in geo])
        for b in range(B):  # padded points continue straight
            k = np.arange(1, N - n[b] + 1) * SPACING
            self.cx[b, n[b]:] = geo[b][0][-1, 0] + k * np.cos(geo[b][0][-1, 2])
            self.cy[b, n[b]:] = geo[b][0][-1, 1] + k * np.sin(geo[b][0][-1, 2])
        self.limit = pad([g[2] for g in geo])
        self.curv = pad([g[3] for g in geo], 0.0)
        self.length = np.array([cfg.length_m for cfg, _ in runs])
        self.weather = [dict(WEATHER_PRESETS[cfg.weather]) for cfg, _ in runs]
        self.mu = np.array([1.0 - 0.4 * w["wetness"] / 100.0 for w in self.weather])
        self.perception = np.array([PERCEPTION_FORWARD * (1.0 - 0.5 * w["fog_density"] / 100.0)
                                    * (0.7 if w["sun_altitude_deg"] < 0 else 1.0) for w in self.weather])
        # junction table, padded: (B, J)
        J = max(1, max(len(g[4]) for g in geo))
        self.j_s0 = np.full((B, J), np.inf)
        self.j_s1 = np.full((B, J), np.inf)
        self.j_turn = np.zeros((B, J), dtype=np.int64)
        self.j_light = np.zeros((B, J), dtype=bool)
        self.j_offset = np.zeros((B, J))
        self.j_red_always = np.array([cfg.lights == "red" for cfg, _ in runs])
        rngs = [np.random.default_rng([cfg.seed, seed, 7]) for cfg, seed in runs]
        for b, g in enumerate(geo):
            for j, (s0, s1, turn, lit) in enumerate(g[4]):
                self.j_s0[b, j], self.j_s1[b, j], self.j_turn[b, j], self.j_light[b, j] = s0, s1, turn, lit
                self.j_offset[b, j] = rngs[b].uniform(0.0, GREEN_TIME + YELLOW_TIME + RED_TIME)
        self.j_run = np.zeros((B, J), dtype=bool)  # red light already counted
        self._spawn(rngs)
        # ego at the route start, at rest
        self.t = 0.0
        self.ex, self.ey = self.cx[:, 0].copy(), self.cy[:, 0].copy()
        self.eyaw, self.ev = self.cth[:, 0].copy(), np.zeros(B)
        self.ea = np.zeros(B)
        self.yaw_rate = np.zeros(B)
        self.ei = np.zeros(B, dtype=np.int64)  # nearest centre-line index
        self.es, self.ed = np.zeros(B), np.zeros(B)  # route coordinates of the ego
        self.progress = np.zeros(B)  # furthest arc length reached on the route [m]
        self.driven = np.zeros(B)
        self.off_route = np.zeros(B)
        self.still_time = np.zeros(B)
        self.active = np.ones(B, dtype=bool)
        self.termination = ["completed"] * B
        self.steps = np.zeros(B, dtype=np.int64)
        self.infractions: list[list[Infraction]] = [[] for _ in range(B)]
        self.timeout = self.length / suite.timeout_min_speed + 30.0
        self._update_route_coords()

    # ------------------------------------------------------------ actors
    def _spawn(self, rngs) -> None:
        lists = []
        for (cfg, _), rng, L in zip(self.runs, rngs, self.length):
            town = get_town(cfg.town)
            dens_v = town.traffic_density if cfg.vehicles_per_100m is None else cfg.vehicles_per_100m
            dens_o = town.traffic_density if cfg.oncoming_per_100m is None else cfg.oncoming_per_100m
            dens_p = town.pedestrian_density if cfg.pedestrians_per_100m is None else cfg.pedestrians_per_100m
            actors = []  # (kind, s, d, v, v_des, direction, vd, trigger_s)
            for _ in range(rng.poisson(dens_v * L / 100.0)):
                actors.append((VEHICLE, rng.uniform(25.0, L + 40.0), 0.0, 0.0, rng.uniform(0.7, 1.0), 1, 0.0, -1.0))
            for _ in range(rng.poisson(dens_o * L / 100.0)):
                actors.append((VEHICLE, rng.uniform(40.0, L + 60.0), ONCOMING_D, 0.0, rng.uniform(0.7, 0.9), -1, 0.0,
                               -1.0))
            for _ in range(rng.poisson(dens_p * L / 100.0)):
                side = rng.choice([-1.0, 1.0])
                d0 = -PED_SIDEWALK if side < 0 else PED_SIDEWALK + LANE
                s_p = rng.uniform(30.0, max(31.0, L - 10.0))
                actors.append((PEDESTRIAN, s_p, d0, 0.0, rng.uniform(*PED_SPEED), 0, -side,
                               s_p - PED_TRIGGER - rng.uniform(0.0, 10.0)))
            for _ in range(rng.poisson(cfg.parked_per_100m * L / 100.0)):
                actors.append((STATIC, rng.uniform(15.0, L), PARKED_D, 0.0, 0.0, 1, 0.0, -1.0))
            lists.append(actors)
        A = max(1, max(len(a) for a in lists))
        B = self.B
        self.kind = np.full((B, A), -1, dtype=np.int64)
        self.as_, self.ad, self.av = np.zeros((B, A)), np.zeros((B, A)), np.zeros((B, A))
        self.av_des, self.adir = np.zeros((B, A)), np.zeros((B, A))
        self.ped_vd, self.ped_trigger = np.zeros((B, A)), np.full((B, A), np.inf)
        self.walking = np.zeros((B, A), dtype=bool)
        for b, actors in enumerate(lists):
            for k, (kind, s, d, _v, vdes, direction, vd, trig) in enumerate(actors):
                self.kind[b, k], self.as_[b, k], self.ad[b, k] = kind, s, d
                self.adir[b, k] = direction
                self.ped_vd[b, k] = vd
                if kind == PEDESTRIAN:
                    self.av_des[b, k] = vdes  # walking speed
                    self.ped_trigger[b, k] = trig
                elif kind == VEHICLE:
                    i = min(int(s / SPACING), self.n[b] - 1)
                    self.av_des[b, k] = vdes * self.limit[b, i]
                    self.av[b, k] = self.av_des[b, k]
        self.alive = self.kind >= 0

    def _actor_world(self):
        """(B, A) world x, y, heading, velocity components of every actor."""
        idx = _interp_index(self.cs, self.n, self.as_)
        s0 = np.take_along_axis(self.cs, idx, 1)
        x0, y0 = np.take_along_axis(self.cx, idx, 1), np.take_along_axis(self.cy, idx, 1)
        th = np.take_along_axis(self.cth, idx, 1)
        f = self.as_ - s0
        c, sn = np.cos(th), np.sin(th)
        x = x0 + f * c - self.ad * sn
        y = y0 + f * sn + self.ad * c
        ped = self.kind == PEDESTRIAN
        vd = np.where(ped & self.walking, self.ped_vd * self.av_des, 0.0)
        vs = np.where(ped, 0.0, self.adir * self.av)
        vx, vy = vs * c - vd * sn, vs * sn + vd * c
        heading = np.where(self.adir < 0, th + np.pi, np.where(ped, th + np.sign(self.ped_vd) * np.pi / 2, th))
        return x, y, heading, vx, vy

    # ------------------------------------------------------------ lights and route info
    def light_state(self) -> np.ndarray:
        """(B, J) light code (data_gen.scene_batch GREEN / YELLOW / RED; 0 = no light)."""
        cycle = GREEN_TIME + YELLOW_TIME + RED_TIME
        phase = np.mod(self.t + self.j_offset, cycle)
        state = np.where(phase < GREEN_TIME, GREEN, np.where(phase < GREEN_TIME + YELLOW_TIME, YELLOW, RED))
        state = np.where(self.j_red_always[:, None], RED, state)
        return np.where(self.j_light, state, 0)

    def light_elapsed(self) -> np.ndarray:
        cycle = GREEN_TIME + YELLOW_TIME + RED_TIME
        phase = np.mod(self.t + self.j_offset, cycle)
        el = np.where(phase < GREEN_TIME, phase, np.where(phase < GREEN_TIME + YELLOW_TIME, phase - GREEN_TIME,
                                                          phase - GREEN_TIME - YELLOW_TIME))
        return np.where(self.j_red_always[:, None], self.t, el)

    def _update_route_coords(self) -> None:
        W = 40
        base = np.clip(self.ei - 5, 0, None)
        idx = np.minimum(base[:, None] + np.arange(W)[None, :], (self.n - 1)[:, None])  # (B, W)
        px = np.take_along_axis(self.cx, idx, 1)
        py = np.take_along_axis(self.cy, idx, 1)
        k = np.argmin((px - self.ex[:, None]) ** 2 + (py - self.ey[:, None]) ** 2, axis=1)
        i = idx[np.arange(self.B), k]
        self.ei = i
        th = self.cth[np.arange(self.B), i]
        dx, dy = self.ex - self.cx[np.arange(self.B), i], self.ey - self.cy[np.arange(self.B), i]
        self.es = self.cs[np.arange(self.B), i] + dx * np.cos(th) + dy * np.sin(th)
        self.ed = -dx * np.sin(th) + dy * np.cos(th)

    def route_info(self):
        """(command code, in_junction, junction_ahead_m, next junction index) per run."""
        ahead = self.j_s0 - self.es[:, None]  # (B, J)
        inside = (self.es[:, None] >= self.j_s0) & (self.es[:, None] <= self.j_s1)
        in_j = inside.any(axis=1)
        future = np.where(ahead > 0, ahead, np.inf)
        nxt = np.argmin(future, axis=1)
        dist = future[np.arange(self.B), nxt]
        cur = np.argmax(inside, axis=1)
        j_cmd = np.where(in_j, cur, nxt)
        turn = self.j_turn[np.arange(self.B), j_cmd]
        has_cmd = in_j | (dist <= COMMAND_DISTANCE)
        command = np.where(has_cmd, turn, -1)  # -1 = follow
        return command, in_j, dist, nxt

    def command_name(self, code: int) -> str:
        return "follow" if code < 0 else TURN_COMMAND[int(code)]

    # ------------------------------------------------------------ observation (DESIGN §6 scene dict)
    def observe(self, b: int) -> dict:
        """The scene dict of run ``b`` at the current time (ego frame, perception limited by weather)."""
        command, in_j, dist, nxt = self.route_info()
        i = int(self.ei[b])
        x, y, _, vx, vy = (a[b] for a in self._actor_world())
        c, sn = math.cos(self.eyaw[b]), math.sin(self.eyaw[b])
        actors = []
        for k in np.nonzero(self.alive[b] & (np.abs(self.as_[b] - self.es[b]) < SAME_LEVEL_M))[0]:
            dx, dy = x[k] - self.ex[b], y[k] - self.ey[b]
            fx, fy = dx * c + dy * sn, -dx * sn + dy * c
            if not (-PERCEPTION_SIDE <= fx <= self.perception[b] and abs(fy) <= PERCEPTION_SIDE):
                continue
            actors.append({"id": int(k), "kind": KIND_NAMES[self.kind[b, k]], "x": round(float(fx), 2),
                           "y": round(float(fy), 2), "vx": round(float(vx[k] * c + vy[k] * sn), 2),
                           "vy": round(float(-vx[k] * sn + vy[k] * c), 2)})
        light = self.light_state()[b]
        j = int(nxt[b])
        d_line = float(self.j_s0[b, j] - self.es[b] - 0.5 * EGO_LENGTH)
        if np.isfinite(d_line) and self.j_light[b, j] and d_line <= SIGNAL_VISIBLE and not in_j[b]:
            state = {GREEN: "green", YELLOW: "yellow", RED: "red"}[int(light[j])]
            signal = {"state": state, "elapsed_s": round(float(self.light_elapsed()[b, j]), 1),
                      "distance_m": round(max(d_line, 0.0), 1), "stop_sign": False}
        else:
            signal = {"state": "none", "elapsed_s": None, "distance_m": None, "stop_sign": False}
        ja = float(dist[b])
        return {
            "schema": 1,
            "ego": {"speed": round(float(self.ev[b]), 2), "yaw_rate": round(float(self.yaw_rate[b]), 3),
                    "speed_limit": round(float(self.limit[b, i]), 2)},
            "command": self.command_name(command[b]),
            "road": {"junction_ahead_m": round(ja, 1) if ja <= JUNCTION_VISIBLE else None,
                     "in_junction": bool(in_j[b]), "lanes_left_open": False, "lanes_right_open": False,
                     "curvature": round(float(self.curv[b, i]), 4)},
            "signal": signal,
            "weather": dict(self.weather[b]),
            "actors": actors,
        }

    def actors_ego_frame(self, b: int) -> list[tuple]:
        """Alive actors of run b as (x, y, vx, vy, radius) in the ego frame (TTC monitor input)."""
        x, y, _, vx, vy = (a[b] for a in self._actor_world())
        c, sn = math.cos(self.eyaw[b]), math.sin(self.eyaw[b])
        out = []
        for k in np.nonzero(self.alive[b] & (np.abs(self.as_[b] - self.es[b]) < SAME_LEVEL_M))[0]:
            dx, dy = x[k] - self.ex[b], y[k] - self.ey[b]
            fx = dx * c + dy * sn
            if -10.0 <= fx <= 60.0:
                r, ry = ACTOR_HALF_EXTENT[KIND_NAMES[self.kind[b, k]]]
                out.append((fx, -dx * sn + dy * c, vx[k] * c + vy[k] * sn, -vx[k] * sn + vy[k] * c, r, ry))
        return out

    # ------------------------------------------------------------ dynamics
    def _actor_step(self, dt: float) -> None:
        veh = (self.kind == VEHICLE) & self.alive
        same = veh & (self.adir > 0)
        # IDM for same-lane vehicles: leaders = other same-lane vehicles, the ego, stop lines
        s_other = np.where(same, self.as_, np.inf)  # (B, A)
        gap = s_other[:, None, :] - self.as_[:, :, None] - EGO_LENGTH  # (B, A, A) bumper gap
        gap = np.where(gap > -EGO_LENGTH + 0.1, np.maximum(gap, 0.1), np.inf)
        A = self.kind.shape[1]
        gap[:, np.arange(A), np.arange(A)] = np.inf
        lead = np.argmin(gap, axis=2)
        g = np.take_along_axis(gap, lead[..., None], 2)[..., 0]
        vl = np.take_along_axis(self.av, lead, 1)
        ego_gap = self.es[:, None] - self.as_ - EGO_LENGTH
        use_ego = (ego_gap > -EGO_LENGTH + 0.1) & (ego_gap < g) & self.active[:, None]
        g = np.where(use_ego, np.maximum(ego_gap, 0.1), g)
        vl = np.where(use_ego, self.ev[:, None], vl)
        light = self.light_state()  # (B, J)
        line = self.j_s0[:, None, :] - self.as_[:, :, None] - 0.5 * EGO_LENGTH  # (B, A, J)
        stoppable = (self.av ** 2 / (2 * EXPERT_BRAKE))[..., None] < line
        stop = (light[:, None, :] == RED) | ((light[:, None, :] == YELLOW) & stoppable)
        line = np.where(stop & (line > -0.5) & self.j_light[:, None, :], np.maximum(line + 1.0, 0.1), np.inf)
        lg = line.min(axis=2)
        use_line = lg < g
        g, vl = np.where(use_line, lg, g), np.where(use_line, 0.0, vl)
        a = idm_accel(self.av, self.av_des, g, np.where(np.isfinite(g), vl, self.av))
        a = np.clip(a, -7.0 * self.mu[:, None], EXPERT_ACCEL)
        v_new = np.where(same, np.maximum(self.av + a * dt, 0.0), self.av)
        self.as_ = self.as_ + np.where(veh, self.adir * 0.5 * (self.av + v_new) * dt, 0.0)
        self.av = v_new
        # pedestrians: start when the ego approaches, walk across, stop on the far side
        ped = (self.kind == PEDESTRIAN) & self.alive
        self.walking |= ped & (self.es[:, None] >= self.ped_trigger)
        far = np.where(self.ped_vd > 0, PED_SIDEWALK + LANE, -PED_SIDEWALK)
        moving = self.walking & ped & (np.sign(far - self.ad) == np.sign(self.ped_vd))
        # a pedestrian does not walk into a car standing on its crossing: it waits at the corridor edge
        on_crossing = np.abs(self.as_ - self.es[:, None]) < 0.5 * EGO_LENGTH + PED_WAIT_MARGIN
        d_next = self.ad + self.ped_vd * self.av_des * dt - self.ed[:, None]
        waits = on_crossing & (np.abs(self.ad - self.ed[:, None]) > CORRIDOR) & (np.abs(d_next) <= CORRIDOR)
        self.ad = self.ad + np.where(moving & ~waits, self.ped_vd * self.av_des * dt, 0.0)
        self.walking &= moving
        # traffic leaving the map disappears
        self.alive &= ~(veh & ((self.as_ < -30.0) | (self.as_ > self.length[:, None] + ROUTE_MARGIN - 5.0)))

    def _collisions(self) -> None:
        x, y, heading, _, _ = self._actor_world()
        off = np.array([-DISC_OFFSET_CAR, 0.0, DISC_OFFSET_CAR])
        ex = self.ex[:, None] + off[None, :] * np.cos(self.eyaw)[:, None]  # (B, 3)
        ey = self.ey[:, None] + off[None, :] * np.sin(self.eyaw)[:, None]
        ped = self.kind == PEDESTRIAN
        aoff = np.where(ped[..., None], 0.0, off[None, None, :])  # (B, A, 3)
        axd = x[..., None] + aoff * np.cos(heading)[..., None]
        ayd = y[..., None] + aoff * np.sin(heading)[..., None]
        r = np.where(ped, DISC_R_PED, DISC_R_CAR)
        d2 = (ex[:, None, :, None] - axd[:, :, None, :]) ** 2 + (ey[:, None, :, None] - ayd[:, :, None, :]) ** 2
        near = np.abs(self.as_ - self.es[:, None]) < SAME_LEVEL_M
        hit = (d2.min(axis=(2, 3)) < (DISC_R_CAR + r) ** 2) & self.alive & self.active[:, None] & near
        for b, k in zip(*np.nonzero(hit)):
            kind = COLLISION_BY_KIND[KIND_NAMES[self.kind[b, k]]]
            self.infractions[b].append(Infraction(kind, int(self.steps[b]), f"actor {k}"))
            self.alive[b, k] = False

    def step(self, controls: np.ndarray) -> None:
        """Advance every active run by one physics step under (B, 3) [steer (left +), throttle, brake]."""
        dt = self.suite.dt
        controls = np.asarray(controls, dtype=float)
        steer = np.clip(controls[:, 0], -1.0, 1.0) * MAX_STEER
        throttle, brake = np.clip(controls[:, 1], 0.0, 1.0), np.clip(controls[:, 2], 0.0, 1.0)
        a = throttle * EGO_MAX_ACCEL - brake * EGO_MAX_BRAKE * self.mu
        a = np.where(self.active, np.maximum(a, -self.ev / dt), 0.0)
        omega = self.ev * np.tan(steer) / WHEELBASE
        omega_max = self.mu * G / np.maximum(self.ev, 0.1)  # friction circle v ω ≤ μ g
        omega = np.where(self.active, np.clip(omega, -omega_max, omega_max), 0.0)
        v_mid, yaw_mid = self.ev + 0.5 * a * dt, self.eyaw + 0.5 * omega * dt
        old_x, old_y, old_s = self.ex.copy(), self.ey.copy(), self.es.copy()
        self.ex = self.ex + v_mid * np.cos(yaw_mid) * dt
        self.ey = self.ey + v_mid * np.sin(yaw_mid) * dt
        self.eyaw = self.eyaw + omega * dt
        self.ev = np.maximum(self.ev + a * dt, 0.0)
        self.ea, self.yaw_rate = a, omega
        self._actor_step(dt)
        self.t += dt
        self.steps += self.active
        self._update_route_coords()
        step_len = np.hypot(self.ex - old_x, self.ey - old_y)
        self.driven += step_len
        off = np.abs(self.ed) > OFF_ROUTE_M
        self.off_route += np.where(off, step_len, 0.0)
        self.progress = np.where(self.active & ~off, np.maximum(self.progress, np.minimum(self.es, self.length)),
                                 self.progress)
        self._collisions()
        # red lights: the front bumper crosses a stop line while red
        front_old, front_new = old_s + 0.5 * EGO_LENGTH, self.es + 0.5 * EGO_LENGTH
        crossed = (front_old[:, None] < self.j_s0) & (front_new[:, None] >= self.j_s0) & self.j_light & ~self.j_run
        red = crossed & (self.light_state() == RED) & self.active[:, None]
        for b, j in zip(*np.nonzero(red)):
            self.infractions[b].append(Infraction("red_light", int(self.steps[b]), f"junction at {self.j_s0[b, j]:.0f} m"))
        self.j_run |= crossed
        # terminations
        self.still_time = np.where(self.ev < 0.1, self.still_time + dt, 0.0)
        for b in np.nonzero(self.active)[0]:
            if self.es[b] >= self.length[b] - 1.0 and abs(self.ed[b]) <= OFF_ROUTE_M:
                self._end(b, "completed")
            elif abs(self.ed[b]) > self.suite.deviation_m:
                self._end(b, "route_deviation")
            elif self.still_time[b] >= self.suite.blocked_time_s:
                self._end(b, "blocked")
            elif self.t >= self.timeout[b]:
                self._end(b, "timeout")

    def _end(self, b: int, reason: str) -> None:
        self.active[b] = False
        self.termination[b] = reason
        if reason == "completed":
            self.progress[b] = self.length[b]
        self.ev[b] = 0.0

    @property
    def done(self) -> bool:
        return not self.active.any()

    def results(self, interventions: Sequence[int], unparseable: Sequence[int]) -> list[RouteResult]:
        out = []
        for b, (cfg, seed) in enumerate(self.runs):
            share = float(self.off_route[b] / self.driven[b]) if self.driven[b] > 1e-6 else 0.0
            out.append(score_route(cfg.name, seed, float(self.progress[b]), float(self.length[b]),
                                   self.infractions[b], off_route_share=min(share, 1.0),
                                   termination=self.termination[b], steps=int(self.steps[b]),
                                   interventions=int(interventions[b]), unparseable_actions=int(unparseable[b])))
        return out

    # ------------------------------------------------------------ helpers for agents
    def centreline_point(self, s: np.ndarray):
        """World (x, y) of the route centre line at arc length s (B,)."""
        idx = _interp_index(self.cs, self.n, s[:, None])[:, 0]
        r = np.arange(self.B)
        f = s - self.cs[r, idx]
        th = self.cth[r, idx]
        return self.cx[r, idx] + f * np.cos(th), self.cy[r, idx] + f * np.sin(th)

    def state(self) -> WorldState:
        """The ego as a simulator ``WorldState`` with shape (B, 1) (for the waypoint tracker)."""
        e = lambda v: v[:, None].copy()  # noqa: E731
        empty = np.zeros((self.B, 1, 0))
        return WorldState(self.t, e(self.ex), e(self.ey), e(self.eyaw), e(self.ev), e(self.ea),
                          empty, empty, empty, empty)


def controls_from_accel(accel: np.ndarray, steer_rad: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """(B, 3) [steer (left +), throttle, brake] of an acceleration [m/s^2] and a wheel angle [rad]."""
    return np.stack([np.clip(steer_rad / MAX_STEER, -1.0, 1.0), np.clip(accel / EGO_MAX_ACCEL, 0.0, 1.0),
                     np.clip(-accel / (EGO_MAX_BRAKE * mu), 0.0, 1.0)], axis=-1)
