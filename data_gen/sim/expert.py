"""Rule-based expert planner, and the plan modifiers the perturbation families use.

In the spirit of CARLA's agents (DESIGN §8): follow the route, brake for leaders in the
lane, for pedestrians and cyclists whose path crosses the ego lane, for non-green lights,
slow for turns and curves.  The longitudinal plan integrates the Intelligent Driver Model
along the route path with every hazard as a (possibly moving) leader,

    a = A [1 − (v / v0(s))^4] − A max_j (s*_j / gap_j)^2,   s*_j = s0_j + v T + v (v − v_j) / (2 sqrt(A B)),

for PLAN_HORIZON = 4 s at 20 Hz (waypoints from the first 2.5 s, the target speed is the
planned speed at 4 s, so an action that ends braking says where braking is going); v0(s) is the speed limit capped by the turn
envelope sqrt(v_turn² + 2 B d) before a junction turn (v_turn = sqrt(a_lat R)) and the
curve speed sqrt(a_lat/|κ|) on curves.  Hazards, all projected on the route path:

* leaders: vehicles, cyclists and obstacles in the ego lane moving along it (speed v_j);
* crossers: anything moving across the lane (pedestrians, cyclists, cross traffic) that will
  be inside the ego's swept corridor within YIELD_HORIZON s: a standing leader at its
  crossing point until it has left the corridor (cross traffic its own light will hold is not);
* the stop line of a red light, or of a yellow one that can still be stopped for at B (or,
  harder, when the ego would not pass it before red), and of a stop sign until the ego has
  stood at it;
* turning left: the junction entry, while oncoming traffic reaches the junction within
  ONCOMING_GAP s (and until it has passed).

Only the actors the ego perceives (``perceived_at``: the box of the row's scene JSON) are
hazards; the speed limit is lowered by the weather factor of ``data_gen.sim.conflict`` (wet, fog,
night); the plan decelerates at most COMFORT_DECEL = 3 m/s² unless the kinematic deceleration a
hazard needs, (v − v_j)² / (2 (gap − 1 m)), exceeds it (an emergency, up to the tyres' limit);
a right turn ignores oncoming traffic (it does not cross its lanes).

For standing hazards the plan also brakes at the constant rate v²/(2 d) once that rate
reaches STOP_TRIGGER (or within STOP_CLOSE m of the stop point), so stops start early, stay
gentle instead of IDM's late peak, and end standing instead of IDM's slow creep.

The waypoints are the path poses at the planned arc lengths every 0.5 s, the target speed the
planned speed at PLAN_HORIZON (4 s); the same function re-plans from any state for closed-loop driving.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from data_gen.schema.actions import NUM_WAYPOINTS, WAYPOINT_DT
from data_gen.sim import conflict, road
from data_gen.sim.lights import YELLOW_TIME, light_at, light_phase
from data_gen.sim.plan_speed import (  # noqa: F401  (the plan's constants, re-exported)
    COMFORT_DECEL,
    GAP_STOP_LINE,
    PLAN_ACCEL,
    PLAN_BRAKE,
    PLAN_TIME_GAP,
    SLOW_GAIN,
    STOP_CLOSE,
    STOP_TRIGGER,
    plan_speeds,
)
from data_gen.sim.scenario import A_LAT_COMFORT, curve_speed
from data_gen.sim.scene_batch import (
    BICYCLE,
    EGO_LENGTH,
    EGO_WIDTH,
    GREEN,
    LIGHT_CROSS,
    NONE,
    PEDESTRIAN,
    PERCEPTION_BEHIND,
    PERCEPTION_LATERAL,
    RED,
    VEHICLE,
    YELLOW,
    SceneBatch,
)
from data_gen.sim.simulator import DT, EGO_MAX_BRAKE, IDM_COMFORT_BRAKE, WorldState, ego_frame

GAP_VEHICLE = 4.0  # [m] s0 behind a vehicle, cyclist or obstacle
GAP_CROSSER = 3.0  # [m] s0 before a crossing pedestrian's path
YIELD_HORIZON = conflict.CONFLICT_HORIZON_S  # [s] crossers entering the corridor later than this are ignored
CROSS_MARGIN = 0.8  # [m] clearance kept to a crossing actor on each side
LEADER_MATCH = 0.5 * road.LANE_WIDTH + 0.3  # [m] |lateral| of a leader in the ego lane
ONCOMING_GAP = conflict.ONCOMING_GAP_S  # [s] gap a left turn accepts in oncoming traffic
PLAN_RANGE = 60.0  # [m] hazards farther along the path are not planned for
LINE_COMMITTED = 1.5  # [m] once the ego's front is this far past the stop line it drives on
PLAN_HORIZON = 4.0  # [s] the target speed is the planned speed at this time


@dataclass
class PlanModifiers:
    """Per-candidate (S, C) changes to the expert plan; ``expert_modifiers`` is the identity."""

    ignore_hazards: np.ndarray  # bool: plan as if no hazard or light existed
    speed_scale: np.ndarray  # × speed limit
    ignore_turn_speed: np.ndarray  # bool: no slowing for turns and curves
    brake_delay: np.ndarray  # [s] hazards are ignored until this plan time
    decel_cap: np.ndarray  # [m/s^2] the plan never decelerates harder
    lateral_offset: np.ndarray  # [m] left +, reached at the last waypoint, growing as (t / 2.5 s)^1.5
    stop_decel: np.ndarray  # [m/s^2] > 0: brake to a standstill at this rate whatever the scene
    turn: np.ndarray  # road.STRAIGHT / LEFT / RIGHT to take at the junction, −1 = the command's
    ignore_lights: np.ndarray | None = None  # bool: plan as if no light or stop sign existed (None: False)

    def take(self, idx) -> PlanModifiers:
        return PlanModifiers(*(None if getattr(self, f.name) is None else getattr(self, f.name)[idx]
                               for f in fields(self)))


def expert_modifiers(shape) -> PlanModifiers:
    return PlanModifiers(np.zeros(shape, bool), np.ones(shape), np.zeros(shape, bool), np.zeros(shape),
                         np.full(shape, np.inf), np.zeros(shape), np.zeros(shape), np.full(shape, -1))


def candidate_paths(scenes: SceneBatch, mods: PlanModifiers) -> road.Path:
    """(S, C) route path of each candidate (the route's, or the modifier's turn)."""
    turn = np.where(mods.turn >= 0, mods.turn, scenes.turn[:, None])
    return scenes.path_of(turn)


def perceived_at(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C, A) bool: the actors the ego perceives in state ``st`` (``SceneBatch.perceived`` at that pose).

    The perception box of the row's scene JSON: present, −PERCEPTION_BEHIND <= x <= range,
    |y| <= PERCEPTION_LATERAL in the ego frame, range = ``scene_batch.perception_range`` (fog, night).
    The expert plans from these actors only, so its action is a function of the row's scene.
    """
    fx, fy = ego_frame(st)
    rng = scenes.perception_range[:, None, None]
    return (scenes.kind[:, None, :] != NONE) & (fx <= rng) & (fx >= -PERCEPTION_BEHIND) & (np.abs(fy) <= PERCEPTION_LATERAL)


def weather_factor(scenes: SceneBatch) -> np.ndarray:
    """(S,) [× limit] ``conflict.weather_speed_factor`` of each scene's weather (wet, fog, night)."""
    wet = (scenes.wetness >= conflict.WET_PCT) | (scenes.precipitation >= conflict.WET_PCT)
    f = np.ones(len(scenes))
    f = np.where(wet, np.minimum(f, conflict.WEATHER_SPEED_FACTOR["wet"]), f)
    f = np.where(scenes.fog >= conflict.FOG_PCT, np.minimum(f, conflict.WEATHER_SPEED_FACTOR["fog"]), f)
    return np.where(scenes.sun_altitude < conflict.NIGHT_SUN_DEG, np.minimum(f, conflict.WEATHER_SPEED_FACTOR["night"]), f)


class _Hazards(NamedTuple):
    """(S, C, A) hazards projected on the route path (``_hazards``)."""

    s: np.ndarray  # [m] position s_j along the path (a left turn's yield: the junction entry)
    v: np.ndarray  # [m/s] speed v_j along the path (0 for crossers and yields)
    half_len: np.ndarray  # [m] half length
    active_until: np.ndarray  # [s] plan time until which the hazard counts (< 0: never)
    gap0: np.ndarray  # [m] IDM standstill gap s0


def _corridor_times(lat: np.ndarray, v_lat: np.ndarray, h: np.ndarray):
    """(t_in, t_out [s], inside) of an actor at lateral offset ``lat`` [m] moving at ``v_lat`` [m/s] across the
    corridor |lat| < h the ego sweeps: 0 / inf when inside / not closing; t_out −1 when it never is inside."""
    closing = -np.sign(lat) * v_lat
    inside = np.abs(lat) < h
    t_in = np.where(inside, 0.0, np.where(closing > 0.05, (np.abs(lat) - h) / np.maximum(closing, 1e-6), np.inf))
    t_out = np.where(closing > 0.05, (np.abs(lat) + h) / np.maximum(closing, 1e-6),
                     np.where(inside, np.where(np.abs(v_lat) > 0.05, (h - np.abs(lat)) / np.maximum(np.abs(v_lat), 1e-6),
                                               np.inf), -1.0))
    return t_in, t_out, inside


def _held_by_cross_light(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C, A) cross traffic that its own red or yellow light will stop: it obeys the cross road's light,
    which is not green, and its line is farther than its comfortable stopping distance v² / (2 b)."""
    t_now = scenes.t0[:, None, None] + st.t
    cross_light = light_at(scenes.light[:, None, None], scenes.light_elapsed[:, None, None], t_now, cross=True)
    line_gap = ((scenes.aline_x[:, None, :] - st.ax) * np.cos(st.ayaw)
                + (scenes.aline_y[:, None, :] - st.ay) * np.sin(st.ayaw))
    return (scenes.obeys_light & (scenes.alight == LIGHT_CROSS))[:, None, :] & (cross_light != GREEN) & (
        line_gap > st.av ** 2 / (2.0 * IDM_COMFORT_BRAKE))


def _oncoming(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C, A) moving vehicles and cyclists heading against the ego (``conflict.ONCOMING_COS``)."""
    kind = scenes.kind[:, None, :]
    heading_rel = st.ayaw - st.eyaw[..., None]
    return (((kind == VEHICLE) | (kind == BICYCLE)) & (np.cos(heading_rel) < conflict.ONCOMING_COS)
            & (st.av >= conflict.STATIONARY_SPEED_MS))


def _left_turn_yield(st: WorldState, path: road.Path, s_ego, oncoming_seen: np.ndarray):
    """(yield_to, s_lin): the perceived oncoming traffic a left turn before its junction yields to at the
    entry (it reaches the far side of the junction box within ONCOMING_GAP and has not passed the entry
    by ONCOMING_PASSED_M), and each actor's distance s_lin [m] along the approach axis (straight on
    through the junction, not the turning path)."""
    l_a = path.l_a[..., None]
    ex, ey, eth = path.pose(path.l_a)
    s_lin = l_a + (st.ax - ex[..., None]) * np.cos(eth)[..., None] + (st.ay - ey[..., None]) * np.sin(eth)[..., None]
    to_box = (s_lin - (l_a + road.JUNCTION_BOX)) / np.maximum(st.av, 0.1)
    yield_to = (oncoming_seen & (path.k_b[..., None] > 1e-6) & (s_ego[..., None] < l_a)
                & (s_lin > l_a - conflict.ONCOMING_PASSED_M) & (to_box < ONCOMING_GAP))
    return yield_to, s_lin


def _hazards(scenes: SceneBatch, st: WorldState, path: road.Path, s_ego) -> _Hazards:
    """Leaders, crossers and a left turn's oncoming traffic (module doc), only as far as the ego perceives
    them (the row's scene: one observation for expert, scene JSON and text)."""
    p = path[..., None]
    s_j, lat = p.project(st.ax, st.ay)
    _, _, th = p.pose(s_j)
    vx, vy = st.av * np.cos(st.ayaw), st.av * np.sin(st.ayaw)
    v_along = vx * np.cos(th) + vy * np.sin(th)
    v_lat = -vx * np.sin(th) + vy * np.cos(th)
    kind = scenes.kind[:, None, :]
    half_w = 0.5 * scenes.awidth[:, None, :]
    seen = perceived_at(scenes, st)
    ahead = seen & (s_j > s_ego[..., None]) & (s_j < s_ego[..., None] + PLAN_RANGE)
    across = (np.abs(v_lat) > 0.3) & (np.abs(v_lat) >= 0.5 * np.abs(v_along))
    leader = ahead & ~across & (kind != PEDESTRIAN) & (np.abs(lat) < LEADER_MATCH + half_w)
    t_in, t_out, inside = _corridor_times(lat, v_lat, 0.5 * EGO_WIDTH + CROSS_MARGIN + half_w)
    standing_ped = ahead & (kind == PEDESTRIAN) & inside
    crosser = ((ahead & (across | standing_ped) & (t_in < YIELD_HORIZON) & (t_out > 0.0))
               & ~_held_by_cross_light(scenes, st)) | standing_ped
    oncoming = _oncoming(scenes, st)
    # a right turn does not cross the oncoming lanes: oncoming traffic is neither crosser nor leader
    # (projected on the turn's exit it looked like one, #13)
    right_turn = path.k_b[..., None] < -1e-6
    crosser &= ~(oncoming & right_turn)
    leader &= ~(oncoming & right_turn)
    yield_to, s_lin = _left_turn_yield(st, path, s_ego, oncoming & seen)
    leader &= ~yield_to
    crosser &= ~yield_to
    l_a = path.l_a[..., None]
    active_until = np.where(leader, np.inf, np.where(crosser, t_out, np.where(
        yield_to, (s_lin - l_a + conflict.ONCOMING_PASSED_M) / np.maximum(st.av, 0.1), -1.0)))
    return _Hazards(np.where(yield_to, l_a, s_j), np.where(leader, v_along, 0.0),
                    np.where(leader, 0.5 * scenes.alength[:, None, :], np.where(yield_to, 0.0, 0.5)), active_until,
                    np.where(leader, GAP_VEHICLE, np.where(yield_to, GAP_STOP_LINE, GAP_CROSSER)))


class _Envelope(NamedTuple):
    """What v0(s) (``speed_envelope``) takes from the scene, path and modifiers: fixed along a plan."""

    limit: np.ndarray  # [m/s] limit × speed_scale (× weather factor at or below the limit)
    turning: np.ndarray  # bool: the junction piece is a turn
    v_turn_sq: np.ndarray  # [m²/s²] comfortable turn speed squared, A_LAT_COMFORT / |k_b|
    l_a: np.ndarray  # [m] junction entry
    next_start: np.ndarray  # [m] junction exit, the next road's start
    curve_a: np.ndarray  # [m/s] curve speed of the approach
    next_on: np.ndarray  # bool: a next road is modelled (l_c > 0)
    next_end: np.ndarray  # [m] the next road's end
    curve_c_sq: np.ndarray  # [m²/s²] curve speed of the next road, squared
    free: np.ndarray  # bool: no slowing for turns and curves (``ignore_turn_speed``)


def _envelope(scenes: SceneBatch, path: road.Path, mods: PlanModifiers) -> _Envelope:
    wf = weather_factor(scenes)[:, None]
    limit = scenes.speed_limit[:, None] * np.where(mods.speed_scale > 1.0, mods.speed_scale, mods.speed_scale * wf)
    v_turn = np.sqrt(A_LAT_COMFORT / np.maximum(np.abs(path.k_b), 1e-6))
    next_start = path.l_a + path.l_b
    return _Envelope(limit, np.abs(path.k_b) > 1e-6, v_turn ** 2, path.l_a, next_start, curve_speed(path.k_a),
                     path.l_c > 0, next_start + path.l_c, curve_speed(path.k_c) ** 2, mods.ignore_turn_speed)


def _stop_line(scenes: SceneBatch, st: WorldState, path: road.Path, s, v, mods: PlanModifiers) -> np.ndarray:
    """(S, C) bool: the plan stops at the junction entry: a red light; a yellow one if stopping is comfortable
    at PLAN_BRAKE, or if the front would not pass the line before red and a harder stop (up to the tyres'
    limit) still holds it; a stop sign until the ego has stood there (``WorldState.stopped``); never once
    the front is LINE_COMMITTED past the line."""
    light, in_state = light_phase(scenes.light, scenes.light_elapsed, scenes.t0 + st.t)
    light, in_state = light[:, None], in_state[:, None]
    line_gap = path.l_a - s - 0.5 * EGO_LENGTH
    comfortable = v ** 2 / (2.0 * PLAN_BRAKE) <= line_gap - 1.0
    late = (line_gap / np.maximum(v, 0.1) >= YELLOW_TIME - in_state) & (
        v ** 2 / (2.0 * EGO_MAX_BRAKE * scenes.friction[:, None]) <= line_gap)
    line = (((light == RED) | ((light == YELLOW) & (comfortable | late)))
            & (line_gap > -LINE_COMMITTED) & scenes.has_junction[:, None])
    line |= scenes.stop_sign[:, None] & ~st.stopped & (line_gap > -LINE_COMMITTED)
    if mods.ignore_lights is not None:
        line &= ~mods.ignore_lights
    return line


def plan(scenes: SceneBatch, st: WorldState, mods: PlanModifiers) -> np.ndarray:
    """(S, C, 11) waypoint actions, in each candidate's ego frame at state ``st`` (module doc)."""
    path = candidate_paths(scenes, mods)
    s, _ = path.project(st.ex, st.ey)
    v = st.ev
    hz = _hazards(scenes, st, path, s)
    shape, n_hz = s.shape, hz.s.shape[-1]
    max_brake = np.minimum(EGO_MAX_BRAKE * scenes.friction[:, None], mods.decel_cap)
    env = road.broadcast_stack(_envelope(scenes, path, mods), shape)
    hazards = road.broadcast_stack((*hz, np.abs(hz.v) < 0.5), shape + (n_hz,))
    fixed = road.broadcast_stack((_stop_line(scenes, st, path, s, v, mods), path.l_a, ~mods.ignore_hazards,
                                  mods.brake_delay, mods.stop_decel > 0, -mods.stop_decel, -max_brake), shape)
    s_wp, v_end = plan_speeds(s.ravel(), np.broadcast_to(v, shape).ravel(), env.reshape(10, -1),
                              hazards.reshape(6, -1, n_hz), fixed.reshape(7, -1), int(round(PLAN_HORIZON / DT)), DT,
                              int(round(WAYPOINT_DT / DT)), NUM_WAYPOINTS)
    return waypoints_on_path(path, s_wp.reshape(shape + (NUM_WAYPOINTS,)), v_end.reshape(shape), st, mods)


def waypoints_on_path(path: road.Path, s_wp: np.ndarray, v_end: np.ndarray, st: WorldState,
                      mods: PlanModifiers) -> np.ndarray:
    """Action numbers of path poses at arc lengths ``s_wp`` (S, C, 5), shifted by the lateral modifier."""
    x, y, th = path[..., None].pose(s_wp)
    grow = (np.arange(1, NUM_WAYPOINTS + 1) / NUM_WAYPOINTS) ** 1.5
    off = mods.lateral_offset[..., None] * grow
    x, y = x - off * np.sin(th), y + off * np.cos(th)
    c, sn = np.cos(st.eyaw)[..., None], np.sin(st.eyaw)[..., None]
    dx, dy = x - st.ex[..., None], y - st.ey[..., None]
    fx, fy = dx * c + dy * sn, -dx * sn + dy * c
    out = np.empty(s_wp.shape[:-1] + (2 * NUM_WAYPOINTS + 1,))
    out[..., 0:2 * NUM_WAYPOINTS:2] = fx
    out[..., 1:2 * NUM_WAYPOINTS:2] = fy
    out[..., -1] = v_end
    return out
