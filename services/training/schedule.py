"""When a fine-tune schedule fires: slots of a cron expression (croniter) or of a plain
interval (anchor + k * every_s), and the catch-up rule: at `now` a due schedule fires once, for
its latest slot at or before `now`; slots missed while no beat ran are skipped, not replayed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta

from services.core.errors import InvalidInput


@dataclass(frozen=True)
class Trigger:
    """Exactly one of: a 5-field cron expression (UTC), an interval in seconds, or a count of
    new published demonstrations (event trigger: it has no clock slots)."""

    cron: str | None = None
    every_s: int | None = None
    on_new_demos: int | None = None

    def __post_init__(self) -> None:
        given = [n for n in ("cron", "every_s", "on_new_demos") if getattr(self, n) is not None]
        if len(given) != 1:
            raise InvalidInput(
                "a schedule needs exactly one of cron, every_s, on_new_demos",
                errors=[{"path": "trigger", "message": f"given: {given or 'none'}"}],
            )
        for name in ("every_s", "on_new_demos"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or int(value) < 1):
                raise InvalidInput(
                    f"{name} must be a positive integer, got {value!r}",
                    errors=[{"path": name, "message": "must be >= 1"}],
                )
        if self.cron is not None:
            from croniter import croniter

            try:
                croniter(self.cron)
            except (ValueError, KeyError) as exc:
                raise InvalidInput(
                    f"invalid cron expression {self.cron!r}: {exc}",
                    errors=[{"path": "cron", "message": str(exc)}],
                ) from None

    @property
    def clocked(self) -> bool:
        return self.on_new_demos is None


def latest_slot(trigger: Trigger, anchor: datetime, now: datetime) -> datetime | None:
    """The latest slot at or before `now` (UTC), None when the first slot is still ahead.
    Interval slots are anchor + k * every_s for k >= 1; cron slots are the expression's."""
    if trigger.every_s is not None:
        k = math.floor((now - anchor).total_seconds() / trigger.every_s + 1e-9)
        return anchor + timedelta(seconds=k * trigger.every_s) if k >= 1 else None
    if trigger.cron is not None:
        from croniter import croniter

        prev = croniter(trigger.cron, now + timedelta(microseconds=1)).get_prev(datetime)
        return prev if prev > anchor else None
    return None


def next_slot(trigger: Trigger, anchor: datetime, now: datetime) -> datetime | None:
    """The first slot strictly after `now`; None for an event trigger."""
    if trigger.every_s is not None:
        k = max(math.floor((now - anchor).total_seconds() / trigger.every_s + 1e-9), 0) + 1
        return anchor + timedelta(seconds=k * trigger.every_s)
    if trigger.cron is not None:
        from croniter import croniter

        return croniter(trigger.cron, max(now, anchor)).get_next(datetime)
    return None
