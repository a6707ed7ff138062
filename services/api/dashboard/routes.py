"""/ui: the per-job dashboard served by the API process -- sign-in (API key -> signed session
cookie), the job list, the job page, its Server-Sent Events stream, and the cancel / retry
actions, which call the same route functions as the JSON API."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import secrets
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, FastAPI, Form, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool

from services.api import costs as job_costs_view
from services.api.dashboard import views
from services.api.dashboard.cache import DashboardCaches, JobWatch, Snapshot, TtlCache
from services.api.dashboard.session import (
    LOGIN_CSRF_COOKIE,
    SESSION_COOKIE,
    SessionSigner,
    UiSession,
    login_csrf_ok,
    new_login_csrf,
    session_signer,
)
from services.api.deps import RuntimeDep
from services.api.routers import jobs as jobs_api
from services.core.dag import TERMINAL_JOB_STATES, JobState, StageState, stage_key
from services.core.errors import ObjectNotFound, StorageError
from services.store import repo
from services.store.models import Tenant, utcnow
from services.workers.job_report import JobPublic, job_public
from services.workers.runner import Runtime
from services.workers.submission import still_key

log = logging.getLogger(__name__)
HERE = Path(__file__).resolve().parent
templates = Jinja2Templates(directory=HERE / "templates")
templates.env.globals["format_duration"] = views.format_duration
router = APIRouter(prefix="/ui", include_in_schema=False)

# How often an open event stream looks at the database for changes of its job (seconds).
EVENTS_POLL_S = 0.5
# A comment line this often keeps proxies from closing a quiet stream (seconds).
EVENTS_KEEPALIVE_S = 15.0
# How long a rendered job page is served to the tenant's other viewers (seconds): many viewers
# of one job share one rendering; the page's event stream brings anything newer at once.
PAGE_TTL_S = 0.5
# How long a session's API key is taken as still active without asking the database (seconds):
# revoking the key ends its sessions within this time.
KEY_TTL_S = 1.0
# An open event stream re-checks its session's key this often even when nothing changes.
EVENTS_KEY_CHECK_S = 2.0
# Stands for the viewer's CSRF token in a cached page; random per process, so no job's text
# can contain it.
_CSRF_PLACEHOLDER = "csrf-" + secrets.token_hex(16)
JOBS_PER_PAGE = 25


class SignInRequired(Exception):
    """No valid session (missing, tampered, expired, or its key revoked): back to sign-in."""


class UiNotFound(Exception):
    """The job does not exist or is another tenant's: the same 404 as the API."""

    def __init__(self, job_id: str) -> None:
        super().__init__(f"job {job_id} not found")


@dataclass(frozen=True)
class Viewer:
    """The signed-in tenant of a request."""

    session: UiSession
    tenant: Tenant
    signer: SessionSigner

    @property
    def csrf_token(self) -> str:
        return self.signer.csrf_token(self.session)


def _caches(request: Request) -> DashboardCaches:
    return request.app.state.dashboard_caches


def _active_tenant(rt: Runtime, session: UiSession) -> Tenant | None:
    with rt.session() as s:
        key = repo.active_api_key_by_id(s, key_id=session.key_id, tenant_id=session.tenant_id)
        return s.get(Tenant, session.tenant_id) if key is not None else None


def _tenant_of(request: Request, rt: Runtime, session: UiSession) -> Tenant | None:
    """The session's tenant while its key is active (asked of the database once per KEY_TTL_S
    per key)."""
    return _caches(request).keys.get_or_compute(
        (session.tenant_id, session.key_id), lambda: _active_tenant(rt, session)
    )


def _session_of(request: Request, rt: Runtime) -> Viewer | None:
    signer = session_signer(rt.settings)
    session = signer.read(request.cookies.get(SESSION_COOKIE)) if signer else None
    if signer is None or session is None:
        return None
    tenant = _tenant_of(request, rt, session)
    return Viewer(session, tenant, signer) if tenant is not None else None


async def _tenant_of_async(request: Request, rt: Runtime, session: UiSession) -> Tenant | None:
    """_tenant_of without leaving the event loop while the answer is cached."""
    hit, tenant = _caches(request).keys.peek((session.tenant_id, session.key_id))
    if hit:
        return tenant
    return await run_in_threadpool(_tenant_of, request, rt, session)


async def get_viewer(request: Request, rt: RuntimeDep) -> Viewer:
    signer = session_signer(rt.settings)
    session = signer.read(request.cookies.get(SESSION_COOKIE)) if signer else None
    tenant = await _tenant_of_async(request, rt, session) if session is not None else None
    if signer is None or session is None or tenant is None:
        raise SignInRequired()
    return Viewer(session, tenant, signer)


ViewerDep = Annotated[Viewer, Depends(get_viewer)]


def _cookie_secure(request: Request) -> bool:
    return request.url.scheme == "https"


def _check_csrf(viewer: Viewer, token: str | None) -> None:
    if not viewer.signer.csrf_ok(viewer.session, token):
        raise HTTPException(403, "CSRF token missing or wrong; reload the page and try again")


# ----------------------------------------------------------------------------- sign-in


def _sign_in_page(request: Request, *, error: str | None, status_code: int, rt: Runtime):
    token = request.cookies.get(LOGIN_CSRF_COOKIE) or new_login_csrf()
    enabled = session_signer(rt.settings) is not None
    response = templates.TemplateResponse(
        request,
        "signin.html",
        {"csrf_token": token, "error": error, "enabled": enabled},
        status_code=status_code,
    )
    response.set_cookie(
        LOGIN_CSRF_COOKIE,
        token,
        httponly=True,
        samesite="strict",
        secure=_cookie_secure(request),
        path="/ui",
    )
    return response


@router.get("", response_class=HTMLResponse)
def index(
    request: Request,
    rt: RuntimeDep,
    status: Annotated[JobState | None, Query()] = None,
    q: Annotated[str | None, Query(max_length=200)] = None,
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
):
    """The job list when signed in, else the sign-in form."""
    viewer = _session_of(request, rt)
    if viewer is None:
        return _sign_in_page(request, error=None, status_code=200, rt=rt)
    offset = (page - 1) * JOBS_PER_PAGE
    text = (q or "").strip() or None
    with rt.session() as s:
        found = repo.list_jobs(
            s,
            tenant_id=viewer.tenant.id,
            status=status.value if status else None,
            limit=JOBS_PER_PAGE,
            offset=offset,
            text=text,
        )
        counts = repo.shard_counts(s, job_ids=[j.id for j in found.items])
        now = utcnow()
        rows = [
            {
                "id": j.id,
                "status": j.status,
                "instruction": j.instruction,
                "age": views.format_age(j.created_at, now),
                "done": counts.get(j.id, (0, 0))[0],
                "total": counts.get(j.id, (0, 0))[1],
                "fraction": views.shards_done_fraction(*counts.get(j.id, (0, 0))),
            }
            for j in found.items
        ]

    def page_url(n: int) -> str:
        query = {k: v for k, v in (("status", status.value if status else None), ("q", text)) if v}
        return "/ui?" + urlencode({**query, "page": n})

    pages = max((found.total + JOBS_PER_PAGE - 1) // JOBS_PER_PAGE, 1)
    return templates.TemplateResponse(
        request,
        "jobs.html",
        {
            "viewer": viewer,
            "jobs": rows,
            "total": found.total,
            "page": page,
            "pages": pages,
            "prev_url": page_url(page - 1) if page > 1 else None,
            "next_url": page_url(page + 1) if page < pages else None,
            "status": status.value if status else "",
            "q": text or "",
            "states": [s.value for s in JobState],
        },
    )


@router.post("/login")
def login(
    request: Request,
    rt: RuntimeDep,
    api_key: Annotated[str, Form(max_length=512)] = "",
    csrf_token: Annotated[str, Form(max_length=256)] = "",
):
    if not login_csrf_ok(request.cookies.get(LOGIN_CSRF_COOKIE), csrf_token):
        return _sign_in_page(
            request, error="the form expired; sign in again", status_code=403, rt=rt
        )
    signer = session_signer(rt.settings)
    if signer is None:
        return _sign_in_page(
            request,
            error="sign-in is disabled: the operator has not set DREAM_SESSION_SECRET",
            status_code=503,
            rt=rt,
        )
    with rt.session() as s:
        key = repo.active_api_key(s, key=api_key.strip()) if api_key.strip() else None
        key_id, tenant_id = (key.id, key.tenant_id) if key is not None else (None, None)
    if key_id is None:
        return _sign_in_page(request, error="invalid API key", status_code=401, rt=rt)
    value, _ = signer.issue(tenant_id=tenant_id, key_id=key_id)
    response = RedirectResponse("/ui", status_code=303)
    response.set_cookie(
        SESSION_COOKIE,
        value,
        max_age=signer.ttl_s,
        httponly=True,
        samesite="strict",
        secure=_cookie_secure(request),
        path="/ui",
    )
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/ui")
    return response


@router.post("/logout")
def logout(viewer: ViewerDep, csrf_token: Annotated[str, Form(max_length=256)] = ""):
    _check_csrf(viewer, csrf_token)
    response = RedirectResponse("/ui", status_code=303)
    response.delete_cookie(SESSION_COOKIE, path="/ui")
    return response


# ----------------------------------------------------------------------------- fine-tunes

FINETUNE_RUNS_SHOWN = 50


def _trigger_label(schedule) -> str:
    if schedule.cron:
        return f"cron {schedule.cron}"
    if schedule.every_s:
        return f"every {views.format_duration(schedule.every_s)}"
    return f"every {schedule.on_new_demos} new demonstrations"


def _when(at) -> str | None:
    return at.strftime("%Y-%m-%d %H:%M:%S UTC") if at is not None else None


@router.get("/finetunes", response_class=HTMLResponse)
def finetunes_page(request: Request, viewer: ViewerDep, rt: RuntimeDep):
    """The tenant's fine-tune schedules (trigger, last and next firing, recent firings) and its
    latest runs (status, step, loss, checkpoints)."""
    now = utcnow()
    with rt.session() as s:
        schedules = [
            {
                "id": sch.id,
                "trigger": _trigger_label(sch),
                "policy": (sch.template or {}).get("policy", "act"),
                "enabled": sch.enabled,
                "last_fired": _when(sch.last_fired_at),
                "next_fire": _when(sch.next_fire_at) if sch.enabled else None,
                "firings": [
                    {"slot": _when(f.slot), "run_id": f.run_id, "skipped": f.skipped}
                    for f in repo.list_firings(s, schedule_id=sch.id, limit=5)
                ],
            }
            for sch in repo.list_finetune_schedules(s, tenant_id=viewer.tenant.id)
        ]
        found, total = repo.list_finetune_runs(
            s, tenant_id=viewer.tenant.id, limit=FINETUNE_RUNS_SHOWN, offset=0
        )
        runs = []
        for run in found:
            last = (run.metrics or [{}])[-1] if run.metrics else {}
            loss = last.get("loss")
            runs.append(
                {
                    "id": run.id,
                    "status": run.status,
                    "error": run.error,
                    "policy": (run.request or {}).get("policy", "act"),
                    "step": last.get("step", 0),
                    "steps": (run.request or {}).get("steps", "?"),
                    "loss": f"{loss:.4f}" if isinstance(loss, int | float) else "—",
                    "checkpoints": len(run.checkpoints or []),
                    "jobs": list(run.dataset_job_ids or []),
                    "schedule_id": run.schedule_id,
                    "age": views.format_age(run.created_at, now),
                }
            )
    return templates.TemplateResponse(
        request,
        "finetunes.html",
        {"viewer": viewer, "schedules": schedules, "runs": runs, "total_runs": total},
    )


# ----------------------------------------------------------------------------- job page


def _report(rt: Runtime, tenant_id: str, job_id: str) -> JobPublic:
    with rt.session() as s:
        job = repo.get_job(s, tenant_id=tenant_id, job_id=job_id)
        if job is None:
            raise UiNotFound(job_id)
        return job_public(job, repo.list_costs(s, job_id=job.id))


def _live_context(report: JobPublic) -> dict[str, Any]:
    now = utcnow()
    return {
        "report": report,
        "dag_svg": views.dag_svg(report.stage_summary),
        "gantt_svg": views.gantt_svg(views.gantt_chart(report, now)),
        "running": views.running_shards(report),
        "label": views.shard_count_label,
    }


def _live_digest(report: JobPublic) -> str:
    """Changes exactly when something the live sections show changes (job status, a shard's
    state, timings or reported progress)."""
    parts = [report.status, report.error or ""]
    for row in report.stages:
        parts.append(
            f"{row.stage}|{row.shard}|{row.state}|{row.started_at}|{row.finished_at}|"
            f"{row.progress}|{row.progress_message}|{row.error}"
        )
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _presign(rt: Runtime, key: str) -> str | None:
    try:
        return rt.store.presigned_url(key, rt.settings.presign_expiry_s)
    except (ObjectNotFound, StorageError):
        return None


def _media(rt: Runtime, report: JobPublic, keys: list[str]) -> dict[str, Any]:
    """Presigned URLs of what the stages stored that a person looks at: the capture-view render
    (decompose) beside the uploaded fixed still, and the rendered episodes' videos (render)."""
    capture_view = next((k for k in keys if k.endswith("/capture_view.png")), None)
    fixed_still = still_key(report.id, "fixed_still")
    videos = sorted(k for k in keys if k.endswith(".mp4") and "/render/" in k)
    fronts = [k for k in videos if "front" in k] or videos
    fps = 30
    frames = sum(
        int(r.metrics.get("frames", 0)) for r in report.stages if r.stage == "render" and r.metrics
    )
    episodes = sum(
        int(r.metrics.get("episodes", 0))
        for r in report.stages
        if r.stage == "render" and r.metrics
    )
    seconds_per_episode = frames / fps / episodes if episodes else 2.0
    return {
        "capture_view_url": _presign(rt, capture_view) if capture_view else None,
        "fixed_still_url": _presign(rt, fixed_still) if rt.store.exists(fixed_still) else None,
        "preview_url": _presign(rt, fronts[0]) if fronts else None,
        # A contact sheet without decoding on the server: the first, middle and last frame of
        # the first episode of each camera's video, seeked by the browser (#t=seconds).
        "contact_sheet": [
            {
                "camera": Path(k).parent.parent.name if "observation.images" in k else Path(k).stem,
                "frames": [
                    f"{url}#t={t:.2f}"
                    for t in (0.05, seconds_per_episode / 2, max(seconds_per_episode - 0.1, 0.05))
                ],
            }
            for k in videos[:2]
            if (url := _presign(rt, k))
        ],
    }


def _augment_reports(rt: Runtime, report: JobPublic) -> list[dict[str, Any]]:
    out = []
    for row in report.stages:
        if row.stage == "augment" and row.state == "succeeded":
            try:
                out.append(
                    json.loads(
                        rt.store.get_bytes(
                            stage_key(report.id, "augment", row.shard, "report.json")
                        )
                    )
                )
            except (ObjectNotFound, StorageError, ValueError):
                continue
    return out


def _dataset(rt: Runtime, viewer: Viewer, report: JobPublic) -> jobs_api.DatasetPublic | None:
    """The published dataset, looked up (a database read and an object GET that misses) only
    once the publish stage succeeded or the job ended: a job in flight has none, and its page
    is the one many viewers load (bench/operator.py)."""
    published = any(r.stage == "publish" and r.state == StageState.SUCCEEDED for r in report.stages)
    if not (published or report.status in TERMINAL_JOB_STATES):
        return None
    try:
        return jobs_api.get_dataset(job_id=report.id, tenant=viewer.tenant, rt=rt)
    except HTTPException:  # 409: nothing published yet
        return None


@dataclass(frozen=True)
class _PageViewer:
    """The viewer a shared job page is rendered for: the tenant, and a placeholder that each
    request replaces with its own session's CSRF token."""

    tenant: Tenant
    csrf_token: str = _CSRF_PLACEHOLDER


def _job_page_context(rt: Runtime, viewer: Viewer | _PageViewer, job_id: str) -> dict[str, Any]:
    with rt.session() as s:
        job = repo.get_job(s, tenant_id=viewer.tenant.id, job_id=job_id)
        if job is None:
            raise UiNotFound(job_id)
        report = job_public(job, repo.list_costs(s, job_id=job.id))
        costs = job_costs_view.job_costs(s, job)
        keys = [a.key for a in repo.list_artifacts(s, job_id=job.id)]
    return {
        **_live_context(report),
        "viewer": viewer,
        "digest": _live_digest(report),
        "task_spec": report.task_spec,
        "quality": views.reconstruction_quality(report),
        "funnel": views.acceptance_funnel(report, _augment_reports(rt, report)),
        "costs": costs,
        "cost_plot_svg": job_costs_view.cost_plot_svg(costs),
        "media": _media(rt, report, keys),
        "dataset": _dataset(rt, viewer, report),
        "terminal": report.status in TERMINAL_JOB_STATES,
        "can_retry": report.status in (JobState.FAILED, JobState.CANCELLED),
    }


def _render_job_page(rt: Runtime, tenant: Tenant, job_id: str, notice: str | None) -> str:
    context = _job_page_context(rt, _PageViewer(tenant), job_id)
    return templates.get_template("job.html").render({**context, "notice": notice})


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
async def job_page(
    request: Request,
    job_id: str,
    viewer: ViewerDep,
    rt: RuntimeDep,
    notice: Annotated[str | None, Query(max_length=300)] = None,
):
    """The job page. Its viewers (of one tenant) share one rendering for PAGE_TTL_S; a page
    with a notice (after cancel or retry) is rendered afresh."""
    key = (viewer.tenant.id, job_id)
    pages = _caches(request).pages
    if notice:
        pages.invalidate(key)
        html = await run_in_threadpool(_render_job_page, rt, viewer.tenant, job_id, notice)
    else:
        hit, html = pages.peek(key)
        if not hit:
            html = await run_in_threadpool(
                pages.get_or_compute,
                key,
                lambda: _render_job_page(rt, viewer.tenant, job_id, None),
            )
    return HTMLResponse(html.replace(_CSRF_PLACEHOLDER, viewer.csrf_token))


@router.get("/jobs/{job_id}/events")
async def job_events(request: Request, job_id: str, viewer: ViewerDep, rt: RuntimeDep):
    """Server-Sent Events: `update` (the live sections' HTML, the job status and a digest)
    whenever a shard's state or progress changes, `done` once the job is finished, `gone` when
    the session's key was revoked meanwhile. One poll of the database every EVENTS_POLL_S per
    watched job serves all its streams (JobWatch); the browser only listens."""
    await run_in_threadpool(_report, rt, viewer.tenant.id, job_id)  # 404 before streaming
    return StreamingResponse(
        _event_stream(request, rt, viewer, job_id, request.query_params.get("since")),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


def _live_snapshot(rt: Runtime, tenant_id: str, job_id: str) -> Snapshot | None:
    with rt.session() as s:
        job = repo.get_job(s, tenant_id=tenant_id, job_id=job_id)
        report = job_public(job, []) if job is not None else None
    if report is None:
        return None
    return Snapshot(
        status=report.status,
        digest=_live_digest(report),
        html=templates.get_template("_live.html").render(_live_context(report)),
        terminal=report.status in TERMINAL_JOB_STATES,
    )


def _sse(event: str, data: dict[str, Any]) -> str:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


async def _event_stream(
    request: Request, rt: Runtime, viewer: Viewer, job_id: str, since: str | None
) -> AsyncIterator[str]:
    caches = _caches(request)
    key = (viewer.tenant.id, job_id)
    watch = caches.watch.subscribe(key, lambda: _live_snapshot(rt, viewer.tenant.id, job_id))
    last, seen, quiet_s = since, 0, 0.0
    try:
        yield "retry: 2000\n\n"
        while not await request.is_disconnected():
            if await _tenant_of_async(request, rt, viewer.session) is None:
                yield _sse("gone", {"reason": "signed out"})
                return
            snapshot = watch.snapshot
            if seen and snapshot is None:
                yield _sse("gone", {"reason": "job not found"})
                return
            if snapshot is not None and snapshot.digest != last:
                yield _sse(
                    "update",
                    {"status": snapshot.status, "digest": snapshot.digest, "html": snapshot.html},
                )
                last, quiet_s = snapshot.digest, 0.0
            if snapshot is not None and snapshot.terminal:
                yield _sse("done", {"status": snapshot.status})
                return
            started = asyncio.get_running_loop().time()
            seen = await caches.watch.next(watch, seen, EVENTS_KEY_CHECK_S)
            quiet_s += asyncio.get_running_loop().time() - started
            if quiet_s >= EVENTS_KEEPALIVE_S:
                yield ": keepalive\n\n"
                quiet_s = 0.0
    finally:
        caches.watch.unsubscribe(key, watch)


# ----------------------------------------------------------------------------- actions


def _back_to_job(job_id: str, notice: str) -> RedirectResponse:
    return RedirectResponse(f"/ui/jobs/{job_id}?" + urlencode({"notice": notice}), status_code=303)


def _api_call(call, job_id: str) -> str | None:
    """Runs a JSON-API route function; its HTTP error becomes the page's notice (404 stays a
    404)."""
    try:
        call()
    except HTTPException as exc:
        if exc.status_code == 404:
            raise UiNotFound(job_id) from None
        return str(exc.detail)
    return None


@router.post("/jobs/{job_id}/cancel")
def cancel(
    job_id: str,
    viewer: ViewerDep,
    rt: RuntimeDep,
    csrf_token: Annotated[str, Form(max_length=256)] = "",
):
    _check_csrf(viewer, csrf_token)
    problem = _api_call(lambda: jobs_api.cancel_job(job_id, viewer.tenant, rt), job_id)
    return _back_to_job(job_id, problem or "job cancelled")


@router.post("/jobs/{job_id}/retry")
def retry(
    job_id: str,
    viewer: ViewerDep,
    rt: RuntimeDep,
    csrf_token: Annotated[str, Form(max_length=256)] = "",
):
    _check_csrf(viewer, csrf_token)
    problem = _api_call(lambda: jobs_api.retry_job(job_id, rt, viewer.tenant), job_id)
    return _back_to_job(job_id, problem or "failed shards queued again")


# ----------------------------------------------------------------------------- wiring


def mount_dashboard(app: FastAPI) -> None:
    """Adds /ui, its static files and the handlers that turn a missing session into the
    sign-in form and an unknown job into the 404 page."""
    app.include_router(router)
    app.state.dashboard_caches = DashboardCaches(
        keys=TtlCache(KEY_TTL_S), pages=TtlCache(PAGE_TTL_S), watch=JobWatch(EVENTS_POLL_S)
    )
    app.mount("/ui/static", StaticFiles(directory=HERE / "static"), name="ui-static")

    @app.exception_handler(SignInRequired)
    async def _sign_in(_: Request, __: SignInRequired) -> Response:
        response = RedirectResponse("/ui", status_code=303)
        response.delete_cookie(SESSION_COOKIE, path="/ui")
        return response

    @app.exception_handler(UiNotFound)
    async def _not_found(request: Request, exc: UiNotFound) -> Response:
        return templates.TemplateResponse(
            request, "not_found.html", {"message": str(exc)}, status_code=404
        )
