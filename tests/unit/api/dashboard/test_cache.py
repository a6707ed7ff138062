"""The dashboard's shared caches: one computation per key and TTL however many ask at once,
one database poll per watched job however many streams are open."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from services.api.dashboard.cache import JobWatch, Snapshot, TtlCache


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_value_is_computed_once_per_ttl_and_again_after_it():
    clock = Clock()
    cache: TtlCache[str, int] = TtlCache(0.5, clock=clock)
    calls = []

    def compute() -> int:
        calls.append(1)
        return len(calls)

    assert [cache.get_or_compute("a", compute) for _ in range(5)] == [1] * 5
    clock.now = 0.49
    assert cache.get_or_compute("a", compute) == 1
    clock.now = 0.5
    assert cache.get_or_compute("a", compute) == 2
    assert cache.get_or_compute("b", compute) == 3  # keys never share a value
    cache.invalidate("a")
    assert cache.get_or_compute("a", compute) == 4


def test_concurrent_misses_compute_once():
    cache: TtlCache[str, int] = TtlCache(60.0)
    calls = []
    gate = threading.Event()

    def compute() -> int:
        calls.append(1)
        gate.wait(5)
        return 7

    results: list[int] = []
    threads = [
        threading.Thread(target=lambda: results.append(cache.get_or_compute("k", compute)))
        for _ in range(20)
    ]
    for t in threads:
        t.start()
    time.sleep(0.2)
    gate.set()
    for t in threads:
        t.join(5)
    assert results == [7] * 20 and len(calls) == 1


def test_an_exception_is_not_cached():
    cache: TtlCache[str, int] = TtlCache(60.0)

    def fail() -> int:
        raise LookupError("gone")

    with pytest.raises(LookupError):
        cache.get_or_compute("k", fail)
    assert cache.get_or_compute("k", lambda: 3) == 3


def test_the_oldest_keys_are_dropped_beyond_max_entries():
    cache: TtlCache[int, int] = TtlCache(60.0, max_entries=3)
    for k in range(5):
        cache.get_or_compute(k, lambda k=k: k)
    assert cache.get_or_compute(0, lambda: -1) == -1
    assert cache.get_or_compute(4, lambda: -1) == 4


def test_one_poll_serves_every_stream_of_a_job_and_stops_with_the_last():
    polls: list[float] = []
    state = {"digest": "a", "terminal": False}

    def poll() -> Snapshot:
        polls.append(time.monotonic())
        return Snapshot("running", state["digest"], f"<p>{state['digest']}</p>", state["terminal"])

    async def scenario() -> None:
        hub = JobWatch(poll_s=0.05)
        key = ("tenant", "job")
        watches = [hub.subscribe(key, poll) for _ in range(30)]
        assert all(w is watches[0] for w in watches)
        watch = watches[0]
        version = await hub.next(watch, 0, 2.0)
        assert version == 1 and watch.snapshot.digest == "a"
        await asyncio.sleep(0.3)
        assert watch.version == 1  # nothing changed: no new version
        n = len(polls)
        assert 3 <= n <= 10  # one poll per 0.05 s, not 30
        state["digest"] = "b"
        version = await hub.next(watch, 1, 2.0)
        assert version == 2 and watch.snapshot.html == "<p>b</p>"
        for w in watches:
            hub.unsubscribe(key, w)
        await asyncio.sleep(0.01)
        stopped = len(polls)
        await asyncio.sleep(0.2)
        assert len(polls) == stopped
        # A new subscriber starts a new poll; a terminal job ends it by itself.
        state["terminal"] = True
        watch = hub.subscribe(key, poll)
        await hub.next(watch, 0, 2.0)
        assert watch.snapshot.terminal
        await asyncio.sleep(0.2)
        assert watch.task.done()

    asyncio.run(scenario())


def test_a_stream_waiting_for_news_times_out_with_the_same_version():
    async def scenario() -> None:
        hub = JobWatch(poll_s=0.05)
        watch = hub.subscribe(("t", "j"), lambda: Snapshot("running", "x", "", False))
        assert await hub.next(watch, 0, 2.0) == 1
        started = time.monotonic()
        assert await hub.next(watch, 1, 0.2) == 1
        assert time.monotonic() - started >= 0.19
        hub.unsubscribe(("t", "j"), watch)

    asyncio.run(scenario())
