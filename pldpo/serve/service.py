"""The service behind the HTTP layer: snapshot -> scene -> text, and the supervised policy per vehicle.

One :class:`PolicyService` holds the model (behind a :class:`~pldpo.serve.batcher.MicroBatcher`)
and one :class:`~pldpo.carla_agent.PlanFollower` per session id (a vehicle: its PID, Simplex
switch and TTC monitor keep state between steps). The snapshot becomes a scene with
``data_gen.carla_bridge.snapshot.scene_from_snapshot`` -- the conversion ``extract_scene`` uses
-- and is rendered and answered as the in-process agent does (``pldpo.carla_agent``).
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from collections.abc import Callable

import yaml

from data_gen.carla_bridge.snapshot import route_command, route_points, scene_from_snapshot
from data_gen.narration import NoiseConfig, render
from pldpo import __version__
from pldpo.carla_agent import (
    DEFAULT_POLICY,
    CarlaAgentConfig,
    PlanFollower,
    pldpo_text_generator,
    prompt_for,
    resolve_factory,
)
from pldpo.serve.batcher import MicroBatcher
from pldpo.serve.schemas import (
    ActAnswer,
    ActRequest,
    HealthAnswer,
    NarrateAnswer,
    NarrateRequest,
    RequestError,
)
from pldpo_core.config import to_dict

__all__ = ["PolicyService", "config_hash", "policy_generator"]


def policy_generator(cfg: CarlaAgentConfig) -> Callable[[list[str]], list[str]]:
    """The batch text generator of the config's policy (loaded once).

    The default policy is the pldpo checkpoint (``model_path`` + ``adapter_dir``) batched up to
    ``serve.max_batch_size``; a factory's policy is called once per prompt unless it has a
    ``batch(prompts) -> texts`` method.
    """
    if cfg.policy_input != "text":
        raise ValueError(f"pldpo serve serves text policies: policy_input must be text, got {cfg.policy_input!r}")
    if cfg.policy == DEFAULT_POLICY:
        return pldpo_text_generator(cfg, cfg.serve.max_batch_size)
    policy = resolve_factory(cfg.policy)(cfg)
    batch = getattr(policy, "batch", None)
    return batch if callable(batch) else (lambda prompts: [policy(p) for p in prompts])


def config_hash(cfg: CarlaAgentConfig) -> str:
    """sha256 of the resolved config as sorted YAML (the same config gives the same hash)."""
    return hashlib.sha256(yaml.safe_dump(to_dict(cfg), sort_keys=True).encode()).hexdigest()


class Session:
    """One served vehicle: its plan follower and step counter."""

    def __init__(self, cfg: CarlaAgentConfig):
        self.follower = PlanFollower(cfg)
        self.step = -1


class PolicyService:
    """``narrate`` / ``act`` / ``health`` of ``pldpo serve`` (``generate(prompts) -> texts`` is the model)."""

    def __init__(self, cfg: CarlaAgentConfig, generate: Callable[[list[str]], list[str]]):
        self.config = cfg
        s = cfg.serve
        self.batcher = MicroBatcher(generate, s.max_batch_size, s.batch_wait_ms / 1000.0)
        self.sessions: OrderedDict[str, Session] = OrderedDict()
        self.hash = config_hash(cfg)
        self.started = time.time()

    # ------------------------------------------------------------ shared steps
    def _scene(self, snapshot: dict) -> tuple[dict, str, str]:
        """(scene, command, near command) of a snapshot; a snapshot that cannot become a scene is a 422."""
        cfg = self.config
        try:
            points = route_points(snapshot)
            ego = snapshot["ego"]
            command = snapshot.get("command") or route_command(points, ego["x"], ego["y"], cfg.command_lookahead_m)
            near = route_command(points, ego["x"], ego["y"], cfg.supervisor_command_lookahead_m)
            scene = scene_from_snapshot(snapshot, command, cfg.extract)
        except ValueError as exc:
            raise RequestError(422, f"snapshot: {exc}") from None
        # a fixed command (no route) is both the narrated and the checked command
        return scene, scene["command"], scene["command"] if snapshot.get("command") else near

    def _session(self, name: str) -> Session:
        session = self.sessions.pop(name, None) or Session(self.config)
        self.sessions[name] = session  # most recently used last
        while len(self.sessions) > self.config.serve.max_sessions:
            self.sessions.popitem(last=False)
        return session

    # ------------------------------------------------------------ endpoints
    def narrate(self, req: NarrateRequest) -> dict:
        scene, command, near = self._scene(req.snapshot.model_dump())
        noise = NoiseConfig(**req.noise.model_dump()) if req.noise is not None else self.config.noise
        problems = noise.check()
        if problems:
            raise RequestError(422, f"noise: {'; '.join(problems)}")
        texts = {}
        for condition in req.conditions or [self.config.condition]:
            n = render(scene, condition, noise=None if noise.is_identity else noise, seed=req.seed)
            texts[condition] = {"text": n.text, "instruction": n.instruction, "notice": n.notice}
        return NarrateAnswer(scene=scene, command=command, near_command=near, narration=texts).model_dump()

    async def act(self, req: ActRequest) -> dict:
        """One control step of the request's session (raises ModelError when the model fails)."""
        scene, command, near = self._scene(req.snapshot.model_dump())
        session = self._session(req.session)
        session.step += 1
        prompt = prompt_for(scene, self.config, session.step)
        action = await self.batcher.submit(prompt.text)
        follower = session.follower
        parsed = follower.accept(action) is None
        answer = {"session": req.session, "step": session.step, "command": command, "near_command": near,
                  "text": {"text": prompt.text, "instruction": prompt.instruction, "notice": prompt.notice},
                  "action_text": action, "parsed": parsed, "waypoints": None, "target_speed": None,
                  "supervisor": None}
        if follower.plan is None:  # nothing has parsed yet: brake
            answer.update(control={"steer": 0.0, "throttle": 0.0, "brake": 1.0}, source="unparseable")
            return ActAnswer(**answer).model_dump()
        out = follower.control(scene, near, baseline=lambda: (0.0, 0.0, 1.0))  # the client's baseline, if any
        waypoints, target_speed, _ = follower.plan
        answer.update(waypoints=[list(p) for p in waypoints] if waypoints else None, target_speed=target_speed,
                      control={"steer": out.steer, "throttle": out.throttle, "brake": out.brake}, source=out.source)
        if follower.supervisor is not None:
            sup = follower.supervisor
            answer["supervisor"] = {"takeover": out.takeover, "reason": out.reason,
                                    "new_intervention": any(r[0] == "supervisor" for r in out.reasons),
                                    "max_steer": sup.takeover_max_steer, "max_throttle": sup.takeover_max_throttle}
        return ActAnswer(**answer).model_dump()

    def health(self) -> dict:
        cfg, b = self.config, self.batcher
        return HealthAnswer(pldpo=__version__, model=cfg.model_path, adapter=cfg.adapter_dir, policy=cfg.policy,
                            condition=cfg.condition, config_hash=self.hash, sessions=len(self.sessions),
                            batching={"max_batch_size": b.max_batch, "batch_wait_ms": 1000.0 * b.wait_s,
                                      "batches": b.batches, "mean_batch_size": round(b.mean_batch, 3)}).model_dump()
