"""Firing fine-tune schedules. Postgres is the source of truth: each due schedule fires in a
transaction that inserts its unique (schedule, slot) firing row and the run together, so two
beat processes never fire one slot twice. Catch-up: a schedule whose slots passed while no beat
ran fires once, for the latest passed slot, then keeps its cadence; older missed slots are
skipped. Event triggers (on_new_demos) fire when that many new demonstrations matching the
template's selector have been published since the previous firing (slot: the newest one's time)."""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from datetime import UTC, datetime

from services.core.errors import InvalidInput
from services.store import repo
from services.store.models import FinetuneRun, FinetuneSchedule, utcnow
from services.training.schedule import Trigger, latest_slot, next_slot
from services.workers.celery_app import get_celery
from services.workers.evaluation import requeue_stalled_evaluation_shards
from services.workers.finetune import enqueue_finetune, requeue_stalled_runs, select_datasets
from services.workers.orchestrator import worker_identity
from services.workers.runner import Runtime

log = logging.getLogger(__name__)
FIRE_SCHEDULES_TASK = "dream.fire_finetune_schedules"


def trigger_of(schedule: FinetuneSchedule) -> Trigger:
    return Trigger(cron=schedule.cron, every_s=schedule.every_s, on_new_demos=schedule.on_new_demos)


def _event_slot(rt: Runtime, session, schedule: FinetuneSchedule, since: datetime):
    """(slot, enough) of an event trigger: the newest matching job's finish time, and whether
    the demonstrations published since `since` reach on_new_demos."""
    selector = {**schedule.template.get("selector", {}), "since_last_run": True}
    try:
        found = select_datasets(
            session, rt.store, tenant_id=schedule.tenant_id, selector=selector, since=since
        )
    except InvalidInput:
        return None, False
    jobs = {j.id: j for j in repo.succeeded_jobs(
        session, tenant_id=schedule.tenant_id, job_ids=[d.job_id for d in found]
    )}
    slot = max(jobs[d.job_id].finished_at for d in found)
    return slot, sum(d.episodes for d in found) >= int(schedule.on_new_demos or 0)


def fire_due_schedules(
    rt: Runtime,
    *,
    now: datetime | None = None,
    fired_by: str | None = None,
    enqueue: Callable[[str], None] | None = enqueue_finetune,
) -> list[str]:
    """Fires every due schedule once (see the module docstring); returns the ids of the runs
    made, which are enqueued after the commit unless `enqueue` is None."""
    now = now or utcnow()
    fired_by = fired_by or worker_identity()
    made: list[str] = []
    with rt.session() as s:
        for schedule in repo.due_finetune_schedules(s, now=now):
            trigger = trigger_of(schedule)
            since = schedule.last_slot or schedule.anchor_at
            if trigger.clocked:
                slot = latest_slot(trigger, schedule.anchor_at, now)
                schedule.next_fire_at = next_slot(trigger, schedule.anchor_at, now)
                if slot is None or (schedule.last_slot and slot <= schedule.last_slot):
                    continue
            else:
                slot, enough = _event_slot(rt, s, schedule, since)
                if not enough:
                    continue
            firing = repo.record_firing(s, schedule_id=schedule.id, slot=slot, fired_by=fired_by)
            schedule.last_slot, schedule.last_fired_at = slot, now
            if firing is None:  # another process fired this slot
                continue
            template = dict(schedule.template)
            try:
                found = select_datasets(
                    s,
                    rt.store,
                    tenant_id=schedule.tenant_id,
                    selector=template.get("selector", {}),
                    since=since,
                )
            except InvalidInput as exc:
                firing.skipped = exc.message  # nothing to train on: the slot is spent
                continue
            run = repo.create_finetune_run(
                s,
                tenant_id=schedule.tenant_id,
                request=template,
                dataset_job_ids=[d.job_id for d in found],
                schedule_id=schedule.id,
            )
            firing.run_id = run.id
            made.append(run.id)
    if enqueue is not None:
        for run_id in made:
            try:
                enqueue(run_id)
            except Exception as exc:  # queued in the database: the stalled-run sweep resends
                log.warning("enqueue of run %s failed: %s", run_id, exc)
    if made:
        log.info("fired %d fine-tune runs: %s", len(made), ", ".join(made))
    return made


app = get_celery()


@app.task(name=FIRE_SCHEDULES_TASK, ignore_result=True)
def fire_schedules() -> int:
    from services.workers.tasks import worker_runtime

    rt = worker_runtime()
    made = fire_due_schedules(rt)
    requeue_stalled_runs(rt, stale_queued_s=rt.settings.requeue_stale_queued_s)
    requeue_stalled_evaluation_shards(rt, stale_queued_s=rt.settings.requeue_stale_queued_s)
    return len(made)


def main(argv: list[str] | None = None) -> int:
    """`python -m services.workers.schedules`: a firing loop (what beat's entry runs, as its
    own process): fires due schedules every --tick-s seconds from --start-at until --until
    (Unix times; default now and forever)."""
    from services.settings import get_settings
    from services.workers.runner import build_runtime

    parser = argparse.ArgumentParser(prog="python -m services.workers.schedules")
    parser.add_argument("--tick-s", type=float, default=1.0)
    parser.add_argument("--start-at", type=float, default=0.0)
    parser.add_argument("--until", type=float, default=float("inf"))
    parser.add_argument("--no-enqueue", action="store_true", help="make runs, send none")
    args = parser.parse_args(argv)
    rt = build_runtime(get_settings())
    with rt.session() as s:  # connect before the start time
        s.query(FinetuneRun.id).limit(1).all()
    print("ready", flush=True)
    while time.time() < args.start_at:
        time.sleep(0.01)
    while time.time() < args.until:
        fire_due_schedules(
            rt, now=datetime.now(UTC), enqueue=None if args.no_enqueue else enqueue_finetune
        )
        time.sleep(max(0.0, min(args.tick_s, args.until - time.time())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
