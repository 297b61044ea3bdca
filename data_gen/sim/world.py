"""The world both data generation and closed-loop evaluation step, and the expert as a driver.

    world = World(scenes, initial_state(scenes, 1))      # scenes: a SceneBatch (S scenes)
    world.drive(ExpertDriver(), 2.0)                     # the expert drives 2 s
    start = world.state.repeat(num_candidates)           # branch: candidates from the same state

A world is a ``SceneBatch`` (the road window, lights, weather and the actors' static
parameters) and a ``simulator.WorldState`` (ego (S, C), actors (S, C, A)); ``World.step``
is ``simulator.step`` (the one bicycle model, IDM, light cycle and lane keeping), so a
counterfactual rollout (``data_gen.generation.rollout``) and a closed-loop route
(``data_gen.sim.route_drive``) advance the same arrays with the same code.

:class:`ExpertDriver` is the one expert (``data_gen.sim.expert.plan``) as a controller: it
re-plans every REPLAN_STEPS physics steps from the current state and follows its own
action with the waypoint tracker, exactly like a policy that emits the same action text.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data_gen.schema.actions import WAYPOINT_DT
from data_gen.sim.expert import PlanModifiers, expert_modifiers, plan
from data_gen.sim.scene_batch import SceneBatch
from data_gen.sim.simulator import (
    DT,
    StepFixed,
    Tracker,
    WorldState,
    initial_state,
    overlap,
    step,
    step_fixed,
)

REPLAN_STEPS = int(round(WAYPOINT_DT / DT))  # the expert re-plans every 0.5 s (the waypoint spacing)


class ExpertDriver:
    """The expert plan tracked by the waypoint tracker, re-planned every ``replan_steps`` steps.

    ``mods`` (S, C) changes the plan (``expert.PlanModifiers``; the "ignore hazards" agent
    and the supervisor's conservative baseline are expert drivers with modifiers).
    """

    def __init__(self, mods: PlanModifiers | None = None, replan_steps: int = REPLAN_STEPS):
        self.mods = mods
        self.replan_steps = replan_steps
        self.tracker: Tracker | None = None
        self.last_action: np.ndarray | None = None
        self._count = 0

    def reset(self) -> None:
        self.tracker, self.last_action, self._count = None, None, 0

    def controls(self, scenes: SceneBatch, st: WorldState):
        """(accel [m/s^2], steer [rad]) of shape (S, C) at ``st``."""
        if self.tracker is None or self._count % self.replan_steps == 0:
            mods = self.mods if self.mods is not None else expert_modifiers(st.ev.shape)
            self.last_action = plan(scenes, st, mods)
            self.tracker = Tracker.from_actions(self.last_action, st)
        self._count += 1
        return self.tracker.controls(st)

    def advance(self, old: WorldState, new: WorldState) -> None:
        self.tracker.advance(old, new)


@dataclass
class DriveTrace:
    """A drive: (S, T) arrays of the first candidate, sampled after every physics step."""

    t: np.ndarray  # (T,) [s]
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    collided: np.ndarray  # (S,) bool: the ego overlapped any actor at some step


class World:
    """Scenes and their state, stepped by ``simulator.step`` (module doc)."""

    def __init__(self, scenes: SceneBatch, state: WorldState):
        self.scenes, self.state = scenes, state

    def step(self, accel: np.ndarray, steer: np.ndarray, fixed: StepFixed | None = None) -> WorldState:
        """Advance one physics step under (S, C) ego controls; returns the new state (``fixed``: see ``simulator.step``)."""
        self.state = step(self.scenes, self.state, accel, steer, fixed=fixed)
        return self.state

    def drive(self, driver, duration_s: float) -> DriveTrace:
        """Let ``driver`` (``controls(scenes, st)``, ``advance(old, new)``) drive ``duration_s`` seconds."""
        xs, ys, yaws, vs, ts = [], [], [], [], []
        collided = np.zeros(len(self.scenes), bool)
        fixed = step_fixed(self.scenes)  # nothing changes the scenes' actors during a drive
        for _ in range(int(round(duration_s / DT))):
            old = self.state
            accel, steer = driver.controls(self.scenes, old)
            new = self.step(accel, steer, fixed)
            driver.advance(old, new)
            collided |= overlap(self.scenes, new)[:, 0].any(-1)
            xs.append(new.ex[:, 0]), ys.append(new.ey[:, 0]), yaws.append(new.eyaw[:, 0]), vs.append(new.ev[:, 0])
            ts.append(new.t)
        stack = lambda a: np.stack(a, 1) if a else np.zeros((len(self.scenes), 0))  # noqa: E731
        return DriveTrace(np.array(ts), stack(xs), stack(ys), stack(yaws), stack(vs), collided)


def drive_expert(scenes: SceneBatch, duration_s: float) -> DriveTrace:
    """Drive every scene with the expert from the scene's start for ``duration_s`` seconds."""
    return World(scenes, initial_state(scenes, 1)).drive(ExpertDriver(), duration_s)
