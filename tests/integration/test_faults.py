"""Faults on the real servers (issue 19 items 1-4): a worker paused past its lease while another
takes its shard over; a cancel that stops a running shard and frees its worker; one reconciler
leader that re-sends only what its queue lost; a database outage (a connection cut by a proxy
the test controls) and a refused value (DataError) at record time."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
from datetime import timedelta
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from sqlalchemy import func, select, update

from services.core.manifest import parse_manifest
from services.store.models import Artifact, Job, StageRun, utcnow
from services.workers import orchestrator as orch
from services.workers import tasks
from services.workers.celery_app import enqueue, get_celery
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.runner import build_runtime, execute_shard
from services.workers.submission import UploadedVideo, submit_job
from tests.factories.manifest import make_manifest
from tests.integration.conftest import wait_for
from tests.integration.helpers import job_finished, job_state, node, submit_dag


def _submit_unsent(rt, tenant_id: str, video: Path, dag) -> tuple[str, list]:
    """A job whose first messages are never sent (the test sends what it wants)."""
    refs: list = []
    result = submit_job(
        rt,
        tenant_id=tenant_id,
        manifest=parse_manifest(make_manifest()),
        video=UploadedVideo.from_path(Path(video)),
        enqueue=refs.extend,
        dag=dag,
    )
    return result.job_id, refs


def _cancel(rt, job_id: str) -> None:
    with rt.session() as s:
        orch.cancel_job(s, job=s.get(Job, job_id))


# --- item 1: the stale worker ---------------------------------------------------------------


def test_paused_worker_past_its_lease_is_refused_and_outputs_never_mix(
    runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    env = {"DEBUG_SLEEP_S": "6"}
    paused = workers.start("tamp", "paused", **env)
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_attempt")])
    try:
        _check_paused_worker_is_refused(runtime, workers, job_id, paused, env)
    finally:
        _cancel(runtime, job_id)  # a failure here must not leave the shard to later tests


def _check_paused_worker_is_refused(runtime, workers, job_id: str, paused, env) -> None:
    def running():
        _, [row] = job_state(runtime, job_id)
        return row if row.state == "running" else None

    first = wait_for(running, timeout=60, what="the shard running on the first worker")
    time.sleep(1.0)  # a.txt of attempt 1 is written
    os.killpg(paused.pid, signal.SIGSTOP)
    try:
        workers.start("tamp", "spare", **env)

        def taken_over():
            _, [row] = job_state(runtime, job_id)
            return row if row.attempts == 2 and row.worker_id != first.worker_id else None

        try:
            second = wait_for(taken_over, timeout=120, what="the spare to take the shard over")
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{workers.log_of('spare')[-3000:]}") from None
    finally:
        os.killpg(paused.pid, signal.SIGCONT)  # resumed while the spare still runs the shard
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=90, what="job to finish")
    assert job.status == "succeeded", job.error
    _, [row] = job_state(runtime, job_id)
    assert (row.attempts, row.worker_id) == (2, second.worker_id)
    assert row.metrics == {"attempt": 2}
    prefix = f"jobs/{job_id}/debug_attempt/0/"
    keys = runtime.store.list(prefix)
    assert keys == [prefix + "a.txt", prefix + "b.txt"]
    contents = {runtime.store.get_bytes(k) for k in keys}
    assert len(contents) == 1 and contents.pop().startswith(b"attempt 2 ")
    with runtime.session() as s:
        arts = sorted(s.scalars(select(Artifact.key).where(Artifact.job_id == job_id)).all())
    assert arts == keys

    def first_gave_up() -> bool:
        log = workers.log_of("paused")
        return f"shard {row.id}: stopped" in log or f"shard {row.id}: refused" in log

    wait_for(first_gave_up, timeout=30, what="the paused worker to give the shard up")
    assert f"shard {row.id}: succeeded" not in workers.log_of("paused")
    wait_for(
        lambda: runtime.store.list(f"attempts/{job_id}/") == [],
        timeout=30,
        what="both attempts' staged outputs to be deleted",
    )


# --- item 2: cancel -------------------------------------------------------------------------


def test_cancel_stops_the_running_shard_and_frees_its_worker(
    runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    workers.start("tamp", "busy", DEBUG_SLEEP_S="120")
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_sleep")])
    try:
        _check_cancel_frees_the_worker(runtime, workers, tenant, small_video, job_id)
    finally:
        _cancel(runtime, job_id)


def _check_cancel_frees_the_worker(runtime, workers, tenant, small_video, job_id: str) -> None:
    try:
        wait_for(
            lambda: job_state(runtime, job_id)[1][0].state == "running",
            timeout=120,
            what="the shard to run",
        )
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{workers.log_of('busy')[-3000:]}") from None
    time.sleep(0.5)
    _cancel(runtime, job_id)
    cancelled_at = utcnow()
    other = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_fanout")])
    done = wait_for(lambda: job_finished(runtime, other), timeout=60, what="the next job")
    assert done.status == "succeeded"  # one worker process, so the cancelled shard let go
    _, [row] = job_state(runtime, other)
    freed_after_s = (row.started_at - cancelled_at).total_seconds()
    print(f"cancel -> worker running the next shard: {freed_after_s:.2f} s (lease_s / 3 = 1 s)")
    assert freed_after_s < 60  # the cancelled shard alone would sleep 120 s
    assert "stopped" in workers.log_of("busy")
    _, [cancelled] = job_state(runtime, job_id)
    assert cancelled.state == "cancelled"


# --- item 3: one reconciler leader, resends only of lost messages ----------------------------


def _messages_per_shard(queue: str, ids: set[int]) -> dict[int, int]:
    counts = dict.fromkeys(ids, 0)
    with get_celery().connection_for_read() as conn:
        for raw in conn.default_channel.client.lrange(queue, 0, -1):
            shard_id = tasks._shard_id_of(raw)
            if shard_id in counts:
                counts[shard_id] += 1
    return counts


def _drop_messages(queue: str, ids: set[int]) -> None:
    with get_celery().connection_for_read() as conn:
        client = conn.default_channel.client
        for raw in client.lrange(queue, 0, -1):
            if tasks._shard_id_of(raw) in ids:
                client.lrem(queue, 0, raw)


def test_one_leader_resends_a_backlog_at_most_once_per_backoff_period(
    runtime, make_tenant, small_video
):
    tenant = make_tenant()
    job_id, refs = _submit_unsent(
        runtime, tenant.tenant_id, small_video, [node("debug_fanout", shards=12)]
    )
    ids = {r.stage_run_id for r in refs}
    in_queue = {r.stage_run_id for r in refs if r.shard % 2 == 0}
    try:
        for ref in refs:
            if ref.stage_run_id in in_queue:
                enqueue(ref)
        requeue_s = tasks.worker_runtime().settings.requeue_stale_queued_s  # what it uses
        stale = utcnow() - timedelta(seconds=requeue_s + 1)
        with runtime.session() as s:
            s.execute(update(StageRun).where(StageRun.id.in_(ids)).values(enqueued_at=stale))

        # While another process holds the leader lock, a pass re-sends nothing.
        with runtime.session() as s:
            assert s.scalar(select(func.pg_try_advisory_xact_lock(orch.RECONCILER_LOCK_KEY)))
            assert tasks.reconcile_once() == 0
        assert _messages_per_shard("tamp", ids) == {i: int(i in in_queue) for i in ids}

        # Two reconcilers at once, three passes each: the lost half is re-sent once, the half
        # still in its queue never is.
        barrier = threading.Barrier(2)

        def reconciler() -> None:
            for _ in range(3):
                barrier.wait(timeout=30)
                tasks.reconcile_once()

        threads = [threading.Thread(target=reconciler) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert _messages_per_shard("tamp", ids) == dict.fromkeys(ids, 1)

        # Lost again right away: not re-sent before the backoff period has passed.
        _drop_messages("tamp", ids)
        tasks.reconcile_once()
        assert _messages_per_shard("tamp", ids) == dict.fromkeys(ids, 0)
    finally:
        _cancel(runtime, job_id)
        _drop_messages("tamp", ids)


# --- item 4: the database at record time ----------------------------------------------------


class _Proxy:
    """A TCP forwarder on a loopback port the test controls: `cut()` drops every connection and
    refuses new ones (the database is gone for the workers behind it), `restore()` listens
    again on the same port."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        self.port = probe.getsockname()[1]
        probe.close()
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):  # wakes the accept() blocked in its thread
                listener.shutdown(socket.SHUT_RDWR)
            listener.close()
        with self._lock:
            conns, self._conns = self._conns, []
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.close()


_RUNS: list[int] = []
_FINISHING = threading.Event()
_GO = threading.Event()


@register_stage("fault_finish", "waits for the test, then finishes (the outage starts between)")
def _fault_finish(ctx: ShardContext) -> ShardOutcome:
    _RUNS.append(ctx.attempt)
    info = ctx.store.put_bytes(ctx.key("result.txt"), b"hours of work\n")
    _FINISHING.set()
    assert _GO.wait(60)
    return ShardOutcome(artifacts=[info], metrics={"work": "done"})


@register_stage("fault_nan", "returns a metric Postgres refuses (NaN in JSON)")
def _fault_nan(ctx: ShardContext) -> ShardOutcome:
    return ShardOutcome(metrics={"score": float("nan")})


def _through(settings, proxy: _Proxy):
    url = urlsplit(settings.database_url)
    netloc = url.netloc.rsplit("@", 1)
    host = f"127.0.0.1:{proxy.port}"
    netloc = f"{netloc[0]}@{host}" if len(netloc) == 2 else host
    return settings.model_copy(
        update={"database_url": urlunsplit(url._replace(netloc=netloc)), "lease_s": 20.0}
    )


def test_database_outage_at_record_time_keeps_the_finished_work(
    runtime, settings, make_tenant, small_video
):
    url = urlsplit(settings.database_url)
    proxy = _Proxy((url.hostname, url.port or 5432))
    rt = build_runtime(_through(settings, proxy))
    tenant = make_tenant()
    job_id, [ref] = _submit_unsent(runtime, tenant.tenant_id, small_video, [node("fault_finish")])
    _RUNS.clear()
    _FINISHING.clear()
    _GO.clear()
    out: dict = {}
    worker = threading.Thread(
        target=lambda: out.update(result=execute_shard(rt, ref.stage_run_id, worker_id="rec:1"))
    )
    worker.start()
    try:
        assert _FINISHING.wait(60)
        proxy.cut()  # the database goes away just as the shard finishes
        _GO.set()
        time.sleep(5.0)
        assert worker.is_alive(), out  # still trying to record, not thrown away
        proxy.restore()
        worker.join(60)
    finally:
        _GO.set()
        proxy.cut()
    assert out["result"].outcome == "succeeded", out["result"]
    assert _RUNS == [1]  # the stage ran once
    _, [row] = job_state(runtime, job_id)
    assert (row.state, row.attempts, row.metrics) == ("succeeded", 1, {"work": "done"})
    assert runtime.store.list(f"jobs/{job_id}/fault_finish/0/") == [
        f"jobs/{job_id}/fault_finish/0/result.txt"
    ]


def test_a_value_the_database_refuses_fails_the_shard_with_its_reason(
    runtime, make_tenant, small_video
):
    tenant = make_tenant()
    job_id, [ref] = _submit_unsent(runtime, tenant.tenant_id, small_video, [node("fault_nan")])
    result = execute_shard(runtime, ref.stage_run_id, worker_id="nan:1")
    assert result.outcome == "failed"
    assert "its result cannot be recorded: DataError" in result.message
    job, [row] = job_state(runtime, job_id)
    assert row.state == "failed" and row.transient_retries == 0
    assert job.status == "failed" and "DataError" in job.error
