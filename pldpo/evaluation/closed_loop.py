"""Closed-loop route evaluation in the built-in simulator (DESIGN §8-§9): suite config and runner.

    from pldpo.evaluation.agents import ExpertAgent, call_generator
    from pldpo.evaluation.closed_loop import load_suite, run_suite
    suite = load_suite("configs/eval/paper16.yaml")
    results = run_suite(suite, ExpertAgent(), repetitions=1)     # list[leaderboard.RouteResult]

Where things are: the suite config and the runner live here; the world is the one data
generation steps (``data_gen.sim.route_drive.RouteDrive``: routes, traffic, observation,
infractions, on ``data_gen.sim.simulator.step``); the agents (expert, ignore-hazards, straight,
noop, text policy) and the text generators in ``pldpo.evaluation.agents``; the scores in
``pldpo.evaluation.leaderboard``; route pictures in ``pldpo.evaluation.route_plot``.

**Suite.** An :class:`EvalSuite` lists routes (town family, route index, weather preset,
length, seed, traffic densities); ``configs/eval/paper16.yaml`` is the paper's 16 routes over
the 8 town families with 4 night, 5 rain, 3 dense-fog and 4 clear routes.

**Runner.** :func:`run_suite` steps every route × repetition in a
:class:`data_gen.sim.route_drive.RouteDrive` batch under the agent's controls until each run ends.

**Safety.** ``safety="semantic"`` wraps the policy in the Simplex supervisor
(``pldpo.safety.SimplexSwitch``, baseline = conservative expert with the takeover
limits; the CARLA agent drives through the same switch), ``"ttc"`` in the TTC monitor (emergency brake); interventions are counted per route.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from tqdm import tqdm

from data_gen.sim.route_drive import WEATHER_PRESETS, RouteDrive
from data_gen.sim.scene_batch import COMMANDS
from data_gen.sim.simulator import DT
from data_gen.sim.towns import TOWNS
from pldpo.evaluation.agents import ExpertAgent, call_generator
from pldpo.evaluation.leaderboard import Infraction, RouteResult, score_route
from pldpo.safety import SimplexSwitch, SupervisorConfig, TTCMonitor
from pldpo_core.config import load_config

__all__ = ["RouteConfig", "EvalSuite", "Lane", "load_suite", "cut_routes", "run_suite", "run_lanes"]


# ---------------------------------------------------------------- configuration
@dataclass
class RouteConfig:
    """One route of a suite."""

    # route name, unique within the suite
    name: str = "route"
    # town family (data_gen.sim.towns.TOWNS)
    town: str = "town01"
    # route index within the town (fixes the road layout)
    index: int = 0
    # weather preset: clear | rain | fog | night
    weather: str = "clear"
    # route length [m]
    length_m: float = 300.0
    # seed of traffic, pedestrians and light phases (repetition r uses seed + 1000 r)
    seed: int = 0
    # same-lane vehicles ahead per 100 m (null = the town's traffic density)
    vehicles_per_100m: float | None = None
    # oncoming vehicles per 100 m (null = the town's traffic density)
    oncoming_per_100m: float | None = None
    # crossing pedestrians per 100 m (null = the town's pedestrian density)
    pedestrians_per_100m: float | None = None
    # parked cars on the right shoulder per 100 m
    parked_per_100m: float = 1.0
    # traffic lights: cycle (seeded phase) | red (always red, for tests)
    lights: str = "cycle"

    def check(self) -> list[str]:
        problems = []
        if self.town not in TOWNS:
            problems.append(f"town {self.town!r} is not a town family (known: {', '.join(TOWNS)})")
        if self.weather not in WEATHER_PRESETS:
            problems.append(f"weather must be one of {list(WEATHER_PRESETS)}, got {self.weather!r}")
        if not 20.0 <= self.length_m <= 2000.0:
            problems.append(f"length_m must be in [20, 2000], got {self.length_m}")
        if self.index < 0:
            problems.append(f"index must be >= 0, got {self.index}")
        for name in ("vehicles_per_100m", "oncoming_per_100m", "pedestrians_per_100m", "parked_per_100m"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= 20.0:
                problems.append(f"{name} must be in [0, 20], got {v}")
        if self.lights not in ("cycle", "red"):
            problems.append(f"lights must be cycle or red, got {self.lights!r}")
        return problems


@dataclass
class EvalSuite:
    """A closed-loop route suite and its run settings (``configs/eval/*.yaml``)."""

    # suite name
    name: str = "suite"
    # the routes
    routes: list[RouteConfig] = field(default_factory=list)
    # repetitions with distinct seeds
    repetitions: int = 3
    # physics step [s] (20 Hz)
    dt: float = DT
    # the policy is queried every this many seconds (0.5 s = the waypoint spacing)
    policy_period_s: float = 0.5
    # a run is blocked after this long below 0.1 m/s [s] (longer than a red phase)
    blocked_time_s: float = 30.0
    # a run deviates when |lateral offset from the route| exceeds this [m]
    deviation_m: float = 10.0
    # time budget of a route: length / this speed + 30 s [m/s]
    timeout_min_speed: float = 1.0
    # bootstrap resamples for the 95 % CI
    bootstrap_resamples: int = 1000
    # seed of the bootstrap
    bootstrap_seed: int = 0

    def check(self) -> list[str]:
        problems = []
        if not self.routes:
            problems.append("routes must list at least one route")
        names = [r.name for r in self.routes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            problems.append(f"routes has duplicate names {dup}")
        if self.repetitions < 1:
            problems.append(f"repetitions must be >= 1, got {self.repetitions}")
        if not 0.0 < self.dt <= 0.2:
            problems.append(f"dt must be in (0, 0.2], got {self.dt}")
        if self.policy_period_s < self.dt:
            problems.append(f"policy_period_s must be >= dt, got {self.policy_period_s}")
        for name in ("blocked_time_s", "deviation_m", "timeout_min_speed"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.bootstrap_resamples < 1000:
            problems.append(f"bootstrap_resamples must be >= 1000, got {self.bootstrap_resamples}")
        return problems

    @property
    def policy_period_steps(self) -> int:
        return max(1, int(round(self.policy_period_s / self.dt)))


def load_suite(path: str | None = None, overrides: Sequence[str] = ()) -> EvalSuite:
    """Load and validate a suite YAML (every problem reported at once)."""
    return load_config(EvalSuite, path, overrides)


def cut_routes(suite: EvalSuite, length_m: float | None) -> EvalSuite:
    """``suite`` with every route cut to at most ``length_m`` metres (None: unchanged); the routes are copies."""
    if length_m is None:
        return suite
    if not 20.0 <= length_m <= 2000.0:
        raise ValueError(f"route length must be in [20, 2000] m, got {length_m}")
    return replace(suite, routes=[replace(r, length_m=min(r.length_m, length_m)) for r in suite.routes])


# ---------------------------------------------------------------- runner
@dataclass
class Lane:
    """One configuration of a joint closed-loop run (:func:`run_lanes`): an agent under a safety layer."""

    # the agent (its own object: a lane's agent keeps per-run state)
    agent: object
    # none | semantic (Simplex, baseline = conservative expert) | ttc (emergency brake)
    safety: str = "none"
    # the Simplex supervisor's settings (safety=semantic; None = the defaults)
    supervisor_config: SupervisorConfig | None = None


def run_suite(
    suite: EvalSuite,
    agent,
    *,
    repetitions: int | None = None,
    safety: str = "none",
    supervisor_config: SupervisorConfig | None = None,
    routes: Sequence[str] | None = None,
    batch_size: int | None = None,
    progress: bool = False,
    log: list | None = None,
    drives: list | None = None,
) -> list[RouteResult]:
    """Drive ``agent`` over every route × repetition; one :class:`RouteResult` per run.

    ``safety``: none | semantic (Simplex, baseline = conservative expert) | ttc (emergency
    brake). ``batch_size`` runs are stepped together (default: all). ``log`` (a list)
    receives one dict per run with its interventions (step, reason, duration); ``drives`` (a
    list) receives each batch's :class:`RouteDrive` with its record (``pldpo.evaluation.route_plot``).
    """
    return run_lanes(suite, [Lane(agent, safety, supervisor_config)], repetitions=repetitions, routes=routes,
                     batch_size=batch_size, progress=progress, logs=None if log is None else [log],
                     drives=None if drives is None else [drives])[0]


def _check_lanes(lanes: Sequence[Lane]) -> None:
    for lane in lanes:
        if lane.safety not in ("none", "semantic", "ttc"):
            raise ValueError(f"safety must be none, semantic or ttc, got {lane.safety!r}")
    if len({id(lane.agent) for lane in lanes}) != len(lanes):
        raise ValueError("each lane needs its own agent object (an agent keeps per-run state)")


def _runs(suite: EvalSuite, repetitions: int | None, routes: Sequence[str] | None) -> list[tuple]:
    """(route, seed) of every run: the chosen routes (all when None) × repetitions, seed = route seed + 1000·rep."""
    reps = suite.repetitions if repetitions is None else repetitions
    if reps < 1:
        raise ValueError(f"repetitions must be >= 1, got {reps}")
    chosen = suite.routes
    if routes is not None:
        known = {r.name: r for r in suite.routes}
        missing = [n for n in routes if n not in known]
        if missing:
            raise ValueError(f"unknown route(s) {missing} in suite {suite.name}")
        chosen = [known[n] for n in routes]
    return [(cfg, cfg.seed + 1000 * rep) for rep in range(reps) for cfg in chosen]


def run_lanes(
    suite: EvalSuite,
    lanes: Sequence[Lane],
    *,
    repetitions: int | None = None,
    routes: Sequence[str] | None = None,
    batch_size: int | None = None,
    progress: bool = False,
    logs: list[list] | None = None,
    drives: list[list] | None = None,
) -> list[list[RouteResult]]:
    """Drive several configurations over the same route × repetition runs, stepped in lockstep.

    Every lane drives its own copy of the same runs (same routes and seeds, so the runs pair up); at each
    policy query the prompts of all lanes whose text agents share one generator object go to it in one
    call (``PolicyAgent.pending`` / ``feed``), so configurations that drive the same weights (e.g. the
    five ``base*`` ones) decode in one batch. Each lane's results equal those of :func:`run_suite` on it
    alone, up to the float rounding of a larger decode batch. ``logs`` / ``drives``: one list per lane,
    as ``run_suite``'s ``log`` / ``drives``. Returns one result list per lane.
    """
    _check_lanes(lanes)
    runs = _runs(suite, repetitions, routes)
    size = batch_size or len(runs)
    results: list[list[RouteResult]] = [[] for _ in lanes]
    bar = None
    if progress:
        names = ", ".join(getattr(lane.agent, "name", "agent") for lane in lanes)
        bar = tqdm(total=len(runs) * len(lanes), desc=f"{names} routes", unit="route")
    for start in range(0, len(runs), size):
        batch = runs[start:start + size]
        drivers = [_LaneDrive(make_drive(suite, batch, record=drives is not None), lane, bar) for lane in lanes]
        while True:
            running = [d for d in drivers if d.running]
            if not running:
                break
            _feed_queries(running)
            for d in running:
                d.step()
        for i, d in enumerate(drivers):
            results[i] += d.finish(None if logs is None else logs[i])
            if drives is not None:
                drives[i].append(d.world)
    if bar is not None:
        bar.close()
    return results


def make_drive(suite: EvalSuite, runs, record: bool = False) -> RouteDrive:
    """The world of ``runs`` [(RouteConfig, seed)] under the suite's settings."""
    drive = RouteDrive(runs, dt=suite.dt, blocked_time_s=suite.blocked_time_s, deviation_m=suite.deviation_m,
                       timeout_min_speed=suite.timeout_min_speed, record=record)
    drive.policy_period_steps = suite.policy_period_steps
    return drive


def results_of(world: RouteDrive, interventions, unparseable) -> list[RouteResult]:
    """Leaderboard scores of every run of a finished drive."""
    out = []
    for b, (cfg, seed) in enumerate(world.runs):
        share = float(world.off_route[b] / world.driven[b]) if world.driven[b] > 1e-6 else 0.0
        infractions = [Infraction(e.kind, e.step, e.detail) for e in world.infractions(b)]
        out.append(score_route(cfg.name, seed, float(world.progress[b]), float(world.length[b]), infractions,
                               off_route_share=min(share, 1.0), termination=world.termination[b],
                               steps=int(world.steps[b]), interventions=int(interventions[b]),
                               unparseable_actions=int(unparseable[b])))
    return out


def _feed_queries(drivers: list[_LaneDrive]) -> None:
    """One generator call per shared generator for every lane whose agent queries at this step."""
    groups: dict[int, list[tuple[_LaneDrive, list[str], list]]] = {}
    for d in drivers:
        pending = getattr(d.agent, "pending", None)
        asked = pending(d.world) if pending is not None else None
        if asked is not None:
            groups.setdefault(id(d.agent.generator), []).append((d, *asked))
    for group in groups.values():
        texts = call_generator(group[0][0].agent.generator, [p for _, ps, _ in group for p in ps],
                               [s for _, _, ss in group for s in ss])
        at = 0
        for d, ps, _ in group:
            d.agent.feed(d.world, list(texts[at:at + len(ps)]))
            at += len(ps)


class _LaneDrive:
    """One lane's drive of one batch of runs, stepped from outside (:func:`run_lanes`)."""

    def __init__(self, world: RouteDrive, lane: Lane, bar):
        self.world, self.agent, self.safety, self.bar = world, lane.agent, lane.safety, bar
        self.agent.reset(world)
        B = world.B
        self.sups = [SimplexSwitch(lane.supervisor_config) for _ in range(B)] if lane.safety == "semantic" else None
        self.ttcs = [TTCMonitor() for _ in range(B)] if lane.safety == "ttc" else None
        self.baseline = ExpertAgent(conservative=True) if lane.safety == "semantic" else None
        if self.sups is not None and not hasattr(self.agent, "waypoints"):
            raise ValueError(f"safety=semantic needs an agent that predicts waypoints, not {type(self.agent).__name__}")
        if self.baseline is not None:
            self.baseline.reset(world)
        self.finished = np.zeros(B, dtype=bool)
        self.steps_left = int(np.ceil(world.timeout.max() / world.dt)) + 1

    @property
    def running(self) -> bool:
        return self.steps_left > 0 and not self.world.done

    def step(self) -> None:
        world, agent = self.world, self.agent
        controls = agent.controls(world)
        if self.sups is not None:
            waypoints = agent.waypoints
            command, in_j, dist = world.route_info()
            base_ctrl = self.baseline.controls(world)  # the baseline follows the drive all along, ready to take over
            for b in np.nonzero(world.active)[0]:
                ahead = float(dist[b]) if np.isfinite(dist[b]) else None
                out = self.sups[b].select(controls[b], waypoints[b], COMMANDS[int(command[b])], bool(in_j[b]),
                                          float(world.ev[b]), baseline=base_ctrl[b].tolist, junction_ahead_m=ahead)
                if out.new_intervention is not None:
                    world.mark(int(b), "takeover", out.reason)
                controls[b] = out[:3]
        elif self.ttcs is not None:
            for b in np.nonzero(world.active)[0]:
                before = len(self.ttcs[b].interventions)
                if self.ttcs[b].step(float(world.ev[b]), world.actors_ego_frame(int(b))).takeover:
                    controls[b, 1], controls[b, 2] = 0.0, 1.0
                if len(self.ttcs[b].interventions) > before:
                    world.mark(int(b), "takeover", "ttc")
        world.step(controls)
        if hasattr(agent, "after_step"):
            agent.after_step(world)
        if self.baseline is not None:
            self.baseline.after_step(world)
        if self.bar is not None:
            newly = ~world.active & ~self.finished
            self.bar.update(int(newly.sum()))
        self.finished = ~world.active
        self.steps_left -= 1

    def finish(self, log: list | None) -> list[RouteResult]:
        world = self.world
        for b in np.nonzero(world.active)[0]:
            world.end(int(b), "timeout")
        monitors = self.sups or self.ttcs
        B = world.B
        interventions = [len(m.interventions) for m in monitors] if monitors else [0] * B
        unparseable = getattr(self.agent, "unparseable", np.zeros(B, dtype=np.int64))
        if log is not None:
            for b in range(B):
                log.append({"route": world.runs[b][0].name, "seed": world.runs[b][1],
                            "interventions": [iv.to_dict() for iv in monitors[b].interventions] if monitors else []})
        return results_of(world, interventions, unparseable)
