"""The pldpo client for CARLA's own Python (3.7+, standard library only; this one file is all it needs).

Copy this file next to the leaderboard's agents (or put its folder on ``PYTHONPATH``) and run
``pldpo serve --config agent.yaml`` in a Python >= 3.10 environment on the same machine. Three
layers, each usable alone:

* :func:`snapshot_from_world` -- CARLA objects -> a plain JSON *world snapshot* (the ego, the
  actors with transforms and velocities, the lane ahead, the traffic light and stop signs that
  affect the ego, the weather, the route's next points with their commands). It only reads
  and serialises; the snapshot -> scene conversion is the server's
  (``data_gen.carla_bridge.snapshot``), and pldpo's in-process extraction builds its snapshot
  with this same function.
* :class:`ServedPolicy` -- the HTTP calls (``/narrate``, ``/act``, ``/health``) with a timeout;
  any failure (refused, timed out, a 4xx/5xx answer) is a :class:`ServerUnavailable`.
* :class:`PLDPOServedAgent` -- a Leaderboard agent (``setup``, ``sensors``, ``run_step``) that
  drives with the served action; when the server does not answer it brakes fully for that
  step (it never raises inside ``run_step``). :class:`ServedNarration` hands an LMDrive agent
  the served text for its ``text_input`` / ``notice_text`` slots instead (docs/carla.md).

Agent config (the leaderboard's ``--agent-config``): a JSON file, every key optional::

    {"url": "http://127.0.0.1:8765", "timeout_s": 0.5, "session": "route-1"}
"""

from __future__ import annotations

import http.client
import json
import math
import sys
import time
import urllib.parse
from collections import deque

try:  # the CARLA client ships with the server (PythonAPI/carla); without it no control can be built
    import carla
except ImportError:
    carla = None
try:  # present under the leaderboard; tests and scripts use the minimal base below
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent as LeaderboardAgent
    from leaderboard.autoagents.autonomous_agent import Track
except ImportError:
    LeaderboardAgent = None
    Track = None

API_VERSION = 1  # the "version" of every request and answer
DEFAULT_URL = "http://127.0.0.1:8765"
DEFAULT_TIMEOUT = 0.5  # [s] the agent brakes when the server takes longer
JUNCTION_LOOKAHEAD = 50.0  # [m] how far along the lane the snapshot samples the lane for a junction
JUNCTION_STEP = 1.0  # [m] step of that sampling
CURVATURE_DS = 5.0  # [m] distance of the lane successors sampled for the curvature
ACTOR_RADIUS = 80.0  # [m] actors and stop signs within this distance of the ego are sent
ROUTE_AHEAD = 60.0  # [m] route length of the plan points sent ahead of the ego
ROUTE_MIN_DISTANCE = 4.0  # [m] route points closer than this are passed
ROUTE_SEARCH_WINDOW = 100  # [points] how far ahead on the plan the nearest point is searched
SAMPLING = {"junction_lookahead_m": JUNCTION_LOOKAHEAD, "junction_step_m": JUNCTION_STEP,
            "curvature_ds": CURVATURE_DS, "actor_radius_m": ACTOR_RADIUS}


# --------------------------------------------------------------------------- #
# CARLA objects -> snapshot (reading only)
# --------------------------------------------------------------------------- #
def _xy(location):
    return {"x": float(location.x), "y": float(location.y)}


def _pose(transform):
    out = _xy(transform.location)
    out["yaw"] = float(transform.rotation.yaw)
    return out


def ego_snapshot(vehicle):
    """The ego's id, pose, velocity, angular velocity z [deg/s] and speed limit [km/h] (null: none)."""
    out = _pose(vehicle.get_transform())
    v = vehicle.get_velocity()
    omega = getattr(vehicle, "get_angular_velocity", None)
    limit = vehicle.get_speed_limit() if hasattr(vehicle, "get_speed_limit") else None
    out.update({"id": int(vehicle.id), "vx": float(v.x), "vy": float(v.y),
                "yaw_rate_deg_s": float(omega().z) if omega is not None else None,
                "speed_limit_kmh": float(limit) if limit is not None else None})
    return out


def _neighbour(lane):
    if lane is None:
        return None
    return {"lane_type": str(lane.lane_type).split(".")[-1], "lane_id": int(lane.lane_id)}


def _lane_end(cur, step):
    """Where the lane of waypoint ``cur`` ends (``next_until_lane_end``, 0.9.8+), or None."""
    until_end = getattr(cur, "next_until_lane_end", None)
    if until_end is None:
        return None
    try:
        ends = until_end(step)
    except RuntimeError:  # CARLA raises "distance > 0.0" at the very end of the lane
        ends = [cur]
    return _xy((ends[-1] if ends else cur).transform.location)


def lane_ahead(wp, lookahead=JUNCTION_LOOKAHEAD, step=JUNCTION_STEP):
    """The lane sampled ahead of waypoint ``wp`` every ``step`` m (first successor) up to ``lookahead``.

    Returns ``(points, junction)``: the non-junction successors ``[{"x", "y"}, ...]`` and, when a
    junction waypoint follows, ``{"x", "y", "lane_end": {"x", "y"} | None}`` (the junction
    waypoint and the end of the last lane before it), else None. Inside a junction: ``([], None)``.
    """
    points, junction = [], None
    if wp.is_junction:
        return points, junction
    travelled, cur = 0.0, wp
    while travelled < lookahead:
        nxt = cur.next(step)
        if not nxt:
            break
        if nxt[0].is_junction:
            junction = _xy(nxt[0].transform.location)
            junction["lane_end"] = _lane_end(cur, step)
            break
        d = nxt[0].transform.location.distance(cur.transform.location)
        cur = nxt[0]
        travelled += d if d > 0 else step
        points.append(_xy(cur.transform.location))
    return points, junction


def road_snapshot(carla_map, location, sampling=None):
    """The lane waypoint at ``location`` with its neighbours, the lane ahead and its successors (None: no road)."""
    s = dict(SAMPLING, **(sampling or {}))
    wp = carla_map.get_waypoint(location, project_to_road=True)
    if wp is None:
        return None
    out = _pose(wp.transform)
    ahead, junction = lane_ahead(wp, s["junction_lookahead_m"], s["junction_step_m"])
    out.update({
        "is_junction": bool(wp.is_junction), "lane_id": int(wp.lane_id),
        "lane_change": str(wp.lane_change).split(".")[-1],
        "left_lane": _neighbour(wp.get_left_lane()), "right_lane": _neighbour(wp.get_right_lane()),
        "ahead": ahead, "junction": junction,
        "successors": [_pose(n.transform) for n in (wp.next(s["curvature_ds"]) or [])],
    })
    return out


def light_snapshot(vehicle):
    """The traffic light affecting the ego: state name, elapsed time [s], stop line points, trigger volume."""
    light = vehicle.get_traffic_light() if hasattr(vehicle, "get_traffic_light") else None
    if light is None:
        return None
    state = light.get_state()
    get_stops = getattr(light, "get_stop_waypoints", None)
    out = {"state": str(getattr(state, "name", None) or state),
           "elapsed_s": float(light.get_elapsed_time()),
           "stop_points": [_xy(w.transform.location) for w in get_stops()] if get_stops is not None else [],
           "trigger": None}
    if hasattr(light, "trigger_volume"):
        out["trigger"] = _pose(light.get_transform())
        out["trigger"].update({"tx": float(light.trigger_volume.location.x),
                               "ty": float(light.trigger_volume.location.y)})
    return out


def actors_snapshot(actors, vehicle, radius=ACTOR_RADIUS):
    """Every actor but the ego within ``radius`` m: id, type_id, base_type, position, velocity."""
    ego = vehicle.get_transform().location
    out = []
    for a in actors:
        if a.id == vehicle.id:
            continue
        loc = a.get_transform().location
        if math.hypot(loc.x - ego.x, loc.y - ego.y) > radius:
            continue
        item = _xy(loc)
        item.update({"id": int(a.id), "type_id": str(a.type_id),
                     "base_type": (getattr(a, "attributes", None) or {}).get("base_type")})
        if a.type_id.startswith(("vehicle.", "walker.")):
            v = a.get_velocity()
            item.update({"vx": float(v.x), "vy": float(v.y)})
        else:
            item.update({"vx": 0.0, "vy": 0.0})
        out.append(item)
    return out


def weather_snapshot(weather):
    """CARLA's weather numbers (percentages, sun altitude [deg])."""
    return {name: float(getattr(weather, name))
            for name in ("precipitation", "fog_density", "wetness", "sun_altitude_angle")}


def route_option_name(option):
    """A RoadOption as text: its enum name, else the text of its value."""
    name = getattr(option, "name", None)
    return name if isinstance(name, str) else str(getattr(option, "value", option))


def snapshot_from_world(world, vehicle, carla_map=None, route=None, command=None, sampling=None, actors=None):
    """The JSON world snapshot around ``vehicle`` (a dict; see the module docstring).

    route   : the plan points ahead ``[(x, y, RoadOption), ...]`` (:meth:`RoutePlan.ahead`)
    command : a fixed route command (a RoadOption or a scene command) instead of the route's
    sampling: overrides of :data:`SAMPLING` (how far the lane and the actors are read)
    """
    s = dict(SAMPLING, **(sampling or {}))
    carla_map = carla_map if carla_map is not None else world.get_map()
    actors = list(world.get_actors()) if actors is None else list(actors)
    snap = {"ego": ego_snapshot(vehicle),
            "road": road_snapshot(carla_map, vehicle.get_transform().location, s),
            "traffic_light": light_snapshot(vehicle),
            "actors": actors_snapshot(actors, vehicle, s["actor_radius_m"]),
            "weather": weather_snapshot(world.get_weather()),
            "route": [{"x": float(x), "y": float(y), "option": route_option_name(o)} for x, y, o in route or []],
            "sampling": s}
    if command is not None:
        snap["command"] = route_option_name(command) if not isinstance(command, str) else command
    return snap


# --------------------------------------------------------------------------- #
# the route
# --------------------------------------------------------------------------- #
def advance_route(points, x, y, min_distance=ROUTE_MIN_DISTANCE):
    """Drop the plan points the ego at (x, y) has passed (``points``: a deque of (x, y, option)).

    Points before the nearest of the next ``ROUTE_SEARCH_WINDOW`` are passed, then points closer
    than ``min_distance`` (the last point stays), like LMDrive's RoutePlanner; searching a window,
    not the whole plan, keeps a route that loops back near itself from skipping ahead.
    """
    nearest, best = 0, float("inf")
    for i, p in enumerate(points):
        if i >= ROUTE_SEARCH_WINDOW:
            break
        d = math.hypot(p[0] - x, p[1] - y)
        if d < best:
            nearest, best = i, d
    for _ in range(nearest):
        points.popleft()
    while len(points) > 1 and math.hypot(points[0][0] - x, points[0][1] - y) < min_distance:
        points.popleft()


class RoutePlan:
    """The leaderboard's plan ``[(carla.Transform, RoadOption), ...]`` consumed as the ego drives."""

    def __init__(self, plan_world_coord, min_distance=ROUTE_MIN_DISTANCE):
        self.points = deque()
        for tf, option in plan_world_coord or []:
            loc = getattr(tf, "location", tf)
            self.points.append((float(loc.x), float(loc.y), option))
        self.min_distance = min_distance

    def ahead(self, x, y, length=ROUTE_AHEAD):
        """Advance to (x, y); the remaining points within ``length`` m of route length."""
        advance_route(self.points, x, y, self.min_distance)
        out, travelled, px, py = [], 0.0, x, y
        for p in self.points:
            travelled += math.hypot(p[0] - px, p[1] - py)
            if travelled > length and out:
                break
            out.append(p)
            px, py = p[0], p[1]
        return out


# --------------------------------------------------------------------------- #
# HTTP
# --------------------------------------------------------------------------- #
class ServerUnavailable(RuntimeError):
    """The server did not answer in time, refused the connection, or answered with an error."""


class ServedPolicy:
    """Calls to ``pldpo serve`` over one kept-alive HTTP connection (reopened after a failure)."""

    def __init__(self, url=DEFAULT_URL, timeout_s=DEFAULT_TIMEOUT, session="default"):
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"url must look like http://HOST:PORT, got {url!r}")
        self.host, self.port = parts.hostname, parts.port or 80
        self.timeout_s, self.session = float(timeout_s), str(session)
        self._conn = None

    def _request(self, method, path, body=None):
        payload = None if body is None else json.dumps(body, allow_nan=False).encode("utf-8")
        headers = {"Content-Type": "application/json"} if payload is not None else {}
        try:
            if self._conn is None:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            self._conn.request(method, path, body=payload, headers=headers)
            resp = self._conn.getresponse()
            data = resp.read()
        except (OSError, http.client.HTTPException) as exc:
            self.close()
            raise ServerUnavailable(f"{method} {path}: {exc or type(exc).__name__}") from exc
        try:
            answer = json.loads(data.decode("utf-8"))
        except ValueError:
            answer = {"error": data[:200].decode("utf-8", "replace")}
        if resp.status != 200:
            raise ServerUnavailable(f"{method} {path}: HTTP {resp.status}: {answer.get('error')}")
        return answer

    def close(self):
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def health(self):
        return self._request("GET", "/health")

    def narrate(self, snapshot, conditions=None):
        body = {"version": API_VERSION, "session": self.session, "snapshot": snapshot}
        if conditions:
            body["conditions"] = list(conditions)
        return self._request("POST", "/narrate", body)

    def act(self, snapshot):
        return self._request("POST", "/act", {"version": API_VERSION, "session": self.session, "snapshot": snapshot})


# --------------------------------------------------------------------------- #
# the leaderboard agents
# --------------------------------------------------------------------------- #
def brake_control():
    """A full-brake ``carla.VehicleControl``."""
    return carla.VehicleControl(steer=0.0, throttle=0.0, brake=1.0)


def hero_world():
    """(world, hero vehicle, map) from scenario_runner's CarlaDataProvider (under the leaderboard)."""
    from srunner.scenariomanager.carla_data_provider import CarlaDataProvider  # only under the leaderboard

    world = CarlaDataProvider.get_world()
    for actor in world.get_actors():
        if actor.type_id.startswith("vehicle.") and actor.attributes.get("role_name") == "hero":
            return world, actor, CarlaDataProvider.get_map()
    raise RuntimeError("no ego vehicle with role_name 'hero' in the CARLA world")


class _MinimalAgent:
    """The parts of the leaderboard's ``AutonomousAgent`` used here (when the leaderboard is absent)."""

    def __init__(self, path_to_conf_file=""):
        self._global_plan = self._global_plan_world_coord = None
        self.setup(path_to_conf_file)

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        self._global_plan = global_plan_gps
        self._global_plan_world_coord = global_plan_world_coord


def read_agent_config(path):
    """The agent's JSON config (``url``, ``timeout_s``, ``session``); an empty path gives the defaults."""
    if not path:
        return {}
    with open(path, encoding="utf-8") as fh:
        cfg = json.load(fh)
    unknown = sorted(set(cfg) - {"url", "timeout_s", "session"})
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)} (known: url, timeout_s, session)")
    return cfg


class PLDPOServedAgent(LeaderboardAgent or _MinimalAgent):
    """Leaderboard agent driving with ``pldpo serve``'s ``/act`` (control, Simplex decision included).

    Each step: snapshot -> ``/act`` -> ``carla.VehicleControl`` of the answer. No answer within
    ``timeout_s`` (or an error answer): a full brake for this step, counted in ``self.failures``
    and the last reason in ``self.last_error``; ``run_step`` never raises. During a supervisor
    takeover the server's control is the baseline's brake; with ``baseline`` set (an object with
    ``run_step() -> VehicleControl``, e.g. CARLA's ``BasicAgent`` on the route) its control is
    used instead, under the takeover limits of the answer.
    """

    baseline = None

    def setup(self, path_to_conf_file):
        if Track is not None:
            self.track = Track.SENSORS
        cfg = read_agent_config(path_to_conf_file)
        self.client = ServedPolicy(cfg.get("url", DEFAULT_URL), cfg.get("timeout_s", DEFAULT_TIMEOUT),
                                   cfg.get("session", f"leaderboard-{int(time.time())}"))
        self.world = self.vehicle = self.carla_map = self.route = None
        self.failures, self.last_error, self.last_answer = 0, None, None

    def sensors(self):
        return [{"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"}]

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        """Leaderboard hook; the full-resolution plan is kept too (the leaderboard's base downsamples it)."""
        self._route_full = list(global_plan_world_coord)
        super().set_global_plan(global_plan_gps, global_plan_world_coord)

    def attach(self, world, vehicle, carla_map=None):
        """Bind to a world and its ego (done from CarlaDataProvider on the first step when omitted)."""
        self.world, self.vehicle = world, vehicle
        self.carla_map = carla_map if carla_map is not None else world.get_map()
        self.route = RoutePlan(getattr(self, "_route_full", None) or self._global_plan_world_coord or [])

    def snapshot(self):
        loc = self.vehicle.get_transform().location
        return snapshot_from_world(self.world, self.vehicle, self.carla_map, self.route.ahead(loc.x, loc.y))

    def run_step(self, input_data, timestamp):
        try:
            if self.vehicle is None:
                self.attach(*hero_world())
            answer = self.client.act(self.snapshot())
            self.last_answer = answer
            return self._control(answer)
        except Exception as exc:  # never raise inside run_step: brake and remember why
            self.failures += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            print(f"pldpo agent: braking, {self.last_error}", file=sys.stderr)
            return brake_control()

    def _control(self, answer):
        c = answer["control"]
        steer, throttle, brake = c["steer"], c["throttle"], c["brake"]
        sup = answer.get("supervisor") or {}
        if answer.get("source") == "baseline" and self.baseline is not None:  # not when the TTC monitor brakes
            b = self.baseline.run_step()
            steer = max(-sup["max_steer"], min(sup["max_steer"], b.steer))
            throttle = max(0.0, min(sup["max_throttle"], b.throttle))
            brake = max(0.0, min(1.0, b.brake))
        return carla.VehicleControl(steer=float(steer), throttle=float(throttle), brake=float(brake))

    def destroy(self):
        self.client.close()


class ServedNarration:
    """The served text for an LMDrive agent's ``text_input`` / ``notice_text`` (three lines, docs/carla.md).

        self.pldpo = ServedNarration(self._global_plan_world_coord)        # end of LMDriveAgent._init
        last_instruction, last_notice = self.pldpo.lmdrive_text(last_instruction, last_notice)

    ``lmdrive_text`` returns the served (instruction, notice) of ``condition`` (the server's
    default when None); when the server does not answer it returns the two fallbacks (LMDrive's
    own text) and counts the failure.
    """

    def __init__(self, plan_world_coord, url=DEFAULT_URL, timeout_s=DEFAULT_TIMEOUT, condition=None,
                 session="lmdrive"):
        self.client = ServedPolicy(url, timeout_s, session)
        self.route = RoutePlan(plan_world_coord)
        self.condition = condition
        self.world = self.vehicle = self.carla_map = None
        self.failures, self.last_error = 0, None

    def lmdrive_text(self, fallback_instruction="", fallback_notice=""):
        try:
            if self.vehicle is None:
                self.world, self.vehicle, self.carla_map = hero_world()
            loc = self.vehicle.get_transform().location
            snap = snapshot_from_world(self.world, self.vehicle, self.carla_map, self.route.ahead(loc.x, loc.y))
            answer = self.client.narrate(snap, [self.condition] if self.condition else None)
            text = next(iter(answer["narration"].values()))
            return text["instruction"], text["notice"]
        except Exception as exc:  # LMDrive's own text stays in force
            self.failures += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return fallback_instruction, fallback_notice


def get_entry_point():
    """Leaderboard hook: the agent class name in this file."""
    return "PLDPOServedAgent"


def wait_for_server(url=DEFAULT_URL, timeout_s=30.0):
    """``/health`` of the server once it answers (polls every 0.1 s); ServerUnavailable after ``timeout_s``."""
    client, deadline = ServedPolicy(url, 1.0), time.time() + timeout_s
    while True:
        try:
            return client.health()
        except ServerUnavailable:
            if time.time() > deadline:
                raise
            time.sleep(0.1)
        finally:
            client.close()


if __name__ == "__main__":  # pragma: no cover - a quick check from the leaderboard's Python
    print(json.dumps(wait_for_server(sys.argv[1] if len(sys.argv) > 1 else DEFAULT_URL, 5.0), indent=2))
