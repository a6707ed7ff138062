"""Webhook events and their delivery: outbox rows written in the transaction that finishes a job
or publishes a dataset, and the workers' delivery loop that sends due rows (signed as Standard
Webhooks, to the address the URL guard checked) with backoff, logging every attempt."""

from __future__ import annotations

import base64
import ipaddress
import json
import logging
import secrets
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import httpx
from sqlalchemy.orm import Session
from standardwebhooks import Webhook

from services.core.dag import JobState
from services.core.errors import InvalidInput
from services.core.net import CallbackUrl, checked_addresses, parse_callback_url
from services.core.secretbox import (
    DEVELOPMENT_KEY_MATERIAL,
    SealedSecretError,
    SecretBox,
    is_sealed,
)
from services.core.webhooks import (
    DATASET_PUBLISHED,
    JOB_FAILED,
    JOB_SUCCEEDED,
    event_body,
    next_retry,
)
from services.settings import Settings, get_settings
from services.store import repo
from services.store.db import session_scope
from services.store.models import Job, StageRun, WebhookDelivery, WebhookEndpoint, utcnow

log = logging.getLogger(__name__)

SECRET_PREFIX = "whsec_"
USER_AGENT = "dream-webhooks/1"


def new_endpoint_secret() -> str:
    """A Standard Webhooks signing secret: whsec_ + base64 of 32 random bytes."""
    return SECRET_PREFIX + base64.b64encode(secrets.token_bytes(32)).decode()


# --- signing secrets at rest: sealed with DREAM_SECRETS_KEY (about 115 characters) ------------

_SECRET_CONTEXT = "webhook_endpoints.secret"


def secret_box(settings: Settings) -> SecretBox:
    """The box that seals endpoint secrets: DREAM_SECRETS_KEY, or outside production (where the
    settings refuse to start without one) the fixed development key."""
    if settings.secrets_key is not None:
        return SecretBox(settings.secrets_key.get_secret_value())
    if settings.env == "production":
        raise RuntimeError("DREAM_SECRETS_KEY is required in production")
    return SecretBox(DEVELOPMENT_KEY_MATERIAL)


def seal_endpoint_secret(settings: Settings, secret: str) -> str:
    """What the webhook_endpoints.secret column stores for a new endpoint's whsec_ secret."""
    return secret_box(settings).seal(secret, context=_SECRET_CONTEXT)


def endpoint_signing_secret(settings: Settings, endpoint: WebhookEndpoint) -> str | None:
    """The whsec_ secret that signs this endpoint's deliveries; None when the stored token does
    not open (another DREAM_SECRETS_KEY). A plaintext stored before sealing existed is still
    read, and sealed in place (the caller's transaction commits it)."""
    box = secret_box(settings)
    if not is_sealed(endpoint.secret):
        plain = endpoint.secret
        endpoint.secret = box.seal(plain, context=_SECRET_CONTEXT)
        return plain
    try:
        return box.open(endpoint.secret, context=_SECRET_CONTEXT)
    except SealedSecretError as exc:
        log.error("webhook endpoint %s: %s", endpoint.id, exc)
        return None


# --- events (called inside the orchestrator's transaction) ---------------------------------


def _emit(session: Session, *, tenant_id: str, event_type: str, data: dict[str, Any]) -> None:
    event_id = "msg_" + uuid.uuid4().hex
    body = event_body(event_type, data, utcnow())
    repo.add_webhook_event(
        session, tenant_id=tenant_id, event_id=event_id, event_type=event_type, body=body
    )


def emit_job_finished(session: Session, *, job: Job) -> None:
    """job.succeeded / job.failed for a job whose terminal state was just set."""
    event_type = {JobState.SUCCEEDED: JOB_SUCCEEDED, JobState.FAILED: JOB_FAILED}.get(job.status)
    if event_type is None:
        return
    data = {
        "job_id": job.id,
        "status": str(job.status),
        "error": job.error,
        "instruction": job.instruction,
        "finished_at": job.finished_at.isoformat() if job.finished_at else None,
    }
    _emit(session, tenant_id=job.tenant_id, event_type=event_type, data=data)


def emit_dataset_published(session: Session, *, row: StageRun) -> None:
    """dataset.published for a `publish` shard that just succeeded (its metrics name the
    dataset's prefix and counts)."""
    job = session.get(Job, row.job_id)
    metrics = row.metrics or {}
    data = {
        "job_id": row.job_id,
        "prefix": metrics.get("prefix"),
        "episodes": metrics.get("episodes"),
        "frames": metrics.get("frames"),
    }
    _emit(session, tenant_id=job.tenant_id, event_type=DATASET_PUBLISHED, data=data)


# --- the URL guard at the edges (DNS) --------------------------------------------------------


def resolve_host(host: str, port: int) -> list[str]:
    """Every address `host` resolves to (A and AAAA), in resolver order; [] when it does not."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return []
    return list(dict.fromkeys(info[4][0] for info in infos))


@dataclass(frozen=True)
class PinnedTarget:
    """A callback URL and the checked addresses a connection may go to (in resolver order)."""

    callback: CallbackUrl
    addresses: list[str]


def check_callback_url(url: str, *, allow_private: bool) -> PinnedTarget:
    """Parses the URL, resolves its host and checks every address (InvalidInput / PrivateAddress
    -> 422 at the API, a failed attempt at delivery)."""
    callback = parse_callback_url(url)
    addresses = resolve_host(callback.host, callback.port)
    checked = checked_addresses(callback.host, addresses, allow_private=allow_private)
    return PinnedTarget(callback, checked)


# --- delivery --------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttemptResult:
    status_code: int | None
    error: str | None
    address: str | None
    duration_ms: float

    @property
    def ok(self) -> bool:
        return self.status_code is not None and 200 <= self.status_code < 300


def send_signed(
    client: httpx.Client,
    *,
    url: str,
    secret: str,
    message_id: str,
    body: bytes,
    allow_private: bool,
) -> AttemptResult:
    """One attempt: resolve and check the host now (DNS may have changed since creation), then
    connect to a checked address itself (the next one only when a connection cannot be made),
    with the name in the Host header and as TLS SNI / certificate name, so no second lookup can
    redirect the request. Redirects are not followed: a 3xx is a failed attempt."""
    start = time.perf_counter()

    def elapsed_ms() -> float:
        return (time.perf_counter() - start) * 1e3

    try:
        target = check_callback_url(url, allow_private=allow_private)
    except InvalidInput as exc:
        return AttemptResult(None, exc.message, None, elapsed_ms())
    now = utcnow()
    headers = {
        "Host": httpx.URL(url).netloc.decode("ascii"),
        "Content-Type": "application/json",
        "User-Agent": USER_AGENT,
        "webhook-id": message_id,
        "webhook-timestamp": str(int(now.timestamp())),
        "webhook-signature": Webhook(secret).sign(message_id, now, body),
    }
    extensions = {}
    if target.callback.scheme == "https" and not _is_ip_literal(target.callback.host):
        extensions["sni_hostname"] = target.callback.host
    error = "no address"
    for address in target.addresses:
        request_url = httpx.URL(url).copy_with(host=address)
        try:
            response = client.post(
                request_url, content=body, headers=headers, extensions=extensions
            )
        except httpx.ConnectError as exc:
            error = f"ConnectError: {exc}"[:500]
            continue  # nothing was sent: the next checked address may answer
        except httpx.HTTPError as exc:
            return AttemptResult(None, f"{type(exc).__name__}: {exc}"[:500], address, elapsed_ms())
        code = response.status_code
        return AttemptResult(
            code, None if 200 <= code < 300 else f"HTTP {code}", address, elapsed_ms()
        )
    return AttemptResult(None, error, target.addresses[-1], elapsed_ms())


def _is_ip_literal(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def delivery_body(delivery: WebhookDelivery) -> bytes:
    """The exact bytes that are signed and sent (stable across retries)."""
    return json.dumps(delivery.payload, separators=(",", ":"), sort_keys=True).encode()


def _iso(at: datetime | None) -> str | None:
    return at.isoformat() if at else None


def deliver_due(settings: Settings, *, limit: int = 20) -> int:
    """Claims due deliveries (committed before any request goes out, so no transaction is held
    open during HTTP), sends each, records each attempt. Returns how many were attempted."""
    claim_s = 3 * settings.webhook_timeout_s + 30
    with session_scope(settings.database_url) as session:
        claimed = repo.claim_due_webhook_deliveries(
            session, now=utcnow(), claim_s=claim_s, limit=limit
        )
        work = [
            (
                d.id,
                d.attempts,
                d.event_id,
                d.event_type,
                d.created_at,
                delivery_body(d),
                e.url,
                endpoint_signing_secret(settings, e),
            )
            for d, e in claimed
        ]
    if not work:
        return 0
    with httpx.Client(
        timeout=settings.webhook_timeout_s, follow_redirects=False, trust_env=False
    ) as client:
        for delivery_id, attempt, event_id, event_type, created_at, body, url, secret in work:
            attempted_at = utcnow()
            if secret is None:  # nothing is sent unsigned: the attempt fails and is retried
                result = AttemptResult(None, _UNREADABLE_SECRET, None, 0.0)
            else:
                result = send_signed(
                    client,
                    url=url,
                    secret=secret,
                    message_id=event_id,
                    body=body,
                    allow_private=settings.webhook_allow_private,
                )
            _record(settings, delivery_id, attempt, created_at, attempted_at, result)
            log.info(
                "webhook delivery %s (%s) attempt %d: %s",
                delivery_id,
                event_type,
                attempt,
                result.status_code if result.ok else result.error,
            )
    return len(work)


_UNREADABLE_SECRET = "the endpoint's signing secret does not open (was DREAM_SECRETS_KEY changed?)"


def _record(
    settings: Settings,
    delivery_id: int,
    attempt: int,
    created_at: datetime,
    attempted_at: datetime,
    result: AttemptResult,
) -> None:
    if result.ok:
        status, next_at, give_up = repo.WEBHOOK_SUCCEEDED, None, ""
    else:
        verdict = next_retry(
            attempts=attempt,
            created_at=created_at,
            now=utcnow(),
            backoff_s=settings.webhook_backoff_s,
            give_up_after_s=settings.webhook_give_up_after_s,
        )
        next_at, give_up = verdict.next_attempt_at, verdict.reason
        status = repo.WEBHOOK_PENDING if next_at else repo.WEBHOOK_FAILED
    entry = {
        "attempt": attempt,
        "at": _iso(attempted_at),
        "address": result.address,
        "status_code": result.status_code,
        "error": result.error,
        "duration_ms": round(result.duration_ms, 1),
        "next_attempt_at": _iso(next_at),
    }
    error = f"{result.error}; {give_up}" if give_up else result.error
    with session_scope(settings.database_url) as session:
        repo.record_webhook_attempt(
            session,
            delivery_id=delivery_id,
            attempt=attempt,
            status=status,
            next_attempt_at=next_at,
            status_code=result.status_code,
            error=error,
            log_entry=entry,
        )


# --- the loop inside every worker ------------------------------------------------------------


class DeliveryLoop(threading.Thread):
    """Sends due webhook deliveries every `interval_s`; several of them (one per worker process)
    share the work through SKIP LOCKED claims."""

    def __init__(self, settings: Settings) -> None:
        super().__init__(daemon=True, name="dream-webhooks")
        self.settings = settings
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.settings.webhook_poll_interval_s):
            try:
                while deliver_due(self.settings) and not self._stop_event.is_set():
                    pass  # a full batch may mean more are due
            except Exception as exc:  # keep the loop alive; the next tick retries
                log.warning("webhook delivery loop failed: %s", type(exc).__name__)

    def stop(self) -> None:
        self._stop_event.set()


_loop: DeliveryLoop | None = None


def start_delivery_loop(*, after_fork: bool = False) -> None:
    """Starts this process's delivery loop once (a loop object inherited through fork is not
    running in the child, hence `after_fork`). Interval 0 disables it."""
    global _loop
    if after_fork:
        _loop = None
    settings = get_settings()
    if settings.webhook_poll_interval_s > 0 and _loop is None:
        _loop = DeliveryLoop(settings)
        _loop.start()


def stop_delivery_loop() -> None:
    if _loop is not None:
        _loop.stop()
