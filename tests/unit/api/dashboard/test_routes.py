"""The /ui routes on an embedded runtime (SQLite + local store): sign-in and its cookie, wrong /
expired / tampered / revoked sessions, CSRF rejection, tenant isolation of the job page, its
events and its actions, the job list's filters and pagination, and the event stream."""

from __future__ import annotations

import json
import time

from sqlalchemy import update

from services.api.dashboard import routes
from services.api.dashboard.session import SESSION_COOKIE, SessionSigner
from services.store import repo
from services.store.models import Job, StageRun, utcnow
from tests.unit.api.dashboard.conftest import SESSION_SECRET, csrf_of, sign_in


def test_sign_in_sets_a_strict_httponly_cookie_without_the_key(client, make_tenant, make_job):
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    page = client.get("/ui")
    assert page.status_code == 200 and 'name="api_key"' in page.text
    response = sign_in(client, acme.key)
    assert response.status_code == 303 and response.headers["location"] == "/ui"
    cookie = response.headers["set-cookie"]
    assert cookie.startswith(SESSION_COOKIE + "=")
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Secure" not in cookie
    assert acme.key not in cookie and acme.key.split("_", 1)[1][:10] not in cookie
    jobs = client.get("/ui")
    assert job_id in jobs.text and "put the red block in the bowl" in jobs.text
    assert "0/5 shards" in jobs.text


def test_cookie_is_secure_over_https(rt, make_tenant):
    from fastapi.testclient import TestClient

    from services.api.app import create_app

    acme = make_tenant("acme")
    with TestClient(create_app(rt.settings), base_url="https://testserver") as c:
        assert "Secure" in sign_in(c, acme.key).headers["set-cookie"]


def test_wrong_key_and_missing_csrf_are_refused(client, make_tenant):
    make_tenant("acme")
    wrong = sign_in(client, "dream_not-a-key")
    assert wrong.status_code == 401 and "invalid API key" in wrong.text
    assert SESSION_COOKIE not in wrong.headers.get("set-cookie", "")
    no_csrf = client.post("/ui/login", data={"api_key": "x"}, follow_redirects=False)
    assert no_csrf.status_code == 403


def test_no_tampered_or_expired_session_reaches_a_page(client, make_tenant, make_job):
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    assert client.get(f"/ui/jobs/{job_id}", follow_redirects=False).status_code == 303
    signer = SessionSigner(SESSION_SECRET, ttl_s=600)
    expired, _ = signer.issue(tenant_id=acme.tenant_id, key_id=acme.key_id, now=time.time() - 601)
    client.cookies.set(SESSION_COOKIE, expired)
    response = client.get(f"/ui/jobs/{job_id}", follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/ui"
    valid, _ = signer.issue(tenant_id=acme.tenant_id, key_id=acme.key_id)
    client.cookies.set(SESSION_COOKIE, valid[:-2] + "xx")
    assert client.get(f"/ui/jobs/{job_id}", follow_redirects=False).status_code == 303
    forged, _ = SessionSigner("f" * 40, ttl_s=600).issue(
        tenant_id=acme.tenant_id, key_id=acme.key_id
    )
    client.cookies.set(SESSION_COOKIE, forged)
    assert client.get(f"/ui/jobs/{job_id}/events", follow_redirects=False).status_code == 303
    client.cookies.set(SESSION_COOKIE, valid)
    assert client.get(f"/ui/jobs/{job_id}").status_code == 200


def test_revoking_the_key_ends_the_session(rt, client, make_tenant, make_job):
    """Within KEY_TTL_S: the API process asks the database about a session's key at most that
    often."""
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    sign_in(client, acme.key)
    assert client.get(f"/ui/jobs/{job_id}").status_code == 200
    with rt.session() as s:
        repo.revoke_api_key(s, key_id=acme.key_id)
    time.sleep(routes.KEY_TTL_S)
    response = client.get(f"/ui/jobs/{job_id}", follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/ui"
    assert 'name="api_key"' in client.get("/ui").text


def test_posts_without_the_sessions_csrf_token_change_nothing(rt, client, make_tenant, make_job):
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    sign_in(client, acme.key)
    page = client.get(f"/ui/jobs/{job_id}")
    token = csrf_of(page.text)
    for bad in ({}, {"csrf_token": "0" * 64}):
        response = client.post(f"/ui/jobs/{job_id}/cancel", data=bad, follow_redirects=False)
        assert response.status_code == 403
    with rt.session() as s:
        assert s.get(Job, job_id).status == "queued"
    assert client.post("/ui/logout", data={}, follow_redirects=False).status_code == 403
    done = client.post(f"/ui/jobs/{job_id}/cancel", data={"csrf_token": token})
    assert done.status_code == 200 and "job cancelled" in done.text
    with rt.session() as s:
        assert s.get(Job, job_id).status == "cancelled"
    retried = client.post(f"/ui/jobs/{job_id}/retry", data={"csrf_token": token})
    assert "failed shards queued again" in retried.text
    with rt.session() as s:
        assert s.get(Job, job_id).status == "running"
    out = client.post("/ui/logout", data={"csrf_token": token}, follow_redirects=False)
    assert out.status_code == 303
    assert client.get(f"/ui/jobs/{job_id}", follow_redirects=False).status_code == 303


def test_another_tenants_job_is_404_on_every_route(rt, client, make_tenant, make_job):
    acme, other = make_tenant("acme"), make_tenant("other")
    job_id = make_job(acme.tenant_id, "acme's secret instruction")
    sign_in(client, other.key)
    token = csrf_of(client.get("/ui").text)
    page = client.get(f"/ui/jobs/{job_id}")
    assert page.status_code == 404 and "secret instruction" not in page.text
    assert client.get(f"/ui/jobs/{job_id}/events").status_code == 404
    assert client.get("/ui/jobs/nope/events").status_code == 404
    cancel = client.post(f"/ui/jobs/{job_id}/cancel", data={"csrf_token": token})
    assert cancel.status_code == 404
    with rt.session() as s:
        assert s.get(Job, job_id).status == "queued"
    assert job_id not in client.get("/ui").text


def test_job_list_filters_and_pages(rt, client, make_tenant, make_job):
    acme = make_tenant("acme")
    ids = [make_job(acme.tenant_id, f"stack block {i}") for i in range(27)]
    odd = make_job(acme.tenant_id, "open the drawer 100%")
    with rt.session() as s:
        s.execute(update(Job).where(Job.id == ids[0]).values(status="failed"))
        s.execute(
            update(StageRun)
            .where(StageRun.job_id == odd, StageRun.stage == "ingest")
            .values(state="succeeded")
        )
    sign_in(client, acme.key)
    first = client.get("/ui")
    assert "28 jobs" in first.text and 'rel="next"' in first.text and 'rel="prev"' not in first.text
    assert first.text.count('<tr data-job="') == 25
    second = client.get("/ui?page=2")
    assert second.text.count('<tr data-job="') == 3 and 'rel="prev"' in second.text
    failed = client.get("/ui?status=failed")
    assert failed.text.count('<tr data-job="') == 1 and ids[0] in failed.text
    drawer = client.get("/ui", params={"q": "DRAWER 100%"})
    assert drawer.text.count('<tr data-job="') == 1 and "1/5 shards" in drawer.text
    assert client.get("/ui", params={"q": "100_"}).text.count('<tr data-job="') == 0


def _events(client, url: str) -> list[tuple[str, dict]]:
    out = []
    with client.stream("GET", url) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                event = line[len("event: ") :]
            elif line.startswith("data: "):
                out.append((event, json.loads(line[len("data: ") :])))
                if event == "done":
                    break
    return out


def test_events_push_the_live_sections_then_done(rt, client, make_tenant, make_job):
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    now = utcnow()
    with rt.session() as s:
        s.execute(
            update(StageRun)
            .where(StageRun.job_id == job_id, StageRun.stage == "ingest")
            .values(state="failed", error="not a video", finished_at=now, started_at=now)
        )
        s.execute(update(Job).where(Job.id == job_id).values(status="failed", error="boom"))
    sign_in(client, acme.key)
    events = _events(client, f"/ui/jobs/{job_id}/events")
    assert [e for e, _ in events] == ["update", "done"]
    update_data = events[0][1]
    assert update_data["status"] == "failed"
    assert 'data-stage="ingest" data-state="failed"' in update_data["html"]
    assert "not a video" in update_data["html"]
    same = _events(client, f"/ui/jobs/{job_id}/events?since={update_data['digest']}")
    assert [e for e, _ in same] == ["done"]  # nothing changed since that digest


def test_job_page_shows_progress_of_running_shards(rt, client, make_tenant, make_job):
    acme = make_tenant("acme")
    job_id = make_job(acme.tenant_id)
    now = utcnow()
    with rt.session() as s:
        s.execute(
            update(StageRun)
            .where(StageRun.job_id == job_id, StageRun.stage == "ingest")
            .values(state="running", started_at=now, progress=0.4, progress_message="12 frames")
        )
    sign_in(client, acme.key)
    page = client.get(f"/ui/jobs/{job_id}")
    assert page.status_code == 200
    assert "12 frames" in page.text and "40 %" in page.text
    for section in ("dag", "timeline", "funnel-section", "costs-section", "contact-sheet"):
        assert f'id="{section}"' in page.text
    assert 'id="cancel-form"' in page.text and 'id="retry-form"' not in page.text
