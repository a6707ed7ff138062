"""Engine and session factory for the configured database URL (Postgres or SQLite)."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from functools import lru_cache
from pathlib import Path
from typing import TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


_engines: dict[str, Engine] = {}


def get_engine(url: str) -> Engine:
    """One engine per URL for the life of the process."""
    if url in _engines:
        return _engines[url]
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
    else:
        engine = create_engine(
            url,
            pool_pre_ping=True,
            # >= the API's 40 threadpool workers, so a request never waits for a connection.
            pool_size=20,
            max_overflow=30,
            pool_timeout=10,
            connect_args={"connect_timeout": 5},
        )
    _engines[url] = engine
    return engine


def _forget_pools_after_fork() -> None:
    """A forked child (Celery prefork pool) must not reuse its parent's open connections."""
    for engine in _engines.values():
        engine.dispose(close=False)


os.register_at_fork(after_in_child=_forget_pools_after_fork)


@lru_cache(maxsize=8)
def get_sessionmaker(url: str) -> sessionmaker[Session]:
    return sessionmaker(get_engine(url), expire_on_commit=False)


@contextmanager
def session_scope(url: str) -> Iterator[Session]:
    """A session in a transaction: committed on success, rolled back on any exception."""
    session = get_sessionmaker(url)()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def is_deadlock(exc: BaseException) -> bool:
    """Postgres chose this transaction as a deadlock's victim (SQLSTATE 40P01): running it
    again succeeds once the other transaction has committed."""
    orig = getattr(exc, "orig", None)
    return (getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)) == "40P01"


DEADLOCK_RETRIES = 5
T = TypeVar("T")


def transact_retrying_deadlocks(
    session: Callable[[], AbstractContextManager[Session]],
    work: Callable[[Session], T],
    *,
    what: str,
    tries: int = DEADLOCK_RETRIES,
) -> T:
    """`work` in a transaction of its own, run again (up to `tries` times in all) when Postgres
    picks it as a deadlock's victim: a route that locks a job and then its shards (cancel,
    retry) meets a worker that locks a shard and then its job; the worker retries its
    recording, and the route's fresh transaction sees the worker's commit."""
    for attempt in range(1, tries + 1):
        try:
            with session() as s:
                return work(s)
        except OperationalError as exc:
            if not is_deadlock(exc) or attempt == tries:
                raise
            log.info("%s lost a deadlock (try %d of %d), running it again", what, attempt, tries)
    raise AssertionError("unreachable: the last try returns or raises")


def is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"
