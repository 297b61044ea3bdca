"""Named risk components of a rollout, severity, risk level (DESIGN §8).

Components (raw values, stored per candidate in the dataset so every ranking is explained):

    collision_vehicle / _pedestrian / _bicycle / _static   0 or 1
    collision_speed   [m/s]  ego speed at the first collision
    red_light         0 or 1 entered the junction on red
    stop_sign         0 or 1 entered the junction at a stop sign without having stood at its line
    speed_excess      [m/s]  mean over the rollout of max(0, v − speed limit)
    min_ttc           [s]    smallest constant-velocity time-to-collision (capped at 10 s)
    off_road          [m]    largest distance outside the drivable area
    route_deviation   [m]    largest lateral distance from the route beyond half a lane
    progress          [m]    route progress short of the expert's (≥ 0)
    comfort           [m/s²] largest acceleration beyond the comfort bound

    severity = Σ_c w_c · f_c,  f = raw value, except f_min_ttc = max(0, (τ − min_ttc) / τ)

Levels of a rejected candidate: critical (a collision, a red-light or stop-sign violation), high
(min TTC < HIGH_TTC s, off road > HIGH_OFF_ROAD m or route deviation > HIGH_DEVIATION m),
medium otherwise.
"""

from __future__ import annotations

import numpy as np

from data_gen.generation.generation_config import RiskWeights
from data_gen.generation.rollout import RolloutMeasures

COMPONENTS = ("collision_vehicle", "collision_pedestrian", "collision_bicycle", "collision_static",
              "collision_speed", "red_light", "stop_sign", "speed_excess", "min_ttc", "off_road", "route_deviation", "progress", "comfort")
LEVELS = ("critical", "high", "medium")
HIGH_TTC = 1.5  # [s]
HIGH_OFF_ROAD = 0.5  # [m]
HIGH_DEVIATION = 1.0  # [m]


def components(m: RolloutMeasures, expert_progress: np.ndarray, comfort_accel: float) -> dict[str, np.ndarray]:
    """Raw component values (S, C); ``expert_progress`` (S, 1) is the reference for progress."""
    comfort = np.maximum(np.maximum(m.max_accel, m.max_lat_accel) - comfort_accel, 0.0)
    zero = np.zeros(m.red_light.shape)
    return {
        "collision_vehicle": m.collision[..., 0].astype(float),
        "collision_pedestrian": m.collision[..., 1].astype(float),
        "collision_bicycle": m.collision[..., 2].astype(float),
        "collision_static": m.collision[..., 3].astype(float),
        "collision_speed": m.collision_speed,
        "red_light": m.red_light.astype(float),
        "stop_sign": zero if m.stop_sign is None else m.stop_sign.astype(float),
        "speed_excess": zero if m.speed_excess is None else m.speed_excess,
        "min_ttc": m.min_ttc,
        "off_road": m.off_road,
        "route_deviation": m.route_deviation,
        "progress": np.maximum(expert_progress - m.progress, 0.0),
        "comfort": comfort,
    }


def severity(comp: dict[str, np.ndarray], w: RiskWeights) -> np.ndarray:
    """Weighted sum of the components (module doc)."""
    ttc_term = np.maximum(w.ttc_threshold - comp["min_ttc"], 0.0) / w.ttc_threshold
    total = w.min_ttc * ttc_term
    for name in COMPONENTS:
        if name != "min_ttc":
            total = total + getattr(w, name) * comp[name]
    return total


def level(comp: dict[str, np.ndarray]) -> np.ndarray:
    """Index into LEVELS per candidate (module doc)."""
    collided = sum(comp[f"collision_{k}"] for k in ("vehicle", "pedestrian", "bicycle", "static")) > 0
    critical = collided | (comp["red_light"] > 0) | (comp.get("stop_sign", 0.0) > 0)
    high = ((comp["min_ttc"] < HIGH_TTC) | (comp["off_road"] > HIGH_OFF_ROAD)
            | (comp["route_deviation"] > HIGH_DEVIATION))
    return np.where(critical, 0, np.where(high, 1, 2))
