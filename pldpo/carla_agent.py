"""CARLA Leaderboard agent: narrated scene -> language policy -> waypoints -> PID -> Simplex supervisor.

Each control step (``run_step(input_data, timestamp)``):

1. the world snapshot around the ego becomes a DESIGN §6 scene
   (``data_gen.carla_bridge.extract_scene``), with the route command looked up ahead on the
   global plan (:class:`RouteCommands`): a manoeuvre within ``command_lookahead_m`` (30 m)
   is the narrated command, one within ``supervisor_command_lookahead_m`` (10 m) the
   command φ1 checks (LMDrive likewise has a far instruction command and a near command);
2. the scene is rendered in the chosen text condition (template | flat | csn, optional
   seeded perception noise) and packed as an LMDrive-style input (:class:`PolicyPrompt`):
   for ``template`` the rendered ``.instruction`` fills LMDrive's instruction slot
   (``text_input``) and ``.notice`` its notice slot (``notice_text``); for ``flat`` and
   ``csn`` the whole ``.text`` is the instruction and the notice slot stays empty;
3. the policy maps the prompt to an action (text in the dataset's action format, or numbers):
   a ``text`` policy is called as ``policy(prompt.text) -> str``; an ``lmdrive`` policy as
   ``policy(prompt) -> str | waypoints`` (it reads ``prompt.lmdrive_inputs()`` and the raw
   sensor ``prompt.input_data``, e.g. an LMDrive checkpoint behind a small adapter);
4. waypoints -> (steer, throttle, brake) with LMDrive's PID (:class:`WaypointPID`);
   (an action that does not parse brakes fully until the next query and is logged);
5. the :class:`~pldpo.safety.SimplexSwitch` checks φ1 (direction) / φ2 (stuck); on a
   violation CARLA's ``BasicAgent`` (``agents.navigation.basic_agent``, conservative: 40 %
   lower speed, 5 m gap) drives for at least 20 steps under the takeover limits; otherwise
   the optional passive clamp applies; the optional :class:`~pldpo.safety.TTCMonitor` brakes
   below 2 s TTC; every intervention is a line in a JSONL log.

Leaderboard usage (``leaderboard_evaluator.py --agent pldpo/carla_agent.py --agent-config
agent.yaml``): the leaderboard reads ``get_entry_point()`` = ``"PLDPOLeaderboardAgent"``, a
class created on first access from the leaderboard's own ``AutonomousAgent`` (imported
lazily, so this module imports without the leaderboard). Tests and scripts use
:class:`PLDPOAgent` (the same logic on a minimal stand-in base) with ``attach(world, vehicle)``.
See docs/carla.md.

Steering sign: CARLA steer > 0 turns right; our ego frame has y left, so a waypoint at
y < 0 yields steer > 0, and a ``controls`` action's steering (left positive) is negated.
"""

from __future__ import annotations

import importlib
import json
import math
import os
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from data_gen.carla_bridge.carla_client import ROUTE_MIN_DISTANCE, advance_route, hero_world
from data_gen.carla_bridge.frames import ego_to_lmdrive_local, world_to_ego
from data_gen.carla_bridge.scene_extract import ExtractConfig, command_from_road_option, extract_scene
from data_gen.carla_bridge.snapshot import route_command
from data_gen.narration import CONDITIONS, NoiseConfig, render
from data_gen.schema.actions import parse_action
from pldpo.safety import SimplexSwitch, SupervisorConfig, TTCConfig, TTCMonitor
from pldpo.serve.settings import ServeSettings
from pldpo_core.config import load_config, save_config, validate

__all__ = [
    "BaselineConfig",
    "BaselineUnavailable",
    "CarlaAgentConfig",
    "PIDConfig",
    "PLDPOAgent",
    "PlanFollower",
    "PolicyPrompt",
    "RouteCommands",
    "WaypointPID",
    "build_prompt",
    "get_entry_point",
    "make_basic_agent",
    "pldpo_text_generator",
    "pldpo_text_policy",
    "prompt_for",
    "resolve_factory",
]

# LMDrive's controller settings (leaderboard/team_code/lmdriver_config.py)
TURN_KP, TURN_KI, TURN_KD = 1.25, 0.75, 0.3  # [-] steering PID on angle/90°
SPEED_KP, SPEED_KI, SPEED_KD = 5.0, 0.5, 1.0  # [-] throttle PID on speed error [m/s]
PID_WINDOW = 40  # [steps] integral/derivative window
BRAKE_SPEED = 0.4  # [m/s] desired speed below this -> brake
BRAKE_RATIO = 1.1  # [-] speed / desired above this -> brake
CLIP_DELTA = 0.25  # [m/s] speed error clip
MAX_THROTTLE = 0.75  # [-]
STEER_SCALE = 0.8  # [-] LMDrive multiplies the PID steer by 0.8
BASELINE_SPEED_FACTOR = 0.6  # [-] baseline drives 40 % below the speed limit (DESIGN §9)
BASELINE_GAP = 5.0  # [m] baseline vehicle-detection base distance (DESIGN §9)
COMMAND_LOOKAHEAD = 30.0  # [m] a manoeuvre this far ahead on the route is the narrated command
NEAR_COMMAND_LOOKAHEAD = 10.0  # [m] ... and this far ahead the command the direction check φ1 reads
DEFAULT_POLICY = "pldpo.carla_agent:pldpo_text_policy"  # the policy factory of a pldpo checkpoint
TARGET_MIN_DISTANCE = 5.0  # [m] LMDrive's agent: RoutePlanner(min_distance=5, max_distance=50)


# --------------------------------------------------------------------------- #
# configuration
# --------------------------------------------------------------------------- #
@dataclass
class PIDConfig:
    """Waypoint follower gains (defaults: LMDrive's agent)."""

    # steering PID gains on the aim angle / 90°
    turn_kp: float = TURN_KP
    turn_ki: float = TURN_KI
    turn_kd: float = TURN_KD
    # throttle PID gains on the clipped speed error [m/s]
    speed_kp: float = SPEED_KP
    speed_ki: float = SPEED_KI
    speed_kd: float = SPEED_KD
    # integral / derivative window [steps]
    window: int = PID_WINDOW
    # brake when the desired speed is below this [m/s]
    brake_speed: float = BRAKE_SPEED
    # brake when speed / desired speed exceeds this [-]
    brake_ratio: float = BRAKE_RATIO
    # clip of the speed error fed to the throttle PID [m/s]
    clip_delta: float = CLIP_DELTA
    # throttle ceiling [-]
    max_throttle: float = MAX_THROTTLE
    # factor on the PID steering (LMDrive: 0.8) [-]
    steer_scale: float = STEER_SCALE

    def check(self) -> list[str]:
        problems = []
        if self.window < 1:
            problems.append(f"window must be >= 1, got {self.window}")
        for name in ("brake_ratio", "clip_delta", "max_throttle", "steer_scale"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        return problems


@dataclass
class BaselineConfig:
    """The baseline controller (CARLA BasicAgent) during a takeover."""

    # target speed = this factor x the current speed limit (0.6 = 40 % lower) [-]
    speed_factor: float = BASELINE_SPEED_FACTOR
    # vehicle-detection base distance of BasicAgent (the conservative gap) [m]
    min_gap_m: float = BASELINE_GAP
    # whether the baseline obeys traffic lights and stop signs
    obey_traffic_rules: bool = True

    def check(self) -> list[str]:
        problems = []
        if not 0 < self.speed_factor <= 1:
            problems.append(f"speed_factor must be in (0, 1], got {self.speed_factor}")
        if self.min_gap_m <= 0:
            problems.append(f"min_gap_m must be > 0, got {self.min_gap_m}")
        return problems


@dataclass
class CarlaAgentConfig:
    """Settings of :class:`PLDPOAgent` (the YAML passed as the leaderboard's ``--agent-config``)."""

    # text condition the policy sees: template | flat | csn
    condition: str = "csn"
    # perception noise on the narrated scene (all zero = off)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    # policy factory "package.module:function"; called with this config, returns the policy callable
    policy: str = DEFAULT_POLICY
    # how the policy is called: text (policy(prompt.text) -> str) | lmdrive (policy(PolicyPrompt))
    policy_input: str = "text"
    # model directory for pldpo_text_policy (base model or merged checkpoint)
    model_path: str = ""
    # LoRA adapter directory for pldpo_text_policy (empty: the base model alone)
    adapter_dir: str = ""
    # generation budget of pldpo_text_policy [tokens]
    max_new_tokens: int = 96
    # action format the policy emits: waypoints | controls
    action_format: str = "waypoints"
    # query the policy every N control steps and hold its plan in between (LMDrive: 2)
    policy_every: int = 1
    # full brake during the first N steps while sensors settle (LMDrive: 20)
    warmup_steps: int = 0
    # a route manoeuvre within this distance is the command of the scene / narration [m]
    command_lookahead_m: float = COMMAND_LOOKAHEAD
    # a route manoeuvre within this distance is the command the direction check φ1 reads [m]
    # (LMDrive's near command vs. its far instruction command)
    supervisor_command_lookahead_m: float = NEAR_COMMAND_LOOKAHEAD
    # route points closer than this are passed [m]
    route_min_distance_m: float = ROUTE_MIN_DISTANCE
    # the target point handed to the policy is the next plan point at least this far away [m]
    target_min_distance_m: float = TARGET_MIN_DISTANCE
    # run the Simplex supervisor (baseline = CARLA BasicAgent)
    use_supervisor: bool = True
    # supervisor settings (paper defaults; passive_clamp lives here)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    # run the reactive TTC monitor (emergency brake below threshold_s)
    use_ttc_monitor: bool = False
    # TTC monitor settings
    ttc: TTCConfig = field(default_factory=TTCConfig)
    # baseline controller settings
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    # waypoint follower
    pid: PIDConfig = field(default_factory=PIDConfig)
    # scene extraction ranges
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    # JSONL log of interventions (relative paths resolve against PLDPO_CARLA_LOG_DIR or the cwd)
    log_path: str = "carla_interventions.jsonl"
    # pldpo serve: micro-batching, sessions, latency log (unused by the in-process agent)
    serve: ServeSettings = field(default_factory=ServeSettings)

    def check(self) -> list[str]:
        problems = []
        if self.condition not in CONDITIONS:
            problems.append(f"condition must be one of {list(CONDITIONS)}, got {self.condition!r}")
        if self.policy_input not in ("text", "lmdrive"):
            problems.append(f"policy_input must be text or lmdrive, got {self.policy_input!r}")
        if self.action_format not in ("waypoints", "controls"):
            problems.append(f"action_format must be waypoints or controls, got {self.action_format!r}")
        if self.policy and ":" not in self.policy:
            problems.append(f"policy must look like package.module:function, got {self.policy!r}")
        for name in ("policy_every", "max_new_tokens"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            problems.append(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        for name in ("command_lookahead_m", "supervisor_command_lookahead_m", "route_min_distance_m",
                     "target_min_distance_m"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        return problems


# --------------------------------------------------------------------------- #
# prompt, route, controller
# --------------------------------------------------------------------------- #
class PolicyPrompt(NamedTuple):
    """What the policy sees at one step (LMDrive's two text slots plus the full prompt)."""

    instruction: str  # LMDrive ``text_input``
    notice: str  # LMDrive ``notice_text`` ("" when none)
    text: str  # the full prompt of a text policy (= narration .text)
    condition: str
    scene: dict
    input_data: Any  # the leaderboard's sensor dict, untouched
    target_point: tuple[float, float] | None  # next plan point >= 5 m away, ego frame (x fwd, y left) [m]
    step: int

    def lmdrive_inputs(self) -> dict:
        """The text fields of LMDrive's model input (``text_input``, ``notice_text``, ``target_point``).

        ``target_point`` is in LMDrive's local frame (x right, y backward) as its agent feeds it.
        """
        out = {"text_input": [self.instruction], "notice_text": [self.notice]}
        if self.target_point is not None:
            out["target_point"] = [list(ego_to_lmdrive_local(*self.target_point))]
        return out


def build_prompt(narration, scene: dict, input_data: Any = None, step: int = 0,
                 target_point: tuple[float, float] | None = None) -> PolicyPrompt:
    """Map a narration to LMDrive's slots: template -> (instruction, notice); flat/csn -> (text, "")."""
    if narration.condition == "template":
        instruction, notice = narration.instruction, narration.notice
    else:
        instruction, notice = narration.text, ""
    return PolicyPrompt(instruction, notice, narration.text, narration.condition, scene, input_data,
                        target_point, step)


class RouteCommands:
    """Route command lookup on the global plan (world points with CARLA RoadOptions).

    Points before the nearest of the next ``carla_client.ROUTE_SEARCH_WINDOW`` points, and points closer
    than ``min_distance`` to the ego, are passed (dropped from the front, like LMDrive's
    RoutePlanner; searching a window, not the whole plan, keeps a route that loops back
    near itself from skipping ahead). The command is the first manoeuvre (anything but lane follow)
    among the remaining points within ``lookahead`` metres of route length, else ``follow``:
    a dense leaderboard plan labels only the points *inside* a junction LEFT/RIGHT, and the
    direction check must know the turn before the junction.
    """

    def __init__(self, points: Sequence[tuple[float, float, str]], min_distance: float = ROUTE_MIN_DISTANCE,
                 lookahead: float = COMMAND_LOOKAHEAD):
        self.points = deque((float(x), float(y), command_from_road_option(c)) for x, y, c in points)
        self.min_distance = min_distance
        self.lookahead = lookahead

    @classmethod
    def from_global_plan(cls, plan_world_coord, **kwargs) -> RouteCommands:
        """From the leaderboard's ``[(carla.Transform, RoadOption), ...]``."""
        pts = []
        for tf, option in plan_world_coord:
            loc = getattr(tf, "location", tf)
            pts.append((loc.x, loc.y, option))
        return cls(pts, **kwargs)

    def step(self, x: float, y: float, lookahead: float | None = None) -> tuple[str, tuple[float, float] | None]:
        """(command, next route point in world coordinates or None) at ego position (x, y).

        Advances past the points the ego has reached; ``lookahead`` overrides the default
        distance for the command (:meth:`command_within` gives other distances without
        advancing again).
        """
        pts = self.points
        advance_route(pts, x, y, self.min_distance)  # the one rule, shared with the served client
        if not pts:
            return "follow", None
        return self.command_within(x, y, self.lookahead if lookahead is None else lookahead), (pts[0][0], pts[0][1])

    def command_within(self, x: float, y: float, lookahead: float) -> str:
        """First manoeuvre among the remaining points within ``lookahead`` m of route length, else follow."""
        return route_command(self.points, x, y, lookahead)


class _PID:
    def __init__(self, kp: float, ki: float, kd: float, window: int):
        self.kp, self.ki, self.kd = kp, ki, kd
        self.errors: deque[float] = deque([0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self.errors.append(error)
        integral = sum(self.errors) / len(self.errors)
        derivative = self.errors[-1] - self.errors[-2] if len(self.errors) >= 2 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


class WaypointPID:
    """LMDrive's waypoint follower in our ego frame (x forward, y left).

        aim      = (w1 + w2) / 2
        angle    = atan2(−aim_y, aim_x) / 90°       (right positive, CARLA's steer sign)
        steer    = clip(PID_turn(angle), −1, 1) · steer_scale
        v*       = target speed of the action, else 2·|w2 − w1| (0.5 s spacing)
        brake    = v* < brake_speed  or  v / v* > brake_ratio
        throttle = clip(PID_speed(clip(v* − v, 0, clip_delta)), 0, max_throttle), 0 when braking
    """

    def __init__(self, config: PIDConfig | None = None):
        self.config = c = config or PIDConfig()
        self.turn = _PID(c.turn_kp, c.turn_ki, c.turn_kd, c.window)
        self.speed = _PID(c.speed_kp, c.speed_ki, c.speed_kd, c.window)

    def step(self, waypoints: Sequence[tuple[float, float]], speed: float,
             target_speed: float | None = None) -> tuple[float, float, float]:
        c = self.config
        (x1, y1), (x2, y2) = waypoints[0], waypoints[1]
        desired = target_speed if target_speed is not None else 2.0 * math.hypot(x2 - x1, y2 - y1)
        brake = desired < c.brake_speed or (desired > 0 and speed / desired > c.brake_ratio)
        ax, ay = (x1 + x2) / 2.0, (y1 + y2) / 2.0
        angle = math.degrees(math.atan2(-ay, ax)) / 90.0 if speed >= 0.01 else 0.0
        steer = max(-1.0, min(1.0, self.turn.step(angle))) * c.steer_scale
        delta = max(0.0, min(c.clip_delta, desired - speed))
        throttle = max(0.0, min(c.max_throttle, self.speed.step(delta)))
        if brake:
            throttle = 0.0
        return steer, throttle, 1.0 if brake else 0.0


def action_to_plan(action, fmt: str) -> tuple[list[tuple[float, float]] | None, float | None, tuple | None]:
    """(waypoints, target speed, controls) of a policy output.

    ``waypoints`` text / numbers ``[x1, y1, …, x5, y5(, v)]`` or ``[(x, y), …]`` (ego frame);
    ``controls`` text / numbers ``[steering (left +), throttle, brake]``.
    """
    if isinstance(action, str):
        nums = [float(v) for v in parse_action(action, fmt)]
    else:
        flat: list[float] = []
        for v in action:
            if isinstance(v, (list, tuple)) or hasattr(v, "__len__"):
                flat.extend(float(u) for u in v)
            else:
                flat.append(float(v))
        nums = flat
    if not all(math.isfinite(v) for v in nums):
        raise ValueError(f"policy action has non-finite numbers: {nums}")
    if fmt == "controls":
        if len(nums) != 3:
            raise ValueError(f"a controls action has 3 numbers, got {len(nums)}")
        return None, None, (nums[0], nums[1], nums[2])
    speed = nums[-1] if len(nums) % 2 == 1 else None
    pts = nums[:-1] if speed is not None else nums
    if len(pts) < 4:
        raise ValueError(f"a waypoints action needs at least 2 points, got {len(pts) // 2}")
    return [(pts[i], pts[i + 1]) for i in range(0, len(pts), 2)], speed, None


def prompt_for(scene: dict, cfg: CarlaAgentConfig, step: int, input_data: Any = None,
               target_point: tuple[float, float] | None = None) -> PolicyPrompt:
    """The scene rendered in ``cfg.condition`` (noise seeded with the step when on) as the policy's prompt."""
    noise = None if cfg.noise.is_identity else cfg.noise
    narration = render(scene, cfg.condition, noise=noise, seed=step if noise else None)
    return build_prompt(narration, scene, input_data, step, target_point)


class StepControl(NamedTuple):
    """One step's commands and where they came from (``reasons``: new interventions to log)."""

    steer: float
    throttle: float
    brake: float
    source: str  # policy | baseline | ttc
    reasons: list  # [(monitor, reason, value), ...]
    takeover: bool  # the supervisor's baseline drives this step
    reason: str | None  # the takeover's reason


class PlanFollower:
    """The policy's plan -> one vehicle's commands: LMDrive's PID, the Simplex switch, the TTC monitor.

    Shared by :class:`PLDPOAgent` and ``pldpo serve`` (one object per served vehicle). ``accept``
    keeps the last valid plan when a policy output does not parse.
    """

    def __init__(self, cfg: CarlaAgentConfig):
        self.config = cfg
        self.switch = SimplexSwitch(cfg.supervisor) if cfg.use_supervisor else None
        self.supervisor = self.switch.supervisor if self.switch is not None else None
        self.ttc_monitor = TTCMonitor(cfg.ttc) if cfg.use_ttc_monitor else None
        self.pid = WaypointPID(cfg.pid)
        self.plan: tuple | None = None
        self.unparseable = 0  # policy outputs that did not parse

    def accept(self, output) -> str | None:
        """Take a policy output as the plan; the error text when it does not parse (the last plan stays)."""
        try:
            self.plan = action_to_plan(output, self.config.action_format)
        except ValueError as exc:
            self.unparseable += 1
            return str(exc)
        return None

    def control(self, scene: dict, near_command: str, baseline: Callable[[], Sequence[float]]) -> StepControl:
        """The commands of this step for the held plan (``baseline()`` is asked only on a takeover)."""
        waypoints, target_speed, controls = self.plan
        speed = scene["ego"]["speed"]
        if controls is not None:
            steer, throttle, brake = -controls[0], controls[1], controls[2]
            # φ1 reads waypoints: a controls policy is checked on a 5 m probe along its steering
            probe = [(5.0 * math.cos(math.radians(30 * steer)), -5.0 * math.sin(math.radians(30 * steer)))]
        else:
            steer, throttle, brake = self.pid.step(waypoints, speed, target_speed)
            probe = waypoints
        source, reasons, reason = "policy", [], None
        if self.switch is not None:
            out = self.switch.select((steer, throttle, brake), probe, near_command, scene["road"]["in_junction"],
                                     speed, baseline=baseline, junction_ahead_m=scene["road"]["junction_ahead_m"])
            steer, throttle, brake, source, reason = out.steer, out.throttle, out.brake, out.source, out.reason
            if out.new_intervention is not None:  # a new takeover episode
                reasons.append(("supervisor", out.reason, out.new_intervention.value))
        takeover = source == "baseline"
        if self.ttc_monitor is not None:
            d = self.ttc_monitor.step(speed, scene["actors"])
            if d.takeover:
                throttle, brake, source = 0.0, 1.0, "ttc"
                if d.triggered:
                    reasons.append(("ttc", "ttc", self.ttc_monitor.last_ttc))
        return StepControl(max(-1.0, min(1.0, float(steer))), max(0.0, min(1.0, float(throttle))),
                           max(0.0, min(1.0, float(brake))), source, reasons, takeover, reason)


# --------------------------------------------------------------------------- #
# baseline controller (CARLA BasicAgent)
# --------------------------------------------------------------------------- #
class BaselineUnavailable(ImportError):
    """CARLA's PythonAPI ``agents`` package cannot be imported."""


def make_basic_agent(vehicle, route_world_coord, carla_map, config: BaselineConfig, speed_limit_kmh: float):
    """CARLA's ``BasicAgent`` on the route with the conservative takeover settings.

    Works with 0.9.10–0.9.12 (``BasicAgent(vehicle, target_speed)``, ``set_destination``)
    and 0.9.13+ (``opt_dict``, ``set_global_plan``).
    """
    try:
        from agents.navigation.basic_agent import BasicAgent
    except ImportError as exc:
        raise BaselineUnavailable(
            "the supervisor's baseline controller needs CARLA's PythonAPI 'agents' package: add "
            "<CARLA_ROOT>/PythonAPI/carla to PYTHONPATH (it ships with the CARLA server, not with "
            "pip's carla client), or set use_supervisor: false"
        ) from exc
    target = max(5.0, config.speed_factor * speed_limit_kmh)
    opts = {"base_vehicle_threshold": config.min_gap_m,
            "ignore_traffic_lights": not config.obey_traffic_rules,
            "ignore_stop_signs": not config.obey_traffic_rules}
    try:
        agent = BasicAgent(vehicle, target_speed=target, opt_dict=opts)
    except TypeError:  # 0.9.10-0.9.12
        agent = BasicAgent(vehicle, target_speed=target)
    if route_world_coord:
        if hasattr(agent, "set_global_plan"):
            plan = []
            for tf, option in route_world_coord:
                loc = getattr(tf, "location", tf)
                plan.append((carla_map.get_waypoint(loc), option))
            try:
                agent.set_global_plan(plan, stop_waypoint_creation=True, clean_queue=True)
            except TypeError:
                agent.set_global_plan(plan)
        else:
            last = getattr(route_world_coord[-1][0], "location", route_world_coord[-1][0])
            agent.set_destination((last.x, last.y, last.z))
    return agent


# --------------------------------------------------------------------------- #
# the agent
# --------------------------------------------------------------------------- #
class _MinimalTrack:
    SENSORS = "SENSORS"
    MAP = "MAP"


class MinimalAutonomousAgent:
    """The parts of the leaderboard's ``AutonomousAgent`` this agent relies on (no leaderboard import)."""

    def __init__(self, path_to_conf_file: str = ""):
        self.track = _MinimalTrack.SENSORS
        self._global_plan = None
        self._global_plan_world_coord = None
        self.wallclock_t0 = None
        self.setup(path_to_conf_file)

    def setup(self, path_to_conf_file):  # pragma: no cover - overridden
        pass

    def sensors(self):  # pragma: no cover - overridden
        return []

    def run_step(self, input_data, timestamp):  # pragma: no cover - overridden
        raise NotImplementedError

    def destroy(self):  # pragma: no cover - overridden
        pass

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        self._global_plan = global_plan_gps
        self._global_plan_world_coord = global_plan_world_coord


def resolve_factory(spec: str) -> Callable:
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"policy factory {spec!r}: cannot import {module_name}: {exc}") from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"policy factory {spec!r}: {module_name} has no callable {attr!r}")
    return factory


class _AgentLogic:
    """The per-step pipeline; mixed into the leaderboard's AutonomousAgent or the minimal base."""

    # ---------------------------------------------------------------- lifecycle
    def setup(self, path_to_conf_file):
        """Leaderboard hook: load the YAML agent config (empty path: defaults)."""
        path = path_to_conf_file or None
        cfg = load_config(CarlaAgentConfig, path)
        self._configure(cfg, policy=None, baseline_factory=None)

    def _configure(self, cfg: CarlaAgentConfig, policy: Callable | None, baseline_factory: Callable | None):
        validate(cfg)
        self.config = cfg
        # the policy is built at setup (a model loads once; its sensor suite is known before the route)
        self._policy = policy if policy is not None else resolve_factory(cfg.policy)(cfg)
        self._baseline_factory = baseline_factory or make_basic_agent
        self._baseline = None
        self.follower = PlanFollower(cfg)
        self.switch, self.supervisor = self.follower.switch, self.follower.supervisor
        self.ttc_monitor, self.pid = self.follower.ttc_monitor, self.follower.pid
        self.step = -1
        self.world = self.vehicle = self.carla_map = None
        self.route: RouteCommands | None = None
        self._log_fh = None
        self.log_path = self._resolve_log_path(cfg.log_path)
        self.last: dict = {}

    @classmethod
    def from_config(cls, config: CarlaAgentConfig | None = None, *, policy: Callable | None = None,
                    baseline_factory: Callable | None = None):
        """Build without a YAML file (scripts, tests): ``policy`` overrides ``config.policy``."""
        agent = cls.__new__(cls)
        agent.track = _MinimalTrack.SENSORS
        agent._global_plan = agent._global_plan_world_coord = agent.wallclock_t0 = None
        agent._configure(config or CarlaAgentConfig(), policy=policy, baseline_factory=baseline_factory)
        return agent

    @staticmethod
    def _resolve_log_path(path: str) -> Path:
        p = Path(path)
        if not p.is_absolute():
            p = Path(os.environ.get("PLDPO_CARLA_LOG_DIR", ".")) / p
        return p

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        """Leaderboard hook; the full-resolution plan is kept too (the base class may downsample it)."""
        self._route_full = list(global_plan_world_coord)
        super().set_global_plan(global_plan_gps, global_plan_world_coord)

    def attach(self, world, vehicle, carla_map=None):
        """Bind the agent to a world and its ego vehicle (done from CarlaDataProvider when omitted)."""
        self.world, self.vehicle = world, vehicle
        self.carla_map = carla_map if carla_map is not None else world.get_map()
        plan = getattr(self, "_route_full", None) or self._global_plan_world_coord or []
        cfg = self.config
        self.route = RouteCommands.from_global_plan(plan, min_distance=cfg.route_min_distance_m,
                                                    lookahead=cfg.command_lookahead_m)
        # LMDrive's target point: the next point of the leaderboard's (downsampled) plan >= 5 m away
        self.target_route = RouteCommands.from_global_plan(self._global_plan_world_coord or plan,
                                                           min_distance=cfg.target_min_distance_m)
        if self.supervisor is not None and self._baseline is None:
            limit = vehicle.get_speed_limit() if hasattr(vehicle, "get_speed_limit") else 30.0
            self._baseline = self._baseline_factory(vehicle, plan, self.carla_map, cfg.baseline, limit or 30.0)

    def _attach_from_data_provider(self):
        try:
            world, hero, carla_map = hero_world()  # the client's lookup: CarlaDataProvider, role_name hero
        except ImportError as exc:
            raise RuntimeError(
                "run under the CARLA leaderboard (scenario_runner's CarlaDataProvider is not importable), "
                "or call agent.attach(world, vehicle) first"
            ) from exc
        self.attach(world, hero, carla_map)

    def sensors(self):
        """A policy may declare its sensor suite (``policy.sensors()``); else speed, GNSS and IMU."""
        declared = getattr(self._policy, "sensors", None)
        if callable(declared):
            return declared()
        return [
            {"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"},
            {"type": "sensor.other.gnss", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
             "sensor_tick": 0.01, "id": "gps"},
            {"type": "sensor.other.imu", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
             "sensor_tick": 0.05, "id": "imu"},
        ]

    def destroy(self):
        """Write the run summary and close the log."""
        if self._log_fh is not None or self.step >= 0:
            self._log({"event": "summary", "steps": self.step + 1, "unparseable_actions": self.follower.unparseable,
                       "supervisor": self.supervisor.summary() if self.supervisor else None,
                       "ttc": self.ttc_monitor.summary() if self.ttc_monitor else None})
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None

    # ---------------------------------------------------------------- logging
    def _log(self, record: dict) -> None:
        if self._log_fh is None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_fh = open(self.log_path, "a", encoding="utf-8")  # noqa: SIM115 - closed in destroy()
            save_config(self.config, self.log_path.with_suffix(".config.yaml"))
        self._log_fh.write(json.dumps(record) + "\n")
        self._log_fh.flush()

    # ---------------------------------------------------------------- the step
    def _observe(self, input_data) -> tuple[PolicyPrompt, str, str, tuple[float, float]]:
        """(prompt, command, near command, ego location) of this step (scene extracted, rendered)."""
        cfg, tf = self.config, self.vehicle.get_transform()
        ex, ey, yaw = tf.location.x, tf.location.y, tf.rotation.yaw
        command, _ = self.route.step(ex, ey)
        near_command = self.route.command_within(ex, ey, cfg.supervisor_command_lookahead_m)
        _, target_world = self.target_route.step(ex, ey)
        scene = extract_scene(self.world, self.vehicle, command, carla_map=self.carla_map, config=cfg.extract)
        target = world_to_ego(ex, ey, yaw, *target_world) if target_world is not None else None
        return prompt_for(scene, cfg, self.step, input_data, target), command, near_command, (ex, ey)

    def _query_policy(self, prompt: PolicyPrompt, timestamp) -> None:
        """Ask the policy; an unparseable output is logged and the last valid plan stays in force."""
        try:
            out = self._policy(prompt.text if self.config.policy_input == "text" else prompt)
        except ValueError as exc:  # a policy that rejects its own output counts as unparseable too
            self.follower.unparseable += 1
            error = str(exc)
        else:
            error = self.follower.accept(out)
        if error is not None:
            self._log({"event": "unparseable_action", "step": self.step, "timestamp": float(timestamp),
                       "error": error, "held_last_plan": self.follower.plan is not None})

    def run_step(self, input_data, timestamp):
        import carla  # optional dependency: present under CARLA, absent where the module is only imported

        if self.vehicle is None:
            self._attach_from_data_provider()
        self.step += 1
        cfg = self.config
        prompt, command, near_command, location = self._observe(input_data)
        if self.step < cfg.warmup_steps:
            self.last = {"source": "warmup", "prompt": prompt}
            return carla.VehicleControl(steer=0.0, throttle=0.0, brake=1.0)
        if self.follower.plan is None or self.step % cfg.policy_every == 0:
            self._query_policy(prompt, timestamp)
        if self.follower.plan is None:  # nothing has parsed yet: brake
            self.last = {"source": "unparseable", "prompt": prompt, "command": command, "waypoints": None}
            return carla.VehicleControl(steer=0.0, throttle=0.0, brake=1.0)
        scene = prompt.scene
        out = self.follower.control(scene, near_command, baseline=lambda: self._baseline_control(scene))
        waypoints = self.follower.plan[0]
        for monitor, reason, value in out.reasons:
            self._log({"event": "intervention", "step": self.step, "timestamp": float(timestamp),
                       "monitor": monitor, "reason": reason, "value": round(float(value), 3),
                       "command": command, "near_command": near_command, "speed": scene["ego"]["speed"],
                       "condition": cfg.condition, "location": [round(v, 2) for v in location],
                       "waypoints": [list(p) for p in (waypoints or [])], "instruction": prompt.instruction})
        control = carla.VehicleControl(steer=out.steer, throttle=out.throttle, brake=out.brake)
        self.last = {"source": out.source, "prompt": prompt, "command": command, "near_command": near_command,
                     "waypoints": waypoints, "steer": control.steer, "throttle": control.throttle,
                     "brake": control.brake}
        return control

    def _baseline_control(self, scene: dict):
        limit_kmh = scene["ego"]["speed_limit"] * 3.6
        setter = getattr(self._baseline, "set_target_speed", None)
        if callable(setter):
            setter(max(5.0, self.config.baseline.speed_factor * limit_kmh))
        base = self._baseline.run_step()
        return base.steer, base.throttle, base.brake


class PLDPOAgent(_AgentLogic, MinimalAutonomousAgent):
    """The agent on the minimal base: scripts and tests (``PLDPOAgent.from_config(...).attach(w, v)``)."""


def get_entry_point() -> str:
    """Leaderboard hook: the agent class name in this module."""
    return "PLDPOLeaderboardAgent"


_LEADERBOARD_CLASS = None


def __getattr__(name: str):
    """``PLDPOLeaderboardAgent`` is built on first access from the leaderboard's ``AutonomousAgent``."""
    global _LEADERBOARD_CLASS
    if name != "PLDPOLeaderboardAgent":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if _LEADERBOARD_CLASS is None:
        try:
            from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
        except ImportError as exc:
            raise ImportError(
                "PLDPOLeaderboardAgent needs the CARLA leaderboard on PYTHONPATH "
                "(leaderboard/ and scenario_runner/ of your CARLA setup); for scripts use PLDPOAgent"
            ) from exc

        def setup(self, path_to_conf_file):
            self.track = Track.SENSORS
            _AgentLogic.setup(self, path_to_conf_file)

        _LEADERBOARD_CLASS = type("PLDPOLeaderboardAgent", (_AgentLogic, AutonomousAgent), {"setup": setup})
    return _LEADERBOARD_CLASS


# --------------------------------------------------------------------------- #
# a policy factory for pldpo checkpoints
# --------------------------------------------------------------------------- #
def pldpo_text_generator(config: CarlaAgentConfig, batch_size: int = 1) -> Callable[[list[str]], list[str]]:
    """Batched greedy decoding of a pldpo checkpoint (``model_path`` + optional ``adapter_dir``).

    Generation is ``pldpo.evaluation.agents.LMGenerator`` (prompt tokenised exactly as in
    training); returns ``generate(prompts) -> action texts``.
    """
    if not config.model_path:
        raise ValueError("pldpo_text_policy needs model_path in the agent config (a model directory)")
    from pldpo.evaluation.agents import LMGenerator  # start-up time: torch loads only when a model does
    from pldpo.policy import load_policy  # start-up time: as above

    model, tokenizer = load_policy(config.model_path, config.adapter_dir or None)
    return LMGenerator(model, tokenizer, max_new_tokens=config.max_new_tokens, batch_size=batch_size)


def pldpo_text_policy(config: CarlaAgentConfig) -> Callable[[str], str]:
    """Greedy-decoding text policy of a pldpo checkpoint: ``policy(prompt) -> action text``
    (:func:`pldpo_text_generator` one prompt at a time)."""
    generate = pldpo_text_generator(config)

    def policy(prompt: str) -> str:
        return generate([prompt])[0]

    return policy
