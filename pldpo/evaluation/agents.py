"""Agents that drive a :class:`data_gen.sim.route_drive.RouteDrive`, and the text generators of the policy.

    from pldpo.evaluation.agents import ExpertAgent, LMGenerator, PolicyAgent
    agent = PolicyAgent(LMGenerator(model, tok), "csn")     # or ExpertAgent(), NoopAgent(), ...

An agent has ``reset(drive)``, ``controls(drive) -> (B, 3)`` [steer (left +), throttle,
brake] and optionally ``after_step(drive)``; ``pldpo.evaluation.closed_loop.run_suite`` drives it.

**Agents.** :class:`ExpertAgent` is the one expert (``data_gen.sim.world.ExpertDriver``: the
data generator's chosen-action planner ``data_gen.sim.expert.plan``, re-planned every 0.5 s and
tracked by the waypoint tracker); ``conservative=True`` is the supervisor's baseline (40 %
lower speed), ``ignore_lights=True`` a scripted red-light runner for tests.
:class:`IgnoreHazardsAgent` is the expert planning as if no leader, crosser or light existed
(the ``ignore_hazard`` perturbation family, driven closed loop); :class:`StraightAgent`
keeps its heading at a constant speed; :class:`NoopAgent` never moves (lower reference).
:class:`PolicyAgent` is a text generator: prompt from the current observation rendered in
the chosen text condition, greedy action text, parsed by ``data_gen.schema.actions.parse_action``
into waypoints + target speed, tracked by the same waypoint tracker; an unparseable action is
counted and the run repeats its last valid action from where it stands (it brakes only when it has
none yet), so a failed query meets the consequences of the plan it leaves in force instead of a
free stop. The policy is queried every
``policy_period_s`` (0.5 s = 10 physics steps, the waypoint spacing): one generator call per query for
all runs (``pldpo.evaluation.closed_loop.run_lanes`` also joins the queries of every configuration that
shares the generator: ``pending`` / ``feed``).

**Text generators** (``list[str] -> list[str]``, one action text per prompt):
:class:`LMGenerator` (greedy decoding of a causal LM, adapter on or off) and
:class:`ScriptedGenerator` (a fake model for tests).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from data_gen.narration import NoiseConfig, render
from data_gen.schema.actions import NUM_WAYPOINTS, parse_action
from data_gen.schema.vocab import PROMPT_CONDITIONS, VISION_ONLY
from data_gen.sim.expert import expert_modifiers
from data_gen.sim.simulator import Tracker, controls_of
from data_gen.sim.world import ExpertDriver
from pldpo.policy import generate_texts
from pldpo.training.vision import VISION_ONLY_PROMPT

__all__ = ["ExpertAgent", "IgnoreHazardsAgent", "StraightAgent", "NoopAgent", "PolicyAgent", "ScriptedGenerator",
           "LMGenerator", "call_generator"]

# ---------------------------------------------------------------- constants
CONSERVATIVE_SPEED = 0.6  # [-] baseline controller's speed factor (40 % lower, DESIGN §9)
STRAIGHT_SPEED = 0.9  # [-] the straight agent's speed as a share of the speed limit
STRAIGHT_GAIN = 1.0  # [1/s] its speed controller: a = gain (v_target − v)
#: perception noise of the csn+noise condition unless given: σ 1 m, speed ±10 %, 10 % of actors missed
DEFAULT_NOISE = NoiseConfig(distance_sigma_m=1.0, speed_noise_pct=10.0, miss_rate=0.1)


# ---------------------------------------------------------------- agents
class ExpertAgent:
    """The one rule-based expert driving the routes (upper reference and Simplex baseline, module doc)."""

    name = "expert"

    def __init__(self, conservative: bool = False, ignore_lights: bool = False, ignore_hazards: bool = False):
        self.conservative, self.ignore_lights, self.ignore_hazards = conservative, ignore_lights, ignore_hazards

    def _mods(self, b: int):
        mods = expert_modifiers((b, 1))
        if self.conservative:
            mods.speed_scale = np.full((b, 1), CONSERVATIVE_SPEED)
        if self.ignore_lights:
            mods.ignore_lights = np.ones((b, 1), bool)
        if self.ignore_hazards:
            mods.ignore_hazards = np.ones((b, 1), bool)
        return mods

    def reset(self, drive) -> None:
        self.driver = ExpertDriver(self._mods(drive.B))
        self._old = None

    def controls(self, drive) -> np.ndarray:
        st = drive.world.state
        accel, steer = self.driver.controls(drive.world.scenes, st)
        self._old = st
        return controls_of(accel, steer, drive.world.scenes)[:, 0]

    def after_step(self, drive) -> None:
        if self._old is not None:
            self.driver.advance(self._old, drive.world.state)


class IgnoreHazardsAgent(ExpertAgent):
    """The expert's route following and speed envelope, blind to leaders, crossers and lights."""

    name = "ignore_hazards"

    def __init__(self):
        super().__init__(ignore_hazards=True)


class StraightAgent:
    """Keeps its heading (no steering) at STRAIGHT_SPEED × the speed limit."""

    name = "straight"

    def reset(self, drive) -> None:
        pass

    def controls(self, drive) -> np.ndarray:
        v_target = STRAIGHT_SPEED * drive.world.scenes.speed_limit
        accel = STRAIGHT_GAIN * (v_target - drive.ev)
        return controls_of(accel[:, None], np.zeros((drive.B, 1)), drive.world.scenes)[:, 0]


class NoopAgent:
    """Lower reference: brakes forever (blocked after ``blocked_time_s``, RC ≈ 0)."""

    name = "noop"

    def reset(self, drive) -> None:
        pass

    def controls(self, drive) -> np.ndarray:
        out = np.zeros((drive.B, 3))
        out[:, 2] = 1.0
        return out


TextGenerator = Callable[[list[str]], list[str]]


def call_generator(generator: TextGenerator, prompts: list[str], scenes: list) -> list[str]:
    """One text per prompt from ``generator``; a vision policy's generator (``wants_scenes``) also gets the scenes
    the prompts were rendered from (its BEV prefix). A wrong number of texts is a ValueError."""
    if not prompts:
        return []
    texts = generator(prompts, scenes=scenes) if getattr(generator, "wants_scenes", False) else generator(prompts)
    if len(texts) != len(prompts):
        raise ValueError(f"generator returned {len(texts)} texts for {len(prompts)} prompts")
    return list(texts)


class ScriptedGenerator:
    """A fake model for tests: returns ``fn(prompt)`` (or a fixed text) for every prompt."""

    def __init__(self, text_or_fn: str | Callable[[str], str]):
        self.fn = text_or_fn if callable(text_or_fn) else (lambda _p, t=text_or_fn: t)
        self.calls = 0

    def __call__(self, prompts: list[str]) -> list[str]:
        self.calls += 1
        return [self.fn(p) for p in prompts]


class LMGenerator:
    """Greedy action text from a causal LM, batched (left padding), adapter on or off.

    The prompt is tokenised exactly like training and cut from the left to ``max_prompt_tokens``;
    generation stops at EOS or after ``max_new_tokens`` (a waypoint action is about 70 tokens with
    the number-aware tokenizer). One implementation: ``pldpo.policy.generate_texts``
    (``decoder`` fast | hf, ``batch_size`` None = its default for the decoder).
    """

    def __init__(self, model, tokenizer, *, use_adapter: bool = True, max_new_tokens: int = 96,
                 max_prompt_tokens: int = 768, use_chat_template: bool = False, batch_size: int | None = None,
                 decoder: str = "fast"):
        self.model, self.tokenizer = model, tokenizer
        self.use_adapter = use_adapter
        self.max_new_tokens, self.max_prompt_tokens = max_new_tokens, max_prompt_tokens
        self.use_chat_template = use_chat_template
        self.batch_size, self.decoder = batch_size, decoder

    def __call__(self, prompts: list[str]) -> list[str]:

        return generate_texts(self.model, self.tokenizer, prompts, max_new_tokens=self.max_new_tokens,
                              max_prompt_tokens=self.max_prompt_tokens, use_chat_template=self.use_chat_template,
                              batch_size=self.batch_size, use_adapter=self.use_adapter, decoder=self.decoder)


class PolicyAgent:
    """A text-generating policy driving from its action text (see the module doc).

    ``condition``: template | flat | csn | csn+noise (``noise`` = the perception noise used
    for ``csn+noise``) | vision_only (no scene text: every prompt is ``pldpo.training.vision.VISION_ONLY_PROMPT``;
    needs a generator that sees the scenes, ``pldpo.training.vision.VisionLMGenerator``). Every ``period`` steps the runs' observations are rendered, the
    generator is called once for all active runs, each text is parsed (waypoints format) and
    tracked with ``data_gen.sim.simulator.Tracker``; an unparseable text is counted in ``unparseable``
    and the run repeats its last valid action, issued again from its current pose (full brake until
    the next query when no text of the run has parsed yet).
    """

    name = "policy"

    def __init__(self, generator: TextGenerator, condition: str = "csn", noise=None, period: int | None = None):
        if condition == VISION_ONLY and not getattr(generator, "wants_scenes", False):
            raise ValueError(f"condition {VISION_ONLY!r} gives the policy no scene text, only its visual prefix: it "
                             f"needs a vision policy's generator (pldpo.training.vision.VisionLMGenerator)")
        if condition not in (*PROMPT_CONDITIONS, VISION_ONLY):
            raise ValueError(f"unknown text condition {condition!r} ({', '.join(PROMPT_CONDITIONS)}, {VISION_ONLY})")
        base = condition.removesuffix("+noise")
        if condition.endswith("+noise") and noise is None:

            noise = DEFAULT_NOISE
        self.generator, self.condition, self.base_condition = generator, condition, base
        self.noise = noise if condition.endswith("+noise") else None
        self.period = period
        self.last_texts: list[str] = []

    def reset(self, world) -> None:
        self.period_steps = self.period or getattr(world, "policy_period_steps", 10)
        self.unparseable = np.zeros(world.B, dtype=np.int64)
        self.queries = 0
        self.tracker: Tracker | None = None
        self.braking = np.ones(world.B, dtype=bool)
        self.last_action = np.zeros((world.B, 2 * NUM_WAYPOINTS + 1))  # the last action that parsed, per run
        self.waypoints = [[(0.0, 0.0)] * NUM_WAYPOINTS for _ in range(world.B)]  # ego frame at the query
        self._step = 0
        self._asked = self._fed = None  # a query's prompts and texts fed from outside

    def _prompts(self, world):
        """(active runs, prompts, scenes) of a query: each active run's observation rendered in the condition."""

        active = np.nonzero(world.active)[0]
        prompts = []
        scenes = world.observe_all(active) if len(active) else []
        for b, scene in zip(active, scenes):
            key = f"{world.runs[b][0].name}/{world.runs[b][1]}/{self.queries}"
            prompts.append(VISION_ONLY_PROMPT if self.condition == VISION_ONLY
                           else render(scene, self.base_condition, noise=self.noise, seed=key).text)
        return active, prompts, scenes

    def pending(self, world):
        """(prompts, scenes) when this step queries the policy, else None; the caller generates the texts
        (possibly batched with other agents') and hands them back with :meth:`feed` before :meth:`controls`."""
        if self._step % self.period_steps:
            return None
        self._asked = self._prompts(world)
        return self._asked[1], self._asked[2]

    def feed(self, world, texts: list[str]) -> None:
        """The texts of the prompts :meth:`pending` returned, in order."""
        if self._asked is None or len(texts) != len(self._asked[1]):
            raise ValueError(f"feed got {len(texts)} texts for {0 if self._asked is None else len(self._asked[1])} "
                             f"pending prompts")
        self._fed = texts

    def _query(self, world) -> None:
        if self._fed is None:  # driven alone: ask the generator here
            active, prompts, scenes = self._prompts(world)
            texts = call_generator(self.generator, prompts, scenes)
        else:
            (active, _, _), texts = self._asked, self._fed
        self._asked = self._fed = None
        self.last_texts = texts
        actions = np.zeros((world.B, 1, 2 * NUM_WAYPOINTS + 1))
        for b, text in zip(active, texts):
            try:
                a = parse_action(text, "waypoints")
                self.braking[b] = False
                self.last_action[b] = a
            except ValueError:
                self.unparseable[b] += 1
                if self.braking[b]:  # nothing has parsed yet: stand still
                    continue
                a = self.last_action[b]
            actions[b, 0] = a
            self.waypoints[b] = [(float(a[2 * k]), float(a[2 * k + 1])) for k in range(NUM_WAYPOINTS)]
        self.tracker = Tracker.from_actions(actions, world.world.state)
        self.queries += 1

    def controls(self, world) -> np.ndarray:
        if self._step % self.period_steps == 0:
            self._query(world)
        self._step += 1
        st = world.world.state
        accel, steer = self.tracker.controls(st)
        out = controls_of(accel, steer, world.world.scenes)[:, 0]
        out[self.braking] = (0.0, 0.0, 1.0)
        self._last_state = st
        return out

    def after_step(self, world) -> None:
        self.tracker.advance(self._last_state, world.world.state)
