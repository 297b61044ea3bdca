"""Import LMDrive's released dataset layout into pldpo scenes and Plackett-Luce preference samples.

    pldpo import-lmdrive /data/LMDrive --out runs/lmdrive_prefs --max-routes 2    # CPU, seconds per route
    pldpo import-lmdrive /data/LMDrive --out runs/lmdrive_scenes --scenes-only
    pldpo import-lmdrive /data/LMDrive --out runs/lmdrive_prefs --condition template seed=3

Layout read (LMDrive's data collection, ``leaderboard/team_code/auto_pilot.py``; 10 Hz frames)::

    ROOT/dataset_index.txt                   optional: "<route_path> <num_frames>" per line
    ROOT/navigation_instruction_list.txt     optional: one JSON object per line (route_path,
                                             start_frame, end_frame, instruction, instruction_id)
    ROOT/notice_instruction_list.json        optional: {route_path: [{frame_id, instruction, ...}]}
    ROOT/<route_path>/measurements/0000.json per frame (or one measurements_all.json list)
    ROOT/<route_path>/actors_data/0000.json  optional per frame: {id: {loc, vel, box, tpe, sta, ...}}

Per-frame fields used: ``gps_x, gps_y`` (LMDrive's gps frame: −y_carla, x_carla), ``theta``
(compass [rad], 0 = north, clockwise; NaN -> the previous frame's), ``speed`` [m/s],
``command`` (CARLA RoadOption value), ``is_junction``, ``should_brake``, ``should_slow``,
``is_red_light_present`` / ``is_pedestrian_present`` / ``is_vehicle_present`` /
``is_bike_present`` / ``is_junction_vehicle_present`` / ``is_stop_sign_present`` (id lists),
``affected_light_id``, ``x, y`` (CARLA world, to place ``actors_data``) and, when present,
``weather`` (CARLA WeatherParameters fields) and ``speed_limit`` [m/s]. Missing required
fields are an error naming the file and the field. Route town and weather come from the
folder name (``town(\\d\\d)``, ``_w(\\d+)_``), as LMDrive's own parsers read them.

Scene of frame t (DESIGN §6), as far as the log allows:

* ego speed = ``speed``; yaw rate = −Δθ/Δt over the next frame (clockwise compass ->
  left-positive); speed limit = ``speed_limit`` if logged, else ``default_speed_limit``.
* command from ``command``; ``in_junction`` = ``is_junction``; ``junction_ahead_m`` = the
  distance driven along the *logged* trajectory to the first later frame with
  ``is_junction`` (within ``junction_search_frames``), 0 inside, null if none;
  ``curvature`` = the logged path's heading change over its next ``curvature_frames``;
  lane availability is not logged: both ``lanes_*_open`` are false.
* signal: the light ``affected_light_id`` in ``actors_data`` (tpe 2): state from ``sta``
  (carla.TrafficLightState value), elapsed = how long it has shown that state in the log
  (consecutive frames x Δt, a lower bound at the route start), distance = forward distance
  to its trigger volume; without actor data, ``is_red_light_present`` gives a red light at
  the junction distance. ``stop_sign`` = ``is_stop_sign_present`` non-empty.
* actors: ``actors_data`` vehicles (tpe 0; a half width under 0.6 m -> bicycle), bicycles
  (tpe 3), walkers (tpe 1) inside the perception box, the ego's own entry dropped.
* weather from ``weather`` when logged, else clear noon (45° sun).

Preference samples: the chosen action is the logged future trajectory (positions at
t + k·``frames_per_waypoint`` frames, k = 1..5: 0.5 s spacing at 10 Hz, in the ego frame at
t) with the logged speed at the last waypoint as target speed. Rejected candidates come from
data_gen's perturbation families (``data_gen.generation.perturbations``) applied to data_gen's expert
plan in the scene rebuilt as a simulator batch (:func:`scenes_to_batch`); all candidates,
chosen included, are rolled out by ``data_gen.generation.rollout`` and scored by ``data_gen.generation.risk``;
acceptance (riskier than the logged expert by ``candidates.min_risk_margin``), ranking and
the output columns follow ``pldpo generate`` (``data_gen.generation.batches``, ``data_gen.schema.dataset_io``).
A frame is kept as a scene but not as a sample when the log does not allow scoring it: too
few future frames, a hazard flag with no actor state logged (the rollout could not see the
hazard), or no candidate riskier than the logged expert. Every skip is counted by reason
in ``summary.json``.

The policy's own samples (``pldpo import-lmdrive --policy MODEL_OR_RUN``, the folders ``pldpo collect
--policy`` takes; here any object with ``run_id`` and ``sample(prompts, num, seed) -> list[list[str]]``):
at each kept frame the policy samples ``policy.samples`` texts from the row's prompt (``policy.temperature``,
``policy.top_p``; one call per route, seeded by ``seed`` and the route's place in the import). Each is
parsed as a waypoint action (an unparsable one is counted, never a candidate) and rolled out beside the
perturbations from the same rebuilt scene, scored with the same risk. A sample riskier than the logged
action by more than ``candidates.min_risk_margin`` is a rejected candidate of family ``policy`` (every such
sample, beside up to K perturbations), ranked by risk with the rest; a sample equal to the logged action
after the action text's rounding is never rejected, and repeated samples are one candidate. The rows then
add the on-policy columns of ``pldpo collect`` (``data_gen.schema.dataset_io.ON_POLICY_COLUMNS``):
``source`` (the logged action and the perturbations of data_gen's expert plan: expert; the policy's
samples: policy), ``chosen_rule`` and ``chosen_family`` expert (the logged action), ``lowest_family``
(the family of the lowest-risk candidate of the first draw round), ``expert_risk`` (the logged action's
severity), ``policy_risk`` (every parsed sample's severity), ``iteration`` (``policy.iteration``) and
``policy_run`` (the policy's run id, also in ``summary.json``); ``route_lateral_m`` stays empty (the log
has no route centre line). Without a policy nothing of this runs and the output is as before.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from data_gen.carla_bridge.frames import lmdrive_gps_to_ego, vector_to_ego, world_to_ego
from data_gen.carla_bridge.scene_extract import ROAD_OPTION_VALUES, light_state_name
from data_gen.generation import risk
from data_gen.generation.batches import DATASET_SCHEMA_VERSION, Accepted, accept_riskier
from data_gen.generation.generation_config import (
    PAPER_BETA,
    PAPER_REJECTED_K,
    CandidateConfig,
    RiskWeights,
    SimulationConfig,
    finite,
)
from data_gen.generation.on_policy import EXPERT, ON_POLICY_FAMILIES, POLICY, parse_samples, sampling_problems
from data_gen.generation.perturbations import draw_families, draw_modifiers
from data_gen.generation.rollout import rollout
from data_gen.narration import render
from data_gen.schema import dataset_io
from data_gen.schema.actions import format_action, round_action
from data_gen.schema.scene import (
    PERCEPTION_FORWARD_M,
    PERCEPTION_LATERAL_M,
    PERCEPTION_REAR_M,
    SCHEMA_VERSION,
    validate_scene,
)
from data_gen.schema.vocab import TEXT_CONDITIONS
from data_gen.sim import road
from data_gen.sim.expert import plan
from data_gen.sim.scene_batch import ACTOR_KINDS, COMMANDS, LIGHT_STATES, NONE, SCENE_TYPES, SceneBatch
from data_gen.sim.simulator import initial_state
from pldpo_core.config import (
    atomic_write_text,
    save_config,
    to_dict,
    validate,
)

__all__ = [
    "LMDriveImportConfig",
    "LMDrivePolicyConfig",
    "RouteLog",
    "discover_routes",
    "read_route",
    "frame_scene",
    "chosen_action",
    "classify_frame",
    "scenes_to_batch",
    "import_lmdrive",
]

FRAME_DT = 0.1  # [s] LMDrive frames are saved every 2nd 20 Hz tick
FRAMES_PER_WAYPOINT = 5  # [frames] 0.5 s between waypoints at 10 Hz
DEFAULT_SPEED_LIMIT = 30.0 / 3.6  # [m/s] CARLA town default
JUNCTION_SEARCH_FRAMES = 150  # [frames] 15 s of log searched for the next junction
CURVATURE_FRAMES = 10  # [frames] path used for the curvature estimate (1 s)
EGO_MATCH = 1.0  # [m] an actors_data vehicle this close to the ego position is the ego
BICYCLE_HALF_WIDTH = 0.6  # [m] a tpe-0 "vehicle" narrower than this is a bicycle
POLICY_STREAM = 31  # third SeedSequence word of a route's policy samples (seed, route number, this)
_ACTOR_TPE = {0: "vehicle", 1: "pedestrian", 3: "bicycle"}
_REQUIRED = ("gps_x", "gps_y", "theta", "speed", "command")
_HAZARD_FLAGS = ("is_vehicle_present", "is_bike_present", "is_lane_vehicle_present",
                 "is_junction_vehicle_present", "is_pedestrian_present")


# --------------------------------------------------------------------------- #
# configuration
# --------------------------------------------------------------------------- #
@dataclass
class LMDrivePolicyConfig:
    """The policy's own samples at each kept frame (``pldpo import-lmdrive --policy``; unused without one)."""

    # policy samples per kept frame (temperature sampling from the row's prompt)
    samples: int = 4
    # sampling temperature of the policy samples (> 0)
    temperature: float = 1.0
    # nucleus (top-p) of the policy samples, in (0, 1]
    top_p: float = 1.0
    # tokens the policy may generate per action
    max_new_tokens: int = 96
    # prompts per generation batch of the policy
    batch_size: int = 64
    # the rows' iteration column (the collection round, as pldpo collect's collect.iteration)
    iteration: int = 1

    def check(self) -> list[str]:
        return ([f"samples must be >= 1, got {self.samples}"] if self.samples < 1 else []) + sampling_problems(self)


@dataclass
class LMDriveImportConfig:
    """Settings of the LMDrive import (saved next to the output as config.yaml)."""

    # text condition of the prompt column: template | flat | csn
    condition: str = "csn"
    # keep every N-th frame (10 = one sample per second at 10 Hz)
    frame_stride: int = 10
    # frames between two waypoints of the chosen action (0.5 s at 10 Hz)
    frames_per_waypoint: int = FRAMES_PER_WAYPOINT
    # time between logged frames [s]
    frame_dt: float = FRAME_DT
    # speed limit when the log holds none [m/s]
    default_speed_limit: float = DEFAULT_SPEED_LIMIT
    # how many later frames are searched for the next junction
    junction_search_frames: int = JUNCTION_SEARCH_FRAMES
    # frames of logged path used for the curvature estimate
    curvature_frames: int = CURVATURE_FRAMES
    # seed of the perturbation draws
    seed: int = 0
    # rejected candidates per scene type (DESIGN §3)
    rejected_k: dict[str, int] = field(default_factory=lambda: dict(PAPER_REJECTED_K))
    # β per scene type, stored as the informational beta column (DESIGN §3)
    beta: dict[str, float] = field(default_factory=lambda: dict(PAPER_BETA))
    # rollout of every candidate (as ``pldpo generate``)
    sim: SimulationConfig = field(default_factory=SimulationConfig)
    # perturbation draws and the acceptance margin (as ``pldpo generate``)
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    # risk component weights (as ``pldpo generate``)
    risk: RiskWeights = field(default_factory=RiskWeights)
    # import at most this many routes (0 = all)
    max_routes: int = 0
    # the policy's own samples (with --policy only; config.yaml holds this section only then)
    policy: LMDrivePolicyConfig = field(default_factory=LMDrivePolicyConfig)

    def check(self) -> list[str]:
        problems = []
        if self.condition not in TEXT_CONDITIONS:
            problems.append(f"condition must be template, flat or csn, got {self.condition!r}")
        for name in ("frame_stride", "frames_per_waypoint", "junction_search_frames", "curvature_frames"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("frame_dt", "default_speed_limit"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        for table in ("rejected_k", "beta"):
            missing = [t for t in SCENE_TYPES if t not in getattr(self, table)]
            unknown = sorted(set(getattr(self, table)) - set(SCENE_TYPES))
            if missing:
                problems.append(f"{table} lacks scene types {missing}")
            if unknown:
                problems.append(f"{table} has unknown scene types {unknown} (known: {', '.join(SCENE_TYPES)})")
        if any(k < 1 for k in self.rejected_k.values()):
            problems.append("rejected_k values must be >= 1")
        if self.max_routes < 0:
            problems.append(f"max_routes must be >= 0, got {self.max_routes}")
        return problems


# --------------------------------------------------------------------------- #
# reading the layout
# --------------------------------------------------------------------------- #
@dataclass
class RouteLog:
    """One LMDrive route folder: frames in order, optional actors per frame, index metadata."""

    path: Path
    key: str  # route path relative to the dataset root (the index files' key)
    town: str  # "town01"
    weather_id: int | None
    frames: list[dict]
    actors: list[dict | None]
    instructions: list[dict] = field(default_factory=list)
    notices: list[dict] = field(default_factory=list)


def _load_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def discover_routes(root: Path) -> list[Path]:
    """Route folders under ``root``: from ``dataset_index.txt`` if present, else every folder
    holding ``measurements/`` or ``measurements_all.json``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"LMDrive dataset root not found: {root}")
    index = root / "dataset_index.txt"
    if index.is_file():
        out = []
        for n, line in enumerate(index.read_text().splitlines(), 1):
            if not line.strip():
                continue
            rel = line.split()[0]
            path = root / rel
            if not path.is_dir():
                raise FileNotFoundError(f"{index}:{n}: route folder {rel} does not exist")
            out.append(path)
        return out
    found = {p.parent for p in root.rglob("measurements") if p.is_dir()}
    found |= {p.parent for p in root.rglob("measurements_all.json")}
    if not found:
        raise FileNotFoundError(f"{root}: no LMDrive route folders (measurements/ or measurements_all.json)")
    return sorted(found)


def _check_frame(m, where: str) -> dict:
    if not isinstance(m, dict):
        raise ValueError(f"{where}: expected a JSON object per frame, got {type(m).__name__}")
    for name in _REQUIRED:
        if name not in m:
            raise ValueError(f"{where}: missing field {name!r}")
    for name in ("gps_x", "gps_y", "speed"):
        v = m[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}: field {name!r} must be a finite number, got {v!r}")
    if int(m["command"]) not in ROAD_OPTION_VALUES:
        raise ValueError(f"{where}: field 'command' has unknown RoadOption value {m['command']!r}")
    return m


def _frame_files(folder: Path) -> list[Path]:
    """``measurements/NNNN.json`` in frame order; a gap (a missing frame) is an error naming it, since every later
    frame would shift by one and its waypoints be read from the wrong time."""
    try:
        files = sorted(folder.glob("*.json"), key=lambda p: int(p.stem))
    except ValueError:
        bad = next(p for p in folder.glob("*.json") if not p.stem.isdigit())
        raise ValueError(f"{bad}: a measurement file must be named by its frame number (0000.json …)") from None
    for expected, f in enumerate(files):
        if int(f.stem) != expected:
            raise ValueError(f"{folder}: frame {expected:04d}.json is missing (the next one is {f.name}); a route "
                             "with a missing frame would shift every later frame")
    return files


def _check_actors(data, path: Path) -> dict:
    """An ``actors_data`` frame: every actor's ``loc`` (and ``vel`` when given) finite numbers, never dropped
    silently (a NaN location fails every range test and would vanish from the scene)."""
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by actor id, got {type(data).__name__}")
    for aid, a in data.items():
        for name in ("loc", "vel"):
            values = a.get(name) if isinstance(a, dict) else None
            if values is None and name == "vel":
                continue
            if not (isinstance(values, list) and len(values) >= 2 and all(finite(v) for v in values[:2])):
                raise ValueError(f"{path}: actor {aid}: field {name!r} must hold finite numbers, got {values!r}")
    return data


def read_route(path: Path, root: Path | None = None, instructions: dict | None = None,
               notices: dict | None = None) -> RouteLog:
    """Load one route folder (see the module docstring for the files)."""
    path = Path(path)
    key = str(path.relative_to(root)) if root is not None else path.name
    merged = path / "measurements_all.json"
    frames: list[dict] = []
    if (path / "measurements").is_dir():
        files = _frame_files(path / "measurements")
        frames = [_check_frame(_load_json(f), str(f)) for f in files]
    elif merged.is_file():
        data = _load_json(merged)
        if not isinstance(data, list):
            raise ValueError(f"{merged}: expected a list of frames")
        frames = [_check_frame(m, f"{merged}[{i}]") for i, m in enumerate(data)]
    if not frames:
        raise ValueError(f"{path}: no measurement frames")
    actors: list[dict | None] = [None] * len(frames)
    adir = path / "actors_data"
    if adir.is_dir():
        for i in range(len(frames)):
            f = adir / f"{i:04d}.json"
            if f.is_file():
                actors[i] = _check_actors(_load_json(f), f)
    # theta may be NaN for a few frames (LMDrive's compass): hold the last finite value
    last = None
    for m in frames:
        th = m["theta"]
        if th is None or not math.isfinite(float(th)):
            m["theta"] = last if last is not None else 0.0
        last = float(m["theta"])
    town_m = re.search(r"town(\d\d)", key, re.IGNORECASE)
    weather_m = re.search(r"_w(\d+)_", key)
    return RouteLog(path=path, key=key, town=f"town{town_m.group(1)}" if town_m else "unknown",
                    weather_id=int(weather_m.group(1)) if weather_m else None, frames=frames, actors=actors,
                    instructions=(instructions or {}).get(key, []), notices=(notices or {}).get(key, []))


def _read_indexes(root: Path) -> tuple[dict, dict]:
    """``navigation_instruction_list.txt`` and ``notice_instruction_list.json`` keyed by route path."""
    instructions: dict[str, list] = {}
    nav = root / "navigation_instruction_list.txt"
    if nav.is_file():
        for n, line in enumerate(nav.read_text().splitlines(), 1):
            if len(line.strip()) < 2:
                continue
            try:
                info = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{nav}:{n}: not valid JSON ({exc})") from None
            for name in ("route_path", "start_frame", "end_frame", "instruction"):
                if name not in info:
                    raise ValueError(f"{nav}:{n}: missing field {name!r}")
            instructions.setdefault(info["route_path"], []).append(info)
    notices: dict[str, list] = {}
    notice_file = root / "notice_instruction_list.json"
    if notice_file.is_file():
        data = _load_json(notice_file)
        if not isinstance(data, dict):
            raise ValueError(f"{notice_file}: expected an object keyed by route path")
        notices = {k: list(v) for k, v in data.items()}
    return instructions, notices


# --------------------------------------------------------------------------- #
# frame -> scene
# --------------------------------------------------------------------------- #
def _ego_yaw_deg(m: dict) -> float:
    """CARLA yaw [deg] of the ego from the compass: θ = radians(ψ) + π/2."""
    return math.degrees(float(m["theta"]) - math.pi / 2)


def _ego_world(m: dict) -> tuple[float, float]:
    """CARLA world position: logged ``x, y`` if present, else from gps (x = gps_y, y = −gps_x)."""
    if "x" in m and "y" in m:
        return float(m["x"]), float(m["y"])
    return float(m["gps_y"]), -float(m["gps_x"])


def _path_length(frames: list[dict], a: int, b: int) -> float:
    return sum(math.hypot(frames[i + 1]["gps_x"] - frames[i]["gps_x"], frames[i + 1]["gps_y"] - frames[i]["gps_y"])
               for i in range(a, b))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _flag(m: dict, name: str) -> bool:
    v = m.get(name)
    return bool(v) if not isinstance(v, list) else len(v) > 0


def _light_elapsed(log: RouteLog, t: int, light_id: str, state: str, dt: float) -> float:
    n = 0
    for i in range(t - 1, -1, -1):
        a = log.actors[i]
        if a is None or light_id not in a or light_state_name(int(a[light_id].get("sta", 4))) != state:
            break
        n += 1
    return round(n * dt, 2)


def frame_scene(log: RouteLog, t: int, config: LMDriveImportConfig | None = None) -> dict:
    """The DESIGN §6 scene of frame ``t`` (module docstring: what is read and what is assumed)."""
    cfg = config or LMDriveImportConfig()
    frames, m = log.frames, log.frames[t]
    nxt = frames[min(t + 1, len(frames) - 1)]
    yaw_rate = -_wrap(float(nxt["theta"]) - float(m["theta"])) / cfg.frame_dt if t + 1 < len(frames) else 0.0
    limit = m.get("speed_limit")
    limit = float(limit) if isinstance(limit, (int, float)) and limit > 0 else cfg.default_speed_limit
    in_junction = bool(m.get("is_junction", False))
    junction = 0.0 if in_junction else _junction_ahead(frames, t, cfg.junction_search_frames)
    end = min(len(frames) - 1, t + cfg.curvature_frames)
    arc = _path_length(frames, t, end)
    curvature = -_wrap(float(frames[end]["theta"]) - float(m["theta"])) / arc if arc > 1.0 else 0.0
    scene = {
        "schema": SCHEMA_VERSION,
        "id": f"{log.town}-{log.path.name}-{t:04d}",
        "ego": {"speed": round(max(0.0, float(m["speed"])), 3), "yaw_rate": round(yaw_rate, 4),
                "speed_limit": round(limit, 3)},
        "command": ROAD_OPTION_VALUES[int(m["command"])],
        "road": {"junction_ahead_m": junction, "in_junction": in_junction, "lanes_left_open": False,
                 "lanes_right_open": False, "curvature": round(curvature, 5)},
        "signal": _frame_signal(log, t, junction, cfg.frame_dt),
        "weather": _frame_weather(m.get("weather")),
        "actors": _frame_actors(log, t),
        "lmdrive": _index_info(log, t),
    }
    validate_scene(scene, f"{log.key} frame {t}")
    return scene


def _junction_ahead(frames: list, t: int, search_frames: int) -> float | None:
    """[m] path length from frame t to the next frame inside a junction within ``search_frames``, else None."""
    for i in range(t + 1, min(len(frames), t + 1 + search_frames)):
        if frames[i].get("is_junction"):
            return round(_path_length(frames, t, i), 2)
    return None


def _frame_signal(log: RouteLog, t: int, junction: float | None, frame_dt: float) -> dict:
    """The scene's signal block: the light affecting the ego (state, seconds in it, distance to its stop line),
    else LMDrive's red-light and stop-sign flags placed at the junction."""
    m = log.frames[t]
    ex, ey = _ego_world(m)
    yaw = _ego_yaw_deg(m)
    actors_raw = log.actors[t]
    state, elapsed, distance = "none", None, None
    light_id = m.get("affected_light_id", -1)
    if actors_raw is not None and light_id not in (None, -1) and str(light_id) in actors_raw:
        lid = str(light_id)
        light = actors_raw[lid]
        state = light_state_name(int(light.get("sta", 4)))
        if state != "none":
            elapsed = _light_elapsed(log, t, lid, state, frame_dt)
            trig = light.get("taigger_loc", light.get("trigger_loc"))  # LMDrive's key is misspelt
            lx, ly = light["loc"][0], light["loc"][1]
            if trig is not None:
                fx, fy = light.get("ori", [1.0, 0.0])[:2]
                psi = math.atan2(fy, fx)
                lx += trig[0] * math.cos(psi) - trig[1] * math.sin(psi)
                ly += trig[0] * math.sin(psi) + trig[1] * math.cos(psi)
            distance = round(max(0.0, world_to_ego(ex, ey, yaw, lx, ly)[0]), 2)
    elif _flag(m, "is_red_light_present"):
        state, elapsed, distance = "red", 0.0, junction if junction is not None else 0.0
    stop_sign = _flag(m, "is_stop_sign_present")
    if stop_sign and state == "none":
        elapsed, distance = 0.0, junction if junction is not None else 0.0
    return {"state": state, "elapsed_s": elapsed, "distance_m": distance, "stop_sign": stop_sign}


def _frame_weather(w) -> dict:
    """The scene's weather block from a frame's CARLA weather (clipped to the scene ranges), clear noon if absent."""
    if not isinstance(w, dict):
        return {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": 45.0}

    def clip(v, lo, hi):
        return round(min(hi, max(lo, float(v))), 2)

    return {"precipitation": clip(w.get("precipitation", 0.0), 0, 100),
            "fog_density": clip(w.get("fog_density", 0.0), 0, 100),
            "wetness": clip(w.get("wetness", 0.0), 0, 100),
            "sun_altitude_deg": clip(w.get("sun_altitude_angle", 45.0), -90, 90)}


def _frame_actors(log: RouteLog, t: int) -> list[dict]:
    """The perceived actors of frame t in the ego frame, nearest first (the ego's own record left out)."""
    actors_raw = log.actors[t]
    if actors_raw is None:
        return []
    m = log.frames[t]
    ex, ey = _ego_world(m)
    yaw = _ego_yaw_deg(m)
    ego_id, best = None, EGO_MATCH
    for aid, a in actors_raw.items():
        if a.get("tpe") == 0:
            d = math.hypot(a["loc"][0] - ex, a["loc"][1] - ey)
            if d < best:
                ego_id, best = aid, d
    actors = []
    for aid, a in actors_raw.items():
        kind = _ACTOR_TPE.get(a.get("tpe"))
        if kind is None or aid == ego_id:
            continue
        if kind == "vehicle" and len(a.get("box", [])) >= 2 and a["box"][1] < BICYCLE_HALF_WIDTH:
            kind = "bicycle"
        x, y = world_to_ego(ex, ey, yaw, a["loc"][0], a["loc"][1])
        if not (-PERCEPTION_REAR_M <= x <= PERCEPTION_FORWARD_M and abs(y) <= PERCEPTION_LATERAL_M):
            continue
        vel = a.get("vel", [0.0, 0.0])
        vx, vy = vector_to_ego(yaw, vel[0], vel[1])
        try:
            ident = int(aid)
        except ValueError:
            ident = str(aid)
        actors.append({"id": ident, "kind": kind, "x": round(x, 2), "y": round(y, 2),
                       "vx": round(vx, 2), "vy": round(vy, 2)})
    actors.sort(key=lambda d: (math.hypot(d["x"], d["y"]), str(d["id"])))
    return actors


def _index_info(log: RouteLog, t: int) -> dict:
    """LMDrive's own instruction / notice for frame t (names as in its index files)."""
    info = {"route": log.key, "frame": t}
    for ins in log.instructions:
        if ins["start_frame"] <= t <= ins["end_frame"]:
            info["instruction"] = ins["instruction"]
            if "instruction_id" in ins:
                info["instruction_id"] = ins["instruction_id"]
            break
    for notice in log.notices:
        if 0 <= t - int(notice.get("frame_id", -10**9)) <= 20:  # a notice stays relevant for 2 s
            info["notice"] = notice.get("instruction", "")
            break
    return info


def chosen_action(log: RouteLog, t: int, config: LMDriveImportConfig | None = None) -> list[float] | None:
    """Logged future trajectory as action numbers ``[x1, y1, …, x5, y5, v]`` (None past the log's end)."""
    cfg = config or LMDriveImportConfig()
    frames, m = log.frames, log.frames[t]
    last = t + 5 * cfg.frames_per_waypoint
    if last >= len(frames):
        return None
    nums: list[float] = []
    for k in range(1, 6):
        f = frames[t + k * cfg.frames_per_waypoint]
        nums.extend(lmdrive_gps_to_ego(m["gps_x"], m["gps_y"], float(m["theta"]), f["gps_x"], f["gps_y"]))
    nums.append(max(0.0, float(frames[last]["speed"])))
    return nums


def classify_frame(m: dict, scene: dict) -> str:
    """Scene type from LMDrive's hazard flags and the scene (first match wins).

    red_light (red/yellow light or ``is_red_light_present``) > pedestrian
    (``is_pedestrian_present``) > braking (``should_brake``) > turn (left/right command) >
    junction (inside one, or one within 30 m) > speed_adjust (``should_slow``) > normal.
    """
    if scene["signal"]["state"] in ("red", "yellow") or _flag(m, "is_red_light_present"):
        return "red_light"
    if _flag(m, "is_pedestrian_present"):
        return "pedestrian"
    if _flag(m, "should_brake"):
        return "braking"
    if scene["command"] in ("left", "right"):
        return "turn"
    j = scene["road"]["junction_ahead_m"]
    if scene["road"]["in_junction"] or (j is not None and j <= 30.0):
        return "junction"
    if _flag(m, "should_slow"):
        return "speed_adjust"
    return "normal"


# --------------------------------------------------------------------------- #
# scoring in data_gen's simulator
# --------------------------------------------------------------------------- #
#: body sizes (length, width) [m] per scene kind when a log gives none; CARLA props are small
ACTOR_SIZE = {"vehicle": (4.6, 1.9), "pedestrian": (0.6, 0.6), "bicycle": (1.8, 0.7), "static": (1.0, 1.0)}


def scenes_to_batch(scenes: list[dict], town: str = "lmdrive", route: int = 0):
    """Rebuild scene dicts as a ``data_gen.sim.scene_batch.SceneBatch`` for the rollout engine.

    What a scene dict does not hold is assumed (documented, the log has no map):
    a junction ahead has all three exits; inside a junction the road is the logged
    curvature with no junction ahead (the command then reads ``follow``); one oncoming lane;
    an open neighbour lane counts as one lane; actors move along their velocity at constant
    speed (vehicles and bicycles under IDM with their current speed as desired speed, and
    stopping for the ego's light), standing actors face +x; sizes from ``ACTOR_SIZE``.
    """
    s = len(scenes)
    a = max(1, max(len(sc["actors"]) for sc in scenes))
    cols = {k: np.zeros(s) for k in ("ego_v", "speed_limit", "k_a", "l_a", "lanes_left", "lanes_right",
                                      "light_elapsed", "precipitation", "fog", "wetness", "sun_altitude")}
    cols.update(command=np.zeros(s, int), light=np.zeros(s, int), branches=np.zeros((s, 3), bool))
    act = {k: np.zeros((s, a)) for k in ("ax", "ay", "ayaw", "av", "alength", "awidth")}
    act.update(kind=np.full((s, a), NONE), idm=np.zeros((s, a), bool), obeys_light=np.zeros((s, a), bool))
    for i, sc in enumerate(scenes):
        _fill_scene(cols, i, sc)
        _fill_actors(act, i, sc["actors"])
    return SceneBatch(
        town=town, route=np.full(s, route), oncoming_lanes=np.ones(s), av_des=act["av"].copy(),
        akappa=np.zeros((s, a)), **cols, **act)


def _fill_scene(cols: dict, i: int, sc: dict) -> None:
    """Row ``i`` of the scene-level columns of :func:`scenes_to_batch`."""
    rd, sig, w = sc["road"], sc["signal"], sc["weather"]
    cols["ego_v"][i] = sc["ego"]["speed"]
    cols["speed_limit"][i] = sc["ego"]["speed_limit"]
    cols["k_a"][i] = rd["curvature"]
    junction = rd["junction_ahead_m"] if not rd["in_junction"] else None
    cols["l_a"][i] = junction if junction is not None else road.NO_JUNCTION
    cmd = sc["command"] if junction is not None or sc["command"] not in ("left", "right", "straight") else "follow"
    cols["command"][i] = COMMANDS.index(cmd)
    cols["branches"][i] = (True, True, True) if junction is not None else (True, False, False)
    cols["lanes_left"][i] = 1 if rd["lanes_left_open"] else 0
    cols["lanes_right"][i] = 1 if rd["lanes_right_open"] else 0
    cols["light"][i] = LIGHT_STATES.index(sig["state"])
    cols["light_elapsed"][i] = sig["elapsed_s"] or 0.0
    if sig["state"] != "none" and sig["distance_m"] is not None and junction is None and not rd["in_junction"]:
        cols["l_a"][i] = sig["distance_m"]  # the stop line is where the junction starts
        cols["branches"][i] = (True, True, True)
    cols["precipitation"][i], cols["fog"][i] = w["precipitation"], w["fog_density"]
    cols["wetness"][i], cols["sun_altitude"][i] = w["wetness"], w["sun_altitude_deg"]


def _fill_actors(act: dict, i: int, actors: list[dict]) -> None:
    """Row ``i`` of the actor columns of :func:`scenes_to_batch`."""
    for j, a in enumerate(actors):
        speed = math.hypot(a["vx"], a["vy"])
        act["kind"][i, j], act["ax"][i, j], act["ay"][i, j] = ACTOR_KINDS.index(a["kind"]), a["x"], a["y"]
        act["ayaw"][i, j] = math.atan2(a["vy"], a["vx"]) if speed > 0.2 else 0.0
        act["av"][i, j] = speed if speed > 0.2 else 0.0
        act["alength"][i, j], act["awidth"][i, j] = ACTOR_SIZE[a["kind"]]
        act["idm"][i, j] = act["obeys_light"][i, j] = a["kind"] in ("vehicle", "bicycle")


def _candidates(rng, batch, chosen: np.ndarray, cfg: LMDriveImportConfig, round_index: int,
                extra: np.ndarray | None = None):
    """Roll out the logged expert (column 0), the ``extra`` actions (n, P, 11: the policy's samples, columns
    1..P) and D perturbations of data_gen's expert plan (the last D columns; ``families`` are theirs)."""
    n, d = len(batch), cfg.candidates.draws_per_round
    families = draw_families(rng, n, d, start=round_index * d)
    mods = draw_modifiers(rng, batch, families)
    perturbed = plan(batch, initial_state(batch, d), mods)
    columns = [chosen[:, None, :]] + ([] if extra is None else [extra]) + [perturbed]
    actions = round_action(np.concatenate(columns, axis=1), "waypoints")
    measures = rollout(batch, actions, cfg.sim.horizon_s)
    comp = risk.components(measures, measures.progress[:, :1], cfg.risk.comfort_accel)
    return families, actions, comp, risk.severity(comp, cfg.risk), risk.level(comp)


@dataclass
class _PolicyDraws:
    """The policy's samples of one route's items: (S, P, 11) parsed numbers, (S, P) parsed flags, and what the
    first draw round made of them (``_draw_rejected``)."""

    run_id: str
    actions: np.ndarray
    ok: np.ndarray
    accepted: list[list[Accepted]] = field(default_factory=list)  # riskier samples per item (family POLICY)
    risk: list[list[float]] = field(default_factory=list)  # severity of every parsed sample per item
    lowest: list[int] = field(default_factory=list)  # ON_POLICY_FAMILIES index of the lowest-risk candidate


def _sample_policy(policy, prompts: list[str], cfg: LMDriveImportConfig, seed: int, stats: Counter) -> _PolicyDraws:
    """``cfg.policy.samples`` texts per prompt from ``policy``, parsed as waypoint actions (unparsable: counted)."""
    num = cfg.policy.samples
    texts = policy.sample(prompts, num, seed)
    if len(texts) != len(prompts) or any(len(t) != num for t in texts):
        raise ValueError(f"policy {policy.run_id}: sample() returned {[len(t) for t in texts]} texts for "
                         f"{len(prompts)} prompts x {num} samples")
    acts, ok = parse_samples(texts, num)
    stats.update(policy_samples=ok.size, policy_unparsed=int((~ok).sum()))
    return _PolicyDraws(str(policy.run_id), acts, ok)


def _preference_rows(log: RouteLog, route_idx: int, items: list[tuple[int, dict, str, list[float]]],
                     cfg: LMDriveImportConfig, rng: np.random.Generator, stats: Counter, policy=None,
                     policy_seed: int = 0) -> list[dict]:
    """Ranked samples of one route, with ``pldpo generate``'s acceptance and ranking rules
    (``data_gen.generation.batches.accept_riskier``).

    In draw order a perturbation is accepted when its severity exceeds the logged expert's by
    more than ``candidates.min_risk_margin`` and its action text is new, until K are accepted
    (up to ``candidates.max_rounds`` rounds of draws); with a ``policy`` its riskier samples are
    accepted first (all of them, beside the K); accepted candidates are ranked by
    (severity, family, draw order).
    """
    if not items:
        return []
    chosen = round_action(np.asarray([a for _, _, _, a in items], dtype=float), "waypoints")
    need = [cfg.rejected_k[st] for _, _, st, _ in items]
    draws = None
    if policy is not None:
        prompts = [render(sc, cfg.condition).text for _, sc, _, _ in items]
        draws = _sample_policy(policy, prompts, cfg, policy_seed, stats)
    accepted, base = _draw_rejected(scenes_to_batch([sc for _, sc, _, _ in items], log.town, route_idx), chosen,
                                    need, cfg, rng, stats, draws)
    rows = []
    for i, (t, scene, scene_type, _) in enumerate(items):
        own = draws.accepted[i] if draws is not None else []
        rej = sorted(own + accepted[i], key=lambda a: a[:3])  # (severity, family, draw order)
        if not rej:
            stats["no perturbation riskier than the logged expert" if draws is None
                  else "no candidate riskier than the logged expert"] += 1
            continue
        stats["short_of_k"] += len(accepted[i]) < need[i]
        stats["policy_rejected"] += len(own)
        row = _row(log, route_idx, t, scene, scene_type, chosen[i], base[i], rej, cfg)
        if draws is not None:
            row.update(_on_policy_columns(draws, i, base[i][1], rej, cfg))
        rows.append(row)
    return rows


def _draw_rejected(batch, chosen: np.ndarray, need: list[int], cfg: LMDriveImportConfig, rng: np.random.Generator,
                   stats: Counter, draws: _PolicyDraws | None = None) -> tuple[list[list[Accepted]], dict[int, tuple]]:
    """(accepted perturbations per item, (components, severity) of the logged expert per item) over the draw
    rounds; ``draws`` (the policy's samples) are rolled out in the first round and judged there
    (:func:`_judge_policy`)."""
    accepted: list[list[Accepted]] = [[] for _ in need]
    seen = [{tuple(chosen[i])} for i in range(len(need))]
    base: dict[int, tuple] = {}
    todo = np.arange(len(need))
    for r in range(cfg.candidates.max_rounds):
        if len(todo) == 0:
            break
        extra = None
        if r == 0 and draws is not None:  # unparsed slots hold the logged action: scored, never candidates
            extra = np.where(draws.ok[..., None], draws.actions, chosen[:, None, :])
        families, actions, comp, sev, lev = _candidates(rng, batch.take(todo), chosen[todo], cfg, r, extra)
        for j, i in enumerate(todo):  # column 0 is the logged expert: the baseline, not a candidate
            if i not in base:
                base[i] = ({c: float(v[j, 0]) for c, v in comp.items()}, float(sev[j, 0]))
        first = 1 if extra is None else 1 + extra.shape[1]  # first perturbation column
        if extra is not None:
            _judge_policy(draws, families, actions, comp, sev, lev, seen, cfg.candidates.min_risk_margin, stats)
        stats["discarded_candidates"] += accept_riskier(
            todo, families, actions[:, first:], {c: v[:, first:] for c, v in comp.items()}, sev[:, first:],
            lev[:, first:], r, accepted, seen, need, [base[i][1] for i in todo], cfg.candidates.min_risk_margin)
        todo = np.array([i for i in todo if len(accepted[i]) < need[i]], dtype=int)
    return accepted, base


def _judge_policy(draws: _PolicyDraws, families, actions, comp, sev, lev, seen: list[set], margin: float,
                  stats: Counter) -> None:
    """The first round's policy columns (1..P of every item): each parsed sample riskier than the logged
    expert (column 0) by more than ``margin`` and new (not the logged action, not an earlier sample) is
    accepted with family POLICY; the lowest-risk candidate of the round (ties to the earlier column: the
    logged action, the samples, the perturbations) gives ``lowest_family``."""
    n_p = draws.ok.shape[1]
    for i in range(len(draws.ok)):
        ok, own = draws.ok[i], []
        equal = ok & np.all(actions[i, 1:1 + n_p] == actions[i, 0], axis=-1)
        stats["policy_equal_chosen"] += int(equal.sum())
        for k in np.flatnonzero(ok):
            c, key = 1 + k, tuple(actions[i, 1 + k])
            if sev[i, c] > sev[i, 0] + margin and key not in seen[i]:
                seen[i].add(key)
                own.append(Accepted(float(sev[i, c]), POLICY, int(k) - 1000, actions[i, c],
                                    {name: float(v[i, c]) for name, v in comp.items()}, int(lev[i, c])))
        valid = np.concatenate([[True], ok & ~equal, np.ones(families.shape[1], bool)])
        fams = np.concatenate([[EXPERT], np.full(n_p, POLICY), families[i]])
        draws.accepted.append(own)
        draws.risk.append([float(sev[i, 1 + k]) for k in np.flatnonzero(ok)])
        draws.lowest.append(int(fams[int(np.argmin(np.where(valid, sev[i], np.inf)))]))


def _on_policy_columns(draws: _PolicyDraws, i: int, chosen_sev: float, rej: list[Accepted],
                       cfg: LMDriveImportConfig) -> dict:
    """The on-policy columns of item ``i``'s row (module doc; ``dataset_io.ON_POLICY_COLUMNS``)."""
    return {"source": ["expert"] + ["policy" if a.family == POLICY else "expert" for a in rej],
            "chosen_rule": "expert", "chosen_family": "expert", "lowest_family": ON_POLICY_FAMILIES[draws.lowest[i]],
            "expert_risk": round(chosen_sev, 6), "policy_risk": [round(v, 6) for v in draws.risk[i]],
            "route_lateral_m": None, "iteration": cfg.policy.iteration, "policy_run": draws.run_id}


def _row(log: RouteLog, route_idx: int, t: int, scene: dict, scene_type: str, chosen: np.ndarray,
         base: tuple, rej: list[Accepted], cfg: LMDriveImportConfig) -> dict:
    """One schema-v1 row (``data_gen.schema.dataset_io``) of frame ``t``."""
    chosen_comp, chosen_sev = base
    return {
        "id": f"{log.town}-r{route_idx:03d}-{t:06d}", "schema_version": DATASET_SCHEMA_VERSION, "town": log.town,
        "route": route_idx, "seed": int(t), "scene_type": scene_type, "beta": float(cfg.beta[scene_type]),
        "scene": json.dumps(scene), "prompt": render(scene, cfg.condition).text, "prompt_condition": cfg.condition,
        "chosen": format_action(chosen), "rejected": [format_action(a.action) for a in rej],
        "chosen_risk": round(chosen_sev, 6), "rejected_risk": [round(a.severity, 6) for a in rej],
        "rejected_level": [risk.LEVELS[a.level] for a in rej],
        "rejected_family": [ON_POLICY_FAMILIES[a.family] for a in rej],
        "risk_components": json.dumps([_rounded(chosen_comp)] + [_rounded(a.components) for a in rej]),
        "action_format": "waypoints", "chosen_action": [float(v) for v in chosen],
        "rejected_actions": [[float(v) for v in a.action] for a in rej],
    }


def _rounded(comp: dict) -> dict:
    return {k: round(v, 4) for k, v in comp.items()}


def _route_items(log: RouteLog, cfg: LMDriveImportConfig, stats: Counter) -> Iterator[tuple]:
    for t in range(0, len(log.frames), cfg.frame_stride):
        scene = frame_scene(log, t, cfg)
        action = chosen_action(log, t, cfg)
        m = log.frames[t]
        if action is None:
            yield t, scene, None, None
            stats["too few future frames for the chosen action"] += 1
            continue
        hazard = any(_flag(m, f) for f in _HAZARD_FLAGS)
        if hazard and log.actors[t] is None:
            yield t, scene, None, None
            stats["hazard flagged but no actor state logged"] += 1
            continue
        yield t, scene, classify_frame(m, scene), action


def import_lmdrive(root, out_dir, config: LMDriveImportConfig | None = None, *, scenes_only: bool = False,
                   policy=None) -> dict:
    """Import every route under ``root`` into ``out_dir``; return the summary.

    Writes ``scenes.jsonl`` (every kept frame's scene), and unless ``scenes_only`` the
    preference dataset (``save_to_disk`` + ``data.jsonl``, schema v1), plus ``summary.json``
    and the resolved ``config.yaml``. Nothing is written until every route has been read and
    scored: a failed import leaves no partial ``scenes.jsonl``; ``summary.json`` comes last.
    ``policy`` (``run_id``, ``sample(prompts, num, seed) -> list[list[str]]``): its own samples join the
    candidates (module doc); ``config.yaml`` holds the ``policy`` section and ``summary.json`` its run id
    and sample counts only then.
    """
    cfg = validate(config or LMDriveImportConfig())
    if policy is not None and scenes_only:
        raise ValueError("a policy's samples are candidates of preference samples: not with scenes_only "
                         "(--scenes-only)")
    root, out = Path(root), Path(out_dir)
    routes = discover_routes(root)
    if cfg.max_routes:
        routes = routes[: cfg.max_routes]
    instructions, notices = _read_indexes(root)
    rng = np.random.default_rng(cfg.seed)
    stats: Counter = Counter()
    rows: list[dict] = []
    scenes: list[str] = []
    per_town: dict[str, int] = {}
    for number, path in enumerate(routes):
        log = read_route(path, root, instructions, notices)
        route_idx = per_town.get(log.town, 0)
        per_town[log.town] = route_idx + 1
        items = []
        for t, scene, scene_type, action in _route_items(log, cfg, stats):
            scenes.append(json.dumps(scene) + "\n")
            if scene_type is not None:
                items.append((t, scene, scene_type, action))
        if not scenes_only:
            seed = int(np.random.SeedSequence([cfg.seed, number, POLICY_STREAM]).generate_state(1)[0])
            rows.extend(_preference_rows(log, route_idx, items, cfg, rng, stats, policy, seed))
    counts = ("policy_samples", "policy_unparsed", "policy_equal_chosen", "policy_rejected")
    skipped = {k: v for k, v in stats.items() if k not in ("discarded_candidates", "short_of_k", *counts)}
    summary = {"root": str(root), "routes": len(routes), "scenes": len(scenes), "samples": len(rows),
               "skipped": skipped, "short_of_k": stats["short_of_k"],
               "discarded_candidates": stats["discarded_candidates"],
               "scene_types": dict(Counter(r["scene_type"] for r in rows)), "condition": cfg.condition}
    if policy is not None:
        summary.update(policy_run=str(policy.run_id), **{k: stats[k] for k in counts})
    if not scenes_only and not rows:
        raise ValueError(f"{root}: no preference sample could be built (skipped: {skipped})")
    out.mkdir(parents=True, exist_ok=True)
    if policy is not None:
        save_config(cfg, out / "config.yaml")
    else:  # the policy section is unused: config.yaml as before policies were imported
        data = {k: v for k, v in to_dict(cfg).items() if k != "policy"}
        atomic_write_text(out / "config.yaml", yaml.safe_dump(data, sort_keys=False))
    dataset_io.atomic_write_text(out / "scenes.jsonl", "".join(scenes))
    if not scenes_only:
        ds = dataset_io.rows_to_dataset(rows)
        dataset_io.save_dataset(ds, out)
        dataset_io.export(ds, out, ["jsonl"])
    dataset_io.atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary
