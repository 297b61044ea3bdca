"""The shared conflict notion (data_gen.sim.conflict): lane frame on a curve, left-turn gap rule, weather factor."""

from __future__ import annotations

import math

import pytest

from data_gen.sim import conflict, road
from data_gen.sim.conflict import (
    oncoming_yield,
    path_frame,
    path_velocity,
    weather_conditions,
    weather_speed_factor,
)


def test_path_frame_on_a_left_curve_hand_computed():
    """k = 0.01 (R = 100 m): the lane centre at s = 50 m is (100 sin 0.5, 100 (1 - cos 0.5)) = (47.94, 12.24);
    a point 3.5 m left of it is (96.5 sin 0.5, 100 - 96.5 cos 0.5) = (46.26, 15.31)."""
    s, lat = path_frame(100 * math.sin(0.5), 100 * (1 - math.cos(0.5)), 0.01)
    assert s == pytest.approx(50.0) and lat == pytest.approx(0.0, abs=1e-9)
    s, lat = path_frame(96.5 * math.sin(0.5), 100 - 96.5 * math.cos(0.5), 0.01)
    assert s == pytest.approx(50.0) and lat == pytest.approx(3.5)


def test_path_frame_right_curve_and_straight():
    """k = -0.02 (R = 50 m, curving right): centre at (0, -50); s = 20 m -> (50 sin 0.4, -50 (1 - cos 0.4))."""
    s, lat = path_frame(50 * math.sin(0.4), -50 * (1 - math.cos(0.4)), -0.02)
    assert s == pytest.approx(20.0) and lat == pytest.approx(0.0, abs=1e-9)
    assert path_frame(12.0, -3.0, 0.0) == (12.0, -3.0)


def test_path_frame_matches_the_road_model():
    """The narration's lane frame is the simulator's approach piece: same s and lateral as road.Path.project."""
    import numpy as np

    path = road.junction_path(np.array([0.03]), np.array([road.NO_JUNCTION]), np.array([road.STRAIGHT]))
    for x, y in ((10.0, 2.0), (25.0, 12.0), (5.0, -4.0)):
        s_ref, lat_ref = path.project(np.array([x]), np.array([y]))
        s, lat = path_frame(x, y, 0.03)
        assert s == pytest.approx(float(s_ref[0]), abs=1e-9) and lat == pytest.approx(float(lat_ref[0]), abs=1e-9)


def test_path_velocity_of_a_car_following_the_curve_has_no_lateral_part():
    """An oncoming car at s = 30 m on a k = 0.01 curve heads 0.3 + pi: (vx, vy) = -8 (cos 0.3, sin 0.3)."""
    along, lateral = path_velocity(-8 * math.cos(0.3), -8 * math.sin(0.3), 30.0, 0.01)
    assert along == pytest.approx(-8.0) and lateral == pytest.approx(0.0, abs=1e-12)


def test_oncoming_yield_hand_computed():
    """Junction in 15 m, box 14 m: (s - 29) / v < 5 s and s > 13 m."""
    assert oncoming_yield("vehicle", 40.0, -8.0, 0.0, 15.0, False)  # (40 - 29) / 8 = 1.4 s
    assert not oncoming_yield("vehicle", 80.0, -8.0, 0.0, 15.0, False)  # 6.4 s
    assert oncoming_yield("bicycle", 33.0, -1.0, 0.0, 15.0, False)  # 4.0 s
    assert not oncoming_yield("vehicle", 12.0, -8.0, 0.0, 15.0, False)  # passed the entry (< 13 m)
    assert not oncoming_yield("vehicle", 40.0, 8.0, 0.0, 15.0, False)  # same direction
    assert not oncoming_yield("vehicle", 40.0, -0.3, 0.0, 15.0, False)  # standing
    assert not oncoming_yield("pedestrian", 40.0, -1.4, 0.0, 15.0, False)
    assert not oncoming_yield("vehicle", 40.0, -8.0, 0.0, None, False)  # no junction in sight
    assert not oncoming_yield("vehicle", 40.0, -8.0, 0.0, 15.0, True)  # already turning


def test_shared_constants_match_the_expert_and_road():
    from data_gen.sim import expert

    assert conflict.JUNCTION_BOX_M == road.JUNCTION_BOX
    # the expert may import these from data_gen.sim.conflict instead of keeping its own copy
    assert conflict.ONCOMING_GAP_S == getattr(expert, "ONCOMING_GAP", conflict.ONCOMING_GAP_S)
    assert conflict.CONFLICT_HORIZON_S == getattr(expert, "YIELD_HORIZON", conflict.CONFLICT_HORIZON_S)


def test_weather_factor_table():
    """Smallest factor of the conditions present; thresholds at 30 % and sun altitude 0 deg."""
    dry = {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45}
    assert weather_conditions(dry) == () and weather_speed_factor(()) == 1.0
    wet_night = dict(dry, wetness=30.0, sun_altitude_deg=-5)
    assert weather_conditions(wet_night) == ("wet", "night")
    assert weather_speed_factor(("wet", "night")) == 0.8
    assert weather_speed_factor(weather_conditions(dict(dry, precipitation=50, fog_density=60))) == 0.7
    assert weather_conditions(dict(dry, wetness=29.9, fog_density=29.9)) == ()
    assert set(conflict.WEATHER_SPEED_FACTOR) == {"wet", "fog", "night"}
    assert all(0 < f < 1 for f in conflict.WEATHER_SPEED_FACTOR.values())
