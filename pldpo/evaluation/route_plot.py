"""A top-down picture of a closed-loop drive: lanes, the route, the ego coloured by speed, actors, events.

    drives = []
    run_suite(suite, agent, repetitions=1, drives=drives)          # the drives keep their record
    paths = write_route_plots(drives, "runs/eval/expert/routes", prefix="expert")

One PNG per run: the road around the route (edges and the lane divider, from the route's
legs and their lane counts), the route centre line up to the route length, the ego
trajectory as a line coloured by speed [km/h], every other actor's track (vehicles blue,
pedestrians green, cyclists purple, parked cars grey squares), and a marker with a label at
every infraction (red) and supervisor takeover (orange).  A user looks at this before
reading any table.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from data_gen.sim import road
from data_gen.sim.scene_batch import BICYCLE, PEDESTRIAN, STATIC, VEHICLE
from pldpo_core.plots import pyplot, save_figure

__all__ = ["plot_drive", "write_route_plots"]

_ACTOR_STYLE = {VEHICLE: ("tab:blue", "vehicle"), PEDESTRIAN: ("tab:green", "pedestrian"),
                BICYCLE: ("tab:purple", "cyclist"), STATIC: ("0.45", "parked car")}
_MARGIN = 25.0  # [m] around the drawn route


def _edges(drive, b: int):
    """(centre (N, 3), right edge (N, 2), divider (N, 2), left edge (N, 2)) of run b's road."""
    line = drive.route_centreline(b)
    route = drive.routes[b]
    s = np.arange(len(line), dtype=float)
    lanes = route.lanes[route.leg_at(s)]
    nx, ny = -np.sin(line[:, 2]), np.cos(line[:, 2])
    def off(d):
        return np.stack([line[:, 0] + d * nx, line[:, 1] + d * ny], -1)
    w = road.LANE_WIDTH
    return line, off(-0.5 * w - road.SHOULDER), off(w * (lanes - 0.5)), off(w * (2 * lanes - 0.5) + road.SHOULDER)


def _junctions(ax, drive, b: int) -> None:
    """The cross road of every junction on the drawn route (grey band), its light or stop sign."""
    route = drive.routes[b]
    for i in np.flatnonzero(route.junction & (route.s0 + route.l_a < drive.length[b] + 20.0)):
        path = road.junction_path(**route.window(int(i)))
        ex, ey, th = (float(v) for v in path.pose(route.l_a[i]))
        lanes = int(route.lanes[i])
        c, s = np.cos(th), np.sin(th)
        f0, f1 = 0.0, road.LEFT_TURN_RADIUS + 0.5 * road.LANE_WIDTH + road.SHOULDER  # the cross road's extent forward
        far = 30.0
        lat0, lat1 = -far, road.LANE_WIDTH * (2 * lanes - 0.5) + far
        corners = [(f0, lat0), (f1, lat0), (f1, lat1), (f0, lat1)]
        xs = [ex + f * c - lat * s for f, lat in corners]
        ys = [ey + f * s + lat * c for f, lat in corners]
        ax.fill(xs, ys, color="0.88", zorder=0)
        mark = "light" if route.has_light[i] else "stop sign" if route.stop_sign[i] else None
        if mark:
            ax.annotate(mark, (ex, ey), xytext=(-8, -12), textcoords="offset points", fontsize=7, color="0.35")


def _actor_tracks(ax, rec) -> None:
    """Every actor's track (a static one as a square); a slot reused by a new actor jumps, and the line breaks."""
    tracks: dict[int, list] = {}
    kinds: dict[int, int] = {}
    for _step, kind, slot, x, y in rec.actors:
        key = slot * 10 + kind
        tracks.setdefault(key, []).append((x, y))
        kinds[key] = kind
    shown = set()
    for key, pts in tracks.items():
        pts = np.array(pts)
        colour, label = _ACTOR_STYLE[kinds[key]]
        lab = label if label not in shown else None
        shown.add(label)
        if kinds[key] == STATIC:
            ax.scatter(pts[:1, 0], pts[:1, 1], marker="s", s=30, color=colour, label=lab, zorder=3)
            continue
        jump = np.hypot(*np.diff(pts, axis=0).T) > 8.0
        for seg in np.split(pts, np.flatnonzero(jump) + 1):
            ax.plot(seg[:, 0], seg[:, 1], color=colour, lw=0.8, alpha=0.7, label=lab)
            lab = None


def _ego_track(fig, ax, ego: np.ndarray) -> None:
    """The ego's path coloured by its speed [km/h], with a colour bar and its start."""
    from matplotlib.collections import LineCollection  # start-up time: matplotlib loads only to draw

    pts = ego[:, :2].reshape(-1, 1, 2)
    lc = LineCollection(np.concatenate([pts[:-1], pts[1:]], axis=1), cmap="viridis", linewidths=3.0, zorder=4)
    lc.set_array(ego[:-1, 2] * 3.6)
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, shrink=0.7, label="ego speed [km/h]")
    ax.scatter(ego[:1, 0], ego[:1, 1], marker="o", color="k", zorder=5, label="start")


def _events(ax, events) -> None:
    """Infractions (red crosses) and supervisor takeovers (orange triangles), labels staggered so that events
    close together stay readable."""
    for n, e in enumerate(sorted(events, key=lambda ev: ev.step)):
        colour = "tab:orange" if e.kind == "takeover" else "tab:red"
        marker = "^" if e.kind == "takeover" else "X"
        ax.scatter([e.x], [e.y], marker=marker, s=120, color=colour, edgecolor="k", zorder=6)
        text = e.kind.replace("collision_", "hit ") + (f" ({e.detail})" if e.kind == "takeover" and e.detail else "")
        ax.annotate(text, (e.x, e.y), xytext=(8, 6 + 11 * (n % 3)), textcoords="offset points", fontsize=8,
                    color=colour, zorder=7)


def _square_view(ax, line: np.ndarray, ego: np.ndarray) -> None:
    """Equal axes [m] on the square that holds the route and the ego's path, plus a margin."""
    lo = np.minimum(line[:, :2].min(0), ego[:, :2].min(0)) - _MARGIN
    hi = np.maximum(line[:, :2].max(0), ego[:, :2].max(0)) + _MARGIN
    span = float((hi - lo).max())
    mid = 0.5 * (lo + hi)
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_drive(drive, b: int, path: str | Path, title: str | None = None) -> Path:
    """Write the picture of run ``b`` of a recorded drive (``RouteDrive(record=True)``) to ``path``."""
    rec = drive.record[b]
    if not rec.ego:
        raise ValueError("this drive has no record: run it with record=True (run_suite(..., drives=[]))")
    line, right, divider, left = _edges(drive, b)
    fig, ax = pyplot().subplots(figsize=(8, 8))
    _junctions(ax, drive, b)
    for edge in (right, left):
        ax.plot(edge[:, 0], edge[:, 1], color="0.2", lw=1.0)
    ax.plot(divider[:, 0], divider[:, 1], color="0.6", lw=0.8, ls="--")
    ax.plot(line[:, 0], line[:, 1], color="tab:orange", lw=1.2, alpha=0.6, label="route")
    _actor_tracks(ax, rec)
    ego = np.array(rec.ego)
    _ego_track(fig, ax, ego)
    _events(ax, list(drive.events[b]) + list(rec.events))
    _square_view(ax, line, ego)
    cfg, seed = drive.runs[b]
    ax.set_title(title or f"{cfg.name} ({cfg.town}, {cfg.weather}), seed {seed}: {drive.termination[b]}")
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, Path(path), dpi=110, tight_bbox=True)


def write_route_plots(drives, out_dir: str | Path, prefix: str = "") -> list[Path]:
    """One PNG per run of every drive, named ``<prefix>-<route>-s<seed>.png``."""
    out = []
    for drive in drives:
        for b, (cfg, seed) in enumerate(drive.runs):
            name = re.sub(r"[^A-Za-z0-9_.+-]", "_", f"{prefix + '-' if prefix else ''}{cfg.name}-s{seed}.png")
            out.append(plot_drive(drive, b, Path(out_dir) / name))
    return out
