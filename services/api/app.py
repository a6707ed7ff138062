"""The FastAPI application: routers, error translation (domain errors -> HTTP), metrics."""

from __future__ import annotations

import logging
import time

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from services.api.dashboard import mount_dashboard
from services.api.metrics import HTTP_LATENCY, HTTP_REQUESTS
from services.api.routers import batches, costs, health, jobs, schemas, uploads, webhooks
from services.api.uploads import UploadTooLarge
from services.core.errors import InvalidInput, TransientError
from services.settings import Settings, get_settings
from services.workers.runner import build_runtime

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    app = FastAPI(
        title="DREAM",
        version="0.1.0",
        description="Workspace video + one instruction -> LeRobot training data.",
    )
    app.state.runtime = build_runtime(settings, worker_kind="api")
    try:
        app.state.runtime.store.ensure_ready()
    except TransientError as exc:  # /readyz reports it; submissions get 503 until it is back
        log.warning("object store not ready at start: %s", exc)
    app.include_router(health.router)
    app.include_router(schemas.router)
    app.include_router(jobs.router)
    app.include_router(uploads.router)
    app.include_router(batches.router)
    app.include_router(costs.router)
    app.include_router(webhooks.router)
    mount_dashboard(app)

    @app.exception_handler(InvalidInput)
    async def _invalid(_: Request, exc: InvalidInput) -> JSONResponse:
        return JSONResponse({"detail": exc.message, "errors": exc.errors}, status_code=422)

    @app.exception_handler(UploadTooLarge)
    async def _too_large(_: Request, exc: UploadTooLarge) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=413, headers={"Connection": "close"})

    @app.exception_handler(TransientError)
    async def _transient(_: Request, exc: TransientError) -> JSONResponse:
        return JSONResponse(
            {"detail": f"service unavailable: {exc}"}, status_code=503, headers={"Retry-After": "5"}
        )

    async def _database_down(_: Request, exc: Exception) -> JSONResponse:
        log.warning("database error: %s", type(exc).__name__)
        return JSONResponse(
            {"detail": "service unavailable: database unavailable"},
            status_code=503,
            headers={"Retry-After": "5"},
        )

    for exc_type in (OperationalError, PoolTimeout, DBAPIError):
        app.add_exception_handler(exc_type, _database_down)

    @app.middleware("http")
    async def _measure(request: Request, call_next):
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        HTTP_REQUESTS.labels(request.method, path, str(response.status_code)).inc()
        HTTP_LATENCY.labels(request.method, path).observe(time.perf_counter() - start)
        return response

    return app
