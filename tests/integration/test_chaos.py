"""The fault suite's chaos (issue 19, acceptance): a small job run 20 times, each time a worker
SIGKILLed at a seeded random point of a random stage; Redis, Postgres and MinIO each stopped for
10 s mid-job and started again; latency and connection resets between the workers and Postgres /
MinIO (toxiproxy). Every job that succeeds publishes outputs byte-identical to the undisturbed
run's (sha256 of every file): nothing duplicated, nothing missing."""

from __future__ import annotations

import contextlib
import hashlib
import os
import random
import signal
import subprocess
import threading
import time
from collections import Counter
from urllib.parse import urlsplit, urlunsplit

import httpx
import psycopg
import pytest
from sqlalchemy import select

from services.store.models import Artifact
from tests.integration import fault_stages
from tests.integration.conftest import ROOT, wait_for
from tests.integration.helpers import job_finished, job_state, node, submit_dag

EPISODES = 3
SEED = int(os.environ.get("DREAM_CHAOS_SEED", "1919"))
KILLS = 20
# The workers of this file: the fault stages, half a second per step of work, and a reconciler
# that re-sends a queued shard lost with Redis after 5 s (not the suite's 30 s).
WORKER_ENV = {
    "DREAM_EXTRA_STAGE_MODULES": "debug_stages,fault_stages",
    "DREAM_REQUEUE_STALE_QUEUED_S": "5",
    "FAULT_SHARD_S": "0.5",
}
STAGES = (fault_stages.EPISODE_STAGE, fault_stages.DATASET_STAGE)


def _dag(episodes: int = EPISODES):
    return [
        node(fault_stages.EPISODE_STAGE, shards=episodes),
        node(fault_stages.DATASET_STAGE, after=(fault_stages.EPISODE_STAGE,)),
    ]


def _outputs(rt, job_id: str) -> dict[str, str]:
    """sha256 of every published output of the job, by key relative to the job."""
    prefix = f"jobs/{job_id}/"
    keys = [k for stage in STAGES for k in rt.store.list(f"{prefix}{stage}/")]
    return {k[len(prefix) :]: hashlib.sha256(rt.store.get_bytes(k)).hexdigest() for k in keys}


def _artifact_keys(rt, job_id: str) -> Counter:
    with rt.session() as s:
        keys = s.scalars(select(Artifact.key).where(Artifact.job_id == job_id)).all()
    return Counter(k[len(f"jobs/{job_id}/") :] for k in keys)


def _check_identical(rt, job_id: str, reference: dict[str, str]) -> None:
    out = _outputs(rt, job_id)
    missing, extra = set(reference) - set(out), set(out) - set(reference)
    changed = {k for k in set(out) & set(reference) if out[k] != reference[k]}
    assert not (missing or extra or changed), (missing, extra, changed)
    arts = _artifact_keys(rt, job_id)
    assert set(arts) == set(reference) and max(arts.values()) == 1, arts  # none recorded twice


def _run_reference(runtime, tenant, small_video) -> dict[str, str]:
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, _dag())
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=120, what="undisturbed job")
    assert job.status == "succeeded", job.error
    reference = _outputs(runtime, job_id)
    assert len(reference) == 2 * EPISODES + 2
    return reference


class _Pool:
    """The tamp pool of this file: worker processes by slot, a killed one replaced in its slot."""

    def __init__(self, workers, size: int, **env: str) -> None:
        self.workers, self.env, self.started = workers, {**WORKER_ENV, **env}, 0
        self.procs = [self._start() for _ in range(size)]

    def _start(self) -> subprocess.Popen:
        self.started += 1
        return self.workers.start("tamp", f"chaos-{self.started}", **self.env)

    def kill_holder_of(self, pid: int) -> bool:
        """SIGKILLs the whole worker (prefork parent and child) whose child `pid` is, and starts
        its replacement; False when no worker of the pool has that process."""
        for i, proc in enumerate(self.procs):
            try:
                if os.getpgid(pid) != proc.pid:
                    continue
            except ProcessLookupError:
                return False
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            self.procs[i] = self._start()
            return True
        return False

    def logs(self) -> str:
        return "\n".join(
            f"--- chaos-{n}\n{self.workers.log_of(f'chaos-{n}')[-1500:]}"
            for n in range(1, self.started + 1)
        )


def _running_holder(runtime, job_id: str, stage: str) -> tuple[int, int] | None:
    """(stage-run id, holder pid) of a running shard of `stage`, None when none runs."""
    _, rows = job_state(runtime, job_id)
    for row in rows:
        if row.stage == stage and row.state == "running" and row.worker_id:
            return row.id, int(row.worker_id.rpartition(":")[2])
    return None


@pytest.mark.timeout(600)
def test_a_worker_killed_at_random_points_never_changes_the_outputs(
    runtime, workers, make_tenant, small_video
):
    rng = random.Random(SEED)
    print(f"kill chaos seed {SEED} (DREAM_CHAOS_SEED replays it)")
    tenant = make_tenant("chaos")
    pool = _Pool(workers, 2, FAULT_SHARD_S="0.3")  # one worker and its spare
    reference = _run_reference(runtime, tenant, small_video)
    hits, jobs = 0, []
    for round_ in range(KILLS):
        stage = rng.choice(STAGES)
        delay_s = rng.uniform(0.05, 0.5)  # an episode shard works 0.6 s, the dataset 0.3 s
        began = time.monotonic()
        job_id = submit_dag(runtime, tenant.tenant_id, small_video, _dag())
        jobs.append(job_id)
        held = wait_for(
            lambda: _running_holder(runtime, job_id, stage),  # noqa: B023 (called at once)
            timeout=120,
            interval=0.05,
            what=f"a shard of {stage} running",
        )
        time.sleep(delay_s)
        now_held = _running_holder(runtime, job_id, stage) or held
        killed = pool.kill_holder_of(now_held[1])
        job = wait_for(
            lambda: job_finished(runtime, job_id),  # noqa: B023
            timeout=120,
            interval=0.1,
            what=f"job {job_id}",
        )
        _, rows = job_state(runtime, job_id)
        retried = [r for r in rows if r.id == now_held[0] and r.attempts > 1]
        hits += bool(killed and retried)
        print(
            f"round {round_}: killed {stage} +{delay_s:.2f}s (pid {now_held[1]}, "
            f"{'mid-shard' if retried else 'after it'}); job {job.status} "
            f"in {time.monotonic() - began:.1f} s"
        )
        assert job.status == "succeeded", (round_, job.error, pool.logs())
        _check_identical(runtime, job_id, reference)
    print(f"{hits}/{KILLS} kills stopped a running shard that then ran elsewhere")
    assert hits >= KILLS // 2  # the chaos is real: most kills land inside a shard
    wait_for(
        lambda: not any(runtime.store.list(f"attempts/{job_id}/") for job_id in jobs),
        timeout=30,
        what="the lost attempts' staged outputs to be deleted",
    )


# --- servers stopped and started again mid-job -----------------------------------------------

# The part /readyz names for each server, and the words a failure's reason must contain.
PARTS = {"redis": "broker", "postgres": "database", "minio": "store"}
REASON_WORDS = {
    "redis": ("broker", "redis"),
    "postgres": ("database", "operationalerror", "postgres"),
    "minio": ("store", "minio", "s3"),
}


def _services(action: str, name: str) -> None:
    services_dir = os.environ.get("DREAM_SERVICES_DIR")
    assert services_dir, "DREAM_SERVICES_DIR unset: run through deploy/scripts/run-with-services.sh"
    subprocess.run(
        [str(ROOT / "deploy/scripts/services.sh"), f"{action}-one", services_dir, name],
        check=True,
        timeout=120,
    )


@pytest.mark.timeout(400)
def test_each_server_stopped_mid_job_loses_nothing(runtime, api, workers, make_tenant, small_video):
    tenant = make_tenant("restart")
    pool = _Pool(workers, 2, FAULT_SHARD_S="1.0")
    reference = _run_reference(runtime, tenant, small_video)
    for server, part in PARTS.items():
        job_id = submit_dag(runtime, tenant.tenant_id, small_video, _dag())
        wait_for(
            lambda: _running_holder(runtime, job_id, fault_stages.EPISODE_STAGE),  # noqa: B023
            timeout=120,
            interval=0.05,
            what="the job running",
        )
        stopped_at = time.monotonic()
        _services("stop", server)
        try:
            ready = httpx.get(f"{api.url}/readyz", timeout=30)
            assert ready.status_code == 503, ready.text
            checks = ready.json()["checks"]
            assert checks[part].startswith("unavailable"), checks
            assert all(v == "ok" for k, v in checks.items() if k != part), checks
            time.sleep(max(0.0, 10.0 - (time.monotonic() - stopped_at)))
        finally:
            _services("start", server)
        wait_for(
            lambda: httpx.get(f"{api.url}/readyz", timeout=30).status_code == 200,
            timeout=60,
            what=f"/readyz ok after {server} is back",
        )
        job = wait_for(lambda: job_finished(runtime, job_id), timeout=150, what=f"job {job_id}")  # noqa: B023
        print(f"{server} stopped 10 s mid-job: job {job.status} {job.error or ''}")
        if job.status == "succeeded":
            _check_identical(runtime, job_id, reference)
        else:
            reason = (job.error or "").lower()
            assert any(w in reason for w in REASON_WORDS[server]), (server, job.error, pool.logs())


# --- network faults: toxiproxy between the workers and Postgres / MinIO ----------------------


class _Toxiproxy:
    """Proxies on the toxiproxy server that services.sh started (its REST API)."""

    def __init__(self) -> None:
        url = os.environ.get("DREAM_TOXIPROXY_URL")
        if not url:
            pytest.fail(
                "DREAM_TOXIPROXY_URL unset: toxiproxy is not built (deploy/scripts/"
                "install-deps.sh builds it) or the test runs outside run-with-services.sh",
                pytrace=False,
            )
        self.api = httpx.Client(base_url=url, timeout=10)
        self.names: list[str] = []

    def proxy(self, name: str, upstream: str) -> str:
        """A new proxy to `upstream` (host:port); returns the host:port it listens on."""
        name = f"{name}-{os.getpid()}-{time.time_ns()}"
        resp = self.api.post(
            "/proxies", json={"name": name, "listen": "127.0.0.1:0", "upstream": upstream}
        )
        resp.raise_for_status()
        self.names.append(name)
        return resp.json()["listen"]

    def add(self, toxic: dict) -> None:
        for name in self.names:
            self.api.post(f"/proxies/{name}/toxics", json=toxic).raise_for_status()

    def clear(self, toxic_name: str) -> None:
        for name in self.names:
            self.api.delete(f"/proxies/{name}/toxics/{toxic_name}")

    def close(self) -> None:
        for name in self.names:
            self.api.delete(f"/proxies/{name}")
        self.api.close()


def _with_host(url: str, hostport: str) -> str:
    parts = urlsplit(url)
    userinfo = parts.netloc.rpartition("@")[0]
    return urlunsplit(parts._replace(netloc=f"{userinfo}@{hostport}" if userinfo else hostport))


FAULT_WINDOW_S = 20.0
LATENCY = {"name": "slow", "type": "latency", "stream": "downstream",
           "attributes": {"latency": 60, "jitter": 40}}  # fmt: skip
# Toxicity is drawn per connection when the toxic is added: re-added every RESET_EVERY_S, it
# resets that share of the open connections (pooled ones included) a second later, each time.
RESETS = {"name": "resets", "type": "reset_peer", "stream": "downstream", "toxicity": 0.4,
          "attributes": {"timeout": 1000}}  # fmt: skip
RESET_EVERY_S = 2.0


def _count_resets(dsn: str, until: threading.Event) -> list[str]:
    """Errors seen on one connection through the database proxy, queried until `until`: proof
    the resets reach what the workers see."""
    errors: list[str] = []
    conn = None
    while not until.is_set():
        try:
            if conn is None:
                conn = psycopg.connect(dsn, connect_timeout=5)
            conn.execute("SELECT 1")
        except psycopg.Error as exc:
            errors.append(type(exc).__name__)
            with contextlib.suppress(psycopg.Error):
                conn and conn.close()
            conn = None
        until.wait(0.1)
    if conn is not None:
        conn.close()
    return errors


@pytest.mark.timeout(300)
def test_latency_and_resets_to_postgres_and_minio_jobs_complete(
    runtime, settings, workers, make_tenant, small_video
):
    proxies = _Toxiproxy()
    try:
        db = urlsplit(settings.database_url)
        db_via = proxies.proxy("postgres", f"{db.hostname}:{db.port}")
        store_via = proxies.proxy("minio", settings.s3_endpoint)
        pool = _Pool(
            workers,
            2,
            DREAM_DATABASE_URL=_with_host(settings.database_url, db_via),
            DREAM_S3_ENDPOINT=store_via,
        )
        tenant = make_tenant("netfault")
        reference = _run_reference(runtime, tenant, small_video)
        over = threading.Event()

        def faults() -> None:  # latency for the window, resets re-rolled every RESET_EVERY_S
            proxies.add(LATENCY)
            try:
                while time.monotonic() - began < FAULT_WINDOW_S:
                    proxies.clear(RESETS["name"])
                    proxies.add(RESETS)
                    if over.wait(RESET_EVERY_S):
                        break
            finally:
                proxies.clear(RESETS["name"])
                proxies.clear(LATENCY["name"])
                over.set()

        probe_dsn = _with_host(settings.database_url, db_via).replace("+psycopg", "")
        probe: dict = {}
        began, jobs = time.monotonic(), []
        threads = [
            threading.Thread(target=faults),
            threading.Thread(target=lambda: probe.update(errors=_count_resets(probe_dsn, over))),
        ]
        for t in threads:
            t.start()
        try:
            while not over.is_set():  # jobs one after another while the faults last
                job_id = submit_dag(runtime, tenant.tenant_id, small_video, _dag())
                jobs.append(job_id)
                wait_for(lambda: job_finished(runtime, job_id), timeout=120, what=f"job {job_id}")  # noqa: B023
        finally:
            over.set()
            for t in threads:
                t.join(30)
        print(
            f"{len(jobs)} jobs under latency and resets for {FAULT_WINDOW_S:g} s; "
            f"the probe's connection was reset {len(probe['errors'])} times"
        )
        assert probe["errors"], "no connection was reset: the faults did not happen"
        for job_id in jobs:
            job, _ = job_state(runtime, job_id)
            assert job.status == "succeeded", (job.error, pool.logs())
            _check_identical(runtime, job_id, reference)
    finally:
        proxies.close()
