"""The world's compiled collision geometry and tracker look-up against hand-computed cases."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from data_gen.sim.scene_batch import NONE, VEHICLE
from data_gen.sim.simulator import Tracker, overlap, time_to_collision


def _ego(ev=0.0, n_c=1):
    z = np.zeros((1, n_c))
    return dict(ex=z.copy(), ey=z.copy(), eyaw=z.copy(), ev=np.full((1, n_c), ev))


def test_overlap_is_the_separating_axis_test_of_the_two_footprints():
    """Ego 4.6 × 1.9 m at the origin heading +x; actors 4 × 2 m. Along +x the footprints touch below
    2.3 + 2 = 4.3 m centre to centre; an actor turned 90° reaches 1 m along x, so they touch below 3.3 m."""
    ax = np.array([[[4.2, 4.4, 3.2, 3.2]]])
    ayaw = np.array([[[0.0, 0.0, math.pi / 2, math.pi / 2]]])
    scenes = SimpleNamespace(alength=np.full((1, 4), 4.0), awidth=np.full((1, 4), 2.0),
                             kind=np.array([[VEHICLE, VEHICLE, VEHICLE, NONE]]))
    st = SimpleNamespace(**_ego(), ax=ax, ay=np.zeros_like(ax), ayaw=ayaw)
    assert overlap(scenes, st).tolist() == [[[True, False, True, False]]]  # an empty slot never overlaps


def test_time_to_collision_of_a_standing_car_ahead():
    """Ego at 10 m/s towards a standing 2 m wide car 20 m ahead: r = 0.95 + 0.3 + 1 = 2.25 m, closest approach
    at t* = 2 s with d = 0, contact at 2 − 2.25 / 10 = 1.775 s; 3 m to the side (d² = 9 > r²) or behind the
    ego it is never hit (the cap)."""
    ax = np.array([[[20.0], [20.0]]])
    ay = np.array([[[0.0], [3.0]]])
    scenes = SimpleNamespace(awidth=np.array([[2.0]]), kind=np.array([[VEHICLE]]))
    st = SimpleNamespace(**_ego(10.0, n_c=2), ax=ax, ay=ay, ayaw=np.zeros_like(ax), av=np.zeros_like(ax))
    assert time_to_collision(scenes, st, 10.0).tolist() == [[pytest.approx(1.775), 10.0]]
    st.ax = -st.ax
    assert time_to_collision(scenes, st, 10.0).tolist() == [[10.0, 10.0]]


def test_point_at_interpolates_the_polyline_and_holds_its_ends():
    """Polyline (0, 0) → (1, 0) → (1, 2) (arc lengths 0, 1, 3 m): 2 m is half-way up the second segment,
    0.5 m half-way along the first; before the start the first point, past the end the last."""
    tr = Tracker(px=np.array([[[0.0, 1.0, 1.0]]]), py=np.array([[[0.0, 0.0, 2.0]]]), cum=np.array([[[0.0, 1.0, 3.0]]]),
                 v_target=np.zeros((1, 1)), t_issue=0.0, travelled=np.zeros((1, 1)), ref_t=np.zeros(7),
                 ref_v=np.zeros((1, 1, 7)))
    for q, point in ((2.0, (1.0, 1.0)), (0.5, (0.5, 0.0)), (-1.0, (0.0, 0.0)), (10.0, (1.0, 2.0))):
        x, y = tr.point_at(np.array([[q]]))
        assert (x.item(), y.item()) == pytest.approx(point), q
