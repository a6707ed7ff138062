"""services/training/schedule.py: interval and cron slots, the catch-up rule (the latest missed
slot only), and the cron parser's message for an invalid expression."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from services.core.errors import InvalidInput
from services.training.schedule import Trigger, latest_slot, next_slot

T0 = datetime(2026, 12, 1, tzinfo=UTC)


def at(seconds: float) -> datetime:
    return T0 + timedelta(seconds=seconds)


def test_interval_slots():
    every = Trigger(every_s=5)
    assert latest_slot(every, T0, at(4.99)) is None
    assert next_slot(every, T0, T0) == at(5)
    assert latest_slot(every, T0, at(5)) == at(5)
    assert next_slot(every, T0, at(5)) == at(10)
    # Down from 32 s to 44 s: slots 35 and 40 passed; only 40 is due, then 45.
    assert latest_slot(every, T0, at(44)) == at(40)
    assert next_slot(every, T0, at(44)) == at(45)


def test_cron_slots():
    nightly = Trigger(cron="0 3 * * *")
    assert latest_slot(nightly, T0, at(3600 * 2)) is None
    assert latest_slot(nightly, T0, at(3600 * 3)) == at(3600 * 3)
    assert next_slot(nightly, T0, at(3600 * 3)) == at(3600 * 27)
    assert latest_slot(nightly, T0, at(3600 * 24 * 5)) == at(3600 * (24 * 4 + 3))


def test_bad_triggers():
    with pytest.raises(InvalidInput, match="out of range") as err:
        Trigger(cron="61 * * * *")
    assert err.value.errors[0]["path"] == "cron"
    with pytest.raises(InvalidInput, match="exactly one"):
        Trigger(cron="* * * * *", every_s=5)
    with pytest.raises(InvalidInput, match="exactly one"):
        Trigger()
    with pytest.raises(InvalidInput, match="positive"):
        Trigger(every_s=0)
    assert not Trigger(on_new_demos=10).clocked
    assert next_slot(Trigger(on_new_demos=10), T0, T0) is None
