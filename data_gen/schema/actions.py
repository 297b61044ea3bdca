"""Action text the model emits, and its numbers (dataset schema v1).

Two formats (DESIGN §8):

* ``waypoints`` (default, the LMDrive convention): five ego-frame waypoints 0.5 s apart and a
  target speed [m/s]; numbers ``[x1, y1, …, x5, y5, v]``::

      waypoints: (1.2,0.0) (2.5,0.1) (3.7,0.2) (4.9,0.4) (6.0,0.6) speed: 2.4

* ``controls``: one control command, numbers ``[steering, throttle, brake]``
  (steering in [−1, 1], left positive; throttle and brake in [0, 1])::

      steering: -0.12 throttle: 0.40 brake: 0.00

``format_action`` rounds to the printed precision (``round_action`` gives the same numbers),
so ``parse_action(format_action(a)) == round_action(a)`` exactly.
"""

from __future__ import annotations

import json
import re

import numpy as np

NUM_WAYPOINTS = 5
WAYPOINT_DT = 0.5  # [s] spacing of the waypoints
WAYPOINT_DECIMALS = 1  # printed decimals of waypoint coordinates [m] and target speed [m/s]
CONTROL_DECIMALS = 2  # printed decimals of steering / throttle / brake
ACTION_FORMATS = ("waypoints", "controls")
ACTION_SIZE = {"waypoints": 2 * NUM_WAYPOINTS + 1, "controls": 3}
STOP_SPEED = 0.5  # [m/s] target speed at or below which an action is a stop
MOVING_SPEED = 1.0  # [m/s] ego speed above which stop vs go is scored

_NUM = r"(-?\d+(?:\.\d+)?)"
_WAYPOINTS_RE = re.compile(
    r"^\s*waypoints:\s*" + r"\s*".join([rf"\(\s*{_NUM}\s*,\s*{_NUM}\s*\)"] * NUM_WAYPOINTS)
    + rf"\s*speed:\s*{_NUM}\s*$"
)
_CONTROLS_RE = re.compile(rf"^\s*steering:\s*{_NUM}\s+throttle:\s*{_NUM}\s+brake:\s*{_NUM}\s*$")


def _check_format(fmt: str) -> None:
    if fmt not in ACTION_FORMATS:
        raise ValueError(f"action format must be one of {list(ACTION_FORMATS)}, got {fmt!r}")


def round_action(numbers, fmt: str = "waypoints") -> np.ndarray:
    """Round action numbers (any leading shape) to the precision the text prints."""
    _check_format(fmt)
    decimals = WAYPOINT_DECIMALS if fmt == "waypoints" else CONTROL_DECIMALS
    return np.round(np.asarray(numbers, dtype=float), decimals) + 0.0  # + 0.0 turns -0.0 into 0.0


def format_action(numbers, fmt: str = "waypoints") -> str:
    """Action text of one action's numbers (see module doc)."""
    _check_format(fmt)
    a = round_action(numbers, fmt)
    if a.shape != (ACTION_SIZE[fmt],):
        raise ValueError(f"a {fmt} action has {ACTION_SIZE[fmt]} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action numbers must be finite, got {a.tolist()}")
    if fmt == "waypoints":
        pts = " ".join(f"({a[2 * i]:.1f},{a[2 * i + 1]:.1f})" for i in range(NUM_WAYPOINTS))
        return f"waypoints: {pts} speed: {a[-1]:.1f}"
    return f"steering: {a[0]:.2f} throttle: {a[1]:.2f} brake: {a[2]:.2f}"


def parse_action(text: str, fmt: str = "waypoints") -> np.ndarray:
    """Numbers of an action text; ``ValueError`` naming the expected form if it does not parse."""
    _check_format(fmt)
    match = (_WAYPOINTS_RE if fmt == "waypoints" else _CONTROLS_RE).match(text or "")
    if match is None:
        example = ("waypoints: (x1,y1) (x2,y2) (x3,y3) (x4,y4) (x5,y5) speed: v" if fmt == "waypoints"
                   else "steering: s throttle: t brake: b")
        raise ValueError(f"cannot parse {fmt} action {text!r}; expected '{example}'")
    return np.array([float(g) for g in match.groups()])


def expert_stops(row: dict) -> bool:
    """Whether ``row`` is a *stop row* of the stop-vs-go check: its expert's target speed (``chosen_action[-1]``)
    is at most ``STOP_SPEED`` while the ego (``scene`` JSON, ``ego.speed``) moves faster than ``MOVING_SPEED``."""
    try:
        return float(row["chosen_action"][-1]) <= STOP_SPEED and json.loads(row["scene"])["ego"]["speed"] > MOVING_SPEED
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise ValueError(f"row {row.get('id')!r}: cannot tell whether its expert stops (needs chosen_action numbers "
                         f"and a scene with ego.speed): {type(exc).__name__}: {exc}") from None
