"""Benchmarks of the service backbone against the real Postgres, Redis and MinIO in the
environment: upload throughput and API memory, job-status latency, orchestrator tasks/s. Each
number comes with a baseline measured in the same run; see bench/README.md."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import h11
import httpx
import numpy as np
import psutil
from sqlalchemy import select, text

from bench._machine import machine_info
from bench._servers import ProcessGroup, Started, run_server_bench
from services.core.dag import Queue
from services.reconstruction.frames import probe_video
from services.settings import Settings
from services.store import repo
from services.store.db import get_engine, session_scope
from services.store.models import Job, StageRun
from services.workers.runner import Runtime, build_runtime
from tests.factories.manifest import make_manifest
from tests.factories.video import make_video
from tests.integration.helpers import node, submit_dag

ROOT = Path(__file__).resolve().parents[1]
# What the machine block records the versions of: the servers' stack, not torch.
WEB_STACK = ("uvicorn", "starlette", "minio", "celery", "httpx")

MIB = 1024 * 1024
SAMPLE_INTERVAL_S = 0.02
TIMELINE_STEP_S = 0.25
TERMINAL = ("succeeded", "failed", "cancelled")
# What services/api/app.py logs when a request times out waiting for a database connection.
POOL_TIMEOUT_LOG = "database error: TimeoutError"
KEEPALIVE_REUSE_S = 4.0  # below uvicorn's default keep-alive timeout of 5 s


@dataclass(frozen=True)
class BenchConfig:
    """What to measure. upload_mib: size of the big upload in MiB; the scaling probe uploads
    a fifth of it; status_requests per endpoint at `concurrency` requests in flight;
    shards: debug_fanout shards of the orchestrator job (plus one debug_collect)."""

    out: Path
    upload_mib: int = 500
    status_requests: int = 2000
    concurrency: int = 200
    shards: int = 200
    quick: bool = False

    def __post_init__(self) -> None:
        for name in ("upload_mib", "status_requests", "concurrency", "shards"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")

    @property
    def probe_mib(self) -> int:
        return max(1, self.upload_mib // 5)


# --- the upload file -----------------------------------------------------------------------


def make_padded_mp4(path: Path, size_bytes: int, source: Path) -> dict:
    """Writes `source` (a small real MP4) followed by one top-level 'free' box (64-bit size)
    of zeros, so the file is exactly size_bytes and still valid ISO-BMFF: the API's sniff,
    box walk and PyAV probe accept it, and writing it costs no encoding."""
    head = source.read_bytes()
    pad = size_bytes - len(head)
    if pad < 16:
        raise ValueError(f"target size {size_bytes} is below the source video's {len(head)}")
    zeros = bytes(8 * MIB)
    with path.open("wb") as fh:
        fh.write(head)
        fh.write(struct.pack(">I4sQ", 1, b"free", pad))  # size=1: the 64-bit size follows
        left = pad - 16
        while left:
            n = min(left, len(zeros))
            fh.write(zeros[:n])
            left -= n
    probe = probe_video(path)  # the same check the API runs; fails here rather than at 422
    return {"bytes": path.stat().st_size, "video_bytes": len(head), "probe": probe.to_dict()}


# --- memory sampling -------------------------------------------------------------------------


class RssSampler:
    """Samples a process's resident set size (children included) every SAMPLE_INTERVAL_S in a
    thread, and the bytes of the API's spooled upload file(s) in `spool_dir` when given."""

    def __init__(self, pid: int, spool_dir: Path | None = None) -> None:
        self.process = psutil.Process(pid)
        self.spool_dir = spool_dir
        self.samples: list[tuple[float, int, int]] = []  # (seconds since start, rss, spooled)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="rss-sampler")
        self._t0 = 0.0

    def rss(self) -> int:
        total = self.process.memory_info().rss
        for child in self.process.children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess):
                total += child.memory_info().rss
        return total

    def _spooled(self) -> int:
        if self.spool_dir is None:
            return 0
        total = 0
        with contextlib.suppress(FileNotFoundError), os.scandir(self.spool_dir) as it:
            for entry in it:
                with contextlib.suppress(FileNotFoundError):
                    total += entry.stat().st_size
        return total

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.samples.append((time.perf_counter() - self._t0, self.rss(), self._spooled()))
            except psutil.NoSuchProcess:
                return
            self._stop.wait(SAMPLE_INTERVAL_S)

    def __enter__(self) -> RssSampler:
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def peak(self) -> int:
        return max(s[1] for s in self.samples)

    def timeline(self) -> list[list[float]]:
        """[seconds, rss MiB, spooled MiB] every TIMELINE_STEP_S (the max RSS of each step)."""
        out: list[list[float]] = []
        step_end, best = TIMELINE_STEP_S, None
        for t, rss, spooled in self.samples:
            if t > step_end and best is not None:
                out.append(best)
                best = None
                while t > step_end:
                    step_end += TIMELINE_STEP_S
            if best is None or rss / MIB > best[1]:
                best = [round(t, 2), round(rss / MIB, 1), round(spooled / MIB, 1)]
        if best is not None:
            out.append(best)
        return out


def steady_rss(sampler_pid: int, seconds: float = 0.5) -> int:
    """The largest RSS (children included) seen over `seconds` of an idle process."""
    with RssSampler(sampler_pid) as s:
        time.sleep(seconds)
    return s.peak


# --- 1. upload throughput and API memory ---------------------------------------------------


def direct_put(rt: Runtime, path: Path, key: str) -> dict:
    """The baseline: the same file put into MinIO through S3ObjectStore.put_file from this
    process (no HTTP hop to the API, no spooling), with this process's RSS around it."""
    size = path.stat().st_size
    before = steady_rss(os.getpid(), 0.2)
    with RssSampler(os.getpid()) as sampler:
        t0 = time.perf_counter()
        rt.store.put_file(key, path)
        seconds = time.perf_counter() - t0
    rt.store.delete(key)
    return {"seconds": round(seconds, 3), "mib_per_s": round(size / MIB / seconds, 1),
            "bench_process_rss_delta_mib": round((sampler.peak - before) / MIB, 1)}


def _post_video(client: httpx.Client, url: str, key: str, path: Path) -> httpx.Response:
    with path.open("rb") as fh:  # httpx streams a file object in 64 KiB chunks
        return client.post(url + "/v1/jobs", headers={"Authorization": f"Bearer {key}"},
                           files={"video": (path.name, fh, "video/mp4"),
                                  "manifest": ("manifest.json", json.dumps(make_manifest()),
                                               "application/json")})


def measure_upload(group: ProcessGroup, work: Path, label: str, path: Path, small: Path,
                   api_key: str, *, keep_running: bool = False) -> tuple[dict, tuple | None]:
    """One fresh API process: a tiny warm-up upload, then `path` uploaded while its RSS is
    sampled. Returns the measurements and, with keep_running, (process, url) for later use."""
    size = path.stat().st_size
    spool = work / f"spool-{label}"
    spool.mkdir()
    api, url = group.start_api(f"api-{label}", DREAM_MAX_UPLOAD_BYTES=str(size + 64 * MIB),
                               DREAM_UPLOAD_TMP_DIR=str(spool))
    job_ids: list[str] = []
    try:
        cold = steady_rss(api.process.pid)
        with httpx.Client(timeout=httpx.Timeout(60, read=900)) as client:
            warm = _post_video(client, url, api_key, small)
            warm.raise_for_status()
            job_ids.append(warm.json()["id"])
            baseline = steady_rss(api.process.pid)
            roles = {"api": [api.process.pid]}
            cpu0, sys0 = _cpu_seconds_by_role(roles), psutil.cpu_times()
            with RssSampler(api.process.pid, spool) as sampler:
                t0 = time.perf_counter()
                resp = _post_video(client, url, api_key, path)
                seconds = time.perf_counter() - t0
            cpu = _cpu_report(cpu0, _cpu_seconds_by_role(roles), sys0, psutil.cpu_times(),
                              seconds)
            if resp.status_code != 202:
                raise RuntimeError(f"upload answered {resp.status_code}: {resp.text[:500]}")
            job = resp.json()
            job_ids.append(job["id"])
        time.sleep(1.0)
        after = steady_rss(api.process.pid)
    except BaseException:
        group.stop(api)
        raise
    # The spool file reaches the full size when the body is in; after that the API probes,
    # puts the file into MinIO and writes the job rows.
    full = size - MIB
    received_at = next((t for t, _, sp in sampler.samples if sp >= full), None)
    receiving = [rss for t, rss, _ in sampler.samples if received_at is None or t <= received_at]
    storing = [rss for t, rss, _ in sampler.samples if received_at is not None and t > received_at]
    result = {
        "file_bytes": size,
        "file_mib": round(size / MIB, 1),
        "seconds": round(seconds, 3),
        "mib_per_s": round(size / MIB / seconds, 1),
        "receive_seconds": round(received_at, 3) if received_at is not None else None,
        "receive_mib_per_s": round(size / MIB / received_at, 1) if received_at else None,
        "rss_cold_mib": round(cold / MIB, 1),
        "rss_baseline_mib": round(baseline / MIB, 1),
        "rss_peak_mib": round(sampler.peak / MIB, 1),
        "rss_peak_minus_baseline_mib": round((sampler.peak - baseline) / MIB, 1),
        "rss_peak_while_receiving_minus_baseline_mib":
            round((max(receiving) - baseline) / MIB, 1) if receiving else None,
        "rss_peak_while_probing_and_storing_minus_baseline_mib":
            round((max(storing) - baseline) / MIB, 1) if storing else None,
        "rss_1s_after_response_mib": round(after / MIB, 1),
        "samples": len(sampler.samples),
        "cpu": cpu,
        "job_id": job["id"],
        "job_ids": job_ids,
        "timeline_s_rss_mib_spooled_mib": sampler.timeline(),
    }
    if keep_running:
        return result, (api, url)
    group.stop(api)
    return result, None


# --- 2. job-status latency -----------------------------------------------------------------


def _percentiles(latencies_s: list[float]) -> dict:
    ms = np.asarray(latencies_s) * 1000.0
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2),
            "p99_ms": round(float(np.percentile(ms, 99)), 2),
            "max_ms": round(float(ms.max()), 2),
            "mean_ms": round(float(ms.mean()), 2)}


async def _hammer_h11(url: str, headers: dict[str, str], total: int, concurrency: int) -> dict:
    """`concurrency` tasks, each on its own keep-alive connection, share `total` GETs of
    `url`; HTTP/1.1 framing by h11 over asyncio streams (a client cheap enough that the server,
    not the client, sets the numbers on a small machine). Each task's first request warms its
    connection and is not counted."""
    parsed = httpx.URL(url)
    host, port, target = parsed.host, parsed.port, parsed.raw_path.decode()
    request = [("Host", f"{host}:{port}"), *headers.items()]
    latencies: list[float] = []
    codes: Counter[str] = Counter()
    warmup_codes: Counter[str] = Counter()
    remaining = total

    async def get(conn, reader, writer) -> int:
        writer.write(conn.send(h11.Request(method="GET", target=target, headers=request))
                     + conn.send(h11.EndOfMessage()))
        status = 0
        while True:
            event = conn.next_event()
            if event is h11.NEED_DATA:
                conn.receive_data(await reader.read(65536))
            elif isinstance(event, h11.Response):
                status = event.status_code
            elif isinstance(event, h11.EndOfMessage):
                return status
            elif isinstance(event, h11.ConnectionClosed):
                raise ConnectionResetError("server closed the connection mid-response")

    async def connect():
        reader, writer = await asyncio.open_connection(host, port)
        return h11.Connection(h11.CLIENT), reader, writer

    async def one_task(ready: asyncio.Barrier) -> None:
        nonlocal remaining
        conn, reader, writer = await connect()
        warmup_codes[str(await get(conn, reader, writer))] += 1  # warm-up, not timed
        conn.start_next_cycle()
        idle_since = time.perf_counter()
        await ready.wait()
        while remaining > 0:
            remaining -= 1
            # uvicorn closes keep-alive connections idle for 5 s (waiting at the barrier
            # while slow warm-ups finish): reconnect first, as any client would.
            stale = time.perf_counter() - idle_since > KEEPALIVE_REUSE_S
            if conn is None or stale or conn.our_state is not h11.IDLE:
                writer.close()
                conn, reader, writer = await connect()
            t0 = time.perf_counter()
            try:
                codes[str(await get(conn, reader, writer))] += 1
            except (h11.ProtocolError, OSError) as exc:
                codes[type(exc).__name__] += 1
                conn = None
            latencies.append(time.perf_counter() - t0)
            idle_since = time.perf_counter()
            if conn is not None:
                try:
                    conn.start_next_cycle()
                except h11.ProtocolError:  # the server asked to close: reconnect
                    conn = None
        writer.close()

    async def run_all() -> float:
        ready = asyncio.Barrier(concurrency + 1)
        tasks = [asyncio.create_task(one_task(ready)) for _ in range(concurrency)]
        await ready.wait()
        t0 = time.perf_counter()
        await asyncio.gather(*tasks)
        return time.perf_counter() - t0

    wall = await run_all()
    return {"requests": len(latencies), "concurrency": concurrency, "status_codes": dict(codes),
            "warmup_status_codes": dict(warmup_codes),
            "seconds": round(wall, 3), "requests_per_s": round(len(latencies) / wall, 1),
            **_percentiles(latencies)}


async def _hammer_httpx(url: str, headers: dict[str, str], total: int, concurrency: int) -> dict:
    """The same load through one httpx.AsyncClient with `concurrency` pooled connections and
    `concurrency` tasks; one warm-up round (not counted) opens the connections first."""
    latencies: list[float] = []
    codes: Counter[str] = Counter()
    remaining = total
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(headers=headers, limits=limits,
                                 timeout=httpx.Timeout(120)) as client:
        warm = await asyncio.gather(*(client.get(url) for _ in range(concurrency)),
                                    return_exceptions=True)
        warmup_codes = Counter(str(r.status_code) if isinstance(r, httpx.Response)
                               else type(r).__name__ for r in warm)

        async def one_task() -> None:
            nonlocal remaining
            while remaining > 0:
                remaining -= 1
                t0 = time.perf_counter()
                try:
                    resp = await client.get(url)
                    codes[str(resp.status_code)] += 1
                except httpx.HTTPError as exc:
                    codes[type(exc).__name__] += 1
                latencies.append(time.perf_counter() - t0)

        t0 = time.perf_counter()
        await asyncio.gather(*(one_task() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    return {"requests": len(latencies), "concurrency": concurrency, "status_codes": dict(codes),
            "warmup_status_codes": dict(warmup_codes),
            "seconds": round(wall, 3), "requests_per_s": round(len(latencies) / wall, 1),
            **_percentiles(latencies)}


def _api_log_count(api: Started, needle: str) -> int:
    return api.tail(chars=1 << 30).count(needle)


def _with_cpu(hammer, api: Started, *args) -> dict:
    """Runs one load and adds the API's CPU time and the database-pool timeouts it logged
    (each answered 503) meanwhile."""
    roles = {"api": [api.process.pid]}
    timeouts0 = _api_log_count(api, POOL_TIMEOUT_LOG)
    cpu0, sys0, t0 = _cpu_seconds_by_role(roles), psutil.cpu_times(), time.perf_counter()
    result = asyncio.run(hammer(*args))
    cpu = _cpu_report(cpu0, _cpu_seconds_by_role(roles), sys0, psutil.cpu_times(),
                      time.perf_counter() - t0)
    cpu["api_cpu_ms_per_request"] = round(
        cpu["cpu_s_by_role"].get("api", 0.0) / result["requests"] * 1000, 2)
    result["api_db_pool_timeouts_logged"] = _api_log_count(api, POOL_TIMEOUT_LOG) - timeouts0
    return {**result, "cpu": cpu}


# The job whose status is measured: this many debug_fanout shards (+ one debug_collect) on a
# queue no benchmark worker consumes, so it stays queued with ~100 stage rows.
STATUS_JOB_SHARDS = 100
STATUS_JOB_QUEUE = Queue.RENDER


def submit_status_job(rt: Runtime, tenant_id: str, video: Path, shards: int) -> str:
    dag = [node("debug_fanout", shards=shards, queue=STATUS_JOB_QUEUE),
           node("debug_collect", after=("debug_fanout",), queue=STATUS_JOB_QUEUE)]
    return submit_dag(rt, tenant_id, video, dag)


def direct_sql_read(rt: Runtime, job_id: str, repeats: int = 300) -> dict:
    """The baseline: the job row and its stage rows read with one SQLAlchemy Core query each
    from this process, one at a time (no HTTP, no report building)."""
    latencies = []
    engine = get_engine(rt.settings.database_url)
    job_q = select(Job.__table__).where(Job.__table__.c.id == job_id)
    stages = StageRun.__table__
    rows_q = select(stages).where(stages.c.job_id == job_id).order_by(stages.c.id)
    with engine.connect() as conn:
        for _ in range(repeats):
            t0 = time.perf_counter()
            conn.execute(job_q).all()
            rows = conn.execute(rows_q).all()
            latencies.append(time.perf_counter() - t0)
            conn.rollback()
    return {"requests": repeats, "concurrency": 1, "stage_rows": len(rows),
            **_percentiles(latencies)}


def measure_status_latency(api: Started, url: str, api_key: str, job_id: str, total: int,
                           concurrency: int, rt: Runtime | None = None) -> dict:
    headers = {"Authorization": f"Bearer {api_key}"}
    job = httpx.get(f"{url}/v1/jobs/{job_id}", headers=headers, timeout=30)
    job.raise_for_status()
    etag = job.headers.get("etag")
    out: dict = {"job_stage_rows": len(job.json()["stages"]),
                 "job_response_bytes": len(job.content),
                 "etag": etag,
                 "client": "h11 over asyncio streams, one keep-alive connection per task"}
    for client, hammer in (("h11", _hammer_h11), ("httpx_shared_pool", _hammer_httpx)):
        healthz = _with_cpu(hammer, api, url + "/healthz", {}, total, concurrency)
        status = _with_cpu(hammer, api, f"{url}/v1/jobs/{job_id}", headers, total,
                           concurrency)
        result = {"healthz": healthz, "job_status": status,
                  "p50_ratio": round(status["p50_ms"] / healthz["p50_ms"], 2),
                  "p99_ratio": round(status["p99_ms"] / healthz["p99_ms"], 2)}
        if client == "h11":
            result["job_list"] = _with_cpu(hammer, api, f"{url}/v1/jobs?limit=50", headers,
                                           total, concurrency)
            if etag:  # a watcher that revalidates: 304 while nothing changed
                result["job_status_if_none_match"] = _with_cpu(
                    hammer, api, f"{url}/v1/jobs/{job_id}", {**headers, "If-None-Match": etag},
                    total, concurrency)
            out.update(result)
        else:
            out[client] = result
    if rt is not None:
        out["direct_sql"] = direct_sql_read(rt, job_id)
    serial = min(total, 300)  # unloaded: one request at a time
    out["serial_h11"] = {
        "healthz": _with_cpu(_hammer_h11, api, url + "/healthz", {}, serial, 1),
        "job_status": _with_cpu(_hammer_h11, api, f"{url}/v1/jobs/{job_id}", headers,
                                serial, 1)}
    return out


# --- 3. orchestrator throughput ------------------------------------------------------------


def wait_for_workers(names: list[str], timeout_s: float = 90.0) -> None:
    """Until every node in `names` answers a Celery control ping."""
    from services.workers.celery_app import get_celery

    app = get_celery()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = app.control.ping(destination=names, timeout=1.0) or []
        seen = {name for reply in replies for name in reply}
        if set(names) <= seen:
            return
    raise RuntimeError(f"workers {names} did not answer a ping in {timeout_s}s")


def _cpu_seconds_by_role(started: dict[str, list[int]]) -> dict[int, tuple[str, float]]:
    """pid -> (role, user+system CPU seconds) of the processes this benchmark exercises:
    `started` maps a role to the root pids of processes it started (children included); the
    servers are recognised by process name."""
    ours: dict[int, str] = {}
    for role, pids in started.items():
        for pid in pids:
            with contextlib.suppress(psutil.NoSuchProcess):
                proc = psutil.Process(pid)
                for p in (proc, *proc.children(recursive=True)):
                    ours[p.pid] = role
    out: dict[int, tuple[str, float]] = {}
    for proc in psutil.process_iter(["name"]):
        name = proc.info["name"] or ""
        if proc.pid in ours:
            role = ours[proc.pid]
        elif proc.pid == os.getpid():
            role = "bench"
        elif name.startswith(("postgres", "postmaster")):
            role = "postgres"
        elif name.startswith("redis"):
            role = "redis"
        elif name.startswith("minio"):
            role = "minio"
        else:
            continue
        with contextlib.suppress(psutil.Error):
            t = proc.cpu_times()
            out[proc.pid] = (role, t.user + t.system)
    return out


def _cpu_report(before: dict, after: dict, sys0, sys1, seconds: float) -> dict:
    by_role: Counter[str] = Counter()
    for pid, (role, cpu) in after.items():
        by_role[role] += cpu - before.get(pid, (role, 0.0))[1]
    total = sum(sys1) - sum(sys0)
    idle = (sys1.idle + getattr(sys1, "iowait", 0.0)) - (sys0.idle + getattr(sys0, "iowait", 0.0))
    busy = 1 - idle / total if total > 0 else 0.0
    cores = {k: round(v / seconds, 2) for k, v in sorted(by_role.items())}
    # What nothing of this benchmark used: other processes sharing the machine.
    other = busy * (psutil.cpu_count() or 1) - sum(by_role.values()) / seconds
    return {"machine_busy_fraction": round(busy, 3),
            "cpu_s_by_role": {k: round(v, 2) for k, v in sorted(by_role.items())},
            "cpu_cores_by_role": cores,
            "other_processes_cores": round(max(other, 0.0), 2)}


class PgLockSampler:
    """Counts, every SAMPLE_INTERVAL_S, the database's backends that wait on a lock (the job
    row that advance_job locks, mostly) and those running a statement."""

    QUERY = text(
        "SELECT count(*) FILTER (WHERE wait_event_type = 'Lock'), "
        "count(*) FILTER (WHERE state = 'active') FROM pg_stat_activity "
        "WHERE datname = current_database() AND pid <> pg_backend_pid()")

    def __init__(self, url: str) -> None:
        self.url = url
        self.samples: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="pg-lock-sampler")

    def _run(self) -> None:
        with get_engine(self.url).connect() as conn:
            while not self._stop.is_set():
                waiting, active = conn.execute(self.QUERY).one()
                conn.rollback()  # a fresh snapshot of pg_stat_activity next time
                self.samples.append((int(waiting), int(active)))
                self._stop.wait(SAMPLE_INTERVAL_S)

    def __enter__(self) -> PgLockSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def report(self) -> dict:
        n = len(self.samples) or 1
        return {"samples": len(self.samples),
                "mean_backends_waiting_on_lock": round(sum(w for w, _ in self.samples) / n, 2),
                "fraction_of_samples_with_a_lock_wait":
                    round(sum(1 for w, _ in self.samples if w) / n, 3),
                "mean_backends_active": round(sum(a for _, a in self.samples) / n, 2)}


def run_fanout_job(rt: Runtime, tenant_id: str, video: Path, shards: int,
                   worker_pids: list[int] = (), timeout_s: float = 900.0) -> dict:
    """Submits debug_fanout x shards -> debug_collect and waits for the job to finish; with
    worker_pids, also reports where the machine's CPU time went meanwhile."""
    dag = [node("debug_fanout", shards=shards), node("debug_collect", after=("debug_fanout",))]
    roles = {"workers": list(worker_pids)}
    cpu0, sys0 = _cpu_seconds_by_role(roles), psutil.cpu_times()
    t0 = time.perf_counter()
    with PgLockSampler(rt.settings.database_url) as locks:
        job_id = submit_dag(rt, tenant_id, video, dag)
        deadline = time.monotonic() + timeout_s
        while True:
            with rt.session() as s:
                job = s.get(Job, job_id)
                if job.status in TERMINAL:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(f"job {job_id} still {job.status} after {timeout_s}s")
            time.sleep(0.05)
    wall = time.perf_counter() - t0
    cpu = _cpu_report(cpu0, _cpu_seconds_by_role(roles), sys0, psutil.cpu_times(), wall)
    with rt.session() as s:
        rows = s.scalars(select(StageRun).where(StageRun.job_id == job_id)).all()
        by_worker = Counter((r.worker_id or "?").split(":")[-1] for r in rows)
        in_stage = sum(r.wall_s or 0.0 for r in rows)
        attempts = sum(r.attempts for r in rows)
    if job.status != "succeeded":
        raise RuntimeError(f"orchestrator job {job_id} {job.status}: {job.error}")
    tasks = shards + 1
    span = (job.finished_at - job.created_at).total_seconds()
    return {"job_id": job_id, "tasks": tasks, "attempts": attempts,
            "created_to_succeeded_s": round(span, 3),
            "tasks_per_s": round(tasks / span, 1),
            "wall_including_submit_s": round(wall, 3),
            "mean_in_stage_ms": round(in_stage / tasks * 1000, 2),
            "mean_per_task_ms": round(span / tasks * 1000, 2),
            "tasks_by_worker_pid": dict(by_worker), "cpu": cpu,
            "postgres_locks": locks.report()}


def measure_orchestrator(group: ProcessGroup, rt: Runtime, tenant_id: str, video: Path,
                         shards: int) -> dict:
    host = socket.gethostname()
    started = []
    results = {}
    try:
        for n in (1, 2):
            while len(started) < n:
                name = f"bench-w{len(started) + 1}"
                started.append(group.start_worker(name, "tamp"))
            wait_for_workers([f"bench-w{i + 1}@{host}" for i in range(n)])
            run_fanout_job(rt, tenant_id, video, 4 * n)  # warm the pool children
            results[f"workers_{n}"] = run_fanout_job(rt, tenant_id, video, shards,
                                                     [w.process.pid for w in started])
    finally:
        for w in started:
            group.stop(w)
    results["speedup_2_vs_1"] = round(results["workers_2"]["tasks_per_s"]
                                      / results["workers_1"]["tasks_per_s"], 2)
    return results


# --- the run -------------------------------------------------------------------------------


def _cleanup_uploads(rt: Runtime, job_ids: list[str]) -> None:
    """Cancels the upload jobs (nothing should ingest a padded file later) and deletes their
    objects; best effort, the servers are usually throw-away."""
    from services.workers import orchestrator

    for job_id in job_ids:
        try:
            with rt.session() as s:
                job = s.get(Job, job_id)
                if job is None:
                    continue
                orchestrator.cancel_job(s, job=job)
                key = job.upload_key
            rt.store.delete(key)
        except Exception as exc:  # cleanup must not hide the results
            print(f"cleanup of job {job_id} failed: {exc}", file=sys.stderr)


def run(config: BenchConfig) -> dict:
    settings = Settings()
    rt = build_runtime(settings)
    rt.store.ensure_ready()
    with session_scope(settings.database_url) as s:
        tenant = repo.create_tenant(s, name=f"bench-{os.getpid()}-{time.time_ns()}")
        _, api_key = repo.create_api_key(s, tenant_id=tenant.id, label="bench")
        tenant_id = tenant.id

    results: dict = {
        "benchmark": "backbone",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine_info(WEB_STACK), "hostname": socket.gethostname(),
                    "memory_gib": round(psutil.virtual_memory().total / 1024**3, 1)},
        "config": {**asdict(config), "out": str(config.out)},
        "notes": [
            "MiB = 2**20 bytes; mib_per_s = file MiB / seconds.",
            "Upload file: a real 1 s 320x240 H.264 MP4 (tests/factories/video.make_video) "
            "followed by one top-level ISO-BMFF 'free' box with a 64-bit size, filled with "
            "zeros up to the target size. It is valid ISO-BMFF: the API's sniff, its box walk "
            "(_iso_bmff_damage) and the PyAV probe accept it (checked with probe_video before "
            "uploading) and it costs no encoding time. The API still streams, hashes, spools "
            "and stores every byte.",
            "Upload seconds: POST start to the 202 response (body receive + spool + probe + put "
            "into MinIO + job rows). receive_seconds: until the API's spool file held the "
            "whole video (from the 20 ms samples).",
            "Upload RSS: the API process (children included) sampled every 20 ms; baseline = "
            "the idle RSS after a tiny warm-up upload on the same fresh process. A second, "
            "fresh API process uploads a fifth of the size (scaling probe): when memory is "
            "flat, both peak-minus-baseline numbers are about equal.",
            "Upload baseline: the same file put into MinIO with S3ObjectStore.put_file from "
            "the benchmark process (before and after the API upload); ratio = API MiB/s / "
            "direct MiB/s.",
            "Status job: debug_fanout x 100 + debug_collect on a queue no bench worker "
            "consumes (queued, ~100 stage rows); job_status_if_none_match sends the ETag of "
            "its first GET (304 while unchanged); job_list is GET /v1/jobs?limit=50; "
            "direct_sql reads the job row and its stage rows with SQLAlchemy Core from the "
            "bench process one at a time (no HTTP, no report).",
            "Status latency: client and server share this machine's CPUs; /healthz through the "
            "same client at the same concurrency is the framework + client floor. The main "
            "client is h11 over asyncio streams (one keep-alive connection per task, ~0.1 ms "
            "CPU per request); httpx_shared_pool repeats the load through one "
            "httpx.AsyncClient, whose pool is itself the bottleneck at 200 connections "
            "(encode/httpx#3215). api_db_pool_timeouts_logged counts the API's 'database "
            "error: TimeoutError' log lines (each a 503 after pool_timeout=10 s).",
            "cpu.other_processes_cores: CPU used by processes that are not part of this "
            "benchmark (the machine may be shared); compare runs only where it is small.",
            "Orchestrator: debug_fanout x shards -> debug_collect on queue tamp, Celery "
            "workers with a prefork pool of 1 each; tasks = shards + 1; seconds from the "
            "job row's created_at to its finished_at. Each worker count runs a small warm-up "
            "job first.",
        ],
    }
    group_dir = Path(tempfile.mkdtemp(prefix="dream-bench-"))
    group = ProcessGroup(group_dir)
    upload_jobs: list[str] = []
    try:
        small = make_video(group_dir / "small.mp4", frames=30, size=(320, 240))
        big = group_dir / "big.mp4"
        probe_file = group_dir / "probe.mp4"
        file_info = make_padded_mp4(big, config.upload_mib * MIB, small)
        make_padded_mp4(probe_file, config.probe_mib * MIB, small)
        print(f"upload file: {file_info['bytes'] / MIB:.0f} MiB, probe {file_info['probe']}",
              flush=True)

        direct_before = direct_put(rt, big, f"bench/{tenant_id}/direct-before")
        probe_result, _ = measure_upload(group, group_dir, "probe", probe_file, small, api_key)
        upload_jobs += probe_result.pop("job_ids")
        main_result, kept = measure_upload(group, group_dir, "main", big, small, api_key,
                                           keep_running=True)
        upload_jobs += main_result.pop("job_ids")
        direct_after = direct_put(rt, big, f"bench/{tenant_id}/direct-after")
        direct_mib_s = (direct_before["mib_per_s"] + direct_after["mib_per_s"]) / 2
        growth = (main_result["rss_peak_minus_baseline_mib"]
                  - probe_result["rss_peak_minus_baseline_mib"])
        results["upload"] = {
            "file": file_info,
            "api": main_result,
            "scaling_probe": probe_result,
            "direct_minio_put": {"before": direct_before, "after": direct_after,
                                 "mean_mib_per_s": round(direct_mib_s, 1)},
            "api_vs_direct_ratio": round(main_result["mib_per_s"] / direct_mib_s, 3),
            "peak_delta_growth_mib": round(growth, 1),
            "peak_delta_growth_mib_per_100mib": round(
                growth / ((main_result["file_mib"] - probe_result["file_mib"]) / 100), 1),
        }
        print("upload done", flush=True)

        api, url = kept
        status_job = submit_status_job(rt, tenant_id, small, STATUS_JOB_SHARDS)
        upload_jobs.append(status_job)  # cancelled at the end like the upload jobs
        results["status_latency"] = measure_status_latency(
            api, url, api_key, status_job, config.status_requests, config.concurrency, rt)
        group.stop(api)
        print("status latency done", flush=True)

        results["orchestrator"] = {"shards": config.shards, **measure_orchestrator(
            group, rt, tenant_id, small, config.shards)}
        print("orchestrator done", flush=True)
    finally:
        group.stop_all()
        _cleanup_uploads(rt, upload_jobs)
        for path in group_dir.glob("*.mp4"):
            path.unlink(missing_ok=True)
    results["logs_dir"] = str(group_dir)
    results["machine"]["load_average_at_end"] = os.getloadavg()
    return results


def print_table(r: dict) -> None:
    up, lat, orch = r["upload"], r["status_latency"], r["orchestrator"]
    api, probe = up["api"], up["scaling_probe"]
    m = r["machine"]
    rows = [
        ("machine", f"{m['cpu_count']} CPUs, Python {m['python']}, {r['timestamp']}"),
        ("upload", f"{api['file_mib']:.0f} MiB in {api['seconds']:.2f} s = "
                   f"{api['mib_per_s']:.1f} MiB/s (receive only "
                   f"{api['receive_mib_per_s']} MiB/s)"),
        ("  CPU", f"API {api['cpu']['cpu_cores_by_role'].get('api', 0)} cores, bench "
                  f"{api['cpu']['cpu_cores_by_role'].get('bench', 0)}, minio "
                  f"{api['cpu']['cpu_cores_by_role'].get('minio', 0)}, other processes "
                  f"{api['cpu']['other_processes_cores']}"),
        ("  direct MinIO put", f"{up['direct_minio_put']['mean_mib_per_s']:.1f} MiB/s; "
                               f"API / direct = {up['api_vs_direct_ratio']:.2f}"),
        ("  API RSS", f"baseline {api['rss_baseline_mib']:.0f} MiB, peak "
                      f"{api['rss_peak_mib']:.0f} MiB, +{api['rss_peak_minus_baseline_mib']:.1f}"
                      f" MiB (receiving +{api['rss_peak_while_receiving_minus_baseline_mib']},"
                      f" probe+store +"
                      f"{api['rss_peak_while_probing_and_storing_minus_baseline_mib']})"),
        ("  scaling probe", f"{probe['file_mib']:.0f} MiB: +"
                            f"{probe['rss_peak_minus_baseline_mib']:.1f} MiB; growth "
                            f"{up['peak_delta_growth_mib_per_100mib']} MiB per 100 MiB"),
    ]
    for client, block in (("h11", lat), ("httpx pool", lat["httpx_shared_pool"]),
                          ("h11, 1 at a time", lat["serial_h11"])):
        for name in ("healthz", "job_status", "job_status_if_none_match", "job_list"):
            if name not in block:
                continue
            x = block[name]
            rows.append((f"GET {name} ({client})",
                         f"p50 {x['p50_ms']:.1f}  p95 {x['p95_ms']:.1f}  p99 {x['p99_ms']:.1f}  "
                         f"max {x['max_ms']:.1f} ms  {x['requests_per_s']:.0f} req/s  "
                         f"{x['status_codes']} pool timeouts "
                         f"{x['api_db_pool_timeouts_logged']}  API "
                         f"{x['cpu']['api_cpu_ms_per_request']} ms "
                         f"CPU/req, {x['cpu']['cpu_cores_by_role'].get('api', 0)} cores; "
                         f"others {x['cpu']['other_processes_cores']}"))
    if "direct_sql" in lat:
        x = lat["direct_sql"]
        rows.append(("direct SQL read, 1 at a time", f"p50 {x['p50_ms']:.2f}  p99 "
                     f"{x['p99_ms']:.2f} ms ({x['stage_rows']} stage rows)"))
    m = r["machine"]
    rows.append(("load average", f"{[round(x, 2) for x in m['load_average_at_start']]} -> "
                                 f"{[round(x, 2) for x in m['load_average_at_end']]}"))
    for n in (1, 2):
        x = orch[f"workers_{n}"]
        rows.append((f"orchestrator {n} worker", f"{x['tasks']} tasks in "
                     f"{x['created_to_succeeded_s']:.2f} s = {x['tasks_per_s']:.1f} tasks/s "
                     f"(in stage {x['mean_in_stage_ms']:.1f} ms of {x['mean_per_task_ms']:.1f}"
                     f" ms/task) {x['tasks_by_worker_pid']}"))
        lk = x["postgres_locks"]
        share = lk["fraction_of_samples_with_a_lock_wait"]
        rows.append(("  Postgres", f"{lk['mean_backends_waiting_on_lock']} backends waiting on a "
                                   f"lock on average ({share:.0%} of samples), "
                                   f"{lk['mean_backends_active']} active"))
        rows.append(("  CPU", f"machine busy {x['cpu']['machine_busy_fraction']:.0%}, cores "
                              f"{x['cpu']['cpu_cores_by_role']}, other processes "
                              f"{x['cpu']['other_processes_cores']}"))
    rows.append(("  speedup 2 vs 1", f"{orch['speedup_2_vs_1']:.2f}x"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "backbone.json")
    parser.add_argument("--upload-mb", type=int, default=500, help="upload size, MiB")
    parser.add_argument("--status-requests", type=int, default=2000)
    parser.add_argument("--concurrency", type=int, default=200)
    parser.add_argument("--shards", type=int, default=200)
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 20 MiB, 200 requests at 50, 20 shards")
    args = parser.parse_args(argv)
    if args.quick:
        return BenchConfig(args.out, upload_mib=20, status_requests=200, concurrency=50,
                           shards=20, quick=True)
    return BenchConfig(args.out, args.upload_mb, args.status_requests, args.concurrency,
                       args.shards)


def main(argv: list[str] | None = None) -> int:
    return run_server_bench("backbone", parse_args(argv), run, print_table)


if __name__ == "__main__":
    sys.exit(main())
