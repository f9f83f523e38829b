"""The app factory, its lifespan (the engine into app.state), signals, logging, and ``simplace serve``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import faiss
import torch
from fastapi import FastAPI
from pydantic import ValidationError
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api import errors
from app.api.protocol import PROTOCOL
from app.api.routes import PRODUCT, ROUTERS, VERSION
from app.api.service import ANSWER_INFO, EngineFactory, Service
from app.engine import Engine
from app.models.runtime import Execution, resolve_device, resolve_runtime
from app.models.segmenter import ModelError
from app.settings import Settings
from app.store.format import MANIFEST, resolve_index

log = logging.getLogger("simplace")

_RESERVED = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any structured extras."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        out.update({k: v for k, v in record.__dict__.items() if k not in _RESERVED})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger("simplace")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


def execution_of(settings: Settings) -> Execution:
    """Where and how the served network runs; a device or runtime this machine cannot give is a ModelError."""
    ex = Execution(
        settings.device,
        settings.runtime,
        settings.precision,
        settings.export_dir,
        batch_max=settings.batch_max,
        batch_wait_ms=settings.batch_wait_ms,
        concurrency=settings.max_concurrency,
        priors=settings.priors_backend,
    )
    resolve_runtime(ex.runtime, resolve_device(ex.device), ex.precision)
    return ex


def default_engine_factory(settings: Settings) -> EngineFactory:
    def make(path: Path) -> Engine:
        engine = Engine.from_index(
            path,
            settings.weights_dir,
            settings.torch_threads,
            verify=settings.verify_index,
            exclusion_radius_m=settings.exclusion_radius_m,
            alpha=settings.alpha,
            confidence_test=settings.confidence_test,
            reference_fit=settings.reference_fit,
            retrieval_fit=settings.retrieval_fit,
            search_effort=settings.search_effort or None,
            execution=execution_of(settings),
        )
        # FAISS ships its own OpenBLAS, an OpenMP build, so limiting BLAS to the computation's threads (in
        # from_index) resized FAISS's OpenMP pool too: give the search its own setting back
        faiss.omp_set_num_threads(settings.faiss_threads)
        if not engine.tests_can_fire:
            log.warning(
                "too few calibration values for the tests to reach alpha: every answer is the network's own "
                "(add references, or calibrate on at least 20 of the camera's frames)",
                extra={"calibration_values": engine.null_sizes(), "alpha": engine.alpha},
            )
        return engine

    return make


def _chain_signal(sig: signal.Signals, fn: Callable[[], None]) -> None:
    """Run ``fn`` on ``sig``, then whatever handler was there (uvicorn's own shutdown, for SIGTERM)."""
    if threading.current_thread() is not threading.main_thread():
        return  # only the main thread may install handlers (not the case under a test client)
    prev = signal.getsignal(sig)

    def handler(signum: int, frame: Any) -> None:
        fn()
        if callable(prev):
            prev(signum, frame)

    signal.signal(sig, handler)


def create_app(settings: Settings | None = None, engine_factory: EngineFactory | None = None) -> FastAPI:
    """Build the service. Settings come from the environment unless given."""
    s = settings or Settings()
    configure_logging(s.log_level)
    torch.set_num_threads(s.torch_threads)
    faiss.omp_set_num_threads(s.faiss_threads)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = Service(s, engine_factory or default_engine_factory(s))
        app.state.service = service
        loop = asyncio.get_running_loop()

        def on_term() -> None:
            service.draining = True
            log.info("SIGTERM: draining, readiness is now 503", extra={"in_flight": service.pending})

        def on_hup() -> None:
            log.info("SIGHUP: loading the index again beside the current one")
            loop.call_soon_threadsafe(lambda: loop.run_in_executor(None, service.reload))

        _chain_signal(signal.SIGTERM, on_term)
        _chain_signal(signal.SIGHUP, on_hup)
        await loop.run_in_executor(None, service.start)
        await _say_where_records_are(service)
        watcher = asyncio.create_task(_watch(service)) if s.index_watch_s > 0 else None
        try:
            yield
        finally:
            if watcher:
                watcher.cancel()
            service.draining = True
            await loop.run_in_executor(None, service.shutdown)
            await service.records.close()

    app = FastAPI(
        title="simplace",
        version=VERSION,
        lifespan=lifespan,
        description="Road segmentation in challenging conditions with similar place priors.",
        docs_url="/docs" if s.docs else None,
        redoc_url="/redoc" if s.docs else None,
    )
    errors.install(app)
    app.state.settings = s
    for router in ROUTERS:
        app.include_router(router)

    app.add_middleware(RequestContext)
    return app


class RequestContext:
    """Pure ASGI middleware: a request id on every request and answer, metrics, one JSON log line.

    (Not BaseHTTPMiddleware: that wraps the body stream, and an answer given before an upload is read
    in full could leave the client waiting.)
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = Service.new_request_id()
        answer: dict[str, Any] = {}
        ANSWER_INFO.set(answer)  # this request's task (and the threads it hands work to) fill it in
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = MutableHeaders(scope=message)
                headers["X-Request-Id"] = rid
                headers["X-Content-Type-Options"] = "nosniff"  # every answer is what its type says
                if answer.get("index_version") is not None:  # the version of the index that answered
                    headers["X-Simplace-Index-Version"] = str(answer["index_version"])
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            dt = time.perf_counter() - t0
            endpoint = getattr(scope.get("route"), "path", "unmatched")
            app_state = getattr(scope.get("app"), "state", None)
            service: Service | None = getattr(app_state, "service", None)
            if service is not None:
                service.metrics.requests.labels(endpoint, str(status)).inc()
                service.metrics.latency.labels(endpoint).observe(dt)
            if endpoint not in ("/healthz", "/readyz", "/metrics"):
                log.info(
                    "request",
                    extra={
                        "request_id": rid,
                        "method": scope.get("method"),
                        "endpoint": endpoint,
                        "status": status,
                        "duration_ms": round(dt * 1e3, 2),
                        "timings_ms": state.get("timings"),
                    },
                )


async def _say_where_records_are(service: Service) -> None:
    """The start-up line naming where answers' records are kept (and whether a shared store answers)."""
    where = service.records.describe()
    if not await service.records.ping():
        log.warning("request records: the shared store does not answer; answers go out, their records are lost "
                    "until it does", extra=where)  # fmt: skip
        return
    log.info("request records", extra=where)


async def _watch(service: Service) -> None:
    loop = asyncio.get_running_loop()
    while True:
        await asyncio.sleep(service.settings.index_watch_s)
        if service.index_changed():
            log.info("index path now points elsewhere: reloading")
            await loop.run_in_executor(None, service.reload)


def serve(args: argparse.Namespace) -> int:
    """``simplace serve``: validate the settings, then run uvicorn (workers share the mapped index)."""
    import uvicorn

    for name, value in (("INDEX", args.index), ("HOST", args.host), ("PORT", args.port), ("WORKERS", args.workers)):
        if value is not None:
            os.environ[f"SIMPLACE_{name}"] = str(value)
    try:
        s = Settings()
    except ValidationError as e:
        for err in e.errors():
            where = ".".join(str(x) for x in err["loc"]) or "settings"
            print(
                f"simplace: invalid setting {('SIMPLACE_' + where.upper()) if where != 'settings' else where}: "
                f"{err['msg']}",
                file=sys.stderr,
            )
        return 2
    try:  # a device this machine lacks, or a runtime it cannot run, stops the start, not the first request
        execution_of(s)
    except ModelError as e:
        print(
            f"simplace: invalid setting SIMPLACE_DEVICE / SIMPLACE_RUNTIME / SIMPLACE_PRECISION: {e}", file=sys.stderr
        )
        return 2
    if s.index is None:
        print(
            "simplace: no index to serve: pass --index DIR or set SIMPLACE_INDEX (build one with "
            "`simplace index build`)",
            file=sys.stderr,
        )
        return 2
    if not (resolve_index(s.index) / MANIFEST).is_file():
        print(
            f"simplace: {s.index} is not an index (no manifest.json, no CURRENT); build it with `simplace index build`",
            file=sys.stderr,
        )
        return 2
    # uvicorn drains on SIGTERM, then raises the signal again under the handler it found: this one, so that a
    # stop asked for ends the process with status 0 once drained (and before the start, at once), not by the signal
    previous = signal.signal(signal.SIGTERM, _stop_asked)
    try:
        _run_uvicorn(uvicorn, s)
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def _stop_asked(signum: int, frame: object) -> None:
    raise SystemExit(0)


def _run_uvicorn(uvicorn: Any, s: Settings) -> None:
    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=s.host,
        port=s.port,
        workers=s.workers,
        # h11 (not httptools) for a bounded head; the protocol adds a head deadline and a connection cap
        http=PROTOCOL,
        h11_max_incomplete_event_size=s.max_header_bytes,
        timeout_keep_alive=s.keep_alive_s,
        timeout_graceful_shutdown=int(s.drain_timeout_s) or None,
        log_level=s.log_level,
        access_log=False,
    )


__all__ = ["PRODUCT", "create_app", "serve"]
