"""Request bodies of ``pldpo serve`` (pydantic models; their JSON schemas are served at ``/schemas``).

Every request and answer carries ``"version": 1`` (:data:`API_VERSION`, the client's too). A
body that is not JSON, has another version, lacks a field, holds NaN / infinity or a value of
the wrong type is a :class:`RequestError` with one line naming the field:

    snapshot.ego.vx: Input should be a finite number
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from data_gen.carla_bridge.carla_client import API_VERSION
from data_gen.narration import CONDITIONS

__all__ = ["API_VERSION", "ActAnswer", "ActRequest", "ErrorAnswer", "HealthAnswer", "NarrateAnswer", "NarrateRequest",
           "RequestError", "json_schemas", "parse_body"]


class Strict(BaseModel):
    """Unknown fields and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class XY(Strict):
    x: float
    y: float


class Pose(XY):
    yaw: float  # [deg] CARLA yaw (clockwise)


class Ego(Pose):
    id: int
    vx: float  # [m/s] world frame
    vy: float
    yaw_rate_deg_s: float | None = None  # CARLA angular velocity z [deg/s]
    speed_limit_kmh: float | None = None


class Neighbour(Strict):
    lane_type: str
    lane_id: int


class Junction(XY):
    lane_end: XY | None = None


class Road(Pose):
    is_junction: bool
    lane_id: int
    lane_change: str
    left_lane: Neighbour | None
    right_lane: Neighbour | None
    ahead: list[XY] = Field(max_length=10_000)
    junction: Junction | None
    successors: list[Pose] = Field(max_length=64)


class Trigger(Pose):
    tx: float  # trigger volume centre in the light's frame [m]
    ty: float


class TrafficLight(Strict):
    state: str
    elapsed_s: float
    stop_points: list[XY] = Field(max_length=64)
    trigger: Trigger | None = None


class Actor(XY):
    id: int
    type_id: str = Field(max_length=200)
    base_type: str | None = None
    vx: float
    vy: float


class Weather(Strict):
    precipitation: float
    fog_density: float
    wetness: float
    sun_altitude_angle: float


class RoutePoint(XY):
    option: str  # RoadOption name (LEFT, LANEFOLLOW, ...) or its value


class Sampling(Strict):
    junction_lookahead_m: float
    junction_step_m: float
    curvature_ds: float
    actor_radius_m: float


class Snapshot(Strict):
    ego: Ego
    road: Road | None
    traffic_light: TrafficLight | None
    actors: list[Actor] = Field(max_length=5_000)
    weather: Weather
    route: list[RoutePoint] = Field(default_factory=list, max_length=10_000)
    sampling: Sampling
    command: str | None = None  # a fixed route command instead of the route's


class Noise(Strict):
    distance_sigma_m: float = 0.0
    speed_noise_pct: float = 0.0
    miss_rate: float = 0.0
    seed: int = 0


class ActRequest(Strict):
    version: Literal[1]
    session: str = Field("default", min_length=1, max_length=100)  # one id per vehicle (supervisor state)
    snapshot: Snapshot


class NarrateRequest(ActRequest):
    conditions: list[Literal[CONDITIONS]] | None = None  # default: the config's condition
    noise: Noise | None = None  # default: the config's noise
    seed: int | None = None  # noise / paraphrase seed (None: as the in-process agent, fixed by the scene)


# ---------------------------------------------------------------- answers
class Answer(BaseModel):
    version: Literal[1] = API_VERSION


class ErrorAnswer(Answer):
    error: str  # one line: "field: what is wrong" (4xx) or "model error: ..." (5xx)


class Text(BaseModel):
    text: str  # the whole prompt of a text policy
    instruction: str  # LMDrive text_input
    notice: str  # LMDrive notice_text ("" when none)


class NarrateAnswer(Answer):
    scene: dict  # DESIGN §6 scene
    command: str  # route command of the scene (within command_lookahead_m)
    near_command: str  # the command the direction check reads (within supervisor_command_lookahead_m)
    narration: dict[str, Text]  # condition -> text


class Control(BaseModel):
    steer: float  # [-1, 1], CARLA sign (right +)
    throttle: float  # [0, 1]
    brake: float  # [0, 1]


class Supervisor(BaseModel):
    takeover: bool  # the baseline drives this step (the control is then a brake unless the client has one)
    reason: str | None  # direction | stuck while it does
    new_intervention: bool  # this step started a takeover episode
    max_steer: float  # takeover limits for the client's baseline commands
    max_throttle: float


class ActAnswer(Answer):
    session: str
    step: int  # this session's step (0 = first request)
    command: str
    near_command: str
    text: Text  # the prompt the policy read (the config's condition)
    action_text: str  # the policy's output
    parsed: bool  # whether action_text parsed (when not, the last valid plan, or a brake, stands)
    waypoints: list[list[float]] | None  # ego frame (x forward, y left) [m]
    target_speed: float | None  # [m/s]
    control: Control
    source: str  # policy | baseline | ttc | unparseable
    supervisor: Supervisor | None  # None when use_supervisor is off


class HealthAnswer(Answer):
    status: Literal["ok"] = "ok"
    pldpo: str  # package version
    model: str  # model_path ("" for a factory policy)
    adapter: str  # adapter_dir ("" when none)
    policy: str  # the policy factory
    condition: str
    config_hash: str  # sha256 of the resolved agent config (YAML)
    batching: dict  # max_batch_size, batch_wait_ms, batches so far, mean batch size
    sessions: int


class RequestError(ValueError):
    """A bad request: HTTP ``status`` and one line naming the field."""

    def __init__(self, status: int, line: str):
        super().__init__(line)
        self.status = status


def _field_line(err: dict) -> str:
    loc = ".".join(str(p) for p in err.get("loc", ())) or "body"
    return f"{loc}: {err.get('msg', 'invalid')}"


def parse_body(body: bytes, model: type[Strict]) -> Any:
    """The validated request of ``body``, or a :class:`RequestError` (400: not JSON / version, 422: a field)."""
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RequestError(400, f"body: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise RequestError(400, f"body: must be a JSON object, got {type(data).__name__}")
    if "version" not in data:
        raise RequestError(400, f"version: missing (this server speaks version {API_VERSION})")
    if data["version"] != API_VERSION:
        raise RequestError(400, f"version: unknown version {data['version']!r} (this server speaks {API_VERSION})")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise RequestError(422, _field_line(exc.errors()[0])) from None


def json_schemas() -> dict:
    """The JSON schema of every request and answer body (served at ``/schemas``)."""
    models = {"narrate_request": NarrateRequest, "act_request": ActRequest, "narrate_answer": NarrateAnswer,
              "act_answer": ActAnswer, "health_answer": HealthAnswer, "error_answer": ErrorAnswer}
    return {"version": API_VERSION, **{name: m.model_json_schema() for name, m in models.items()}}
