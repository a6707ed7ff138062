"""Short-lived, per-process caches that let many viewers of one job share the work of showing
it: a rendered job page for `PAGE_TTL_S`, a session key's validity for `KEY_TTL_S`, and one
database poll per watched job for all its open event streams (`JobWatch`). Every entry is keyed
by tenant, so a cached value is only ever served to the tenant it was computed for."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")
log = logging.getLogger(__name__)


class TtlCache(Generic[K, V]):
    """A value per key for `ttl_s` seconds, computed once however many threads ask for it at
    the same time (the others wait for the first). Exceptions are not cached. Least recently
    used keys beyond `max_entries` are dropped."""

    def __init__(
        self, ttl_s: float, *, max_entries: int = 1024, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s = ttl_s
        self._max = max_entries
        self._clock = clock
        self._values: OrderedDict[K, tuple[float, V]] = OrderedDict()
        self._locks: dict[K, threading.Lock] = {}
        self._guard = threading.Lock()
        # When an entry was last invalidated: a value read before then is not stored (a change
        # made meanwhile must not be hidden by a read that began before it).
        self._invalidated_at = -math.inf

    def get_or_compute(self, key: K, compute: Callable[[], V]) -> V:
        hit = self._fresh(key)
        if hit is not None:
            return hit[1]
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            hit = self._fresh(key)  # computed by the thread we waited for
            if hit is not None:
                return hit[1]
            started = self._clock()  # a value is never served later than ttl_s after its read
            value = compute()
            self.put(key, value, started)
            return value

    def peek(self, key: K) -> tuple[bool, V | None]:
        """(True, value) while a fresh value is cached, else (False, None); never computes."""
        hit = self._fresh(key)
        return (True, hit[1]) if hit is not None else (False, None)

    def peek_expiry(self, key: K) -> tuple[V, float] | None:
        """(value, the clock time it expires) while fresh, else None; never computes."""
        hit = self._fresh(key)
        return (hit[1], hit[0]) if hit is not None else None

    def put(self, key: K, value: V, read_at: float) -> None:
        """Stores a value computed from a read that started at `read_at` (this cache's clock):
        it expires ttl_s after that read, as a computed one does. Not stored when an
        invalidation came at or after the read's start."""
        with self._guard:
            if read_at <= self._invalidated_at:
                return
            self._values[key] = (read_at + self.ttl_s, value)
            self._values.move_to_end(key)
            while len(self._values) > self._max:
                old, _ = self._values.popitem(last=False)
                self._locks.pop(old, None)

    def now(self) -> float:
        return self._clock()

    def invalidate(self, key: K) -> None:
        with self._guard:
            self._values.pop(key, None)
            self._invalidated_at = self._clock()

    def invalidate_matching(self, predicate: Callable[[K], bool]) -> None:
        """Drops every cached key for which `predicate` is true (O(entries))."""
        with self._guard:
            for key in [k for k in self._values if predicate(k)]:
                del self._values[key]
            self._invalidated_at = self._clock()

    def _fresh(self, key: K) -> tuple[float, V] | None:
        with self._guard:
            entry = self._values.get(key)
            if entry is None or entry[0] <= self._clock():
                return None
            self._values.move_to_end(key)
            return entry


@dataclass
class Snapshot:
    """What a watched job's streams send: its status, the live sections' digest and HTML."""

    status: str
    digest: str
    html: str
    terminal: bool


@dataclass
class _Watch:
    subscribers: int = 0
    version: int = 0
    snapshot: Snapshot | None = None
    changed: asyncio.Condition = field(default_factory=asyncio.Condition)
    task: asyncio.Task | None = None


class JobWatch:
    """One poll of the database per watched (tenant, job) every `poll_s`, shared by all its open
    event streams, instead of one per stream. `poll` runs in a worker thread and returns the
    job's current Snapshot, or None once the job is gone. The poll stops with the last
    subscriber. All methods run on the event loop."""

    def __init__(self, poll_s: float) -> None:
        self.poll_s = poll_s
        self._watches: dict[tuple[str, str], _Watch] = {}

    def subscribe(self, key: tuple[str, str], poll: Callable[[], Snapshot | None]) -> _Watch:
        watch = self._watches.get(key)
        if watch is None:
            watch = self._watches[key] = _Watch()
            watch.task = asyncio.get_running_loop().create_task(self._run(key, watch, poll))
        watch.subscribers += 1
        return watch

    def unsubscribe(self, key: tuple[str, str], watch: _Watch) -> None:
        watch.subscribers -= 1
        if watch.subscribers <= 0 and self._watches.get(key) is watch:
            del self._watches[key]
            if watch.task is not None:
                watch.task.cancel()

    async def next(self, watch: _Watch, seen: int, timeout_s: float) -> int:
        """Wait until the watch has a version newer than `seen` (or `timeout_s` passed); the
        version now."""
        async with watch.changed:
            if watch.version == seen:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(
                        watch.changed.wait_for(lambda: watch.version != seen), timeout_s
                    )
            return watch.version

    async def _run(self, key: tuple[str, str], watch: _Watch, poll: Callable[[], Any]) -> None:
        from starlette.concurrency import run_in_threadpool

        while True:
            try:
                snapshot = await run_in_threadpool(poll)
            except Exception:  # a database outage: the streams keep waiting, the poll goes on
                log.warning("dashboard: polling job %s failed; retrying", key[1], exc_info=True)
                await asyncio.sleep(self.poll_s)
                continue
            previous = watch.snapshot
            if snapshot is None or previous is None or snapshot.digest != previous.digest:
                async with watch.changed:
                    watch.snapshot = snapshot
                    watch.version += 1
                    watch.changed.notify_all()
            if snapshot is None or snapshot.terminal:
                if self._watches.get(key) is watch:
                    del self._watches[key]
                return
            await asyncio.sleep(self.poll_s)


@dataclass
class DashboardCaches:
    """The dashboard's caches of one API app (kept on `app.state`)."""

    # (tenant id, API key id) -> the tenant while that key is active, else None.
    keys: TtlCache[tuple[str, str], Any]
    # (tenant id, job id) -> the job page's HTML with a placeholder for the viewer's CSRF token.
    pages: TtlCache[tuple[str, str], str]
    watch: JobWatch
