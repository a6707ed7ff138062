"""What the API may say about a failure: which dependency is down, in words that name no host,
bucket, key or credential (the detail goes to the server log)."""

from __future__ import annotations

from services.core.errors import StoreUnavailable, TransientError
from services.workers.submission import BrokerUnavailable


def unavailable_reason(exc: TransientError) -> str:
    """Which dependency is down: "object store unavailable", "message broker unavailable" or
    "a dependency is unavailable"."""
    if isinstance(exc, StoreUnavailable):
        return "object store unavailable"
    if isinstance(exc, BrokerUnavailable):
        return "message broker unavailable"
    return "a dependency is unavailable"
