"""The one world: a data-generation rollout and a closed-loop route advance the same state alike."""

from types import SimpleNamespace

import numpy as np

from data_gen.rollout import rollout
from data_gen.route_drive import RouteDrive
from data_gen.scenario import snapshot
from data_gen.world import ExpertDriver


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
