"""Simplex supervisor (DESIGN §9) on synthetic traces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pldpo.safety import (
    BASE_MAX_STEER,
    BASE_MAX_THROTTLE,
    SemanticSupervisor,
    SupervisorConfig,
    TTCMonitor,
    last_waypoint,
    time_to_collision,
    waypoint_heading_deg,
)

STRAIGHT = [(2.0, 0.0), (4.0, 0.0), (6.0, 0.0), (8.0, 0.0), (10.0, 0.0)]
# Left turn in our frame (y left): the last point (6, 6) is 45° to the left.
LEFT_TURN = [(2.0, 0.1), (3.8, 0.6), (5.0, 1.8), (5.8, 3.8), (6.0, 6.0)]
RIGHT_TURN = [(x, -y) for x, y in LEFT_TURN]


def test_heading_convention_left_is_negative():
    """θ = atan2(−y, x): (6, +6) (left, our frame) → −45°; (6, −6) (right) → +45°; straight → 0."""
    assert waypoint_heading_deg(6.0, 6.0) == pytest.approx(-45.0)
    assert waypoint_heading_deg(6.0, -6.0) == pytest.approx(45.0)
    assert waypoint_heading_deg(10.0, 0.0) == 0.0


def test_last_waypoint_accepts_pairs_flat_and_arrays():
    flat = [c for p in LEFT_TURN for c in p]
    assert last_waypoint(LEFT_TURN) == (6.0, 6.0)
    assert last_waypoint(flat) == (6.0, 6.0)
    assert last_waypoint(np.array(LEFT_TURN, dtype=np.float32)) == (6.0, 6.0)
    assert last_waypoint(np.array(flat)) == (6.0, 6.0)
    with pytest.raises(ValueError):
        last_waypoint([1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        last_waypoint([])


def test_left_command_straight_waypoints_before_junction_takes_over():
    sup = SemanticSupervisor()
    d = sup.step(STRAIGHT, "left", in_junction=False, throttle=0.4, speed=5.0)
    assert d.takeover and d.reason == "direction" and d.triggered
    assert sup.interventions[0].step == 0 and sup.interventions[0].reason == "direction"
    assert sup.interventions[0].value == pytest.approx(0.0)


def test_left_command_straight_waypoints_inside_junction_no_takeover():
    sup = SemanticSupervisor()
    for _ in range(50):
        d = sup.step(STRAIGHT, "left", in_junction=True, throttle=0.4, speed=5.0)
        assert not d.takeover and d.reason is None
    assert sup.interventions == []


@pytest.mark.parametrize(
    ("command", "waypoints", "violates"),
    [
        ("left", LEFT_TURN, False),
        ("left", RIGHT_TURN, True),
        ("left", STRAIGHT, True),
        ("right", RIGHT_TURN, False),
        ("right", LEFT_TURN, True),
        ("right", STRAIGHT, True),
        ("straight", LEFT_TURN, False),
        ("follow", RIGHT_TURN, False),
        ("change_left", STRAIGHT, False),
    ],
)
def test_direction_both_signs(command, waypoints, violates):
    sup = SemanticSupervisor()
    d = sup.step(waypoints, command, in_junction=False, throttle=0.3, speed=4.0)
    assert d.takeover is violates
    assert (d.reason == "direction") is violates


def test_direction_threshold_is_20_degrees():
    """Last waypoint at θ = −19° does not satisfy a left command; −21° does."""
    sup = SemanticSupervisor()
    for deg, violates in ((-19.0, True), (-21.0, False), (19.0, True)):
        sup.reset()
        rad = math.radians(deg)
        wp = [(10 * math.cos(rad), -10 * math.sin(rad))]  # θ = atan2(−y, x) = deg
        assert waypoint_heading_deg(*wp[0]) == pytest.approx(deg)
        assert sup.step(wp, "left", False, 0.3, 4.0).takeover is violates


def test_direction_skipped_for_stopped_plan():
    """A plan whose last waypoint is within 1 m (waiting at a red light) has no heading."""
    sup = SemanticSupervisor()
    assert not sup.step([(0.0, 0.0)] * 5, "left", False, 0.0, 0.0).takeover


def test_direction_junction_distance_gate():
    sup = SemanticSupervisor(SupervisorConfig(direction_max_junction_distance=15.0))
    assert not sup.step(STRAIGHT, "left", False, 0.3, 5.0, junction_ahead_m=40.0).takeover
    assert sup.step(STRAIGHT, "left", False, 0.3, 5.0, junction_ahead_m=10.0).takeover


def test_takeover_lasts_at_least_20_steps_then_returns():
    sup = SemanticSupervisor()
    flags = [sup.step(STRAIGHT, "left", False, 0.3, 5.0).takeover]  # violation at step 0
    flags += [sup.step(LEFT_TURN, "left", False, 0.3, 5.0).takeover for _ in range(30)]
    assert flags[:20] == [True] * 20
    assert flags[20:] == [False] * 11
    assert len(sup.interventions) == 1 and sup.interventions[0].steps == 20


def test_persistent_violation_extends_one_takeover():
    sup = SemanticSupervisor()
    for _ in range(35):
        assert sup.step(STRAIGHT, "left", False, 0.3, 5.0).takeover
    flags = [sup.step(LEFT_TURN, "left", False, 0.3, 5.0).takeover for _ in range(25)]
    # violation at step 34 resets the hold to 20 → steps 35..53 still taken over (19 more)
    assert flags == [True] * 19 + [False] * 6
    assert len(sup.interventions) == 1 and sup.interventions[0].steps == 35 + 19


def test_stuck_trace_takes_over_after_30_steps():
    """Throttle 0.5 at speed 0 from step 0: steps 0..29 pass, step 30 (30 frames later) takes over."""
    sup = SemanticSupervisor()
    flags = [sup.step(STRAIGHT, "straight", False, 0.5, 0.0) for _ in range(31)]
    assert not any(d.takeover for d in flags[:30])
    assert flags[30].takeover and flags[30].reason == "stuck"
    assert sup.interventions[0].step == 30 and sup.interventions[0].value == 30.0


def test_motion_within_window_is_not_stuck():
    sup = SemanticSupervisor()
    for t in range(200):
        speed = 0.5 if t % 29 == 28 else 0.0  # a little motion every 29 steps
        assert not sup.step(STRAIGHT, "straight", False, 0.5, speed).takeover


def test_standing_without_throttle_is_not_stuck():
    sup = SemanticSupervisor()
    for _ in range(100):
        assert not sup.step(STRAIGHT, "straight", False, 0.1, 0.0).takeover


def test_released_throttle_still_owes_motion():
    """φ2 is 'throttle > 0.2 must lead to motion within 30 steps': releasing it does not reset the clock."""
    sup = SemanticSupervisor()
    sup.step(STRAIGHT, "straight", False, 0.5, 0.0)  # step 0 presses
    decisions = [sup.step(STRAIGHT, "straight", False, 0.0, 0.0) for _ in range(30)]
    assert decisions[-1].takeover and decisions[-1].reason == "stuck"


def test_checks_can_be_switched_off():
    sup = SemanticSupervisor(SupervisorConfig(direction_check=False, stuck_check=False))
    for _ in range(60):
        assert not sup.step(STRAIGHT, "left", False, 0.5, 0.0).takeover


def test_takeover_limits_and_passive_clamp():
    sup = SemanticSupervisor()
    assert sup.limit_takeover(1.0, 1.0) == pytest.approx((1.2 * BASE_MAX_STEER, 0.6 * BASE_MAX_THROTTLE))
    assert sup.limit_takeover(-1.0, 0.2) == pytest.approx((-0.96, 0.2))
    assert sup.clamp(1.0, 1.0) == (1.0, 1.0)  # clamp off by default (paper)
    clamped = SemanticSupervisor(SupervisorConfig(passive_clamp=True))
    assert clamped.clamp(-1.0, 1.0) == (-0.8, 0.9)
    assert clamped.clamp(0.5, 0.5) == (0.5, 0.5)


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="takeover_steps"):
        SemanticSupervisor(SupervisorConfig(takeover_steps=0))


def test_summary_counts_reasons():
    sup = SemanticSupervisor()
    sup.step(STRAIGHT, "left", False, 0.3, 5.0)
    for _ in range(60):
        sup.step(STRAIGHT, "straight", False, 0.5, 0.0)
    s = sup.summary()
    assert s["by_reason"]["direction"] == 1 and s["by_reason"]["stuck"] >= 1
    assert s["interventions"] == len(sup.interventions)


# ------------------------------------------------------------------ TTC
def test_ttc_head_on_stationary_obstacle():
    """Obstacle radius 1 at x = 22.4 m, ego 10 m/s, half length 2.4: gap 22.4 − 3.4 = 19 m → 1.9 s."""
    ttc = time_to_collision(10.0, [(22.4, 0.0, 0.0, 0.0, 1.0)])
    assert ttc == pytest.approx(1.9)


def test_ttc_box_extents_per_axis():
    """A parked car beside the lane (y = −3.05, half width 0.95) is no conflict; in the lane it is.

    In the lane: gap 20 − (2.4 + 2.3) = 15.3 m at 10 m/s → 1.53 s.
    """
    parked = {"kind": "static", "x": 20.0, "y": -3.05, "vx": 0.0, "vy": 0.0}
    assert time_to_collision(10.0, [parked]) == math.inf
    assert time_to_collision(10.0, [(20.0, 0.0, 0.0, 0.0, 2.3, 0.95)]) == pytest.approx(1.53)


def test_ttc_lateral_offset_and_receding():
    assert time_to_collision(10.0, [(20.0, 5.0, 0.0, 0.0, 1.0)]) == math.inf  # beside the corridor
    assert time_to_collision(5.0, [(20.0, 0.0, 8.0, 0.0, 1.0)]) == math.inf  # faster lead car
    assert time_to_collision(5.0, [(1.0, 0.0, 0.0, 0.0, 1.0)]) == 0.0  # already overlapping


def test_ttc_crossing_pedestrian():
    """Pedestrian half extent 0.3 at (13.3, −4.3) walking +y at 1.4 m/s; ego 5 m/s, W = 1.0.

    x-slab: |13.3 − 5t| ≤ 2.4 + 0.3 → t ∈ [2.12, 3.2]; y-slab: |−4.3 + 1.4t| ≤ 1.0 + 0.3 → t ∈ [2.143, 4.0].
    TTC = max(2.12, 2.143) = 2.1429 s.
    """
    ped = {"kind": "pedestrian", "x": 13.3, "y": -4.3, "vx": 0.0, "vy": 1.4}
    assert time_to_collision(5.0, [ped]) == pytest.approx(3.0 / 1.4, rel=1e-6)


def test_ttc_monitor_brakes_below_2s_and_logs_episodes():
    mon = TTCMonitor()
    far = [(40.0, 0.0, 0.0, 0.0, 1.0)]
    near = [(20.0, 0.0, 0.0, 0.0, 1.0)]  # (20 − 3.4) / 10 = 1.66 s
    assert not mon.step(10.0, far).takeover
    d = mon.step(10.0, near)
    assert d.takeover and d.reason == "ttc" and d.triggered
    assert mon.step(10.0, near).takeover and not mon.interventions[-1].value > 2.0
    assert not mon.step(10.0, far).takeover
    mon.step(10.0, near)
    assert [iv.step for iv in mon.interventions] == [1, 4]
    assert [iv.steps for iv in mon.interventions] == [2, 1]


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-60, 60), y=st.floats(-20, 20), vx=st.floats(-15, 15), vy=st.floats(-5, 5),
    v=st.floats(0, 20), t=st.floats(0, 9.9),
)
def test_ttc_property_no_overlap_before_ttc(x, y, vx, vy, v, t):
    """Property: at any time before the reported TTC the slabs do not both overlap; at TTC they do."""
    ttc = time_to_collision(v, [(x, y, vx, vy, 1.0)])
    L, W = 2.4 + 1.0, 1.0 + 1.0

    def overlap(s: float) -> bool:
        return abs(x + (vx - v) * s) <= L + 1e-9 and abs(y + vy * s) <= W + 1e-9

    if t < ttc - 1e-6:
        assert not overlap(t)
    if math.isfinite(ttc):
        assert overlap(ttc)


def test_simplex_switch_selects_baseline_under_limits_and_clamps_the_policy():
    """A left command with a straight plan (θ = 0°) is a φ1 violation: the baseline's (1.0, 1.0, 0.2) passes as
    (0.96, 0.45, 0.2) (takeover limits), one intervention starts; a policy step is only clamped (0.8, 0.9) and
    never asks the baseline."""
    from pldpo.safety import SimplexSwitch

    straight = [(2.0, 0.0), (4.0, 0.0), (6.0, 0.0), (8.0, 0.0), (10.0, 0.0)]
    switch = SimplexSwitch(SupervisorConfig(passive_clamp=True))
    out = switch.select((0.0, 0.5, 0.0), straight, "left", False, 5.0, baseline=lambda: (1.0, 1.0, 0.2))
    assert (out.source, out.reason) == ("baseline", "direction") and out.new_intervention is switch.interventions[0]
    assert out[:3] == pytest.approx((1.2 * BASE_MAX_STEER, 0.6 * BASE_MAX_THROTTLE, 0.2))
    switch.reset()

    def never():
        raise AssertionError("the baseline is asked for only during a takeover")

    out = switch.select((-1.0, 1.0, 0.0), straight, "straight", False, 5.0, baseline=never)
    assert out == (-0.8, 0.9, 0.0, "policy", None, None) and switch.interventions == []
