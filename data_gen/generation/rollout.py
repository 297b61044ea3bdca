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
    step_fixed,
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


@dataclass
class _Running:
    """What a rollout accumulates step by step, (S, C) arrays unless marked (names as in RolloutMeasures)."""

    collision: np.ndarray  # (S, C, 4) bool
    collision_speed: np.ndarray  # [m/s]
    red_light: np.ndarray  # bool
    stop_sign: np.ndarray  # bool
    excess_sum: np.ndarray  # [m/s · steps] sum of max(0, v − speed limit)
    max_decel: np.ndarray  # [m/s^2]
    min_ttc: np.ndarray  # [s]
    off_road: np.ndarray  # [m]
    route_deviation: np.ndarray  # [m]
    max_accel: np.ndarray  # [m/s^2]
    max_lat_accel: np.ndarray  # [m/s^2]

    @classmethod
    def start(cls, n_s: int, n_c: int) -> _Running:
        z = lambda: np.zeros((n_s, n_c))  # noqa: E731
        no = lambda: np.zeros((n_s, n_c), bool)  # noqa: E731
        return cls(np.zeros((n_s, n_c, 4), bool), z(), no(), no(), z(), z(), np.full((n_s, n_c), TTC_CAP), z(), z(),
                   z(), z())

    def dynamics(self, st: WorldState, yaw_rate: np.ndarray, limit: np.ndarray) -> None:
        """Every step: |longitudinal accel|, deceleration, speed above the limit, lateral accel |v ω|."""
        self.max_accel = np.maximum(self.max_accel, np.abs(st.ea))
        self.max_decel = np.maximum(self.max_decel, -st.ea)
        self.excess_sum += np.maximum(st.ev - limit, 0.0)
        self.max_lat_accel = np.maximum(self.max_lat_accel, np.abs(st.ev * yaw_rate))

    def collisions(self, scenes: SceneBatch, st: WorldState, kinds: np.ndarray) -> None:
        """Footprint overlaps by actor kind (``kinds``: (S, 1, 4, A) bool, actor slot of kind k); the ego
        speed at the first one."""
        hit = overlap(scenes, st)
        self.collision_speed = np.where(hit.any(-1) & ~self.collision.any(-1), st.ev, self.collision_speed)
        self.collision |= (hit[..., None, :] & kinds).any(-1)


def _off_road(scenes: SceneBatch, st: WorldState, lat: np.ndarray) -> np.ndarray:
    """(S, C) [m] distance outside the drivable area: outside the route's band (lateral offset ``lat``)
    and outside every other branch's (checked only where the route band is left, which is rare)."""
    left_w, right_w = scenes.left_width[:, None], scenes.right_width[:, None]
    excess = np.maximum(np.maximum(lat - left_w, -lat - right_w), 0.0)
    out = np.nonzero(excess > 0.0)
    if len(out[0]):
        sc = out[0]
        paths = tuple(p[sc] for p in scenes.branch_paths())
        excess[out] = road.excess_beyond(st.ex[out], st.ey[out], paths, scenes.branches[sc], left_w[sc, 0],
                                         right_w[sc, 0])
    return excess


def _route_measures(run: _Running, scenes: SceneBatch, st: WorldState, path: road.Path, s_prev: np.ndarray):
    """Route-relative measures since arc length ``s_prev``: deviation beyond half a lane, off road,
    entering the junction (the front crossing the stop line within ON_APPROACH of the route) on red
    or at a stop sign without having stood; returns the arc length now."""
    s_now, lat = path.project(st.ex, st.ey)
    run.route_deviation = np.maximum(run.route_deviation, np.maximum(np.abs(lat) - 0.5 * road.LANE_WIDTH, 0.0))
    run.off_road = np.maximum(run.off_road, _off_road(scenes, st, lat))
    l_a = scenes.l_a[:, None]
    front_prev, front_now = s_prev + 0.5 * EGO_LENGTH, s_now + 0.5 * EGO_LENGTH
    light = light_at(scenes.light, scenes.light_elapsed, scenes.t0 + st.t)[:, None]
    entered = (front_prev < l_a) & (front_now >= l_a) & (np.abs(lat) < ON_APPROACH)
    run.red_light |= entered & (light == RED)
    run.stop_sign |= entered & scenes.stop_sign[:, None] & ~st.stopped
    return s_now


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
    limit = scenes.speed_limit[:, None]
    run = _Running.start(n_s, n_c)
    s_prev, _ = path.project(st.ex, st.ey)
    s_start = s_prev
    fixed = step_fixed(scenes)
    kinds = (scenes.kind[:, None, None, :] == np.arange(4)[:, None])  # (S, 1, 4, A) slot holds kind k
    first = None
    trace = []
    n_steps = int(round(horizon_s / DT))
    for i in range(n_steps):
        accel, steer = tracker.controls(st) if controls is None else controls(st)
        if first is None:
            first = controls_of(accel, steer, scenes)
        new = step(scenes, st, accel, steer, fixed=fixed)
        tracker.advance(st, new)
        yaw_rate = (new.eyaw - st.eyaw) / DT
        st = new
        trace.append((st.ex, st.ey, st.eyaw, st.ev))
        run.dynamics(st, yaw_rate, limit)
        if (i + 1) % COLLISION_EVERY == 0:
            run.collisions(scenes, st, kinds)
        if (i + 1) % TTC_EVERY == 0:
            run.min_ttc = np.minimum(run.min_ttc, time_to_collision(scenes, st, TTC_CAP))
        if (i + 1) % MEASURE_EVERY == 0:
            s_prev = _route_measures(run, scenes, st, path, s_prev)
    return RolloutMeasures(run.collision, run.collision_speed, run.red_light, run.min_ttc, run.off_road,
                           run.route_deviation, s_prev - s_start, run.max_accel, run.max_lat_accel, first, st.ev,
                           np.stack([np.stack(x, -1) for x in trace], axis=-2), stop_sign=run.stop_sign,
                           speed_excess=run.excess_sum / max(n_steps, 1), max_decel=run.max_decel)
