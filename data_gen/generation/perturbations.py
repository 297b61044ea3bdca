"""Named perturbation families of the expert plan: where rejected candidates come from.

Each family changes the expert plan in one understandable way (``expert.PlanModifiers``),
with its strength drawn from the generator passed in:

=================  ===========================================================================
ignore_hazard      plan as if no leader, crosser or light existed
wrong_direction    take another exit of the junction ahead (none ahead: drift a lane to the left)
late_braking       hazards ignored for the first 0.8–2.0 s of the plan
weak_braking       never decelerate harder than 0.4–1.2 m/s²
over_speed         1.25–1.6 × the speed limit, no slowing for turns and curves
lane_departure     drift 1.5–3.5 m to a random side by the last waypoint
over_timid_stop    brake to a standstill at 2–4 m/s² whatever the scene
=================  ===========================================================================

Draws of one scene visit every family once (in a seeded random order) before any repeats.
"""

from __future__ import annotations

import numpy as np

from data_gen.sim import road
from data_gen.sim.expert import PlanModifiers, expert_modifiers
from data_gen.sim.scene_batch import SceneBatch

FAMILIES = ("ignore_hazard", "wrong_direction", "late_braking", "weak_braking", "over_speed",
            "lane_departure", "over_timid_stop")
(IGNORE_HAZARD, WRONG_DIRECTION, LATE_BRAKING, WEAK_BRAKING, OVER_SPEED, LANE_DEPARTURE,
 OVER_TIMID_STOP) = range(len(FAMILIES))


def draw_families(rng: np.random.Generator, num_scenes: int, num_draws: int, start: int = 0) -> np.ndarray:
    """(S, D) family indices: per scene a random permutation of all families, repeated.

    ``start`` continues the cycle (later rounds of draws carry on where earlier ones ended).
    """
    perm = np.argsort(rng.random((num_scenes, len(FAMILIES))), axis=1)
    cols = (start + np.arange(num_draws)) % len(FAMILIES)
    return perm[:, cols]


def draw_modifiers(rng: np.random.Generator, scenes: SceneBatch, families: np.ndarray) -> PlanModifiers:
    """Plan modifiers (S, D) for the given family indices, strengths drawn from ``rng``."""
    shape = families.shape
    mods = expert_modifiers(shape)
    u = lambda lo, hi: rng.uniform(lo, hi, shape)  # noqa: E731
    is_ = lambda f: families == f  # noqa: E731
    mods.ignore_hazards = is_(IGNORE_HAZARD)
    # wrong direction: another exit that exists, else a lane to the left
    turn = scenes.turn[:, None]
    pick = rng.random(shape)
    full = np.broadcast_to(scenes.branches[:, None, :], shape + (3,))
    first, second = (turn + 1) % 3 + np.zeros(shape, int), (turn + 2) % 3 + np.zeros(shape, int)
    first_ok = np.take_along_axis(full, first[..., None], -1)[..., 0]
    second_ok = np.take_along_axis(full, second[..., None], -1)[..., 0]
    wrong = np.where(first_ok & second_ok, np.where(pick < 0.5, first, second), np.where(first_ok, first, second))
    # another exit exists only while the junction is still ahead; inside it or past it: drift a lane
    junction = (scenes.has_junction & (scenes.ego_s < scenes.l_a - 2.0))[:, None] & np.broadcast_to(True, shape)
    mods.turn = np.where(is_(WRONG_DIRECTION) & junction, wrong, -1)
    lateral = np.where(is_(WRONG_DIRECTION) & ~junction, road.LANE_WIDTH * u(0.9, 1.2), 0.0)
    lateral = np.where(is_(LANE_DEPARTURE), np.where(rng.random(shape) < 0.5, 1.0, -1.0) * u(1.5, 3.5), lateral)
    mods.lateral_offset = lateral
    mods.brake_delay = np.where(is_(LATE_BRAKING), u(0.8, 2.0), 0.0)
    mods.decel_cap = np.where(is_(WEAK_BRAKING), u(0.4, 1.2), np.inf)
    mods.speed_scale = np.where(is_(OVER_SPEED), u(1.25, 1.6), 1.0)
    mods.ignore_turn_speed = is_(OVER_SPEED)
    mods.stop_decel = np.where(is_(OVER_TIMID_STOP), u(2.0, 4.0), 0.0)
    return mods
