"""The `finetune` queue: one task per fine-tune run. It downloads the selected datasets from
the store, merges them, runs lerobot's trainer as a subprocess, writes the logged steps into
the run's metrics while it trains, uploads every checkpoint to
finetunes/{tenant}/{run}/checkpoints/{step}/ as it appears, records machine (and GPU) time, and
resumes from the last uploaded checkpoint when a lost worker's run is taken up again."""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.core.errors import DreamError, InvalidInput, ObjectNotFound, TransientError
from services.dataset.assemble import COMPLETION_MANIFEST
from services.store import repo
from services.store.models import FinetuneRun, utcnow
from services.store.objects import ObjectStore
from services.store.repo import claim_finetune_run
from services.training import (
    Checkpoint,
    StepMetrics,
    TrainSpec,
    check_compatible,
    dataset_info,
    find_checkpoints,
    merge_datasets,
    resolve_device,
    run_trainer,
    trainer_command,
)
from services.training.trainer import check_weights_available
from services.workers.celery_app import TIME_LIMITS, get_celery
from services.workers.orchestrator import worker_identity
from services.workers.registry import scratch_dir
from services.workers.runner import Runtime

log = logging.getLogger(__name__)
FINETUNE_TASK = "dream.finetune"
# Metrics and lease reach the database at most this often while the trainer runs.
SYNC_INTERVAL_S = 1.0


def dataset_prefix(tenant_id: str, job_id: str) -> str:
    return f"datasets/{tenant_id}/{job_id}/"


def checkpoint_prefix(tenant_id: str, run_id: str, step: int) -> str:
    return f"finetunes/{tenant_id}/{run_id}/checkpoints/{step}/"


def train_spec(request: dict[str, Any]) -> TrainSpec:
    """The TrainSpec of a run request (the API validated it; this raises InvalidInput)."""
    fields = ("policy", "steps", "batch_size", "seed", "device", "save_freq", "policy_options")
    return TrainSpec(**{k: request[k] for k in fields if k in request})


@dataclass(frozen=True)
class SelectedDataset:
    """A published dataset a run trains on: its job, episode count and meta/info.json."""

    job_id: str
    episodes: int
    info: dict[str, Any]


def select_datasets(
    session: Session,
    store: ObjectStore,
    *,
    tenant_id: str,
    selector: dict[str, Any],
    since: datetime | None,
) -> list[SelectedDataset]:
    """The published datasets a selector matches ({"jobs": [...]}, {"labels": [...]} or
    {"since_last_run": true}, labels allowed beside it; `since` is the previous run's time),
    checked to be trainable together. Raises InvalidInput: no match, or they differ (which
    way, and between which two)."""
    job_ids = selector.get("jobs")
    labels = selector.get("labels") or None
    after = since if selector.get("since_last_run") else None
    jobs = repo.succeeded_jobs(
        session, tenant_id=tenant_id, job_ids=job_ids, labels=labels, finished_after=after
    )
    found = []
    for job in jobs:
        prefix = dataset_prefix(tenant_id, job.id)
        try:
            manifest = json.loads(store.get_bytes(prefix + COMPLETION_MANIFEST))
            info = json.loads(store.get_bytes(prefix + "meta/info.json"))
        except ObjectNotFound:
            continue
        found.append(SelectedDataset(job.id, int(manifest.get("episodes", 0)), info))
    if job_ids is not None:
        missing = [j for j in job_ids if j not in {d.job_id for d in found}]
        if missing:
            raise InvalidInput(
                f"no published dataset for job(s) {', '.join(missing)}",
                errors=[{"path": "selector.jobs", "message": f"not published: {missing}"}],
            )
    if not found:
        raise InvalidInput(
            f"the selector {json.dumps(selector, sort_keys=True)} matches no published dataset",
            errors=[{"path": "selector", "message": "matches no published dataset"}],
        )
    check_compatible([dataset_info(d.info, f"of job {d.job_id}") for d in found])
    return found


def enqueue_finetune(run_id: str) -> None:
    """Sends the run to the finetune queue. Raises kombu/redis errors when the broker is down."""
    from services.core.dag import Queue

    soft, hard = TIME_LIMITS[Queue.FINETUNE]
    get_celery().send_task(
        FINETUNE_TASK,
        args=[run_id],
        queue=Queue.FINETUNE.value,
        soft_time_limit=soft,
        time_limit=hard,
        retry=True,
        retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5},
    )


class _RunSync:
    """The worker's side of a running run: buffered metrics, the lease, cancel requests and
    checkpoint uploads, written to the database every SYNC_INTERVAL_S (from `tick`)."""

    def __init__(self, rt: Runtime, run_id: str, tenant_id: str, worker_id: str, attempt: int):
        self.rt, self.run_id, self.tenant_id = rt, run_id, tenant_id
        self.worker_id, self.attempt = worker_id, attempt
        self.pending: list[dict[str, Any]] = []
        self.uploaded: set[int] = set()
        self.stop_reason: str | None = None
        self._last_sync = 0.0

    def metrics(self, m: StepMetrics) -> None:
        self.pending.append({**m.as_dict(), "attempt": self.attempt, "at": utcnow().isoformat()})

    def _write(self, run: FinetuneRun) -> None:
        if self.pending:
            batch, self.pending = self.pending, []
            run.metrics = [*(run.metrics or []), *batch]
        run.lease_expires_at = utcnow() + timedelta(seconds=self.rt.settings.lease_s)

    def sync(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_sync < SYNC_INTERVAL_S:
            return
        self._last_sync = now
        with self.rt.session() as s:
            run = s.get(FinetuneRun, self.run_id, with_for_update=True)
            if run is None or run.worker_id != self.worker_id or run.status != "running":
                self.stop_reason = "lost"  # another worker took the run over, or it ended
                return
            if run.cancel_requested:
                self.stop_reason = "cancelled"
            self._write(run)

    def upload(self, checkpoints: list[Checkpoint]) -> None:
        for ckpt in checkpoints:
            if ckpt.step in self.uploaded:
                continue
            prefix = checkpoint_prefix(self.tenant_id, self.run_id, ckpt.step)
            files = []
            for path in sorted(p for p in ckpt.path.rglob("*") if p.is_file()):
                rel = path.relative_to(ckpt.path).as_posix()
                info = self.rt.store.put_file(prefix + rel, path)
                files.append({"path": rel, "size": info.size, "sha256": info.sha256})
                self.sync()  # an upload may take longer than a lease
            with self.rt.session() as s:
                run = s.get(FinetuneRun, self.run_id, with_for_update=True)
                if run is None or run.worker_id != self.worker_id:
                    self.stop_reason = "lost"
                    return
                entry = {"step": ckpt.step, "prefix": prefix, "files": files}
                kept = [c for c in (run.checkpoints or []) if c["step"] != ckpt.step]
                run.checkpoints = sorted([*kept, entry], key=lambda c: c["step"])
                self._write(run)
            self.uploaded.add(ckpt.step)
            log.info("run %s: checkpoint %d uploaded", self.run_id, ckpt.step)

    def tick(self, output_dir: Path) -> None:
        self.upload(find_checkpoints(output_dir))
        self.sync()


def _download_resume_point(
    store: ObjectStore, checkpoints: list[dict[str, Any]], output_dir: Path
) -> Path | None:
    """The last uploaded checkpoint, downloaded into output_dir/checkpoints/{step:06d}/ (where
    lerobot looks for it on resume); None when none was uploaded."""
    if not checkpoints:
        return None
    last = max(checkpoints, key=lambda c: c["step"])
    target = output_dir / "checkpoints" / f"{int(last['step']):06d}"
    store.download_prefix(last["prefix"], target)
    return target


def _finish(rt: Runtime, run_id: str, worker_id: str, **values: Any) -> None:
    with rt.session() as s:
        run = s.get(FinetuneRun, run_id, with_for_update=True)
        if run is None or run.worker_id != worker_id:
            return
        costs = values.pop("cost", None)
        if costs is not None:
            run.costs = [*(run.costs or []), costs]
            run.machine_s = (run.machine_s or 0.0) + costs["seconds"]
            if costs["device"] == "cuda":
                run.gpu_s = (run.gpu_s or 0.0) + costs["seconds"]
        for name, value in values.items():
            setattr(run, name, value)
        if values.get("status") in ("succeeded", "failed", "cancelled"):
            run.finished_at, run.lease_expires_at = utcnow(), None


def execute_finetune(rt: Runtime, run_id: str, *, worker_id: str | None = None) -> str:
    """Run (or resume) one fine-tune run to its end here; returns its outcome: succeeded,
    failed, cancelled, requeued (a dependency failed), lost or skipped (not claimable)."""
    worker_id = worker_id or worker_identity()
    with rt.session() as s:
        run = claim_finetune_run(
            s, run_id=run_id, worker_id=worker_id, lease_s=rt.settings.lease_s, now=utcnow()
        )
        if run is None:
            return "skipped"
        tenant_id, request = run.tenant_id, dict(run.request)
        job_ids, attempt = list(run.dataset_job_ids), run.attempts
        uploaded = list(run.checkpoints or [])
        if run.cancel_requested:
            run.status, run.finished_at, run.lease_expires_at = "cancelled", utcnow(), None
            return "cancelled"
    sync = _RunSync(rt, run_id, tenant_id, worker_id, attempt)
    wall0, device = time.perf_counter(), "cpu"
    outcome, values = "failed", {}
    try:
        spec = train_spec(request)
        check_weights_available(spec)
        device = resolve_device(spec.device)
        with scratch_dir("dream-finetune-") as tmp:
            work = Path(tmp)
            roots = []
            for i, job_id in enumerate(job_ids):
                root = work / "datasets" / f"{i:04d}"
                rt.store.download_prefix(dataset_prefix(tenant_id, job_id), root)
                roots.append(root)
            merged = merge_datasets(roots, f"dream/finetune-{run_id}", work / "merged")
            output_dir = work / "out"
            resume_from = _download_resume_point(rt.store, uploaded, output_dir)
            sync.uploaded = {int(c["step"]) for c in uploaded}
            with rt.session() as s:
                run = s.get(FinetuneRun, run_id, with_for_update=True)
                run.device = device
                if resume_from is not None:  # steps logged after that checkpoint run again
                    step = int(resume_from.name)
                    run.metrics = [m for m in (run.metrics or []) if m["step"] <= step]
            command = trainer_command(
                spec,
                dataset_root=work / "merged",
                repo_id=merged.name,
                output_dir=output_dir,
                device=device,
                resume_from=resume_from,
            )
            result = run_trainer(
                command,
                on_metrics=sync.metrics,
                should_stop=lambda: sync.stop_reason is not None,
                on_tick=lambda: sync.tick(output_dir),
                cwd=work,
            )
            if sync.stop_reason == "lost":
                return "lost"
            if result.cancelled:
                outcome = "cancelled"
            elif result.returncode != 0:
                tail = result.tail[-4000:]
                values["error"] = f"trainer exited with {result.returncode}:\n{tail}"
            else:
                sync.upload(find_checkpoints(output_dir, finished=True))
                outcome = "succeeded"
            sync.sync(force=True)
    except TransientError as exc:  # the sweep sends it again; its checkpoints are kept
        log.warning("run %s: dependency failed, requeued: %s", run_id, exc)
        outcome, values = "queued", {"error": str(exc), "worker_id": None}
    except DreamError as exc:
        values["error"] = str(exc)
    except Exception as exc:  # a bug or a broken dataset: the run says what happened
        log.exception("run %s failed", run_id)
        values["error"] = f"{type(exc).__name__}: {exc}"
    cost = {
        "attempt": attempt,
        "kind": "machine",
        "category": "finetune",
        "seconds": round(time.perf_counter() - wall0, 3),
        "device": device,
        "worker_kind": rt.worker_kind,
    }
    _finish(rt, run_id, worker_id, status=outcome, cost=cost, **values)
    if outcome == "succeeded":
        _evaluate_after(rt, run_id)
    return "requeued" if outcome == "queued" else outcome


def _evaluate_after(rt: Runtime, run_id: str) -> None:
    """A scheduled run's (or a run asking `evaluate`) evaluation; it never fails the run."""
    from services.workers.evaluation import start_automatic_evaluation  # it imports this module

    try:
        start_automatic_evaluation(rt, run_id)
    except Exception:
        log.exception("run %s: the automatic evaluation could not start", run_id)


def requeue_stalled_runs(rt: Runtime, *, stale_queued_s: float) -> list[str]:
    """Sends again the runs whose worker was lost (expired lease) or whose message was lost
    (queued for longer than stale_queued_s); returns their ids."""
    now = utcnow()
    with rt.session() as s:
        ids = repo.stalled_finetune_runs(
            s,
            now=now,
            queued_before=now - timedelta(seconds=stale_queued_s),
            running_before=now - timedelta(seconds=rt.settings.lease_s),
        )
        for run in s.query(FinetuneRun).filter(FinetuneRun.id.in_(ids)):
            run.updated_at = now  # not re-sent again until stale once more
    for run_id in ids:
        try:
            enqueue_finetune(run_id)
        except Exception as exc:
            log.warning("re-send of run %s failed: %s", run_id, exc)
    return ids


app = get_celery()


@app.task(name=FINETUNE_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def run_finetune(run_id: str) -> str:
    from services.workers.tasks import worker_runtime

    outcome = execute_finetune(worker_runtime(), str(run_id))
    log.info("finetune run %s: %s", run_id, outcome)
    return outcome


def main(argv: list[str] | None = None) -> int:
    """`python -m services.workers.finetune RUN_ID`: run one fine-tune in this process (the
    task's code path without Celery; what the tests kill and restart)."""
    from services.settings import get_settings
    from services.workers.runner import build_runtime

    args = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO)
    outcome = execute_finetune(build_runtime(get_settings()), args[0])
    print(outcome, flush=True)
    return 0 if outcome in ("succeeded", "cancelled", "skipped") else 1


if __name__ == "__main__":
    raise SystemExit(main())
