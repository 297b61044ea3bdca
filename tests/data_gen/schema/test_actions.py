"""Action text <-> numbers (dataset schema v1)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from data_gen.schema.actions import format_action, parse_action, round_action


def test_schema_example():
    text = "waypoints: (1.2,0.0) (2.5,0.1) (3.7,0.2) (4.9,0.4) (6.0,0.6) speed: 2.4"
    nums = parse_action(text)
    assert nums.tolist() == [1.2, 0.0, 2.5, 0.1, 3.7, 0.2, 4.9, 0.4, 6.0, 0.6, 2.4]
    assert format_action(nums) == text
    assert format_action([0.0, 0.0, 0.0], "controls") == "steering: 0.00 throttle: 0.00 brake: 0.00"


@given(st.lists(st.floats(-60, 60, allow_nan=False), min_size=11, max_size=11))
def test_waypoints_round_trip(values):
    nums = np.array(values)
    assert np.array_equal(parse_action(format_action(nums)), round_action(nums))
    assert "-0.0" not in format_action(nums)


@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3))
def test_controls_round_trip(values):
    assert np.array_equal(parse_action(format_action(values, "controls"), "controls"), round_action(values, "controls"))


@pytest.mark.parametrize("text", ["", "waypoints: (1,2) speed: 3", "go left", "steering: 1 throttle: x brake: 0"])
def test_unparseable_text_is_a_clear_error(text):
    with pytest.raises(ValueError, match="cannot parse"):
        parse_action(text)


def test_bad_inputs():
    with pytest.raises(ValueError, match="11 numbers"):
        format_action([1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        format_action([np.nan] * 11)
    with pytest.raises(ValueError, match="action format"):
        format_action([0.0] * 11, "joystick")
