"""Unit tests of webhook events and the retry schedule (services/core/webhooks.py)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from services.core.errors import InvalidInput
from services.core.webhooks import WEBHOOK_EVENTS, next_retry, validate_event_names

T0 = datetime(2026, 12, 20, 12, 0, tzinfo=UTC)
SCHEDULE = [5, 30, 120, 600, 1800, 3600]


def test_schedule_grows_then_repeats_its_last_step():
    waits = []
    now = T0
    for attempt in range(1, 9):
        verdict = next_retry(
            attempts=attempt, created_at=T0, now=now, backoff_s=SCHEDULE, give_up_after_s=86400
        )
        waits.append((verdict.next_attempt_at - now).total_seconds())
        now = verdict.next_attempt_at
    assert waits == [5, 30, 120, 600, 1800, 3600, 3600, 3600]


def test_gives_up_when_the_next_try_would_pass_24_hours():
    now, attempt = T0, 0
    while True:
        attempt += 1
        verdict = next_retry(
            attempts=attempt, created_at=T0, now=now, backoff_s=SCHEDULE, give_up_after_s=86400
        )
        if verdict.next_attempt_at is None:
            break
        now = verdict.next_attempt_at
    # 5+30+120+600+1800 s = 42.6 min, then hourly: the 28th try is the last inside 24 h.
    assert attempt == 29
    assert now - T0 <= timedelta(hours=24) < now - T0 + timedelta(seconds=3600)
    assert verdict.reason.startswith("gave up after 29 attempts")


def test_misuse_raises():
    with pytest.raises(ValueError):
        next_retry(attempts=0, created_at=T0, now=T0, backoff_s=SCHEDULE, give_up_after_s=1)


def test_unknown_events_are_refused_listing_the_known_ones():
    with pytest.raises(InvalidInput) as err:
        validate_event_names(["job.succeeded", "job.exploded"])
    assert "'job.exploded'" in err.value.message
    assert all(name in err.value.message for name in WEBHOOK_EVENTS)
    assert err.value.errors == [{"path": "events", "message": "unknown event 'job.exploded'"}]
    with pytest.raises(InvalidInput, match="at least one event"):
        validate_event_names([])


def test_known_events_are_deduplicated_in_order():
    events = ["dataset.published", "job.failed", "dataset.published"]
    assert validate_event_names(events) == ["dataset.published", "job.failed"]
