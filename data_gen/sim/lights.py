"""The traffic-light cycle (the one in the package): green → yellow → red → green.

A junction's ego-approach light is described by its state and the time spent in it at t = 0;
its phase at time t [s] is

    φ(t) = (start(state) + elapsed + t) mod (GREEN_TIME + YELLOW_TIME + RED_TIME),
    start(green) = 0, start(yellow) = GREEN_TIME, start(red) = GREEN_TIME + YELLOW_TIME,

green for φ < GREEN_TIME, yellow up to GREEN_TIME + YELLOW_TIME, red after.  The cross road
of the same junction runs CROSS_SHIFT later (``cross=True``): it is green only while the
approach is red, and both are red for YELLOW_TIME in between.
"""

from __future__ import annotations

import numpy as np

from data_gen.schema.vocab import GREEN, NO_LIGHT, RED, YELLOW

GREEN_TIME, YELLOW_TIME, RED_TIME = 12.0, 3.0, 15.0  # [s] light phase durations
CYCLE = GREEN_TIME + YELLOW_TIME + RED_TIME  # [s]
CROSS_SHIFT = GREEN_TIME + YELLOW_TIME  # [s] the cross road's phase lead


def _phase(light0, elapsed0, t, cross=False):
    start = np.select([light0 == GREEN, light0 == YELLOW], [0.0, GREEN_TIME], GREEN_TIME + YELLOW_TIME)
    return np.mod(start + elapsed0 + t + np.where(cross, CROSS_SHIFT, 0.0), CYCLE)


def light_at(light0, elapsed0, t, cross=False):
    """Light state (vocab GREEN / YELLOW / RED, NO_LIGHT stays) at time t [s] (module doc)."""
    phase = _phase(light0, elapsed0, t, cross)
    state = np.where(phase < GREEN_TIME, GREEN, np.where(phase < GREEN_TIME + YELLOW_TIME, YELLOW, RED))
    return np.where(light0 == NO_LIGHT, NO_LIGHT, state)


def light_phase(light0, elapsed0, t):
    """(state, seconds spent in that state) of the approach light at time t [s]."""
    phase = _phase(light0, elapsed0, t)
    state = light_at(light0, elapsed0, t)
    elapsed = np.select([state == GREEN, state == YELLOW], [phase, phase - GREEN_TIME], phase - GREEN_TIME - YELLOW_TIME)
    return state, np.where(light0 == NO_LIGHT, 0.0, elapsed)
