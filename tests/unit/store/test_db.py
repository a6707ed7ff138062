"""transact_retrying_deadlocks: a transaction Postgres picked as a deadlock's victim runs again
in a fresh session; any other database error, or the last try's deadlock, reaches the caller."""

from __future__ import annotations

from contextlib import contextmanager

import pytest
from sqlalchemy.exc import OperationalError

from services.store.db import transact_retrying_deadlocks


class _PgError(Exception):
    def __init__(self, sqlstate: str) -> None:
        super().__init__(f"SQLSTATE {sqlstate}")
        self.sqlstate = sqlstate


def _failing(sqlstate: str, times: int):
    calls: list[object] = []

    def work(session):
        calls.append(session)
        if len(calls) <= times:
            raise OperationalError("UPDATE jobs ...", {}, _PgError(sqlstate))
        return "done"

    return work, calls


@contextmanager
def _sessions(opened: list[int]):
    opened.append(len(opened))
    yield opened[-1]


def test_a_deadlock_victim_runs_again_in_a_fresh_session():
    opened: list[int] = []
    work, calls = _failing("40P01", times=2)
    assert transact_retrying_deadlocks(lambda: _sessions(opened), work, what="cancel") == "done"
    assert calls == [0, 1, 2]  # three sessions, one per try


def test_other_errors_and_the_last_deadlock_are_raised():
    work, calls = _failing("08006", times=1)  # connection failure: not retried here
    with pytest.raises(OperationalError):
        transact_retrying_deadlocks(lambda: _sessions([]), work, what="cancel")
    assert len(calls) == 1
    work, calls = _failing("40P01", times=5)
    with pytest.raises(OperationalError):
        transact_retrying_deadlocks(lambda: _sessions([]), work, what="cancel", tries=5)
    assert len(calls) == 5
