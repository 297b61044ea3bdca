"""Load on ``pldpo serve`` over loopback: N clients x M ``/act`` requests, each client paced at R Hz.

    python benchmarks/bench_serve.py --model runs/demo/tiny_model/model --adapter runs/demo/pldpo/adapter
    python benchmarks/bench_serve.py --fixed        # no model: the service's own cost

Starts ``pldpo serve`` as a subprocess on a free loopback port (the model loads once), then
``--clients`` threads, each one vehicle (its own session) driving along the junction test map's
approach: every step it builds the snapshot of a stand-in CARLA world with the standard-library
client (``carla_client.snapshot_from_world``), sends it to ``/act`` and waits for the answer
before the next step; steps start every 1/``--hz`` s, or at once when the answer came late (as a
synchronous simulator waits for its agent). Prints and writes ``--out``/result.json: latency
p50 / p90 / p99 / max [ms] measured by the clients, errors, the achieved request rate, the
server's mean batch size, and its resident memory (RSS) sampled every second -- after the
first tenth of the run (warm-up) and at the end, so "memory flat" reads as the difference.
Needs the ``serve`` and ``carla`` extras. Defaults: 8 clients x 500 requests at 20 Hz.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from data_gen.carla_bridge import carla_client  # noqa: E402

_spec = importlib.util.spec_from_file_location("carla_standins", ROOT / "tests" / "data" / "carla_standins.py")
standins = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(standins)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def quantile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))] if s else float("nan")


FIXED_ACTION = "waypoints: (2.0,0.0) (4.0,0.0) (6.0,0.0) (8.0,0.0) (10.0,0.0) speed: 4.0"


def fixed_policy(cfg):
    """A policy factory without a model (``--fixed``): the service's own cost, HTTP to supervisor."""
    return lambda prompt: FIXED_ACTION


def start_server(a, port: int, out: Path) -> subprocess.Popen:
    cfg = out / "agent.yaml"
    policy = "policy: benchmarks.bench_serve:fixed_policy\n" if a.fixed else ""
    cfg.write_text(f"{policy}model_path: {json.dumps(a.model)}\nadapter_dir: {json.dumps(a.adapter)}\n"
                   f"max_new_tokens: {a.max_new_tokens}\n"
                   f"log_path: {out / 'interventions.jsonl'}\nserve:\n  batch_wait_ms: {a.batch_wait_ms}\n"
                   f"  max_batch_size: {a.max_batch}\n  latency_log: {out / 'latency.jsonl'}\n")
    threads = str(a.server_threads)
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    return subprocess.Popen([sys.executable, "-m", "pldpo.cli", "serve", "--config", str(cfg), "--port", str(port)],
                            env=env, stderr=open(out / "server.log", "w"))  # noqa: SIM115 - closed with the process


def wait_until_up(server: subprocess.Popen, url: str, out: Path, timeout_s: float = 300.0) -> dict:
    """The server's /health once it answers; exits with its log's last line when it stopped instead."""
    deadline = time.time() + timeout_s
    while True:
        try:
            return carla_client.wait_for_server(url, timeout_s=1.0)
        except carla_client.ServerUnavailable:
            if server.poll() is not None or time.time() > deadline:
                lines = (out / "server.log").read_text().strip().splitlines() or ["no output"]
                raise SystemExit(f"pldpo serve did not start: {lines[-1]}") from None


def drive(i: int, a, url: str, carla_map, results: list, start: threading.Event) -> None:
    """One vehicle: ``a.requests`` paced /act calls along the approach; latencies and errors into results[i]."""
    client = carla_client.ServedPolicy(url, timeout_s=a.timeout_s, session=f"bench-{i}")
    ego = standins.StandInVehicle(x=5.0 + 3.0 * i, y=1.75 if i % 2 else 5.25, speed=5.0)
    ped = standins.StandInActor(100 + i, "walker.pedestrian.0001", 30.0, -0.5, vy=1.2)
    world = standins.StandInWorld(carla_map, [ego, ped])
    lat, errors = [], []
    start.wait()
    period, next_t = 1.0 / a.hz, time.perf_counter()
    for k in range(a.requests):
        ego.move(5.0 + 3.0 * i + (k % 100) * 0.25, ego.get_transform().location.y, 0.0, 5.0)
        snap = carla_client.snapshot_from_world(world, ego, carla_map, command="left" if k % 200 > 100 else "follow")
        t0 = time.perf_counter()
        try:
            client.act(snap)
            lat.append(1000.0 * (time.perf_counter() - t0))
        except carla_client.ServerUnavailable as exc:
            errors.append(str(exc))
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
        next_t = max(next_t, time.perf_counter() - period)  # late: the next step starts at once, no burst
    results[i] = (lat, errors)


def sample_memory(pid: int, stop: threading.Event, samples: list) -> None:
    while not stop.wait(1.0):
        samples.append((time.time(), rss_mb(pid)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="", help="model directory (e.g. the demo's tiny model)")
    p.add_argument("--fixed", action="store_true", help="no model: a fixed action (the service's own cost)")
    p.add_argument("--server-threads", type=int, default=1, help="torch threads of the server (OMP_NUM_THREADS)")
    p.add_argument("--adapter", default="", help="LoRA adapter directory (empty: the base model)")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--requests", type=int, default=500, help="requests per client")
    p.add_argument("--hz", type=float, default=20.0, help="request rate per client")
    p.add_argument("--batch-wait-ms", type=float, default=5.0)
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--max-new-tokens", type=int, default=96)
    p.add_argument("--timeout-s", type=float, default=30.0, help="client timeout (an answer later is an error)")
    p.add_argument("--out", default="runs/bench-serve")
    a = p.parse_args()
    if not a.model and not a.fixed:
        p.error("give --model DIR (or --fixed for the service without a model)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = start_server(a, port, out)
    try:
        health = wait_until_up(server, url, out)
        result = run_load(a, url, server.pid, health)
    finally:
        server.send_signal(signal.SIGINT)  # graceful: the server prints its latency summary
        server.wait(timeout=60)
    result["server_summary"] = [line for line in (out / "server.log").read_text().splitlines() if "requests" in line]
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "memory_samples_mb"}, indent=2))


def run_load(a, url: str, pid: int, health: dict) -> dict:
    carla_map = standins.load_map()
    results, start, stop, mem = [None] * a.clients, threading.Event(), threading.Event(), []
    threads = [threading.Thread(target=drive, args=(i, a, url, carla_map, results, start)) for i in range(a.clients)]
    for t in threads:
        t.start()
    sampler = threading.Thread(target=sample_memory, args=(pid, stop, mem), daemon=True)
    t0 = time.perf_counter()
    start.set()
    sampler.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    stop.set()
    lat = [v for r in results for v in r[0]]
    errors = [e for r in results for e in r[1]]
    after = carla_client.ServedPolicy(url).health()
    warm = mem[max(0, len(mem) // 10 - 1)][1] if mem else float("nan")
    return {"clients": a.clients, "requests_per_client": a.requests, "hz_per_client": a.hz,
            "policy": "fixed action" if a.fixed else "model", "server_threads": a.server_threads,
            "batch_wait_ms": a.batch_wait_ms, "max_batch": a.max_batch, "max_new_tokens": a.max_new_tokens,
            "model": health["model"], "adapter": health["adapter"], "answered": len(lat), "errors": len(errors),
            "first_errors": errors[:3], "wall_s": round(wall, 1), "achieved_hz_total": round(len(lat) / wall, 1),
            "p50_ms": round(quantile(lat, 0.5), 1), "p90_ms": round(quantile(lat, 0.9), 1),
            "p99_ms": round(quantile(lat, 0.99), 1), "max_ms": round(max(lat), 1) if lat else None,
            "mean_batch_size": after["batching"]["mean_batch_size"],
            "rss_mb_after_warmup": round(warm, 1), "rss_mb_end": round(mem[-1][1], 1) if mem else None,
            "rss_mb_max": round(max(m for _, m in mem), 1) if mem else None,
            "memory_samples_mb": [round(m, 1) for _, m in mem]}


if __name__ == "__main__":
    main()
