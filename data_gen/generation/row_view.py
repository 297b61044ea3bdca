"""One dataset row as a top-down picture: ``pldpo data-report DIR --show ID``.

The picture is drawn from the row alone, in the ego frame (x forward [m] drawn upwards, y left
[m] drawn to the left): the road from the scene JSON (the ego lane along ``road.curvature``,
neighbour lanes marked open, the junction box at ``road.junction_ahead_m``, the stop line in the
light's colour), the perceived actors (kind, id, velocity arrow), the chosen candidate in green
and each rejected one in red with its rank, family, severity and main risk component, and
the prompt under it. Top right, the row's BEV raster (``data_gen.bev``, what ``model.vision=bev``
feeds the model), its channels drawn over each other; :func:`draw_bev` draws every channel.

Trajectories. A row may carry the rolled-out ego path of every candidate in an optional
field ``ROLLOUT_FIELD = "rollouts"``: a list (or its JSON text), one entry per candidate in the
order [chosen, *rejected], each a list of ego-frame points [[x, y], ...] [m] (any spacing).
When the field is there the rollouts are drawn; otherwise the candidates' waypoints
(``data_gen.schema.actions.parse_action`` of the action text, the origin prepended) are drawn and the
legend says so. Controls-format rows have no waypoints: only the scene is drawn.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

from data_gen.bev import CHANNELS, DX, DY, bev_rgb, render_bev
from data_gen.generation.label_checks import row_scene
from data_gen.generation.report import DEFAULT_WEIGHTS, load_dataset_rows, load_run_config, main_component
from data_gen.schema.actions import parse_action
from data_gen.schema.vocab import ACTOR_SIZE
from pldpo_core.plots import pyplot, save_figure

__all__ = ["ROLLOUT_FIELD", "candidate_paths", "draw_row", "draw_bev", "find_row"]

ROLLOUT_FIELD = "rollouts"  # optional row field: [[x, y], ...] per candidate [chosen, *rejected]
LANE_W = 3.5  # [m] lane width drawn
JUNCTION_BOX = 14.0  # [m] junction box length drawn
_ACTOR_COLOUR = {"vehicle": "tab:blue", "bicycle": "tab:purple", "static": "dimgray", "pedestrian": "tab:orange"}
_LIGHT_COLOUR = {"red": "red", "yellow": "gold", "green": "green"}


def find_row(rows: list[dict], row_id: str) -> dict:
    """The row whose ``id`` is ``row_id`` (a ValueError listing a few ids otherwise)."""
    for r in rows:
        if r.get("id") == row_id:
            return r
    some = ", ".join(str(r.get("id")) for r in rows[:3])
    raise ValueError(f"no row with id {row_id!r} (ids look like {some}, …)")


def candidate_paths(row: dict) -> tuple[list[list[tuple[float, float]]], bool]:
    """([chosen path, *rejected paths] as (x, y) lists, True when they are rollouts).

    Rollouts come from the optional ``ROLLOUT_FIELD``; otherwise the waypoints of the action texts,
    from the origin: e.g. "waypoints: (1.0,0.0) (2.0,0.0) (3.0,0.1) (4.0,0.2) (5.0,0.4) speed: 2.0" ->
    [(0, 0), (1, 0), (2, 0), (3, 0.1), (4, 0.2), (5, 0.4)]. Controls rows give empty paths.
    """
    roll = row.get(ROLLOUT_FIELD)
    if roll:
        roll = json.loads(roll) if isinstance(roll, str) else roll
        return [[(float(p[0]), float(p[1])) for p in path] for path in roll], True
    paths = []
    for text in [row["chosen"], *row["rejected"]]:
        if row.get("action_format", "waypoints") != "waypoints":
            paths.append([])
            continue
        a = parse_action(text, "waypoints")
        paths.append([(0.0, 0.0)] + [(float(a[2 * i]), float(a[2 * i + 1])) for i in range(5)])
    return paths, False


def _arc(k: float, s: float, lat: float) -> tuple[float, float]:
    """Ego-frame point s [m] along the curvature-k lane centre, lat [m] to its left."""
    th = k * s
    if abs(k) < 1e-9:
        return s, lat
    return math.sin(th) / k - lat * math.sin(th), (1 - math.cos(th)) / k + lat * math.cos(th)


def _plot(ax, xs, ys, **kw) -> None:
    """Plot ego-frame points: y left drawn to the left, x forward drawn up."""
    ax.plot([-y for y in ys], xs, **kw)


def _road_span(scene: dict) -> tuple[float, float]:
    """(back, end) [m] of the road drawn along x: behind the ego to the last actor, ahead to the
    junction or 50 m, at most 3/4 of a half circle of the curve."""
    road = scene["road"]
    k, j = road["curvature"], road["junction_ahead_m"]
    end = min(j, 50.0) if j is not None else 50.0
    if abs(k) > 1e-9:
        end = min(end, 0.75 * math.pi / abs(k))
    back = min([0.0] + [a["x"] for a in scene["actors"]]) - 5.0
    return back, end


def _draw_road(ax, scene: dict) -> None:
    """Lane boundaries along the curve up to the junction, the junction box and the stop line."""
    from matplotlib.patches import Rectangle  # start-up time: matplotlib only when a figure is drawn

    road, sig = scene["road"], scene["signal"]
    k, j = road["curvature"], road["junction_ahead_m"]
    back, end = _road_span(scene)
    steps = [back + (end - back) * i / 80 for i in range(81)]
    lanes_left = 1 + (1 if road["lanes_left_open"] else 0)  # + the oncoming (or second same-way) lane
    lanes_right = 1 if road["lanes_right_open"] else 0
    edges = [LANE_W * (0.5 + i) for i in range(lanes_left + 1)] + [-LANE_W * (0.5 + i) for i in range(lanes_right + 1)]
    for e in edges:
        outer = e in (LANE_W * (0.5 + lanes_left), -LANE_W * (0.5 + lanes_right))
        pts = [_arc(k, s, e) for s in steps]
        _plot(ax, [p[0] for p in pts], [p[1] for p in pts], color="black" if outer else "gray",
              lw=1.2 if outer else 0.8, ls="-" if outer or abs(e) == LANE_W / 2 and e < 0 else "--")
    if j is not None:
        ax.add_patch(Rectangle((-JUNCTION_BOX / 2, j), JUNCTION_BOX, JUNCTION_BOX, color="lightgray", alpha=0.5,
                               zorder=0))
    if sig["state"] != "none" and sig["distance_m"] is not None:
        d = sig["distance_m"]
        colour = _LIGHT_COLOUR.get(sig["state"], "black")
        ax.plot([LANE_W / 2, -LANE_W / 2], [d, d], color=colour, lw=3)
        ax.text(-LANE_W / 2 - 0.5, d, f"{sig['state']} light", color=colour, va="center", ha="left", fontsize=8)


def _actor_corners(a: dict, heading: float) -> list[tuple[float, float]]:
    """Ego-frame corners [m] of actor ``a``'s rectangle (ACTOR_SIZE) at ``heading`` [rad]."""
    length, width = ACTOR_SIZE[a["kind"]]
    c, s = math.cos(heading), math.sin(heading)
    return [(a["x"] + dx * c - dy * s, a["y"] + dx * s + dy * c)
            for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2),
                           (-length / 2, -width / 2), (-length / 2, width / 2))]


def _draw_actors(ax, scene: dict) -> None:
    """The ego box and each perceived actor: its box (heading along its velocity above 0.3 m/s, else
    along the lane), velocity arrow and label."""
    from matplotlib.patches import Polygon, Rectangle  # start-up time: matplotlib only when a figure is drawn

    k = scene["road"]["curvature"]
    ax.add_patch(Rectangle((-0.95, -2.3), 1.9, 4.6, color="black", alpha=0.8))
    for a in scene["actors"]:
        kind = a["kind"]
        speed = math.hypot(a["vx"], a["vy"])
        h = math.atan2(a["vy"], a["vx"]) if speed > 0.3 else k * a["x"]
        corners = _actor_corners(a, h)
        ax.add_patch(Polygon([(-y, x) for x, y in corners], closed=True, color=_ACTOR_COLOUR[kind], alpha=0.8))
        if speed > 0.3:
            ax.arrow(-a["y"], a["x"], -a["vy"], a["vx"], head_width=0.6, color=_ACTOR_COLOUR[kind], alpha=0.7)
        ax.text(-a["y"] + 1.2, a["x"], f"{kind} {a['id']}", fontsize=7, color=_ACTOR_COLOUR[kind])


def _draw_candidates(ax, row: dict, weights: dict) -> list[list[tuple[float, float]]]:
    """The chosen path in green and each rejected one in red with rank, family, risk and main risk
    component in the legend; returns the paths (``candidate_paths``)."""
    paths, rollouts = candidate_paths(row)
    comps = json.loads(row["risk_components"]) if row.get("risk_components") else []
    what = "rollout" if rollouts else "waypoints"
    for i, path in enumerate(paths):
        if not path:
            continue
        xs, ys = [p[0] for p in path], [p[1] for p in path]
        main = main_component(comps[i], weights) if i < len(comps) else "?"
        if i == 0:
            label = f"chosen {what} (risk {row['chosen_risk']:.2f}, main: {main})"
            _plot(ax, xs, ys, color="green", lw=2.5, marker="o", ms=3, label=label, zorder=5)
        else:
            fam = (row.get("rejected_family") or ["?"] * i)[i - 1]
            risk = row["rejected_risk"][i - 1]
            label = f"rejected #{i} {what}: {fam} (risk {risk:.2f}, main: {main})"
            _plot(ax, xs, ys, color="red", lw=1.6, marker="o", ms=2.5, alpha=max(0.35, 1.0 - 0.2 * (i - 1)),
                  label=label, zorder=4)
            ax.text(-ys[-1], xs[-1] + 0.6, f"#{i}", color="red", fontsize=8, ha="center")
    if paths and not rollouts:
        ax.plot([], [], " ", label="(rows carry no rollout trajectories: waypoints drawn)")
    return paths


def _frame_axes(ax, row: dict, scene: dict, paths: list) -> None:
    """Axis limits around the paths, actors and junction, the equal-aspect frame, labels, title, legend."""
    from matplotlib.ticker import FuncFormatter  # start-up time: matplotlib only when a figure is drawn

    j = scene["road"]["junction_ahead_m"]
    xs_all = [p[0] for path in paths for p in path] + [a["x"] for a in scene["actors"]]
    xmax = max([20.0, (j + JUNCTION_BOX) if j is not None and j < 50 else 0.0] + xs_all) + 5
    xmin = min([-6.0] + [a["x"] for a in scene["actors"]]) - 4
    ax.set_ylim(xmin, xmax)
    half = max(12.0, 0.4 * (xmax - xmin))
    ax.set_xlim(-half, half)
    ax.set_aspect("equal")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{-v:g}"))  # the axis shows -y: label y
    ax.set_xlabel("left  ←  y [m]  →  right")
    ax.set_ylabel("x forward [m]")
    ax.set_title(f"{row.get('id', '')}  ({row.get('scene_type', '')}, command {scene['command']}, "
                 f"ego {scene['ego']['speed'] * 3.6:.0f} km/h)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(-0.1, -0.07), frameon=False)


def draw_row(row: dict, out: str | Path, weights: dict | None = None) -> Path:
    """Draw ``row`` (module doc) into the PNG ``out``; returns its path."""
    plt = pyplot()
    scene = row_scene(row)
    fig = plt.figure(figsize=(7.5, 9.0))
    ax = fig.add_axes((0.10, 0.34, 0.86, 0.62))
    _draw_road(ax, scene)
    _draw_actors(ax, scene)
    paths = _draw_candidates(ax, row, weights or DEFAULT_WEIGHTS)
    _frame_axes(ax, row, scene, paths)
    _bev_inset(fig, scene)
    wrapped = "\n".join(textwrap.wrap(row.get("prompt", ""), 110))
    fig.text(0.04, 0.16, wrapped, fontsize=7.5, va="top", family="monospace")
    return save_figure(fig, Path(out), dpi=110)


def _bev_inset(fig, scene: dict) -> None:
    """The scene's BEV raster, top right (x up, y to the left, the picture's orientation)."""
    inset = fig.add_axes((0.80, 0.70, 0.18, 0.26))
    inset.imshow(bev_rgb(render_bev(scene)), interpolation="nearest", aspect=DX / DY)
    inset.set_title("BEV raster (model input)", fontsize=7)
    inset.set_xticks([])
    inset.set_yticks([])


def draw_bev(scene: dict | str, out: str | Path, title: str = "") -> Path:
    """Every channel of the scene's BEV raster (``data_gen.bev``) and their composite, one PNG."""
    plt = pyplot()
    raster = render_bev(scene)
    fig, axes = plt.subplots(1, len(CHANNELS) + 1, figsize=(2.0 * (len(CHANNELS) + 1), 3.6))
    axes[0].imshow(bev_rgb(raster), interpolation="nearest", aspect=DX / DY)
    axes[0].set_title("composite", fontsize=8)
    for ax, name, channel in zip(axes[1:], CHANNELS, raster):
        ax.imshow(channel, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect=DX / DY)
        ax.set_title(name, fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or "BEV raster, ego frame: x forward up (52 m … -12 m), y left to the left (16 m … -16 m)",
                 fontsize=8)
    out = save_figure(fig, Path(out), dpi=100, tight_bbox=True)
    return out


def show(path: str | Path, row_id: str, out: str | Path | None = None) -> Path:
    """Draw row ``row_id`` of the dataset in ``path`` to ``out`` (default ``path/report/<id>.png``)."""
    row = find_row(load_dataset_rows(path), row_id)
    cfg = load_run_config(path)
    weights = dict(DEFAULT_WEIGHTS)
    weights.update({k: float(v) for k, v in (cfg.get("risk") or {}).items() if isinstance(v, (int, float))})
    return draw_row(row, out if out is not None else Path(path) / "report" / f"{row_id}.png", weights)
