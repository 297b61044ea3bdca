"""Vectorised kinematic simulator: ego bicycle model, IDM traffic, waypoint tracking, rollouts.

Layers (DESIGN §8): road geometry (``road``) → kinematics (this module: the ego is a
kinematic bicycle, actors move along their heading with yaw rate v·κ) → behaviours (IDM
vehicles and cyclists that stop for leaders, the ego and their own non-green light; lane
keeping of lane traffic along the route window; waiting actors started by the ego's
approach; pedestrians that walk at their speed and wait for a car standing in their way;
static obstacles; the light cycle of ``lights``) → scenarios (``scenario``).  This is the
one world: data-generation rollouts and closed-loop routes (``route_drive``) both call
``step``.

Every state array is (S, C) for the ego and (S, C, A) for actors: S scenes, C candidate
actions rolled out side by side from the same scene state, A actor slots.  A counterfactual
rollout of C candidates is one broadcast, with no copy of any Python object.

The ego follows an action (five waypoints 0.5 s apart + a target speed) with a tracker:
feed-forward on the speed the waypoints imply plus PD on the distance they ask for by time t,
``a = dv_ref/dt + K_V (v_ref − v) + K_S (s_ref(t) − s_travelled)`` (``Tracker.controls``), and pure pursuit on the waypoint
polyline, ``δ = atan(2 L sin α / L_d)``.  Friction μ bounds braking (μ g) and the lateral
acceleration v·ω (μ g): too fast in a turn, the car understeers off the road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numba
import numpy as np

from data_gen.schema.actions import NUM_WAYPOINTS, WAYPOINT_DT
from data_gen.sim import road
from data_gen.sim.lights import light_at
from data_gen.sim.scene_batch import (
    EGO_LENGTH,
    EGO_WIDTH,
    GREEN,
    LIGHT_CROSS,
    NONE,
    PEDESTRIAN,
    YELLOW,
    SceneBatch,
)

DT = 0.05  # [s] physics step (20 Hz)
G = 9.81  # [m/s^2]
WHEELBASE = 2.9  # [m]
MAX_STEER = 0.6  # [rad] front-wheel angle at full lock
EGO_MAX_ACCEL = 3.5  # [m/s^2]
EGO_MAX_BRAKE = 8.0  # [m/s^2] on a dry road (× μ)
K_V = 2.0  # [1/s] tracker speed gain
K_S = 1.0  # [1/s^2] tracker distance gain (with K_V: critically damped)
EXTENSION_POINTS = 8  # points of the arc that continues an action's polyline past its last waypoint
EXTENSION_LENGTH = 24.0  # [m] length of that arc
MAX_EXTENSION_CURVATURE = 0.2  # [1/m]
CURVATURE_MIN_SEGMENT = 0.5  # [m] shorter waypoint segments (rounded to 0.1 m) give no curvature
SETTLE_TIME = 1.0  # [s] after the last waypoint the speed reference reaches the target speed
SETTLE_RATE = 3.0  # [m/s^2] acceleration bound when settling on the target speed after the waypoints
LOOKAHEAD_MIN = 3.0  # [m] pure-pursuit look-ahead distance at standstill
LOOKAHEAD_TIME = 0.5  # [s] look-ahead grows with speed: L_d = max(LOOKAHEAD_MIN, v · this)
IDM_ACCEL = 1.5  # [m/s^2] IDM maximum acceleration of traffic
IDM_COMFORT_BRAKE = 2.5  # [m/s^2] IDM comfortable deceleration
IDM_TIME_GAP = 1.5  # [s]
IDM_MIN_GAP = 2.5  # [m]
IDM_MAX_BRAKE = 7.0  # [m/s^2] traffic braking limit (× μ)
LANE_MATCH = 1.6  # [m] an object within this lateral offset of an actor's lane is in its lane
FOOTPRINT_MARGIN = 0.3  # [m] ... or whose footprint comes this close to the actor's own


TRAFFIC_EVERY = 4  # steps between traffic decisions (IDM, lane keeping, start triggers: 5 Hz)
LANE_K_HEADING = 0.28  # [1/m per rad] lane keeping of actors: curvature per heading error
LANE_K_OFFSET = 0.02  # [1/m^2] ... per lateral error (with the above: critically damped)
MAX_ACTOR_CURVATURE = 0.3  # [1/m]
MAX_LANE_BEND = 0.5  # [-] |k d| above this: the lane at offset d has no usable offset curve of the turn
STOPPED_SPEED = 0.3  # [m/s] below this within STOP_LINE_ZONE m of a stop-sign line the ego has stopped
STOP_LINE_ZONE = 5.0  # [m]


@dataclass
class WorldState:
    """Ego (S, C) and actor (S, C, A) state in the scene frame; t [s] since the scene's start.

    ``n`` counts physics steps: traffic decisions (``act_a``, ``ak``, ``started``) are taken
    every TRAFFIC_EVERY steps inside ``step``, so whoever steps the world gets the same traffic.
    """

    t: float
    ex: np.ndarray
    ey: np.ndarray
    eyaw: np.ndarray
    ev: np.ndarray
    ea: np.ndarray  # [m/s^2] last applied ego acceleration
    ax: np.ndarray
    ay: np.ndarray
    ayaw: np.ndarray
    av: np.ndarray
    ak: np.ndarray  # (S, C, A) [1/m] curvature an actor follows now (yaw rate v·ak)
    act_a: np.ndarray  # (S, C, A) [m/s^2] traffic acceleration of the last decision
    started: np.ndarray  # (S, C, A) bool: a waiting actor (atrigger > 0) has started
    stopped: np.ndarray  # (S, C) bool: the ego has stood at the stop-sign line
    held: np.ndarray  # (S, C, A) bool: a pedestrian waits for the ego standing in its way
    n: int = 0

    def take(self, idx) -> WorldState:
        return WorldState(self.t, *(getattr(self, f.name)[idx] for f in fields(self)[1:-1]), self.n)

    def copy(self) -> WorldState:
        return WorldState(self.t, *(getattr(self, f.name).copy() for f in fields(self)[1:-1]), self.n)

    def repeat(self, num_candidates: int) -> WorldState:
        """The (S, 1) state of each scene copied to ``num_candidates`` side-by-side candidates."""
        def rep(a):
            return np.repeat(a[:, :1], num_candidates, axis=1)
        return WorldState(self.t, *(rep(getattr(self, f.name)) for f in fields(self)[1:-1]), self.n)


def initial_state(scenes: SceneBatch, num_candidates: int) -> WorldState:
    """Every candidate starts from the scene: the ego at its pose, the actors where the scene puts them."""
    s, c = len(scenes), num_candidates
    ego = lambda v: np.broadcast_to(np.asarray(v, float)[..., None], (s, c)).copy()  # noqa: E731
    act = lambda a: np.broadcast_to(a[:, None, :], (s, c, a.shape[1])).copy()  # noqa: E731
    a = scenes.kind.shape[1]
    return WorldState(0.0, ego(scenes.ego_x), ego(scenes.ego_y), ego(scenes.ego_yaw), ego(scenes.ego_v),
                      ego(np.zeros(s)), act(scenes.ax), act(scenes.ay), act(scenes.ayaw), act(scenes.av),
                      act(scenes.akappa), np.zeros((s, c, a)), act(scenes.atrigger <= 0.0), np.zeros((s, c), bool),
                      np.zeros((s, c, a), bool), 0)


# --------------------------------------------------------------------------- traffic behaviour
def idm_accel(v, v_des, gap, v_lead, accel=IDM_ACCEL, brake=IDM_COMFORT_BRAKE, time_gap=IDM_TIME_GAP,
              min_gap=IDM_MIN_GAP):
    """Intelligent Driver Model: a = a_max [1 − (v/v0)^4 − (s*/s)^2],
    s* = s0 + max(0, v T + v (v − v_lead) / (2 sqrt(a_max b)))."""
    free = 1.0 - (v / np.maximum(v_des, 0.1)) ** 4
    s_star = min_gap + np.maximum(0.0, v * time_gap + v * (v - v_lead) / (2.0 * np.sqrt(accel * brake)))
    return accel * (free - (s_star / np.maximum(gap, 0.1)) ** 2)


class _Leading(NamedTuple):
    """The IDM actors of a scene batch and what their leader search takes from the scenes (``_leading``)."""

    i_s: np.ndarray  # (N,) scene and slot of each IDM actor
    i_a: np.ndarray
    olen: np.ndarray  # (N, 1, A+1) [m] length of each object of its scene (the actors, then the ego)
    present: np.ndarray  # (N, 1, A+1) bool: the object exists
    match: np.ndarray  # (N, 1, A+1) [m] |lateral| within which an object is in the actor's way
    length: np.ndarray  # (N, 1, 1) [m] the actor's length


def _leading(scenes: SceneBatch, cache: dict | None = None) -> _Leading:
    """``_Leading`` of ``scenes`` (kept in ``cache``, ``StepFixed.cache``, while the scenes do not change)."""
    if cache is not None and "leading" in cache:
        return cache["leading"]
    i_s, i_a = np.nonzero(scenes.idm & (scenes.kind != NONE))  # only IDM actors decide: a gather, N of them
    olen = np.concatenate([scenes.alength, np.full((len(scenes), 1), EGO_LENGTH)], axis=-1)[i_s][:, None, :]
    present = np.concatenate([scenes.kind != NONE, np.ones((len(scenes), 1), bool)], axis=-1)[i_s][:, None, :]
    owid = np.concatenate([scenes.awidth, np.full((len(scenes), 1), EGO_WIDTH)], axis=-1)[i_s][:, None, :]
    match = np.maximum(LANE_MATCH, 0.5 * (scenes.awidth[i_s, i_a][:, None, None] + owid) + FOOTPRINT_MARGIN)
    out = _Leading(i_s, i_a, olen, present, match, scenes.alength[i_s, i_a][:, None, None])
    if cache is not None:
        cache["leading"] = out
    return out


def _nearest_leader(st: WorldState, ld: _Leading):
    """(gap [m], v_lead [m/s]), (N, C), of IDM actor (i_s, i_a)'s leader: the nearest object (ego or
    actor) ahead in its way, within LANE_MATCH of its lane (bent by its curvature κ: offset κ dx²/2) or
    with a footprint reaching into its own (a car standing across the lane in a junction leads too);
    gap bumper to bumper, v_lead along the actor's heading; inf gap without a leader."""
    n_c = st.ex.shape[1]
    gap, v_lead = np.empty((len(ld.i_s), n_c)), np.empty((len(ld.i_s), n_c))
    _leaders(ld.i_s, ld.i_a, st.ax, st.ay, st.ayaw, st.av, st.ak, st.ex, st.ey, st.eyaw, st.ev, ld.present, ld.match,
             ld.length, ld.olen, gap, v_lead)
    return gap, v_lead


@numba.njit(cache=True)
def _leaders(i_s, i_a, ax, ay, ayaw, av, ak, ex, ey, eyaw, ev, present, match, length, olen, gap_out, v_out):
    """``_nearest_leader`` compiled: object o of the scene (its actors, then the ego at index A) in actor (i_s, i_a)'s
    frame at dx ahead, dy left; in its lane when present, dx > 0 and |dy − κ dx²/2| < match (never itself);
    the nearest by bumper gap dx − (length + olen_o)/2 (the first on ties), v_lead = v_o cos(ψ_o − ψ)."""
    n_a = ax.shape[2]
    for n in range(i_s.size):
        i, me = i_s[n], i_a[n]
        for c in range(ax.shape[1]):
            xi, yi, yawi, kappa = ax[i, c, me], ay[i, c, me], ayaw[i, c, me], ak[i, c, me]
            co, sn = math.cos(yawi), math.sin(yawi)
            best, lead = math.inf, 0
            for o in range(n_a + 1):
                ox, oy = (ax[i, c, o], ay[i, c, o]) if o < n_a else (ex[i, c], ey[i, c])
                dx = (ox - xi) * co + (oy - yi) * sn
                dy = -(ox - xi) * sn + (oy - yi) * co
                if o != me and present[n, 0, o] and dx > 0.0 and abs(dy - 0.5 * kappa * dx ** 2) < match[n, 0, o]:
                    g = dx - 0.5 * (length[n, 0, 0] + olen[n, 0, o])
                    if g < best:
                        best, lead = g, o
            oyaw, ov = (ayaw[i, c, lead], av[i, c, lead]) if lead < n_a else (eyaw[i, c], ev[i, c])
            gap_out[n, c], v_out[n, c] = best, ov * math.cos(oyaw - yawi)


def _stop_line_gap(scenes: SceneBatch, st: WorldState, i_s, i_a):
    """(N, C) [m] the IDM gap to IDM actor (i_s, i_a)'s own stop line (aline_x, aline_y) as a standing
    leader, line distance + IDM_MIN_GAP − 1 m: while it obeys a light (the ego approach's or the cross
    road's, ``alight``) that is not green, yellow only when it can still stop at IDM_COMFORT_BRAKE;
    inf otherwise."""
    x, y, yaw, v = (a[i_s, :, i_a] for a in (st.ax, st.ay, st.ayaw, st.av))
    t = scenes.t0[i_s][:, None] + st.t
    light0 = scenes.light[i_s][:, None]
    light = light_at(light0, scenes.light_elapsed[i_s][:, None], t, cross=(scenes.alight[i_s, i_a] == LIGHT_CROSS)[:, None])
    line_gap = ((scenes.aline_x[i_s, i_a][:, None] - x) * np.cos(yaw) + (scenes.aline_y[i_s, i_a][:, None] - y)
                * np.sin(yaw) - 0.5 * scenes.alength[i_s, i_a][:, None])
    stoppable = v ** 2 / (2.0 * IDM_COMFORT_BRAKE) < line_gap
    must_stop = (scenes.obeys_light[i_s, i_a][:, None] & (light != GREEN) & (light0 != 0)
                 & (line_gap > -0.5) & ((light != YELLOW) | stoppable))
    return np.where(must_stop, np.maximum(line_gap + IDM_MIN_GAP - 1.0, 0.1), np.inf)


def actor_accel(scenes: SceneBatch, st: WorldState, cache: dict | None = None) -> np.ndarray:
    """(S, C, A) IDM acceleration of IDM actors (0 for the others).

    Leaders: the nearest object (ego or actor) ahead within LANE_MATCH of the actor's lane
    (lane bent by its curvature κ: expected offset κ dx²/2); light-obeying actors also see
    their stop line (aline_x, aline_y) as a standing leader while their light (the ego
    approach's or the cross road's, ``alight``) is not green (yellow only when they can still
    stop at IDM_COMFORT_BRAKE).  ``cache``: see ``_leading``.
    """
    out = np.zeros(st.ax.shape)
    ld = _leading(scenes, cache)
    i_s, i_a = ld.i_s, ld.i_a
    if len(i_s) == 0:
        return out
    gap_min, v_lead = _nearest_leader(st, ld)
    line_gap = _stop_line_gap(scenes, st, i_s, i_a)
    use_line = line_gap < gap_min
    gap_min = np.where(use_line, line_gap, gap_min)
    v_lead = np.where(use_line, 0.0, v_lead)
    v = st.av[i_s, :, i_a]
    v_des = scenes.av_des[i_s, i_a][:, None]
    a = idm_accel(v, v_des, gap_min, np.where(np.isfinite(gap_min), v_lead, v))
    mu = scenes.friction[i_s][:, None]
    a = np.clip(a, -IDM_MAX_BRAKE * mu, IDM_ACCEL)
    a = np.where(v_des < 0.1, -IDM_MAX_BRAKE * mu, a)  # a parked IDM actor stays parked
    out[i_s, :, i_a] = a
    return out


class _Followers(NamedTuple):
    """The lane followers of a scene batch at one (S, C, A) state shape (``_followers``), gathered once."""

    i_s: np.ndarray  # (N,) scene, candidate and actor slot of each follower
    i_c: np.ndarray
    i_a: np.ndarray
    path: road.Path  # (N,) the route path of its scene
    lane: np.ndarray  # (N,) [m] its lane offset d
    covered_end: np.ndarray  # (N,) [m] end of the window's modelled pieces (+ 30 m)
    turn_start: np.ndarray  # (N,) [m] the junction piece's start and end
    turn_end: np.ndarray
    junction: np.ndarray  # (N,) bool: the window has a junction


def _followers(scenes: SceneBatch, shape: tuple, cache: dict | None = None) -> _Followers | None:
    """Lane followers (finite ``alane``, present, IDM) of ``scenes`` at state shape ``shape``; None when there
    are none.  ``cache`` (``StepFixed.cache``) keeps them while the scenes do not change."""
    cache = {} if cache is None else cache
    key = ("followers", shape)
    if key not in cache:
        follow = np.broadcast_to((np.isfinite(scenes.alane) & (scenes.kind != NONE) & scenes.idm)[:, None, :], shape)
        if not follow.any():
            cache[key] = None
        else:
            i_s, i_c, i_a = np.nonzero(follow)  # only the lane followers: a gather, not the (S, C, A) block
            path = scenes.route_path()[i_s]
            cache[key] = _Followers(i_s, i_c, i_a, path, scenes.alane[i_s, i_a],
                                    path.l_a + path.l_b + path.l_c + 30.0, path.l_a, path.l_a + path.l_b,
                                    scenes.junction[i_s])
    return cache[key]


def lane_curvature(scenes: SceneBatch, st: WorldState, cache: dict | None = None) -> np.ndarray:
    """(S, C, A) curvature [1/m] that keeps lane-following actors (finite ``alane``) on their lane.

    The lane is the route path offset by ``alane`` d (left +), curvature k / (1 − k d), driven
    either way (an oncoming actor drives it reversed: −k / (1 − k d)).  Lane keeping
    κ = κ_lane − LANE_K_HEADING·e_ψ − LANE_K_OFFSET·e_d, with e_ψ the heading error and e_d
    the offset to the actor's left of its lane.  Actors behind the window start keep theirs; a
    lane whose offset curve through a junction turn would be too tight (|k d| > MAX_LANE_BEND)
    is driven straight across the junction (κ = 0).  ``cache``: see ``_followers``.
    """
    fo = _followers(scenes, st.ak.shape, cache)
    if fo is None:
        return st.ak
    i_s, i_c, i_a, path, d = fo.i_s, fo.i_c, fo.i_a, fo.path, fo.lane
    yaw = st.ayaw[i_s, i_c, i_a]
    s, lat = path.project(st.ax[i_s, i_c, i_a], st.ay[i_s, i_c, i_a])
    _, _, th = path.pose(s)
    k = path.curvature_at(s)
    rev = np.cos(yaw - th) < 0.0
    sign = np.where(rev, -1.0, 1.0)
    k_lane = sign * k / np.maximum(1.0 - k * d, 0.2)
    e_psi = np.angle(np.exp(1j * (yaw - th - np.where(rev, np.pi, 0.0))))
    e_d = sign * (lat - d)
    kappa = np.clip(k_lane - LANE_K_HEADING * e_psi - LANE_K_OFFSET * e_d, -MAX_ACTOR_CURVATURE, MAX_ACTOR_CURVATURE)
    covered = (s > 0.5) & (s < fo.covered_end)  # on the window's modelled pieces
    ok = covered & (np.abs(lat - d) < LANE_MATCH + 1.0)
    # a lane offset as large as the turn's radius has no offset curve: that lane goes straight across
    crossing = (np.abs(k * d) > MAX_LANE_BEND) & fo.junction & (s >= fo.turn_start) & (s < fo.turn_end)
    kappa = np.where(crossing, 0.0, kappa)
    out = st.ak.copy()
    out[i_s[ok], i_c[ok], i_a[ok]] = kappa[ok]
    return out


def _ego_at_stop_sign(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C) bool: the ego stands within STOP_LINE_ZONE m before a stop-sign line now."""
    out = np.zeros(st.ev.shape, bool)
    i_s, i_c = np.nonzero(scenes.stop_sign[:, None] & (st.ev < STOPPED_SPEED))
    if len(i_s):
        s, _ = scenes.route_path()[i_s].project(st.ex[i_s, i_c], st.ey[i_s, i_c])
        gap = scenes.l_a[i_s] - s - 0.5 * EGO_LENGTH
        out[i_s, i_c] = (gap > -1.0) & (gap < STOP_LINE_ZONE)
    return out


WALK_CLEARANCE = 1.0  # [m] a pedestrian stops when the ego's side is this close ahead of it


def pedestrians_held(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C, A) bool: pedestrians that would walk into the ego (its footprint within
    WALK_CLEARANCE m ahead of them, across their path): they wait instead."""
    ped = (scenes.kind == PEDESTRIAN)[:, None, :]
    c, sn = np.cos(st.ayaw), np.sin(st.ayaw)
    dx, dy = st.ex[..., None] - st.ax, st.ey[..., None] - st.ay
    ahead, side = dx * c + dy * sn, -dx * sn + dy * c
    rel = np.abs(np.sin(st.eyaw[..., None] - st.ayaw))  # 1 when the ego stands across the pedestrian's path
    half_along = 0.5 * EGO_WIDTH * rel + 0.5 * EGO_LENGTH * (1.0 - rel)
    half_side = 0.5 * EGO_LENGTH * rel + 0.5 * EGO_WIDTH * (1.0 - rel)
    return ped & (ahead > 0.0) & (ahead < half_along + WALK_CLEARANCE + 0.3) & (np.abs(side) < half_side + 0.3)


class StepFixed(NamedTuple):
    """What ``step`` takes from a scene batch's actors and friction (``step_fixed``): valid while they do not
    change (a rollout, a drive; closed-loop driving spawns and removes actors between steps)."""

    max_brake: np.ndarray  # (S, 1) [m/s²] −EGO_MAX_BRAKE μ: the ego's braking bound
    grip: np.ndarray  # (S, 1) [m/s²] μ g: the lateral acceleration bound
    trigger: np.ndarray  # (S, 1, A) [m] ``atrigger``
    waiting: np.ndarray | None  # (S, 1, A) bool: waiting actors (atrigger > 0); None: there are none
    walker: np.ndarray | None  # (S, 1, A) bool: pedestrians that walk (not IDM); None: there are none
    av_des: np.ndarray  # (S, 1, A) [m/s]
    pedestrians: bool  # the batch has pedestrians (else none is ever held)
    cache: dict  # what ``actor_accel`` and ``lane_curvature`` gather once (IDM actors, lane followers by shape)


def step_fixed(scenes: SceneBatch) -> StepFixed:
    """``StepFixed`` of ``scenes`` as they are now: pass it to every ``step`` of a rollout or drive."""
    mu = scenes.friction[:, None]
    trigger = scenes.atrigger[:, None, :]
    waiting = trigger > 0.0
    walker = (scenes.kind == PEDESTRIAN)[:, None, :] & ~scenes.idm[:, None, :]
    return StepFixed(-EGO_MAX_BRAKE * mu, mu * G, trigger, waiting if waiting.any() else None,
                     walker if walker.any() else None, scenes.av_des[:, None, :],
                     bool((scenes.kind == PEDESTRIAN).any()), {})


def _traffic(scenes: SceneBatch, st: WorldState, fx: StepFixed):
    """The traffic's decision at ``st``: (IDM accel, lane curvature, started, stopped, held) (``step``)."""
    act_a = actor_accel(scenes, st, fx.cache)
    ak = lane_curvature(scenes, st, fx.cache)
    if fx.waiting is None:  # no actor waits for the ego: none starts
        started = st.started.copy()
    else:
        near = np.hypot(st.ax - st.ex[..., None], st.ay - st.ey[..., None]) < fx.trigger
        started = st.started | near
    stopped = st.stopped | _ego_at_stop_sign(scenes, st)
    held = pedestrians_held(scenes, st) if fx.pedestrians else np.zeros(st.ax.shape, bool)
    return act_a, ak, started, stopped, held


def step(scenes: SceneBatch, st: WorldState, accel: np.ndarray, steer: np.ndarray, dt: float = DT,
         fixed: StepFixed | None = None) -> WorldState:
    """Advance one step: ego kinematic bicycle under (accel [m/s^2], steer [rad]), actors by traffic.

    Every TRAFFIC_EVERY steps the traffic decides (IDM acceleration, lane-keeping curvature,
    waiting actors that start once the ego is within ``atrigger`` m, the stop-sign memory).
    ``fixed``: ``step_fixed(scenes)``, made once for steps between which the scenes' actors do not change.
    """
    fx = step_fixed(scenes) if fixed is None else fixed
    if st.n % TRAFFIC_EVERY == 0:
        act_a, ak, started, stopped, held = _traffic(scenes, st, fx)
    else:
        act_a, ak, started, stopped, held = st.act_a, st.ak, st.started, st.stopped, st.held
    shape, a_shape = st.ex.shape, st.ax.shape
    ego = np.empty((5,) + shape)  # x, y, yaw, v, a after the step
    actors = np.empty((4,) + a_shape)  # x, y, yaw, v
    no = np.zeros((shape[0], 1, a_shape[-1]), bool)
    _integrate(st.ex, st.ey, st.eyaw, st.ev, np.broadcast_to(accel, shape),
               np.tan(np.clip(np.broadcast_to(steer, shape), -MAX_STEER, MAX_STEER)), fx.max_brake, fx.grip,
               st.ax, st.ay, st.ayaw, st.av, act_a, ak, started, held, no if fx.waiting is None else fx.waiting,
               no if fx.walker is None else fx.walker, fx.av_des, dt, ego, actors)
    return WorldState(st.t + dt, *ego, *actors, ak, act_a, started, stopped, held, st.n + 1)


@numba.njit(cache=True)
def _integrate(ex, ey, eyaw, ev, accel, tan_steer, max_brake, grip, ax, ay, ayaw, av, act_a, ak, started, held,
               waiting, walker, av_des, dt, ego, actors):
    """``step``'s integration (midpoint rule), ego (S, C) and actors (S, C, A), into ``ego`` (5, S, C) and
    ``actors`` (4, S, C, A); ``max_brake``, ``grip`` (S, 1) and ``waiting``, ``walker``, ``av_des`` (S, 1, A) of
    ``StepFixed``.

    Ego: a = clip(accel, max_brake, EGO_MAX_ACCEL), at least −v/dt (braking never reverses); ω = v tan(steer) / L
    within ±μg / max(v, 0.1) (the friction circle); x' = x + (v + a dt/2) cos(ψ + ω dt/2) dt, ψ' = ψ + ω dt,
    v' = v + a dt.  Actors: a waiting actor stands until started, a walking pedestrian walks at av_des (stands
    while held); v' = max(v + a_idm dt, 0), v_mid = (v + v')/2, x' = x + v_mid cos(ψ + v_mid κ dt/2) dt,
    ψ' = ψ + v_mid κ dt."""
    n_s, n_c, n_a = ax.shape
    for i in range(n_s):
        for c in range(n_c):
            v = ev[i, c]
            a = min(max(accel[i, c], max_brake[i, 0]), EGO_MAX_ACCEL)
            a = max(a, -v / dt)
            omega = v * tan_steer[i, c] / WHEELBASE
            omega_max = grip[i, 0] / max(v, 0.1)
            omega = min(max(omega, -omega_max), omega_max)
            v_mid = v + 0.5 * a * dt
            yaw_mid = eyaw[i, c] + 0.5 * omega * dt
            ego[0, i, c] = ex[i, c] + v_mid * math.cos(yaw_mid) * dt
            ego[1, i, c] = ey[i, c] + v_mid * math.sin(yaw_mid) * dt
            ego[2, i, c] = eyaw[i, c] + omega * dt
            ego[3, i, c] = v + a * dt
            ego[4, i, c] = a
            for j in range(n_a):
                v_a = av[i, c, j]
                if waiting[i, 0, j] and not started[i, c, j]:
                    v_a = 0.0
                if walker[i, 0, j] and (started[i, c, j] or not waiting[i, 0, j]):
                    v_a = 0.0 if held[i, c, j] else av_des[i, 0, j]
                v_new = max(v_a + act_a[i, c, j] * dt, 0.0)
                v_m = 0.5 * (v_a + v_new)
                yaw_m = ayaw[i, c, j] + 0.5 * v_m * ak[i, c, j] * dt
                actors[0, i, c, j] = ax[i, c, j] + v_m * math.cos(yaw_m) * dt
                actors[1, i, c, j] = ay[i, c, j] + v_m * math.sin(yaw_m) * dt
                actors[2, i, c, j] = ayaw[i, c, j] + v_m * ak[i, c, j] * dt
                actors[3, i, c, j] = v_new


# --------------------------------------------------------------------------- waypoint tracker
@dataclass
class Tracker:
    """The polyline of an action in the scene frame: issue point, 5 waypoints, extension."""

    px: np.ndarray  # (S, C, P) issue point, 5 waypoints, the extension arc, a far point
    py: np.ndarray
    cum: np.ndarray  # (S, C, P) arc length at each point [m]
    v_target: np.ndarray  # (S, C) [m/s]
    t_issue: float
    travelled: np.ndarray  # (S, C) [m] distance driven since the action was issued
    ref_t: np.ndarray  # (7,) [s] knots of the speed reference after issue
    ref_v: np.ndarray  # (S, C, 7) [m/s] speed reference at the knots
    tail_slope: np.ndarray | None = None  # (S, C) [m/s^2] <= 0: the reference keeps braking after the last knot

    @staticmethod
    def from_actions(actions: np.ndarray, st: WorldState, path: road.Path | None = None) -> Tracker:
        """``actions`` (S, C, 11) in the ego frame at ``st`` (waypoints format).

        ``path`` (broadcasting to (S, C)): the lane each action drives; past the last waypoint the
        polyline follows it at the last waypoint's lateral offset (arc length s5, offset lat5 of the
        last waypoint: points pose(s5 + ds) + lat5 · normal), so an action that ends mid-turn goes
        on round the turn.  None: the arc of the last two segments' curvature, then straight."""
        wx, wy = actions[..., 0:2 * NUM_WAYPOINTS:2], actions[..., 1:2 * NUM_WAYPOINTS:2]
        c, s = np.cos(st.eyaw)[..., None], np.sin(st.eyaw)[..., None]
        gx, gy = st.ex[..., None] + wx * c - wy * s, st.ey[..., None] + wx * s + wy * c
        px = np.concatenate([st.ex[..., None], gx], axis=-1)
        py = np.concatenate([st.ey[..., None], gy], axis=-1)
        seg = np.hypot(np.diff(px, axis=-1), np.diff(py, axis=-1))
        # extension: an arc of the curvature the last two segments turn at (the action "keeps
        # steering"), EXTENSION_POINTS points over EXTENSION_LENGTH m, then a long straight
        h_last = np.arctan2(py[..., -1] - py[..., -2], px[..., -1] - px[..., -2])
        h_prev = np.arctan2(py[..., -2] - py[..., -3], px[..., -2] - px[..., -3])
        heading = np.where(seg[..., -1] > 0.05, h_last, st.eyaw)
        ok_last, ok_prev = seg[..., -1] > CURVATURE_MIN_SEGMENT, seg[..., -2] > CURVATURE_MIN_SEGMENT
        turn = np.angle(np.exp(1j * (h_last - h_prev)))
        kappa = np.where(ok_last & ok_prev, np.clip(turn / np.maximum(0.5 * (seg[..., -1] + seg[..., -2]), 1e-6),
                                                    -MAX_EXTENSION_CURVATURE, MAX_EXTENSION_CURVATURE), 0.0)
        ds = np.arange(1, EXTENSION_POINTS + 1) * (EXTENSION_LENGTH / EXTENSION_POINTS)
        if path is None:
            ex, ey, eth = road.arc_pose(px[..., -1:], py[..., -1:], heading[..., None], kappa[..., None], ds)
        else:
            lane = path[..., None]
            s5, lat5 = path.project(px[..., -1], py[..., -1])
            lx, ly, eth = lane.pose(s5[..., None] + ds)
            ex, ey = lx - lat5[..., None] * np.sin(eth), ly + lat5[..., None] * np.cos(eth)
        fx, fy = ex[..., -1] + 200.0 * np.cos(eth[..., -1]), ey[..., -1] + 200.0 * np.sin(eth[..., -1])
        px = np.concatenate([px, ex, fx[..., None]], axis=-1)
        py = np.concatenate([py, ey, fy[..., None]], axis=-1)
        seg = np.hypot(np.diff(px, axis=-1), np.diff(py, axis=-1))
        cum = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, -1)], axis=-1)
        v_target = np.maximum(actions[..., -1], 0.0)
        ref_t = np.concatenate([[0.0], (np.arange(NUM_WAYPOINTS) + 0.5) * WAYPOINT_DT,
                                [NUM_WAYPOINTS * WAYPOINT_DT + SETTLE_TIME]])
        ref_v = np.concatenate([st.ev[..., None], seg[..., :NUM_WAYPOINTS] / WAYPOINT_DT, v_target[..., None]], axis=-1)
        # an action that ends braking keeps braking (at its last rate, at most SETTLE_RATE) to a standstill
        tail = np.clip((ref_v[..., -1] - ref_v[..., -2]) / (ref_t[-1] - ref_t[-2]), -SETTLE_RATE, 0.0)
        return Tracker(px, py, cum, v_target, st.t, np.zeros(st.ex.shape), ref_t, ref_v, tail)

    def point_at(self, q):
        """Scene-frame point at arc length q [m] along the polyline."""
        x, y = np.empty(q.shape), np.empty(q.shape)
        n_points = self.cum.shape[-1]
        _point_at(self.cum.reshape(-1, n_points), self.px.reshape(-1, n_points), self.py.reshape(-1, n_points),
                  np.broadcast_to(q, x.shape).reshape(-1), x.reshape(-1), y.reshape(-1))
        return x, y

    def controls(self, st: WorldState):
        """(accel [m/s^2], steer [rad]) that track the action at state ``st``.

        Speed reference: the piecewise-linear curve through the speed at issue (t = 0), each
        waypoint segment's mean speed at its mid-time, and the target speed SETTLE_TIME after
        the last waypoint, then falling on at the action's last braking rate (``tail_slope``, 0 for
        an action that does not end braking) to a standstill; accel = its slope (feed-forward) + K_V (v_ref − v) + K_S (s_ref − s),
        with s_ref the waypoint polyline interpolated in time (held at the target speed after).
        """
        tau = st.t - self.t_issue
        i = min(int(np.searchsorted(self.ref_t, tau, side="right")) - 1, len(self.ref_t) - 2)
        f = min(max((tau - self.ref_t[i]) / (self.ref_t[i + 1] - self.ref_t[i]), 0.0), 1.0)
        v0, v1 = self.ref_v[..., i], self.ref_v[..., i + 1]
        v_ref = v0 + f * (v1 - v0)
        a_ff = (v1 - v0) / (self.ref_t[i + 1] - self.ref_t[i]) if f < 1.0 else 0.0
        if f >= 1.0 and self.tail_slope is not None:  # past the last knot: a braking action brakes on
            v_ref = np.maximum(v1 + self.tail_slope * (tau - self.ref_t[-1]), 0.0)
            a_ff = np.where(v_ref > 0.0, self.tail_slope, 0.0)
        horizon = NUM_WAYPOINTS * WAYPOINT_DT
        if tau < horizon:
            k = min(int(tau / WAYPOINT_DT + 1e-9), NUM_WAYPOINTS - 1)
            frac = min(tau / WAYPOINT_DT - k, 1.0)
            s_ref = self.cum[..., k] + frac * (self.cum[..., k + 1] - self.cum[..., k])
            accel = a_ff + K_V * (v_ref - st.ev) + K_S * (s_ref - self.travelled)
        else:  # past the last waypoint: settle on the target speed at a comfortable rate
            accel = np.clip(a_ff + K_V * (v_ref - st.ev), -SETTLE_RATE, SETTLE_RATE)
        lookahead = np.maximum(LOOKAHEAD_MIN, LOOKAHEAD_TIME * st.ev)
        lx, ly = self.point_at(self.travelled + lookahead)
        dx, dy = lx - st.ex, ly - st.ey
        alpha = np.arctan2(dy, dx) - st.eyaw
        dist = np.maximum(np.hypot(dx, dy), 1.0)
        steer = np.arctan(2.0 * WHEELBASE * np.sin(alpha) / dist)
        return accel, steer

    def advance(self, old: WorldState, new: WorldState) -> None:
        self.travelled = self.travelled + np.hypot(new.ex - old.ex, new.ey - old.ey)


@numba.njit(cache=True)
def _point_at(cum, px, py, q, x_out, y_out):
    """``Tracker.point_at`` of flat polylines (N, P): the segment k holding arc length q (k = the number of
    points past the first with cum < q, within [0, P − 2]), interpolated at f = clip((q − cum_k) /
    max(cum_k+1 − cum_k, 1e-9), 0, 1)."""
    n_points = cum.shape[1]
    for n in range(q.size):
        k = 0
        for p in range(1, n_points):
            k += cum[n, p] < q[n]
        k = min(max(k, 0), n_points - 2)
        f = min(max((q[n] - cum[n, k]) / max(cum[n, k + 1] - cum[n, k], 1e-9), 0.0), 1.0)
        x_out[n] = px[n, k] + f * (px[n, k + 1] - px[n, k])
        y_out[n] = py[n, k] + f * (py[n, k + 1] - py[n, k])


def controls_of(accel: np.ndarray, steer: np.ndarray, scenes: SceneBatch) -> np.ndarray:
    """(…, 3) [steering, throttle, brake] of an (accel, steer) command (controls action format)."""
    mu = scenes.friction.reshape((-1,) + (1,) * (accel.ndim - 1))
    steering = np.clip(steer / MAX_STEER, -1.0, 1.0)
    throttle = np.clip(accel / EGO_MAX_ACCEL, 0.0, 1.0)
    brake = np.clip(-accel / (EGO_MAX_BRAKE * mu), 0.0, 1.0)
    return np.stack([steering, throttle, brake], axis=-1)


# --------------------------------------------------------------------------- collision geometry
def ego_frame(st: WorldState):
    """(S, C, A) actor positions relative to the ego, in the ego's frame."""
    c, s = np.cos(st.eyaw)[..., None], np.sin(st.eyaw)[..., None]
    dx, dy = st.ax - st.ex[..., None], st.ay - st.ey[..., None]
    return dx * c + dy * s, -dx * s + dy * c


def overlap(scenes: SceneBatch, st: WorldState) -> np.ndarray:
    """(S, C, A) bool: the ego and actor footprints (oriented rectangles) intersect (compiled: ``_overlap``).

    Separating-axis test: two rectangles are disjoint iff along one of their four edge
    normals n the centre offset |d·n| exceeds the sum of their half-extents projected on n.
    """
    out = np.empty(st.ax.shape, bool)
    _overlap(st.ex, st.ey, st.eyaw, st.ax, st.ay, st.ayaw, scenes.alength, scenes.awidth, scenes.kind != NONE, out)
    return out


@numba.njit(cache=True)
def _overlap(ex, ey, eyaw, ax, ay, ayaw, alength, awidth, present, out):
    hl_e, hw_e = 0.5 * EGO_LENGTH, 0.5 * EGO_WIDTH
    n_s, n_c, n_a = ax.shape
    for i in range(n_s):
        for c in range(n_c):
            ec, es = math.cos(eyaw[i, c]), math.sin(eyaw[i, c])
            for j in range(n_a):
                dx, dy = ax[i, c, j] - ex[i, c], ay[i, c, j] - ey[i, c]
                ac, as_ = math.cos(ayaw[i, c, j]), math.sin(ayaw[i, c, j])
                hl_a, hw_a = 0.5 * alength[i, j], 0.5 * awidth[i, j]
                cross = abs(ec * ac + es * as_)  # |cos(relative yaw)|
                sin_rel = abs(ec * as_ - es * ac)
                apart = (abs(dx * ec + dy * es) > hl_e + (hl_a * cross + hw_a * sin_rel)  # ego forward axis
                         or abs(dx * -es + dy * ec) > hw_e + (hl_a * sin_rel + hw_a * cross)  # ego lateral axis
                         or abs(dx * ac + dy * as_) > (hl_e * cross + hw_e * sin_rel) + hl_a  # actor forward axis
                         or abs(dx * -as_ + dy * ac) > (hl_e * sin_rel + hw_e * cross) + hw_a)  # actor lateral
                out[i, c, j] = present[i, j] and not apart


def time_to_collision(scenes: SceneBatch, st: WorldState, cap: float) -> np.ndarray:
    """(S, C) constant-velocity TTC [s] to the nearest conflict, ``cap`` when none (compiled: ``_ttc``).

    With p, w the actor's position and velocity relative to the ego and r the sum of the
    two footprints' radii (0.5 · EGO_WIDTH + 0.3 m + half the actor's width), the closest approach is at
    t* = −p·w/|w|² with distance d; when d < r the circles touch at t* − sqrt(r² − d²)/|w|.
    """
    out = np.empty(st.ex.shape)
    _ttc(st.ex, st.ey, st.eyaw, st.ev, st.ax, st.ay, st.ayaw, st.av, scenes.awidth, scenes.kind != NONE, cap, out)
    return out


@numba.njit(cache=True)
def _ttc(ex, ey, eyaw, ev, ax, ay, ayaw, av, awidth, present, cap, out):
    n_s, n_c, n_a = ax.shape
    for i in range(n_s):
        for c in range(n_c):
            evx, evy = ev[i, c] * math.cos(eyaw[i, c]), ev[i, c] * math.sin(eyaw[i, c])
            best = cap
            for j in range(n_a):
                px, py = ax[i, c, j] - ex[i, c], ay[i, c, j] - ey[i, c]
                wx = av[i, c, j] * math.cos(ayaw[i, c, j]) - evx
                wy = av[i, c, j] * math.sin(ayaw[i, c, j]) - evy
                w2 = max(wx * wx + wy * wy, 1e-9)
                pw = px * wx + py * wy
                t_star = -pw / w2
                d2 = max(px * px + py * py - pw * pw / w2, 0.0)
                r = 0.5 * EGO_WIDTH + 0.3 + 0.5 * awidth[i, j]
                if present[i, j] and t_star > 0.0 and d2 < r * r:
                    best = min(best, max(t_star - math.sqrt(max(r * r - d2, 0.0) / w2), 0.0))
            out[i, c] = best
