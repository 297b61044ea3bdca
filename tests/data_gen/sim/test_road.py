"""Road geometry: path poses, projection back onto the path, drivable area."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from data_gen.sim import road


def test_left_turn_ends_a_quarter_circle_later():
    """Left turn entered at l_a = 20 m with R = 10.5 m: after the arc (length πR/2) the pose is
    (l_a + R, R) heading +π/2; 10 m further along the exit it is (30.5, 20.5)."""
    path = road.junction_path(0.0, 20.0, road.LEFT)
    r = road.LEFT_TURN_RADIUS
    x, y, th = path.pose(20.0 + np.pi / 2 * r)
    assert np.allclose([x, y, th], [20.0 + r, r, np.pi / 2])
    x, y, _ = path.pose(20.0 + np.pi / 2 * r + 10.0)
    assert np.allclose([x, y], [30.5, 20.5])


def test_right_turn_and_straight():
    x, y, th = road.junction_path(0.0, 5.0, road.RIGHT).pose(5.0 + np.pi / 2 * road.RIGHT_TURN_RADIUS)
    assert np.allclose([x, y, th], [5.0 + road.RIGHT_TURN_RADIUS, -road.RIGHT_TURN_RADIUS, -np.pi / 2])
    x, y, th = road.junction_path(0.0, 5.0, road.STRAIGHT).pose(42.0)
    assert np.allclose([x, y, th], [42.0, 0.0, 0.0])


@settings(max_examples=200, deadline=None)
@given(k_a=st.floats(-1 / 30, 1 / 30), turn=st.sampled_from([road.STRAIGHT, road.LEFT, road.RIGHT]),
       l_a=st.floats(5.0, 40.0), frac=st.floats(0.02, 0.98), lat=st.floats(-2.0, 2.0),
       junction=st.booleans())
def test_projection_inverts_pose(k_a, turn, l_a, frac, lat, junction):
    """A point placed at arc length s and lateral offset lat projects back to (s, lat)."""
    if not junction:
        l_a, turn = road.NO_JUNCTION, road.STRAIGHT
    path = road.junction_path(k_a if not junction else 0.0, l_a, turn)
    total = float(path.l_a + path.l_b) + 30.0
    s = frac * min(total, 60.0)
    x, y, th = path.pose(s)
    px, py = x - lat * np.sin(th), y + lat * np.cos(th)
    s_back, lat_back = path.project(px, py)
    assert abs(float(s_back) - s) < 1e-6 + 0.02 * abs(lat)  # exact on a piece, tiny slack at joints
    # pieces flatter than STRAIGHT_CURVATURE are projected as lines: lateral error <= k s² / 2
    assert abs(float(lat_back) - lat) < 1e-6 + road.STRAIGHT_CURVATURE * s * s / 2


def test_drivable_excess_band_and_t_junction():
    branches_4way = np.array([True, True, True])
    branches_t = np.array([False, True, True])
    # inside the band: 0; 1 m beyond the left edge: 1 m
    assert road.drivable_excess(10.0, 2.0, 0.0, 30.0, branches_4way, 3.0, 2.0) == 0.0
    assert np.isclose(road.drivable_excess(10.0, 4.0, 0.0, 30.0, branches_4way, 3.0, 2.0), 1.0)
    # straight on through a T-junction (no straight exit) leaves the road; through a 4-way it does not
    far = (30.0 + road.JUNCTION_BOX + 20.0, 0.0)
    assert road.drivable_excess(*far, 0.0, 30.0, branches_4way, 3.0, 2.0) == 0.0
    assert road.drivable_excess(*far, 0.0, 30.0, branches_t, 3.0, 2.0) > 5.0


def test_curvature_change_hand_computed():
    """Right turn entered at 5 m (arc π/2 · 6.5 = 10.21 m), then a 20 m curve of radius 40 m to the left,
    then straight: from s = 2 the change is 3 m ahead (into the arc); 3 m into the arc 7.21 m remain, then
    the 1/40 curve; on that curve 20 m - 4 m = 16 m remain, then straight; on the straight exit none."""
    arc = np.pi / 2 * road.RIGHT_TURN_RADIUS
    path = road.junction_path(0.0, 5.0, road.RIGHT, k_c=1 / 40, l_c=20.0)
    d, k = path.curvature_change(np.array([2.0, 8.0, 5.0 + arc + 4.0, 5.0 + arc + 25.0]))
    assert np.allclose(d, [3.0, arc - 3.0, 16.0, np.inf])
    assert np.allclose(k, [-1 / road.RIGHT_TURN_RADIUS, 1 / 40, 0.0, 0.0])
    # a horizon hides farther changes; pieces of equal curvature are one shape (a straight crossing: none)
    d, _ = path.curvature_change(2.0, horizon=2.5)
    assert d == np.inf
    d, _ = road.junction_path(0.0, 5.0, road.STRAIGHT).curvature_change(2.0, horizon=50.0)
    assert d == np.inf
