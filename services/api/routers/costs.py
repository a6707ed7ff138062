"""/v1/jobs/{id}/costs (JSON or CSV), /v1/jobs/{id}/costs.svg (the cost plot) and /v1/costs
(a tenant's jobs in a time range): the cost records turned into fixed, marginal and
break-even figures."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from services.api.costs import (
    JobCostsPublic,
    TenantCostsPublic,
    cost_plot_svg,
    cost_rows_csv,
    job_cost_row,
    job_costs,
    tenant_costs,
)
from services.api.deps import RuntimeDep, TenantDep
from services.core.costs import DEFAULT_TELEOP_S_PER_DEMO
from services.store import repo

router = APIRouter(tags=["costs"])

TeleopRate = Annotated[
    float,
    Query(
        gt=0,
        allow_inf_nan=False,
        description="teleoperation seconds per demonstration the break-even is computed against",
    ),
]
Since = Annotated[
    datetime | None, Query(description="ISO 8601 (UTC when no zone): jobs created at or after")
]
Until = Annotated[
    datetime | None, Query(description="ISO 8601 (UTC when no zone): jobs created before")
]
_CSV = {"content": {"text/csv": {"schema": {"type": "string"}}}, "description": "CSV"}


def _wants_csv(request: Request) -> bool:
    return "text/csv" in request.headers.get("accept", "").lower()


def _csv_response(text: str) -> Response:
    return Response(text, media_type="text/csv; charset=utf-8")


def _costs_of_own_job(rt, tenant_id: str, job_id: str, teleop: float) -> JobCostsPublic:
    with rt.session() as s:
        job = repo.get_job(s, tenant_id=tenant_id, job_id=job_id)
        if job is None:  # another tenant's job is indistinguishable from a missing one
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} not found")
        return job_costs(s, job, teleop_s_per_demo=teleop)


@router.get(
    "/v1/jobs/{job_id}/costs",
    response_model=JobCostsPublic,
    responses={200: _CSV, 404: {"description": "no such job for this tenant"}},
)
def get_job_costs(
    job_id: str,
    request: Request,
    tenant: TenantDep,
    rt: RuntimeDep,
    teleop_s_per_demo: TeleopRate = DEFAULT_TELEOP_S_PER_DEMO,
):
    """Human and machine seconds, the fixed part and the marginal part per accepted
    demonstration, and the break-even count against teleoperation (`Accept: text/csv`: one
    CSV row)."""
    costs = _costs_of_own_job(rt, tenant.id, job_id, teleop_s_per_demo)
    if _wants_csv(request):
        return _csv_response(cost_rows_csv([job_cost_row(costs)]))
    return costs


@router.get(
    "/v1/jobs/{job_id}/costs.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}}, 404: {"description": "no such job"}},
)
def get_job_cost_plot(job_id: str, tenant: TenantDep, rt: RuntimeDep) -> Response:
    """Cumulative cost against demonstrations, this job and teleoperation at 12/30/60 s/demo."""
    costs = _costs_of_own_job(rt, tenant.id, job_id, DEFAULT_TELEOP_S_PER_DEMO)
    return Response(cost_plot_svg(costs), media_type="image/svg+xml")


def _utc(moment: datetime | None) -> datetime | None:
    """Timestamps without a zone are read as UTC."""
    if moment is None or moment.tzinfo is not None:
        return moment
    return moment.replace(tzinfo=UTC)


@router.get("/v1/costs", response_model=TenantCostsPublic, responses={200: _CSV})
def get_tenant_costs(
    request: Request,
    tenant: TenantDep,
    rt: RuntimeDep,
    since: Since = None,
    until: Until = None,
    teleop_s_per_demo: TeleopRate = DEFAULT_TELEOP_S_PER_DEMO,
):
    """The caller's jobs created in [since, until): one row each, and totals (`Accept:
    text/csv`: one CSV row per job)."""
    since, until = _utc(since), _utc(until)
    if since is not None and until is not None and since >= until:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "since must be before until")
    with rt.session() as s:
        costs = tenant_costs(
            s, tenant_id=tenant.id, since=since, until=until, teleop_s_per_demo=teleop_s_per_demo
        )
    if _wants_csv(request):
        return _csv_response(cost_rows_csv(costs.items))
    return costs
