"""Celery tasks: thin wrappers that run one shard through the runner and enqueue what became
ready. Task names are stable; payloads are ids only."""

from __future__ import annotations

import base64
import json
import logging
import os
import time
from collections.abc import Sequence
from datetime import timedelta
from functools import lru_cache

from sqlalchemy.exc import InterfaceError, OperationalError

from services.settings import get_settings
from services.store.models import utcnow
from services.workers.celery_app import RECONCILE_TASK, RUN_SHARD_TASK, enqueue, get_celery
from services.workers.orchestrator import (
    ShardRef,
    find_stalled_shards,
    sweepable_staging,
    take_reconciler_lead,
)
from services.workers.runner import Runtime, build_runtime, execute_shard

log = logging.getLogger(__name__)
app = get_celery()


@lru_cache(maxsize=1)
def worker_runtime() -> Runtime:
    return build_runtime(get_settings())


# The reconciler thread builds a runtime in the pool's parent; children forked afterwards build
# their own (HTTP pools of the object store must not be shared across processes).
os.register_at_fork(after_in_child=worker_runtime.cache_clear)


def enqueue_all(refs) -> None:
    for ref in refs:
        try:
            enqueue(ref)
        except Exception as exc:  # the shard is QUEUED in the database: the reconciler resends
            log.warning(
                "enqueue of shard %s failed (reconciler will resend): %s", ref.stage_run_id, exc
            )


# A database that cannot be reached while a message is handled (its claim, or recording past
# the runner's retries): the message is sent again after a backoff instead of being dropped
# (the shard's row decides what the next delivery does; the reconciler is the slower net).
DB_UNREACHABLE_RETRIES = 8


@app.task(
    bind=True,
    name=RUN_SHARD_TASK,
    acks_late=True,
    reject_on_worker_lost=True,
    ignore_result=True,
    max_retries=DB_UNREACHABLE_RETRIES,
)
def run_shard(self, stage_run_id: int) -> str:
    rt = worker_runtime()
    try:
        result = execute_shard(rt, int(stage_run_id))
    except (OperationalError, InterfaceError) as exc:
        countdown = min(2.0**self.request.retries, 30.0)
        log.warning(
            "shard %s: database unreachable, resent in %g s: %s", stage_run_id, countdown, exc
        )
        raise self.retry(exc=exc, countdown=countdown) from exc
    if result.outcome == "retry":
        for ref in result.ready:
            enqueue(ref, countdown=result.retry_in_s)
    else:
        enqueue_all(result.ready)
    log.info("shard %s: %s %s", stage_run_id, result.outcome, result.message)
    return result.outcome


def shards_in_broker(refs: Sequence[ShardRef], *, chunk: int = 1000) -> set[int]:
    """Ids of the shards among `refs` whose run_shard message waits in its Redis queue (the
    list kombu keeps per queue), read in chunks of `chunk` messages."""
    wanted: dict[str, set[int]] = {}
    for ref in refs:
        wanted.setdefault(ref.queue, set()).add(ref.stage_run_id)
    found: set[int] = set()
    with get_celery().connection_for_read() as conn:
        client = conn.default_channel.client
        for queue, ids in wanted.items():
            start = 0
            while ids - found:
                messages = client.lrange(queue, start, start + chunk - 1)
                if not messages:
                    break
                for raw in messages:
                    shard_id = _shard_id_of(raw)
                    if shard_id in ids:
                        found.add(shard_id)
                start += chunk
    return found


def _shard_id_of(raw: bytes) -> int | None:
    """The stage-run id a run_shard message carries (Celery protocol 2), None for others."""
    try:
        message = json.loads(raw)
        if message.get("headers", {}).get("task") != RUN_SHARD_TASK:
            return None
        body = message["body"]
        if message.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        return int(args[0])
    except (ValueError, KeyError, IndexError, TypeError):
        return None


def reconcile_once(*, in_broker=shards_in_broker) -> int:
    """One reconciler pass, by the leader only (take_reconciler_lead; other workers' passes
    return 0 at once): re-sends shards whose message is lost and is not waiting in its queue."""
    rt = worker_runtime()
    with rt.session() as s:
        if not take_reconciler_lead(s):
            return 0
        refs = find_stalled_shards(
            s,
            requeue_stale_queued_s=rt.settings.requeue_stale_queued_s,
            max_inflight=rt.settings.max_inflight_shards,
            in_broker=in_broker,
        )
    enqueue_all(refs)
    if refs:
        log.info("reconciler re-sent %d shards", len(refs))
    if rt.settings.staging_sweep_s > 0 and time.monotonic() >= _next_sweep[0]:
        _next_sweep[0] = time.monotonic() + rt.settings.staging_sweep_s
        try:
            sweep_staging(rt)
        except Exception as exc:  # leftovers only cost space; the next sweep tries again
            log.warning("staging sweep failed: %s", exc)
    return len(refs)


_next_sweep = [0.0]  # this process's next staging sweep (time.monotonic)


def sweep_staging(rt: Runtime) -> int:
    """Deletes what killed attempts of finished jobs left under attempts/ (sweepable_staging);
    returns the number of attempt prefixes deleted."""
    keys = rt.store.list("attempts/")
    finished_before = utcnow() - timedelta(seconds=2 * rt.settings.lease_s)
    with rt.session() as s:
        prefixes = sweepable_staging(s, keys, finished_before=finished_before)
    for prefix in prefixes:
        rt.store.delete_prefix(prefix)
    if prefixes:
        log.info("staging sweep deleted %d attempts' leftovers", len(prefixes))
    return len(prefixes)


@app.task(name=RECONCILE_TASK, ignore_result=True)
def reconcile() -> int:
    return reconcile_once()
