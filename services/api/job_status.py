"""The JSON job-status read path under load: per-process caches of API keys and of encoded job
reports / job-list pages for STATUS_TTL_S (keyed by tenant), strong ETags with If-None-Match ->
304, and a Server-Sent Events stream of one job's summary for watchers (one poll per job)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
from collections.abc import AsyncIterator, Callable, Hashable
from dataclasses import dataclass
from typing import Any

from fastapi import Request, Response
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from services.api.dashboard.cache import JobWatch, Snapshot, TtlCache
from services.api.deps import RuntimeDep, get_tenant, tenant_for_key_hash
from services.core.dag import TERMINAL_JOB_STATES
from services.settings import Settings
from services.store.models import Tenant
from services.store.repo import hash_api_key

log = logging.getLogger(__name__)

# The bounded staleness of GET /v1/jobs/{id} and GET /v1/jobs: a response is at most this old
# (seconds). Changes made through this process (submit, cancel, retry) are seen at once.
STATUS_TTL_S = 0.5
# A key's tenant is asked of the database once per KEY_TTL_S: a revoked key is refused within it.
KEY_TTL_S = 0.5
# A watched job's summary is read once per WATCH_POLL_S for all its open event streams.
WATCH_POLL_S = 0.5
# A comment line this often keeps proxies from closing a quiet event stream (seconds).
WATCH_KEEPALIVE_S = 15.0


@dataclass(frozen=True)
class Encoded:
    """A response body as sent and its strong entity tag."""

    body: bytes
    etag: str


def encode(model: BaseModel) -> Encoded:
    body = model.model_dump_json().encode()
    return Encoded(body, '"' + hashlib.blake2b(body, digest_size=16).hexdigest() + '"')


def etag_matches(if_none_match: str | None, etag: str) -> bool:
    """RFC 9110 weak comparison of an If-None-Match list (or `*`) with our tag."""
    if not if_none_match:
        return False
    tags = [t.strip() for t in if_none_match.split(",")]
    return "*" in tags or any(t.removeprefix("W/") == etag for t in tags)


# Per process: key digest -> tenant; (tenant id, route, parameters...) -> Encoded. Entries of
# one tenant are never served to another: the tenant is the first part of every body key, and
# the tenant comes from the caller's own key.
_KEYS: TtlCache[str, Tenant] = TtlCache(KEY_TTL_S, max_entries=4096)
_BODIES: TtlCache[tuple, Encoded] = TtlCache(STATUS_TTL_S, max_entries=4096)


@dataclass(frozen=True)
class Served:
    """A request the routes answered: its body's key in _BODIES and how to compute it again."""

    key: tuple
    compute: Callable[[], Encoded]


# (tenant id, path, raw query string) of a request the routes answered -> Served: how hot_reads
# finds a cached body without routing or validating the request, and reads it again.
REQUEST_MEMORY_S = 30.0
_REQUESTS: TtlCache[tuple, Served] = TtlCache(REQUEST_MEMORY_S, max_entries=4096)
# A key or body that hot_reads serves after this fraction of its TTL is read again in the
# background (once at a time per entry): under steady polling nothing expires, so no burst of
# requests queues behind a recompute, and what is served is still never older than its TTL.
REFRESH_AFTER = 0.5
_refreshing: set[Hashable] = set()
_tasks: set[asyncio.Task] = set()


def _key_digest(authorization: str | None) -> str | None:
    """The digest _KEYS is keyed by, of an `Authorization: Bearer KEY` header; None: no key."""
    scheme, _, key = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        return None
    return hash_api_key(key.strip())


async def cached_tenant(request: Request, rt: RuntimeDep) -> Tenant:
    """get_tenant, with each key's answer kept for KEY_TTL_S; a hit stays on the event loop.
    Refusals (401) are not cached."""
    digest = _key_digest(request.headers.get("authorization"))
    if digest is None:
        return get_tenant(request, rt.settings)  # raises the 401 without touching the database
    hit, tenant = _KEYS.peek(digest)
    if hit:
        return tenant
    return await run_in_threadpool(
        _KEYS.get_or_compute, digest, lambda: get_tenant(request, rt.settings)
    )


def _refresh_soon(cache: TtlCache, key: Hashable, expires_at: float, read) -> None:
    """Starts one background read of `key` when its entry is past REFRESH_AFTER of its TTL.
    read() -> the new value, or None: drop the entry (a revoked key)."""
    if (expires_at - cache.now()) > cache.ttl_s * (1 - REFRESH_AFTER) or key in _refreshing:
        return
    _refreshing.add(key)

    def run() -> None:
        read_at = cache.now()  # put() drops the value if the entry was invalidated meanwhile
        value = read()
        if value is None:
            cache.invalidate(key)
        else:
            cache.put(key, value, read_at)

    async def refresh() -> None:
        try:
            await run_in_threadpool(run)
        except Exception as exc:  # the entry expires; the route then answers (503, ...)
            log.warning("background status read failed: %s", type(exc).__name__)
        finally:
            _refreshing.discard(key)

    task = asyncio.get_running_loop().create_task(refresh())
    _tasks.add(task)
    task.add_done_callback(_tasks.discard)


def cached_key_tenant(authorization: str | None, settings: Settings) -> Tenant | None:
    """The tenant of a key that was accepted less than KEY_TTL_S ago; None otherwise (no key, a
    refused or revoked key, or one not seen lately). Never waits for the database; a key in
    steady use is looked up again in the background (called on the event loop)."""
    digest = _key_digest(authorization)
    entry = _KEYS.peek_expiry(digest) if digest is not None else None
    if entry is None:
        return None
    tenant, expires_at = entry
    _refresh_soon(_KEYS, digest, expires_at, lambda: tenant_for_key_hash(digest, settings))
    return tenant


def cached_body_for(tenant_id: str, path: str, query_string: bytes) -> Encoded | None:
    """The body cached_response encoded less than STATUS_TTL_S ago for this tenant's request of
    `path?query_string` (the same bytes), or None; a body in steady demand is computed again in
    the background (called on the event loop)."""
    served = _REQUESTS.peek((tenant_id, path, query_string))[1]
    entry = _BODIES.peek_expiry(served.key) if served is not None else None
    if entry is None:
        return None
    encoded, expires_at = entry
    _refresh_soon(_BODIES, served.key, expires_at, served.compute)
    return encoded


def job_key(tenant_id: str, job_id: str, *page: Hashable) -> tuple:
    return (tenant_id, "job", job_id, *page)


def list_key(tenant_id: str, *params: Hashable) -> tuple:
    return (tenant_id, "list", *params)


def forget_job(tenant_id: str, job_id: str) -> None:
    """After a change made through this process: the job's reports and the tenant's list pages
    are computed afresh by the next request."""
    _BODIES.invalidate_matching(
        lambda k: k[0] == tenant_id and (k[1] == "list" or (k[1] == "job" and k[2] == job_id))
    )


async def cached_response(
    request: Request, key: tuple, compute: Callable[[], BaseModel]
) -> Response:
    """The encoded body under `key` (computed once per STATUS_TTL_S in a worker thread however
    many requests ask), or 304 when the caller's If-None-Match names its ETag."""
    def read() -> Encoded:
        return encode(compute())

    hit, encoded = _BODIES.peek(key)
    if not hit:
        encoded = await run_in_threadpool(_BODIES.get_or_compute, key, read)
    # key[0] is the tenant (job_key, list_key): the same request of the same tenant maps here.
    scope = request.scope
    served = (key[0], scope["path"], scope["query_string"])
    _REQUESTS.get_or_compute(served, lambda: Served(key, read))
    headers = {"ETag": encoded.etag, "Cache-Control": "private, no-cache"}
    if etag_matches(request.headers.get("if-none-match"), encoded.etag):
        return Response(status_code=304, headers=headers)
    return Response(encoded.body, media_type="application/json", headers=headers)


# --- the event stream ------------------------------------------------------------------------


def watch_snapshot(summary: dict[str, Any] | None) -> Snapshot | None:
    """A job summary (status, stage_summary, error...) as what JobWatch shares; None: gone."""
    if summary is None:
        return None
    data = json.dumps(summary, separators=(",", ":"), default=str)
    # The ETAs in stage_summary move every poll: an event goes out when a count changes.
    shape = [
        summary["status"],
        summary.get("error"),
        [(s["stage"], s["state"], s["counts"]) for s in summary.get("stage_summary", [])],
    ]
    digest = hashlib.blake2b(json.dumps(shape).encode(), digest_size=12).hexdigest()
    return Snapshot(
        status=summary["status"],
        digest=digest,
        html=data,  # the JSON data line of the event (JobWatch carries it as is)
        terminal=summary["status"] in TERMINAL_JOB_STATES,
    )


def _watch_of(request: Request) -> JobWatch:
    watch = getattr(request.app.state, "job_status_watch", None)
    if watch is None:  # one per app: its polls run on the app's event loop
        watch = request.app.state.job_status_watch = JobWatch(WATCH_POLL_S)
    return watch


def sse(event: str, data: str) -> str:
    return f"event: {event}\ndata: {data}\n\n"


async def job_event_stream(
    request: Request,
    tenant_id: str,
    job_id: str,
    poll: Callable[[], Snapshot | None],
    *,
    keepalive_s: float = WATCH_KEEPALIVE_S,
) -> AsyncIterator[str]:
    """`job` events (the job's summary JSON) whenever its status, a stage's state counts or its
    error change, then `done` once it is finished, or `gone` when it disappears. One poll per
    WATCH_POLL_S per watched (tenant, job) serves every stream of it."""
    watches = _watch_of(request)
    key = (tenant_id, job_id)
    watch = watches.subscribe(key, poll)
    last, seen, quiet_s = None, 0, 0.0
    loop = asyncio.get_running_loop()
    try:
        yield "retry: 2000\n\n"
        while not await request.is_disconnected():
            snapshot = watch.snapshot
            if seen and snapshot is None:
                yield sse("gone", json.dumps({"reason": "job not found"}))
                return
            if snapshot is not None and snapshot.digest != last:
                yield sse("job", snapshot.html)
                last, quiet_s = snapshot.digest, 0.0
            if snapshot is not None and snapshot.terminal:
                yield sse("done", json.dumps({"status": snapshot.status}))
                return
            started = loop.time()
            seen = await watches.next(watch, seen, min(keepalive_s, 5.0))
            quiet_s += loop.time() - started
            if quiet_s >= keepalive_s:
                yield ": keepalive\n\n"
                quiet_s = 0.0
    finally:
        watches.unsubscribe(key, watch)
