"""Runs one stage shard wherever it is called from (Celery task, embedded executor, test):
claim, run the stage adapter under a renewed lease, measure wall/CPU time, record the result."""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from functools import cached_property
from pathlib import Path

from sqlalchemy.exc import OperationalError, SQLAlchemyError
from tenacity import Retrying, retry_if_exception_type, stop_after_attempt, wait_exponential

from services.core.costs import machine_costs
from services.core.errors import DreamError, StageUnavailable, TransientError
from services.core.manifest import WorkspaceManifest
from services.settings import Settings
from services.store.db import session_scope
from services.store.models import Job, StageRun, utcnow
from services.store.objects import ObjectStore, object_store_from_settings
from services.workers import orchestrator
from services.workers.orchestrator import ShardRef
from services.workers.registry import ShardContext, StageRegistry, load_stages, scratch_dir

log = logging.getLogger(__name__)


@dataclass
class Runtime:
    """Settings + store + stage registry: everything a shard needs besides its row."""

    settings: Settings
    store: ObjectStore
    stages: StageRegistry
    worker_kind: str = "cpu"

    @cached_property
    def available(self) -> frozenset[str]:
        return self.stages.names()

    def session(self):
        return session_scope(self.settings.database_url)


def build_runtime(settings: Settings, *, worker_kind: str = "cpu") -> Runtime:
    return Runtime(
        settings,
        object_store_from_settings(settings),
        load_stages(settings.extra_stage_modules),
        worker_kind,
    )


@dataclass
class ShardResult:
    outcome: str  # succeeded | failed | retry | skipped
    ready: list[ShardRef] = field(default_factory=list)
    retry_in_s: float = 0.0
    message: str = ""


# A running shard's reported progress reaches the database at most this often.
PROGRESS_INTERVAL_S = 1.0


class _LeaseKeeper(threading.Thread):
    """Renews the shard's lease every lease/3 seconds while the stage runs, and writes the
    latest progress the stage reported (`report`, called from the stage's thread) at most every
    PROGRESS_INTERVAL_S, so the dashboard sees a long shard move."""

    def __init__(self, rt: Runtime, stage_run_id: int, worker_id: str) -> None:
        super().__init__(daemon=True, name=f"lease-{stage_run_id}")
        self._rt, self._id, self._worker = rt, stage_run_id, worker_id
        self._stop_event = threading.Event()
        self._lock = threading.Lock()
        self._latest: tuple[float, str, datetime] | None = None

    def report(self, fraction: float, message: str) -> None:
        with self._lock:  # only the latest report is kept; older unwritten ones are dropped
            self._latest = (float(fraction), str(message), utcnow())

    def _take_latest(self) -> tuple[float, str, datetime] | None:
        with self._lock:
            latest, self._latest = self._latest, None
            return latest

    def run(self) -> None:
        lease_s = self._rt.settings.lease_s
        renew_every = lease_s / 3
        next_renewal = time.monotonic() + renew_every
        while not self._stop_event.wait(min(PROGRESS_INTERVAL_S, renew_every)):
            latest = self._take_latest()
            renew = time.monotonic() >= next_renewal
            if latest is None and not renew:
                continue
            try:
                with self._rt.session() as s:
                    if renew:
                        orchestrator.renew_lease(
                            s, stage_run_id=self._id, worker_id=self._worker, lease_s=lease_s
                        )
                    if latest is not None:
                        fraction, message, reported_at = latest
                        orchestrator.record_progress(
                            s,
                            stage_run_id=self._id,
                            worker_id=self._worker,
                            fraction=fraction,
                            message=message,
                            reported_at=reported_at,
                        )
                if renew:
                    next_renewal = time.monotonic() + renew_every
            except SQLAlchemyError as exc:  # the next tick tries again; the lease has slack
                log.warning("lease renewal / progress of shard %s failed: %s", self._id, exc)

    def stop(self) -> None:
        self._stop_event.set()


def retry_backoff_s(retry_number: int) -> float:
    return min(2.0**retry_number, 60.0)


def _progress_sink(
    keeper: _LeaseKeeper, extra: Callable[[float, str], None] | None
) -> Callable[[float, str], None]:
    """ctx.progress: recorded for the dashboard by the lease keeper, and passed on to the
    caller's callback (the embedded executor's progress bars) when there is one."""

    def report(fraction: float, message: str) -> None:
        keeper.report(fraction, message)
        if extra is not None:
            extra(fraction, message)

    return report


def execute_shard(
    rt: Runtime,
    stage_run_id: int,
    *,
    worker_id: str | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> ShardResult:
    worker_id = worker_id or orchestrator.worker_identity()
    settings = rt.settings
    with rt.session() as s:
        claim = orchestrator.claim_shard(
            s,
            stage_run_id=stage_run_id,
            worker_id=worker_id,
            lease_s=settings.lease_s,
            max_deliveries=settings.max_deliveries,
        )
        if claim.outcome == "failed":
            row = s.get(StageRun, stage_run_id)
            ready = orchestrator.advance_job(
                s,
                job_id=row.job_id,
                available=rt.available,
                max_inflight=rt.settings.max_inflight_shards,
            )
            return ShardResult("failed", ready, message=claim.reason)
        if claim.outcome == "skip":
            return ShardResult("skipped", message=claim.reason)
        row = s.get(StageRun, stage_run_id)
        job = s.get(Job, row.job_id)
        shards = next(int(n["shards"]) for n in job.dag if n["stage"] == row.stage)
        ctx_args = {
            "job_id": job.id,
            "tenant_id": job.tenant_id,
            "stage": row.stage,
            "shard": row.shard,
            "shards": shards,
            "attempt": claim.attempt,
            "upload_key": job.upload_key,
        }
        manifest_data = job.manifest

    keeper = _LeaseKeeper(rt, stage_run_id, worker_id)
    keeper.start()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    error: BaseException | None = None
    outcome = None
    try:
        impl = rt.stages.get(ctx_args["stage"])
        if impl is None:
            raise StageUnavailable(ctx_args["stage"])
        with scratch_dir(f"dream-{ctx_args['stage']}-") as tmp:
            ctx = ShardContext(
                **ctx_args,
                manifest=WorkspaceManifest.model_validate(manifest_data),
                store=rt.store,
                workdir=Path(tmp),
                progress=_progress_sink(keeper, progress),
                settings=rt.settings,
            )
            outcome = impl.run(ctx)
    except BaseException as exc:  # recorded below; KeyboardInterrupt/SystemExit re-raised
        error = exc
    finally:
        keeper.stop()
        keeper.join(timeout=10)  # a progress write in flight lands before the result does
    wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    costs = machine_costs(wall_s, cpu_s, rt.worker_kind)

    if error is not None and not isinstance(error, Exception):
        raise error
    for attempt in Retrying(
        retry=retry_if_exception_type(OperationalError),
        stop=stop_after_attempt(4),
        wait=wait_exponential(0.1, max=2),
        reraise=True,
    ):
        with attempt:  # a deadlock or a dropped connection while recording: record again
            return _record(
                rt, stage_run_id, worker_id, claim.attempt, outcome, error, costs, wall_s, cpu_s
            )
    raise AssertionError("unreachable")


def _record(
    rt: Runtime,
    stage_run_id: int,
    worker_id: str,
    attempt: int,
    outcome,
    error,
    costs,
    wall_s: float,
    cpu_s: float,
) -> ShardResult:
    settings = rt.settings
    with rt.session() as s:
        if error is None:
            ready = orchestrator.complete_shard(
                s,
                stage_run_id=stage_run_id,
                worker_id=worker_id,
                attempt=attempt,
                artifacts=outcome.artifacts,
                metrics=outcome.metrics,
                costs=costs + outcome.costs,
                wall_s=wall_s,
                cpu_s=cpu_s,
                available=rt.available,
                max_inflight=settings.max_inflight_shards,
            )
            return ShardResult("succeeded", ready)
        if isinstance(error, TransientError | SQLAlchemyError):
            reason = f"{type(error).__name__}: {error}"
            will_retry, n, ready = orchestrator.release_for_retry(
                s,
                stage_run_id=stage_run_id,
                attempt=attempt,
                reason=reason,
                costs=costs,
                max_transient_retries=settings.max_transient_retries,
                available=rt.available,
            )
            if will_retry:
                log.warning("shard %s: transient error, retry %d: %s", stage_run_id, n, reason)
                return ShardResult("retry", ready, retry_backoff_s(n), reason)
            return ShardResult("failed", ready, message=reason)
        if isinstance(error, DreamError):
            reason = str(error)
        else:
            reason = f"{type(error).__name__}: {error}"
            log.error(
                "shard %s crashed:\n%s", stage_run_id, "".join(traceback.format_exception(error))
            )
        ready = orchestrator.fail_shard(
            s,
            stage_run_id=stage_run_id,
            attempt=attempt,
            reason=reason,
            costs=costs,
            wall_s=wall_s,
            cpu_s=cpu_s,
            available=rt.available,
            max_inflight=settings.max_inflight_shards,
        )
        return ShardResult("failed", ready, message=reason)
