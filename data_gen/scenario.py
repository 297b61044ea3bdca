"""Scenario sampling (the top simulator layer) and scene-type classification.

``sample_scenes(rng, scene_types, town, routes, route_ids)`` draws one scene per requested
scene type from the seeded ``numpy.random.Generator`` passed in: geometry from a segment of
the scene's route, weather from the town's mix, a *key* actor that makes the scene what its
type asks (a slow leader for ``braking``, a crossing pedestrian for ``pedestrian``, …) and
background traffic (follower, adjacent-lane and oncoming vehicles, sidewalk pedestrians,
parked cars).  ``classify`` then labels a scene from its perceivable facts alone; the engine
redraws a scene whose label differs from the requested type, so every label is honest.

Actor slots: 0 key actor, 1 follower, 2 adjacent lane, 3 oncoming, 4 sidewalk pedestrian,
5 parked car / waiting cross traffic.
"""

from __future__ import annotations

import numpy as np

from data_gen import road
from data_gen.scene_batch import (
    BICYCLE,
    FOLLOW,
    GREEN,
    LEFT_CMD,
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
from data_gen.towns import SEGMENT_KINDS, Route, TownFamily

NUM_SLOTS = 6
TURN, NORMAL, BRAKING, SPEED_ADJUST, JUNCTION, PEDESTRIAN_T, RED_LIGHT = range(len(SCENE_TYPES))
A_LAT_COMFORT = 2.0  # [m/s^2] lateral acceleration the expert accepts in turns and curves
B_FEASIBLE = 3.0  # [m/s^2] deceleration (×μ) a sampled hazard may ask of the expert at most
GREEN_TIME, YELLOW_TIME, RED_TIME = 12.0, 3.0, 15.0  # [s] light phase durations
JUNCTION_RELEVANT = 45.0  # [m] a junction or light this close makes a turn / junction / red_light scene
CORRIDOR_HALF = 0.5 * road.LANE_WIDTH  # [m] half-width of the ego lane
CROSSING_HORIZON = 6.0  # [s] an actor entering the ego lane within this counts as crossing
CROSSING_RANGE = 35.0  # [m] crossing conflicts farther along the path are not classified

_KIND_SIZE = {VEHICLE: (4.6, 1.9), PEDESTRIAN: (0.6, 0.6), BICYCLE: (1.8, 0.7), STATIC: (4.2, 1.8)}
_JUNCTION_KINDS = (SEGMENT_KINDS.index("junction4"), SEGMENT_KINDS.index("tjunction"))


def curve_speed(k) -> np.ndarray:
    """[m/s] speed at which a curve of curvature k [1/m] gives A_LAT_COMFORT: v = sqrt(a / |k|)."""
    return np.sqrt(A_LAT_COMFORT / np.maximum(np.abs(k), 1e-6))


def light_at(light0, elapsed0, t):
    """Light state after t [s] given state and elapsed time at scene time (cycle G → Y → R → G)."""
    start = np.select([light0 == GREEN, light0 == YELLOW], [0.0, GREEN_TIME], GREEN_TIME + YELLOW_TIME)
    phase = np.mod(start + elapsed0 + t, GREEN_TIME + YELLOW_TIME + RED_TIME)
    state = np.where(phase < GREEN_TIME, GREEN, np.where(phase < GREEN_TIME + YELLOW_TIME, YELLOW, RED))
    return np.where(light0 == NO_LIGHT, NO_LIGHT, state)


def _pick_segments(rng, routes: list[Route], route_ids, types) -> np.ndarray:
    """Segment index per scene: a junction for turn / junction / red_light, else a road."""
    out = np.empty(len(types), dtype=int)
    draws = rng.random(len(types))
    for i, (r, t) in enumerate(zip(route_ids, types)):
        kinds = routes[r].kind
        if t == JUNCTION:  # straight through needs a 4-way junction
            ok = np.flatnonzero(kinds == _JUNCTION_KINDS[0])
        elif t in (TURN, RED_LIGHT):
            ok = np.flatnonzero(np.isin(kinds, _JUNCTION_KINDS))
        else:
            ok = np.flatnonzero(~np.isin(kinds, _JUNCTION_KINDS))
        out[i] = ok[int(draws[i] * len(ok))]
    return out


def _place(k_a, s, lat):
    """World position and heading of a point s [m] along the approach piece, lat [m] to the left."""
    x, y, th = road.arc_pose(0.0, 0.0, 0.0, k_a, s)
    return x - lat * np.sin(th), y + lat * np.cos(th), th


def sample_scenes(rng: np.random.Generator, scene_types: np.ndarray, town: TownFamily, routes: list[Route],
                  route_ids: np.ndarray) -> SceneBatch:
    """Draw one scene per entry of ``scene_types`` (indices into SCENE_TYPES), see module doc."""
    t = np.asarray(scene_types)
    n = len(t)
    route_ids = np.asarray(route_ids)
    seg = _pick_segments(rng, routes, route_ids, t)
    seg_kind = np.array([routes[r].kind[g] for r, g in zip(route_ids, seg)])
    lanes = np.array([routes[r].lanes[g] for r, g in zip(route_ids, seg)])
    limit = np.array([routes[r].speed_limit[g] for r, g in zip(route_ids, seg)])
    seg_k = np.array([routes[r].curvature[g] for r, g in zip(route_ids, seg)])
    lit = np.array([routes[r].has_light[g] for r, g in zip(route_ids, seg)])
    u = lambda lo, hi: rng.uniform(lo, hi, n)  # noqa: E731
    coin = lambda p: rng.random(n) < p  # noqa: E731

    # ---- weather (town mix): clear, rain, fog, night
    weather = rng.choice(4, n, p=np.array(town.weather_mix) / np.sum(town.weather_mix))
    precipitation = np.where(weather == 1, u(30, 100), 0.0)
    wetness = np.select([weather == 1, weather == 3], [u(50, 100), u(0, 40)], 0.0)
    fog = np.select([weather == 2, weather == 1], [u(40, 90), u(0, 10)], 0.0)
    sun = np.where(weather == 3, u(-60, -10), u(15, 70))
    mu = 1.0 - 0.4 * wetness / 100.0

    # ---- geometry
    is_junction = np.isin(seg_kind, _JUNCTION_KINDS)
    is_t = seg_kind == _JUNCTION_KINDS[1]
    lane_idx = (u(0, 1) * lanes).astype(int)  # 0 = rightmost same-direction lane
    lanes_right, lanes_left = lane_idx, lanes - 1 - lane_idx
    oncoming = np.where(coin(0.05) & (lanes > 1), 0, lanes)  # a few multi-lane one-way roads
    l_a = np.where(is_junction, u(10, 40), road.NO_JUNCTION)
    l_a = np.select([t == TURN, t == JUNCTION, t == RED_LIGHT], [u(3, 18), u(5, 30), u(15, 45)], l_a)
    curve_ok = np.abs(seg_k) > 0
    k_a = np.where(is_junction, 0.0, seg_k)
    branches = np.zeros((n, 3), dtype=bool)
    branches[:, road.STRAIGHT] = ~is_junction | ~is_t
    branches[:, road.LEFT] = is_junction
    branches[:, road.RIGHT] = is_junction

    # ---- command
    turn_cmd = np.where(coin(0.5), LEFT_CMD, RIGHT_CMD)
    any_cmd = np.where(is_t, turn_cmd, rng.choice([STRAIGHT_CMD, LEFT_CMD, RIGHT_CMD], n))
    command = np.select([t == TURN, t == JUNCTION, t == RED_LIGHT], [turn_cmd, STRAIGHT_CMD, any_cmd], FOLLOW)

    # ---- light
    light = np.where(is_junction & lit, GREEN, NO_LIGHT)
    light_elapsed = np.where(light == GREEN, u(0, GREEN_TIME - 4.0), 0.0)
    red = coin(0.7)
    light = np.where(t == RED_LIGHT, np.where(red, RED, YELLOW), light)
    light_elapsed = np.where(t == RED_LIGHT, np.where(red, u(0, RED_TIME - 6.0), u(0, 1.0)), light_elapsed)

    # ---- ego speed
    v_road = np.minimum(limit, np.where(curve_ok & ~is_junction, curve_speed(k_a), np.inf))
    v0 = v_road * u(0.7, 1.0)
    over = coin(0.5) | (curve_speed(seg_k) >= limit) | ~curve_ok
    v_adjust = np.where(over, limit * u(1.2, 1.5), np.maximum(limit * u(0.85, 1.0), curve_speed(seg_k) * u(1.2, 1.5)))
    v0 = np.where(t == SPEED_ADJUST, v_adjust, v0)
    k_a = np.where((t == SPEED_ADJUST) & ~over, seg_k, np.where(t == SPEED_ADJUST, 0.0, k_a))
    k_a = np.where((t == NORMAL) & (v0 > curve_speed(k_a)), 0.0, k_a)  # a normal scene never over-speeds a curve
    # turning at the junction ahead: slow enough to reach the turn speed sqrt(a_lat R) in time
    radius = np.select([command == LEFT_CMD, command == RIGHT_CMD], [road.LEFT_TURN_RADIUS, road.RIGHT_TURN_RADIUS],
                       np.inf)
    v_turn_in = np.sqrt(A_LAT_COMFORT * radius + B_FEASIBLE * mu * np.maximum(l_a - 2.0, 0.0))
    v0 = np.where(is_junction & np.isfinite(radius), np.minimum(v0, v_turn_in), v0)
    v_stop = np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(l_a - 4.0, 1.0))
    v0 = np.where(t == RED_LIGHT, np.minimum(v0, v_stop), v0)

    # ---- actors
    shape = (n, NUM_SLOTS)
    kind = np.full(shape, NONE)
    ax, ay, ayaw, av, av_des, akappa = (np.zeros(shape) for _ in range(6))
    idm = np.zeros(shape, dtype=bool)
    obeys = np.zeros(shape, dtype=bool)

    def put(slot, mask, k, s=None, lat=None, x=None, y=None, yaw=None, v=0.0, v_des=None, is_idm=False,
            kappa=0.0, obey=False):
        if s is not None:
            x, y, th = _place(k_a, s, lat)
            yaw = th if yaw is None else th + yaw
        m = mask
        kind[m, slot] = np.broadcast_to(k, (n,))[m]
        ax[m, slot] = np.broadcast_to(x, (n,))[m]
        ay[m, slot] = np.broadcast_to(y, (n,))[m]
        ayaw[m, slot] = np.broadcast_to(yaw, (n,))[m]
        av[m, slot] = np.broadcast_to(v, (n,))[m]
        av_des[m, slot] = np.broadcast_to(v if v_des is None else v_des, (n,))[m]
        idm[m, slot] = np.broadcast_to(is_idm, (n,))[m]
        akappa[m, slot] = np.broadcast_to(kappa, (n,))[m]
        obeys[m, slot] = np.broadcast_to(obey, (n,))[m]

    # slot 0, braking: a slow or stopped leader (vehicle, bicycle) or a static obstacle in the lane
    leader_kind = rng.choice([VEHICLE, VEHICLE, VEHICLE, VEHICLE, BICYCLE, STATIC, STATIC], n)
    # the key hazard lies within the (weather-reduced) perception range: fast roads and fog
    # give slower approaches, so the expert can still stop in time for what it sees
    seen_range = perception_range(fog, sun) - 4.0
    v0 = np.where(t == BRAKING, np.clip(v0, 4.0, np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(seen_range - 16.0, 4.0))),
                  v0)
    gap_min = v0 ** 2 / (2.0 * B_FEASIBLE * mu) + 6.0
    gap = np.minimum(np.maximum(u(8, 30), gap_min + u(0, 10)), seen_range - 3.0)
    v_lead = np.where((leader_kind == STATIC) | coin(0.5), 0.0, v0 * u(0.1, 0.5))
    put(0, t == BRAKING, leader_kind, s=gap + 3.0, lat=0.0, v=v_lead, is_idm=leader_kind != STATIC,
        kappa=k_a, obey=True)
    # slot 0, pedestrian: a pedestrian (or cyclist) crossing towards the ego lane
    side = np.where(coin(0.5), 1.0, -1.0)
    crosser = np.where(coin(0.85), PEDESTRIAN, BICYCLE)
    cross_s = 10.0 + u(0, 1) * np.clip(seen_range - 13.0, 1.0, 18.0)
    v_cross = np.where(crosser == PEDESTRIAN, u(1.0, 1.6), u(2.5, 4.5))
    cross_lat = side * np.where(crosser == PEDESTRIAN, u(2.2, 5.5), u(4.0, 9.0))
    put(0, t == PEDESTRIAN_T, crosser, s=cross_s, lat=cross_lat, yaw=-side * np.pi / 2, v=v_cross)
    v_ped_max = np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(cross_s - 6.0, 1.0))
    v0 = np.where(t == PEDESTRIAN_T, np.minimum(v0, v_ped_max), v0)
    # slot 0, red_light: sometimes a car already waiting at the stop line
    put(0, (t == RED_LIGHT) & coin(0.3), VEHICLE, s=l_a - 3.0, lat=0.0, v=0.0, is_idm=True, obey=True)
    v0 = np.where((t == RED_LIGHT) & (kind[:, 0] == VEHICLE),
                  np.minimum(v0, np.sqrt(2.0 * B_FEASIBLE * mu * np.maximum(l_a - 12.0, 1.0))), v0)

    # background traffic
    dens = town.traffic_density
    put(1, coin(min(0.8, 0.3 * dens)), VEHICLE, s=-u(9, 25), lat=0.0, v=v0 * u(0.8, 1.05), v_des=limit,
        is_idm=True, kappa=k_a, obey=True)
    adj_side = np.where(lanes_left > 0, 1.0, -1.0)
    has_adj = (lanes_left + lanes_right) > 0
    put(2, has_adj & coin(min(0.9, 0.4 * dens)), VEHICLE, s=u(-15, 35), lat=adj_side * road.LANE_WIDTH,
        v=limit * u(0.8, 1.0), is_idm=True, kappa=k_a, obey=True)
    onc_s = np.where(is_junction, l_a + u(25, 50), u(15, 60))
    put(3, (oncoming > 0) & coin(min(0.9, 0.4 * dens)), VEHICLE, s=onc_s,
        lat=road.LANE_WIDTH * (lanes_left + 1), yaw=np.pi, v=limit * u(0.7, 1.0), is_idm=True, kappa=-k_a)
    walk_side = np.where(coin(0.5), 1.0, -1.0)
    edge = np.where(walk_side > 0, road.LANE_WIDTH * (0.5 + lanes_left + oncoming), road.LANE_WIDTH * (0.5 + lanes_right))
    walk_back = coin(0.5)
    put(4, coin(min(0.9, 0.4 * town.pedestrian_density)), PEDESTRIAN, s=u(-10, 45),
        lat=walk_side * (edge + road.SHOULDER + 1.5), yaw=np.where(walk_back, np.pi, 0.0), v=u(0.8, 1.6),
        kappa=np.where(walk_back, -k_a, k_a))
    parked = ~is_junction & coin(0.3)
    put(5, parked, STATIC, s=u(-5, 45), lat=-(road.LANE_WIDTH * (0.5 + lanes_right) + road.SHOULDER + 1.2))
    cross_side = np.where(coin(0.5), 1.0, -1.0)
    put(5, (t == JUNCTION) & coin(0.6), VEHICLE, x=l_a + 0.5 * road.JUNCTION_BOX + cross_side * 1.75,
        y=-cross_side * (0.5 * road.JUNCTION_BOX + 4.0), yaw=cross_side * np.pi / 2, v=0.0, is_idm=True)

    size = np.zeros((n, NUM_SLOTS, 2))
    for k, (length, width) in _KIND_SIZE.items():
        size[kind == k] = (length, width)
    return SceneBatch(
        town=town.name, route=route_ids.astype(int), ego_v=v0, speed_limit=limit, command=command, k_a=k_a, l_a=l_a,
        branches=branches, lanes_left=lanes_left, lanes_right=lanes_right, oncoming_lanes=oncoming, light=light,
        light_elapsed=light_elapsed, precipitation=precipitation, fog=fog, wetness=wetness, sun_altitude=sun,
        kind=kind, ax=ax, ay=ay, ayaw=ayaw, av=av, alength=size[..., 0], awidth=size[..., 1], idm=idm,
        av_des=av_des, akappa=akappa, obeys_light=obeys)


def classify(scenes: SceneBatch) -> np.ndarray:
    """Scene type of each scene from its perceivable facts (priority top to bottom).

    red_light    a yellow or red light with its stop line ≤ JUNCTION_RELEVANT m ahead
    pedestrian   a pedestrian / cyclist crossing the ego lane (in it now or entering within
                 CROSSING_HORIZON s) ≤ CROSSING_RANGE m ahead along the route
    braking      a vehicle / cyclist / obstacle in the ego lane within max(10, 3 v) + 15 m
                 moving slower than 0.7 v along the route
    turn         command left/right with a junction ≤ JUNCTION_RELEVANT m ahead
    junction     command straight with a junction ≤ JUNCTION_RELEVANT m ahead
    speed_adjust faster than 1.05 × the limit, or than 1.1 × the curve's comfortable speed
    normal       otherwise
    """
    v = scenes.ego_v
    near_junction = scenes.l_a <= JUNCTION_RELEVANT
    path = scenes.route_path()[:, None]
    seen = scenes.perceived
    s_a, lat = path.project(scenes.ax, scenes.ay)  # (S, A)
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
    fast = (v > 1.05 * scenes.speed_limit) | (v > 1.1 * curve_speed(scenes.k_a))
    return np.select(
        [np.isin(scenes.light, (YELLOW, RED)) & near_junction, crossing.any(axis=1), blocking.any(axis=1),
         turn_cmd & near_junction, (scenes.command == STRAIGHT_CMD) & near_junction, fast],
        [RED_LIGHT, PEDESTRIAN_T, BRAKING, TURN, JUNCTION, SPEED_ADJUST], NORMAL)
