"""The FastAPI application: routers, error translation (domain errors -> HTTP), metrics."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from services.api.dashboard import mount_dashboard
from services.api.hot_reads import HotStatusReads, RequestMetrics
from services.api.problems import unavailable_reason
from services.api.routers import (
    batches,
    costs,
    finetunes,
    health,
    jobs,
    schemas,
    uploads,
    webhooks,
)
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
    app.include_router(finetunes.router)
    mount_dashboard(app)

    @app.exception_handler(InvalidInput)
    async def _invalid(_: Request, exc: InvalidInput) -> JSONResponse:
        # A tenant limit (services/core/quotas.py) carries its own 422/429 and Retry-After.
        retry_after = getattr(exc, "retry_after_s", None)
        return JSONResponse(
            {"detail": exc.message, "errors": exc.errors},
            status_code=getattr(exc, "status_code", 422),
            headers={"Retry-After": str(retry_after)} if retry_after else None,
        )

    @app.exception_handler(UploadTooLarge)
    async def _too_large(_: Request, exc: UploadTooLarge) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=413, headers={"Connection": "close"})

    @app.exception_handler(TransientError)
    async def _transient(_: Request, exc: TransientError) -> JSONResponse:
        # The message names endpoints, buckets and keys: it goes to the log, never the body.
        log.warning("dependency unavailable: %s: %s", type(exc).__name__, exc)
        return JSONResponse(
            {"detail": f"service unavailable: {unavailable_reason(exc)}"},
            status_code=503,
            headers={"Retry-After": "5"},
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

    # DBAPIError subclasses that a retry will not change: handled before the 503 above (the
    # handler is looked up along the exception's MRO); bodies never echo the SQL or values.
    @app.exception_handler(DataError)
    async def _unstorable(_: Request, exc: DataError) -> JSONResponse:
        log.warning("database refused a value: %s", type(exc.orig).__name__)
        return JSONResponse(
            {"detail": "a value in the request cannot be stored (out of range or malformed)"},
            status_code=422,
        )

    @app.exception_handler(IntegrityError)
    async def _integrity(_: Request, exc: IntegrityError) -> JSONResponse:
        code = getattr(exc.orig, "sqlstate", None) or getattr(exc.orig, "pgcode", None)
        if code == "23505":  # unique_violation: a concurrent request created the same thing
            return JSONResponse(
                {"detail": "conflict: the request collides with an existing record"},
                status_code=409,
            )
        log.error("integrity error %s: %s", code, type(exc.orig).__name__)
        return JSONResponse({"detail": "internal error"}, status_code=500)

    # Plain ASGI layers (no BaseHTTPMiddleware task per request): the metrics outermost, then the
    # status reads' fast lane, which answers cached GET /v1/jobs[/{id}] before routing.
    app.add_middleware(HotStatusReads, settings=settings)
    app.add_middleware(RequestMetrics)
    return app

