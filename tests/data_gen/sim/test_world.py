"""The one world: a data-generation rollout and a closed-loop route advance the same state alike."""

from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hst

from data_gen.generation.rollout import rollout
from data_gen.sim import road
from data_gen.sim.lights import light_at
from data_gen.sim.route_drive import RouteDrive
from data_gen.sim.scenario import snapshot
from data_gen.sim.scene_batch import GREEN, RED, make_scene
from data_gen.sim.simulator import initial_state, step
from data_gen.sim.world import ExpertDriver, World, drive_expert


def _route(**kw):
    cfg = dict(name="r", town="town01", index=3, weather="rain", length_m=300.0, seed=5, vehicles_per_100m=None,
               oncoming_per_100m=None, pedestrians_per_100m=None, parked_per_100m=1.0, lights="cycle")
    cfg.update(kw)
    return SimpleNamespace(**cfg)


def _drive_expert(drive: RouteDrive, steps: int) -> None:
    driver = ExpertDriver()
    for _ in range(steps):
        old = drive.world.state
        accel, steer = driver.controls(drive.world.scenes, old)
        drive.step_accel(accel[:, 0], steer[:, 0])
        driver.advance(old, drive.world.state)


def test_generator_rollout_and_closed_loop_runner_give_the_same_trajectory():
    """Parity: from one state, the same controls give bit-identical ego trajectories (and actors)
    whether the data generator's rollout or the closed-loop runner steps the world."""
    drive = RouteDrive([(_route(), 0), (_route(index=4, town="town03", weather="night"), 1)])
    _drive_expert(drive, 150)
    leg0 = drive.leg.copy()
    scenes = drive.world.scenes.take(np.arange(drive.B))
    start = drive.world.state.copy()
    steps = 40
    seq_a = 0.8 * np.sin(np.arange(steps) / 7.0)[:, None] * np.ones((1, drive.B))
    seq_d = 0.05 * np.cos(np.arange(steps) / 5.0)[:, None] * np.ones((1, drive.B))
    calls = iter(range(steps))

    def controls(st):
        i = next(calls)
        return seq_a[i][:, None], seq_d[i][:, None]

    gen = rollout(scenes, np.zeros((drive.B, 1, 11)), steps * 0.05, start=start, controls=controls).trajectory[:, 0]
    loop = []
    for i in range(steps):
        drive.step_accel(seq_a[i], seq_d[i])
        st = drive.world.state
        loop.append(np.stack([st.ex[:, 0], st.ey[:, 0], st.eyaw[:, 0], st.ev[:, 0]], -1))
    assert np.array_equal(drive.leg, leg0)  # the window did not move on: one world, one code path
    assert np.array_equal(gen, np.stack(loop, axis=1))
    assert np.abs(gen[:, -1, :2] - gen[:, 0, :2]).max() > 1.0  # it moved


def test_branch_snapshot_is_the_scene_seen_in_closed_loop():
    """The scene a data-generation row would store equals the closed-loop observation of that state."""
    drive = RouteDrive([(_route(), 0)])
    _drive_expert(drive, 300)
    a = snapshot(drive.world.scenes, drive.world.state).to_dicts(yaw_rate=drive.yaw_rate)[0]
    assert a == drive.observe(0)


def test_expert_completes_a_route_through_junctions_without_infractions():
    drive = RouteDrive([(_route(length_m=250.0), 0)], record=True)
    driver = ExpertDriver()
    phases = set()
    while not drive.done:
        old = drive.world.state
        accel, steer = driver.controls(drive.world.scenes, old)
        drive.step_accel(accel[:, 0], steer[:, 0])
        driver.advance(old, drive.world.state)
        phases.add(int(drive.world.scenes.phase_at(drive.es)[0]))
    assert drive.termination[0] == "completed" and drive.infractions(0) == []
    assert {1, 2, 3} <= phases  # approach, junction, exit
    assert len(drive.record[0].ego) == drive.steps[0]


# ---------------------------------------------------------------- behaviour properties


@settings(max_examples=50, deadline=None)
@given(light=hst.sampled_from([1, 2, 3]), elapsed=hst.floats(0.0, 11.9), t=hst.floats(0.0, 200.0))
def test_approach_and_cross_lights_are_never_green_together(light, elapsed, t):
    a = light_at(np.array(light), np.array(elapsed), t)
    c = light_at(np.array(light), np.array(elapsed), t, cross=True)
    assert not (a == GREEN and c == GREEN)


@settings(max_examples=15, deadline=None)
@given(k=hst.floats(-1 / 25, 1 / 25), v=hst.floats(4.0, 10.0))
def test_lane_following_traffic_stays_in_its_lane_on_a_curve(k, v):
    """An IDM car ahead in the ego lane (and an oncoming one) keep within 0.5 m of their lanes
    along a curved road, for 6 s. The oncoming car starts 70 m ahead, so at 10 m/s it is still on the
    window's modelled road after 6 s (behind the window's start an actor keeps its curvature: ``lane_curvature``)."""
    lat_onc = road.LANE_WIDTH
    path = road.junction_path(k, road.NO_JUNCTION, road.STRAIGHT)
    x1, y1, th1 = (float(q) for q in path.pose(15.0))
    x2, y2, th2 = (float(q) for q in path.pose(70.0))
    scene = make_scene(ego_v=0.0, curvature=k, actors=(
        {"kind": "vehicle", "x": x1, "y": y1, "yaw": th1, "v": v, "v_des": v},
        {"kind": "vehicle", "x": x2 - lat_onc * np.sin(th2), "y": y2 + lat_onc * np.cos(th2), "yaw": th2 + np.pi,
         "v": v, "v_des": v}))
    scene.alane[0] = [0.0, lat_onc]
    st = initial_state(scene, 1)
    for _ in range(120):
        st = step(scene, st, np.full((1, 1), -1.0), np.zeros((1, 1)))
        _, lat = scene.route_path()[:, None, None].project(st.ax, st.ay)
        assert abs(lat[0, 0, 0]) < 0.5 and abs(lat[0, 0, 1] - lat_onc) < 0.5


def test_cross_traffic_stops_at_its_own_red_light():
    """A cross-road car on a lit junction: stops before its line while the cross light is red."""
    x, y, yaw, lx, ly = road.cross_lane(40.0, 0.0, 0.0, True, 30.0)
    scene = make_scene(ego_v=0.0, junction_m=40.0, command="straight", light="green", light_elapsed=0.0,
                       actors=({"kind": "vehicle", "x": float(x), "y": float(y), "yaw": float(yaw), "v": 8.0,
                                "v_des": 8.0},))
    scene.aline_x[0, 0], scene.aline_y[0, 0], scene.alight[0, 0] = lx, ly, 1
    world = World(scene, initial_state(scene, 1))
    for _ in range(200):  # 10 s: the cross light stays red while the approach is green (12 s)
        assert light_at(scene.light, scene.light_elapsed, world.state.t, cross=True)[0] == RED
        world.step(np.full((1, 1), -1.0), np.zeros((1, 1)))
        ahead = (lx - world.state.ax[0, 0, 0]) * np.cos(yaw) + (ly - world.state.ay[0, 0, 0]) * np.sin(yaw)
        assert ahead > 0.5 * 4.6 - 0.6  # its front never passes the line
    assert world.state.av[0, 0, 0] < 0.2


def test_expert_stands_at_a_stop_sign_then_goes():
    scene = make_scene(ego_v=7.0, junction_m=30.0, command="straight")
    scene.stop_sign[0] = True
    tr = drive_expert(scene, 14.0)
    front = tr.x[0] + 0.5 * 4.6
    stood = (tr.v[0] < 0.3) & (front < 30.0) & (front > 30.0 - 5.0)
    assert stood.any() and np.all(front[: int(np.argmax(stood))] < 30.5)
    assert tr.x[0, -1] > 45.0  # and drove on through the junction
