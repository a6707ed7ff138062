"""Uploads in flight per tenant, capped across every API process: one Redis sorted set per
tenant (the broker's Redis), a member per upload scored by its expiry on Redis's clock, so the
slots of an API process that crashed free themselves after `ttl_s`. Redis unreachable: this
process's own counter (the cap per process, as before), never no cap."""

from __future__ import annotations

import logging
import threading
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from typing import Any

from starlette.concurrency import run_in_threadpool

from services.core.errors import InvalidInput

log = logging.getLogger(__name__)

LIMIT_SETTING = "DREAM_MAX_CONCURRENT_UPLOADS_PER_TENANT"
KEY_PREFIX = "dream:upload-slots:"
# A slot lives this long past its last refresh; the holder refreshes it every ttl_s / 3.
SLOT_TTL_S = 30.0

# Atomic on the server: drop expired slots, refuse at the limit, else take one. Redis's own
# clock (TIME), so API hosts with skewed clocks agree. Returns {taken (0/1), held before}.
_ACQUIRE = """
local t = redis.call('TIME')
local now = tonumber(t[1]) + tonumber(t[2]) / 1e6
local ttl = tonumber(ARGV[3])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
local held = redis.call('ZCARD', KEYS[1])
if held >= tonumber(ARGV[1]) then return {0, held} end
redis.call('ZADD', KEYS[1], now + ttl, ARGV[2])
redis.call('PEXPIRE', KEYS[1], math.ceil(ttl * 1000))
return {1, held}
"""
# Pushes the expiry of slots this process still holds (XX: a slot that expired stays gone).
_REFRESH = """
local t = redis.call('TIME')
local now = tonumber(t[1]) + tonumber(t[2]) / 1e6
local ttl = tonumber(ARGV[1])
for i, key in ipairs(KEYS) do
  redis.call('ZADD', key, 'XX', now + ttl, ARGV[i + 1])
  redis.call('PEXPIRE', key, math.ceil(ttl * 1000))
end
return #KEYS
"""


class TooManyUploads(InvalidInput):
    """The tenant already has its limit of uploads in flight: HTTP 429 with Retry-After (the
    app's InvalidInput handler reads status_code and retry_after_s)."""

    status_code = 429
    retry_after_s = 5


def _too_many(held: int, limit: int) -> TooManyUploads:
    message = (
        f"this tenant already has {held} uploads in flight, the limit "
        f"({LIMIT_SETTING}) is {limit}; retry shortly"
    )
    return TooManyUploads(
        message,
        errors=[{"path": "body", "message": message, "limit": LIMIT_SETTING, "value": held + 1}],
    )


class UploadSlots:
    """`hold(tenant, limit, redis_url=...)` (or `hold_async` in a route) around an upload.
    With a redis:// or rediss:// URL the cap is shared by every process using that Redis;
    without one (the embedded runtime, one process) it is this process's counter.
    Thread-safe."""

    def __init__(self, *, ttl_s: float = SLOT_TTL_S) -> None:
        if ttl_s <= 0:
            raise ValueError("ttl_s must be positive")
        self.ttl_s = ttl_s
        self._lock = threading.Lock()
        self._in_flight: dict[str, int] = {}  # local mode
        self._held: dict[str, tuple[Any, str]] = {}  # member -> (client, key), Redis mode
        self._clients: dict[str, Any] = {}
        self._refresher: threading.Thread | None = None

    @contextmanager
    def hold(self, tenant_id: str, limit: int, *, redis_url: str | None = None) -> Iterator[None]:
        if redis_url and redis_url.startswith(("redis://", "rediss://")):
            member = self._take_shared(tenant_id, limit, self._client(redis_url))
            if member is not None:
                try:
                    yield
                finally:
                    self._release_shared(member)
                return
        with self._hold_local(tenant_id, limit):
            yield

    @asynccontextmanager
    async def hold_async(
        self, tenant_id: str, limit: int, *, redis_url: str | None = None
    ) -> AsyncIterator[None]:
        """hold() for async routes: the Redis round trips run in the thread pool, so a slow
        Redis never stalls the event loop."""
        if redis_url and redis_url.startswith(("redis://", "rediss://")):
            client = self._client(redis_url)
            member = await run_in_threadpool(self._take_shared, tenant_id, limit, client)
            if member is not None:
                try:
                    yield
                finally:
                    await run_in_threadpool(self._release_shared, member)
                return
        with self._hold_local(tenant_id, limit):
            yield

    @contextmanager
    def _hold_local(self, tenant_id: str, limit: int) -> Iterator[None]:
        with self._lock:
            held = self._in_flight.get(tenant_id, 0)
            if held >= limit:
                raise _too_many(held, limit)
            self._in_flight[tenant_id] = held + 1
        try:
            yield
        finally:
            with self._lock:
                left = self._in_flight[tenant_id] - 1
                if left:
                    self._in_flight[tenant_id] = left
                else:
                    del self._in_flight[tenant_id]

    def _take_shared(self, tenant_id: str, limit: int, client: Any) -> str | None:
        """The member of the slot taken; TooManyUploads at the limit; None when Redis cannot
        be reached (the caller falls back to the local counter)."""
        import redis

        key, member = KEY_PREFIX + tenant_id, uuid.uuid4().hex
        try:
            taken, held = client.eval(_ACQUIRE, 1, key, limit, member, self.ttl_s)
        except redis.RedisError as exc:
            log.warning("upload slots: Redis %s; capping in this process", type(exc).__name__)
            return None
        if not taken:
            raise _too_many(int(held), limit)
        with self._lock:
            self._held[member] = (client, key)
            self._start_refresher()
        return member

    def _release_shared(self, member: str) -> None:
        import redis

        with self._lock:
            client, key = self._held.pop(member)
        try:
            client.zrem(key, member)
        except redis.RedisError as exc:  # it expires after ttl_s on its own
            log.warning("upload slot %s not released: %s", member, type(exc).__name__)

    def _client(self, url: str) -> Any:
        import redis

        with self._lock:
            client = self._clients.get(url)
            if client is None:
                client = redis.Redis.from_url(url, socket_timeout=3, socket_connect_timeout=3)
                self._clients[url] = client
            return client

    def _start_refresher(self) -> None:  # under self._lock
        if self._refresher is None or not self._refresher.is_alive():
            self._refresher = threading.Thread(
                target=self._refresh_forever, daemon=True, name="dream-upload-slots"
            )
            self._refresher.start()

    def _refresh_forever(self) -> None:
        stop = threading.Event()
        while not stop.wait(self.ttl_s / 3):
            with self._lock:
                held = list(self._held.items())
            by_client: dict[int, tuple[Any, list[str], list[str]]] = {}
            for member, (client, key) in held:
                entry = by_client.setdefault(id(client), (client, [], []))
                entry[1].append(key)
                entry[2].append(member)
            for client, keys, members in by_client.values():
                try:
                    client.eval(_REFRESH, len(keys), *keys, self.ttl_s, *members)
                except Exception as exc:  # keep refreshing; a slot lost here only frees early
                    log.warning("upload slots not refreshed: %s", type(exc).__name__)
