"""Bridge to CARLA 0.9.10+ and to LMDrive logs (optional extra: ``pip install 'pldpo[carla]'``).

* :mod:`~data_gen.carla_bridge.frames` — CARLA (left-handed, y right) and LMDrive frames ->
  the pldpo ego frame (x forward, y left).
* :mod:`~data_gen.carla_bridge.scene_extract` — a live world -> scene JSON (DESIGN §6),
  which the narration hook renders as template / flat / csn: CARLA objects -> JSON snapshot
  (:mod:`~data_gen.carla_bridge.carla_client`) -> scene (:mod:`~data_gen.carla_bridge.snapshot`,
  the one conversion, also ``pldpo serve``'s).
* :mod:`~data_gen.carla_bridge.carla_client` — one standard-library file for CARLA's own Python
  (3.7+): the snapshot, the HTTP client of ``pldpo serve`` and a Leaderboard agent on it.
* :mod:`~data_gen.carla_bridge.lmdrive_import` — LMDrive's released dataset layout -> scenes
  and Plackett-Luce preference samples (``pldpo import-lmdrive``).
* :func:`connect` — a ``carla.Client`` with a clear error when no server answers.

The ``carla`` package is imported only where a live server or CARLA objects are needed,
so the LMDrive import and the frame maths work without it.
"""

from __future__ import annotations

from data_gen.carla_bridge.scene_extract import (
    ExtractConfig,
    actor_kind,
    command_from_road_option,
    extract_scene,
)

__all__ = [
    "CarlaUnavailable",
    "ExtractConfig",
    "actor_kind",
    "command_from_road_option",
    "connect",
    "extract_scene",
    "require_carla",
]

CONNECT_TIMEOUT = 10.0  # [s] default wait for the server


class CarlaUnavailable(RuntimeError):
    """The ``carla`` package is missing, or no CARLA server answers."""


def require_carla():
    """Import and return the ``carla`` module, or raise :class:`CarlaUnavailable` saying how to get it."""
    try:
        import carla
    except ImportError as exc:
        raise CarlaUnavailable(
            "the CARLA client is not installed: pip install 'pldpo[carla]' "
            "(or the carla wheel/egg matching your server, 0.9.10 or newer)"
        ) from exc
    return carla


def connect(host: str = "localhost", port: int = 2000, timeout: float = CONNECT_TIMEOUT, worker_threads: int = 0):
    """``(client, world)`` of the CARLA server at host:port.

    Raises :class:`CarlaUnavailable` naming the address when no server answers within
    ``timeout`` seconds (instead of CARLA's bare ``RuntimeError: time-out ...``).
    """
    carla = require_carla()
    client = carla.Client(host, int(port), int(worker_threads))
    client.set_timeout(float(timeout))
    try:
        world = client.get_world()
    except RuntimeError as exc:
        raise CarlaUnavailable(
            f"no CARLA server answers at {host}:{port} within {timeout:g} s "
            f"(start one with ./CarlaUE4.sh -carla-rpc-port={port}, or pass --host/--port): {exc}"
        ) from exc
    return client, world
