"""Roll candidate actions out in the simulator and measure what happened.

``rollout(scenes, actions, horizon_s)`` tracks each (S, C) action for ``horizon_s`` seconds
at 20 Hz with the traffic reacting (IDM followers see the ego) and returns the raw measures
the risk components are made of (``risk``).  Route-relative measures (progress, deviation,
off-road, the stop line) are taken every MEASURE_EVERY steps, TTC every TTC_EVERY and overlap every COLLISION_EVERY steps;
traffic decides inside ``simulator.step`` (every TRAFFIC_EVERY steps), exactly as in closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data_gen.sim import road
from data_gen.sim.lights import light_at
from data_gen.sim.scene_batch import EGO_LENGTH, RED, SceneBatch
from data_gen.sim.simulator import (
    DT,
    Tracker,
    WorldState,
    controls_of,
    initial_state,
    overlap,
    step,
    time_to_collision,
)

MEASURE_EVERY = 4  # steps between route-relative measures (5 Hz)
TTC_EVERY = 2  # steps between TTC measures (10 Hz)
COLLISION_EVERY = 2  # steps between footprint-overlap checks (10 Hz: < 1.5 m of travel at 15 m/s)
TTC_CAP = 10.0  # [s] TTC reported when no conflict is predicted
ON_APPROACH = 3.0  # [m] |lateral| within which crossing the stop line counts as entering


@dataclass
class RolloutMeasures:
    """(S, C) arrays unless marked."""

    collision: np.ndarray  # (S, C, 4) bool, by actor kind (vehicle, pedestrian, bicycle, static)
    collision_speed: np.ndarray  # [m/s] ego speed at the first collision (0 if none)
    red_light: np.ndarray  # bool: entered the junction on red
    min_ttc: np.ndarray  # [s] capped at TTC_CAP
    off_road: np.ndarray  # [m] largest distance outside the drivable area
    route_deviation: np.ndarray  # [m] largest lateral distance from the route path beyond half a lane
    progress: np.ndarray  # [m] arc length gained along the route path
    max_accel: np.ndarray  # [m/s^2] largest |longitudinal acceleration|
    max_lat_accel: np.ndarray  # [m/s^2] largest |v ω|
    first_controls: np.ndarray  # (S, C, 3) steering, throttle, brake of the first step
    final_speed: np.ndarray  # [m/s]
    trajectory: np.ndarray | None = None  # (S, C, T, 4) ego x, y, yaw, v after every step
    stop_sign: np.ndarray | None = None  # bool: entered the junction at a stop sign without standing at its line
    speed_excess: np.ndarray | None = None  # [m/s] mean over the rollout of max(0, v − speed limit)
    max_decel: np.ndarray | None = None  # [m/s^2] largest deceleration (>= 0)


def rollout(scenes: SceneBatch, actions: np.ndarray, horizon_s: float, start: WorldState | None = None,
            controls=None, paths: road.Path | None = None) -> RolloutMeasures:
    """Track ``actions`` (S, C, 11 waypoint numbers in the ego frame of the start state).

    ``start``: the (S, C) world state to branch from (a drive's state at the branch point,
    ``WorldState.repeat``); None starts at the scene.  ``controls(st) -> (accel, steer)``
    replaces the tracker (the parity test drives given controls); ``actions`` then only
    gives the shape.  ``paths`` (S, C): the lane each action drives, continued after its last
    waypoint (``Tracker.from_actions``; data generation passes each candidate's own path).
    """
    n_s, n_c = actions.shape[:2]
    st = initial_state(scenes, n_c) if start is None else start
    tracker = Tracker.from_actions(actions, st, paths)
    path = scenes.route_path()[:, None]
    l_a, left_w, right_w = scenes.l_a[:, None], scenes.left_width[:, None], scenes.right_width[:, None]
    kind = scenes.kind[:, None, :]
    collided = np.zeros((n_s, n_c, 4), bool)
    coll_speed = np.zeros((n_s, n_c))
    red = np.zeros((n_s, n_c), bool)
    stop_run = np.zeros((n_s, n_c), bool)
    excess_sum = np.zeros((n_s, n_c))
    limit = scenes.speed_limit[:, None]
    stop_sign = scenes.stop_sign[:, None]
    max_d = np.zeros((n_s, n_c))
    ttc = np.full((n_s, n_c), TTC_CAP)
    off = np.zeros((n_s, n_c))
    dev = np.zeros((n_s, n_c))
    max_a = np.zeros((n_s, n_c))
    max_lat = np.zeros((n_s, n_c))
    s_prev, _ = path.project(st.ex, st.ey)
    s_start = s_prev
    first = None
    trace = []
    n_steps = int(round(horizon_s / DT))
    for i in range(n_steps):
        accel, steer = tracker.controls(st) if controls is None else controls(st)
        if first is None:
            first = controls_of(accel, steer, scenes)
        new = step(scenes, st, accel, steer)
        tracker.advance(st, new)
        yaw_rate = (new.eyaw - st.eyaw) / DT
        st = new
        trace.append((st.ex, st.ey, st.eyaw, st.ev))
        max_a = np.maximum(max_a, np.abs(st.ea))
        max_d = np.maximum(max_d, -st.ea)
        excess_sum += np.maximum(st.ev - limit, 0.0)
        max_lat = np.maximum(max_lat, np.abs(st.ev * yaw_rate))
        if (i + 1) % COLLISION_EVERY == 0:
            hit = overlap(scenes, st)
            coll_speed = np.where(hit.any(-1) & ~collided.any(-1), st.ev, coll_speed)
            for k in range(4):
                collided[..., k] |= (hit & (kind == k)).any(-1)
        if (i + 1) % TTC_EVERY == 0:
            ttc = np.minimum(ttc, time_to_collision(scenes, st, TTC_CAP))
        if (i + 1) % MEASURE_EVERY == 0:
            s_now, lat = path.project(st.ex, st.ey)
            dev = np.maximum(dev, np.maximum(np.abs(lat) - 0.5 * road.LANE_WIDTH, 0.0))
            # off road: outside the route's band and outside every other branch's (checked only
            # where the route band is left, which is rare)
            excess = np.maximum(np.maximum(lat - left_w, -lat - right_w), 0.0)
            out = np.nonzero(excess > 0.0)
            if len(out[0]):
                sc = out[0]
                window = {k: getattr(scenes, k)[sc] for k in ("k_c", "x0", "y0", "th0")}
                excess[out] = road.drivable_excess(st.ex[out], st.ey[out], scenes.k_a[sc], scenes.l_a[sc],
                                                   scenes.branches[sc], left_w[sc, 0], right_w[sc, 0],
                                                   l_c=scenes.l_c[sc], has_junction=scenes.junction[sc], **window)
            off = np.maximum(off, excess)
            front_prev, front_now = s_prev + 0.5 * EGO_LENGTH, s_now + 0.5 * EGO_LENGTH
            light = light_at(scenes.light, scenes.light_elapsed, scenes.t0 + st.t)[:, None]
            entered = (front_prev < l_a) & (front_now >= l_a) & (np.abs(lat) < ON_APPROACH)
            red |= entered & (light == RED)
            stop_run |= entered & stop_sign & ~st.stopped
            s_prev = s_now
    return RolloutMeasures(collided, coll_speed, red, ttc, off, dev, s_prev - s_start, max_a, max_lat, first, st.ev,
                           np.stack([np.stack(x, -1) for x in trace], axis=-2), stop_sign=stop_run,
                           speed_excess=excess_sum / max(n_steps, 1), max_decel=max_d)
