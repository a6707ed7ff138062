"""Evaluations of fine-tune checkpoints in a job's twin, on the `render` queue: one task per
shard (K held-out episodes) downloads the checkpoint's pretrained_model/, builds the job's twin
(its scene and rubric from taskspec, its decomposed splats or the mesh fallback, the published
dataset's features), runs the closed-loop evaluator and uploads the episodes' videos; the last
shard to finish aggregates the report (finetunes/{tenant}/{run}/evaluations/{eval}/)."""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from services.core.errors import DreamError, InvalidInput, TransientError
from services.core.manifest import WorkspaceManifest
from services.store import repo
from services.store.models import (
    FinetuneEvaluation,
    FinetuneEvaluationShard,
    FinetuneRun,
    Job,
    utcnow,
)
from services.training.trainer import resolve_device
from services.workers.celery_app import TIME_LIMITS, get_celery
from services.workers.orchestrator import worker_identity
from services.workers.registry import ShardContext, scratch_dir
from services.workers.runner import Runtime

log = logging.getLogger(__name__)
EVALUATE_SHARD_TASK = "dream.evaluate_shard"
# What a run made by a schedule is evaluated with when its template names no `evaluate`.
DEFAULT_AUTOMATIC_EVALUATION = {"episodes": 10, "seed": 0}
DEFAULT_EPISODES_PER_SHARD = 5
REPORT_NAME = "report.json"


def evaluation_prefix(tenant_id: str, run_id: str, evaluation_id: str) -> str:
    return f"finetunes/{tenant_id}/{run_id}/evaluations/{evaluation_id}/"


def video_key(evaluation: FinetuneEvaluation, episode: int) -> str:
    prefix = evaluation_prefix(evaluation.tenant_id, evaluation.run_id, evaluation.id)
    return f"{prefix}videos/episode_{episode:03d}.mp4"


def report_key(evaluation: FinetuneEvaluation) -> str:
    return evaluation_prefix(evaluation.tenant_id, evaluation.run_id, evaluation.id) + REPORT_NAME


def _dataset_prefix(tenant_id: str, job_id: str) -> str:
    return f"datasets/{tenant_id}/{job_id}/"  # where publish puts a job's dataset


def start_evaluation(
    session: Session, *, run: FinetuneRun, request: dict[str, Any]
) -> FinetuneEvaluation:
    """The evaluation of one of the run's uploaded checkpoints (request "step", default the
    last) in one job's twin (request "job_id", default the run's first dataset job): its row and
    its shards, queued. Raises InvalidInput: no such checkpoint, or not the tenant's succeeded
    job."""
    episodes = int(request.get("episodes", 0))
    if episodes < 1:
        raise InvalidInput(
            "an evaluation needs episodes >= 1",
            errors=[{"path": "episodes", "message": "must be >= 1"}],
        )
    checkpoints = {int(c["step"]): c for c in (run.checkpoints or [])}
    if not checkpoints:
        raise InvalidInput(
            f"fine-tune run {run.id} has no uploaded checkpoint yet",
            errors=[{"path": "step", "message": "no checkpoint"}],
        )
    step = request.get("step")
    step = max(checkpoints) if step is None else int(step)
    if step not in checkpoints:
        raise InvalidInput(
            f"run {run.id} has no checkpoint at step {step} (it has {sorted(checkpoints)})",
            errors=[{"path": "step", "message": f"not one of {sorted(checkpoints)}"}],
        )
    job_id = request.get("job_id") or (run.dataset_job_ids or [None])[0]
    job = (
        repo.get_job(session, tenant_id=run.tenant_id, job_id=job_id)
        if job_id is not None
        else None
    )
    if job is None or job.status != "succeeded":
        raise InvalidInput(
            f"job {job_id} is not a succeeded job of this tenant: no twin to evaluate in",
            errors=[{"path": "job_id", "message": "not a succeeded job"}],
        )
    per_shard = int(request.get("episodes_per_shard") or DEFAULT_EPISODES_PER_SHARD)
    return repo.create_finetune_evaluation(
        session,
        tenant_id=run.tenant_id,
        run_id=run.id,
        job_id=job.id,
        checkpoint_step=step,
        request={**request, "step": step, "job_id": job.id, "episodes_per_shard": per_shard},
        episodes=episodes,
        episodes_per_shard=per_shard,
    )


def enqueue_evaluation_shard(evaluation_id: str, shard: int) -> None:
    """Sends one shard to the render queue. Raises kombu/redis errors when the broker is down."""
    from services.core.dag import Queue

    soft, hard = TIME_LIMITS[Queue.RENDER]
    get_celery().send_task(
        EVALUATE_SHARD_TASK,
        args=[evaluation_id, shard],
        queue=Queue.RENDER.value,
        soft_time_limit=soft,
        time_limit=hard,
        retry=True,
        retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5},
    )


def enqueue_evaluation(evaluation_id: str, shards: int) -> None:
    """Sends every shard; a failed send is left to the stalled-shard sweep (beat)."""
    for k in range(shards):
        try:
            enqueue_evaluation_shard(evaluation_id, k)
        except Exception as exc:
            log.warning("enqueue of evaluation %s shard %d failed: %s", evaluation_id, k, exc)


def start_automatic_evaluation(rt: Runtime, run_id: str) -> str | None:
    """After a run succeeded: its evaluation when its request has `evaluate` (episodes 0: none)
    or a schedule made it (DEFAULT_AUTOMATIC_EVALUATION); returns the evaluation's id. A run
    whose evaluation cannot start (e.g. its job was deleted) stays succeeded; this logs why."""
    with rt.session() as s:
        run = s.get(FinetuneRun, run_id)
        if run is None or run.status != "succeeded":
            return None
        wanted = run.request.get("evaluate")
        if wanted is None and run.schedule_id is None:
            return None
        wanted = dict(DEFAULT_AUTOMATIC_EVALUATION if wanted is None else wanted)
        if int(wanted.get("episodes", 0)) < 1:
            return None
        try:
            evaluation = start_evaluation(s, run=run, request=wanted)
        except InvalidInput as exc:
            log.warning("run %s: no automatic evaluation: %s", run_id, exc)
            return None
        evaluation_id, shards = evaluation.id, evaluation.shards
    enqueue_evaluation(evaluation_id, shards)
    log.info("run %s: automatic evaluation %s (%d shards)", run_id, evaluation_id, shards)
    return evaluation_id


def aggregate_reports(
    shard_reports: list[dict[str, Any]], *, seed: int, max_steps: int, z: float = 1.96
) -> dict[str, Any]:
    """One evaluation's report from its shards' EvaluationReport JSON: success rate with its
    Wilson interval, failures by rubric stage, machine (wall) and CPU seconds, control steps,
    and every episode in index order."""
    from services.training.evaluate import wilson_interval  # torch: not in the API process

    episodes = sorted(
        (e for r in shard_reports for e in r["per_episode"]), key=lambda e: e["index"]
    )
    n, successes = len(episodes), sum(bool(e["success"]) for e in episodes)
    lo, hi = wilson_interval(successes, n, z)
    failures = Counter(e["failed_stage"] or "?" for e in episodes if not e["success"])
    machine_s = sum(float(r["machine_s"]) for r in shard_reports)
    steps = sum(int(r["control_steps"]) for r in shard_reports)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else 0.0,
        "wilson_interval": [round(lo, 4), round(hi, 4)],
        "failures_by_stage": dict(failures.most_common()),
        "machine_s": round(machine_s, 3),
        "cpu_s": round(sum(float(r["cpu_s"]) for r in shard_reports), 3),
        "control_steps": steps,
        "control_steps_per_s": round(steps / machine_s, 3) if machine_s else None,
        "seed": seed,
        "max_steps": max_steps,
        "shards": len(shard_reports),
        "per_episode": episodes,
    }


class _LeaseKeeper:
    """Renews the shard's lease every lease_s / 3 in a thread while the rollouts run; `lost`
    once another worker holds the shard or the evaluation ended (another shard failed)."""

    def __init__(self, rt: Runtime, evaluation_id: str, shard: int, worker_id: str) -> None:
        self.rt, self.evaluation_id, self.shard = rt, evaluation_id, shard
        self.worker_id = worker_id
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> _LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _loop(self) -> None:
        lease_s = self.rt.settings.lease_s
        while not self._stop.wait(lease_s / 3):
            try:
                with self.rt.session() as s:
                    row = s.get(
                        FinetuneEvaluationShard,
                        (self.evaluation_id, self.shard),
                        with_for_update=True,
                    )
                    evaluation = s.get(FinetuneEvaluation, self.evaluation_id)
                    if (
                        row is None
                        or row.worker_id != self.worker_id
                        or (evaluation is None or evaluation.status == "failed")
                    ):
                        self.lost = True
                        return
                    row.lease_expires_at = utcnow() + timedelta(seconds=lease_s)
            except Exception as exc:  # the database blinked: try again at the next renewal
                log.warning(
                    "evaluation %s shard %d: lease renewal failed: %s",
                    self.evaluation_id,
                    self.shard,
                    exc,
                )


def _default_max_steps(info: dict[str, Any]) -> int:
    """As long as the dataset's demonstrations are on average (control steps)."""
    return max(1, math.ceil(int(info["total_frames"]) / max(1, int(info["total_episodes"]))))


def _run_shard(
    rt: Runtime,
    work: Path,
    *,
    job: dict[str, Any],
    evaluation: dict[str, Any],
    first: int,
    count: int,
) -> tuple[dict[str, Any], dict[int, Path], str]:
    """The shard's rollouts: (EvaluationReport JSON, episode -> video file, device)."""
    from services.robots import get_robot
    from services.training.evaluate import (
        LerobotPolicy,
        Twin,
        check_policy_features,
        evaluate_policy,
        held_out_layouts,
    )
    from services.training.replay import read_episode_metadata
    from services.workers.stages.render import _scene_splats
    from services.workers.stages.taskspec import load_scene_and_spec

    request, tenant_id = evaluation["request"], evaluation["tenant_id"]
    dataset = work / "dataset"
    meta = _dataset_prefix(tenant_id, job["id"]) + "meta/"
    if not rt.store.download_prefix(meta, dataset / "meta"):
        raise InvalidInput(f"job {job['id']} has no published dataset: no features to evaluate")
    checkpoint = work / "checkpoint"
    pretrained = evaluation["checkpoint_prefix"] + "pretrained_model/"
    if not rt.store.download_prefix(pretrained, checkpoint / "pretrained_model"):
        raise InvalidInput(f"checkpoint {evaluation['checkpoint_prefix']} has no pretrained_model/")
    manifest = WorkspaceManifest.model_validate(job["manifest"])
    ctx = ShardContext(
        job_id=job["id"],
        tenant_id=tenant_id,
        stage="evaluate",
        shard=0,
        shards=1,
        attempt=1,
        manifest=manifest,
        upload_key=job["upload_key"],
        store=rt.store,
        workdir=work,
        settings=rt.settings,
    )
    scene, spec = load_scene_and_spec(ctx)
    splats, _, _ = _scene_splats(ctx, scene, get_robot(scene.robot.name))
    features, fps = Twin.read_features(dataset)
    twin = Twin(scene, spec.rubric, splats, manifest.cameras, features, fps, manifest.instruction)
    device = resolve_device(request.get("device", "auto"))
    policy = LerobotPolicy.from_pretrained(checkpoint / "pretrained_model", device=device)
    check_policy_features(policy.input_features, twin)  # before any layout is drawn
    trained_on = [m["seed"] for m in read_episode_metadata(dataset).values()]
    seed = int(request.get("seed", 0))
    layouts = held_out_layouts(scene, first + count, seed=seed, exclude=trained_on)[first:]
    max_steps = int(
        request.get("max_steps")
        or _default_max_steps(json.loads((dataset / "meta" / "info.json").read_text()))
    )
    videos = work / "videos"
    report = evaluate_policy(
        twin,
        policy,
        layouts,
        max_steps=max_steps,
        video_dir=videos,
        seed=seed,
        first_index=first,
    )
    files = {e.index: e.video for e in report.episodes if e.video is not None}
    return report.to_json(), files, device


def execute_evaluation_shard(
    rt: Runtime, evaluation_id: str, shard: int, *, worker_id: str | None = None
) -> str:
    """Run one shard of an evaluation here; the last shard to succeed aggregates the report.
    Returns succeeded, failed, requeued (a dependency failed), lost or skipped."""
    worker_id = worker_id or worker_identity()
    with rt.session() as s:
        row = repo.claim_evaluation_shard(
            s,
            evaluation_id=evaluation_id,
            shard=shard,
            worker_id=worker_id,
            lease_s=rt.settings.lease_s,
            now=utcnow(),
        )
        if row is None:
            return "skipped"
        first, count, attempt = row.first_episode, row.episodes, row.attempts
        ev = s.get(FinetuneEvaluation, evaluation_id)
        run = s.get(FinetuneRun, ev.run_id)
        job = s.get(Job, ev.job_id)
        ckpt = next((c for c in run.checkpoints if int(c["step"]) == ev.checkpoint_step), None)
        if ckpt is None or job is None:  # deleted since the evaluation was made
            error = f"checkpoint {ev.checkpoint_step} of run {run.id} or job {ev.job_id} is gone"
            row.status, row.error, row.finished_at = "failed", error, utcnow()
            ev.status, ev.error, ev.finished_at = "failed", f"shard {shard}: {error}", utcnow()
            return "failed"
        evaluation = {
            "tenant_id": ev.tenant_id,
            "request": dict(ev.request),
            "checkpoint_prefix": ckpt["prefix"],
        }
        job_data = {"id": job.id, "manifest": dict(job.manifest), "upload_key": job.upload_key}
        prefix = evaluation_prefix(ev.tenant_id, ev.run_id, ev.id)
    wall0, device = time.perf_counter(), "cpu"
    status, error, result = "failed", None, None
    try:
        with (
            _LeaseKeeper(rt, evaluation_id, shard, worker_id) as keeper,
            scratch_dir("dream-evaluate-") as tmp,
        ):
            result, videos, device = _run_shard(
                rt, Path(tmp), job=job_data, evaluation=evaluation, first=first, count=count
            )
            if keeper.lost:
                return "lost"
            for index, path in sorted(videos.items()):
                key = f"{prefix}videos/episode_{index:03d}.mp4"
                rt.store.put_file(key, path)
            rt.store.put_bytes(
                f"{prefix}shards/{shard:04d}/{REPORT_NAME}",
                json.dumps(result, indent=2, sort_keys=True).encode(),
            )
            status = "succeeded"
    except TransientError as exc:  # the sweep sends the shard again
        log.warning(
            "evaluation %s shard %d: dependency failed, requeued: %s", evaluation_id, shard, exc
        )
        status, error = "queued", str(exc)
    except DreamError as exc:  # FeatureMismatch names both feature lists
        error = str(exc)
    except Exception as exc:
        log.exception("evaluation %s shard %d failed", evaluation_id, shard)
        error = f"{type(exc).__name__}: {exc}"
    cost = {
        "shard": shard,
        "attempt": attempt,
        "kind": "machine",
        "category": "evaluation",
        "seconds": round(time.perf_counter() - wall0, 3),
        "device": device,
        "worker_kind": rt.worker_kind,
    }
    return _record_shard(rt, evaluation_id, shard, worker_id, status, error, result, cost)


def _record_shard(
    rt: Runtime,
    evaluation_id: str,
    shard: int,
    worker_id: str,
    status: str,
    error: str | None,
    result: dict[str, Any] | None,
    cost: dict[str, Any],
) -> str:
    """The shard's outcome under the evaluation's row lock (shards finishing together
    aggregate once), fenced by the worker that holds it."""
    with rt.session() as s:
        ev = s.get(FinetuneEvaluation, evaluation_id, with_for_update=True)
        row = s.get(FinetuneEvaluationShard, (evaluation_id, shard), with_for_update=True)
        if ev is None or row is None or row.worker_id != worker_id or row.status != "running":
            return "lost"
        ev.costs = [*(ev.costs or []), cost]
        ev.machine_s = (ev.machine_s or 0.0) + cost["seconds"]
        if cost["device"] == "cuda":
            ev.gpu_s = (ev.gpu_s or 0.0) + cost["seconds"]
        row.status, row.error, row.result = status, error, result
        row.lease_expires_at = None
        if status == "queued":
            row.worker_id = None
            return "requeued"
        row.finished_at = utcnow()
        if status == "failed":
            if ev.status not in ("succeeded", "failed"):
                ev.status, ev.finished_at = "failed", utcnow()
                ev.error = f"shard {shard}: {error}"
            return "failed"
        shards = repo.list_evaluation_shards(s, evaluation_id=evaluation_id)
        if ev.status == "running" and all(r.status == "succeeded" for r in shards):
            request = ev.request
            report = aggregate_reports(
                [r.result for r in shards],
                seed=int(request.get("seed", 0)),
                max_steps=int(shards[0].result["max_steps"]),
            )
            rt.store.put_bytes(report_key(ev), json.dumps(report, indent=2).encode())
            ev.report, ev.status, ev.finished_at = report, "succeeded", utcnow()
    return "succeeded"


def requeue_stalled_evaluation_shards(
    rt: Runtime, *, stale_queued_s: float
) -> list[tuple[str, int]]:
    """Sends again the shards whose worker was lost (expired lease) or whose message was lost
    (queued for longer than stale_queued_s); returns them."""
    now = utcnow()
    with rt.session() as s:
        stalled = repo.stalled_evaluation_shards(
            s, now=now, queued_before=now - timedelta(seconds=stale_queued_s)
        )
        for evaluation_id, shard in stalled:
            row = s.get(FinetuneEvaluationShard, (evaluation_id, shard))
            row.updated_at = now  # not re-sent again until stale once more
            if row.status == "running":  # its worker is gone: the next claim takes it
                row.status, row.worker_id, row.lease_expires_at = "queued", None, None
    for evaluation_id, shard in stalled:
        try:
            enqueue_evaluation_shard(evaluation_id, shard)
        except Exception as exc:
            log.warning("re-send of evaluation %s shard %d failed: %s", evaluation_id, shard, exc)
    return stalled


app = get_celery()


@app.task(name=EVALUATE_SHARD_TASK, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def run_evaluation_shard(evaluation_id: str, shard: int) -> str:
    from services.workers.tasks import worker_runtime

    outcome = execute_evaluation_shard(worker_runtime(), str(evaluation_id), int(shard))
    log.info("evaluation %s shard %d: %s", evaluation_id, shard, outcome)
    return outcome
