"""The CARLA Leaderboard agent with stand-in world/vehicle, a scripted policy and a stand-in BasicAgent.

Map: tests/data/carla_junction.xodr (real carla.Map). Route: road 1 lane −1 (CARLA y = 1.75)
eastbound to the junction at x = 50, the left-turn arc (radius 11.75 m, centre (50, −10)),
then road 5 northbound (CARLA −y).
"""

from __future__ import annotations

import enum
import importlib.util
import json
import math
import subprocess
import sys
import types
from pathlib import Path

import pytest

carla = pytest.importorskip("carla")

from data_gen.narration import render  # noqa: E402
from pldpo import carla_agent  # noqa: E402
from pldpo.carla_agent import (  # noqa: E402
    BaselineUnavailable,
    CarlaAgentConfig,
    PIDConfig,
    PLDPOAgent,
    RouteCommands,
    WaypointPID,
    action_to_plan,
)
from pldpo.safety import SupervisorConfig  # noqa: E402
from pldpo_core.config import ConfigError  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "carla_standins", Path(__file__).parents[1] / "data" / "carla_standins.py")
standins = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(standins)

STRAIGHT = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"
LEFT = "waypoints: (2.0,0.1) (4.0,0.5) (6.0,1.3) (7.8,2.5) (9.0,4.0) speed: 3.0"  # θ = atan2(−4, 9) = −24°
RIGHT = "waypoints: (2.0,-0.1) (4.0,-0.5) (6.0,-1.3) (7.8,-2.5) (9.0,-4.0) speed: 3.0"


class RoadOption(enum.IntEnum):  # the values of agents.navigation.local_planner.RoadOption
    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


def route_plan():
    plan = [(carla.Transform(carla.Location(x=float(x), y=1.75, z=0.0)), RoadOption.LANEFOLLOW)
            for x in range(0, 50, 2)]
    for k in range(1, 9):
        phi = math.radians(90 * k / 8)
        loc = carla.Location(x=50 + 11.75 * math.sin(phi), y=-10 + 11.75 * math.cos(phi), z=0.0)
        plan.append((carla.Transform(loc), RoadOption.LEFT))
    plan += [(carla.Transform(carla.Location(x=61.75, y=-10.0 - d, z=0.0)), RoadOption.LANEFOLLOW)
             for d in range(2, 40, 2)]
    return plan


class StandInBasicAgent:
    """Records the calls the agent makes; drives with fixed aggressive commands (to see the limits)."""

    def __init__(self, vehicle, plan, carla_map, config, speed_limit_kmh):
        self.vehicle, self.plan, self.config, self.speed_limit_kmh = vehicle, plan, config, speed_limit_kmh
        self.target_speeds = []
        self.calls = 0

    def set_target_speed(self, kmh):
        self.target_speeds.append(kmh)

    def run_step(self):
        self.calls += 1
        return carla.VehicleControl(steer=0.95, throttle=0.9, brake=0.0)


class ScriptedPolicy:
    """Returns the scripted actions in turn (the last one repeats); records what it was given."""

    def __init__(self, *actions):
        self.actions = list(actions)
        self.seen = []

    def __call__(self, prompt):
        self.seen.append(prompt)
        return self.actions[min(len(self.seen) - 1, len(self.actions) - 1)]


@pytest.fixture(scope="module")
def junction_map():
    return standins.load_map()


def make_agent(junction_map, tmp_path, policy, *, ego=None, extra=(), **cfg_kwargs):
    cfg_kwargs.setdefault("log_path", str(tmp_path / "interventions.jsonl"))
    cfg = CarlaAgentConfig(**cfg_kwargs)
    agent = PLDPOAgent.from_config(cfg, policy=policy, baseline_factory=StandInBasicAgent)
    agent.set_global_plan([], route_plan())
    ego = ego or standins.StandInVehicle(x=25.0, y=1.75, speed=5.0)
    world = standins.StandInWorld(junction_map, [ego, *extra])
    agent.attach(world, ego, junction_map)
    return agent, ego


def read_log(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


# ----------------------------------------------------------------------------- pieces
def test_route_commands_look_ahead_for_the_turn():
    route = RouteCommands.from_global_plan(route_plan(), min_distance=4.0, lookahead=30.0)
    assert route.step(5.0, 1.75)[0] == "follow"  # junction 45 m ahead > 30 m
    cmd, target = route.step(25.0, 1.75)
    assert cmd == "left"  # the first LEFT point is 25.5 m of route away
    assert target == (30.0, 1.75)  # points within 4 m were passed
    assert route.step(61.75, -20.0)[0] == "follow"  # after the turn


def test_pid_steers_towards_the_waypoints_in_carla_sign():
    """Aim at y < 0 (right in our frame) must give CARLA steer > 0 (right)."""
    for text, sign in ((RIGHT, 1), (LEFT, -1)):
        pid = WaypointPID(PIDConfig())
        wps, v, _ = action_to_plan(text, "waypoints")
        steer, throttle, brake = pid.step(wps, speed=2.0, target_speed=v)
        assert sign * steer > 0
        assert throttle > 0 and brake == 0.0
    # too fast for the plan (4 m/s vs 3 m/s target, ratio 1.33 > 1.1) -> brake, no throttle
    wps, v, _ = action_to_plan(LEFT, "waypoints")
    assert WaypointPID().step(wps, speed=4.0, target_speed=v)[1:] == (0.0, 1.0)
    with pytest.raises(ValueError, match="cannot parse waypoints action"):
        action_to_plan("turn left please", "waypoints")


# ----------------------------------------------------------------------------- supervisor
def test_direction_violation_hands_over_to_the_baseline_and_is_logged(junction_map, tmp_path):
    """Command left 8 m of route before the turn, policy plans straight for 3 steps, then turns.

    Steps 0-2 violate φ1 (θ = 0° is not < −20°): the takeover starts at step 0 and each
    violation extends it to 20 remaining steps, so the baseline drives steps 0..21 and the
    policy again from step 22. Baseline (0.95, 0.9) under the takeover limits: steer ≤ 0.96,
    throttle ≤ 0.6 × 0.75 = 0.45.
    """
    policy = ScriptedPolicy(STRAIGHT, STRAIGHT, STRAIGHT, LEFT)
    ego = standins.StandInVehicle(x=44.0, y=1.75, speed=5.0)
    agent, ego = make_agent(junction_map, tmp_path, policy, ego=ego, condition="csn")
    sources, controls = [], []
    for step in range(25):
        controls.append(agent.run_step({}, timestamp=0.05 * step))
        sources.append(agent.last["source"])
    assert sources[:22] == ["baseline"] * 22 and sources[22:] == ["policy"] * 3
    assert controls[0].steer == pytest.approx(0.95) and controls[0].throttle == pytest.approx(0.45)
    assert controls[22].steer < 0  # the policy's left turn
    assert agent._baseline.calls == 22
    assert agent._baseline.target_speeds[0] == pytest.approx(0.6 * 30.0, abs=0.01)  # 40 % below 30 km/h
    agent.destroy()
    log = read_log(tmp_path / "interventions.jsonl")
    assert [r["event"] for r in log] == ["intervention", "summary"]
    iv = log[0]
    assert (iv["step"], iv["reason"], iv["monitor"], iv["near_command"]) == (0, "direction", "supervisor", "left")
    assert iv["value"] == 0.0 and iv["waypoints"][-1] == [10.0, 0.0]
    assert log[1]["supervisor"]["interventions"] == 1 and log[1]["supervisor"]["takeover_steps"] == 22
    assert (tmp_path / "interventions.config.yaml").is_file()


def test_far_turn_is_narrated_but_not_checked(junction_map, tmp_path):
    """25 m of route before the turn: the scene says left (30 m look-ahead), φ1 reads follow (10 m)."""
    agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(STRAIGHT))
    agent.run_step({}, 0.0)
    assert agent.last["command"] == "left" and agent.last["near_command"] == "follow"
    assert agent.last["source"] == "policy" and agent.last["prompt"].scene["command"] == "left"


def test_drives_the_left_turn_with_a_route_following_policy(junction_map, tmp_path):
    """Closed loop on the stand-ins: the test integrates a kinematic bicycle from the controls.

    The policy reads LMDrive's target point (next route point) and plans a pure-pursuit arc,
    κ = 2 y_t / (x_t² + y_t²), waypoints every 2 m at 4 m/s. CARLA steer > 0 turns right,
    i.e. increases the (clockwise) CARLA yaw: ψ̇ = v tan(0.6 · steer) / 2.9 m. A sign error
    anywhere (frames, PID, steer) sends the car off the route instead of north on road 5.
    """
    from data_gen.carla_bridge.frames import lmdrive_local_to_ego

    def policy(prompt):
        tx, ty = lmdrive_local_to_ego(*prompt.lmdrive_inputs()["target_point"][0])
        k = 2.0 * ty / max(tx * tx + ty * ty, 1e-6)
        pts = []
        for i in range(1, 6):
            s = 2.0 * i
            pts.append((s, 0.0) if abs(k) < 1e-6 else (math.sin(k * s) / k, (1 - math.cos(k * s)) / k))
        return [v for p in pts for v in p] + [4.0]

    ego = standins.StandInVehicle(x=20.0, y=1.75, speed=4.0)
    agent, _ = make_agent(junction_map, tmp_path, policy, ego=ego, use_supervisor=False, policy_input="lmdrive")
    tf = ego.get_transform()
    x, y, yaw, v = tf.location.x, tf.location.y, tf.rotation.yaw, 4.0
    dt, in_junction = 0.05, 0
    for step in range(420):
        c = agent.run_step({}, step * dt)
        in_junction += agent.last["prompt"].scene["road"]["in_junction"]
        v = max(0.0, v + (3.5 * c.throttle - 8.0 * c.brake) * dt)
        yaw += math.degrees(v * math.tan(0.6 * c.steer) / 2.9 * dt)
        x += v * math.cos(math.radians(yaw)) * dt
        y += v * math.sin(math.radians(yaw)) * dt
        ego.move(x, y, yaw, v)
    assert in_junction > 20  # it drove through the junction
    assert x == pytest.approx(61.75, abs=1.0) and y < -20.0  # on road 5, heading north (CARLA −y)
    assert ((yaw + 180) % 360 - 180) == pytest.approx(-90.0, abs=10.0)


def test_no_takeover_without_supervisor(junction_map, tmp_path):
    agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(STRAIGHT), use_supervisor=False)
    for step in range(3):
        agent.run_step({}, step * 0.05)
        assert agent.last["source"] == "policy"
    assert agent._baseline is None


def test_passive_clamp_is_a_separate_switch(junction_map, tmp_path):
    """Sharp left plan with the PID's 0.8 factor off: steer −1.0; with the clamp: −0.8, throttle ≤ 0.9."""
    hard_left = "waypoints: (0.5,2.0) (0.5,4.0) (0.5,6.0) (0.5,8.0) (0.5,10.0) speed: 6.0"
    pid = PIDConfig(steer_scale=1.0, max_throttle=1.0, turn_kp=5.0)
    for clamp, want_steer, want_throttle in ((False, -1.0, 1.0), (True, -0.8, 0.9)):
        ego = standins.StandInVehicle(x=5.0, y=1.75, speed=0.5)  # command follow: φ1 does not apply
        agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(hard_left), ego=ego, pid=pid,
                              supervisor=SupervisorConfig(passive_clamp=clamp))
        c = agent.run_step({}, 0.0)
        assert agent.last["command"] == "follow" and agent.last["source"] == "policy"
        assert c.steer == pytest.approx(want_steer) and c.throttle == pytest.approx(want_throttle)


def test_ttc_monitor_brakes_and_logs(junction_map, tmp_path):
    """Stopped car 8 m ahead at 6 m/s: TTC = (8 − L_ego − L_car) / 6 (half lengths, pldpo.safety) < 2 s."""
    from pldpo import safety

    ego = standins.StandInVehicle(x=10.0, y=1.75, speed=6.0)
    car = standins.StandInActor(5, "vehicle.audi.tt", 18.0, 1.75)
    agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(STRAIGHT), ego=ego, extra=[car],
                          use_ttc_monitor=True)
    c = agent.run_step({}, 0.0)
    assert (c.throttle, c.brake) == (0.0, 1.0) and agent.last["source"] == "ttc"
    expected = (8.0 - safety.EGO_HALF_LENGTH - safety.ACTOR_HALF_EXTENT["vehicle"][0]) / 6.0
    assert expected < 2.0
    assert agent.ttc_monitor.last_ttc == pytest.approx(expected)
    agent.destroy()
    iv = read_log(tmp_path / "interventions.jsonl")[0]
    assert iv["reason"] == "ttc" and iv["value"] == pytest.approx(expected, abs=1e-3)


# ----------------------------------------------------------------------------- text slots
def test_template_fills_lmdrive_instruction_and_notice_slots(junction_map, tmp_path):
    ped = standins.StandInActor(3, "walker.pedestrian.0001", 33.0, 0.0, vy=1.2)
    policy = ScriptedPolicy(LEFT)
    agent, _ = make_agent(junction_map, tmp_path, policy, extra=[ped], condition="template",
                          policy_input="lmdrive")
    agent.run_step({"speed": (0, {"speed": 5.0})}, 0.0)
    prompt = policy.seen[0]
    ref = render(prompt.scene, "template")
    assert (prompt.instruction, prompt.notice, prompt.text) == (ref.instruction, ref.notice, ref.text)
    assert prompt.instruction and prompt.notice  # a left turn with a pedestrian ahead
    inputs = prompt.lmdrive_inputs()
    assert inputs["text_input"] == [ref.instruction] and inputs["notice_text"] == [ref.notice]
    assert inputs["target_point"] == [[0.0, -5.0]]  # (30, 1.75) is 5 m ahead: LMDrive x right, y back
    assert prompt.input_data == {"speed": (0, {"speed": 5.0})}
    assert prompt.scene["command"] == "left"
    assert [a["id"] for a in prompt.scene["actors"]] == [3]


def test_csn_puts_the_whole_text_in_the_instruction_slot(junction_map, tmp_path):
    text_policy = ScriptedPolicy(LEFT)
    agent, _ = make_agent(junction_map, tmp_path, text_policy, condition="csn")
    agent.run_step({}, 0.0)
    (text,) = text_policy.seen  # a text policy receives the plain prompt string
    assert isinstance(text, str) and text == agent.last["prompt"].text
    assert agent.last["prompt"].instruction == render(agent.last["prompt"].scene, "csn").text
    assert agent.last["prompt"].notice == ""


def test_noise_changes_the_narrated_scene_reproducibly(junction_map, tmp_path):
    from data_gen.narration import NoiseConfig

    texts = []
    for _ in range(2):
        car = standins.StandInActor(5, "vehicle.audi.tt", 45.0, 1.75)
        agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(LEFT), extra=[car],
                              noise=NoiseConfig(distance_sigma_m=3.0, seed=4))
        agent.run_step({}, 0.0)
        texts.append(agent.last["prompt"].text)
    clean, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(LEFT),
                          extra=[standins.StandInActor(5, "vehicle.audi.tt", 45.0, 1.75)])
    clean.run_step({}, 0.0)
    assert texts[0] == texts[1]
    assert texts[0] != clean.last["prompt"].text


# ----------------------------------------------------------------------------- errors, leaderboard
def test_missing_agents_package_is_a_clear_error(junction_map, tmp_path, monkeypatch):
    for name in ("agents", "agents.navigation", "agents.navigation.basic_agent"):
        monkeypatch.setitem(sys.modules, name, None)
    agent = PLDPOAgent.from_config(CarlaAgentConfig(log_path=str(tmp_path / "x.jsonl")),
                                   policy=ScriptedPolicy(LEFT))
    ego = standins.StandInVehicle()
    with pytest.raises(BaselineUnavailable, match="PythonAPI/carla to PYTHONPATH"):
        agent.attach(standins.StandInWorld(junction_map, [ego]), ego, junction_map)


def test_unparseable_first_action_brakes_and_is_logged(junction_map, tmp_path):
    agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy("go left", LEFT))
    c = agent.run_step({}, 0.0)
    assert (c.throttle, c.brake) == (0.0, 1.0) and agent.last["source"] == "unparseable"
    agent.run_step({}, 0.05)
    assert agent.last["source"] == "policy"  # the next query parses
    agent.destroy()
    log = read_log(tmp_path / "interventions.jsonl")
    assert log[0]["event"] == "unparseable_action" and "cannot parse waypoints action 'go left'" in log[0]["error"]
    assert log[-1]["unparseable_actions"] == 1 and log[0]["held_last_plan"] is False


def test_unparseable_action_after_a_valid_one_keeps_the_last_plan(junction_map, tmp_path):
    agent, _ = make_agent(junction_map, tmp_path, ScriptedPolicy(LEFT, "go left"))
    first = agent.run_step({}, 0.0)
    second = agent.run_step({}, 0.05)  # unparseable: the LEFT plan stays in force (a brake would not steer)
    assert agent.last["source"] == "policy" and agent.last["waypoints"] is not None
    assert first.steer < -0.02 and second.steer == pytest.approx(first.steer, abs=0.03)  # still steering left
    assert (second.throttle, second.brake) == (first.throttle, first.brake)
    agent.destroy()
    log = read_log(tmp_path / "interventions.jsonl")
    assert log[0]["event"] == "unparseable_action" and log[0]["held_last_plan"] is True
    assert log[-1]["unparseable_actions"] == 1


def test_module_does_not_import_the_leaderboard():
    code = "import sys, pldpo.carla_agent as m; print(m.get_entry_point(), 'leaderboard' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["PLDPOLeaderboardAgent", "False"]


def test_leaderboard_class_is_built_lazily(tmp_path, monkeypatch):
    monkeypatch.setattr(carla_agent, "_LEADERBOARD_CLASS", None)
    with pytest.raises(ImportError, match="needs the CARLA leaderboard"):
        carla_agent.PLDPOLeaderboardAgent  # noqa: B018

    class Track(enum.Enum):
        SENSORS = "SENSORS"
        MAP = "MAP"

    class AutonomousAgent:  # the 0.9.10-1.0 leaderboard base: __init__ calls setup
        def __init__(self, path_to_conf_file):
            self.track = Track.MAP
            self._global_plan = None
            self._global_plan_world_coord = None
            self.setup(path_to_conf_file)

        def set_global_plan(self, global_plan_gps, global_plan_world_coord):
            self._global_plan_world_coord = global_plan_world_coord[::50]  # downsampled, like the original

    mod = types.ModuleType("leaderboard.autoagents.autonomous_agent")
    mod.AutonomousAgent, mod.Track = AutonomousAgent, Track
    monkeypatch.setitem(sys.modules, "leaderboard", types.ModuleType("leaderboard"))
    monkeypatch.setitem(sys.modules, "leaderboard.autoagents", types.ModuleType("leaderboard.autoagents"))
    monkeypatch.setitem(sys.modules, "leaderboard.autoagents.autonomous_agent", mod)
    policy_mod = types.ModuleType("my_lmdrive_policy")

    class DeclaredPolicy(ScriptedPolicy):
        def sensors(self):
            return [{"type": "sensor.camera.rgb", "id": "rgb_front"}]

    policy_mod.make_policy = lambda cfg: DeclaredPolicy(LEFT)
    monkeypatch.setitem(sys.modules, "my_lmdrive_policy", policy_mod)
    cls = getattr(carla_agent, carla_agent.get_entry_point())
    assert issubclass(cls, AutonomousAgent)
    conf = tmp_path / "agent.yaml"
    conf.write_text("condition: template\nuse_supervisor: false\npolicy: my_lmdrive_policy:make_policy\n"
                    "policy_input: lmdrive\nsupervisor:\n  passive_clamp: true\n")
    agent = cls(str(conf))
    assert agent.track is Track.SENSORS
    assert agent.config.condition == "template" and agent.config.supervisor.passive_clamp is True
    assert agent.sensors() == [{"type": "sensor.camera.rgb", "id": "rgb_front"}]  # known before the route
    agent.set_global_plan([], route_plan())
    assert len(agent._route_full) == len(route_plan())  # the full plan survives the downsampling
    conf.write_text("condition: vague\npolicy: my_lmdrive_policy:make_policy\n")
    with pytest.raises(ConfigError, match="condition must be one of"):
        cls(str(conf))
    conf.write_text("policy: nowhere_module:make\n")
    with pytest.raises(ValueError, match="cannot import nowhere_module"):
        cls(str(conf))
    conf.write_text("{}\n")  # the default pldpo_text_policy needs a model
    with pytest.raises(ValueError, match="pldpo_text_policy needs model_path"):
        cls(str(conf))
