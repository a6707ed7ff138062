"""The per-tenant upload cap across API processes (issue 18 item 4) on the real Redis: two
processes' slot counters share one cap, a slot held by a process that was killed frees itself
after the slot TTL while a live holder keeps its slot past it, and an unreachable Redis still
caps uploads in the process."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import pytest
import redis

from services.api.upload_slots import KEY_PREFIX, TooManyUploads, UploadSlots
from tests.integration.conftest import ROOT, child_env, wait_for

TTL_S = 1.0

HOLDER = """
import sys, time
from services.api.upload_slots import UploadSlots
slots = UploadSlots(ttl_s=float(sys.argv[3]))
held = slots.hold(sys.argv[2], 1, redis_url=sys.argv[1])  # kept: a dropped one releases
held.__enter__()
print("held", flush=True)
time.sleep(120)
"""


def tenant() -> str:
    return f"slots-{uuid.uuid4().hex[:12]}"


def held(settings, tenant_id: str) -> int:
    return redis.Redis.from_url(settings.broker_url).zcard(KEY_PREFIX + tenant_id)


def test_two_processes_share_one_cap_per_tenant(settings):
    url, a, b = settings.broker_url, UploadSlots(), UploadSlots()  # as in two API processes
    t, other = tenant(), tenant()
    with a.hold(t, 2, redis_url=url), b.hold(t, 2, redis_url=url):
        refused = pytest.raises(TooManyUploads, match=r"2 uploads in flight.* is 2")
        with refused as caught, a.hold(t, 2, redis_url=url):
            pass
        assert caught.value.errors[0]["value"] == 3 and caught.value.status_code == 429
        with b.hold(other, 2, redis_url=url):  # another tenant is not affected
            assert held(settings, other) == 1
    assert held(settings, t) == 0  # released on exit
    with a.hold(t, 1, redis_url=url):
        pass


def test_a_killed_holder_frees_its_slot_after_the_ttl_and_a_live_one_keeps_it(settings):
    url, t = settings.broker_url, tenant()
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, url, t, str(TTL_S)],
        env=child_env(),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        time.sleep(3 * TTL_S)  # alive: its refresher keeps the slot past the TTL
        with pytest.raises(TooManyUploads), UploadSlots(ttl_s=TTL_S).hold(t, 1, redis_url=url):
            pass
    finally:
        proc.kill()  # SIGKILL: no release, as when an API process crashes
        proc.wait(timeout=10)
    killed_at = time.monotonic()

    def slot_taken() -> bool:
        try:
            with UploadSlots(ttl_s=TTL_S).hold(t, 1, redis_url=url):
                return True
        except TooManyUploads:
            return False

    wait_for(slot_taken, timeout=10 * TTL_S, what="the killed holder's slot to expire")
    assert time.monotonic() - killed_at <= 10 * TTL_S


def test_unreachable_redis_still_caps_in_the_process():
    slots, url = UploadSlots(), "redis://127.0.0.1:9/0"  # nothing listens on port 9
    refused = pytest.raises(TooManyUploads)
    with slots.hold("t", 1, redis_url=url), refused, slots.hold("t", 1, redis_url=url):
        pass
    with slots.hold("t", 1, redis_url=url):  # freed again
        pass


def test_the_async_hold_shares_the_same_slots(settings):
    import asyncio

    url, t, slots = settings.broker_url, tenant(), UploadSlots()

    async def run() -> None:
        async with slots.hold_async(t, 1, redis_url=url):
            assert held(settings, t) == 1
            with pytest.raises(TooManyUploads), UploadSlots().hold(t, 1, redis_url=url):
                pass
        assert held(settings, t) == 0

    asyncio.run(run())
