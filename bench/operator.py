"""Benchmark of the operator dashboard (/ui) under 50 concurrent viewers of a running job: the
job page's latency and the delay from a shard's state change committing to its SSE `update`
reaching each viewer, with the 1-viewer page and the JSON job status as in-run baselines."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import json
import os
import pstats
import re
import secrets
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h11
import httpx
import numpy as np
import psutil
from fastapi import HTTPException
from sqlalchemy import event, select

from bench._machine import machine_info
from bench._servers import ProcessGroup, Started, run_server_bench
from bench.backbone import (
    _cpu_report,
    _cpu_seconds_by_role,
    _hammer_h11,
    _percentiles,
    _with_cpu,
)
from services.api.dashboard import routes
from services.api.dashboard.session import SESSION_COOKIE
from services.api.routers import jobs as jobs_api
from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.settings import Settings
from services.store import repo
from services.store.db import get_engine
from services.store.models import StageRun
from services.workers import orchestrator
from services.workers.job_report import job_public
from services.workers.runner import Runtime, build_runtime
from services.workers.submission import UploadedVideo, submit_job
from tests.factories.manifest import make_manifest
from tests.factories.video import make_video

ROOT = Path(__file__).resolve().parents[1]
WEB_STACK = ("uvicorn", "starlette", "jinja2", "minio", "httpx")
DEBUG_STAGES = ("debug_sleep", "debug_fanout", "debug_collect")
CSRF_FIELD = re.compile(r'name="csrf_token" value="([^"]+)"')
PAGE_DIGEST = re.compile(r'data-digest="([0-9a-f]+)"')
SEED = 15  # the jittered gaps between state changes


@dataclass(frozen=True)
class BenchConfig:
    """What to measure. viewers: concurrent viewers (page requests in flight, open event
    streams); page_requests per loaded measurement, serial_requests for the 1-viewer baseline;
    shards: debug_fanout shards of the running job (between one debug_sleep and one
    debug_collect); gap_s: the bench waits uniformly gap_s[0]..gap_s[1] seconds between two
    state changes it commits, so that every change is its own `update`."""

    out: Path
    viewers: int = 50
    page_requests: int = 1000
    serial_requests: int = 200
    shards: int = 16
    gap_s: tuple[float, float] = (1.0, 1.6)
    profile_reps: int = 100
    quick: bool = False

    def __post_init__(self) -> None:
        for name in ("viewers", "page_requests", "serial_requests", "shards", "profile_reps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        lo, hi = self.gap_s
        if not 0 < lo <= hi:
            raise ValueError("gap_s must be 0 < low <= high")
        if lo <= routes.EVENTS_POLL_S:
            raise ValueError(f"gap_s must exceed the streams' poll ({routes.EVENTS_POLL_S} s)")


# --- the running job and the viewers' sessions ---------------------------------------------


def submit_running_job(rt: Runtime, tenant_id: str, video: Path, shards: int) -> str:
    """debug_sleep -> debug_fanout x shards -> debug_collect, with nothing enqueued: the bench
    holds every shard itself. Its one root shard is claimed, so the job is `running`."""
    dag = [DagNode("debug_sleep", Queue.TAMP, (), 1),
           DagNode("debug_fanout", Queue.TAMP, ("debug_sleep",), shards),
           DagNode("debug_collect", Queue.TAMP, ("debug_fanout",), 1)]
    result = submit_job(rt, tenant_id=tenant_id, manifest=parse_manifest(make_manifest()),
                        video=UploadedVideo.from_path(video), enqueue=lambda refs: None, dag=dag)
    driver = ShardDriver(rt, result.job_id)
    driver.claim("debug_sleep", 0)
    return result.job_id


class ShardDriver:
    """Moves the job's shards through the orchestrator on the real database, as a worker
    would (claim, then complete), and records when each change committed."""

    def __init__(self, rt: Runtime, job_id: str) -> None:
        self.rt = rt
        self.job_id = job_id
        self.worker_id = orchestrator.worker_identity()

    def _row(self, stage: str, shard: int) -> tuple[int, int]:
        """(stage_run id, attempts so far) of one shard."""
        with self.rt.session() as s:
            return tuple(s.execute(select(StageRun.id, StageRun.attempts).where(
                StageRun.job_id == self.job_id, StageRun.stage == stage,
                StageRun.shard == shard)).one())

    def claim(self, stage: str, shard: int) -> float:
        """Claims a QUEUED shard (-> running); returns perf_counter() just after the commit."""
        row_id, _ = self._row(stage, shard)
        with self.rt.session() as s:
            claim = orchestrator.claim_shard(s, stage_run_id=row_id, worker_id=self.worker_id,
                                             lease_s=3600, max_deliveries=3)
        committed = time.perf_counter()
        if claim.outcome != "run":
            raise RuntimeError(f"{stage}[{shard}] not claimed: {claim.reason}")
        return committed

    def complete(self, stage: str, shard: int) -> float:
        """Completes a shard this driver claimed (-> succeeded, successors queued, the job
        succeeded after the last); returns perf_counter() just after the commit."""
        row_id, attempt = self._row(stage, shard)
        with self.rt.session() as s:
            orchestrator.complete_shard(
                s, stage_run_id=row_id, worker_id=self.worker_id, attempt=attempt,
                artifacts=[], metrics={"bench": True}, costs=[], wall_s=0.01, cpu_s=0.01,
                available=frozenset(DEBUG_STAGES))
        return time.perf_counter()

    def digest(self) -> str:
        """What the event stream's digest is for the job as committed now."""
        with self.rt.session() as s:
            job = repo.get_job(s, tenant_id=None, job_id=self.job_id)
            return routes._live_digest(job_public(job, []))

    def changes(self, shards: int) -> list[tuple[str, Callable[[], float]]]:
        """The rest of the job, one committed state change each, starting with debug_sleep
        running: 1 + 2 x shards + 2 changes; the last one succeeds the job."""
        steps: list[tuple[str, Callable[[], float]]] = [
            ("complete debug_sleep[0]", lambda: self.complete("debug_sleep", 0))]
        for k in range(shards):
            steps.append((f"claim debug_fanout[{k}]",
                          lambda k=k: self.claim("debug_fanout", k)))
            steps.append((f"complete debug_fanout[{k}]",
                          lambda k=k: self.complete("debug_fanout", k)))
        steps.append(("claim debug_collect[0]", lambda: self.claim("debug_collect", 0)))
        steps.append(("complete debug_collect[0] (job succeeded)",
                      lambda: self.complete("debug_collect", 0)))
        return steps


def sign_in(url: str, api_key: str) -> str:
    """Signs in the way the browser does (the sign-in form's CSRF double-submit cookie, then
    POST /ui/login); returns the session cookie's value."""
    with httpx.Client(base_url=url, timeout=30) as client:
        form = client.get("/ui")
        form.raise_for_status()
        token = CSRF_FIELD.search(form.text).group(1)
        response = client.post("/ui/login", data={"api_key": api_key, "csrf_token": token})
        if response.status_code != 303 or SESSION_COOKIE not in response.cookies:
            raise RuntimeError(f"sign-in answered {response.status_code}: {response.text[:300]}")
        return response.cookies[SESSION_COOKIE]


def check_page(url: str, job_id: str, cookie: str) -> dict:
    """One GET of the job page: it must be the page itself (a 303 to sign-in would be fast and
    wrong); returns its size and the live sections' digest."""
    page = httpx.get(f"{url}/ui/jobs/{job_id}", headers={"Cookie": f"{SESSION_COOKIE}={cookie}"},
                     timeout=30, follow_redirects=False)
    if page.status_code != 200 or 'id="dag"' not in page.text:
        raise RuntimeError(f"job page answered {page.status_code}: {page.text[:300]}")
    return {"bytes": len(page.content), "digest": PAGE_DIGEST.search(page.text).group(1)}


# --- event streams ---------------------------------------------------------------------------


@dataclass
class ViewerLog:
    """What one viewer's event stream received: (perf_counter at arrival, digest) per
    `update`, the arrival of `done`, and the page fetched once after `done`, as the browser's
    script does."""

    status: int = 0
    updates: list[tuple[float, str]] = field(default_factory=list)
    update_bytes: list[int] = field(default_factory=list)
    done_at: float | None = None
    final_page_s: float | None = None
    final_page_status: int = 0
    error: str | None = None


async def _h11_get_once(host: str, port: int, target: str, headers: list) -> tuple[int, float]:
    """One GET on a fresh connection: (status, seconds to the end of the body)."""
    t0 = time.perf_counter()
    reader, writer = await asyncio.open_connection(host, port)
    conn = h11.Connection(h11.CLIENT)
    writer.write(conn.send(h11.Request(method="GET", target=target, headers=headers))
                 + conn.send(h11.EndOfMessage()))
    status = 0
    try:
        while True:
            event = conn.next_event()
            if event is h11.NEED_DATA:
                conn.receive_data(await reader.read(65536))
            elif isinstance(event, h11.Response):
                status = event.status_code
            elif isinstance(event, h11.EndOfMessage | h11.ConnectionClosed):
                return status, time.perf_counter() - t0
    finally:
        writer.close()


async def _watch(host: str, port: int, job_id: str, cookie: str, since: str, log: ViewerLog,
                 opened: Callable[[], None]) -> None:
    """One viewer: GET /ui/jobs/{id}/events?since=<page digest> (what dashboard.js opens),
    parsed with h11 over an asyncio stream; each event is stamped with the time the chunk that
    completed it was read."""
    headers = [("Host", f"{host}:{port}"), ("Cookie", f"{SESSION_COOKIE}={cookie}"),
               ("Accept", "text/event-stream")]
    reader, writer = await asyncio.open_connection(host, port)
    conn = h11.Connection(h11.CLIENT)
    writer.write(conn.send(h11.Request(method="GET", target=f"/ui/jobs/{job_id}/events?since="
                                       f"{since}", headers=headers))
                 + conn.send(h11.EndOfMessage()))
    buffer, read_at, is_open = b"", 0.0, False
    try:
        while True:
            event = conn.next_event()
            if event is h11.NEED_DATA:
                data = await reader.read(1 << 20)
                read_at = time.perf_counter()
                conn.receive_data(data)
                continue
            if isinstance(event, h11.Response):
                log.status = event.status_code
                if event.status_code != 200:
                    log.error = f"events answered {event.status_code}"
                    opened()
                    return
            elif isinstance(event, h11.Data):
                buffer += bytes(event.data)
                while b"\n\n" in buffer:
                    block, buffer = buffer.split(b"\n\n", 1)
                    if not is_open:  # the first block ("retry: 2000"): the stream is live
                        is_open = True
                        opened()
                    fields = dict(line.split(": ", 1) for line in block.decode().split("\n")
                                  if ": " in line and not line.startswith(":"))
                    if fields.get("event") == "update":
                        log.updates.append((read_at, json.loads(fields["data"])["digest"]))
                        log.update_bytes.append(len(block))
                    elif fields.get("event") == "done":
                        log.done_at = read_at
                    elif fields.get("event") == "gone":
                        log.error = "gone: the session ended"
            elif isinstance(event, h11.EndOfMessage | h11.ConnectionClosed):
                break
    except (OSError, h11.ProtocolError) as exc:
        log.error = f"{type(exc).__name__}: {exc}"
    finally:
        writer.close()
        if not is_open:
            opened()
    if log.done_at is not None:  # dashboard.js fetches the finished page once
        headers = [("Host", f"{host}:{port}"), ("Cookie", f"{SESSION_COOKIE}={cookie}")]
        log.final_page_status, log.final_page_s = await _h11_get_once(
            host, port, f"/ui/jobs/{job_id}", headers)


class Viewers:
    """`n` event streams in a background thread's event loop; `opened` is set once every
    stream has received its first block."""

    def __init__(self, url: str, job_id: str, cookies: list[str], since: str) -> None:
        parsed = httpx.URL(url)
        self.args = (parsed.host, parsed.port, job_id)
        self.cookies, self.since = cookies, since
        self.logs = [ViewerLog() for _ in cookies]
        self.opened = threading.Event()
        self._open_count = 0
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._thread = threading.Thread(target=self._run, daemon=True, name="sse-viewers")

    def _one_opened(self) -> None:
        with self._lock:
            self._open_count += 1
            if self._open_count == len(self.cookies):
                self.opened.set()

    def _run(self) -> None:
        async def all_viewers() -> None:
            self._loop = asyncio.get_running_loop()
            self._tasks = [asyncio.create_task(_watch(*self.args, cookie, self.since, log,
                                                      self._one_opened))
                           for cookie, log in zip(self.cookies, self.logs, strict=True)]
            await asyncio.gather(*self._tasks, return_exceptions=True)
        asyncio.run(all_viewers())

    def close(self, timeout_s: float = 10.0) -> None:
        """Closes every stream still open (as a browser tab does) and waits for the thread."""
        for task in self._tasks:
            self._loop.call_soon_threadsafe(task.cancel)
        self.join(timeout_s)

    def start(self, timeout_s: float = 60.0) -> None:
        self._thread.start()
        if not self.opened.wait(timeout_s):
            raise RuntimeError(f"only {self._open_count} of {len(self.cookies)} event streams "
                               f"opened in {timeout_s} s")
        errors = [log.error for log in self.logs if log.error]
        if errors:
            raise RuntimeError(f"event streams failed: {Counter(errors)}")

    def join(self, timeout_s: float) -> bool:
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def _seconds(values: list[float]) -> dict:
    if not values:
        return {"count": 0}
    ms = _percentiles(values)
    return {"count": len(values), **{k.replace("_ms", "_s"): round(v / 1000, 3)
                                     for k, v in ms.items()}}


def measure_events(rt: Runtime, api: Started, url: str, job_id: str, cookies: list[str],
                   since: str, shards: int, gap_s: tuple[float, float]) -> dict:
    """All viewers' streams open on the running job; the bench commits the rest of the job
    one state change at a time (jittered gaps) and, for every change and viewer, takes the
    delay from the commit to the `update` carrying the digest of that state."""
    viewers = Viewers(url, job_id, cookies, since)
    viewers.start()
    driver = ShardDriver(rt, job_id)
    rng = np.random.default_rng(SEED)
    roles = {"api": [api.process.pid]}
    cpu0, sys0, t0 = _cpu_seconds_by_role(roles), psutil.cpu_times(), time.perf_counter()
    changes: list[dict] = []
    for what, commit in driver.changes(shards):
        committed = commit()
        changes.append({"change": what, "committed": committed, "digest": driver.digest()})
        time.sleep(float(rng.uniform(*gap_s)))
    finished = viewers.join(timeout_s=60)
    wall = time.perf_counter() - t0
    cpu = _cpu_report(cpu0, _cpu_seconds_by_role(roles), sys0, psutil.cpu_times(), wall)
    cpu["api_cpu_s_per_change"] = round(cpu["cpu_s_by_role"].get("api", 0.0) / len(changes), 3)

    delays: list[float] = []
    missed = 0
    per_change = []
    arrivals = [{digest: t for t, digest in log.updates} for log in viewers.logs]
    for change in changes:
        got = [a[change["digest"]] - change["committed"] for a in arrivals
               if change["digest"] in a]
        missed += len(arrivals) - len(got)
        delays += got
        per_change.append({"change": change["change"], "viewers": len(got),
                           "max_s": round(max(got), 3) if got else None})
    expected = {c["digest"] for c in changes}
    unexpected = sum(1 for log in viewers.logs for _, d in log.updates if d not in expected)
    done_delays = [log.done_at - changes[-1]["committed"] for log in viewers.logs
                   if log.done_at is not None]
    final_pages = [log.final_page_s for log in viewers.logs if log.final_page_s is not None]
    update_bytes = [b for log in viewers.logs for b in log.update_bytes]
    return {
        "viewers": len(cookies),
        "changes": len(changes),
        "all_streams_finished": finished,
        "stream_errors": dict(Counter(log.error for log in viewers.logs if log.error)),
        "commit_to_update": _seconds(delays),
        "within_1_s_fraction": round(sum(d <= 1.0 for d in delays) / len(delays), 4)
        if delays else None,
        "updates_missed": missed,
        "updates_unexpected": unexpected,
        "commit_to_done": _seconds(done_delays),
        "page_after_done_burst": {
            **_seconds(final_pages),
            "status_codes": dict(Counter(str(log.final_page_status) for log in viewers.logs
                                         if log.final_page_s is not None))},
        "update_event_bytes_mean": round(float(np.mean(update_bytes))) if update_bytes else 0,
        "wall_s": round(wall, 2),
        "cpu": cpu,
        "per_change": per_change,
    }


def stream_polling_cpu(api: Started, url: str, job_id: str, cookies: list[str], since: str,
                       seconds: float = 6.0) -> tuple[dict, Viewers]:
    """Opens the viewers' streams on the job (quiet: nothing changes) and measures the API's
    CPU while they only poll; returns the streams still open."""
    viewers = Viewers(url, job_id, cookies, since)
    viewers.start()
    time.sleep(1.0)
    roles = {"api": [api.process.pid]}
    cpu0, sys0, t0 = _cpu_seconds_by_role(roles), psutil.cpu_times(), time.perf_counter()
    time.sleep(seconds)
    cpu = _cpu_report(cpu0, _cpu_seconds_by_role(roles), sys0, psutil.cpu_times(),
                      time.perf_counter() - t0)
    # One database poll per job every EVENTS_POLL_S serves all its streams (JobWatch).
    api_s = cpu["cpu_s_by_role"].get("api", 0.0)
    cpu["api_cpu_ms_per_poll"] = round(api_s / (seconds / routes.EVENTS_POLL_S) * 1000, 2)
    cpu["api_cpu_ms_per_stream_s"] = round(api_s / len(cookies) / seconds * 1000, 3)
    return cpu, viewers


# --- where the time goes ---------------------------------------------------------------------


def _timed(fn: Callable[[], Any], reps: int) -> dict:
    fn()  # warm: first-use compiles, connections
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    ms = np.asarray(samples) * 1000
    return {"median_ms": round(float(np.median(ms)), 3),
            "p95_ms": round(float(np.percentile(ms, 95)), 3)}


# The parts of a page request worth naming, by function name, in the files they live in
# (file name fragment, function name): their cumulative time in the cProfile of the page.
PAGE_PARTS = (
    ("dashboard/routes.py", "_active_tenant"),
    ("dashboard/routes.py", "_job_page_context"),
    ("workers/job_report.py", "job_public"),
    ("store/repo.py", "list_costs"),
    ("api/costs.py", "job_costs"),
    ("store/repo.py", "list_artifacts"),
    ("routers/jobs.py", "get_dataset"),
    ("dashboard/routes.py", "_media"),
    ("dashboard/routes.py", "_augment_reports"),
    ("dashboard/routes.py", "_live_context"),
    ("dashboard/views.py", "acceptance_funnel"),
    ("api/costs.py", "cost_plot_svg"),
    ("jinja2/environment.py", "render"),
    ("store/objects.py", "exists"),
    ("store/objects.py", "get_bytes"),
    ("store/objects.py", "presigned_url"),
    ("orm/session.py", "execute"),
    ("orm/session.py", "commit"),
    ("pool/base.py", "_do_ping_w_event"),
)


def _cprofile_parts(stats: pstats.Stats, reps: int) -> dict:
    out = {}
    for (file, _, name), (_, calls, _own, ct, _) in stats.stats.items():
        for fragment, wanted in PAGE_PARTS:
            if name == wanted and file.replace(os.sep, "/").endswith(fragment):
                key = f"{fragment.split('/')[-1]}:{name}"
                prev = out.get(key, {"cum_ms_per_page": 0.0, "calls_per_page": 0.0})
                out[key] = {"cum_ms_per_page": round(prev["cum_ms_per_page"]
                                                     + ct / reps * 1000, 3),
                            "calls_per_page": round(prev["calls_per_page"] + calls / reps, 1)}
    return out


class SqlCounter:
    """Counts statements sent and connections checked out (one pre-ping each) on an engine."""

    def __init__(self, engine) -> None:
        self.engine, self.statements, self.checkouts = engine, 0, 0

    def _statement(self, *_) -> None:
        self.statements += 1

    def _checkout(self, *_) -> None:
        self.checkouts += 1

    def __enter__(self) -> SqlCounter:
        event.listen(self.engine, "before_cursor_execute", self._statement)
        event.listen(self.engine, "checkout", self._checkout)
        return self

    def __exit__(self, *exc) -> None:
        event.remove(self.engine, "before_cursor_execute", self._statement)
        event.remove(self.engine, "checkout", self._checkout)


def profile_page(rt: Runtime, cookie: str, job_id: str, reps: int) -> dict:
    """The job page's uncached work and one stream poll called in this process one at a time
    against the same servers (no HTTP, no concurrency, no dashboard cache): what one rendering
    costs, which the API does once per PAGE_TTL_S per job however many view it. The page's
    parts come from a cProfile of `reps` whole pages (its overhead inflates pure-Python
    parts)."""
    session = routes.session_signer(rt.settings).read(cookie)
    tenant = routes._active_tenant(rt, session) if session is not None else None
    if tenant is None:
        raise RuntimeError("the profile's session cookie does not verify")

    def whole_page() -> str:
        routes._active_tenant(rt, session)
        return routes._render_job_page(rt, tenant, job_id, None)

    def one_poll() -> None:
        routes._live_snapshot(rt, tenant.id, job_id)

    def dataset_lookup() -> None:
        with contextlib.suppress(HTTPException):  # 409: nothing published
            jobs_api.get_dataset(job_id=job_id, tenant=tenant, rt=rt)

    out: dict = {"whole_page": _timed(whole_page, reps),
                 # What the page paid on top before it skipped the lookup for a job in flight.
                 "dataset_lookup (skipped while the job runs)": _timed(dataset_lookup, reps),
                 "stream_poll (snapshot + digest + render _live.html)": _timed(one_poll, reps)}
    with SqlCounter(get_engine(rt.settings.database_url)) as sql:
        whole_page()
    out["sql_per_page"] = {"statements": sql.statements, "connection_checkouts": sql.checkouts}
    with SqlCounter(get_engine(rt.settings.database_url)) as sql:
        one_poll()
    out["sql_per_poll"] = {"statements": sql.statements, "connection_checkouts": sql.checkouts}

    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(reps):
        whole_page()
    profiler.disable()
    stats = pstats.Stats(profiler)
    rows = sorted(((ct, tt, calls, f"{Path(file).name}:{line}({name})")
                   for (file, line, name), (_, calls, tt, ct, _) in stats.stats.items()),
                  reverse=True)
    out["cprofile_whole_page"] = {
        "reps": reps,
        "profiled_ms_per_page": round(stats.total_tt / reps * 1000, 3),
        "parts": _cprofile_parts(stats, reps),
        "top_own_time": [{"function": f, "own_ms_per_page": round(tt / reps * 1000, 3),
                          "calls_per_page": round(calls / reps, 1)}
                         for _, tt, calls, f in sorted(rows, key=lambda r: -r[1])[:15]],
    }
    return out


# --- the run ---------------------------------------------------------------------------------


def _load(api: Started, url: str, headers: dict[str, str], total: int, concurrency: int) -> dict:
    result = _with_cpu(_hammer_h11, api, url, headers, total, concurrency)
    result["all_200"] = set(result["status_codes"]) == {"200"}
    return result


def run(config: BenchConfig) -> dict:
    secret = secrets.token_urlsafe(36)
    # The API's session secret here too: the profile verifies the viewers' cookies in-process.
    rt = build_runtime(Settings(session_secret=secret))
    rt.store.ensure_ready()
    with rt.session() as s:
        tenant = repo.create_tenant(s, name=f"bench-operator-{os.getpid()}-{time.time_ns()}")
        _, api_key = repo.create_api_key(s, tenant_id=tenant.id, label="bench-operator")
        tenant_id = tenant.id
    results: dict = {
        "benchmark": "operator",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine_info(WEB_STACK), "hostname": socket.gethostname(),
                    "memory_gib": round(psutil.virtual_memory().total / 1024**3, 1)},
        "config": {**asdict(config), "out": str(config.out)},
        "targets": {"job_page_p95_ms_at_viewers": 300, "commit_to_update_s": 1.0},
        "notes": [
            "One API process (dream serve, as deployed), Postgres, Redis and MinIO on this "
            "machine; the clients run in the bench process and share its CPUs.",
            f"The running job: debug_sleep -> debug_fanout x {config.shards} -> debug_collect "
            f"({config.shards + 2} stage rows), nothing enqueued; the bench claims and "
            "completes its shards through services.workers.orchestrator on the real database, "
            "as a worker does.",
            "Page latency: h11 over asyncio (bench/backbone.py's client), one keep-alive "
            "connection per viewer, each viewer's next request as soon as the last answered "
            "(closed loop); a connection's first request is a warm-up and not counted. All "
            "viewers share one signed-in session cookie; the server's work is the same.",
            "Baselines in the same run: the page with 1 viewer (one request at a time) and "
            "GET /v1/jobs/{id} (bearer key, the JSON of the same job) at the same concurrency.",
            "Events: every viewer signs in itself and opens /ui/jobs/{id}/events?since=<the "
            "page's digest>, as dashboard.js does. For each change the bench commits, the "
            "delay is from just after its commit returned to the arrival of the update whose "
            "digest is that state's (computed from the database after the commit). The server "
            f"polls every {routes.EVENTS_POLL_S} s, so about half of that is the mean wait "
            "before a change is even looked at. updates_missed: (change, viewer) pairs never "
            "delivered (a change superseded before that stream polled).",
            "The job page looks up the published dataset (a database read and a MinIO GET) "
            "only once publish succeeded or the job ended; before this bench it did so on "
            "every load (profile.dataset_lookup is what that cost).",
            "page_after_done_burst: on `done` each viewer fetches the page once, as "
            "dashboard.js does: all viewers at the same moment.",
            "profile: the page's parts called in the bench process one at a time (same "
            "servers, no HTTP): what each request pays; cprofile_whole_page is a cProfile of "
            "the whole page (session check + context + render).",
        ],
    }
    group_dir = Path(tempfile.mkdtemp(prefix="dream-bench-operator-"))
    group = ProcessGroup(group_dir)
    try:
        video = make_video(group_dir / "small.mp4", frames=30, size=(320, 240))
        job_id = submit_running_job(rt, tenant_id, video, config.shards)
        api, url = group.start_api("api", DREAM_SESSION_SECRET=secret)
        cookies = [sign_in(url, api_key) for _ in range(config.viewers)]
        page = check_page(url, job_id, cookies[0])
        page_url = f"{url}/ui/jobs/{job_id}"
        json_url = f"{url}/v1/jobs/{job_id}"
        cookie_header = {"Cookie": f"{SESSION_COOKIE}={cookies[0]}"}
        bearer = {"Authorization": f"Bearer {api_key}"}
        json_bytes = len(httpx.get(json_url, headers=bearer, timeout=30).content)
        results["job"] = {"id": job_id, "stage_rows": config.shards + 2,
                          "page_bytes": page["bytes"], "json_bytes": json_bytes}
        print(f"job {job_id} running; page {page['bytes']} bytes", flush=True)

        n, total = config.viewers, config.page_requests
        latency = {
            "page_1_viewer": _load(api, page_url, cookie_header, config.serial_requests, 1),
            "json_1_client": _load(api, json_url, bearer, config.serial_requests, 1),
            "json_at_viewers": _load(api, json_url, bearer, total, n),
            "page_at_viewers": _load(api, page_url, cookie_header, total, n),
        }
        print("page latency done", flush=True)
        poll_cpu, quiet = stream_polling_cpu(api, url, job_id, cookies, page["digest"])
        latency["page_at_viewers_with_their_streams_open"] = _load(
            api, page_url, cookie_header, total, n)
        latency["streams_polling_only_cpu"] = poll_cpu
        quiet.close()
        latency["page_p95_ratio_viewers_vs_1"] = round(
            latency["page_at_viewers"]["p95_ms"] / latency["page_1_viewer"]["p95_ms"], 1)
        latency["page_vs_json_p95_ratio_at_viewers"] = round(
            latency["page_at_viewers"]["p95_ms"] / latency["json_at_viewers"]["p95_ms"], 2)
        results["page_latency"] = latency
        print("streams polling done", flush=True)

        # While the job still runs (the events phase finishes it).
        results["profile"] = profile_page(rt, cookies[0], job_id, config.profile_reps)
        print("profile done", flush=True)
        results["events"] = measure_events(rt, api, url, job_id, cookies, page["digest"],
                                           config.shards, config.gap_s)
        print("events done", flush=True)
        results["met"] = {
            "page_p95": latency["page_at_viewers"]["p95_ms"] <= 300,
            "page_p95_with_streams_open":
                latency["page_at_viewers_with_their_streams_open"]["p95_ms"] <= 300,
            "events_within_1_s": results["events"]["commit_to_update"].get("max_s", 99) <= 1.0
            and results["events"]["updates_missed"] == 0,
        }
    finally:
        group.stop_all()
    results["logs_dir"] = str(group_dir)
    return results


def print_table(r: dict) -> None:
    lat, ev, m = r["page_latency"], r["events"], r["machine"]
    rows = [("machine", f"{m['cpu_count']} CPUs, Python {m['python']}, load "
                        f"{m['load_average_at_start'][0]:.2f}, {r['timestamp']}"),
            ("job", f"{r['job']['stage_rows']} stage rows, page {r['job']['page_bytes']} B, "
                    f"JSON {r['job']['json_bytes']} B")]
    for name in ("page_1_viewer", "json_1_client", "json_at_viewers", "page_at_viewers",
                 "page_at_viewers_with_their_streams_open"):
        x = lat[name]
        rows.append((f"{name} ({x['concurrency']} in flight)",
                     f"p50 {x['p50_ms']:.1f}  p95 {x['p95_ms']:.1f}  p99 {x['p99_ms']:.1f}  "
                     f"max {x['max_ms']:.1f} ms  {x['requests_per_s']:.0f} req/s  "
                     f"{x['status_codes']}  API {x['cpu']['api_cpu_ms_per_request']} ms CPU/req;"
                     f" others {x['cpu']['other_processes_cores']} cores"))
    poll = lat["streams_polling_only_cpu"]
    rows.append(("streams polling, nothing changes",
                 f"API {poll['cpu_cores_by_role'].get('api', 0)} cores, "
                 f"{poll['api_cpu_ms_per_poll']} ms CPU per shared poll"))
    d = ev["commit_to_update"]
    rows.append((f"commit -> update ({ev['viewers']} streams, {ev['changes']} changes)",
                 f"p50 {d.get('p50_s')}  p95 {d.get('p95_s')}  max {d.get('max_s')} s; "
                 f"within 1 s {ev['within_1_s_fraction']}; missed {ev['updates_missed']}; "
                 f"errors {ev['stream_errors']}"))
    b = ev["page_after_done_burst"]
    rows.append(("page after done (all at once)",
                 f"p50 {b.get('p50_s')}  p95 {b.get('p95_s')}  max {b.get('max_s')} s "
                 f"{b['status_codes']}"))
    prof = r["profile"]
    skipped = prof["dataset_lookup (skipped while the job runs)"]["median_ms"]
    rows.append(("page alone, in-process", f"median {prof['whole_page']['median_ms']} ms "
                 f"(+{skipped} ms with the dataset lookup it skips), "
                 f"{prof['sql_per_page']['statements']} SQL statements, "
                 f"{prof['sql_per_page']['connection_checkouts']} connection checkouts"))
    parts = prof["cprofile_whole_page"]["parts"]
    rows.append(("  profiled parts (ms/page)",
                 ", ".join(f"{k} {v['cum_ms_per_page']}" for k, v in parts.items())))
    rows.append(("met", str(r["met"])))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "operator.json")
    parser.add_argument("--viewers", type=int, default=50)
    parser.add_argument("--page-requests", type=int, default=1000)
    parser.add_argument("--shards", type=int, default=16)
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 200 page requests, 4 shards, 20 profile repetitions")
    args = parser.parse_args(argv)
    if args.quick:
        return BenchConfig(args.out, viewers=args.viewers, page_requests=200,
                           serial_requests=50, shards=4, profile_reps=20, quick=True)
    return BenchConfig(args.out, viewers=args.viewers, page_requests=args.page_requests,
                       shards=args.shards)


def main(argv: list[str] | None = None) -> int:
    return run_server_bench("operator", parse_args(argv), run, print_table)


if __name__ == "__main__":
    sys.exit(main())
