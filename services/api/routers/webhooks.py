"""/v1/webhooks: a tenant's callback endpoints (create, list, delete) and each endpoint's
delivery log. The URL guard runs here at creation and again in the worker at every delivery."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status
from pydantic import BaseModel, Field

from services.api.deps import RuntimeDep, TenantDep
from services.core.webhooks import WEBHOOK_EVENTS, validate_event_names
from services.store import repo
from services.store.models import WebhookDelivery, WebhookEndpoint
from services.workers.webhooks import (
    check_callback_url,
    new_endpoint_secret,
    seal_endpoint_secret,
)

router = APIRouter(prefix="/v1/webhooks", tags=["webhooks"])


class WebhookCreate(BaseModel):
    url: str = Field(max_length=2048, description="http(s) URL that receives the events")
    events: list[str] = Field(description=f"any of {', '.join(WEBHOOK_EVENTS)}", max_length=16)


class WebhookPublic(BaseModel):
    id: str
    url: str
    events: list[str]
    created_at: datetime


class WebhookCreatedPublic(WebhookPublic):
    secret: str = Field(
        description="Standard Webhooks signing secret (whsec_...); shown only in this response"
    )


class WebhookListPublic(BaseModel):
    items: list[WebhookPublic]


class WebhookAttemptPublic(BaseModel):
    attempt: int
    at: datetime
    address: str | None
    status_code: int | None
    error: str | None
    duration_ms: float
    next_attempt_at: datetime | None


class WebhookDeliveryPublic(BaseModel):
    id: int
    event_id: str
    event_type: str
    status: str
    attempts: int
    next_attempt_at: datetime | None
    last_status_code: int | None
    last_error: str | None
    created_at: datetime
    finished_at: datetime | None
    payload: dict[str, Any]
    attempts_log: list[WebhookAttemptPublic]


class WebhookDeliveryListPublic(BaseModel):
    items: list[WebhookDeliveryPublic]
    limit: int
    offset: int


def _public(endpoint: WebhookEndpoint) -> WebhookPublic:
    return WebhookPublic(
        id=endpoint.id, url=endpoint.url, events=endpoint.events, created_at=endpoint.created_at
    )


def _delivery_public(row: WebhookDelivery) -> WebhookDeliveryPublic:
    return WebhookDeliveryPublic(
        id=row.id,
        event_id=row.event_id,
        event_type=row.event_type,
        # A claimed row waits for its worker's answer; to the user it is still pending.
        status=repo.WEBHOOK_PENDING if row.status == repo.WEBHOOK_SENDING else row.status,
        attempts=row.attempts,
        next_attempt_at=None if row.status == repo.WEBHOOK_SENDING else row.next_attempt_at,
        last_status_code=row.last_status_code,
        last_error=row.last_error,
        created_at=row.created_at,
        finished_at=row.finished_at,
        payload=row.payload,
        attempts_log=[WebhookAttemptPublic(**entry) for entry in row.attempts_log or []],
    )


def _own_endpoint(session, tenant_id: str, endpoint_id: str) -> WebhookEndpoint:
    endpoint = repo.get_webhook_endpoint(session, tenant_id=tenant_id, endpoint_id=endpoint_id)
    if endpoint is None:  # another tenant's endpoint is indistinguishable from a missing one
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"webhook {endpoint_id} not found")
    return endpoint


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=WebhookCreatedPublic,
    responses={422: {"description": "unknown event, bad URL, or a private address"}},
)
def create_webhook(body: WebhookCreate, tenant: TenantDep, rt: RuntimeDep) -> WebhookCreatedPublic:
    events = validate_event_names(body.events)
    target = check_callback_url(body.url, allow_private=rt.settings.webhook_allow_private)
    secret = new_endpoint_secret()
    sealed = seal_endpoint_secret(rt.settings, secret)  # stored encrypted, shown once below
    with rt.session() as s:
        endpoint = repo.create_webhook_endpoint(
            s, tenant_id=tenant.id, url=target.callback.url, events=events, secret=sealed
        )
        public = _public(endpoint)
    return WebhookCreatedPublic(**public.model_dump(), secret=secret)


@router.get("", response_model=WebhookListPublic)
def list_webhooks(tenant: TenantDep, rt: RuntimeDep) -> WebhookListPublic:
    with rt.session() as s:
        items = [_public(e) for e in repo.list_webhook_endpoints(s, tenant_id=tenant.id)]
    return WebhookListPublic(items=items)


@router.delete("/{endpoint_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_webhook(endpoint_id: str, tenant: TenantDep, rt: RuntimeDep) -> None:
    with rt.session() as s:
        repo.disable_webhook_endpoint(s, endpoint=_own_endpoint(s, tenant.id, endpoint_id))


@router.get("/{endpoint_id}/deliveries", response_model=WebhookDeliveryListPublic)
def list_deliveries(
    endpoint_id: str,
    tenant: TenantDep,
    rt: RuntimeDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> WebhookDeliveryListPublic:
    """Newest first: each event's status, attempts (time, address, response status or error,
    next retry) and payload."""
    with rt.session() as s:
        endpoint = _own_endpoint(s, tenant.id, endpoint_id)
        rows = repo.list_webhook_deliveries(s, endpoint_id=endpoint.id, limit=limit, offset=offset)
        items = [_delivery_public(r) for r in rows]
    return WebhookDeliveryListPublic(items=items, limit=limit, offset=offset)
