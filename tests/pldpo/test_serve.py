"""``pldpo serve`` and its standard-library client: parity with the in-process path, faults, a small load.

Every server here listens on a free loopback port in a background thread of the test process
(``ServerThread``); the CARLA world is the bridge's stand-ins on the junction test map.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import math
import re
import socket
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

carla = pytest.importorskip("carla")
pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from data_gen.carla_bridge import carla_client  # noqa: E402
from data_gen.carla_bridge.carla_client import (  # noqa: E402
    PLDPOServedAgent,
    ServedNarration,
    ServedPolicy,
    ServerUnavailable,
    snapshot_from_world,
)
from data_gen.carla_bridge.scene_extract import extract_scene  # noqa: E402
from data_gen.narration import CONDITIONS, render  # noqa: E402
from pldpo import cli  # noqa: E402
from pldpo.carla_agent import CarlaAgentConfig, PLDPOAgent, RouteCommands  # noqa: E402
from pldpo.serve.app import ServerThread, bind_socket  # noqa: E402
from pldpo.serve.latency import LatencyLog  # noqa: E402
from pldpo.serve.service import PolicyService  # noqa: E402

_spec = importlib.util.spec_from_file_location("carla_standins", Path(__file__).parents[1] / "data" / "carla_standins.py")
standins = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(standins)

CLIENT_FILE = Path(carla_client.__file__)
STRAIGHT = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"
LEFT = "waypoints: (2.0,0.1) (4.0,0.5) (6.0,1.3) (7.8,2.5) (9.0,4.0) speed: 3.0"


@pytest.fixture(scope="module")
def junction_map():
    return standins.load_map()


def route_plan():
    """Road 1 eastbound to the junction at x = 50, the left-turn arc, then road 5 north (as test_carla_agent)."""
    plan = [(carla.Transform(carla.Location(x=float(x), y=1.75)), "LANEFOLLOW") for x in range(0, 50, 2)]
    for k in range(1, 9):
        phi = math.radians(90 * k / 8)
        plan.append((carla.Transform(carla.Location(x=50 + 11.75 * math.sin(phi), y=-10 + 11.75 * math.cos(phi))),
                     "LEFT"))
    plan += [(carla.Transform(carla.Location(x=61.75, y=-10.0 - d)), "LANEFOLLOW") for d in range(2, 40, 2)]
    return plan


def busy_world(junction_map, x=20.0):
    """Ego on the approach with a pedestrian, a car, a bicycle, a cone, a red light with its stop line, rain."""
    stop_wp = junction_map.get_waypoint(carla.Location(x=48.0, y=1.75, z=0.0))
    light = standins.StandInTrafficLight(50, carla.TrafficLightState.Red, 3.2, [stop_wp])
    ego = standins.StandInVehicle(x=x, y=1.75, speed=5.0, yaw_rate_deg_s=-2.0, traffic_light=light)
    actors = [ego, light,
              standins.StandInActor(3, "walker.pedestrian.0001", x + 12.0, -0.25, vy=1.4),
              standins.StandInActor(7, "vehicle.audi.tt", x + 20.0, 1.75, vx=3.0),
              standins.StandInActor(8, "vehicle.diamondback.century", x + 8.0, 5.25, vx=4.0),
              standins.StandInActor(9, "static.prop.trafficcone01", x + 25.0, -1.75),
              standins.StandInActor(60, "traffic.stop", x + 20.0, 6.0)]
    weather = carla.WeatherParameters(precipitation=40.0, wetness=70.0, fog_density=5.0, sun_altitude_angle=20.0)
    return standins.StandInWorld(junction_map, actors, weather), ego


def scripted(texts_by_prompt):
    """A batch generator: ``texts_by_prompt(prompt) -> action text``; records each batch's size."""

    def generate(prompts):
        generate.batches.append(len(prompts))
        return [texts_by_prompt(p) for p in prompts]

    generate.batches = []
    return generate


def serve(generate, **cfg):
    cfg.setdefault("log_path", "unused.jsonl")
    service = PolicyService(CarlaAgentConfig(policy="tests:unused", **cfg), generate)
    return service, ServerThread(service, LatencyLog(None))


def post(url, path, raw: bytes):
    req = urllib.request.Request(url + path, data=raw, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


# ----------------------------------------------------------------------------- the client file
def test_client_file_is_python37_standard_library_only():
    source = CLIENT_FILE.read_text(encoding="utf-8")
    tree = ast.parse(source, feature_version=(3, 7))  # no walrus, positional-only parameters, match, ...
    allowed_outside = {"carla", "leaderboard", "srunner"}  # CARLA's own, imported only when present
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        for name in names:
            top = name.split(".")[0]
            assert top in sys.stdlib_module_names or top in allowed_outside, name
            assert top != "dataclasses", "the client keeps clear of dataclasses"
        if isinstance(node, ast.JoinedStr):  # f-string "=" (3.8+): {x=} / {x=!r} / {x=:.2f}
            segment = ast.get_source_segment(source, node) or ""
            assert not re.search(r"\{[^{}]*[^=!<>]=\s*(![rsa])?(:[^{}]*)?\}", segment), segment
    # the CARLA imports are guarded: the file imports where neither CARLA nor the leaderboard exists
    guarded = [n for n in tree.body if isinstance(n, ast.Try)]
    assert {a.name for t in guarded for n in t.body if isinstance(n, ast.Import) for a in n.names} == {"carla"}


# ----------------------------------------------------------------------------- one conversion
def test_served_scene_and_text_equal_scene_extract(junction_map):
    """The client's snapshot of the stand-in world, through /narrate, gives scene_extract's scene and texts.

    The route command: the served one comes from the route points the client sends; the
    in-process one from the agent's RouteCommands on the same plan (at x = 15 the turn is more
    than 30 m ahead: follow; at x = 35 it is within 30 m: left).
    """
    service, server = serve(scripted(lambda p: STRAIGHT))
    with server as url:
        client = ServedPolicy(url, timeout_s=5.0)
        commands = []
        for x in (15.0, 35.0):
            world, ego = busy_world(junction_map, x)
            route = carla_client.RoutePlan(route_plan())
            answer = client.narrate(snapshot_from_world(world, ego, junction_map, route.ahead(x, 1.75)),
                                    list(CONDITIONS))
            command, _ = RouteCommands.from_global_plan(route_plan()).step(x, 1.75)
            scene = extract_scene(world, ego, command, carla_map=junction_map)
            assert answer["version"] == 1
            assert answer["scene"] == scene and answer["command"] == command
            commands.append(command)
            for condition in CONDITIONS:
                n = render(scene, condition)
                assert answer["narration"][condition] == {"text": n.text, "instruction": n.instruction,
                                                          "notice": n.notice}, condition
        assert commands == ["follow", "left"]
        assert scene["signal"]["state"] == "red" and len(scene["actors"]) == 4  # the world was not empty
        fixed = client.narrate(snapshot_from_world(world, ego, junction_map, command="left"))
        assert fixed["command"] == fixed["near_command"] == "left"  # a fixed command is both


def test_served_agent_drives_like_the_in_process_agent(junction_map, tmp_path):
    """Parity: the same text policy in-process and behind the server gives the same controls every step.

    Both egos follow the in-process agent's controls (a kinematic bicycle, as test_carla_agent);
    the policy plans straight, then left once the narration says so, so the supervisor takes
    over near the junction (both sides use a stand-in baseline) and hands back.
    """

    def policy(prompt):
        return LEFT if "turn left" in prompt.lower() and "in 1" in prompt else STRAIGHT

    class Baseline:
        def run_step(self):
            return carla.VehicleControl(steer=-0.99, throttle=0.9, brake=0.0)

    cfg = CarlaAgentConfig(log_path=str(tmp_path / "iv.jsonl"))
    local = PLDPOAgent.from_config(cfg, policy=policy, baseline_factory=lambda *a: Baseline())
    local.set_global_plan([], route_plan())
    ego_a, ego_b = standins.StandInVehicle(x=20.0, y=1.75, speed=4.0), standins.StandInVehicle(x=20.0, y=1.75, speed=4.0)
    local.attach(standins.StandInWorld(junction_map, [ego_a]), ego_a, junction_map)
    service, server = serve(scripted(policy))
    sources = []
    with server as url:
        served = PLDPOServedAgent("")
        served.client = ServedPolicy(url, timeout_s=5.0, session="parity")
        served.baseline = Baseline()
        served.set_global_plan([], route_plan())
        served.attach(standins.StandInWorld(junction_map, [ego_b]), ego_b, junction_map)
        x, y, yaw, v, dt = 20.0, 1.75, 0.0, 4.0, 0.05
        for step in range(200):
            a, b = local.run_step({}, step * dt), served.run_step({}, step * dt)
            assert served.failures == 0, served.last_error
            assert (b.steer, b.throttle, b.brake) == pytest.approx((a.steer, a.throttle, a.brake), abs=1e-6), step
            assert served.last_answer["source"] == local.last["source"], step
            sources.append(local.last["source"])
            v = max(0.0, v + (3.5 * a.throttle - 8.0 * a.brake) * dt)
            yaw += math.degrees(v * math.tan(0.6 * a.steer) / 2.9 * dt)
            x, y = x + v * math.cos(math.radians(yaw)) * dt, y + v * math.sin(math.radians(yaw)) * dt
            ego_a.move(x, y, yaw, v)
            ego_b.move(x, y, yaw, v)
    assert "baseline" in sources and "policy" in sources


# ----------------------------------------------------------------------------- faults
def test_bad_requests_get_one_line_naming_the_field_and_the_server_keeps_serving(junction_map):
    world, ego = busy_world(junction_map)
    good = {"version": 1, "session": "s", "snapshot": snapshot_from_world(world, ego, junction_map, command="left")}
    missing = json.loads(json.dumps(good))
    del missing["snapshot"]["ego"]["vx"]
    service, server = serve(scripted(lambda p: STRAIGHT))
    with server as url:
        cases = [
            (b"{not json", 400, "body: not valid JSON"),
            (json.dumps({**good, "version": 2}).encode(), 400, "version: unknown version 2"),
            (json.dumps({k: v for k, v in good.items() if k != "version"}).encode(), 400, "version: missing"),
            (json.dumps(missing).encode(), 422, "snapshot.ego.vx: Field required"),
            (json.dumps(good).replace('"vx": 5.0', '"vx": NaN', 1).encode(), 422, "snapshot.ego.vx: "),
            (json.dumps({**good, "snapshot": {**good["snapshot"], "road": None}}).encode(), 422,
             "snapshot: no road waypoint near the ego"),
        ]
        for raw, status, line in cases:
            for path in ("/act", "/narrate"):
                got_status, body = post(url, path, raw)
                assert got_status == status, (path, line, body)
                assert body["version"] == 1 and body["error"].startswith(line) and "\n" not in body["error"]
        assert "finite" in post(url, "/act", cases[4][0])[1]["error"]
        assert post(url, "/act", json.dumps(good).encode())[0] == 200  # still serving
        assert ServedPolicy(url).health()["status"] == "ok"


def test_model_error_is_a_500_with_its_reason_and_the_server_stays_up(junction_map):
    state = {"fail": True}

    def generate(prompts):
        if state["fail"]:
            raise RuntimeError("CUDA out of memory (simulated)")
        return [STRAIGHT] * len(prompts)

    world, ego = busy_world(junction_map)
    snap = snapshot_from_world(world, ego, junction_map, command="follow")
    service, server = serve(generate)
    with server as url:
        client = ServedPolicy(url, timeout_s=5.0)
        with pytest.raises(ServerUnavailable, match=r"HTTP 500: model error: RuntimeError: CUDA out of memory"):
            client.act(snap)
        state["fail"] = False
        assert client.act(snap)["source"] == "policy"


def test_agent_brakes_when_the_server_is_slow_or_gone(junction_map, capsys):
    """A 0.2 s client timeout against a model taking 1 s, then no server at all: brake, never raise."""
    world, ego = busy_world(junction_map)

    def slow(prompts):
        time.sleep(1.0)
        return [STRAIGHT] * len(prompts)

    service, server = serve(slow)
    with server as url:
        agent = PLDPOServedAgent("")
        agent.client = ServedPolicy(url, timeout_s=0.2, session="slow")
        agent.attach(world, ego, junction_map)
        c = agent.run_step({}, 0.0)
        assert (c.steer, c.throttle, c.brake) == (0.0, 0.0, 1.0)
        assert agent.failures == 1 and "timed out" in agent.last_error
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    agent.client = ServedPolicy(f"http://127.0.0.1:{dead}", timeout_s=0.2)
    c = agent.run_step({}, 0.05)
    assert c.brake == 1.0 and agent.failures == 2 and "refused" in agent.last_error.lower()
    assert "pldpo agent: braking" in capsys.readouterr().err
    lmdrive = ServedNarration(route_plan(), url=f"http://127.0.0.1:{dead}", timeout_s=0.2)
    lmdrive.world, lmdrive.vehicle, lmdrive.carla_map = world, ego, junction_map
    assert lmdrive.lmdrive_text("Turn left at the next intersection.", "") == ("Turn left at the next intersection.", "")
    assert lmdrive.failures == 1


def test_served_narration_fills_lmdrive_slots(junction_map):
    """35 m along road 1 the left turn is within 30 m: LMDrive's slots get the template's turn and notice."""
    world, ego = busy_world(junction_map, 35.0)
    service, server = serve(scripted(lambda p: STRAIGHT))
    with server as url:
        lmdrive = ServedNarration(route_plan(), url=url, timeout_s=5.0, condition="template")
        lmdrive.world, lmdrive.vehicle, lmdrive.carla_map = world, ego, junction_map
        instruction, notice = lmdrive.lmdrive_text("fallback", "fallback")
    scene = extract_scene(world, ego, "left", carla_map=junction_map)
    assert "left" in instruction.lower() and notice
    n = render(scene, "template")
    assert (instruction, notice) == (n.instruction, n.notice) and lmdrive.failures == 0


def test_port_in_use_is_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match=f"cannot listen on 127.0.0.1:{port}"):
            bind_socket("127.0.0.1", port)
        cfg = tmp_path / "agent.yaml"
        cfg.write_text("condition: csn\n")
        assert cli.main(["serve", "--config", str(cfg), "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"pldpo serve: error: cannot listen on 127.0.0.1:{port}") and "\n" not in err


# ----------------------------------------------------------------------------- load
def test_small_load_with_the_tiny_model(junction_map, tiny_model_dir, tmp_path):
    """4 clients x 50 /act requests at once against the tiny embedded model: every answer 200, batched.

    Bounded: loopback only, 200 requests, each client's requests back to back (no pacing).
    """
    from pldpo.serve.service import policy_generator

    cfg = CarlaAgentConfig(model_path=str(tiny_model_dir), max_new_tokens=8, log_path=str(tmp_path / "iv.jsonl"))
    cfg.serve.latency_log = str(tmp_path / "latency.jsonl")
    service = PolicyService(cfg, policy_generator(cfg))
    latency = LatencyLog(cfg.serve.latency_log)
    snaps = []
    for i in range(4):
        world, ego = busy_world(junction_map, 15.0 + 5 * i)
        snaps.append(snapshot_from_world(world, ego, junction_map, command="left"))
    errors, counts = [], [0] * 4

    def drive(i, url):
        client = ServedPolicy(url, timeout_s=30.0, session=f"load-{i}")
        for _ in range(50):
            try:
                answer = client.act(snaps[i])
                assert answer["control"] and answer["action_text"] is not None
                counts[i] += 1
            except Exception as exc:  # collected, asserted below
                errors.append(repr(exc))

    with ServerThread(service, latency) as url:
        threads = [threading.Thread(target=drive, args=(i, url)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        health = ServedPolicy(url).health()
    assert errors == [] and counts == [50] * 4
    assert health["sessions"] == 4 and health["batching"]["mean_batch_size"] > 1.0  # queries were batched
    lines = [json.loads(line) for line in Path(cfg.serve.latency_log).read_text().splitlines()]
    acts = [r for r in lines if r.get("endpoint") == "/act"]
    assert len(acts) == 200 and all(r["status"] == 200 for r in acts)
    assert lines[-1]["event"] == "summary" and lines[-1]["endpoints"]["/act"]["requests"] == 200
