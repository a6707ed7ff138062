"""The Celery app on Redis: one queue per stage family, late acks, lost-worker rejection,
prefetch 1, per-queue time limits. Tasks carry only ids; Postgres holds the state."""

from __future__ import annotations

import logging
from functools import lru_cache

from celery import Celery
from kombu import Queue as KombuQueue

from services.core.dag import Queue
from services.settings import get_settings

log = logging.getLogger(__name__)

RUN_SHARD_TASK = "dream.run_shard"
RECONCILE_TASK = "dream.reconcile"

# (soft, hard) time limits per queue, seconds. Visibility timeout must exceed the longest.
TIME_LIMITS: dict[Queue, tuple[int, int]] = {
    Queue.INGEST: (900, 1200),
    Queue.RECONSTRUCTION: (4 * 3600, 4 * 3600 + 600),
    Queue.TASKSPEC: (600, 900),
    Queue.TAMP: (2 * 3600, 2 * 3600 + 600),
    Queue.AUGMENT: (2 * 3600, 2 * 3600 + 600),
    Queue.RENDER: (3 * 3600, 3 * 3600 + 600),
    Queue.ASSEMBLE: (3600, 3600 + 600),
    Queue.FINETUNE: (12 * 3600, 12 * 3600 + 600),
}


@lru_cache(maxsize=1)
def get_celery() -> Celery:
    settings = get_settings()
    # By name: the worker imports them at start; this module imports neither (no cycle).
    tasks = [
        "services.workers.tasks",
        "services.workers.reconciler",
        "services.workers.finetune",
        "services.workers.evaluation",
        "services.workers.schedules",
    ]
    app = Celery("dream", broker=settings.broker_url, include=tasks)
    longest = max(hard for _, hard in TIME_LIMITS.values())
    app.conf.update(
        task_queues=[KombuQueue(q.value) for q in Queue],
        task_default_queue=Queue.INGEST.value,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=5,
        broker_transport_options={
            "visibility_timeout": max(settings.visibility_timeout_s, 60),
            "socket_timeout": 10,
            "socket_connect_timeout": 5,
            "max_retries": 2,
        },
        worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=True,
        beat_schedule={
            "reconcile": {
                "task": RECONCILE_TASK,
                "schedule": 30.0,
                "options": {"queue": Queue.ASSEMBLE.value},
            },
            # Fine-tune schedules live in Postgres; this only looks for due ones (a second beat
            # is harmless: each (schedule, slot) fires once, see services/workers/schedules.py).
            "fire-finetune-schedules": {
                "task": "dream.fire_finetune_schedules",
                "schedule": 1.0,
                "options": {"queue": Queue.ASSEMBLE.value, "expires": 10},
            },
        },
    )
    if longest >= settings.visibility_timeout_s:
        log.info(
            "visibility timeout %ss is below the longest time limit %ss; lost messages "
            "are recovered by the lease reconciler",
            settings.visibility_timeout_s,
            longest,
        )
    return app


def enqueue(ref, *, countdown: float = 0.0) -> None:
    """Sends one shard to its queue. Raises kombu/redis errors when the broker is down."""
    queue = Queue(ref.queue)
    soft, hard = TIME_LIMITS[queue]
    get_celery().send_task(
        RUN_SHARD_TASK,
        args=[ref.stage_run_id],
        queue=queue.value,
        soft_time_limit=soft,
        time_limit=hard,
        countdown=countdown or None,
        retry=True,
        retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5},
    )


def ping_broker(timeout_s: float = 3.0) -> None:
    """Raises when the broker cannot be reached."""
    with get_celery().connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=timeout_s)
        conn.default_channel.client.ping()
