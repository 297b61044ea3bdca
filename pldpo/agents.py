"""Agents that drive a :class:`pldpo.route_world.RouteWorld`, and the text generators of the policy.

    from pldpo.agents import ExpertAgent, LMGenerator, PolicyAgent
    agent = PolicyAgent(LMGenerator(model, tok), "csn")     # or ExpertAgent(), NoopAgent()

An agent has ``reset(world)``, ``controls(world) -> (B, 3)`` [steer (left +), throttle,
brake] and optionally ``after_step(world)``; ``pldpo.closed_loop.run_suite`` drives it.

**Agents.** :class:`ExpertAgent` (rule-based upper reference: IDM along the route with
every hazard as a leader, pure pursuit on the centre line; ``conservative=True`` is the
supervisor's baseline: 5 m gap, 40 % lower speed, no lane changes), :class:`NoopAgent`
(lower reference: never moves), :class:`PolicyAgent` (a text generator: prompt from the
current observation rendered in the chosen text condition, greedy action text, parsed by
``data_gen.actions.parse_action`` into waypoints + target speed, tracked by the simulator's
waypoint tracker — PD on the waypoint timing + pure pursuit; an unparseable action brakes
until the next query and is counted). The policy is queried every ``policy_period_s``
(0.5 s = 10 physics steps, the waypoint spacing) rather than every 50 ms: one batched
``generate`` per query for all runs keeps the CPU cost at 1/10.

**Text generators** (``list[str] -> list[str]``, one action text per prompt):
:class:`LMGenerator` (greedy decoding of a causal LM, adapter on or off) and
:class:`ScriptedGenerator` (a fake model for tests).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from data_gen.actions import NUM_WAYPOINTS, parse_action
from data_gen.scenario import A_LAT_COMFORT
from data_gen.scene_batch import EGO_LENGTH, RED, YELLOW
from data_gen.simulator import LOOKAHEAD_MIN, LOOKAHEAD_TIME, WHEELBASE, Tracker, idm_accel
from pldpo.route_world import (
    CORRIDOR,
    EXPERT_ACCEL,
    EXPERT_BRAKE,
    LANE,
    PED_WAIT_MARGIN,
    PEDESTRIAN,
    RouteWorld,
    controls_from_accel,
)

__all__ = ["ExpertAgent", "NoopAgent", "PolicyAgent", "ScriptedGenerator", "LMGenerator"]

# ---------------------------------------------------------------- constants
# expert (route-level twin of data_gen.expert's IDM planner; accel / brake limits: pldpo.route_world)
EXPERT_TIME_GAP = 1.2  # [s]
EXPERT_GAP = 4.0  # [m] standstill gap to a leader / crosser
EXPERT_STOP_GAP = 1.0  # [m] standstill gap to a stop line
CONSERVATIVE_GAP = 5.0  # [m] baseline controller's gap (DESIGN §9)
CONSERVATIVE_SPEED = 0.6  # [-] baseline controller's speed factor (40 % lower)
CROSS_HORIZON = 4.0  # [s] a pedestrian entering the corridor within this is yielded to
LEADER_MATCH = 0.5 * LANE + 0.3  # [m] |d| of a leader in the ego lane
#: perception noise of the csn+noise condition unless given: σ 1 m, speed ±10 %, 10 % of actors missed
DEFAULT_NOISE = {"distance_sigma_m": 1.0, "speed_noise_pct": 10.0, "miss_rate": 0.1}


# ---------------------------------------------------------------- agents
class ExpertAgent:
    """Rule-based expert over the whole route (upper reference and Simplex baseline).

    Longitudinal: IDM (``data_gen.simulator.idm_accel``) towards v0 = min(speed limit, curve
    speed sqrt(a_lat/|κ|) over the next 25 m) with the nearest hazard as leader: a same-lane
    vehicle or obstacle, a pedestrian whose path enters the ego corridor within
    ``CROSS_HORIZON`` s and lies ahead within max(10, 3 v) + 10 m, a red stop line (or a
    yellow one that can still be taken at the comfortable deceleration). Lateral: pure
    pursuit on the route centre line, look-ahead max(4 m, 0.8 s · v).
    ``conservative``: gap 5 m, v0 × 0.6 (the supervisor's baseline); ``ignore_lights``: a
    scripted red-light runner for tests.
    """

    name = "expert"

    def __init__(self, conservative: bool = False, ignore_lights: bool = False):
        self.conservative = conservative
        self.ignore_lights = ignore_lights

    def reset(self, world: RouteWorld) -> None:
        pass

    def controls(self, world: RouteWorld) -> np.ndarray:
        w = world
        r = np.arange(w.B)
        v = w.ev
        # speed envelope: limit and curves over the next 25 m
        win = np.minimum(w.ei[:, None] + np.arange(0, 25)[None, :], (w.n - 1)[:, None])
        k_max = np.abs(np.take_along_axis(w.curv, win, 1)).max(axis=1)
        v0 = np.minimum(w.limit[r, w.ei], np.sqrt(A_LAT_COMFORT / np.maximum(k_max, 1e-6)))
        gap0 = EXPERT_GAP
        if self.conservative:
            v0, gap0 = v0 * CONSERVATIVE_SPEED, CONSERVATIVE_GAP
        rel = w.as_ - w.es[:, None]  # (B, A)
        alive = w.alive
        # leaders in the lane (same-lane traffic, obstacles in the lane)
        in_lane = alive & (w.kind != PEDESTRIAN) & (np.abs(w.ad - w.ed[:, None]) < LEADER_MATCH) & (rel > 0)
        gap = np.where(in_lane, rel - EGO_LENGTH, np.inf)  # bumper to bumper; IDM keeps min_gap = gap0
        vlead = np.where(in_lane, np.maximum(w.adir * w.av, 0.0), 0.0)
        # crossing pedestrians: inside the corridor now or within the horizon, ahead within range
        ped = alive & (w.kind == PEDESTRIAN)
        vd = np.where(w.walking, w.ped_vd * w.av_des, 0.0)
        d_rel = w.ad - w.ed[:, None]
        t_in = np.where(np.abs(d_rel) <= CORRIDOR, 0.0,
                        np.where(vd * d_rel < 0, (np.abs(d_rel) - CORRIDOR) / np.maximum(np.abs(vd), 1e-6), np.inf))
        t_out = np.where(vd * d_rel < 0, (np.abs(d_rel) + CORRIDOR) / np.maximum(np.abs(vd), 1e-6),
                         np.where(np.abs(d_rel) <= CORRIDOR, np.inf, -1.0))
        reach = np.maximum(10.0, 3.0 * v)[:, None] + 10.0
        # a crossing the ego already stands on is left by driving on (its pedestrian waits, see _actor_step)
        crossing = (ped & (t_in <= CROSS_HORIZON) & (t_out > 0) & (rel > 0.5 * EGO_LENGTH + PED_WAIT_MARGIN)
                    & (rel < reach))
        cross_gap = np.where(crossing, rel - 0.5 * EGO_LENGTH, np.inf)  # front bumper to the crossing line
        vlead = np.where(cross_gap < gap, 0.0, vlead)
        gap = np.minimum(gap, cross_gap)
        k = np.argmin(gap, axis=1)
        g = gap[r, k]
        vl = vlead[r, k]
        if not self.ignore_lights:
            light = w.light_state()
            line = w.j_s0 - w.es[:, None] - 0.5 * EGO_LENGTH  # (B, J)
            stoppable = (v ** 2 / (2.0 * EXPERT_BRAKE))[:, None] < line + 1.0
            stop = w.j_light & (line > -0.5) & ((light == RED) | ((light == YELLOW) & stoppable))
            lg = np.where(stop, line - EXPERT_STOP_GAP + gap0, np.inf).min(axis=1)
            use = lg < g
            g, vl = np.where(use, lg, g), np.where(use, 0.0, vl)
        g = np.maximum(g, 0.05)
        a = idm_accel(v, v0, g, np.where(np.isfinite(g), vl, v), accel=EXPERT_ACCEL, brake=EXPERT_BRAKE,
                      time_gap=EXPERT_TIME_GAP, min_gap=gap0)
        # lateral: pure pursuit on the centre line
        ld = np.maximum(LOOKAHEAD_MIN, LOOKAHEAD_TIME * v)
        tx, ty = w.centreline_point(w.es + ld)
        alpha = np.arctan2(ty - w.ey, tx - w.ex) - w.eyaw
        dist = np.maximum(np.hypot(tx - w.ex, ty - w.ey), 1.0)
        steer = np.arctan(2.0 * WHEELBASE * np.sin(alpha) / dist)
        return controls_from_accel(a, steer, w.mu)


class NoopAgent:
    """Lower reference: brakes forever (blocked after ``blocked_time_s``, RC ≈ 0)."""

    name = "noop"

    def reset(self, world: RouteWorld) -> None:
        pass

    def controls(self, world: RouteWorld) -> np.ndarray:
        out = np.zeros((world.B, 3))
        out[:, 2] = 1.0
        return out


TextGenerator = Callable[[list[str]], list[str]]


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

    The prompt is tokenised exactly like training (``pldpo.data.tokenize_prompt``: the
    tokenizer's special tokens, then the prompt), cut from the left to ``max_prompt_tokens``;
    generation stops at EOS or after ``max_new_tokens`` (an action is ~40 tokens).
    """

    def __init__(self, model, tokenizer, *, use_adapter: bool = True, max_new_tokens: int = 64,
                 max_prompt_tokens: int = 768, use_chat_template: bool = False, batch_size: int = 32):
        self.model, self.tokenizer = model, tokenizer
        self.use_adapter = use_adapter
        self.max_new_tokens, self.max_prompt_tokens = max_new_tokens, max_prompt_tokens
        self.use_chat_template = use_chat_template
        self.batch_size = batch_size

    def __call__(self, prompts: list[str]) -> list[str]:
        import contextlib

        import torch

        from pldpo.data import tokenize_prompt
        from pldpo.model import reference_mode

        tok = self.tokenizer
        pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        device = next(self.model.parameters()).device
        out_texts: list[str] = []
        ctx = contextlib.nullcontext() if self.use_adapter else reference_mode(self.model)
        with torch.no_grad(), ctx:
            for start in range(0, len(prompts), self.batch_size):
                chunk = prompts[start:start + self.batch_size]
                ids = []
                for p in chunk:
                    x, _ = tokenize_prompt(tok, p, use_chat_template=self.use_chat_template, protect_from=None)
                    if len(x) > self.max_prompt_tokens:
                        head = x[:1] if tok.bos_token_id is not None and x[0] == tok.bos_token_id else []
                        x = head + x[len(x) - (self.max_prompt_tokens - len(head)):]
                    ids.append(x)
                T = max(len(x) for x in ids)
                input_ids = torch.full((len(ids), T), pad, dtype=torch.long)
                attn = torch.zeros((len(ids), T), dtype=torch.long)
                for i, x in enumerate(ids):
                    input_ids[i, T - len(x):] = torch.tensor(x)
                    attn[i, T - len(x):] = 1
                gen = self.model.generate(input_ids=input_ids.to(device), attention_mask=attn.to(device),
                                          do_sample=False, max_new_tokens=self.max_new_tokens,
                                          pad_token_id=pad, eos_token_id=tok.eos_token_id,
                                          use_cache=True)  # training loads set config.use_cache=False
                out_texts += tok.batch_decode(gen[:, T:], skip_special_tokens=True)
        return [t.strip() for t in out_texts]


class PolicyAgent:
    """A text-generating policy driving from its action text (see the module doc).

    ``condition``: template | flat | csn | csn+noise (``noise`` = the perception noise used
    for ``csn+noise``). Every ``period`` steps the runs' observations are rendered, the
    generator is called once for all active runs, each text is parsed (waypoints format) and
    tracked with ``data_gen.simulator.Tracker``; an unparseable text brakes fully until the
    next query and is counted in ``unparseable``.
    """

    name = "policy"

    def __init__(self, generator: TextGenerator, condition: str = "csn", noise=None, period: int | None = None):
        from data_gen.narration import CONDITIONS

        base = condition.removesuffix("+noise")
        if base not in CONDITIONS:
            raise ValueError(f"unknown text condition {condition!r} (template, flat, csn, csn+noise)")
        if condition.endswith("+noise") and noise is None:
            from data_gen.narration import NoiseConfig

            noise = NoiseConfig(**DEFAULT_NOISE)
        self.generator, self.condition, self.base_condition = generator, condition, base
        self.noise = noise if condition.endswith("+noise") else None
        self.period = period
        self.last_texts: list[str] = []

    def reset(self, world: RouteWorld) -> None:
        self.period_steps = self.period or world.suite.policy_period_steps
        self.unparseable = np.zeros(world.B, dtype=np.int64)
        self.queries = 0
        self.tracker: Tracker | None = None
        self.braking = np.ones(world.B, dtype=bool)
        self.waypoints = [[(0.0, 0.0)] * NUM_WAYPOINTS for _ in range(world.B)]  # ego frame at the query
        self._step = 0

    def _query(self, world: RouteWorld) -> None:
        from data_gen.narration import render

        active = np.nonzero(world.active)[0]
        prompts = []
        for b in active:
            key = f"{world.runs[b][0].name}/{world.runs[b][1]}/{self.queries}"
            prompts.append(render(world.observe(int(b)), self.base_condition, noise=self.noise, seed=key).text)
        texts = self.generator(prompts) if prompts else []
        if len(texts) != len(prompts):
            raise ValueError(f"generator returned {len(texts)} texts for {len(prompts)} prompts")
        self.last_texts = texts
        actions = np.zeros((world.B, 1, 2 * NUM_WAYPOINTS + 1))
        for b, text in zip(active, texts):
            try:
                a = parse_action(text, "waypoints")
            except ValueError:
                self.unparseable[b] += 1
                self.braking[b] = True
                self.waypoints[b] = [(0.0, 0.0)] * NUM_WAYPOINTS
                continue
            self.braking[b] = False
            actions[b, 0] = a
            self.waypoints[b] = [(float(a[2 * k]), float(a[2 * k + 1])) for k in range(NUM_WAYPOINTS)]
        self.tracker = Tracker.from_actions(actions, world.state())
        self.queries += 1

    def controls(self, world: RouteWorld) -> np.ndarray:
        if self._step % self.period_steps == 0:
            self._query(world)
        self._step += 1
        st = world.state()
        accel, steer = self.tracker.controls(st)
        out = controls_from_accel(accel[:, 0], steer[:, 0], world.mu)
        out[self.braking] = (0.0, 0.0, 1.0)
        self._last_state = st
        return out

    def after_step(self, world: RouteWorld) -> None:
        self.tracker.advance(self._last_state, world.state())
