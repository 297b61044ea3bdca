"""The expert plan's speed profile along its path, compiled: IDM towards the envelope speed v0(s) with the
hazards as leaders, integrated over the plan horizon (``expert.plan``; the formulas in ``expert``'s module doc).

Per candidate i and plan step n (plan time τ = n·DT, arc length s, speed v):

    v0(s)   = min(limit, cap(s)),  cap = min(turn cap √(v_turn² + 2B·max(l_a − s, 0)) before the junction exit,
              approach curve speed before l_a, next road √(v_c² + 2B·max(next_start − s, 0)) before its end)
              (∞ for a plan that ignores turn speeds)
    free    = A (1 − (v / max(v0, 0.1))⁴), at most −SLOW_GAIN (v − v0) above v0
    gap_j   = s_j + v_j τ − s − L/2 − half_len_j,   s*_j = s0_j + max(0, v T + v (v − v_j) / (2√(AB)))
    a       = max(free, −B) − A·max(max_j active (s*_j / max(gap_j, 0.1))², line (s*_line / max(line_now, 0.1))²)
              then the steady stop −v² / (2 max(d, 0.1)), the comfort bound −COMFORT_DECEL unless a hazard needs
              more, the modifiers' stop deceleration, clipped to [−brake limit, EGO_MAX_ACCEL]
    v' = max(v + a·DT, 0),   s' = s + (v + v')·DT / 2

The arrays are flat: N candidates, (N, A) for the hazards (``expert._Hazards``). Rows match the numpy form it
replaced except where numpy's vectorised ``x ** 4`` and libm's product differ in the last bit.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from data_gen.sim.scene_batch import EGO_LENGTH
from data_gen.sim.simulator import EGO_MAX_ACCEL

PLAN_ACCEL = 1.5  # [m/s^2] A
PLAN_BRAKE = 2.5  # [m/s^2] B, comfortable deceleration
PLAN_TIME_GAP = 1.2  # [s] T
GAP_STOP_LINE = 0.8  # [m] s0 before a stop line
STOP_TRIGGER = 1.0  # [m/s^2] a standing hazard asking this deceleration starts a steady stop
STOP_CLOSE = 3.0  # [m] closer than this to a standing hazard's stop point the steady stop always applies
SLOW_GAIN = 1.5  # [1/s] deceleration per m/s above the envelope speed v0 (bounded by PLAN_BRAKE)
COMFORT_DECEL = 3.0  # [m/s^2] the plan decelerates at most this hard unless a hazard needs more (emergency)
_SQRT_AB2 = 2.0 * math.sqrt(PLAN_ACCEL * PLAN_BRAKE)  # 2 sqrt(A B) of IDM's s*
_HALF_EGO = 0.5 * EGO_LENGTH


@numba.njit(cache=True, inline="always")
def _v0(env, i, s):
    """v0(s) [m/s] of candidate i; ``env`` (10, N): limit, turning, v_turn², l_a, next_start, curve_a, next_on,
    next_end, curve_c², free (``expert._Envelope``)."""
    limit, turning, v_turn_sq, l_a, next_start = env[0, i], env[1, i], env[2, i], env[3, i], env[4, i]
    curve_a, next_on, next_end, curve_c_sq, free = env[5, i], env[6, i], env[7, i], env[8, i], env[9, i]
    if free:
        return limit
    cap = math.inf
    if turning and not s > next_start:
        cap = math.sqrt(v_turn_sq + 2.0 * PLAN_BRAKE * max(l_a - s, 0.0))
    if s < l_a:
        cap = min(cap, curve_a)
    if next_on and s < next_end:
        cap = min(cap, math.sqrt(curve_c_sq + 2.0 * PLAN_BRAKE * max(next_start - s, 0.0)))
    return min(limit, cap)


@numba.njit(cache=True)
def plan_speeds(s0, v0, env, hz, fixed, n_steps, dt, steps_per_wp, n_wp):
    """(s at every ``steps_per_wp``-th step (N, n_wp), v at the end (N,)) of the plans from s0, v0 (module doc).

    ``hz`` (6, N, A): s_j, v_j, half_len_j, active_until_j, s0_j, slow_j (|v_j| < 0.5 m/s); ``fixed`` (7, N):
    line (the plan stops at the junction entry), l_a, hazards seen, brake delay [s], stopping, stop accel
    [m/s²], min accel [m/s²]."""
    n, n_hz = s0.size, hz.shape[2]
    s_wp, v_end = np.empty((n, n_wp)), np.empty(n)
    for i in range(n):
        line, l_a, seen, delay = fixed[0, i] != 0.0, fixed[1, i], fixed[2, i] != 0.0, fixed[3, i]
        stopping, stop_accel, min_accel = fixed[4, i] != 0.0, fixed[5, i], fixed[6, i]
        s, v, k = s0[i], v0[i], 0
        for step in range(n_steps):
            tau = step * dt
            vel0 = _v0(env, i, s)
            r = v / max(vel0, 0.1)
            r2 = r * r
            free = PLAN_ACCEL * (1.0 - r2 * r2)
            if v > vel0:
                free = min(free, -SLOW_GAIN * (v - vel0))
            line_now = l_a - s - _HALF_EGO
            term, stop_gap, a_need = 0.0, math.inf, 0.0
            for j in range(n_hz):
                if not hz[3, i, j] > tau:  # not active at τ
                    continue
                gap = hz[0, i, j] + hz[1, i, j] * tau - s - _HALF_EGO - hz[2, i, j]
                rel = v - hz[1, i, j]
                q = (hz[4, i, j] + max(0.0, v * PLAN_TIME_GAP + v * rel / _SQRT_AB2)) / max(gap, 0.1)
                term = max(term, q * q)
                short = gap - 1.0
                if hz[5, i, j] != 0.0:
                    stop_gap = min(stop_gap, short)
                closing = max(rel, 0.0)
                a_need = max(a_need, closing * closing / (2.0 * max(short, 0.1)))
            if line:
                q = (GAP_STOP_LINE + v * PLAN_TIME_GAP + v * v / _SQRT_AB2) / max(line_now, 0.1)
                term = max(term, q * q)
                line_short = line_now - GAP_STOP_LINE
                stop_gap = min(stop_gap, line_short)
                a_need = max(a_need, v * v / (2.0 * max(line_short, 0.1)))
            hazards_on = seen and tau >= delay
            a = max(free, -PLAN_BRAKE) - (PLAN_ACCEL * term if hazards_on else 0.0)
            a_req = v * v / (2.0 * max(stop_gap, 0.1))
            if hazards_on and (a_req >= STOP_TRIGGER or stop_gap < STOP_CLOSE):
                a = min(a, -a_req)
            if not (hazards_on and a_need > COMFORT_DECEL):
                a = max(a, -COMFORT_DECEL)
            if stopping:
                a = stop_accel
            a = min(max(a, min_accel), EGO_MAX_ACCEL)
            v_new = max(v + a * dt, 0.0)
            s = s + 0.5 * (v + v_new) * dt
            v = v_new
            if (step + 1) % steps_per_wp == 0 and k < n_wp:
                s_wp[i, k] = s
                k += 1
        v_end[i] = v
    return s_wp, v_end
