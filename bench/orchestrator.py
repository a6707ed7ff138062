"""The orchestrator alone: shard transitions per second through Celery + Postgres + MinIO on
the fan-out job (debug_fanout x shards -> debug_collect), 1 and then 2 workers, plus the floor
of what one transition must cost (its minimum database and broker round trips, measured from
this process in the same run). The backbone bench measures the same job among other things;
this one runs in about a minute. See bench/README.md."""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import psutil
from sqlalchemy import text

from bench._machine import machine_info
from bench._servers import ProcessGroup, run_server_bench
from bench.backbone import WEB_STACK, measure_orchestrator
from services.settings import Settings
from services.store import repo
from services.store.db import get_engine, session_scope
from services.store.objects import object_store_from_settings
from services.workers.runner import build_runtime
from tests.factories.video import make_video

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class OrchestratorConfig:
    out: Path
    shards: int = 200
    floor_iterations: int = 2000

    def __post_init__(self) -> None:
        if self.shards < 1 or self.floor_iterations < 1:
            raise ValueError("shards and floor_iterations must be at least 1")


def _timed(fn, n: int) -> float:
    """Mean milliseconds of n calls of fn (after 20 warm-up calls)."""
    for _ in range(20):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return round((time.perf_counter() - t0) / n * 1000, 3)


def measure_floor(settings: Settings, n: int) -> dict:
    """What the round trips a shard transition cannot avoid cost from one process, one at a
    time: a database transaction of one trivial statement (BEGIN / SELECT 1 / COMMIT), a
    one-row UPDATE ... RETURNING in its own transaction, and one Redis LPUSH + LPOP (about a
    Celery publish and its consumption)."""
    import redis

    engine = get_engine(settings.database_url)
    with engine.connect() as conn:
        conn.execute(text("CREATE TEMPORARY TABLE floor_probe (id int PRIMARY KEY, n int)"))
        conn.execute(text("INSERT INTO floor_probe VALUES (1, 0)"))
        conn.commit()

        def select_one() -> None:
            conn.execute(text("SELECT 1")).scalar()
            conn.commit()

        def update_returning() -> None:
            conn.execute(text("UPDATE floor_probe SET n = n + 1 WHERE id = 1 RETURNING n")).one()
            conn.commit()

        sql_ms = _timed(select_one, n)
        update_ms = _timed(update_returning, n)
    client = redis.Redis.from_url(settings.broker_url)
    key = f"bench-floor-{os.getpid()}"

    def push_pop() -> None:
        client.lpush(key, b"x" * 600)  # about the size of a run_shard message
        client.rpop(key)

    redis_ms = _timed(push_pop, n)
    client.delete(key)
    # The object store requests one shard of debug_fanout makes at the least: its put into
    # the attempt's staging, the listing of the staging, the promotion's copy (minio-py stats
    # the source first) and the staging's delete.
    store = object_store_from_settings(settings)
    base = f"bench-floor/{os.getpid()}"
    m = max(1, n // 10)
    store_ms = {
        "put_ms": _timed(lambda: store.put_bytes(f"{base}/a", b"7\n"), m),
        "list_ms": _timed(lambda: store.list(f"{base}/"), m),
        "copy_ms": _timed(lambda: store.copy(f"{base}/a", f"{base}/b"), m),
        "delete_ms": _timed(lambda: store.delete(f"{base}/b"), m),
    }
    store.delete_prefix(f"{base}/")
    store_ms["iterations"] = m
    return {
        "iterations": n,
        "sql_transaction_select_1_ms": sql_ms,
        "sql_update_returning_commit_ms": update_ms,
        "redis_push_pop_ms": redis_ms,
        "object_store": store_ms,
    }


def cpu_ms_per_task(block: dict) -> dict:
    """CPU milliseconds per task by role (cores x span / tasks): what a transition costs the
    machine, which the load of other processes changes less than tasks/s."""
    span, tasks = block["created_to_succeeded_s"], block["tasks"]
    roles = block["cpu"]["cpu_cores_by_role"]
    per = {role: round(cores * span / tasks * 1000, 2) for role, cores in roles.items()}
    per["total_ours"] = round(sum(v for k, v in per.items()), 2)
    return per


def run(config: OrchestratorConfig) -> dict:
    settings = Settings()
    rt = build_runtime(settings)
    rt.store.ensure_ready()
    with session_scope(settings.database_url) as s:
        tenant = repo.create_tenant(s, name=f"bench-orch-{os.getpid()}-{time.time_ns()}")
        tenant_id = tenant.id
    results: dict = {
        "benchmark": "orchestrator",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {
            **machine_info(WEB_STACK),
            "hostname": socket.gethostname(),
            "memory_gib": round(psutil.virtual_memory().total / 1024**3, 1),
        },
        "config": {**asdict(config), "out": str(config.out)},
        "notes": [
            "debug_fanout x shards -> debug_collect on queue tamp, Celery workers with a "
            "prefork pool of 1 each; tasks = shards + 1 transitions (claimed, run, completed); "
            "tasks_per_s = tasks / (job finished_at - created_at). Each worker count runs a "
            "small warm-up job first.",
            "floor: the unavoidable round trips of one transition, timed one at a time from "
            "the bench process against the same servers (object_store: the four requests a "
            "debug_fanout shard makes at the least).",
            "cpu_ms_per_task: CPU cores by role x span / tasks, in ms; total_ours sums the "
            "bench's own processes (not other_processes_cores).",
        ],
    }
    group_dir = Path(tempfile.mkdtemp(prefix="dream-bench-orch-"))
    group = ProcessGroup(group_dir)
    try:
        video = make_video(group_dir / "small.mp4", frames=30, size=(320, 240))
        results["floor"] = measure_floor(settings, config.floor_iterations)
        results["orchestrator"] = {
            "shards": config.shards,
            **measure_orchestrator(group, rt, tenant_id, video, config.shards),
        }
        for n in (1, 2):
            block = results["orchestrator"][f"workers_{n}"]
            block["cpu_ms_per_task"] = cpu_ms_per_task(block)
    finally:
        group.stop_all()
        for path in group_dir.glob("*.mp4"):
            path.unlink(missing_ok=True)
    results["logs_dir"] = str(group_dir)
    results["machine"]["load_average_at_end"] = os.getloadavg()
    return results


def print_table(r: dict) -> None:
    m, orch, floor = r["machine"], r["orchestrator"], r["floor"]
    rows = [
        ("machine", f"{m['cpu_count']} CPUs, Python {m['python']}, {r['timestamp']}"),
        (
            "load average",
            f"{[round(x, 2) for x in m['load_average_at_start']]} -> "
            f"{[round(x, 2) for x in m['load_average_at_end']]}",
        ),
        (
            "floor",
            f"SQL txn {floor['sql_transaction_select_1_ms']} ms, UPDATE RETURNING "
            f"txn {floor['sql_update_returning_commit_ms']} ms, Redis push+pop "
            f"{floor['redis_push_pop_ms']} ms; store "
            + ", ".join(f"{k} {v}" for k, v in floor["object_store"].items()),
        ),
    ]
    for n in (1, 2):
        x = orch[f"workers_{n}"]
        rows.append(
            (
                f"{n} worker(s)",
                f"{x['tasks']} tasks in {x['created_to_succeeded_s']:.2f}"
                f" s = {x['tasks_per_s']:.1f} tasks/s (in stage {x['mean_in_stage_ms']:.1f}"
                f" ms) {x['tasks_by_worker_pid']}; cores {x['cpu']['cpu_cores_by_role']},"
                f" other {x['cpu']['other_processes_cores']}",
            )
        )
        rows.append(("  CPU ms per task", str(x["cpu_ms_per_task"])))
    rows.append(("speedup 2 vs 1", f"{orch['speedup_2_vs_1']:.2f}x"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def parse_args(argv: list[str] | None = None) -> OrchestratorConfig:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "orchestrator.json")
    parser.add_argument("--shards", type=int, default=200)
    parser.add_argument("--floor-iterations", type=int, default=2000)
    args = parser.parse_args(argv)
    return OrchestratorConfig(args.out, args.shards, args.floor_iterations)


def main(argv: list[str] | None = None) -> int:
    return run_server_bench("orchestrator", parse_args(argv), run, print_table)


if __name__ == "__main__":
    sys.exit(main())
