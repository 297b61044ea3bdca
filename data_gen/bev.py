"""Bird's-eye-view raster of one scene: what the ego perceives, as a (C, H, W) uint8 image (numpy only).

    from data_gen.bev import render_bev, CHANNELS
    raster = render_bev(row["scene"])        # (7, 64, 64) uint8, dict or JSON text of DESIGN §6

The raster is drawn from the scene JSON alone, so it is identical in data generation, at data-load
time and in closed loop (the closed-loop policy observes scene dicts too). It is deterministic:
no randomness, the same scene gives the same bytes.

Grid, in the ego frame of DESIGN §6 (x forward [m], y left [m]), drawn like the scene picture of
``pldpo data-report --show`` (x up, y to the left)::

    row i    (0 = top):   x = X_MAX - (i + 0.5) · DX      x ∈ [-12, 52) m, DX = 1.0 m/px
    column j (0 = left):  y = Y_MAX - (j + 0.5) · DY      y ∈ [-16, 16) m, DY = 0.5 m/px

The ego (not drawn) stands at row 51-52, columns 31-32. Channels (``CHANNELS``, 0 or 255 unless said):

0 ``drivable``  the ego road along ``road.curvature`` (own lane, the oncoming lane, a second
                 lane left / right when open), up to the junction; at ``road.junction_ahead_m`` a
                 cross road 14 m wide over the whole width, and the road beyond it
1 ``lanes``     lane boundaries of the ego road (the outer edges included)
2 ``route``     the commanded path: along the lane to the junction, then a left (radius
                 ``LEFT_RADIUS``) or right (``RIGHT_RADIUS``) arc or straight on; a lane change
                 shifts one lane over ``CHANGE_M``; ``follow`` follows the lane
3 ``vehicles``  moving or standing vehicles (4.6 × 1.9 m boxes along their velocity)
4 ``vulnerable`` pedestrians (0.6 × 0.6 m) and cyclists (1.8 × 0.7 m)
5 ``static``    parked cars / static obstacles (4.2 × 1.8 m)
6 ``light``     the stop line across the ego lane at ``signal.distance_m``: red 255, yellow 170,
                 green 85, stop sign 128

Every actor marks at least the pixel of its centre (a pedestrian is smaller than a pixel);
actors outside the grid are left out. ``render_bev`` takes under 1 ms per scene.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping

import numpy as np

from data_gen.schema.scene import validate_scene
from data_gen.schema.vocab import ACTOR_SIZE

__all__ = ["CHANNELS", "HEIGHT", "WIDTH", "X_MAX", "Y_MAX", "DX", "DY", "LANE_W", "render_bev", "world_to_pixel",
           "pixel_centres"]

CHANNELS = ("drivable", "lanes", "route", "vehicles", "vulnerable", "static", "light")
HEIGHT, WIDTH = 64, 64  # [px] rows (x), columns (y)
X_MAX = 52.0  # [m] forward edge of the grid
Y_MAX = 16.0  # [m] left edge of the grid
DX = 1.0  # [m/px] along x (rows)
DY = 0.5  # [m/px] along y (columns)
LANE_W = 3.5  # [m] lane width (as data_gen.generation.row_view draws it)
JUNCTION_BOX = 14.0  # [m] length of the junction (cross road width)
LEFT_RADIUS = 10.0  # [m] radius of the commanded left turn
RIGHT_RADIUS = 6.0  # [m] radius of the commanded right turn
CHANGE_M = 15.0  # [m] length of a commanded lane change
ROUTE_AHEAD_M = 50.0  # [m] route drawn this far
X_REAR_M = 12.0  # [m] the grid's rear edge (-x)
MARK_HALF_W = 0.3  # [m] half width of a drawn line (lane boundary, route, stop line)
_ACTOR_CHANNEL = {"vehicle": 3, "pedestrian": 4, "bicycle": 4, "static": 5}
_LIGHT_VALUE = {"red": 255, "yellow": 170, "green": 85}
STOP_SIGN_VALUE = 128


def pixel_centres() -> tuple[np.ndarray, np.ndarray]:
    """(X, Y), each (H, W) [m]: ego-frame coordinates of every pixel centre."""
    x = X_MAX - (np.arange(HEIGHT) + 0.5) * DX  # (H,)
    y = Y_MAX - (np.arange(WIDTH) + 0.5) * DY  # (W,)
    return np.broadcast_to(x[:, None], (HEIGHT, WIDTH)), np.broadcast_to(y[None, :], (HEIGHT, WIDTH))


_X, _Y = pixel_centres()


def world_to_pixel(x: float, y: float) -> tuple[int, int] | None:
    """(row, column) of the pixel holding ego-frame point (x, y) [m], or None outside the grid."""
    i, j = math.floor((X_MAX - x) / DX), math.floor((Y_MAX - y) / DY)
    return (i, j) if 0 <= i < HEIGHT and 0 <= j < WIDTH else None


def _lane_coords(k: float) -> tuple[np.ndarray, np.ndarray]:
    """(s, lat), each (H, W): arc length along the curvature-k lane centre through the ego and the
    signed offset to its left [m], of every pixel centre (the inverse of ``row_view._arc``)."""
    if abs(k) < 1e-9:
        return _X, _Y
    r = 1.0 / k  # centre of the curve at (0, r)
    dist = np.hypot(_X, _Y - r)
    if r > 0:
        lat = r - dist
        theta = np.arctan2(_X, r - _Y)
    else:
        lat = r + dist
        theta = np.arctan2(-_X, _Y - r)
    return r * theta, lat


def _polyline(points: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels within ``MARK_HALF_W`` (or half a pixel) of the densely sampled ``points`` (N, 2)."""
    out = np.zeros((HEIGHT, WIDTH), dtype=bool)
    i = np.floor((X_MAX - points[:, 0]) / DX).astype(int)
    j = np.floor((Y_MAX - points[:, 1]) / DY).astype(int)
    keep = (i >= 0) & (i < HEIGHT) & (j >= 0) & (j < WIDTH)
    out[i[keep], j[keep]] = True
    return out


def _route_points(scene: Mapping, k: float) -> np.ndarray:
    """(N, 2) ego-frame points every 0.25 m along the commanded path (module doc)."""
    command = scene["command"]
    j = scene["road"]["junction_ahead_m"]
    step = 0.25
    s = np.arange(0.0, ROUTE_AHEAD_M, step)
    lat = np.zeros_like(s)
    if command in ("change_left", "change_right"):
        sign = 1.0 if command == "change_left" else -1.0
        lat = sign * LANE_W * np.clip(s / CHANGE_M, 0.0, 1.0)
    turn = command in ("left", "right") and j is not None
    if turn:
        s = s[s <= j]
        lat = lat[: len(s)]
    th = k * s
    if abs(k) < 1e-9:
        pts = np.stack([s, lat], axis=1)
    else:
        pts = np.stack([np.sin(th) / k - lat * np.sin(th), (1 - np.cos(th)) / k + lat * np.cos(th)], axis=1)
    if turn:
        radius = LEFT_RADIUS if command == "left" else RIGHT_RADIUS
        sign = 1.0 if command == "left" else -1.0
        phi = np.arange(0.0, math.pi / 2, step / radius)
        start = pts[-1] if len(pts) else np.zeros(2)
        arc = np.stack([start[0] + radius * np.sin(phi), start[1] + sign * radius * (1 - np.cos(phi))], axis=1)
        end = arc[-1] if len(arc) else start
        tail = np.arange(step, ROUTE_AHEAD_M, step)
        exit_ = np.stack([np.full_like(tail, end[0]), end[1] + sign * tail], axis=1)
        pts = np.concatenate([pts, arc, exit_])
    return pts


def _actor_mask(a: Mapping, k: float) -> np.ndarray:
    """(H, W) bool: the actor's box, oriented along its velocity (along the lane when slow)."""
    length, width = ACTOR_SIZE[a["kind"]]
    speed = math.hypot(a["vx"], a["vy"])
    h = math.atan2(a["vy"], a["vx"]) if speed > 0.3 else k * a["x"]
    c, s = math.cos(h), math.sin(h)
    dx, dy = _X - a["x"], _Y - a["y"]
    along, across = dx * c + dy * s, -dx * s + dy * c
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    centre = world_to_pixel(a["x"], a["y"])
    if centre is not None:
        inside[centre] = True
    return inside


def render_bev(scene: Mapping | str) -> np.ndarray:
    """(C, H, W) = (7, 64, 64) uint8 raster of ``scene`` (a dict or its JSON text; module doc).

    The scene is validated first (``data_gen.schema.scene.validate_scene``: a bad one raises ``SceneError``
    naming the field).
    """
    if isinstance(scene, str):
        scene = json.loads(scene)
    validate_scene(scene)
    road, sig = scene["road"], scene["signal"]
    k = float(road["curvature"])
    j = road["junction_ahead_m"]
    out = np.zeros((len(CHANNELS), HEIGHT, WIDTH), dtype=np.uint8)

    # 0 drivable, 1 lanes: the ego road up to the junction, the cross road, the road beyond
    s, lat = _lane_coords(k)
    left_edge = LANE_W * (0.5 + 1 + (1 if road["lanes_left_open"] else 0))  # own + oncoming (+ second)
    right_edge = -LANE_W * (0.5 + (1 if road["lanes_right_open"] else 0))
    end = j if j is not None else math.inf
    along = (s <= end) & (s >= -X_REAR_M) & (np.abs(k * s) <= 0.75 * math.pi)  # at most 3/4 of a half circle
    on_road = (lat <= left_edge) & (lat >= right_edge) & along
    lines = np.zeros((HEIGHT, WIDTH), dtype=bool)
    for e in np.arange(right_edge, left_edge + 1e-6, LANE_W):
        lines |= (np.abs(lat - e) <= max(MARK_HALF_W, DY / 2)) & along
    if j is not None:
        cross = (_X >= j) & (_X <= j + JUNCTION_BOX)
        beyond = (_X > j + JUNCTION_BOX) & (_Y <= left_edge) & (_Y >= right_edge)
        on_road |= cross | beyond
        for e in np.arange(right_edge, left_edge + 1e-6, LANE_W):
            lines |= (np.abs(_Y - e) <= max(MARK_HALF_W, DY / 2)) & (_X > j + JUNCTION_BOX)
    out[0][on_road] = 255
    out[1][lines] = 255

    # 2 route
    out[2][_polyline(_route_points(scene, k))] = 255

    # 3-5 actors
    for a in scene["actors"]:
        out[_ACTOR_CHANNEL[a["kind"]]][_actor_mask(a, k)] = 255

    # 6 light state: the stop line across the ego lane
    d = sig["distance_m"]
    value = _LIGHT_VALUE.get(sig["state"], STOP_SIGN_VALUE if sig["stop_sign"] else 0)
    if value and d is not None:
        line = (np.abs(s - d) <= max(MARK_HALF_W, DX / 2)) & (np.abs(lat) <= LANE_W / 2)
        out[6][line] = value
    return out


#: RGB of each channel in :func:`bev_rgb` (drawn in this order, later on top)
_RGB = {"drivable": (70, 70, 70), "lanes": (200, 200, 200), "route": (40, 160, 255), "vehicles": (30, 90, 230),
        "vulnerable": (255, 150, 0), "static": (150, 150, 150), "light": (255, 40, 40)}


def bev_rgb(raster: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 colour picture of a (C, H, W) raster, for reports (channels drawn over each other;
    the light channel in red, yellow or green by its value)."""
    img = np.zeros((raster.shape[1], raster.shape[2], 3), dtype=np.uint8)
    for c, name in enumerate(CHANNELS):
        on = raster[c] > 0
        colour = np.array(_RGB[name], dtype=np.uint8)
        if name == "light":
            v = raster[c]
            img[v == 255] = (255, 40, 40)
            img[v == 170] = (255, 210, 0)
            img[v == 85] = (40, 200, 40)
            img[v == STOP_SIGN_VALUE] = (200, 0, 200)
            continue
        img[on] = colour
    return img
