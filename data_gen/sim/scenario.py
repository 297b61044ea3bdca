"""Scenario sampling (the top simulator layer) and scene-type classification.

``sample_scenes(rng, scene_types, town, routes, route_ids, warmup_s)`` draws one *drive
start* per requested scene type from the seeded ``numpy.random.Generator`` passed in: a leg
of the sample's route (its window is the scene frame), a branch position on it (roads and
curves; for turns and junctions the approach, the junction itself or its exit; standing at
a red light; at rest on a clear road or before a junction, about to pull away), weather
from the town's mix, a *key* actor that makes the scene what its type asks (a slow leader
for ``braking``, a crossing pedestrian for ``pedestrian``, …) and background traffic
(follower, adjacent-lane and oncoming vehicles in their lanes, sidewalk pedestrians, parked
cars, cross traffic held by its own light).  The ego starts about
``warmup_s`` s before the branch position; the engine lets the expert drive there
(``world.World``) and ``classify`` labels the state it reached (``snapshot``) from its
perceivable facts alone; a drive whose label differs from the requested type is redrawn,
so every label is honest.

Actor slots: 0 key actor, 1 follower, 2 adjacent lane, 3 oncoming, 4 sidewalk pedestrian,
5 parked car / cross traffic.
"""

from __future__ import annotations

import numpy as np

from data_gen.schema.vocab import ACTOR_KINDS, ACTOR_SIZE
from data_gen.sim import road
from data_gen.sim.lights import GREEN_TIME, RED_TIME, YELLOW_TIME, light_at, light_phase  # noqa: F401  (light_at: re-export)
from data_gen.sim.scene_batch import (
    BICYCLE,
    COMMAND_DISTANCE,
    EGO_LENGTH,
    GREEN,
    JUNCTION_EXIT_ZONE,
    LEFT_CMD,
    LIGHT_CROSS,
    NO_LIGHT,
    NONE,
    PEDESTRIAN,
    RED,
    RIGHT_CMD,
    SCENE_TYPES,
    STATIC,
    STRAIGHT_CMD,
    VEHICLE,
    YELLOW,
    SceneBatch,
    perception_range,
)
from data_gen.sim.towns import Route, TownFamily

NUM_SLOTS = 6
TURN, NORMAL, BRAKING, SPEED_ADJUST, JUNCTION, PEDESTRIAN_T, RED_LIGHT = range(len(SCENE_TYPES))
A_LAT_COMFORT = 2.0  # [m/s^2] lateral acceleration the expert accepts in turns and curves
B_FEASIBLE = 3.0  # [m/s^2] deceleration (×μ) a sampled hazard may ask of the expert at most
JUNCTION_RELEVANT = 45.0  # [m] a junction or light this close makes a turn / junction / red_light scene
CORRIDOR_HALF = 0.5 * road.LANE_WIDTH  # [m] half-width of the ego lane
CROSSING_HORIZON = 6.0  # [s] an actor entering the ego lane within this counts as crossing
CROSSING_RANGE = 35.0  # [m] crossing conflicts farther along the path are not classified
STARTING_SHARE = 0.08  # share of normal scenes, and of turn / junction approaches, whose ego is at rest (pulling away)


def curve_speed(k) -> np.ndarray:
    """[m/s] speed at which a curve of curvature k [1/m] gives A_LAT_COMFORT: v = sqrt(a / |k|)."""
    return np.sqrt(A_LAT_COMFORT / np.maximum(np.abs(k), 1e-6))


def _pick_legs(rng, routes: list[Route], route_ids, types) -> np.ndarray:
    """Leg index per scene: a turning junction for turn, a 4-way crossed straight for junction, a
    lit junction for red_light (any junction if the route has no light), else any leg."""
    out = np.empty(len(types), dtype=int)
    draws = rng.random(len(types))
    for i, (r, t) in enumerate(zip(route_ids, types)):
        rt = routes[r]
        if t == TURN:
            ok = np.flatnonzero(rt.junction & (rt.turn != road.STRAIGHT))
        elif t == JUNCTION:
            ok = np.flatnonzero(rt.junction & ~rt.t_junction & (rt.turn == road.STRAIGHT))
            ok = ok if len(ok) else np.flatnonzero(rt.junction)
        elif t == RED_LIGHT:
            ok = np.flatnonzero(rt.has_light)
            ok = ok if len(ok) else np.flatnonzero(rt.junction)
        else:
            ok = np.arange(len(rt.k_a))
        out[i] = ok[int(draws[i] * len(ok))]
    return out


def sample_scenes(rng: np.random.Generator, scene_types: np.ndarray, town: TownFamily, routes: list[Route],
                  route_ids: np.ndarray, warmup_s: float = 0.0) -> SceneBatch:
    """Draw one drive start per entry of ``scene_types`` (indices into SCENE_TYPES), see module doc.

    The scene is placed on a leg of its route (the route window is the scene frame): the ego
    will reach the *branch* arc length s_b after about ``warmup_s`` s of driving, and the key
    actor and the background are placed for the ego at s_b (moving actors set back by their
    own speed × warmup_s).  Turn and junction scenes put s_b in the approach (55 %), inside
    the junction (30 %) or in its exit (15 %).

    The draws happen in a fixed order (legs, weather, lanes, branch point, light, ego speed,
    key actor, background), so a seed gives the same scenes whatever the batch holds.
    """
    t = np.asarray(scene_types)
    route_ids = np.asarray(route_ids)
    w = _Window.of(routes, route_ids, _pick_legs(rng, routes, route_ids, t))
    draw = _Draw(rng, len(t))
    precipitation, wetness, fog, sun, mu = _weather(draw, town)
    lanes_right, lanes_left, oncoming, branches = _lanes(draw, w)
    s_b, standing, starting = _branch_point(draw, t, w)
    in_junction = w.junction & (s_b + 0.5 * EGO_LENGTH > w.l_a)
    ahead_j = np.where(w.junction & (s_b < w.l_a), w.l_a - s_b, np.inf)  # [m] junction entry ahead of s_b
    state0, el0 = _light(draw, t, w, standing, warmup_s)
    v0 = _ego_speed(draw, t, w, mu, s_b, in_junction, ahead_j, standing | starting)
    actors = _Actors(draw, w.path, s_b, warmup_s)
    v0 = _key_actor(draw, actors, t, mu, v0, fog, sun, ahead_j, standing)
    _background(draw, actors, town, w, v0, s_b, lanes_left, lanes_right, oncoming, in_junction, ahead_j, t)

    # the ego starts the drive about warmup_s earlier
    ex, ey, eyaw = w.path.pose(np.maximum(s_b - v0 * warmup_s, 1.0))
    a = actors
    size = np.zeros(a.kind.shape + (2,))
    for k, name in enumerate(ACTOR_KINDS):
        size[a.kind == k] = ACTOR_SIZE[name]
    scenes = SceneBatch(
        town=town.name, route=route_ids.astype(int), ego_v=v0, speed_limit=w.limit, command=np.zeros(len(t), int),
        k_a=w.k_a, l_a=w.l_a, branches=branches, lanes_left=lanes_left, lanes_right=lanes_right,
        oncoming_lanes=oncoming, light=state0, light_elapsed=el0, precipitation=precipitation, fog=fog,
        wetness=wetness, sun_altitude=sun, kind=a.kind, ax=a.x, ay=a.y, ayaw=a.yaw, av=a.v, alength=size[..., 0],
        awidth=size[..., 1], idm=a.idm, av_des=a.v_des, akappa=a.kappa, obeys_light=a.obeys, ego_x=ex, ego_y=ey,
        ego_yaw=eyaw, k_c=w.k_c, l_c=w.l_c, junction=w.junction, next_junction=w.next_junction,
        stop_sign=w.stop_sign & (t != RED_LIGHT), route_turn=w.turn, route_s=w.route_s, aline_x=a.line_x,
        aline_y=a.line_y, alight=a.light, alane=a.lane)
    scenes.command = scenes.command_at(s_b)
    return scenes


class _Draw:
    """The scene batch's random draws: n values per call, from one generator, in call order."""

    def __init__(self, rng: np.random.Generator, n: int):
        self.rng, self.n = rng, n

    def u(self, lo, hi) -> np.ndarray:
        return self.rng.uniform(lo, hi, self.n)

    def coin(self, p) -> np.ndarray:
        return self.rng.random(self.n) < p


class _Window:
    """Per scene: the route leg the scene is on, as the window's road (``road.junction_path``) sees it."""

    @classmethod
    def of(cls, routes: list[Route], route_ids: np.ndarray, leg: np.ndarray) -> _Window:
        w = cls()

        def get(name):
            return np.array([getattr(routes[r], name)[g] for r, g in zip(route_ids, leg)])

        w.lanes, w.limit, w.lit = get("lanes"), get("speed_limit"), get("has_light")
        w.junction, w.is_t, w.stop_sign, w.turn = get("junction"), get("t_junction"), get("stop_sign"), get("turn")
        w.l_a, w.k_a, w.route_s = get("l_a"), get("k_a"), get("s0")
        nxt = [min(g + 1, len(routes[r].k_a) - 1) for r, g in zip(route_ids, leg)]
        last = np.array([g + 1 >= len(routes[r].k_a) for r, g in zip(route_ids, leg)])
        w.k_c = np.where(last, 0.0, np.array([routes[r].k_a[g] for r, g in zip(route_ids, nxt)]))
        w.l_c = np.where(last, 0.0, np.array([routes[r].l_a[g] for r, g in zip(route_ids, nxt)]))
        w.next_junction = ~last & np.array([routes[r].junction[g] for r, g in zip(route_ids, nxt)])
        w.path = road.junction_path(w.k_a, w.l_a, w.turn, w.k_c, w.l_c, has_junction=w.junction)
        w.l_b = np.where(w.junction, w.path.l_b, 0.0)
        return w


def _weather(draw: _Draw, town: TownFamily):
    """(precipitation, wetness, fog [%], sun altitude [deg], friction μ) from the town's mix: clear, rain, fog, night."""
    u = draw.u
    weather = draw.rng.choice(4, draw.n, p=np.array(town.weather_mix) / np.sum(town.weather_mix))
    precipitation = np.where(weather == 1, u(30, 100), 0.0)
    wetness = np.select([weather == 1, weather == 3], [u(50, 100), u(0, 40)], 0.0)
    fog = np.select([weather == 2, weather == 1], [u(40, 90), u(0, 10)], 0.0)
    sun = np.where(weather == 3, u(-60, -10), u(15, 70))
    return precipitation, wetness, fog, sun, 1.0 - 0.4 * wetness / 100.0


def _lanes(draw: _Draw, w: _Window):
    """(lanes right of the ego, lanes left, oncoming lanes, (S, 3) open branches of the junction)."""
    lane_idx = (draw.u(0, 1) * w.lanes).astype(int)  # 0 = rightmost same-direction lane
    oncoming = np.where(draw.coin(0.05) & (w.lanes > 1), 0, w.lanes)  # a few multi-lane one-way roads
    branches = np.zeros((draw.n, 3), dtype=bool)
    branches[:, road.STRAIGHT] = ~w.junction | ~w.is_t
    branches[:, road.LEFT] = w.junction
    branches[:, road.RIGHT] = w.junction
    return lane_idx, w.lanes - 1 - lane_idx, oncoming, branches


def _branch_point(draw: _Draw, t: np.ndarray, w: _Window):
    """(branch arc length s_b [m] on the window, red-light scenes already standing at the line, scenes at rest
    about to pull away: a route start, or a car that waited, on a normal road or a turn / junction approach)."""
    u = draw.u
    l_a = w.l_a
    phase_draw = draw.rng.random(draw.n)
    in_approach = phase_draw < 0.55  # turn and junction scenes: the approach, else the box (30 %) or the exit
    in_box = l_a + u(0.1, 0.95) * np.maximum(w.l_b, 1.0)
    exiting = l_a + w.l_b + u(0.0, JUNCTION_EXIT_ZONE)
    approach = {TURN: l_a - u(3, 25), JUNCTION: l_a - u(5, 30), RED_LIGHT: l_a - u(12, 45)}
    s_b = np.where(w.junction, u(0.05, 1.0) * np.maximum(l_a - COMMAND_DISTANCE - 8.0, 5.0), u(0.1, 0.9) * l_a)
    for typ, s_app in approach.items():
        crossing = np.where(in_approach, s_app, np.where(phase_draw < 0.85, in_box, exiting))
        s_b = np.where(t == typ, crossing if typ != RED_LIGHT else s_app, s_b)
    standing = (t == RED_LIGHT) & draw.coin(0.3)  # red_light: sometimes already standing at the line
    s_b = np.where(standing, l_a - 0.5 * EGO_LENGTH - u(0.8, 3.0), s_b)
    starting = ((t == NORMAL) | (np.isin(t, (TURN, JUNCTION)) & in_approach)) & draw.coin(STARTING_SHARE)
    return np.maximum(s_b, 2.0), standing, starting


def _light(draw: _Draw, t: np.ndarray, w: _Window, standing: np.ndarray, warmup_s: float):
    """The ego approach's light (state, elapsed [s]) at t = 0: the one drawn for the branch time, set back by the
    warm-up."""
    u = draw.u
    light = np.where(w.junction & w.lit, GREEN, NO_LIGHT)
    light_elapsed = np.where(light == GREEN, u(0, GREEN_TIME - 4.0), 0.0)
    red = draw.coin(0.7)
    light = np.where(t == RED_LIGHT, np.where(red, RED, YELLOW), light)
    light_elapsed = np.where(t == RED_LIGHT, np.where(red, u(0, RED_TIME - 6.0 - warmup_s), u(0, 1.0)), light_elapsed)
    light_elapsed = np.where(standing, u(0, RED_TIME - 6.0 - warmup_s), light_elapsed)
    light = np.where(standing, RED, light)
    return light_phase(light, light_elapsed, -warmup_s)


def _ego_speed(draw: _Draw, t, w: _Window, mu, s_b, in_junction, ahead_j, at_rest) -> np.ndarray:
    """[m/s] ego speed at the branch: near the limit, over it for speed_adjust, feasible for turns and red lights,
    0 where ``at_rest``."""
    u, limit, k_a = draw.u, w.limit, w.k_a
    curve_ok = np.abs(k_a) > 0
    v0 = np.minimum(limit, np.where(curve_ok, curve_speed(k_a), np.inf)) * u(0.7, 1.0)
    over = draw.coin(0.5) | (curve_speed(k_a) >= limit) | ~curve_ok
    v_adjust = np.where(over, limit * u(1.2, 1.5), np.maximum(limit * u(0.85, 1.0), curve_speed(k_a) * u(1.2, 1.5)))
    v0 = np.where(t == SPEED_ADJUST, v_adjust, v0)
    radius = np.select([w.turn == road.LEFT, w.turn == road.RIGHT], [road.LEFT_TURN_RADIUS, road.RIGHT_TURN_RADIUS],
                       np.inf)
    v_turn = np.sqrt(A_LAT_COMFORT * radius)
    to_entry = np.where(np.isfinite(ahead_j), ahead_j, 1e3)
    v_turn_in = np.sqrt(v_turn ** 2 + B_FEASIBLE * mu * np.maximum(to_entry - 2.0, 0.0))
    turning = w.junction & np.isfinite(radius) & (s_b < w.l_a + w.l_b)
    v0 = np.where(turning & (t != SPEED_ADJUST), np.minimum(v0, np.where(in_junction, v_turn * u(0.7, 1.0), v_turn_in)),
                  v0)
    v_stop = np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(to_entry - 4.0, 1.0))
    v0 = np.where(t == RED_LIGHT, np.minimum(v0, v_stop), v0)
    return np.where(at_rest, 0.0, v0)


class _Actors:
    """(S, NUM_SLOTS) actor arrays of a batch being drawn, and ``put`` to place actors for the ego at s_b."""

    def __init__(self, draw: _Draw, path, s_b: np.ndarray, warmup_s: float):
        n = draw.n
        shape = (n, NUM_SLOTS)
        self.n, self.path, self.s_b, self.warmup_s = n, path, s_b, warmup_s
        self.kind = np.full(shape, NONE)
        self.x, self.y, self.yaw, self.v, self.v_des, self.kappa = (np.zeros(shape) for _ in range(6))
        self.lane = np.full(shape, np.nan)
        self.idm = np.zeros(shape, dtype=bool)
        self.obeys = np.zeros(shape, dtype=bool)
        lx, ly, _ = path.pose(path.l_a)
        self.line_x, self.line_y = np.repeat(lx[:, None], NUM_SLOTS, 1), np.repeat(ly[:, None], NUM_SLOTS, 1)
        self.light = np.zeros(shape, int)

    def put(self, slot, mask, k, s=None, lat=None, x=None, y=None, yaw=None, v=0.0, v_des=None, is_idm=False,
            obey=False, lane=False):
        """Actor of kind ``k`` in ``slot`` where ``mask``: at arc length s_b + ``s`` and lateral offset ``lat``
        [m] (left +) of the window's path, or at (``x``, ``y``); moving actors set back by v × warm-up."""
        n = self.n
        if s is not None:
            s_abs = self.s_b + s
            px, py, th = self.path.pose(s_abs)
            behind = np.minimum(s_abs, 0.0)  # [m] before the window's start: straight back along its heading
            lat_ = np.broadcast_to(lat, (n,))
            x, y = px + behind * np.cos(th) - lat_ * np.sin(th), py + behind * np.sin(th) + lat_ * np.cos(th)
            yaw = th if yaw is None else th + yaw
        v = np.broadcast_to(v, (n,))
        yaw = np.broadcast_to(yaw, (n,))
        x = np.broadcast_to(x, (n,)) - v * self.warmup_s * np.cos(yaw)  # where it was when the drive started
        y = np.broadcast_to(y, (n,)) - v * self.warmup_s * np.sin(yaw)
        m = mask
        self.kind[m, slot] = np.broadcast_to(k, (n,))[m]
        self.x[m, slot], self.y[m, slot], self.yaw[m, slot], self.v[m, slot] = x[m], y[m], yaw[m], v[m]
        self.v_des[m, slot] = np.broadcast_to(v if v_des is None else v_des, (n,))[m]
        self.idm[m, slot] = np.broadcast_to(is_idm, (n,))[m]
        self.obeys[m, slot] = np.broadcast_to(obey, (n,))[m]
        lane_m = m & np.broadcast_to(lane, (n,))
        self.lane[lane_m, slot] = np.broadcast_to(lat, (n,))[lane_m]


def _key_actor(draw: _Draw, a: _Actors, t, mu, v0, fog, sun, ahead_j, standing) -> np.ndarray:
    """Slot 0: the hazard of braking, pedestrian and (sometimes) red_light scenes; returns the ego speed, lowered
    where the expert could not otherwise stop for it."""
    u, coin, n = draw.u, draw.coin, draw.n
    # braking: a slow or stopped leader (vehicle, bicycle) or a static obstacle in the lane
    leader_kind = draw.rng.choice([VEHICLE, VEHICLE, VEHICLE, VEHICLE, BICYCLE, STATIC, STATIC], n)
    # the key hazard lies within the (weather-reduced) perception range: fast roads and fog
    # give slower approaches, so the expert can still stop in time for what it sees
    seen_range = perception_range(fog, sun) - 4.0
    v0 = np.where(t == BRAKING, np.clip(v0, 4.0, np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(seen_range - 16.0, 4.0))),
                  v0)
    gap_min = v0 ** 2 / (2.0 * B_FEASIBLE * mu) + 6.0
    gap = np.minimum(np.maximum(u(8, 30), gap_min + u(0, 10)), seen_range - 3.0)
    v_lead = np.where((leader_kind == STATIC) | coin(0.5), 0.0, v0 * u(0.1, 0.5))
    a.put(0, t == BRAKING, leader_kind, s=gap + 3.0, lat=0.0, v=v_lead, is_idm=leader_kind != STATIC, obey=True,
          lane=leader_kind != STATIC)
    # pedestrian: a pedestrian (or cyclist) crossing towards the ego lane
    side = np.where(coin(0.5), 1.0, -1.0)
    crosser = np.where(coin(0.85), PEDESTRIAN, BICYCLE)
    cross_s = 10.0 + u(0, 1) * np.clip(seen_range - 13.0, 1.0, 18.0)
    v_cross = np.where(crosser == PEDESTRIAN, u(1.0, 1.6), u(2.5, 4.5))
    cross_lat = side * np.where(crosser == PEDESTRIAN, u(2.2, 5.5), u(4.0, 9.0))
    a.put(0, t == PEDESTRIAN_T, crosser, s=cross_s, lat=cross_lat, yaw=-side * np.pi / 2, v=v_cross)
    v_ped_max = np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(cross_s - 6.0, 1.0))
    v0 = np.where(t == PEDESTRIAN_T, np.minimum(v0, v_ped_max), v0)
    # red_light: sometimes a car already waiting at the stop line
    waiting_car = (t == RED_LIGHT) & ~standing & coin(0.3)
    a.put(0, waiting_car, VEHICLE, s=np.where(np.isfinite(ahead_j), ahead_j, 0.0) - 3.0, lat=0.0, v=0.0, is_idm=True,
          obey=True, lane=True)
    return np.where(waiting_car, np.minimum(v0, np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(ahead_j - 12.0, 1.0))), v0)


def _background(draw: _Draw, a: _Actors, town: TownFamily, w: _Window, v0, s_b, lanes_left, lanes_right, oncoming,
                in_junction, ahead_j, t) -> None:
    """Slots 1-5: a follower, adjacent-lane and oncoming traffic, a walker, a parked car or cross traffic."""
    u, coin, limit, l_a, l_b = draw.u, draw.coin, w.limit, w.l_a, w.l_b
    dens = town.traffic_density
    a.put(1, coin(min(0.8, 0.3 * dens)), VEHICLE, s=-u(9, 25), lat=0.0, v=v0 * u(0.8, 1.05), v_des=limit,
          is_idm=True, obey=True, lane=True)
    adj_side = np.where(lanes_left > 0, 1.0, -1.0)
    has_adj = (lanes_left + lanes_right) > 0
    a.put(2, has_adj & coin(min(0.9, 0.4 * dens)), VEHICLE, s=u(-15, 35), lat=adj_side * road.LANE_WIDTH,
          v=limit * u(0.8, 1.0), is_idm=True, obey=True, lane=True)
    onc_s = np.where(w.junction & (s_b < l_a), ahead_j + l_b + u(25, 50), u(15, 60))
    a.put(3, (oncoming > 0) & coin(min(0.9, 0.4 * dens)), VEHICLE, s=onc_s,
          lat=road.LANE_WIDTH * (lanes_left + 1), yaw=np.pi, v=limit * u(0.7, 1.0), is_idm=True, lane=True)
    walk_side = np.where(coin(0.5), 1.0, -1.0)
    edge = np.where(walk_side > 0, road.LANE_WIDTH * (0.5 + lanes_left + oncoming), road.LANE_WIDTH * (0.5 + lanes_right))
    walk_back = coin(0.5)
    a.put(4, coin(min(0.9, 0.4 * town.pedestrian_density)), PEDESTRIAN, s=u(-10, 45),
          lat=walk_side * (edge + road.SHOULDER + 1.5), yaw=np.where(walk_back, np.pi, 0.0), v=u(0.8, 1.6))
    parked = (~w.junction | (ahead_j > 60.0)) & ~in_junction & coin(0.3)
    park_s = np.where(w.junction, u(-5, 1) * 0 + u(-5, 45) * (ahead_j > 60.0), u(-5, 45))
    a.put(5, parked, STATIC, s=park_s, lat=-(road.LANE_WIDTH * (0.5 + lanes_right) + road.SHOULDER + 1.2))
    # slot 5 at junctions: cross traffic on the cross road, stopping at its own (cross) light
    m = w.junction & ~parked & coin(np.where(t == JUNCTION, 0.7, 0.4))
    ex_, ey_, eth_ = w.path.pose(l_a)
    from_right = coin(0.5)
    c_x, c_y, c_yaw, c_lx, c_ly = road.cross_lane(ex_, ey_, eth_, from_right, u(6, 40), w.lanes)
    c_v = np.where(coin(0.3), 0.0, limit * u(0.6, 0.95))
    c_obey = w.lit & w.junction
    a.kind[m, 5], a.idm[m, 5], a.obeys[m, 5] = VEHICLE, True, c_obey[m]
    a.x[m, 5], a.y[m, 5], a.yaw[m, 5], a.v[m, 5] = c_x[m], c_y[m], c_yaw[m], c_v[m]
    a.v_des[m, 5] = np.maximum(c_v, limit * 0.8)[m]
    a.line_x[m, 5], a.line_y[m, 5] = c_lx[m], c_ly[m]
    a.light[m, 5] = LIGHT_CROSS


def snapshot(scenes: SceneBatch, st, candidate: int = 0) -> SceneBatch:
    """The scenes as they stand in state ``st`` (candidate column ``candidate``): ego and actor
    poses, speeds, the scene time and the route command there.  Its ``to_dicts`` is the scene
    JSON of that moment and ``classify`` labels it."""
    c = candidate
    out = scenes.take(np.arange(len(scenes)))
    out.ego_x, out.ego_y, out.ego_yaw = st.ex[:, c].copy(), st.ey[:, c].copy(), st.eyaw[:, c].copy()
    out.ego_v = st.ev[:, c].copy()
    out.ax, out.ay, out.ayaw, out.av = (a[:, c].copy() for a in (st.ax, st.ay, st.ayaw, st.av))
    out.akappa = st.ak[:, c].copy()
    out.t0 = scenes.t0 + st.t
    out.command = out.command_at(out.ego_s)
    return out


def classify(scenes: SceneBatch) -> np.ndarray:
    """Scene type of each scene from its perceivable facts (priority top to bottom).

    red_light    a yellow or red light with its stop line ≤ JUNCTION_RELEVANT m ahead (not yet passed)
    pedestrian   a pedestrian / cyclist crossing the ego lane (in it now or entering within
                 CROSSING_HORIZON s) ≤ CROSSING_RANGE m ahead along the route
    braking      a vehicle / cyclist / obstacle in the ego lane within max(10, 3 v) + 15 m
                 moving slower than 0.7 v along the route
    turn         command left/right with a junction ≤ JUNCTION_RELEVANT m ahead or the ego in it
    junction     command straight with a junction ≤ JUNCTION_RELEVANT m ahead or the ego in it
    speed_adjust faster than 1.05 × the limit, or than 1.1 × the curve's comfortable speed
    normal       otherwise
    """
    v = scenes.ego_v
    s_ego = scenes.ego_s
    near_junction = scenes.junction_ahead(s_ego) <= JUNCTION_RELEVANT
    path = scenes.route_path()[:, None]
    seen = scenes.perceived
    s_a, lat = path.project(scenes.ax, scenes.ay)  # (S, A)
    s_a = s_a - s_ego[:, None]  # along the route from the ego
    _, _, th = path.pose(s_a)
    vx, vy = scenes.av * np.cos(scenes.ayaw), scenes.av * np.sin(scenes.ayaw)
    v_along = vx * np.cos(th) + vy * np.sin(th)
    v_lat = -vx * np.sin(th) + vy * np.cos(th)
    crosser = seen & np.isin(scenes.kind, (PEDESTRIAN, BICYCLE)) & (s_a > 0) & (s_a < CROSSING_RANGE)
    half = CORRIDOR_HALF + 0.5
    in_lane_now = np.abs(lat) < half
    closing = -np.sign(lat) * v_lat  # > 0 when moving towards the lane centre
    t_in = (np.abs(lat) - half) / np.maximum(closing, 1e-6)
    across = np.abs(v_lat) >= 0.5 * np.abs(v_along)  # moving across the road, not along it
    crossing = crosser & ((in_lane_now & (scenes.kind == PEDESTRIAN))
                          | (across & (closing > 0.3) & (t_in < CROSSING_HORIZON)))
    blocking = (seen & (scenes.kind != PEDESTRIAN) & (s_a > 0) & (np.abs(lat) < CORRIDOR_HALF)
                & (s_a < np.maximum(10.0, 3.0 * v)[:, None] + 15.0) & (v_along < 0.7 * v[:, None]))
    turn_cmd = np.isin(scenes.command, (LEFT_CMD, RIGHT_CMD))
    fast = (v > 1.05 * scenes.speed_limit) | (v > 1.1 * curve_speed(scenes.route_path().curvature_at(s_ego)))
    light, _ = scenes.light_now()
    before_line = scenes.junction & (scenes.l_a - s_ego - 0.5 * EGO_LENGTH > -1.0)
    return np.select(
        [np.isin(light, (YELLOW, RED)) & near_junction & before_line, crossing.any(axis=1), blocking.any(axis=1),
         turn_cmd & near_junction, (scenes.command == STRAIGHT_CMD) & near_junction, fast],
        [RED_LIGHT, PEDESTRIAN_T, BRAKING, TURN, JUNCTION, SPEED_ADJUST], NORMAL)
