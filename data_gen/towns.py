"""Town families and routes: the layer above road geometry.

A *town family* holds the parameters a road network is drawn from (junction spacing, lane
counts, curvature, speed limits, traffic and pedestrian density, weather mix).  A *route* is
a seeded sequence of road segments through such a town; data generation draws scenes at
segments of a route, and closed-loop driving chains the segments into one world polyline
(``Route.centreline``).  Eight families ship; ``town01`` (CARLA's small town: one lane each
way, T-junctions and lights, 30 km/h) is the training family.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from data_gen import road

KMH = 1.0 / 3.6  # [m/s per km/h]
SEGMENT_KINDS = ("straight", "curve", "junction4", "tjunction")
WEATHERS = ("clear", "rain", "fog", "night")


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
    """A seeded sequence of segments; every array has one entry per segment."""

    town: str
    index: int
    kind: np.ndarray  # index into SEGMENT_KINDS
    length: np.ndarray  # [m] along the route
    lanes: np.ndarray  # same-direction lanes
    speed_limit: np.ndarray  # [m/s]
    curvature: np.ndarray  # [1/m] of curve segments (0 otherwise)
    has_light: np.ndarray  # bool, junctions only
    turn: np.ndarray  # road.STRAIGHT / LEFT / RIGHT taken at a junction

    def centreline(self, spacing: float = 1.0) -> np.ndarray:
        """(N, 3) world poses (x, y, heading) of the route centre line every ``spacing`` m."""
        poses, x, y, th = [], 0.0, 0.0, 0.0
        for kind, length, k, turn in zip(self.kind, self.length, self.curvature, self.turn):
            if SEGMENT_KINDS[kind] in ("junction4", "tjunction"):
                path = road.junction_path(0.0, 0.0, turn)
                k_seg, length = float(path.k_b), float(path.l_b)
            else:
                k_seg = float(k)
            s = np.arange(0.0, length, spacing)
            px, py, pth = road.arc_pose(x, y, th, k_seg, s)
            poses.append(np.stack([px, py, pth], axis=-1))
            x, y, th = (float(v) for v in road.arc_pose(x, y, th, k_seg, length))
        return np.concatenate(poses, axis=0)


def route_seed(town: str, index: int) -> np.random.SeedSequence:
    """Seed of route ``index`` of ``town``: fixed by the names, independent of any run seed."""
    return np.random.SeedSequence([zlib.crc32(town.encode()), int(index)])


def build_route(town: TownFamily, index: int, num_segments: int = 24) -> Route:
    """Draw route ``index`` of ``town``: junctions and (straight | curve) roads in between.

    Every route holds at least one 4-way and one T-junction, a straight and a curve, so any
    scene type can be drawn on any route.
    """
    rng = np.random.default_rng(route_seed(town.name, index))
    is_junction = rng.random(num_segments) < town.junction_share
    is_t = rng.random(num_segments) < town.t_junction_share
    is_curve = rng.random(num_segments) < town.curve_share
    kind = np.where(is_junction, np.where(is_t, 3, 2), np.where(is_curve, 1, 0))
    kind[:4] = rng.permutation([0, 1, 2, 3])  # guarantee every kind on every route
    length = np.where(kind >= 2, road.JUNCTION_BOX, rng.uniform(40.0, 160.0, num_segments))
    lanes = rng.choice(np.array(town.lanes_per_direction), num_segments)
    limits = rng.choice(np.array(town.speed_limits_kmh), num_segments) * KMH
    k_mag = rng.uniform(*town.curvature_range, num_segments)
    curvature = np.where(kind == 1, k_mag * rng.choice([-1.0, 1.0], num_segments), 0.0)
    has_light = (kind >= 2) & (rng.random(num_segments) < town.light_share)
    turn = np.where(kind == 3, rng.choice([road.LEFT, road.RIGHT], num_segments),
                    rng.choice([road.STRAIGHT, road.LEFT, road.RIGHT], num_segments))
    turn = np.where(kind >= 2, turn, road.STRAIGHT)
    return Route(town.name, int(index), kind, length, lanes, limits, curvature, has_light, turn)
