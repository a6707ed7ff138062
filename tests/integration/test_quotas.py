"""Tenant limits through the real API, Postgres, Redis and MinIO: the cost-bomb manifest and an
over-quota job are answered 4xx naming the limit, before any upload object or row is stored, on
POST /v1/jobs and on a batch line."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
from sqlalchemy import func, select

from services.core.quotas import TenantLimits
from services.store import repo
from services.store.models import Job, StageRun
from tests.factories.manifest import make_manifest
from tests.integration.conftest import ROOT, child_env

COST_BOMB = {"target_demos": 1_000_000, "source_demos": 10_000, "augment_trials_per_shard": 1}


def _post(api, tenant, video_path, manifest: dict):
    with open(video_path, "rb") as fh:
        return httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": (video_path.name, fh, "video/mp4"),
                "manifest": ("manifest.json", json.dumps(manifest), "application/json"),
            },
            timeout=60,
        )


def _stored(runtime, tenant) -> tuple[int, int, list[str]]:
    with runtime.session() as s:
        jobs = s.scalar(
            select(func.count()).select_from(Job).where(Job.tenant_id == tenant.tenant_id)
        )
        rows = s.scalar(
            select(func.count())
            .select_from(StageRun)
            .join(Job, Job.id == StageRun.job_id)
            .where(Job.tenant_id == tenant.tenant_id)
        )
    return jobs, rows, runtime.store.list(f"uploads/{tenant.tenant_id}/")


def _cancel_all(api, tenant, runtime) -> None:
    with runtime.session() as s:
        ids = s.scalars(select(Job.id).where(Job.tenant_id == tenant.tenant_id)).all()
    for job_id in ids:
        httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=tenant.headers)


def test_the_cost_bomb_is_refused_quickly_with_nothing_stored(
    api, make_tenant, runtime, small_video
):
    tenant = make_tenant()
    start = time.monotonic()
    resp = _post(api, tenant, small_video, make_manifest(**COST_BOMB))
    elapsed = time.monotonic() - start
    assert resp.status_code == 422, resp.text
    body = resp.json()
    assert [e["path"] for e in body["errors"]] == ["generation.augment_trials_per_shard"]
    assert "below the floor 20" in body["errors"][0]["message"]
    # Past the floor, a million demos is over the tenant's demos limit: 422 naming it.
    resp = _post(
        api, tenant, small_video, make_manifest(**{**COST_BOMB, "augment_trials_per_shard": 20})
    )
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"] == [
        {
            "path": "limits.demos_per_job",
            "message": "demos_per_job limit exceeded: 1000000 > 100000",
        }
    ]
    assert _stored(runtime, tenant) == (0, 0, [])
    assert elapsed < 30  # generous: the point is no 31k-row insert inside the request


def test_an_over_quota_job_is_429_with_retry_after_and_nothing_stored(
    api, make_tenant, runtime, settings, small_video
):
    tenant = make_tenant()
    with runtime.session() as s:
        repo.set_tenant_limits(s, tenant_id=tenant.tenant_id, running_jobs=1)
    try:
        first = _post(api, tenant, small_video, make_manifest(until="ingest", seed=1))
        assert first.status_code == 202, first.text
        before = _stored(runtime, tenant)
        second = _post(api, tenant, small_video, make_manifest(until="ingest", seed=2))
        assert second.status_code == 429, second.text
        assert second.headers["Retry-After"] == "60"
        assert second.json()["errors"] == [
            {"path": "limits.running_jobs", "message": "running_jobs limit exceeded: 2 > 1"}
        ]
        assert _stored(runtime, tenant) == before

        # A per-job limit set by the admin is a 422.
        with runtime.session() as s:
            repo.set_tenant_limits(s, tenant_id=tenant.tenant_id, running_jobs=5, shards_per_job=1)
        # until=taskspec: two shards (ingest, taskspec)
        third = _post(api, tenant, small_video, make_manifest(until="taskspec", seed=3))
        assert third.status_code == 422, third.text
        assert third.json()["errors"] == [
            {"path": "limits.shards_per_job", "message": "shards_per_job limit exceeded: 2 > 1"}
        ]
        assert _stored(runtime, tenant) == before
    finally:
        _cancel_all(api, tenant, runtime)


def test_a_batch_line_over_quota_is_429_in_its_result(api, make_tenant, runtime, small_video):
    tenant = make_tenant()
    upload = httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": "capture.mp4"},
        content=small_video.read_bytes(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    ).json()
    with runtime.session() as s:
        repo.set_tenant_limits(s, tenant_id=tenant.tenant_id, running_jobs=1)
    lines = [
        {"upload": upload["upload_id"], "manifest": make_manifest(until="ingest", seed=i)}
        for i in range(2)
    ]
    lines.append({"upload": upload["upload_id"], "manifest": make_manifest(target_demos=200_000)})
    try:
        resp = httpx.post(
            f"{api.url}/v1/batches",
            content="\n".join(json.dumps(line) for line in lines).encode(),
            headers={**tenant.headers, "Content-Type": "application/x-ndjson"},
            timeout=120,
        )
        assert resp.status_code == 201, resp.text
        results = resp.json()["results"]
        assert [r["status"] for r in results] == [202, 429, 422]
        assert results[1]["errors"][0]["path"] == "limits.running_jobs"
        assert results[2]["errors"][0]["path"] == "limits.demos_per_job"
        assert _stored(runtime, tenant)[0] == 1
    finally:
        _cancel_all(api, tenant, runtime)


def test_dream_admin_sets_and_shows_a_tenants_limits(make_tenant, runtime, settings):
    tenant = make_tenant()

    def dream(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", "admin", *args],
            env=child_env(),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )

    done = dream("set-limits", tenant.name, "--demos-per-job", "500", "--running-jobs", "3")
    assert done.returncode == 0, done.stderr
    shown = dict(line.split("\t") for line in dream("show-limits", tenant.name).stdout.splitlines())
    assert shown["demos_per_job"] == "500" and shown["running_jobs"] == "3"
    assert shown["shards_per_job"] == str(settings.tenant_max_shards_per_job)  # the default
    with runtime.session() as s:
        limits = repo.tenant_limits(
            s, tenant_id=tenant.tenant_id, defaults=TenantLimits.defaults_from(settings)
        )
    assert (limits.demos_per_job, limits.running_jobs) == (500, 3)
    assert dream("set-limits", "no-such-tenant", "--running-jobs", "1").returncode != 0
    assert dream("set-limits", tenant.name, "--running-jobs", "0").returncode != 0  # min 1
