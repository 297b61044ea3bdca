"""Physics and behaviour properties of the simulator and the expert (closed loop)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from data_gen.sim.scene_batch import EGO_LENGTH, SceneBatch, make_scene
from data_gen.sim.simulator import WHEELBASE, initial_state, step
from data_gen.sim.world import drive_expert


@settings(max_examples=15, deadline=None)
@given(v=st.floats(4.0, 13.0), gap=st.floats(0.0, 25.0), wet=st.floats(0.0, 100.0),
       kind=st.sampled_from(["vehicle", "static"]))
def test_expert_stops_before_a_stopped_car(v, gap, wet, kind):
    """Feasible by construction: the obstacle is beyond v²/(2·3 μ) + 8 m."""
    mu = 1.0 - 0.4 * wet / 100.0
    x = v * v / (2 * 3.0 * mu) + 8.0 + gap
    scene = make_scene(ego_v=v, speed_limit=13.9, wetness=wet, actors=({"kind": kind, "x": x, "y": 0.0},))
    tr = drive_expert(scene, 14.0)
    assert not tr.collided[0]
    assert tr.v[0, -1] < 0.1  # standing
    assert tr.x[0, -1] + EGO_LENGTH / 2 < x - 2.1  # front stopped before the obstacle's rear


@settings(max_examples=10, deadline=None)
@given(v=st.floats(4.0, 9.0), extra=st.floats(0.0, 25.0), elapsed=st.floats(0.0, 0.5))
def test_expert_stops_at_a_red_light(v, extra, elapsed):
    line = v * v / (2 * 2.5) + 6.0 + extra
    scene = make_scene(ego_v=v, junction_m=line, command="straight", light="red", light_elapsed=elapsed)
    tr = drive_expert(scene, 14.0)  # the light stays red (15 s phase)
    assert np.all(tr.x[0] + EGO_LENGTH / 2 < line + 0.5)
    assert tr.v[0, -1] < 0.1


def test_expert_goes_on_green_and_after_red_turns_green():
    go = drive_expert(make_scene(ego_v=7.0, junction_m=20.0, command="straight", light="green"), 5.0)
    assert go.x[0, -1] > 30.0
    # red for 2 more seconds (13 of 15 s elapsed): waits, then drives through
    wait = drive_expert(make_scene(ego_v=7.0, junction_m=15.0, command="straight", light="red", light_elapsed=13.5), 10.0)
    assert wait.x[0, -1] > 30.0
    assert not wait.collided[0]


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_expert_yields_to_a_crossing_pedestrian(side):
    """Pedestrian 3 m to the side walking across at 1.3 m/s, 22 m ahead: the ego's front stays
    behind the pedestrian while the pedestrian is in the ego lane, and the ego drives on later."""
    ped = {"kind": "pedestrian", "x": 22.0, "y": 3.0 * side, "yaw": -side * np.pi / 2, "v": 1.3}
    scene = make_scene(ego_v=8.0, actors=(ped,))
    tr = drive_expert(scene, 12.0)
    ped_y = ped["y"] - side * 1.3 * tr.t
    in_lane = np.abs(ped_y) < 1.75 + 0.3
    assert in_lane.any()
    assert np.all(tr.x[0, in_lane] + EGO_LENGTH / 2 < ped["x"] - 0.3)
    assert not tr.collided[0]
    assert tr.x[0, -1] > ped["x"] + 5.0  # it went on once the road was clear


def test_follower_idm_does_not_rear_end_a_braking_ego():
    scene = make_scene(ego_v=8.0, actors=({"kind": "vehicle", "x": -14.0, "y": 0.0, "v": 8.0, "v_des": 8.3},
                                          {"kind": "static", "x": 30.0, "y": 0.0}))
    tr = drive_expert(scene, 10.0)
    assert not tr.collided[0]


@settings(max_examples=20, deadline=None)
@given(v=st.floats(2.0, 8.0), steer=st.floats(-0.3, 0.3))
def test_bicycle_model_drives_circles(v, steer):
    """Constant speed and steering δ: a circle of radius L / tan δ (friction permitting)."""
    scene = make_scene(ego_v=v)
    st_ = initial_state(scene, 1)
    for _ in range(60):
        st_ = step(scene, st_, np.zeros((1, 1)), np.full((1, 1), steer))
    assert np.isclose(st_.ev[0, 0], v)
    if abs(steer) > 0.01 and v * v * abs(np.tan(steer)) / WHEELBASE < 9.0:
        r = WHEELBASE / np.tan(steer)
        centre = np.array([0.0, r])
        assert np.isclose(np.hypot(st_.ex[0, 0] - centre[0], st_.ey[0, 0] - centre[1]), abs(r), rtol=1e-3)


def test_braking_never_reverses_and_friction_limits_deceleration():
    scene = SceneBatch.concat([make_scene(ego_v=10.0), make_scene(ego_v=10.0, wetness=100.0)])
    st_ = initial_state(scene, 1)
    nxt = step(scene, st_, np.full((2, 1), -50.0), np.zeros((2, 1)))
    decel = (10.0 - nxt.ev[:, 0]) / 0.05
    assert np.allclose(decel, [8.0, 8.0 * 0.6])
    for _ in range(100):
        st_ = step(scene, st_, np.full((2, 1), -50.0), np.zeros((2, 1)))
    assert np.all(st_.ev >= 0.0)
