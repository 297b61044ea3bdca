"""What the lane ahead does (road.curvature_change_m / road.next_curvature): scene export, text, turn phases.

Inside a junction turn the current curvature alone reads the same on entering and on leaving the
arc, while the expert's waypoints and target speed differ (it speeds up once the arc ends), so the
scene says where the curvature changes and the narration states it with its unit.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from data_gen.narration import extract_facts, render
from data_gen.narration import facts as facts_mod
from data_gen.schema.scene import validate_scene
from data_gen.sim import road
from data_gen.sim.scene_batch import JUNCTION_EXIT_ZONE, ROAD_LOOKAHEAD, make_scene

ENTRY_M = 6.0  # [m] junction entry ahead of the hand-made window's start
RADIUS = {"left": road.LEFT_TURN_RADIUS, "right": road.RIGHT_TURN_RADIUS}
UNIT = re.compile(r"(?<![\d.])\d+(?:\.\d+)?(?![\d.])(?! (m\b|km/h|s\b|%))")


def turn_scene(command: str, s: float, ego_v: float = 4.5, **kw) -> dict:
    """The scene dict of an ego at arc length ``s`` [m] of a ``command`` turn entered at ENTRY_M, on the lane."""
    b = make_scene(ego_v=ego_v, command=command, junction_m=ENTRY_M, **kw)
    x, y, th = b.route_path().pose(np.array([s]))
    b.ego_x, b.ego_y, b.ego_yaw = x, y, th
    scene = b.to_dicts()[0]
    validate_scene(scene)
    return scene


def arc_length(command: str) -> float:
    return np.pi / 2 * RADIUS[command]


# --------------------------------------------------------------------------- #
# the scene producer
# --------------------------------------------------------------------------- #
def test_scene_export_states_the_change_ahead():
    """Right turn (arc 10.21 m from 6 m): 2 m before the entry the change is 2 m ahead into the arc; 3 m into the
    arc 7.2 m of it remain, then straight; on the exit lane no change within ROAD_LOOKAHEAD (null)."""
    arc = arc_length("right")
    before = turn_scene("right", ENTRY_M - 2.0)["road"]
    assert (before["curvature"], before["curvature_change_m"], before["next_curvature"]) == (
        0.0, 2.0, round(-1 / road.RIGHT_TURN_RADIUS, 4))
    inside = turn_scene("right", ENTRY_M + 3.0)["road"]
    assert inside["curvature"] == round(-1 / road.RIGHT_TURN_RADIUS, 4)
    assert (inside["curvature_change_m"], inside["next_curvature"]) == (round(arc - 3.0, 1), 0.0)
    after = turn_scene("right", ENTRY_M + arc + 1.0)["road"]
    assert after["in_junction"] and after["curvature"] == 0.0
    assert after["curvature_change_m"] is None and after["next_curvature"] is None
    # a road without a junction: a curve of radius 40 m keeps its shape beyond the look-ahead
    road_only = make_scene(ego_v=8.0, curvature=1 / 40).to_dicts()[0]["road"]
    assert road_only["curvature_change_m"] is None and ROAD_LOOKAHEAD == 50.0


# --------------------------------------------------------------------------- #
# the text: positions on one curve read differently, the exit phase is not "Keep turning"
# --------------------------------------------------------------------------- #
@settings(max_examples=120, deadline=None)
@given(command=st.sampled_from(["left", "right"]), a=st.floats(0.0, 1.0), b=st.floats(0.0, 1.0),
       condition=st.sampled_from(["csn", "flat"]))
def test_two_positions_on_one_turn_arc_read_differently(command, a, b, condition):
    """Property: two ego positions on the same turn arc whose remaining arc lengths round to different whole
    metres give different prompts (csn and flat), each stating the remaining length with its unit."""
    arc = arc_length(command)
    s1, s2 = ENTRY_M + 0.02 + a * (arc - 0.04), ENTRY_M + 0.02 + b * (arc - 0.04)
    left1, left2 = turn_scene(command, s1)["road"]["curvature_change_m"], turn_scene(command, s2)["road"][
        "curvature_change_m"]
    t1, t2 = render(turn_scene(command, s1), condition).text, render(turn_scene(command, s2), condition).text
    for left, text in ((left1, t1), (left2, t2)):
        more = f"for {left:.0f} m more, then straight" if condition == "csn" else f"curve ends {left:.0f} m"
        assert more in text, text
        assert not UNIT.search(text), text
    if f"{left1:.0f}" != f"{left2:.0f}":
        assert t1 != t2
    if condition == "csn":
        assert t1.endswith(f"Keep turning {command} through the junction.")


@settings(max_examples=80, deadline=None)
@given(command=st.sampled_from(["left", "right"]), u=st.floats(0.0, 1.0), wet=st.booleans())
def test_exit_phase_says_the_turn_is_complete(command, u, wet):
    """Property: past the arc, still inside the junction area (the command still says the turn), the text says
    the turn is complete and never "Keep turning"; entering, it says when the turn starts."""
    arc = arc_length(command)
    scene = turn_scene(command, ENTRY_M + arc + 0.01 + u * (JUNCTION_EXIT_ZONE - 0.02), wetness=60.0 if wet else 0.0)
    assert scene["road"]["in_junction"] and scene["command"] == command
    text = render(scene, "csn").text
    assert "Keep turning" not in text and "[ROAD] in the junction" in text
    assert f"The {command} turn is complete, follow the exit lane" in text
    flat = render(scene, "flat").text
    assert "; turn complete;" in flat and "Keep" not in flat
    entering = render(turn_scene(command, ENTRY_M - 1.5), "csn").text
    assert "Keep turning" not in entering
    radius = {"left": 11, "right": 7}[command]  # 1 / 0.0952 = 10.5 m and 1 / 0.1538 = 6.5 m, to whole metres
    assert f"straight for 2 m, then curve to the {command}, radius {radius} m" in entering
    assert entering.endswith(f"Start the {command} turn in 2 m.")


def test_completed_turn_follows_the_exit_lane_zone():
    """After the arc a parked car on the exit lane's kerb side (ahead-right at 7 m) is not in the path (only beside
    it), while a scene that does not tell the turn's phase keeps the right turn's side stretch, which holds it."""
    parked = {"id": 1, "kind": "vehicle", "x": 6.0, "y": -4.0, "vx": 0.0, "vy": 0.0}
    done = turn_scene("right", ENTRY_M + arc_length("right") + 2.0)
    done["actors"] = [parked]
    assert render(done, "csn").instruction == ("The right turn is complete, follow the exit lane. Keep the lateral "
                                               "gap BECAUSE the stopped vehicle ahead-right at 7 m is beside the path.")
    f = extract_facts(done)
    assert f.turn == "complete" and not f.blocking
    unknown = {k: v for k, v in done["road"].items() if k not in ("curvature_change_m", "next_curvature")}
    assert "blocks the path" in render(dict(done, road=unknown), "csn").instruction  # not told: the turn stretch


# --------------------------------------------------------------------------- #
# the curve as a reason to slow
# --------------------------------------------------------------------------- #
def _curve(remaining):
    road_ = {"junction_ahead_m": None, "in_junction": False, "lanes_left_open": False, "lanes_right_open": False,
             "curvature": -1 / 20}
    if remaining != "absent":
        road_.update(curvature_change_m=remaining, next_curvature=None if remaining is None else 0.0)
    return {"schema": 1, "ego": {"speed": 8.0, "yaw_rate": 0.0, "speed_limit": 13.9}, "command": "follow",
            "road": road_, "signal": {"state": "none", "elapsed_s": None, "distance_m": None, "stop_sign": False},
            "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45}, "actors": []}


@pytest.mark.parametrize("remaining, reason", [
    ("absent", "Reduce speed BECAUSE the road curves right with radius 20 m."),
    (None, "Reduce speed BECAUSE the road curves right with radius 20 m."),
    (40.0, "Reduce speed BECAUSE the road curves right with radius 20 m for 40 m more."),
    (20.0, None),
])
def test_curve_reason_only_while_the_curve_lasts_the_plan(remaining, reason):
    """8 m/s on radius 20 m: 3.2 m/s² > 2 m/s². A curve that ends within 8 m/s · 4 s = 32 m is not a reason to
    slow (the action's target speed, the plan's at 4 s, lies past it); the shape is still stated."""
    text = render(_curve(remaining), "csn").text
    if reason is None:
        assert "BECAUSE" not in text and "curve to the right, radius 20 m, for 20 m more, then straight" in text
    else:
        assert text.endswith("Follow the lane. " + reason)


def test_curve_reason_horizon_mirrors_the_expert():
    from data_gen.sim import expert

    assert facts_mod.CURVE_REASON_HORIZON_S == expert.PLAN_HORIZON
