"""Celery tasks: thin wrappers that run one shard through the runner and enqueue what became
ready. Task names are stable; payloads are ids only."""

from __future__ import annotations

import logging
import os
from functools import lru_cache

from services.settings import get_settings
from services.workers.celery_app import RECONCILE_TASK, RUN_SHARD_TASK, enqueue, get_celery
from services.workers.orchestrator import find_stalled_shards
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


@app.task(name=RUN_SHARD_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def run_shard(stage_run_id: int) -> str:
    rt = worker_runtime()
    result = execute_shard(rt, int(stage_run_id))
    if result.outcome == "retry":
        for ref in result.ready:
            enqueue(ref, countdown=result.retry_in_s)
    else:
        enqueue_all(result.ready)
    log.info("shard %s: %s %s", stage_run_id, result.outcome, result.message)
    return result.outcome


def reconcile_once() -> int:
    rt = worker_runtime()
    with rt.session() as s:
        refs = find_stalled_shards(
            s,
            requeue_stale_queued_s=rt.settings.requeue_stale_queued_s,
            max_inflight=rt.settings.max_inflight_shards,
        )
    enqueue_all(refs)
    if refs:
        log.info("reconciler re-sent %d shards", len(refs))
    return len(refs)


@app.task(name=RECONCILE_TASK, ignore_result=True)
def reconcile() -> int:
    return reconcile_once()
