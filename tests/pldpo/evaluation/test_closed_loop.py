"""Closed-loop routes: suite config, world physics and scoring, reference agents, policy path, safety."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from data_gen.schema.scene import validate_scene
from data_gen.sim import road
from data_gen.sim.scene_batch import STATIC
from pldpo.evaluation.agents import (
    ExpertAgent,
    IgnoreHazardsAgent,
    NoopAgent,
    PolicyAgent,
    ScriptedGenerator,
    StraightAgent,
)
from pldpo.evaluation.closed_loop import EvalSuite, RouteConfig, cut_routes, load_suite, make_drive, run_suite
from pldpo.evaluation.leaderboard import PENALTIES, summarize
from pldpo_core.config import ConfigError

ROOT = Path(__file__).resolve().parents[3]
PAPER16 = ROOT / "configs" / "eval" / "paper16.yaml"
STRAIGHT = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"


def short_suite(length: float = 150.0, **kw) -> EvalSuite:
    suite = load_suite(PAPER16)
    routes = [dataclasses.replace(r, length_m=length) for r in suite.routes]
    return dataclasses.replace(suite, routes=routes, **kw)


def test_paper16_loads_with_the_paper_weather_mix():
    suite = load_suite(PAPER16)
    assert len(suite.routes) == 16
    towns = [r.town for r in suite.routes]
    assert len(set(towns)) == 8 and all(towns.count(t) == 2 for t in set(towns))
    weather = [r.weather for r in suite.routes]
    assert {w: weather.count(w) for w in set(weather)} == {"night": 4, "rain": 5, "fog": 3, "clear": 4}
    assert all(200.0 <= r.length_m <= 500.0 for r in suite.routes)
    assert len({r.seed for r in suite.routes}) == 16
    assert suite.policy_period_steps == 10


def test_suite_check_reports_every_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("repetitions: 0\nroutes:\n  - {name: a, town: town99, weather: snow}\n  - {name: a}\n")
    with pytest.raises(ConfigError) as exc:
        load_suite(bad)
    text = str(exc.value)
    for needle in ("repetitions", "town99", "snow", "duplicate"):
        assert needle in text


def test_observation_is_a_valid_scene_and_renders():
    from data_gen.narration import render

    suite = short_suite(100.0)
    world = make_drive(suite, [(r, r.seed) for r in suite.routes[:4]])
    agent = ExpertAgent()
    agent.reset(world)
    phases = set()
    for t in range(400):
        if t % 25 == 0:
            for b in range(world.B):
                scene = world.observe(b)
                validate_scene(scene)
                phases.add(scene["road"]["phase"])
                for cond in ("template", "flat", "csn"):
                    assert render(scene, cond).text
        world.step(agent.controls(world))
        agent.after_step(world)
    assert {"road", "approach", "junction"} <= phases


def test_expert_high_and_noop_near_zero_on_short_routes():
    suite = short_suite(150.0)
    expert_results = run_suite(suite, ExpertAgent(), repetitions=1)
    expert = summarize(expert_results)
    noop_results = run_suite(suite, NoopAgent(), repetitions=1)
    noop = summarize(noop_results)
    assert min(r.ds for r in expert_results) >= 85.0, [(r.route, r.ds) for r in expert_results]
    assert noop["ds_mean"] <= 1.0 and all(r.termination == "blocked" for r in noop_results)
    assert expert["ds_ci_low"] <= expert["ds_mean"] <= expert["ds_ci_high"]


def test_straight_and_hazard_blind_agents_score_clearly_below_the_expert():
    """Going straight leaves the route at the first turn or curve; ignoring hazards collects infractions.

    300 m routes: the hazard-blind agent drives the expert's weather speed, so it must go far enough to
    meet the routes' pedestrians, lights and junction traffic."""
    suite = short_suite(300.0)
    expert = summarize(run_suite(suite, ExpertAgent(), repetitions=1))["ds_mean"]
    straight = run_suite(suite, StraightAgent(), repetitions=1)
    blind = run_suite(suite, IgnoreHazardsAgent(), repetitions=1)
    assert summarize(straight)["ds_mean"] < expert - 30.0
    assert summarize(blind)["ds_mean"] < expert - 20.0
    assert any(r.termination == "route_deviation" for r in straight)


def _lights_before(suite: EvalSuite, route: RouteConfig, before_m: float):
    rt = make_drive(suite, [(route, route.seed)]).routes[0]
    entry = rt.s0 + rt.l_a
    return int((rt.has_light & (entry < before_m)).sum()), int((rt.stop_sign & (entry < before_m)).sum())


def lit_route(suite: EvalSuite, before_m: float = 120.0) -> RouteConfig:
    """The first suite route with a traffic light before ``before_m``, with traffic removed."""
    for r in suite.routes:
        if _lights_before(suite, r, before_m)[0] > 0:
            return dataclasses.replace(r, vehicles_per_100m=0.0, oncoming_per_100m=0.0, pedestrians_per_100m=0.0,
                                       parked_per_100m=0.0)
    raise AssertionError("no route with an early traffic light")


def test_red_light_runner_loses_is_by_the_penalty():
    """All lights red, no traffic: the runner's IS is exactly 0.7^n (n lights crossed; 0.8 per stop sign
    it does not stop at); the expert waits."""
    suite = short_suite(150.0)
    route = dataclasses.replace(lit_route(suite), lights="red")
    suite = dataclasses.replace(suite, routes=[route], blocked_time_s=5.0)
    n_lights, n_signs = _lights_before(suite, route, route.length_m - 3.0)
    runner = run_suite(suite, ExpertAgent(ignore_lights=True), repetitions=1)[0]
    assert runner.termination == "completed" and runner.rc == 100.0
    reds = runner.infraction_counts()["red_light"]
    assert reds == n_lights >= 1
    assert runner.infraction_counts()["stop_sign"] == n_signs
    expected = PENALTIES["red_light"] ** reds * PENALTIES["stop_sign"] ** n_signs
    assert runner.is_ == pytest.approx(expected)
    assert runner.ds == pytest.approx(100.0 * expected)
    expert = run_suite(suite, ExpertAgent(), repetitions=1)[0]
    assert expert.infraction_counts()["red_light"] == 0 and expert.termination == "blocked" and expert.rc < 100.0


def test_red_light_runner_with_cycling_lights():
    """Cycling lights and traffic: every route's IS is the product of its penalties; some reds are run."""
    suite = short_suite(250.0)
    results = run_suite(suite, ExpertAgent(ignore_lights=True), repetitions=2)
    total_red = 0
    for r in results:
        counts = r.infraction_counts()
        total_red += counts["red_light"]
        expected = np.prod([PENALTIES[k] ** n for k, n in counts.items()]) * (1.0 - r.off_route_share)
        assert r.is_ == pytest.approx(expected)
    assert total_red >= 1
    expert = run_suite(suite, ExpertAgent(), repetitions=1)
    assert sum(r.infraction_counts()["red_light"] for r in expert) == 0


def test_blind_driver_collides_and_is_penalised():
    """An agent that ignores every hazard (the expert's route following, no leaders, crossers, lights)
    collects collisions, detected with the risk score's rectangles."""
    suite = short_suite(200.0)
    blind = run_suite(suite, IgnoreHazardsAgent(), repetitions=1)
    collisions = sum(n for r in blind for k, n in r.infraction_counts().items() if k.startswith("collision"))
    assert collisions >= 3
    assert summarize(blind)["is_mean"] < 0.9


def test_repetitions_use_distinct_seeds_and_are_reproducible():
    suite = short_suite(80.0)
    routes = [suite.routes[0].name, suite.routes[1].name]
    a = run_suite(suite, ExpertAgent(), repetitions=2, routes=routes)
    b = run_suite(suite, ExpertAgent(), repetitions=2, routes=routes, batch_size=1)
    assert [r.seed for r in a] == [suite.routes[0].seed, suite.routes[1].seed,
                                   suite.routes[0].seed + 1000, suite.routes[1].seed + 1000]
    assert [r.to_dict() for r in a] == [r.to_dict() for r in b]  # batching does not change results
    with pytest.raises(ValueError, match="unknown route"):
        run_suite(suite, ExpertAgent(), routes=["nope"])


def test_policy_unparseable_first_action_brakes_and_is_counted():
    suite = short_suite(80.0, blocked_time_s=3.0)
    gen = ScriptedGenerator("I would rather not drive today.")
    agent = PolicyAgent(gen, "template")
    res = run_suite(suite, agent, repetitions=1, routes=[suite.routes[0].name, suite.routes[1].name])
    for r in res:
        assert r.termination == "blocked" and r.rc == 0.0
        assert r.unparseable_actions == gen.calls  # every query failed, one per 10 steps
    assert gen.calls == int(np.ceil(res[0].steps / 10))


def test_policy_unparseable_action_after_a_valid_one_repeats_it():
    suite = short_suite(60.0)
    routes = [suite.routes[0].name, suite.routes[1].name]
    gen = ScriptedGenerator(STRAIGHT)
    gen.fn = lambda _p: STRAIGHT if gen.calls == 1 else "waypoints: (2.0,0.0) (4."  # only the first query parses
    held = run_suite(suite, PolicyAgent(gen, "template"), repetitions=1, routes=routes)
    always = run_suite(suite, PolicyAgent(ScriptedGenerator(STRAIGHT), "template"), repetitions=1, routes=routes)
    for h, a in zip(held, always):
        assert h.unparseable_actions == gen.calls - 1 > 0  # counted ...
        assert {**h.to_dict(), "unparseable_actions": 0} == a.to_dict()  # ... and driven as the repeated action


def test_policy_drives_from_its_action_text_batched():
    suite = short_suite(60.0)
    seen = []

    def fn(prompt: str) -> str:
        seen.append(prompt)
        return STRAIGHT

    gen = ScriptedGenerator(fn)
    runs = [r.name for r in suite.routes[:3]]
    res = run_suite(suite, PolicyAgent(gen, "csn"), repetitions=1, routes=runs)
    assert all(r.rc > 5.0 for r in res)  # it moved along the route
    assert all(r.unparseable_actions == 0 for r in res)
    assert len(seen) >= 3 * 2 and "[EGO]" in seen[0]  # csn text, one prompt per active run per query


def test_policy_conditions_change_the_prompt():
    suite = short_suite(60.0)
    route = [suite.routes[0].name]
    prompts = {}
    for cond in ("template", "flat", "csn", "csn+noise"):
        got = []
        run_suite(suite, PolicyAgent(ScriptedGenerator(lambda p, g=got: g.append(p) or STRAIGHT), cond),
                  repetitions=1, routes=route)
        prompts[cond] = got[0]
    assert len(set(prompts.values())) >= 3
    with pytest.raises(ValueError, match="condition"):
        PolicyAgent(ScriptedGenerator(STRAIGHT), "poetry")


def test_semantic_supervisor_takes_over_before_turns():
    """Straight-only waypoints: φ1 fires before junctions with a turn command; each episode is logged."""
    suite = short_suite(250.0)
    log: list = []
    res = run_suite(suite, PolicyAgent(ScriptedGenerator(STRAIGHT), "template"), repetitions=1, safety="semantic",
                    log=log)
    reasons = [iv["reason"] for run in log for iv in run["interventions"]]
    assert "direction" in reasons
    assert sum(r.interventions for r in res) == len(reasons)
    assert all(iv["steps"] >= 20 or iv["step"] + iv["steps"] >= r.steps
               for run, r in zip(log, res) for iv in run["interventions"])
    with pytest.raises(ValueError, match="waypoints"):
        run_suite(suite, ExpertAgent(), safety="semantic", routes=[suite.routes[0].name])


def test_ttc_monitor_in_the_loop_logs_interventions():
    suite = short_suite(200.0)
    fast = "waypoints: (4.0,0.0) (8.0,0.0) (12.0,0.0) (16.0,0.0) (20.0,0.0) speed: 8.0"
    plain = run_suite(suite, PolicyAgent(ScriptedGenerator(fast), "template"), repetitions=1)
    ttc = run_suite(suite, PolicyAgent(ScriptedGenerator(fast), "template"), repetitions=1, safety="ttc")
    assert sum(r.interventions for r in ttc) >= 1

    def hits(results):
        return sum(r.infraction_counts()["collision_vehicle"] + r.infraction_counts()["collision_pedestrian"]
                   for r in results)

    assert hits(ttc) <= hits(plain)


def test_policy_with_a_real_tiny_model(tiny_model_dir):
    """The LM path end to end: greedy generation, parsing (or braking), scoring; a few queries only."""
    from pldpo.evaluation.agents import LMGenerator
    from pldpo.policy import load_policy

    model, tok = load_policy(str(tiny_model_dir))
    gen = LMGenerator(model, tok, use_adapter=False, max_new_tokens=48)
    texts = gen(["[EGO] speed 20 km/h. Go straight.", "Turn left at the junction."])
    assert len(texts) == 2 and all(isinstance(t, str) for t in texts)
    suite = short_suite(30.0, blocked_time_s=1.0, timeout_min_speed=0.5)
    res = run_suite(suite, PolicyAgent(gen, "csn"), repetitions=1, routes=[suite.routes[0].name])
    assert res[0].steps >= 10 and 0.0 <= res[0].ds <= 100.0


@pytest.mark.parametrize("obstacle_s", [12.0, 30.0, 45.0])
def test_expert_stops_before_an_obstacle_in_its_lane(obstacle_s):
    """Physics: an obstacle placed in the ego lane is never hit; the expert waits behind it (blocked)."""
    suite = short_suite(100.0, blocked_time_s=4.0)
    route = dataclasses.replace(suite.routes[6], vehicles_per_100m=0.0, oncoming_per_100m=0.0,
                                pedestrians_per_100m=0.0, parked_per_100m=0.0, lights="cycle")
    world = make_drive(dataclasses.replace(suite, routes=[route]), [(route, 0)])
    sc, st = world.world.scenes, world.world.state
    sc.kind[0, :] = -1  # no cross traffic either
    x, y, th = (float(v[0]) for v in sc.route_path().pose(np.array([obstacle_s])))
    assert obstacle_s < float(sc.l_a[0]) and road.LANE_WIDTH > 0
    sc.kind[0, 0], sc.alength[0, 0], sc.awidth[0, 0] = STATIC, 4.2, 1.8
    st.ax[0, 0, 0], st.ay[0, 0, 0], st.ayaw[0, 0, 0], st.av[0, 0, 0] = x, y, th, 0.0
    agent = ExpertAgent()
    agent.reset(world)
    while not world.done:
        world.step(agent.controls(world))
        agent.after_step(world)
    assert world.infractions(0) == []
    assert world.termination[0] == "blocked"
    assert obstacle_s - 12.0 < world.route_s[0] < obstacle_s - 0.5 * (4.6 + 4.2) - 2.0  # stopped a few metres behind it


def test_route_pictures_are_written_per_run(tmp_path):
    """--plot: one PNG per route run, with the drive's infractions marked."""
    from pldpo.evaluation.route_plot import write_route_plots

    suite = short_suite(120.0)
    drives: list = []
    res = run_suite(suite, IgnoreHazardsAgent(), repetitions=1, routes=[r.name for r in suite.routes[:2]], drives=drives)
    paths = write_route_plots(drives, tmp_path, prefix="blind")
    assert len(paths) == len(res) == 2 and all(p.stat().st_size > 10_000 for p in paths)
    assert paths[0].name == f"blind-{res[0].route}-s{res[0].seed}.png"


def test_cli_plot_writes_the_route_pictures(tmp_path):
    from pldpo.cli import main

    out = tmp_path / "blind"
    rc = main(["evaluate", "closed-loop", "--suite", str(PAPER16), "--agent", "ignore_hazards", "--repetitions", "1",
               "--routes", "r00-town01,r02-town02", "blocked_time_s=10", "--plot", "--no-plots",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    assert sorted(p.name for p in (out / "routes").glob("*.png")) == [
        "ignore_hazards-r00-town01-s1000.png", "ignore_hazards-r02-town02-s1002.png"]


def test_a_vision_generator_receives_the_scene_of_every_prompt():
    """A generator with ``wants_scenes`` (e.g. pldpo.training.vision.VisionLMGenerator) is called with the observed scenes."""
    suite = short_suite(40.0)
    calls = []

    class SceneGenerator:
        wants_scenes = True

        def __call__(self, prompts, *, scenes):
            calls.append((len(prompts), [s["ego"]["speed"] for s in scenes]))
            return [STRAIGHT] * len(prompts)

    res = run_suite(suite, PolicyAgent(SceneGenerator(), "csn"), repetitions=1, routes=[suite.routes[0].name])
    assert res[0].unparseable_actions == 0 and calls
    assert all(n == len(speeds) for n, speeds in calls)


def test_cut_routes_copies_and_caps_every_route():
    suite = load_suite(PAPER16)
    cut = cut_routes(suite, 100.0)
    assert [r.length_m for r in cut.routes] == [min(r.length_m, 100.0) for r in suite.routes]
    assert max(r.length_m for r in suite.routes) > 100.0  # the original suite is left as it was
    assert cut_routes(suite, None) is suite
    with pytest.raises(ValueError, match="route length"):
        cut_routes(suite, 5.0)
