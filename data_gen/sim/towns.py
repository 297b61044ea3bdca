"""Town families and routes: the layer above road geometry.

A *town family* holds the parameters a road network is drawn from (junction spacing, lane
counts, curvature, speed limits, traffic and pedestrian density, weather mix).  A *route* is
a seeded sequence of legs through such a town (a road, then a junction with a light, a stop
sign or neither); data generation and closed-loop driving both drive along routes, one
window of the route (``Route.window``: this leg, its junction, the next road) at a time.  Eight families ship; ``town01`` (CARLA's small town: one lane each
way, T-junctions and lights, 30 km/h) is the training family.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from data_gen.sim import road

KMH = 1.0 / 3.6  # [m/s per km/h]
SEGMENT_KINDS = ("straight", "curve", "junction4", "tjunction")  # kinds of legs


@dataclass(frozen=True)
class TownFamily:
    """Parameters of one family of road networks."""

    name: str
    lanes_per_direction: tuple[int, ...]  # choices of same-direction lane counts
    speed_limits_kmh: tuple[float, ...]  # choices of speed limit [km/h]
    junction_share: float  # share of segments that are junctions
    t_junction_share: float  # share of junctions that are T-junctions (else 4-way)
    light_share: float  # share of junctions controlled by traffic lights
    curve_share: float  # share of non-junction segments that are curves
    curvature_range: tuple[float, float]  # |curvature| of curves [1/m]
    traffic_density: float  # expected background vehicles per scene
    pedestrian_density: float  # expected sidewalk pedestrians per scene
    weather_mix: tuple[float, float, float, float]  # shares of clear, rain, fog, night


TOWNS: dict[str, TownFamily] = {t.name: t for t in (
    TownFamily("town01", (1,), (30.0,), 0.45, 0.75, 0.8, 0.15, (1 / 80, 1 / 25), 1.0, 0.6, (0.55, 0.2, 0.1, 0.15)),
    TownFamily("town02", (1,), (30.0,), 0.55, 0.8, 0.7, 0.10, (1 / 60, 1 / 25), 0.8, 0.8, (0.5, 0.2, 0.1, 0.2)),
    TownFamily("town03", (1, 2), (30.0, 40.0, 50.0), 0.45, 0.3, 0.9, 0.30, (1 / 90, 1 / 30), 1.6, 1.0,
               (0.45, 0.25, 0.1, 0.2)),
    TownFamily("town04", (2, 3), (60.0, 90.0), 0.15, 0.5, 0.6, 0.45, (1 / 400, 1 / 120), 1.4, 0.1,
               (0.5, 0.2, 0.15, 0.15)),
    TownFamily("town05", (2, 3), (40.0, 50.0), 0.5, 0.2, 1.0, 0.05, (1 / 200, 1 / 80), 2.0, 1.2,
               (0.45, 0.25, 0.15, 0.15)),
    TownFamily("town06", (2, 3), (50.0, 70.0), 0.25, 0.6, 0.8, 0.25, (1 / 300, 1 / 100), 1.2, 0.3,
               (0.5, 0.2, 0.1, 0.2)),
    TownFamily("town07", (1,), (30.0, 40.0), 0.3, 0.7, 0.2, 0.55, (1 / 50, 1 / 20), 0.5, 0.3,
               (0.4, 0.3, 0.15, 0.15)),
    TownFamily("town10", (1, 2), (30.0, 40.0), 0.6, 0.3, 1.0, 0.1, (1 / 70, 1 / 30), 2.4, 2.0,
               (0.4, 0.25, 0.1, 0.25)),
)}


def get_town(name: str) -> TownFamily:
    """The town family ``name``; a clear error listing the known ones otherwise."""
    try:
        return TOWNS[name]
    except KeyError:
        raise ValueError(f"unknown town family {name!r} (known: {', '.join(TOWNS)})") from None


@dataclass(frozen=True)
class Route:
    """A seeded sequence of *legs*; every array has one entry per leg.

    Leg i is a road (constant curvature ``k_a``, length ``l_a``) followed, where ``junction``
    is set, by a junction the route crosses taking ``turn``.  Leg i + 1 starts where leg i
    ends, so ``window(i)`` (leg i, its junction, leg i + 1's road) is the ``road.Path`` of a
    scene on leg i; ``x0, y0, th0`` are the legs' start poses in the town frame and ``s0``
    their route arc length.
    """

    town: str
    index: int
    k_a: np.ndarray  # [1/m] road curvature
    l_a: np.ndarray  # [m] road length (to the junction entry)
    junction: np.ndarray  # bool: a junction ends the leg
    t_junction: np.ndarray  # bool: it is a T-junction (no straight exit)
    turn: np.ndarray  # road.STRAIGHT / LEFT / RIGHT taken there
    has_light: np.ndarray  # bool: traffic light on the approach
    stop_sign: np.ndarray  # bool: stop sign on the approach (junctions without a light only)
    lanes: np.ndarray  # same-direction lanes
    speed_limit: np.ndarray  # [m/s]
    x0: np.ndarray  # [m] leg start pose in the town frame
    y0: np.ndarray
    th0: np.ndarray  # [rad]
    s0: np.ndarray  # [m] route arc length at the leg start

    @property
    def kind(self) -> np.ndarray:
        """Index into SEGMENT_KINDS of each leg."""
        return np.where(self.junction, np.where(self.t_junction, 3, 2), np.where(self.k_a != 0.0, 1, 0))

    @property
    def l_b(self) -> np.ndarray:
        """[m] length of each leg's junction piece (0 without a junction)."""
        return np.where(self.junction, road.junction_path(0.0, 0.0, self.turn).l_b, 0.0)

    @property
    def length(self) -> float:
        """[m] total route length."""
        return float(self.s0[-1] + self.l_a[-1] + self.l_b[-1])

    def leg_at(self, s) -> np.ndarray:
        """Index of the leg holding route arc length ``s`` [m]."""
        return np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)

    def window(self, leg) -> dict:
        """``road.junction_path`` keyword arguments of the window of ``leg`` (int array)."""
        leg = np.asarray(leg)
        nxt = np.minimum(leg + 1, len(self.k_a) - 1)
        last = leg + 1 >= len(self.k_a)
        return {"k_a": self.k_a[leg], "l_a": self.l_a[leg], "turn": self.turn[leg],
                "k_c": np.where(last, 0.0, self.k_a[nxt]), "l_c": np.where(last, 0.0, self.l_a[nxt]),
                "x0": self.x0[leg], "y0": self.y0[leg], "th0": self.th0[leg], "has_junction": self.junction[leg]}

    def centreline(self, spacing: float = 1.0) -> np.ndarray:
        """(N, 3) town-frame poses (x, y, heading) of the route centre line every ``spacing`` m."""
        out = []
        for i in range(len(self.k_a)):
            w = self.window(i)
            path = road.junction_path(**w)
            s = np.arange(0.0, float(self.l_a[i] + self.l_b[i]), spacing)
            out.append(np.stack(path.pose(s), axis=-1))
        return np.concatenate(out, axis=0)


def route_seed(town: str, index: int) -> np.random.SeedSequence:
    """Seed of route ``index`` of ``town``: fixed by the names, independent of any run seed."""
    return np.random.SeedSequence([zlib.crc32(town.encode()), int(index)])


MAX_CURVE_ANGLE = np.pi / 2  # [rad] a curved road turns at most this much
LEG_LENGTH = (50.0, 150.0)  # [m] range of road lengths between junctions


def build_route(town: TownFamily, index: int, num_segments: int = 24) -> Route:
    """Draw route ``index`` of ``town``: ``num_segments`` legs (road, then maybe a junction).

    Every route holds at least one 4-way and one T-junction, a straight road and a curve, a
    left and a right turn, so any scene type can be drawn on any route.  Junctions without a
    light have a stop sign on the approach in half the cases.
    """
    rng = np.random.default_rng(route_seed(town.name, index))
    n = num_segments
    p_junction = float(np.clip(1.6 * town.junction_share, 0.3, 0.95))
    junction = rng.random(n) < p_junction
    is_t = rng.random(n) < town.t_junction_share
    is_curve = rng.random(n) < town.curve_share
    kind = np.where(junction, np.where(is_t, 3, 2), np.where(is_curve, 1, 0))
    first = rng.permutation(5)  # every kind on every route: straight, curve, a 4-way crossed straight, T left, T right
    kind[first] = [0, 1, 2, 3, 3]
    junction = kind >= 2
    is_t = kind == 3
    length = rng.uniform(*LEG_LENGTH, n)
    k_mag = rng.uniform(*town.curvature_range, n)
    # curves are roads between junctions (a junction is approached straight), at most MAX_CURVE_ANGLE
    curved = kind == 1
    k_a = np.where(curved, k_mag * rng.choice([-1.0, 1.0], n), 0.0)
    length = np.where(curved, np.minimum(length, MAX_CURVE_ANGLE / np.maximum(np.abs(k_a), 1e-9)), length)
    lanes = rng.choice(np.array(town.lanes_per_direction), n)
    limits = rng.choice(np.array(town.speed_limits_kmh), n) * KMH
    has_light = junction & (rng.random(n) < town.light_share)
    stop_sign = junction & ~has_light & (rng.random(n) < 0.5)
    turn = np.where(is_t, rng.choice([road.LEFT, road.RIGHT], n), rng.choice([road.STRAIGHT, road.LEFT, road.RIGHT], n))
    turn[first[2:]] = [road.STRAIGHT, road.LEFT, road.RIGHT]
    turn = np.where(junction, turn, road.STRAIGHT)
    shape = road.junction_path(0.0, 0.0, turn, has_junction=junction)
    l_b, k_b = shape.l_b, shape.k_b
    x0, y0, th0, s0 = (np.zeros(n) for _ in range(4))
    x, y, th, s = 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        x0[i], y0[i], th0[i], s0[i] = x, y, th, s
        x, y, th = road.arc_pose(x, y, th, float(k_a[i]), float(length[i]))
        x, y, th = (float(v) for v in road.arc_pose(x, y, th, float(k_b[i]), float(l_b[i])))
        s += float(length[i] + l_b[i])
    return Route(town.name, int(index), k_a, length, junction, is_t, turn, has_light, stop_sign, lanes, limits,
                 x0, y0, th0, s0)
