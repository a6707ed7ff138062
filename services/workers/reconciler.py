"""The reconciler inside every worker: a thread that periodically re-sends shards whose message
may be lost (tasks.reconcile_once), started and stopped on Celery's worker signals. Every worker
runs one; only one pass at a time (the Postgres advisory-lock leader) re-sends anything."""

from __future__ import annotations

import logging
import threading

from celery import signals

from services.settings import get_settings
from services.workers.tasks import reconcile_once
from services.workers.webhooks import start_delivery_loop, stop_delivery_loop

log = logging.getLogger(__name__)


class _ReconcilerThread(threading.Thread):
    """Inside every worker: periodically re-sends shards whose message may be lost."""

    def __init__(self, interval_s: float) -> None:
        super().__init__(daemon=True, name="dream-reconciler")
        self.interval_s = interval_s
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.interval_s):
            try:
                reconcile_once()
            except Exception as exc:  # keep the thread alive; the next tick retries
                log.warning("reconcile failed: %s", exc)

    def stop(self) -> None:
        self._stop_event.set()


_reconciler: _ReconcilerThread | None = None


def _start_reconciler_here() -> None:
    global _reconciler
    interval = get_settings().reconcile_interval_s
    if interval > 0 and _reconciler is None:
        _reconciler = _ReconcilerThread(interval)
        _reconciler.start()


# The reconciler thread runs where no fork() follows: in each prefork pool child, or in the
# worker itself for solo/thread pools. A thread in the prefork parent could hold a lock (the
# DB pool's, a socket's) at the moment a replacement child is forked, and that child then hung
# on its first query (seen when a poison shard made the pool re-fork children).
@signals.worker_process_init.connect
def _start_reconciler_in_pool_child(**_kwargs) -> None:
    global _reconciler
    _reconciler = None  # a thread object inherited through fork is not running here
    _start_reconciler_here()
    start_delivery_loop(after_fork=True)


@signals.worker_ready.connect
def _start_reconciler_without_prefork(sender=None, **_kwargs) -> None:
    pool = getattr(sender, "pool", None)
    if pool is not None and type(pool).__module__.endswith("prefork"):
        return
    _start_reconciler_here()
    start_delivery_loop()


@signals.worker_shutdown.connect
def _stop_reconciler(**_kwargs) -> None:
    if _reconciler is not None:
        _reconciler.stop()
    stop_delivery_loop()
