"""Runtime safety supervision of a driving policy (Simplex architecture, DESIGN §9).

The *advanced controller* (the trained language-model policy) drives; a *decision module*
checks a semantic envelope every control step; on a violation the *baseline controller*
(the rule-based expert with conservative settings) takes over for at least
``takeover_steps`` steps, then hands back.

Semantic envelope (:class:`SemanticSupervisor`, paper defaults):

* φ1 direction consistency, checked only *outside* junctions. The paper states it in the
  LMDrive/CARLA convention where the lateral axis points to the **right**: for command
  ``left`` the heading of the last predicted waypoint, θ = atan(w_lat / w_fwd), must be
  below −20° ("left negative"), symmetric (> +20°) for ``right``. Our ego frame has
  x forward and y **left** (DESIGN §6), so the lateral-right coordinate is −y and

      θ = atan2(−y_N, x_N)            [deg]   (left turn: θ < −20°, right turn: θ > +20°)

  A last waypoint closer than ``min_waypoint_distance`` (a stopped plan, e.g. waiting at a
  red light) has no defined heading and is not checked — our addition, it removes a false
  takeover of every standing car with a turn command.
* φ2 stuck: every step with throttle > 0.2 must be followed by v > 0.1 m/s within
  30 steps (1.5 s at 20 Hz). Formally, with ``t0`` the earliest throttle step not yet
  followed by motion, a violation fires at step t when t − t0 ≥ 30.

On a violation the baseline takes over for ``max(remaining, takeover_steps)`` steps (a
violation during a takeover extends it). During a takeover the baseline's commands are
limited to steer ≤ ``takeover_steer_scale`` × ``BASE_MAX_STEER`` and throttle ≤
``takeover_throttle_scale`` × ``BASE_MAX_THROTTLE`` (×1.2 and ×0.6 of the CARLA local
planner limits 0.8 / 0.75, i.e. 0.96 and 0.45). The passive per-step clamp
(|steer| ≤ 0.8, throttle ≤ 0.9) is a separate switch (``passive_clamp``): the paper found
it truncates useful evasive steering, so it is off by default.

The reactive baseline :class:`TTCMonitor` brakes fully whenever the time to collision
with an actor in the ego corridor drops below 2.0 s.

Every intervention is logged (:class:`Intervention`: step, reason, duration). Per-step
cost is a few µs: plain Python floats and ``math`` only, no numpy (see
``benchmarks/bench_supervisor.py``).

    sup = SemanticSupervisor()
    d = sup.step([(2.0, 0.0), (4.0, 0.0), (6.0, 0.0), (8.0, 0.0), (10.0, 0.0)],
                 "left", in_junction=False, throttle=0.5, speed=5.0)
    d.takeover, d.reason            # (True, 'direction')
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

from data_gen.schema.vocab import ACTOR_SIZE

# ---------------------------------------------------------------- paper constants
DIRECTION_THRESHOLD_DEG = 20.0  # [deg] |θ| a turn plan must exceed before the junction
MIN_WAYPOINT_DISTANCE = 1.0  # [m] below this the last waypoint has no defined heading
STUCK_THROTTLE = 0.2  # [-] throttle above which motion is expected
STUCK_SPEED = 0.1  # [m/s] speed that counts as motion
STUCK_WINDOW = 30  # [steps] motion must follow throttle within this many steps (1.5 s at 20 Hz)
TAKEOVER_STEPS = 20  # [steps] minimum duration of a baseline takeover
BASE_MAX_STEER = 0.8  # [-] steering limit of the baseline controller (CARLA local planner)
BASE_MAX_THROTTLE = 0.75  # [-] throttle limit of the baseline controller (CARLA local planner)
TAKEOVER_STEER_SCALE = 1.2  # [-] steering limit factor during takeover
TAKEOVER_THROTTLE_SCALE = 0.6  # [-] throttle limit factor during takeover
CLAMP_STEER = 0.8  # [-] passive clamp |steer| bound
CLAMP_THROTTLE = 0.9  # [-] passive clamp throttle bound
TTC_THRESHOLD = 2.0  # [s] TTC monitor: emergency brake below this
EGO_HALF_LENGTH = 2.4  # [m] ego bounding box, half length (TTC geometry)
EGO_HALF_WIDTH = 1.0  # [m] ego bounding box, half width (TTC geometry)

#: Actor footprint half extents (along x, along y) per kind for the TTC slab test [m].
ACTOR_HALF_EXTENT: dict[str, tuple[float, float]] = {kind: (0.5 * length, 0.5 * width)
                                                     for kind, (length, width) in ACTOR_SIZE.items()}

#: Commands whose direction φ1 checks; +1 = right turn (θ > +thr), −1 = left turn (θ < −thr).
TURN_SIGN: dict[str, int] = {"left": -1, "right": 1}


@dataclass
class SupervisorConfig:
    """Settings of :class:`SemanticSupervisor` (defaults = paper, DESIGN §9)."""

    # φ1 direction consistency check on/off
    direction_check: bool = True
    # φ1 threshold on |θ| of the last waypoint [deg]
    direction_threshold_deg: float = DIRECTION_THRESHOLD_DEG
    # φ1 is skipped when the last waypoint is closer than this [m] (heading undefined)
    min_waypoint_distance: float = MIN_WAYPOINT_DISTANCE
    # φ1 only when the junction is at most this far ahead [m] (null = whenever outside a junction, paper)
    direction_max_junction_distance: float | None = None
    # φ2 stuck check on/off
    stuck_check: bool = True
    # φ2 throttle above which motion is expected [-]
    stuck_throttle: float = STUCK_THROTTLE
    # φ2 speed that counts as motion [m/s]
    stuck_speed: float = STUCK_SPEED
    # φ2 window: motion must follow throttle within this many steps
    stuck_window: int = STUCK_WINDOW
    # minimum takeover duration of the baseline controller [steps]
    takeover_steps: int = TAKEOVER_STEPS
    # steering limit factor of the baseline during takeover (× BASE_MAX_STEER)
    takeover_steer_scale: float = TAKEOVER_STEER_SCALE
    # throttle limit factor of the baseline during takeover (× BASE_MAX_THROTTLE)
    takeover_throttle_scale: float = TAKEOVER_THROTTLE_SCALE
    # passive per-step clamp of the advanced controller's commands (separate switch, off in the paper)
    passive_clamp: bool = False
    # passive clamp |steer| bound
    clamp_steer: float = CLAMP_STEER
    # passive clamp throttle bound
    clamp_throttle: float = CLAMP_THROTTLE

    def check(self) -> list[str]:
        problems = []
        if not 0.0 < self.direction_threshold_deg < 90.0:
            problems.append(f"direction_threshold_deg must be in (0, 90), got {self.direction_threshold_deg}")
        for name in ("min_waypoint_distance", "stuck_throttle", "stuck_speed"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.direction_max_junction_distance is not None and self.direction_max_junction_distance <= 0:
            problems.append(
                f"direction_max_junction_distance must be > 0 or null, got {self.direction_max_junction_distance}"
            )
        for name in ("stuck_window", "takeover_steps"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("takeover_steer_scale", "takeover_throttle_scale", "clamp_steer", "clamp_throttle"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        return problems


@dataclass
class TTCConfig:
    """Settings of :class:`TTCMonitor` (reactive baseline)."""

    # emergency brake when the time to collision is below this [s]
    threshold_s: float = TTC_THRESHOLD
    # ego half length [m]
    ego_half_length: float = EGO_HALF_LENGTH
    # ego half width [m]
    ego_half_width: float = EGO_HALF_WIDTH

    def check(self) -> list[str]:
        problems = []
        for name in ("threshold_s", "ego_half_length", "ego_half_width"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        return problems


class Decision:
    """Outcome of one supervisor step.

    ``takeover``: the baseline controller drives this step; ``reason``: why ("direction",
    "stuck", "ttc"; None when the advanced controller drives); ``triggered``: a violation
    was detected at this very step (start or extension of a takeover).
    """

    __slots__ = ("takeover", "reason", "triggered")

    def __init__(self, takeover: bool, reason: str | None, triggered: bool = False):
        self.takeover = takeover
        self.reason = reason
        self.triggered = triggered

    def __repr__(self) -> str:
        return f"Decision(takeover={self.takeover}, reason={self.reason!r}, triggered={self.triggered})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Decision) and (self.takeover, self.reason, self.triggered) == (
            other.takeover,
            other.reason,
            other.triggered,
        )


_PASS = Decision(False, None, False)  # shared, immutable by convention: the common case costs no allocation


@dataclass
class Intervention:
    """One takeover episode: started at ``step`` for ``reason``, lasted ``steps`` steps."""

    step: int
    reason: str
    steps: int = 0
    # the quantity that violated the envelope (θ [deg] for direction, window [steps] for stuck, TTC [s])
    value: float = 0.0

    def to_dict(self) -> dict:
        return {"step": self.step, "reason": self.reason, "steps": self.steps, "value": self.value}


def last_waypoint(waypoints: Sequence) -> tuple[float, float]:
    """The last (x, y) of ``[(x, y), ...]`` or of a flat even-length ``[x1, y1, ..., xN, yN]``."""
    n = len(waypoints)
    if n == 0:
        raise ValueError("waypoints must hold at least one point")
    last = waypoints[-1]
    try:
        x, y = last
    except TypeError:  # a scalar: flat layout
        if n % 2:
            raise ValueError(f"flat waypoints must have an even length, got {n}") from None
        return float(waypoints[-2]), float(last)
    return float(x), float(y)


def waypoint_heading_deg(x: float, y: float) -> float:
    """θ = atan2(−y, x) in degrees: heading of an ego-frame point (x fwd, y left) with right positive."""
    return math.degrees(math.atan2(-y, x))


def clamp_controls(steer: float, throttle: float, max_steer: float, max_throttle: float) -> tuple[float, float]:
    """Clip |steer| ≤ max_steer and 0 ≤ throttle ≤ max_throttle (plain floats)."""
    if steer > max_steer:
        steer = max_steer
    elif steer < -max_steer:
        steer = -max_steer
    if throttle > max_throttle:
        throttle = max_throttle
    elif throttle < 0.0:
        throttle = 0.0
    return steer, throttle


class SemanticSupervisor:
    """Simplex decision module with the semantic envelope φ1 (direction) and φ2 (stuck).

    Call :meth:`step` once per control step with the *advanced controller's* output; when
    the returned decision says ``takeover``, apply the baseline's commands passed through
    :meth:`limit_takeover`. ``interventions`` lists every takeover episode.
    """

    def __init__(self, config: SupervisorConfig | None = None):
        self.config = config or SupervisorConfig()
        problems = self.config.check()
        if problems:
            raise ValueError("invalid SupervisorConfig: " + "; ".join(problems))
        c = self.config
        self._thr = c.direction_threshold_deg
        self._min_d2 = c.min_waypoint_distance**2
        self._max_junction = c.direction_max_junction_distance
        self._stuck_throttle = c.stuck_throttle
        self._stuck_speed = c.stuck_speed
        self._window = c.stuck_window
        self._hold = c.takeover_steps
        self.takeover_max_steer = min(1.0, c.takeover_steer_scale * BASE_MAX_STEER)
        self.takeover_max_throttle = min(1.0, c.takeover_throttle_scale * BASE_MAX_THROTTLE)
        self.reset()

    def reset(self) -> None:
        """Forget all state (start of a new route)."""
        self.interventions: list[Intervention] = []
        self.t = 0  # index of the next step
        self._remaining = 0  # takeover steps left
        self._reason: str | None = None
        self._pending: int | None = None  # earliest throttle step not yet followed by motion

    def direction_violation(
        self, waypoints: Sequence, command: str, in_junction: bool, junction_ahead_m: float | None = None
    ) -> float | None:
        """θ [deg] when φ1 is violated, else None (φ1 alone, no state change)."""
        sign = TURN_SIGN.get(command)
        if sign is None or in_junction:
            return None
        if self._max_junction is not None and (junction_ahead_m is None or junction_ahead_m > self._max_junction):
            return None
        x, y = last_waypoint(waypoints)
        if x * x + y * y < self._min_d2:
            return None
        theta = math.degrees(math.atan2(-y, x))
        if sign * theta > self._thr:  # left: θ < −thr, right: θ > +thr
            return None
        return theta

    def step(
        self,
        waypoints: Sequence,
        command: str,
        in_junction: bool,
        throttle: float,
        speed: float,
        junction_ahead_m: float | None = None,
    ) -> Decision:
        """Check one step of the advanced controller.

        waypoints : predicted ego-frame waypoints (x forward, y left) [m], pairs or flat
        command   : navigation command (left|right|straight|follow|change_left|change_right)
        in_junction : whether the ego is inside a junction now (φ1 is skipped there)
        throttle  : the advanced controller's throttle this step [0, 1]
        speed     : ego speed [m/s]
        junction_ahead_m : distance to the next junction [m]; only read when
            ``direction_max_junction_distance`` is set
        """
        t = self.t
        self.t = t + 1
        reason = None
        value = 0.0
        if self.config.direction_check:
            theta = self.direction_violation(waypoints, command, in_junction, junction_ahead_m)
            if theta is not None:
                reason, value = "direction", theta
        if self.config.stuck_check and self._remaining == 0:
            # φ2 is paused while the baseline drives: the car's motion is not the policy's
            if speed > self._stuck_speed:
                self._pending = None
            elif throttle > self._stuck_throttle and self._pending is None:
                self._pending = t
            if self._pending is not None and t - self._pending >= self._window and reason is None:
                reason, value = "stuck", float(t - self._pending)
        if reason is not None:
            if self._remaining == 0:
                self.interventions.append(Intervention(step=t, reason=reason, value=value))
                self._reason = reason
            self._pending = None
            if self._remaining < self._hold:
                self._remaining = self._hold
            self.interventions[-1].steps += 1
            self._remaining -= 1
            return Decision(True, self._reason, True)
        if self._remaining > 0:
            self.interventions[-1].steps += 1
            self._remaining -= 1
            return Decision(True, self._reason, False)
        return _PASS

    def limit_takeover(self, steer: float, throttle: float) -> tuple[float, float]:
        """The baseline's commands under the takeover limits (steer ×1.2, throttle ×0.6)."""
        return clamp_controls(steer, throttle, self.takeover_max_steer, self.takeover_max_throttle)

    def clamp(self, steer: float, throttle: float) -> tuple[float, float]:
        """Passive clamp of the advanced controller's commands when ``passive_clamp`` is on."""
        if not self.config.passive_clamp:
            return steer, throttle
        return clamp_controls(steer, throttle, self.config.clamp_steer, self.config.clamp_throttle)

    def summary(self) -> dict:
        """Counts of interventions per reason and the takeover steps in total."""
        counts = {r: 0 for r in ("direction", "stuck")}
        for iv in self.interventions:
            counts[iv.reason] = counts.get(iv.reason, 0) + 1
        return {"interventions": len(self.interventions), "by_reason": counts,
                "takeover_steps": sum(iv.steps for iv in self.interventions)}


class SwitchOutput(NamedTuple):
    """The commands a :class:`SimplexSwitch` lets through for one step."""

    steer: float
    throttle: float
    brake: float
    source: str  # "policy" (the advanced controller, passive clamp applied) or "baseline"
    reason: str | None  # why the baseline drives ("direction", "stuck"), None when the policy does
    new_intervention: Intervention | None  # the takeover episode that started this step, else None


class SimplexSwitch:
    """The Simplex switch of one vehicle (DESIGN §9): decision module, baseline controller, passive clamp.

    Every step :meth:`select` checks the advanced controller's plan with the
    :class:`SemanticSupervisor`; on a takeover the baseline's commands (``baseline()``, asked for only
    then) pass under the takeover limits, otherwise the policy's pass the optional passive clamp.
    The built-in closed loop and the CARLA agent drive through this one object.

        switch = SimplexSwitch()
        out = switch.select((0.0, 0.5, 0.0), waypoints, "left", in_junction=False, speed=5.0,
                            baseline=lambda: (0.1, 0.3, 0.0))
        out.source, out.reason          # ('baseline', 'direction') for a plan that goes straight
    """

    def __init__(self, config: SupervisorConfig | None = None):
        self.supervisor = SemanticSupervisor(config)

    @property
    def interventions(self) -> list[Intervention]:
        return self.supervisor.interventions

    def reset(self) -> None:
        self.supervisor.reset()

    def select(self, policy: Sequence[float], waypoints: Sequence, command: str, in_junction: bool, speed: float,
               baseline: Callable[[], Sequence[float]], junction_ahead_m: float | None = None) -> SwitchOutput:
        """The commands of this step. ``policy``: the advanced controller's (steer, throttle, brake);
        ``waypoints``: its plan (ego frame, m); ``baseline``: returns the baseline's (steer, throttle,
        brake); the other arguments as :meth:`SemanticSupervisor.step`."""
        sup = self.supervisor
        steer, throttle, brake = (float(v) for v in policy)
        episodes = len(sup.interventions)
        d = sup.step(waypoints, command, in_junction, throttle, speed, junction_ahead_m=junction_ahead_m)
        if not d.takeover:
            steer, throttle = sup.clamp(steer, throttle)
            return SwitchOutput(steer, throttle, brake, "policy", None, None)
        b_steer, b_throttle, b_brake = (float(v) for v in baseline())
        steer, throttle = sup.limit_takeover(b_steer, b_throttle)
        started = sup.interventions[-1] if len(sup.interventions) > episodes else None
        return SwitchOutput(steer, throttle, b_brake, "baseline", d.reason, started)

    def summary(self) -> dict:
        return self.supervisor.summary()


def time_to_collision(
    ego_speed: float,
    actors: Iterable,
    ego_half_length: float = EGO_HALF_LENGTH,
    ego_half_width: float = EGO_HALF_WIDTH,
    horizon: float = 10.0,
) -> float:
    """Smallest constant-velocity time to collision [s] with any actor (``inf`` when none).

    The ego drives along +x at ``ego_speed``; an actor (ego frame, velocities in ego axes,
    DESIGN §6 dict with x, y, vx, vy, kind — half extents from ``ACTOR_HALF_EXTENT`` — or a
    tuple ``(x, y, vx, vy[, r[, r_y]])`` with half extents r along x and r_y (default r)
    along y) moves with relative velocity (vx − v_ego, vy). A collision is an overlap of the
    two axis-aligned boxes, two slab tests:

        |x + (vx − v_ego) t| ≤ L + r   and   |y + vy t| ≤ W + r_y

    Each slab gives a time interval (linear motion); TTC is the start of their intersection
    within [0, horizon]. An actor already overlapping gives 0.
    """
    best = math.inf
    for a in actors:
        if isinstance(a, dict):
            x, y, vx, vy = a["x"], a["y"], a.get("vx", 0.0), a.get("vy", 0.0)
            r, ry = ACTOR_HALF_EXTENT.get(a.get("kind", "vehicle"), (1.0, 1.0))
        else:
            x, y, vx, vy = a[0], a[1], a[2], a[3]
            r = a[4] if len(a) > 4 else 1.0
            ry = a[5] if len(a) > 5 else r
        lo, hi = _slab(x, vx - ego_speed, ego_half_length + r, horizon)
        if lo > hi:
            continue
        lo2, hi2 = _slab(y, vy, ego_half_width + ry, horizon)
        lo, hi = max(lo, lo2), min(hi, hi2)
        if lo <= hi and lo < best:
            best = lo
    return best


def _slab(p: float, v: float, half: float, horizon: float) -> tuple[float, float]:
    """Interval of t in [0, horizon] with |p + v t| ≤ half (empty: lo > hi)."""
    if abs(v) < 1e-9:
        return (0.0, horizon) if abs(p) <= half else (1.0, 0.0)
    t1, t2 = (-half - p) / v, (half - p) / v
    if t1 > t2:
        t1, t2 = t2, t1
    return max(t1, 0.0), min(t2, horizon)


class TTCMonitor:
    """Reactive baseline: emergency brake while TTC < ``threshold_s`` (2.0 s).

    :meth:`step` returns a :class:`Decision` with reason ``"ttc"``; the caller then applies
    steer unchanged, throttle 0, brake 1. Each contiguous braking episode is one
    :class:`Intervention`.
    """

    def __init__(self, config: TTCConfig | None = None):
        self.config = config or TTCConfig()
        problems = self.config.check()
        if problems:
            raise ValueError("invalid TTCConfig: " + "; ".join(problems))
        self.reset()

    def reset(self) -> None:
        self.interventions: list[Intervention] = []
        self.t = 0
        self._active = False
        self.last_ttc = math.inf

    def step(self, ego_speed: float, actors: Iterable) -> Decision:
        """ego_speed [m/s]; actors in the ego frame (see :func:`time_to_collision`)."""
        t = self.t
        self.t = t + 1
        c = self.config
        ttc = time_to_collision(ego_speed, actors, c.ego_half_length, c.ego_half_width)
        self.last_ttc = ttc
        if ttc < c.threshold_s:
            if not self._active:
                self.interventions.append(Intervention(step=t, reason="ttc", value=ttc))
                self._active = True
                triggered = True
            else:
                triggered = False
            self.interventions[-1].steps += 1
            return Decision(True, "ttc", triggered)
        self._active = False
        return _PASS

    def summary(self) -> dict:
        return {"interventions": len(self.interventions), "by_reason": {"ttc": len(self.interventions)},
                "takeover_steps": sum(iv.steps for iv in self.interventions)}
