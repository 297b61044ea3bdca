"""The HTTP layer of ``pldpo serve``: a FastAPI app on uvicorn, bound to a socket checked first.

Endpoints (every body JSON with ``"version": 1``; schemas at ``GET /schemas``):

* ``POST /narrate`` -- snapshot -> scene + template / flat / csn text (± perception noise);
* ``POST /act`` -- snapshot -> action text, waypoints, target speed, control, supervisor decision;
* ``GET /health`` -- model, adapter, config hash, version, batching counters.

A bad request is a 4xx with one line naming the field; a model error a 500 with its reason;
neither stops the server. Each request's latency goes to the latency log; the summary per
endpoint is printed (and appended to the log) on shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import socket
import sys
import threading
import time
import traceback

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from pldpo import __version__
from pldpo.serve.batcher import ModelError
from pldpo.serve.latency import LatencyLog
from pldpo.serve.schemas import (
    API_VERSION,
    ActRequest,
    NarrateRequest,
    RequestError,
    json_schemas,
    parse_body,
)
from pldpo.serve.service import PolicyService

__all__ = ["ServerThread", "bind_socket", "build_app", "run_server"]


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening socket on host:port, or a ValueError of one line when the port is in use."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)  # asyncio sets TCP_NODELAY only then
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT only; a listener still blocks it
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror or exc} "
                         "(is another server running there? choose another --port)") from None
    sock.listen(128)
    return sock


async def _answer(request: Request, endpoint: str, model, handler, latency: LatencyLog) -> JSONResponse:
    t0, session = time.perf_counter(), None
    try:
        req = parse_body(await request.body(), model)
        session = req.session
        body = handler(req)
        if inspect.isawaitable(body):
            body = await body
        status = 200
    except RequestError as exc:
        status, body = exc.status, {"version": API_VERSION, "error": str(exc)}
    except ModelError as exc:
        status, body = 500, {"version": API_VERSION, "error": f"model error: {exc}"}
    except Exception as exc:  # a bug must not stop the server: 500 with the reason, traceback on stderr
        traceback.print_exc(file=sys.stderr)
        status, body = 500, {"version": API_VERSION, "error": f"internal error: {type(exc).__name__}: {exc}"}
    latency.record(endpoint, status, time.perf_counter() - t0, session)
    return JSONResponse(body, status_code=status)


def build_app(service: PolicyService, latency: LatencyLog, quiet: bool = False) -> FastAPI:
    """The FastAPI app of ``service``; on shutdown the batcher stops and the latency summary is printed."""

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        service.batcher.start()
        yield
        await service.batcher.stop()
        if not quiet:
            for line in latency.summary_lines() or ["no requests"]:
                print(f"pldpo serve: {line}", file=sys.stderr)
        latency.close(write_summary=True)

    app = FastAPI(title="pldpo serve", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None)

    @app.post("/narrate")
    async def narrate(request: Request):
        return await _answer(request, "/narrate", NarrateRequest, service.narrate, latency)

    @app.post("/act")
    async def act(request: Request):
        return await _answer(request, "/act", ActRequest, service.act, latency)

    @app.get("/health")
    async def health():
        t0 = time.perf_counter()
        body = service.health()
        latency.record("/health", 200, time.perf_counter() - t0)
        return JSONResponse(body)

    @app.get("/schemas")
    async def schemas():
        return JSONResponse(json_schemas())

    return app


def _server(app: FastAPI) -> uvicorn.Server:
    return uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on"))


def run_server(service: PolicyService, latency: LatencyLog, sock: socket.socket) -> None:
    """Serve until interrupted (Ctrl-C / SIGTERM: graceful shutdown with the latency summary)."""
    try:
        _server(build_app(service, latency)).run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn re-raises Ctrl-C after its graceful shutdown (summary printed)
        pass


class ServerThread:
    """The server in a background thread (tests, benchmarks): ``with ServerThread(service, latency) as url:``."""

    def __init__(self, service: PolicyService, latency: LatencyLog, host: str = "127.0.0.1", port: int = 0):
        self.sock = bind_socket(host, port)
        self.url = f"http://{host}:{self.sock.getsockname()[1]}"
        self.server = _server(build_app(service, latency, quiet=True))
        self.thread = threading.Thread(target=self._run, name="pldpo-serve", daemon=True)

    def _run(self) -> None:
        asyncio.run(self.server.serve(sockets=[self.sock]))

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.time() + 30.0
        while not self.server.started:
            if not self.thread.is_alive() or time.time() > deadline:
                raise RuntimeError("pldpo serve did not start within 30 s")
            time.sleep(0.01)
        return self.url

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30.0)
        self.sock.close()
