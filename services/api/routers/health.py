"""/healthz (process is up), /readyz (database, broker and store reachable), /metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool

from services.api.deps import RuntimeDep
from services.store.db import get_engine
from services.workers.celery_app import ping_broker

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}


def _check_all(rt) -> dict[str, str]:
    results: dict[str, str] = {}
    try:
        with get_engine(rt.settings.database_url).connect() as conn:
            conn.execute(text("SELECT 1"))
        results["database"] = "ok"
    except Exception as exc:
        results["database"] = f"unavailable: {type(exc).__name__}"
    try:
        ping_broker()
        results["broker"] = "ok"
    except Exception as exc:
        results["broker"] = f"unavailable: {type(exc).__name__}"
    try:
        rt.store.ping()
        results["store"] = "ok"
    except Exception as exc:
        results["store"] = f"unavailable: {type(exc).__name__}"
    return results


@router.get("/readyz")
async def readyz(rt: RuntimeDep) -> JSONResponse:
    results = await run_in_threadpool(_check_all, rt)
    ok = all(v == "ok" for v in results.values())
    return JSONResponse(
        {"status": "ok" if ok else "unavailable", "checks": results}, status_code=200 if ok else 503
    )


@router.get("/metrics", include_in_schema=False)
def metrics() -> Response:
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
