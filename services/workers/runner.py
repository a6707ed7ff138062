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

from sqlalchemy import event
from sqlalchemy.exc import (
    DataError,
    DBAPIError,
    IntegrityError,
    InterfaceError,
    OperationalError,
    ProgrammingError,
    SQLAlchemyError,
)
from tenacity import Retrying, retry_if_exception, stop_after_delay, wait_exponential

from services.core.costs import machine_costs
from services.core.errors import (
    DreamError,
    StageError,
    StageUnavailable,
    StoreUnavailable,
    TransientError,
)
from services.core.manifest import WorkspaceManifest
from services.settings import Settings
from services.store.db import get_engine, session_scope
from services.store.models import Job, StageRun, utcnow
from services.store.objects import ObjectStore, object_store_from_settings
from services.workers import orchestrator
from services.workers.attempt_outputs import (
    AttemptStore,
    attempts_prefix,
    promote,
    shard_prefix,
    staging_prefix,
)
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
    _bound_idle_transactions(settings)
    return Runtime(
        settings,
        object_store_from_settings(settings),
        load_stages(settings.extra_stage_modules),
        worker_kind,
    )


# The floor of the idle-in-transaction bound below: a promotion copies objects while it holds
# the shard's row lock, idle between statements.
MIN_IDLE_IN_TRANSACTION_S = 30.0


_bounded_urls: set[str] = set()


def _bound_idle_transactions(settings: Settings) -> None:
    """A worker stopped inside a transaction (SIGSTOP, a frozen VM, a partition) would hold
    its row locks and the reconciler's advisory lock for as long as it is stopped: the
    reconciler skips locked rows and no other worker could take its shards over. Postgres
    ends a session idle in a transaction for max(lease_s, 30 s), which frees them."""
    url = settings.database_url
    if not url.startswith("postgresql") or url in _bounded_urls:
        return
    timeout_ms = int(max(settings.lease_s, MIN_IDLE_IN_TRANSACTION_S) * 1000)

    def set_timeout(dbapi_conn, _record) -> None:
        with dbapi_conn.cursor() as cur:
            cur.execute(f"SET idle_in_transaction_session_timeout = {timeout_ms}")
        dbapi_conn.commit()

    event.listen(get_engine(url), "connect", set_timeout)
    _bounded_urls.add(url)


@dataclass
class ShardResult:
    # succeeded | failed | retry | skipped | stopped (the attempt lost the shard while running:
    # cancelled, taken over) | refused (its completion lost to a newer attempt or a cancel)
    outcome: str
    ready: list[ShardRef] = field(default_factory=list)
    retry_in_s: float = 0.0
    message: str = ""


# A running shard's reported progress reaches the database at most this often.
PROGRESS_INTERVAL_S = 1.0


class ShardStopped(BaseException):
    """Raised inside the stage, from its progress callback, once its attempt lost the shard
    (job cancelled, lease lost, shard taken over). A BaseException, so that a stage's broad
    `except Exception` cannot swallow it and keep working for nobody."""


class _LeaseKeeper(threading.Thread):
    """Renews the shard's lease every lease/3 seconds while the stage runs (and while its
    result is recorded), and writes the latest progress the stage reported (`report`, called
    from the stage's thread) at most every PROGRESS_INTERVAL_S, so the dashboard sees a long
    shard move. A renewal or progress write that finds the attempt no longer holding the shard,
    or renewals failing for a whole lease, marks the attempt lost (`lost`): the stage's next
    progress report raises ShardStopped."""

    def __init__(self, rt: Runtime, stage_run_id: int, worker_id: str, attempt: int) -> None:
        super().__init__(daemon=True, name=f"lease-{stage_run_id}")
        self._rt, self._id, self._worker, self._attempt = rt, stage_run_id, worker_id, attempt
        self._stop_event = threading.Event()
        self._lock = threading.Lock()
        self._latest: tuple[float, str, datetime] | None = None
        self.lost: str | None = None  # why this attempt no longer holds the shard

    def report(self, fraction: float, message: str) -> None:
        if self.lost is not None:
            raise ShardStopped(self.lost)
        with self._lock:  # only the latest report is kept; older unwritten ones are dropped
            self._latest = (float(fraction), str(message), utcnow())

    def _take_latest(self) -> tuple[float, str, datetime] | None:
        with self._lock:
            latest, self._latest = self._latest, None
            return latest

    def run(self) -> None:
        lease_s = self._rt.settings.lease_s
        renew_every = lease_s / 3
        renewed_at = time.monotonic()  # the claim set the lease
        next_renewal = renewed_at + renew_every
        while not self._stop_event.wait(min(PROGRESS_INTERVAL_S, renew_every)):
            latest = self._take_latest()
            renew = time.monotonic() >= next_renewal
            if latest is None and not renew:
                continue
            try:
                with self._rt.session() as s:
                    held = True
                    if renew:
                        held = orchestrator.renew_lease(
                            s,
                            stage_run_id=self._id,
                            worker_id=self._worker,
                            lease_s=lease_s,
                            attempt=self._attempt,
                        )
                    if latest is not None and held:
                        fraction, message, reported_at = latest
                        held = orchestrator.record_progress(
                            s,
                            stage_run_id=self._id,
                            worker_id=self._worker,
                            fraction=fraction,
                            message=message,
                            reported_at=reported_at,
                            attempt=self._attempt,
                        )
                    if not held:
                        self.lost = (
                            orchestrator.attempt_refusal(
                                s,
                                stage_run_id=self._id,
                                worker_id=self._worker,
                                attempt=self._attempt,
                            )
                            or "it no longer holds the shard"
                        )
                if self.lost is not None:
                    log.warning("shard %s attempt %d stops: %s", self._id, self._attempt, self.lost)
                    return
                if renew:
                    renewed_at = time.monotonic()
                    next_renewal = renewed_at + renew_every
            except SQLAlchemyError as exc:  # the next tick tries again; the lease has slack
                log.warning("lease renewal / progress of shard %s failed: %s", self._id, exc)
                if time.monotonic() - renewed_at >= lease_s:
                    self.lost = f"its lease could not be renewed for {lease_s:g} s ({exc})"
                    log.warning("shard %s attempt %d stops: %s", self._id, self._attempt, self.lost)
                    return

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
        keeper.report(fraction, message)  # raises ShardStopped once the attempt lost the shard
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
        context = claim.context or _claim_context(s, stage_run_id)
    stage_shards = {n["stage"]: int(n["shards"]) for n in context["dag"]}
    ctx_args = {
        "job_id": context["job_id"],
        "tenant_id": context["tenant_id"],
        "stage": context["stage"],
        "shard": context["shard"],
        "shards": stage_shards[context["stage"]],
        "attempt": claim.attempt,
        "upload_key": context["upload_key"],
    }
    manifest_data = context["manifest"]

    own = shard_prefix(ctx_args["job_id"], ctx_args["stage"], ctx_args["shard"])
    staging = staging_prefix(
        ctx_args["job_id"], ctx_args["stage"], ctx_args["shard"], claim.attempt
    )
    keeper = _LeaseKeeper(rt, stage_run_id, worker_id, claim.attempt)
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
                store=AttemptStore(rt.store, own, staging),
                workdir=Path(tmp),
                progress=_progress_sink(keeper, progress),
                settings=rt.settings,
                stage_shards=stage_shards,
            )
            outcome = impl.run(ctx)
    except BaseException as exc:  # recorded below; KeyboardInterrupt/SystemExit re-raised
        error = exc
    wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    costs = machine_costs(wall_s, cpu_s, rt.worker_kind)
    shard = _Attempt(
        rt,
        stage_run_id,
        worker_id,
        claim.attempt,
        own,
        staging,
        attempts_prefix(ctx_args["job_id"], ctx_args["stage"], ctx_args["shard"]),
    )
    try:
        if isinstance(error, ShardStopped):
            return shard.stopped(str(error), costs)
        if error is not None and not isinstance(error, Exception):
            raise error
        # The keeper goes on renewing while the result is recorded: a database outage at this
        # point is retried for up to a lease, never thrown away with the finished work. Whether
        # this attempt still holds the shard is for the fence (lock_attempt) to say, not for
        # the keeper, which may only have failed to reach the database meanwhile.
        for retry in Retrying(
            retry=retry_if_exception(_recording_may_succeed_later),
            stop=stop_after_delay(settings.lease_s),
            wait=wait_exponential(0.1, max=2),
            before_sleep=lambda state: log.warning(
                "shard %s: recording failed, retrying: %s", stage_run_id, state.outcome.exception()
            ),
            reraise=True,
        ):
            with retry:
                return shard.record(outcome, error, costs, wall_s, cpu_s)
        raise AssertionError("unreachable")
    finally:
        keeper.stop()
        keeper.join(timeout=10)
        shard.discard_staging()


def _claim_context(session, stage_run_id: int) -> dict:
    """What running a claimed shard needs from its row and job (Claim.context's keys)."""
    row = session.get(StageRun, stage_run_id)
    job = session.get(Job, row.job_id)
    return {
        "job_id": job.id,
        "tenant_id": job.tenant_id,
        "stage": row.stage,
        "shard": row.shard,
        "dag": job.dag,
        "manifest": job.manifest,
        "upload_key": job.upload_key,
    }


def _recording_may_succeed_later(exc: BaseException) -> bool:
    """A dropped connection, a deadlock, a database or object store that is down: yes. A
    DataError (a value the database refuses) or a bug: no."""
    if isinstance(exc, DataError | IntegrityError | ProgrammingError):
        return False
    if isinstance(exc, OperationalError | InterfaceError | StoreUnavailable):
        return True
    return isinstance(exc, DBAPIError) and exc.connection_invalidated


@dataclass
class _Attempt:
    """One attempt of a shard after its stage returned: records its outcome (fenced: only the
    attempt holding the shard completes it, promoting its staged outputs under the row lock)."""

    rt: Runtime
    stage_run_id: int
    worker_id: str
    attempt: int
    own: str
    staging: str
    every_staging: str  # all attempts' staging of the shard
    promoted: bool = False  # this attempt's completion (and promotion) is committed
    staged: list[str] | None = None  # the keys this attempt staged, as promoted

    def stopped(self, reason: str, costs) -> ShardResult:
        log.warning("shard %s attempt %d stopped: %s", self.stage_run_id, self.attempt, reason)
        try:
            with self.rt.session() as s:
                orchestrator.record_stopped_attempt(
                    s, stage_run_id=self.stage_run_id, attempt=self.attempt, costs=costs
                )
        except SQLAlchemyError as exc:  # the costs of a lost attempt are not worth a retry
            log.warning("costs of stopped shard %s not recorded: %s", self.stage_run_id, exc)
        return ShardResult("stopped", message=reason)

    def discard_staging(self) -> None:
        """The staged outputs are not needed any more (promoted, failed or refused); once this
        attempt's are promoted, neither are those of the attempts lost before it (killed
        workers leave theirs behind)."""
        try:
            if self.promoted and self.attempt == 1 and self.staged is not None:
                # Attempt 1 won, so no other attempt ever staged anything: what is left is
                # exactly the keys it promoted (one object: one DELETE, no listing).
                if len(self.staged) == 1:
                    self.rt.store.delete(self.staged[0])
                elif self.staged:
                    self.rt.store.delete_prefix(self.staging)
                return
            self.rt.store.delete_prefix(self.every_staging if self.promoted else self.staging)
        except Exception as exc:  # leftovers only cost space
            log.warning("staged outputs %s not deleted: %s", self.staging, exc)

    def record(self, outcome, error, costs, wall_s: float, cpu_s: float) -> ShardResult:
        if error is None:
            try:
                result = self._complete(outcome, costs, wall_s, cpu_s)
            except DataError as exc:  # the database refuses a value: permanent, with its reason
                error = StageError(f"its result cannot be recorded: {_db_reason(exc)}")
            else:
                self.promoted = result.outcome == "succeeded"
                return result
        return _record_failure(
            self.rt, self.stage_run_id, self.attempt, error, costs, wall_s, cpu_s
        )

    def _complete(self, outcome, costs, wall_s: float, cpu_s: float) -> ShardResult:
        settings = self.rt.settings
        with self.rt.session() as s:
            # `held` stays referenced until the completion: complete_shard reuses the row.
            held, refusal = orchestrator.lock_attempt(
                s, stage_run_id=self.stage_run_id, worker_id=self.worker_id, attempt=self.attempt
            )
            if refusal is not None:
                orchestrator.record_stopped_attempt(
                    s, stage_run_id=self.stage_run_id, attempt=self.attempt, costs=costs
                )
                log.warning(
                    "shard %s attempt %d: completion refused: %s",
                    self.stage_run_id,
                    self.attempt,
                    refusal,
                )
                return ShardResult("refused", message=refusal)
            self.staged = self.rt.store.list(self.staging)
            promote(
                self.rt.store,
                self.staging,
                self.own,
                staged=self.staged,
                first_attempt=self.attempt == 1,
            )
            ready = orchestrator.complete_shard(
                s,
                stage_run_id=self.stage_run_id,
                worker_id=self.worker_id,
                attempt=self.attempt,
                artifacts=outcome.artifacts,
                metrics=outcome.metrics,
                costs=costs + outcome.costs,
                wall_s=wall_s,
                cpu_s=cpu_s,
                available=self.rt.available,
                max_inflight=settings.max_inflight_shards,
            )
            del held
            return ShardResult("succeeded", ready)


def _db_reason(exc: DBAPIError) -> str:
    return f"{type(exc).__name__}: {str(exc.orig).strip().splitlines()[0] if exc.orig else exc}"


def _record_failure(
    rt: Runtime,
    stage_run_id: int,
    attempt: int,
    error,
    costs,
    wall_s: float,
    cpu_s: float,
) -> ShardResult:
    settings = rt.settings
    with rt.session() as s:
        if isinstance(error, TransientError) or (
            isinstance(error, SQLAlchemyError) and _recording_may_succeed_later(error)
        ):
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
        elif isinstance(error, DBAPIError):
            reason = _db_reason(error)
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
