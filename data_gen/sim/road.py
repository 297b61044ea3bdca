"""Road geometry in the ego frame: constant-curvature path pieces, projection, drivable bands.

Frame: the ego's pose at scene time, x forward [m], y left [m], heading 0 along +x.

A route path (one *window* of a route, DESIGN §8 "road geometry") is four pieces joined end
to end, starting at the pose (x0, y0, θ0) of the scene frame (the origin by default):

    A: curvature k_a [1/m], length l_a [m]                   (approach: straight or curve)
    B: curvature k_b [1/m], length l_b [m]                   (junction: turn arc or straight crossing)
    C: curvature k_c [1/m], length l_c [m]                   (the next road of the route; 0 m by default)
    D: straight, length EXIT_LENGTH [m]                      (the route continues along the lane)

A constant-curvature piece starting at pose (x0, y0, θ0) reaches, after arc length s,

    x = x0 + s·sinc(k s/2)·cos(θ0 + k s/2),   y = y0 + s·sinc(k s/2)·sin(θ0 + k s/2),   θ = θ0 + k s

(sinc(u) = sin u / u), which is exact for k = 0 too, so straight and curved pieces share one
formula and every array of scenes / candidates is processed without branching.  All
functions broadcast over any leading shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

LANE_WIDTH = 3.5  # [m]
SHOULDER = 0.5  # [m] drivable margin beyond the outermost lane marking
LEFT_TURN_RADIUS = 10.5  # [m] centre-line radius of a left turn through a junction
RIGHT_TURN_RADIUS = 6.5  # [m] centre-line radius of a right turn
JUNCTION_BOX = 14.0  # [m] length of the straight crossing through a junction box
EXIT_LENGTH = 300.0  # [m] length of the straight exit piece
NO_JUNCTION = 1.0e3  # [m] approach length used when no junction lies ahead
STRAIGHT_CURVATURE = 1.0e-9  # [1/m] flatter pieces are projected as lines (error < k s²/2: 2 µm at 60 m)
CURVATURE_CHANGE_TOL = 1.0e-4  # [1/m] neighbouring pieces closer in curvature than this are one shape

# turn codes of a route branch
STRAIGHT, LEFT, RIGHT = 0, 1, 2


_SINC_EPS = float(np.finfo(float).eps)


def _sinc(x):
    """``np.sinc(x)`` = sin(πx) / (πx) of a float array, the same operations without its Python overhead."""
    y = np.pi * x
    y = np.where(y, y, _SINC_EPS)
    return np.sin(y) / y


def broadcast_stack(values, shape: tuple) -> np.ndarray:
    """(len(values),) + ``shape`` floats: each value broadcast to ``shape`` (the tables compiled kernels read)."""
    return np.stack([np.broadcast_to(v, shape) for v in values], dtype=float)


def arc_pose(x0, y0, th0, k, s):
    """Pose after arc length ``s`` [m] on a piece of curvature ``k`` [1/m] (formula in module doc)."""
    half = np.asarray(k) * s / 2.0
    chord = s * _sinc(half / np.pi)
    heading = th0 + half
    return x0 + chord * np.cos(heading), y0 + chord * np.sin(heading), th0 + 2.0 * half


@numba.njit(cache=True, inline="always")
def _project_piece(px, py, piece, i):
    """Project point (px, py) on piece ``piece[:, i]`` = (x0, y0, cos θ0, sin θ0, k, length, and the end
    pose x1, y1, cos θ1, sin θ1): (s in [0, length], signed lateral [m], distance [m]).

    In the piece's start frame (u forward, w left) the arc point at s is (sin(ks)/k, (1 − cos ks)/k),
    so ks = atan2(u k, 1 − w k) and the signed lateral offset (left positive) is 1/k − sign(k)·r with
    r the distance to the circle centre (0, 1/k); a piece flatter than STRAIGHT_CURVATURE is a line
    (s = u, lateral = w).  Points beyond an end are measured to that end pose: lateral = the signed
    distance to it.
    """
    x0, y0, c0, s0, k, length = piece[0, i], piece[1, i], piece[2, i], piece[3, i], piece[4, i], piece[5, i]
    dx, dy = px - x0, py - y0
    u = dx * c0 + dy * s0
    w = -dx * s0 + dy * c0
    if abs(k) < STRAIGHT_CURVATURE:
        s_raw, lat_in = u, w
    else:
        s_raw = math.atan2(u * k, 1.0 - w * k) / k
        lat_in = 1.0 / k - (1.0 if k > 0.0 else -1.0) * math.hypot(u, w - 1.0 / k)
    if 0.0 <= s_raw <= length:
        return s_raw, lat_in, abs(lat_in)
    if s_raw < 0.0:
        s, ex, ey, ce, se = 0.0, x0, y0, c0, s0
    else:
        s, ex, ey, ce, se = length, piece[6, i], piece[7, i], piece[8, i], piece[9, i]
    ddx, ddy = px - ex, py - ey
    lat = (-1.0 if -ddx * se + ddy * ce < 0.0 else 1.0) * math.hypot(ddx, ddy)
    return s, lat, abs(lat)


@numba.njit(cache=True)
def _project_points(px, py, pieces, s_out, lat_out):
    """``Path.project`` of flat points (px, py): ``pieces`` (4, 10, N) the path's pieces A–D at each
    point (``_project_piece``), a piece C of length 0 absent; the nearest piece wins (the earlier on
    ties) and s is counted from the path start."""
    for i in range(px.size):
        best_s, best_lat, best_d, start = 0.0, 0.0, math.inf, 0.0
        for j in range(4):
            length = pieces[j, 5, i]
            if j == 2 and length <= 0.0:
                continue
            s, lat, d = _project_piece(px[i], py[i], pieces[j], i)
            if d < best_d:
                best_s, best_lat, best_d = start + s, lat, d
            start += length
        s_out[i], lat_out[i] = best_s, best_lat


@dataclass
class Path:
    """A four-piece route path (module doc); every field an array of one shared shape."""

    k_a: np.ndarray  # [1/m] approach curvature
    l_a: np.ndarray  # [m] approach length (path start to the junction entry, NO_JUNCTION if none)
    k_b: np.ndarray  # [1/m] curvature through the junction (0 when crossing straight)
    l_b: np.ndarray  # [m] length of the junction piece
    k_c: np.ndarray  # [1/m] curvature of the next road
    l_c: np.ndarray  # [m] length of the next road (0: the route goes straight on after the junction)
    x0: np.ndarray  # [m] start pose of the path in the scene frame
    y0: np.ndarray
    th0: np.ndarray  # [rad]

    def __getitem__(self, idx) -> Path:
        """Index every field alike, e.g. ``path[:, None]`` to broadcast against (S, A) points.

        The piece end poses (``_ends``, computed once per path) are indexed along, not recomputed."""
        out = Path(*(getattr(self, f)[idx] for f in _PATH_FIELDS))
        out.__dict__["_end_poses"] = tuple(tuple(v[idx] for v in pose) for pose in self._ends())
        return out

    def _ends(self):
        """End poses (x, y, heading) of pieces A, B and C (cached: a path's fields are never changed)."""
        ends = self.__dict__.get("_end_poses")
        if ends is None:
            xa, ya, tha = arc_pose(self.x0, self.y0, self.th0, self.k_a, self.l_a)
            xb, yb, thb = arc_pose(xa, ya, tha, self.k_b, self.l_b)
            xc, yc, thc = arc_pose(xb, yb, thb, self.k_c, self.l_c)
            ends = self.__dict__["_end_poses"] = ((xa, ya, tha), (xb, yb, thb), (xc, yc, thc))
        return ends

    @property
    def junction_end(self) -> np.ndarray:
        """[m] arc length where the junction piece ends (the next road starts)."""
        return self.l_a + self.l_b

    def curvature_at(self, s) -> np.ndarray:
        """[1/m] curvature of the piece at arc length ``s``."""
        s = np.asarray(s, dtype=float)
        return np.where(s < self.l_a, self.k_a, np.where(s < self.l_a + self.l_b, self.k_b,
                                                         np.where(s < self.l_a + self.l_b + self.l_c, self.k_c, 0.0)))

    def curvature_change(self, s, horizon=np.inf, tol=CURVATURE_CHANGE_TOL):
        """Where the lane ahead changes shape: (distance [m], curvature after it [1/m]).

        The distance runs along the path from arc length ``s`` to the first piece end beyond
        ``s`` whose following curvature differs from ``curvature_at(s)`` by more than ``tol``
        [1/m] (piece ends of equal curvature, and 0 m pieces, are passed over); (inf,
        ``curvature_at(s)``) where no such end lies within ``horizon`` [m]. E.g. 2 m into a right
        turn arc of 10.2 m followed by a straight road: (8.2, 0.0).
        """
        s = np.asarray(s, dtype=float)
        k_now = self.curvature_at(s)
        dist = np.full(np.broadcast_shapes(s.shape, k_now.shape), np.inf)
        k_next = np.broadcast_to(k_now, dist.shape).copy()
        e_b = self.l_a + self.l_b
        for end in (e_b + self.l_c, e_b, self.l_a):  # farthest first: the nearest change is written last
            k_after = self.curvature_at(end)
            d = end - s
            hit = (d > 0.0) & (d <= horizon) & (np.abs(k_after - k_now) > tol)
            dist = np.where(hit, d, dist)
            k_next = np.where(hit, k_after, k_next)
        return dist, k_next

    def pose(self, s):
        """(x, y, heading) at arc length ``s`` [m] (s broadcasts against the path's shape)."""
        s = np.maximum(np.asarray(s, dtype=float), 0.0)
        (xa, ya, tha), (xb, yb, thb), (xc, yc, thc) = self._ends()
        e_b, e_c = self.l_a + self.l_b, self.l_a + self.l_b + self.l_c
        pa = arc_pose(self.x0, self.y0, self.th0, self.k_a, np.minimum(s, self.l_a))
        pb = arc_pose(xa, ya, tha, self.k_b, np.clip(s - self.l_a, 0.0, self.l_b))
        pc = arc_pose(xb, yb, thb, self.k_c, np.clip(s - e_b, 0.0, self.l_c))
        pd = arc_pose(xc, yc, thc, 0.0, np.maximum(s - e_c, 0.0))
        in_a, in_b, in_c = s <= self.l_a, s <= e_b, s <= e_c
        return tuple(np.where(in_a, a, np.where(in_b, b, np.where(in_c, c, d))) for a, b, c, d in zip(pa, pb, pc, pd))

    def project(self, px, py):
        """Arc length s [m], signed lateral offset [m] (left +) of points (px, py) on the path (compiled:
        ``_project_points``; the points and the path broadcast)."""
        px, py = np.asarray(px, dtype=float), np.asarray(py, dtype=float)
        shape = np.broadcast_shapes(px.shape, py.shape, self.k_a.shape)
        pieces = self._pieces(shape)
        s, lat = np.empty(shape), np.empty(shape)
        _project_points(np.broadcast_to(px, shape).ravel(), np.broadcast_to(py, shape).ravel(),
                        pieces, s.reshape(-1), lat.reshape(-1))
        return s, lat

    def _pieces(self, shape: tuple) -> np.ndarray:
        """(4, 10, N) ``_project_points``' table of the pieces A–D broadcast to points of ``shape`` (cached per
        shape: a rollout projects onto one path at every step)."""
        cache = self.__dict__.setdefault("_pieces_by_shape", {})
        if shape not in cache:
            (xa, ya, tha), (xb, yb, thb), (xc, yc, thc) = self._ends()
            poses = [(x, y, np.cos(th), np.sin(th)) for x, y, th in ((self.x0, self.y0, self.th0), (xa, ya, tha),
                                                                     (xb, yb, thb), (xc, yc, thc))]
            xd, yd, cd, sd = poses[3]
            poses.append((xd + EXIT_LENGTH * cd, yd + EXIT_LENGTH * sd, cd, sd))  # the exit's end
            curvature_length = ((self.k_a, self.l_a), (self.k_b, self.l_b), (self.k_c, self.l_c), (0.0, EXIT_LENGTH))
            pieces = broadcast_stack([v for j, (k, length) in enumerate(curvature_length)
                                      for v in (*poses[j], k, length, *poses[j + 1])], shape)
            cache[shape] = pieces.reshape(4, 10, -1)
        return cache[shape]


_PATH_FIELDS = ("k_a", "l_a", "k_b", "l_b", "k_c", "l_c", "x0", "y0", "th0")


def junction_path(k_a, l_a, turn, k_c=0.0, l_c=0.0, x0=0.0, y0=0.0, th0=0.0, has_junction=None) -> Path:
    """Route path for ``turn`` (STRAIGHT / LEFT / RIGHT) at a junction entered after ``l_a`` m.

    ``has_junction`` (bool array, default ``l_a < NO_JUNCTION``) False: the road goes on
    without a junction (piece B is a 0 m straight, so C follows A directly).
    """
    turn = np.asarray(turn)
    k_b = np.select([turn == LEFT, turn == RIGHT], [1.0 / LEFT_TURN_RADIUS, -1.0 / RIGHT_TURN_RADIUS], 0.0)
    l_b = np.select([turn == LEFT, turn == RIGHT],
                    [np.pi / 2 * LEFT_TURN_RADIUS, np.pi / 2 * RIGHT_TURN_RADIUS], JUNCTION_BOX)
    if has_junction is not None:
        k_b, l_b = np.where(has_junction, k_b, 0.0), np.where(has_junction, l_b, 0.0)
    # without a junction the approach is a curve: keep at most half a circle so it never loops
    # back on itself (the straight exit piece continues from there)
    l_a = np.where(np.asarray(l_a) >= NO_JUNCTION, np.minimum(l_a, np.pi / np.maximum(np.abs(k_a), STRAIGHT_CURVATURE)), l_a)
    vals = (k_a, l_a, k_b, l_b, k_c, l_c, x0, y0, th0)
    shape = np.broadcast_shapes(*(np.shape(v) for v in vals), turn.shape)
    return Path(*(np.broadcast_to(np.asarray(v, dtype=float), shape).copy() for v in vals))


def drivable_excess(px, py, k_a, l_a, branches: np.ndarray, left_w, right_w, **window):
    """How far [m] points lie outside the drivable area (0 inside).

    The drivable area is the union, over the junction branches present (``branches``: (..., 3)
    bool for STRAIGHT, LEFT, RIGHT; a road without a junction has only STRAIGHT), of the band
    [−right_w, +left_w] around each branch's path; ``left_w``/``right_w`` are measured from the
    ego lane centre and include the oncoming lanes and the shoulder.  ``window``: the other
    ``junction_path`` arguments (the next road, the start pose, ``has_junction``); the next
    road is the route's, so it is exact on the route's branch only.
    """
    paths = tuple(junction_path(k_a, l_a, turn, **window) for turn in (STRAIGHT, LEFT, RIGHT))
    return excess_beyond(px, py, paths, branches, left_w, right_w)


def excess_beyond(px, py, paths: tuple[Path, Path, Path], branches: np.ndarray, left_w, right_w):
    """``drivable_excess`` of points (px, py) given the window's path along each branch (STRAIGHT, LEFT, RIGHT)."""
    best = np.full(np.broadcast_shapes(np.shape(px), np.shape(paths[0].k_a)), np.inf)
    for turn, path in enumerate(paths):
        if not np.any(branches[..., turn]):
            continue
        _, lat = path.project(px, py)
        excess = np.maximum(np.maximum(lat - left_w, -lat - right_w), 0.0)
        best = np.where(branches[..., turn], np.minimum(best, excess), best)
    return best


def cross_lane(entry_x, entry_y, entry_th, from_right, dist, lanes=1):
    """Pose of a cross-road vehicle ``dist`` [m] before the junction, and its stop line.

    In the approach frame at the junction entry (f forward, l left): the cross road's lane
    heading left is the ego's left-turn exit lane, f = LEFT_TURN_RADIUS, and traffic in it
    comes from the right (l = −dist); the lane heading right is the right-turn exit lane,
    f = RIGHT_TURN_RADIUS, with traffic from the left (l = w + dist, w = the road width left
    of the ego lane centre).  Stop lines sit 1 m outside the ego road's edges.  Returns
    (x, y, yaw, line_x, line_y), broadcasting over the inputs.
    """
    from_right = np.asarray(from_right)
    left_edge = LANE_WIDTH * (2 * np.asarray(lanes) - 0.5) + SHOULDER
    right_edge = 0.5 * LANE_WIDTH + SHOULDER
    f = np.where(from_right, LEFT_TURN_RADIUS, RIGHT_TURN_RADIUS)
    lat = np.where(from_right, -right_edge - dist, left_edge + dist)
    lat_line = np.where(from_right, -right_edge - 1.0, left_edge + 1.0)
    c, s = np.cos(entry_th), np.sin(entry_th)
    x, y = entry_x + f * c - lat * s, entry_y + f * s + lat * c
    lx, ly = entry_x + f * c - lat_line * s, entry_y + f * s + lat_line * c
    yaw = entry_th + np.where(from_right, np.pi / 2, -np.pi / 2)
    return x, y, yaw, lx, ly
