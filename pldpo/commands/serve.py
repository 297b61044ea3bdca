"""Serve CSN text and the supervised policy over local HTTP, for a CARLA leaderboard in another Python.

    pldpo serve --config agent.yaml                       # http://127.0.0.1:8765
    pldpo serve --config agent.yaml --port 9000 serve.batch_wait_ms=2 serve.max_batch_size=16

The agent config is the in-process agent's (``CarlaAgentConfig``: model_path, adapter_dir,
condition, noise, supervisor, ...) with its ``serve:`` section (batch wait, batch size, sessions,
latency log). The model, adapter and supervisor settings load once. The leaderboard side is
the standard-library client ``data_gen/carla_bridge/carla_client.py`` (Python 3.7+); see
docs/carla.md. Stop with Ctrl-C: the per-endpoint latency summary is printed.
Needs the ``serve`` extra: pip install -e '.[serve]'.
"""

from __future__ import annotations

import argparse
import sys

from pldpo.carla_agent import CarlaAgentConfig
from pldpo_core.config import add_override_arguments, load_config, override_args, save_config

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="agent config YAML (CarlaAgentConfig, with serve:)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8765, help="port (default 8765)")
    add_override_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(CarlaAgentConfig, args.config, override_args(args, "pldpo serve"))
    try:  # the serve extra is optional: a missing one is one line, not a traceback
        from pldpo.serve.app import bind_socket, run_server  # optional dependency: fastapi, uvicorn
        from pldpo.serve.latency import LatencyLog  # optional dependency: as above
        from pldpo.serve.service import PolicyService, policy_generator  # optional dependency: pydantic
    except ImportError as exc:
        raise ValueError(f"pldpo serve needs the serve extra (pip install -e '.[serve]'): {exc}") from None
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in [0, 65535], got {args.port}")
    sock = bind_socket(args.host, args.port)  # before the model loads: a busy port fails at once
    service = PolicyService(cfg, policy_generator(cfg))
    latency = LatencyLog(cfg.serve.latency_log or None)
    if latency.path is not None:
        save_config(cfg, latency.path.with_suffix(".config.yaml"))
    print(f"pldpo serve: http://{args.host}:{sock.getsockname()[1]} (policy {cfg.policy}, model "
          f"{cfg.model_path or '-'}, adapter {cfg.adapter_dir or '-'}, config {service.hash[:12]})", file=sys.stderr)
    run_server(service, latency, sock)
    return 0
