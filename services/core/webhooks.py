"""Webhook events and their delivery schedule, as pure data: the event names a tenant may
subscribe to, the body each event carries, and when a failed delivery is tried again."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from services.core.errors import InvalidInput

JOB_SUCCEEDED = "job.succeeded"
JOB_FAILED = "job.failed"
DATASET_PUBLISHED = "dataset.published"
WEBHOOK_EVENTS = (JOB_SUCCEEDED, JOB_FAILED, DATASET_PUBLISHED)


def validate_event_names(events: Sequence[str]) -> list[str]:
    """The subscribed events, deduplicated in the given order. Raises InvalidInput naming the
    unknown ones and listing the known ones."""
    unknown = [e for e in events if e not in WEBHOOK_EVENTS]
    if unknown:
        raise InvalidInput(
            f"unknown webhook event(s) {', '.join(map(repr, unknown))}; "
            f"known events: {', '.join(WEBHOOK_EVENTS)}",
            errors=[{"path": "events", "message": f"unknown event {e!r}"} for e in unknown],
        )
    if not events:
        raise InvalidInput(
            f"subscribe to at least one event: {', '.join(WEBHOOK_EVENTS)}",
            errors=[{"path": "events", "message": "empty"}],
        )
    return list(dict.fromkeys(events))


def event_body(event_type: str, data: dict[str, Any], at: datetime) -> dict[str, Any]:
    """The JSON body of one event, in the Standard Webhooks shape {type, timestamp, data}."""
    return {"type": event_type, "timestamp": at.isoformat(), "data": data}


@dataclass(frozen=True)
class RetryVerdict:
    """After a failed attempt: when to try again, or None when the delivery gives up."""

    next_attempt_at: datetime | None
    reason: str = ""


def next_retry(
    *,
    attempts: int,
    created_at: datetime,
    now: datetime,
    backoff_s: Sequence[float],
    give_up_after_s: float,
) -> RetryVerdict:
    """Exponential-looking backoff from an explicit schedule: after attempt n (1-based) wait
    backoff_s[n-1] seconds, the last value repeating; gives up when the next try would fall
    later than `give_up_after_s` seconds after the event was created."""
    if attempts < 1 or not backoff_s:
        raise ValueError("next_retry needs attempts >= 1 and a non-empty schedule")
    wait = backoff_s[min(attempts, len(backoff_s)) - 1]
    at = now + timedelta(seconds=wait)
    deadline = created_at + timedelta(seconds=give_up_after_s)
    if at > deadline:
        spent_s = (now - created_at).total_seconds()
        return RetryVerdict(None, f"gave up after {attempts} attempts over {spent_s:.0f} s")
    return RetryVerdict(at)
