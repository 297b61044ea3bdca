"""Coordinate frames: CARLA world / LMDrive logs -> the pldpo ego frame (DESIGN §6).

CARLA (Unreal) is **left-handed**: world x east, y **south** (to the right of x), z up;
an actor's local frame has x forward, y to the **right**; yaw is in degrees, positive
clockwise seen from above. The pldpo ego frame has x forward and y to the **left**, so
for a point expressed in the ego vehicle's CARLA local frame

    x_ours =  x_carla_local,      y_ours = −y_carla_local.

With ego position (ex, ey), yaw ψ and a world point (X, Y), d = (X − ex, Y − ey):

    x_carla_local =  d_x cos ψ + d_y sin ψ
    y_carla_local = −d_x sin ψ + d_y cos ψ
    x_ours = d_x cos ψ + d_y sin ψ,    y_ours = d_x sin ψ − d_y cos ψ

Velocities rotate the same way without the translation. Only yaw is used (a planar
projection: pitch/roll of ramps are ignored, which keeps the maths identical on CARLA
0.9.10, whose ``Transform`` has no ``inverse_transform``).

A CARLA yaw rate (``get_angular_velocity().z``, deg/s, clockwise positive) becomes
ω_ours = −radians(ω_z) [rad/s], counter-clockwise (towards +y, left) positive.

LMDrive logs store a "gps" frame (``gps_x = −y_carla`` (north), ``gps_y = x_carla``
(east)) and the IMU compass θ [rad] (0 = north, clockwise). Their waypoint frame is
``local = R(π/2 + θ)ᵀ · d_gps`` which puts the **right** side on +x and **forward** on
−y; in ours

    x_ours = −local_y,      y_ours = −local_x.

Pure ``math``; the functions take plain floats or objects with ``.x/.y`` (carla.Location,
carla.Vector3D) so they work with and without the ``carla`` package.
"""

from __future__ import annotations

import math

__all__ = [
    "world_to_ego",
    "vector_to_ego",
    "yaw_rate_to_ego",
    "lmdrive_local_to_ego",
    "lmdrive_gps_to_ego",
    "ego_to_lmdrive_local",
    "carla_world_to_gps",
]


def world_to_ego(ex: float, ey: float, yaw_deg: float, px: float, py: float) -> tuple[float, float]:
    """World point (px, py) [m] in the ego frame (x forward, y left) of an ego at (ex, ey), yaw [deg]."""
    psi = math.radians(yaw_deg)
    c, s = math.cos(psi), math.sin(psi)
    dx, dy = px - ex, py - ey
    return dx * c + dy * s, dx * s - dy * c


def vector_to_ego(yaw_deg: float, vx: float, vy: float) -> tuple[float, float]:
    """World vector (vx, vy) (e.g. a velocity [m/s]) in the ego axes (x forward, y left)."""
    psi = math.radians(yaw_deg)
    c, s = math.cos(psi), math.sin(psi)
    return vx * c + vy * s, vx * s - vy * c


def yaw_rate_to_ego(omega_z_deg_s: float) -> float:
    """CARLA angular velocity z [deg/s, clockwise +] -> ego yaw rate [rad/s, left +]."""
    return -math.radians(omega_z_deg_s)


def lmdrive_local_to_ego(local_x: float, local_y: float) -> tuple[float, float]:
    """An LMDrive waypoint (x right, y backward) in the ego frame (x forward, y left)."""
    return -local_y, -local_x


def ego_to_lmdrive_local(x: float, y: float) -> tuple[float, float]:
    """Inverse of :func:`lmdrive_local_to_ego`: ego (x fwd, y left) -> LMDrive (x right, y backward)."""
    return -y, -x


def lmdrive_gps_to_ego(
    ego_gx: float, ego_gy: float, theta: float, px: float, py: float
) -> tuple[float, float]:
    """A point in LMDrive's gps frame in the ego frame of an ego at (ego_gx, ego_gy), compass θ [rad].

    ``local = R(π/2 + θ)ᵀ · (p − ego)``, then :func:`lmdrive_local_to_ego`.
    """
    a = math.pi / 2 + theta
    c, s = math.cos(a), math.sin(a)
    dx, dy = px - ego_gx, py - ego_gy
    local_x = c * dx + s * dy
    local_y = -s * dx + c * dy
    return lmdrive_local_to_ego(local_x, local_y)


def carla_world_to_gps(x: float, y: float) -> tuple[float, float]:
    """CARLA world (x east, y south) -> LMDrive gps frame (gps_x = −y north, gps_y = x east)."""
    return -y, x
