"""Tenant isolation over every route with an id, table-driven against a real API server: tenant B
gets 404 (never 403, never data) for tenant A's job, upload, batch, webhook, artifacts, costs,
dataset, dashboard page and events. The table is checked against the app's own routes, so a
new route with an id and no case here fails the test."""

from __future__ import annotations

import io
import re
from dataclasses import dataclass

import httpx
import pytest
from PIL import Image

from services.api.app import create_app
from services.core.dag import Queue
from services.store import repo
from services.store.models import Job, utcnow
from services.workers import orchestrator
from services.workers.webhooks import new_endpoint_secret
from tests.integration.conftest import start_api, stop_process
from tests.integration.helpers import node, submit_dag

SESSION_SECRET = "integration-isolation-session-secret-0123456789"
# A stage on a queue no worker of these tests listens to: the job waits until cancelled.
WAITING_DAG = [node("debug_sleep", queue=Queue.RENDER)]


@dataclass
class TenantObjects:
    """One of each thing a tenant owns, made through the API or the repository."""

    job_id: str
    upload_id: str
    batch_id: str
    webhook_id: str
    artifact_key: str
    finetune_id: str
    schedule_id: str
    evaluation_id: str


def _png(colour=(120, 30, 200)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), colour).save(buf, format="PNG")
    return buf.getvalue()


def make_tenant_objects(api_url: str, runtime, tenant, video) -> TenantObjects:
    """A waiting job (with an artifact row), a PNG upload, a batch naming the job and a webhook
    endpoint, all owned by `tenant`."""
    job_id = submit_dag(runtime, tenant.tenant_id, video, WAITING_DAG)
    upload = httpx.post(
        f"{api_url}/v1/uploads",
        params={"filename": "still.png"},
        content=_png(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert upload.status_code == 201, upload.text
    artifact_key = f"jobs/{tenant.tenant_id}/{job_id}/debug_sleep/0/secret-of-{tenant.name}.json"
    with runtime.session() as s:
        repo.record_artifacts(
            s,
            job_id=job_id,
            stage="debug_sleep",
            shard=0,
            objects=[_Object(artifact_key, 12, "0" * 64)],
        )
        batch = repo.create_batch(s, tenant_id=tenant.tenant_id, line_count=1)
        repo.add_batch_line(s, batch_id=batch.id, line=0, status=202, job_id=job_id)
        endpoint = repo.create_webhook_endpoint(
            s,
            tenant_id=tenant.tenant_id,
            url=f"https://hooks.example.com/{tenant.name}",
            events=["job.succeeded"],
            secret=new_endpoint_secret(),
        )
        run = repo.create_finetune_run(
            s, tenant_id=tenant.tenant_id, request={"policy": "act"}, dataset_job_ids=[job_id]
        )
        # Disabled and never due: the schedules sweep leaves it alone.
        schedule = repo.create_finetune_schedule(
            s,
            tenant_id=tenant.tenant_id,
            template={"selector": {"jobs": [job_id]}},
            cron=None,
            every_s=3600,
            on_new_demos=None,
            enabled=False,
            anchor_at=utcnow(),
            next_fire_at=None,
        )
        evaluation = repo.create_finetune_evaluation(
            s,
            tenant_id=tenant.tenant_id,
            run_id=run.id,
            job_id=job_id,
            checkpoint_step=0,
            request={"episodes": 1},
            episodes=1,
            episodes_per_shard=1,
        )
        evaluation.status = "failed"  # ended: a render worker never claims its shard
        ids = (batch.id, endpoint.id, run.id, schedule.id, evaluation.id)
    batch_id, webhook_id, finetune_id, schedule_id, evaluation_id = ids
    return TenantObjects(
        job_id,
        upload.json()["upload_id"],
        batch_id,
        webhook_id,
        artifact_key,
        finetune_id,
        schedule_id,
        evaluation_id,
    )


@dataclass(frozen=True)
class _Object:
    key: str
    size: int
    sha256: str


def cancel_jobs(runtime, *job_ids: str) -> None:
    """Jobs these tests make need not run: cancel them so no later test's worker picks them up."""
    with runtime.session() as s:
        for job_id in job_ids:
            job = s.get(Job, job_id)
            if job is not None:
                orchestrator.cancel_job(s, job=job)


# --- the table -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """A request for one route: `path` is formatted with the owner's objects; `ui` routes go
    through a signed-in dashboard session (POST forms carry that session's CSRF token)."""

    path: str
    ui: bool = False
    owner_status: int = 200  # what the owner gets (proves the id is real and the route works)


CASES: dict[tuple[str, str], Case] = {
    ("GET", "/v1/jobs/{job_id}"): Case("/v1/jobs/{o.job_id}"),
    ("GET", "/v1/jobs/{job_id}/artifacts"): Case("/v1/jobs/{o.job_id}/artifacts"),
    ("GET", "/v1/jobs/{job_id}/events"): Case("/v1/jobs/{o.job_id}/events"),
    ("GET", "/v1/jobs/{job_id}/dataset"): Case("/v1/jobs/{o.job_id}/dataset", owner_status=409),
    ("GET", "/v1/jobs/{job_id}/costs"): Case("/v1/jobs/{o.job_id}/costs"),
    ("GET", "/v1/jobs/{job_id}/costs.svg"): Case("/v1/jobs/{o.job_id}/costs.svg"),
    ("POST", "/v1/jobs/{job_id}/retry"): Case("/v1/jobs/{o.job_id}/retry", owner_status=409),
    ("POST", "/v1/jobs/{job_id}/cancel"): Case("/v1/jobs/{o.job_id}/cancel"),
    ("GET", "/v1/uploads/{upload_id}"): Case("/v1/uploads/{o.upload_id}"),
    ("GET", "/v1/batches/{batch_id}"): Case("/v1/batches/{o.batch_id}"),
    ("GET", "/v1/webhooks/{endpoint_id}/deliveries"): Case(
        "/v1/webhooks/{o.webhook_id}/deliveries"
    ),
    ("DELETE", "/v1/webhooks/{endpoint_id}"): Case("/v1/webhooks/{o.webhook_id}", owner_status=204),
    ("GET", "/v1/finetunes/{run_id}"): Case("/v1/finetunes/{o.finetune_id}"),
    ("POST", "/v1/finetunes/{run_id}/cancel"): Case("/v1/finetunes/{o.finetune_id}/cancel"),
    ("GET", "/v1/finetunes/{run_id}/evaluations"): Case(
        "/v1/finetunes/{o.finetune_id}/evaluations"
    ),
    # The owner's run has no checkpoint yet: 422 (nothing to evaluate), never 404.
    ("POST", "/v1/finetunes/{run_id}/evaluations"): Case(
        "/v1/finetunes/{o.finetune_id}/evaluations", owner_status=422
    ),
    ("GET", "/v1/finetunes/{run_id}/evaluations/{evaluation_id}"): Case(
        "/v1/finetunes/{o.finetune_id}/evaluations/{o.evaluation_id}"
    ),
    ("GET", "/v1/finetune-schedules/{schedule_id}"): Case(
        "/v1/finetune-schedules/{o.schedule_id}"
    ),
    ("GET", "/ui/jobs/{job_id}"): Case("/ui/jobs/{o.job_id}", ui=True),
    ("GET", "/ui/jobs/{job_id}/events"): Case("/ui/jobs/{o.job_id}/events", ui=True),
    # The dashboard's actions answer with a redirect back to the job page.
    ("POST", "/ui/jobs/{job_id}/retry"): Case(
        "/ui/jobs/{o.job_id}/retry", ui=True, owner_status=303
    ),
    ("POST", "/ui/jobs/{job_id}/cancel"): Case(
        "/ui/jobs/{o.job_id}/cancel", ui=True, owner_status=303
    ),
}


def _app_routes_with_an_id() -> set[tuple[str, str]]:
    """(method, path) of every route of the app whose path takes a parameter, the dashboard's
    (left out of /openapi.json) included."""

    def walk(routes):
        for route in routes:
            nested = getattr(route, "effective_route_contexts", None)  # an included router
            if nested is not None:
                yield from walk(nested())
            elif getattr(route, "routes", None) is not None and not hasattr(route, "methods"):
                yield from walk(route.routes)  # a mount of sub-routes
            else:
                yield route

    found = set()
    for route in walk(create_app().routes):
        path = getattr(route, "path", "")
        if "{" not in path or path.startswith("/ui/static"):
            continue
        for method in getattr(route, "methods", None) or ():
            if method != "HEAD":
                found.add((method, path))
    return found


def test_every_route_with_an_id_has_an_isolation_case(settings):
    routes = _app_routes_with_an_id()
    assert routes, "no route with an id found: the route walk is broken"
    missing = sorted(routes - set(CASES))
    assert not missing, f"routes with an id but no tenant-isolation case: {missing}"
    assert not sorted(set(CASES) - routes), "cases for routes that no longer exist"


# --- the test ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ui_api(settings, tmp_path_factory):
    server = start_api(tmp_path_factory.mktemp("isolation"), DREAM_SESSION_SECRET=SESSION_SECRET)
    yield server
    stop_process(server.process)


class _Client:
    """One tenant's view: the JSON API with its key, the dashboard with a signed-in session."""

    def __init__(self, api_url: str, tenant) -> None:
        self.api = httpx.Client(base_url=api_url, headers=tenant.headers, timeout=30)
        self.ui = httpx.Client(base_url=api_url, timeout=30)
        form = self.ui.get("/ui")
        token = re.search(r'name="csrf_token" value="([^"]+)"', form.text).group(1)
        signed_in = self.ui.post("/ui/login", data={"api_key": tenant.key, "csrf_token": token})
        assert signed_in.status_code in (200, 303), signed_in.text[:300]
        page = self.ui.get("/ui")
        self.csrf = re.search(r'name="csrf_token" value="([^"]+)"', page.text).group(1)

    def send(self, method: str, case: Case, path: str) -> httpx.Response:
        client = self.ui if case.ui else self.api
        if path.endswith("/events"):  # a stream: the status line is all this test needs
            with client.stream("GET", path) as response:
                response.read() if response.status_code != 200 else None
                return response
        if not case.ui:
            return self.api.request(method, path)
        if method == "POST":
            return self.ui.post(path, data={"csrf_token": self.csrf})
        return self.ui.get(path)

    def close(self) -> None:
        self.api.close()
        self.ui.close()


def _order(key: tuple[str, str]) -> tuple[int, str, str]:
    # The owner's destructive requests (cancel, delete) go last, after the reads.
    method, path = key
    return (1 if path.endswith("/cancel") or method == "DELETE" else 0, path, method)


def test_tenant_b_gets_404_for_every_object_of_tenant_a(
    ui_api, runtime, make_tenant, small_video
):
    alice, bob = make_tenant("alice"), make_tenant("bob")
    mine = make_tenant_objects(ui_api.url, runtime, alice, small_video)
    theirs = make_tenant_objects(ui_api.url, runtime, bob, small_video)
    a, b = _Client(ui_api.url, alice), _Client(ui_api.url, bob)
    # A 404 may repeat the id it was asked for; it must name nothing else of A's.
    secrets = [alice.tenant_id, alice.name]
    try:
        leaks: list[str] = []
        for key in sorted(CASES, key=_order):
            method, case = key[0], CASES[key]
            path = case.path.format(o=mine)
            response = b.send(method, case, path)
            body = response.text if response.is_stream_consumed else ""
            if response.status_code != 404:
                leaks.append(f"{method} {path}: tenant B got {response.status_code}")
            leaked = [s for s in secrets if s in body]
            if leaked:
                leaks.append(f"{method} {path}: tenant B's 404 body names {leaked}")
        assert not leaks, "\n".join(leaks)

        # Tenant B's own objects still answer B: the 404s above were about ownership.
        assert b.api.get(f"/v1/jobs/{theirs.job_id}").status_code == 200
        assert b.api.get(f"/v1/uploads/{theirs.upload_id}").status_code == 200
        # Nothing of A's changed through B's requests.
        with runtime.session() as s:
            job = repo.get_job(s, tenant_id=alice.tenant_id, job_id=mine.job_id)
            assert job.status == "queued", job.status
            assert [e.id for e in repo.list_webhook_endpoints(s, tenant_id=alice.tenant_id)] == [
                mine.webhook_id
            ]

        # The owner gets each route's real answer (the ids in the table are live).
        wrong: list[str] = []
        for key in sorted(CASES, key=_order):
            method, case = key[0], CASES[key]
            path = case.path.format(o=mine)
            response = a.send(method, case, path)
            if response.status_code != case.owner_status:
                wrong.append(f"{method} {path}: owner got {response.status_code}")
        assert not wrong, "\n".join(wrong)
        listed = a.api.get(f"/v1/jobs/{mine.job_id}/artifacts").json()["items"]
        assert [item["key"] for item in listed] == [mine.artifact_key]
    finally:
        a.close()
        b.close()
        cancel_jobs(runtime, mine.job_id, theirs.job_id)

