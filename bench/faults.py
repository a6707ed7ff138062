"""Recovery times under faults (issue 19) on real Postgres, Redis and MinIO with two Celery
workers of one pool: a worker SIGKILLed mid-shard -> the shard running on the other worker, for
each lease; Redis, Postgres and MinIO each stopped for 10 s mid-job -> the first shard that
succeeds after it is back; see bench/README.md."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from bench._machine import machine_info
from bench._servers import ProcessGroup, run_server_bench
from services.core.dag import DagNode, Queue
from services.settings import Settings
from services.store import repo
from services.store.db import session_scope
from services.store.models import utcnow
from services.workers.runner import build_runtime
from tests.factories.video import make_video
from tests.integration import fault_stages
from tests.integration.helpers import job_finished, job_state, submit_dag

ROOT = Path(__file__).resolve().parents[1]
SERVERS = ("redis", "postgres", "minio")


@dataclass(frozen=True)
class BenchConfig:
    """kills: kills per lease; leases: the workers' lease_s values measured; down_s: how long
    each server stays stopped; shard_s: seconds of work per step of a fault stage (an episode
    shard has two steps)."""

    out: Path
    kills: int = 5
    leases: tuple[float, ...] = (3.0, 10.0)
    down_s: float = 10.0
    shard_s: float = 1.0
    quick: bool = False


def _dag(episodes: int) -> list[DagNode]:
    return [
        DagNode(fault_stages.EPISODE_STAGE, Queue.TAMP, (), episodes),
        DagNode(fault_stages.DATASET_STAGE, Queue.TAMP, (fault_stages.EPISODE_STAGE,), 1),
    ]


def _wait(predicate, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")


class _Pool:
    def __init__(self, group: ProcessGroup, env: dict[str, str]) -> None:
        self.group, self.env, self.n = group, env, 0
        self.workers = [self._start(), self._start()]

    def _start(self):
        self.n += 1
        return self.group.start_worker(f"faults-{self.n}", "tamp", **self.env)

    def kill_holder_of(self, pid: int) -> bool:
        for i, w in enumerate(self.workers):
            if os.getpgid(pid) == w.process.pid:
                os.killpg(w.process.pid, signal.SIGKILL)
                w.process.wait(timeout=10)
                self.group.started.remove(w)
                self.workers[i] = self._start()
                return True
        return False

    def stop(self) -> None:
        for w in self.workers:
            self.group.stop(w)


def _running(rt, job_id: str, stage: str):
    _, rows = job_state(rt, job_id)
    return next((r for r in rows if r.stage == stage and r.state == "running"), None)


def _measure_kills(rt, group, tenant_id, video, config: BenchConfig, lease_s: float) -> dict:
    pool = _Pool(group, _worker_env(config, lease_s))
    recoveries, jobs_s = [], []
    try:
        warm = submit_dag(rt, tenant_id, video, _dag(2))  # both workers up before timing
        _wait(lambda: job_finished(rt, warm), 300, "the warm-up job", 0.2)
        for _ in range(config.kills):
            submitted = time.monotonic()
            job_id = submit_dag(rt, tenant_id, video, _dag(2))
            row = _wait(lambda: _running(rt, job_id, fault_stages.EPISODE_STAGE), 120, "a shard")  # noqa: B023
            time.sleep(config.shard_s * 0.5)
            killed_at = utcnow()
            assert pool.kill_holder_of(int(row.worker_id.rpartition(":")[2]))

            def elsewhere(job_id=job_id, row_id=row.id):
                _, rows = job_state(rt, job_id)
                again = next(r for r in rows if r.id == row_id)
                return again if again.attempts > 1 and again.started_at else None

            again = _wait(elsewhere, 120 + lease_s, "the shard running elsewhere")
            recoveries.append((again.started_at - killed_at).total_seconds())
            job = _wait(lambda: job_finished(rt, job_id), 300, "the job", 0.2)  # noqa: B023
            assert job.status == "succeeded", job.error
            jobs_s.append(time.monotonic() - submitted)
    finally:
        pool.stop()
    return {
        "lease_s": lease_s,
        "kill_to_running_elsewhere_s": [round(v, 2) for v in recoveries],
        "median_s": round(statistics.median(recoveries), 2),
        "max_s": round(max(recoveries), 2),
        "job_with_a_kill_s_median": round(statistics.median(jobs_s), 2),
    }


def _services(action: str, name: str) -> None:
    subprocess.run([str(ROOT / "deploy/scripts/services.sh"), f"{action}-one",
                    os.environ["DREAM_SERVICES_DIR"], name], check=True, timeout=120)


def _measure_restarts(rt, group, tenant_id, video, config: BenchConfig) -> dict:
    pool = _Pool(group, _worker_env(config, 3.0))
    out = {}
    try:
        warm = submit_dag(rt, tenant_id, video, _dag(2))
        _wait(lambda: job_finished(rt, warm), 300, "the warm-up job", 0.2)
        for server in SERVERS:
            job_id = submit_dag(rt, tenant_id, video, _dag(8))
            _wait(lambda: _running(rt, job_id, fault_stages.EPISODE_STAGE), 120, "a shard")  # noqa: B023
            _services("stop", server)
            time.sleep(config.down_s)
            _services("start", server)
            back_at = utcnow()

            def first_success(job_id=job_id, back_at=back_at):
                _, rows = job_state(rt, job_id)
                done = [r.finished_at for r in rows
                        if r.state == "succeeded" and r.finished_at and r.finished_at > back_at]
                return min(done) if done else None

            first = _wait(first_success, 300, f"a shard succeeding after {server} is back", 0.2)
            job = _wait(lambda: job_finished(rt, job_id), 300, "the job", 0.2)  # noqa: B023
            out[server] = {
                "down_s": config.down_s,
                "back_to_first_successful_shard_s": round((first - back_at).total_seconds(), 2),
                "job_status": job.status,
                "job_error": job.error,
            }
    finally:
        pool.stop()
    return out


def _worker_env(config: BenchConfig, lease_s: float) -> dict[str, str]:
    return {
        "DREAM_EXTRA_STAGE_MODULES": "debug_stages,fault_stages",
        "DREAM_LEASE_S": str(lease_s),
        "DREAM_RECONCILE_INTERVAL_S": "1",
        "DREAM_REQUEUE_STALE_QUEUED_S": "5",
        "FAULT_SHARD_S": str(config.shard_s),
    }


def run(config: BenchConfig) -> dict:
    settings = Settings()
    rt = build_runtime(settings)
    rt.store.ensure_ready()
    with session_scope(settings.database_url) as s:
        tenant_id = repo.create_tenant(s, name=f"bench-faults-{os.getpid()}-{time.time_ns()}").id
    results: dict = {
        "benchmark": "faults",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine_info(()), "hostname": socket.gethostname()},
        "config": {**asdict(config), "out": str(config.out)},
        "notes": [
            "kills: a worker (prefork parent and child) SIGKILLed half-way into an episode "
            "shard's first step; the time is from the kill to the shard's started_at on the "
            "other worker: the rest of the lease, then the reconciler (every 1 s) re-sends it, "
            "then it waits for the other worker to finish the job's other episode shard if "
            "that one runs (the maxima).",
            "restarts: the job has 8 episode shards of 2 x shard_s on 2 workers; the server is "
            "stopped once a shard runs, started again after down_s; the time is from its start "
            "returning to the first shard of the job that succeeds after it.",
        ],
    }
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        video = make_video(Path(tmp) / "capture.mp4", frames=60, size=(320, 240), fps=30, seed=3)
        group = ProcessGroup(Path(tmp))
        try:
            results["kills"] = [
                _measure_kills(rt, group, tenant_id, video, config, lease)
                for lease in config.leases
            ]
            results["restarts"] = _measure_restarts(rt, group, tenant_id, video, config)
        finally:
            group.stop_all()
    results["machine"]["load_average_at_end"] = os.getloadavg()
    return results


def print_table(r: dict) -> None:
    for k in r["kills"]:
        print(f"kill (lease {k['lease_s']:g} s): kill -> running elsewhere median "
              f"{k['median_s']} s, max {k['max_s']} s over {len(k['kill_to_running_elsewhere_s'])}")
    for server, v in r["restarts"].items():
        print(f"{server} down {v['down_s']:g} s: back -> first successful shard "
              f"{v['back_to_first_successful_shard_s']} s; job {v['job_status']}")


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "faults.json")
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--leases", default="3,10", help="comma-separated lease_s values")
    parser.add_argument("--down-s", type=float, default=10.0)
    parser.add_argument("--quick", action="store_true", help="smoke run: 2 kills, lease 3 s")
    args = parser.parse_args(argv)
    if args.quick:
        return BenchConfig(args.out, kills=2, leases=(3.0,), down_s=5.0, quick=True)
    leases = tuple(float(v) for v in args.leases.split(","))
    return BenchConfig(args.out, args.kills, leases, args.down_s)


def main(argv: list[str] | None = None) -> int:
    return run_server_bench("faults", parse_args(argv), run, print_table)


if __name__ == "__main__":
    sys.exit(main())
