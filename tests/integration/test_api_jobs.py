"""The upload API against real Postgres, Redis and MinIO: curl submission through a worker
process, artifacts, tenant isolation, idempotency, and clear answers to bad input."""

from __future__ import annotations

import hashlib
import json
import subprocess
import time

import httpx
import pytest
from sqlalchemy import func, select

from services.cli.jobs import sse_events
from services.store.models import CostEntry, Job, StageRun
from tests.factories.manifest import make_manifest
from tests.factories.video import make_video, truncate_file
from tests.integration.conftest import wait_for
from tests.integration.helpers import job_state


def _post(api, tenant, video_path, manifest: dict | str, headers=None):
    body = manifest if isinstance(manifest, str) else json.dumps(manifest)
    with open(video_path, "rb") as fh:
        return httpx.post(
            f"{api.url}/v1/jobs",
            headers={**tenant.headers, **(headers or {})},
            files={
                "video": (video_path.name, fh, "video/mp4"),
                "manifest": ("manifest.json", body, "application/json"),
            },
            timeout=60,
        )


def _wait_job(api, tenant, job_id, timeout=90):
    def done():
        job = httpx.get(f"{api.url}/v1/jobs/{job_id}", headers=tenant.headers).json()
        return job if job["status"] in ("succeeded", "failed", "cancelled") else None

    return wait_for(done, timeout=timeout, what=f"job {job_id}")


def test_curl_submission_runs_ingest_on_a_worker(
    api, workers, make_tenant, runtime, small_video, tmp_path
):
    tenant = make_tenant()
    workers.start("ingest", "ingest1")
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest(until="ingest", ingest={"frame_count": 12})))
    out = subprocess.run(
        [
            "curl",
            "-sS",
            "-w",
            "\n%{http_code}",
            "-H",
            f"Authorization: Bearer {tenant.key}",
            "-F",
            f"video=@{small_video};type=video/mp4",
            "-F",
            f"manifest=<{manifest_path}",
            f"{api.url}/v1/jobs",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    body, code = out.stdout.rsplit("\n", 1)
    assert code == "202", body
    job_id = json.loads(body)["id"]

    job = _wait_job(api, tenant, job_id)
    assert job["status"] == "succeeded", (job, workers.log_of("ingest1")[-3000:])
    [ingest] = job["stages"]
    assert ingest["stage"] == "ingest" and ingest["attempts"] == 1
    assert ingest["metrics"]["frames_kept"] >= 2
    assert ingest["worker_id"] and ingest["wall_s"] > 0
    kinds = {(c["kind"], c["category"]) for c in job["costs"]["entries"]}
    assert {
        ("human", "capture"),
        ("human", "calibration"),
        ("machine", "wall"),
        ("machine", "cpu"),
    } <= kinds
    assert job["costs"]["human_seconds"] == pytest.approx(2.0 + 120 + 30, abs=0.1)

    keys = runtime.store.list(f"jobs/{job_id}/ingest/0/")
    frames = [k for k in keys if k.endswith(".png")]
    assert f"jobs/{job_id}/ingest/0/probe.json" in keys
    assert len(frames) == ingest["metrics"]["frames_kept"]
    probe = json.loads(runtime.store.get_bytes(f"jobs/{job_id}/ingest/0/probe.json"))
    assert (probe["width"], probe["height"]) == (320, 240)

    with runtime.session() as s:
        assert (
            s.scalar(select(func.count()).select_from(StageRun).where(StageRun.job_id == job_id))
            == 1
        )
        assert (
            s.scalar(select(func.count()).select_from(CostEntry).where(CostEntry.job_id == job_id))
            >= 4
        )

    artifacts = httpx.get(f"{api.url}/v1/jobs/{job_id}/artifacts", headers=tenant.headers).json()
    probe_art = next(a for a in artifacts["items"] if a["key"].endswith("probe.json"))
    downloaded = httpx.get(probe_art["url"]).content
    assert hashlib.sha256(downloaded).hexdigest() == probe_art["sha256"]


def test_embedded_run_gives_the_same_frames_as_the_distributed_run(
    api, workers, make_tenant, runtime, small_video, tmp_path
):
    from services.core.manifest import parse_manifest
    from services.store.objects import LocalObjectStore
    from services.workers.executor import run_embedded

    tenant = make_tenant()
    workers.start("ingest", "ingest2")
    manifest = make_manifest(until="ingest", ingest={"frame_count": 10})
    resp = _post(api, tenant, small_video, manifest)
    assert resp.status_code == 202, resp.text
    job = _wait_job(api, tenant, resp.json()["id"])
    assert job["status"] == "succeeded"
    distributed = json.loads(runtime.store.get_bytes(f"jobs/{job['id']}/ingest/0/frames.json"))

    run = run_embedded(
        small_video, parse_manifest(manifest), workdir=tmp_path / "embedded", show_progress=False
    )
    assert run.status == "succeeded", run.error
    local = LocalObjectStore(run.store_dir)
    embedded = json.loads(local.get_bytes(f"jobs/{run.job_id}/ingest/0/frames.json"))
    assert [f["sha256"] for f in embedded["frames"]] == [f["sha256"] for f in distributed["frames"]]
    assert len(embedded["frames"]) >= 2


def test_tenants_see_only_their_own_jobs(api, make_tenant, small_video):
    alice, bob = make_tenant("alice"), make_tenant("bob")
    resp = _post(api, alice, small_video, make_manifest(until="ingest"))
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]
    assert httpx.get(f"{api.url}/v1/jobs/{job_id}", headers=bob.headers).status_code == 404
    assert (
        httpx.get(f"{api.url}/v1/jobs/{job_id}/artifacts", headers=bob.headers).status_code == 404
    )
    assert httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=bob.headers).status_code == 404
    assert httpx.get(f"{api.url}/v1/jobs", headers=bob.headers).json()["total"] == 0
    mine = httpx.get(
        f"{api.url}/v1/jobs", headers=alice.headers, params={"status": "queued", "limit": 1}
    ).json()
    assert mine["total"] == 1 and mine["items"][0]["id"] == job_id
    cancelled = httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=alice.headers).json()
    assert cancelled["status"] == "cancelled"
    assert all(s["state"] == "cancelled" for s in cancelled["stages"])


def test_cancel_deletes_what_killed_attempts_staged(api, runtime, make_tenant, small_video):
    tenant = make_tenant()
    resp = _post(api, tenant, small_video, make_manifest(until="ingest"))
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]
    # What a SIGKILLed attempt leaves behind: staged outputs nobody will promote.
    leftover = f"attempts/{job_id}/ingest/0/1/frames.json"
    runtime.store.put_bytes(leftover, b"{}")
    other = f"attempts/{job_id}x/ingest/0/1/frames.json"  # another job's prefix stays
    runtime.store.put_bytes(other, b"{}")
    try:
        done = httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=tenant.headers)
        assert done.status_code == 200 and done.json()["status"] == "cancelled"
        assert not runtime.store.exists(leftover)
        assert runtime.store.exists(other)
    finally:
        runtime.store.delete(other)


def test_a_postgres_deadlock_is_recognised_as_one(runtime, make_tenant):
    """The cancel route runs itself again only on SQLSTATE 40P01; this makes Postgres pick a
    victim between two transactions locking two rows in opposite orders."""
    import threading

    from sqlalchemy.exc import OperationalError

    from services.store.db import is_deadlock
    from services.store.models import Tenant

    a, b = make_tenant(), make_tenant()
    barrier, errors = threading.Barrier(2, timeout=30), []

    def lock(first: str, second: str) -> None:
        try:
            with runtime.session() as s:
                s.execute(select(Tenant).where(Tenant.id == first).with_for_update()).one()
                barrier.wait()
                s.execute(select(Tenant).where(Tenant.id == second).with_for_update()).one()
        except OperationalError as exc:
            errors.append(exc)

    threads = [
        threading.Thread(target=lock, args=(a.tenant_id, b.tenant_id)),
        threading.Thread(target=lock, args=(b.tenant_id, a.tenant_id)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(errors) == 1 and is_deadlock(errors[0]), errors


def test_listing_paginates(api, make_tenant, small_video):
    tenant = make_tenant()
    ids = [
        _post(api, tenant, small_video, make_manifest(until="ingest", seed=i)).json()["id"]
        for i in range(3)
    ]
    first = httpx.get(f"{api.url}/v1/jobs", headers=tenant.headers, params={"limit": 2}).json()
    second = httpx.get(
        f"{api.url}/v1/jobs",
        headers=tenant.headers,
        params={"limit": 2, "offset": first["next_offset"]},
    ).json()
    assert first["total"] == 3 and second["next_offset"] is None
    assert sorted(j["id"] for j in first["items"] + second["items"]) == sorted(ids)


def test_missing_or_wrong_key_is_401(api, small_video):
    assert httpx.get(f"{api.url}/v1/jobs").status_code == 401
    bad = httpx.get(f"{api.url}/v1/jobs", headers={"Authorization": "Bearer dream_nope"})
    assert bad.status_code == 401


def test_idempotency_key_returns_the_original_job(api, make_tenant, small_video, runtime):
    tenant = make_tenant()
    manifest = make_manifest(until="ingest")
    first = _post(api, tenant, small_video, manifest, headers={"Idempotency-Key": "abc-1"})
    again = _post(api, tenant, small_video, manifest, headers={"Idempotency-Key": "abc-1"})
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    assert again.headers.get("Idempotent-Replayed") == "true"
    other = _post(
        api,
        tenant,
        small_video,
        make_manifest(until="ingest", seed=99),
        headers={"Idempotency-Key": "abc-1"},
    )
    assert other.status_code == 422 and "Idempotency-Key" in other.json()["detail"]
    with runtime.session() as s:
        assert (
            s.scalar(select(func.count()).select_from(Job).where(Job.tenant_id == tenant.tenant_id))
            == 1
        )


def test_not_a_video_is_422_saying_what_was_found(api, make_tenant, small_video, tmp_path):
    tenant = make_tenant()
    png = tmp_path / "picture.png"
    from PIL import Image

    Image.new("RGB", (64, 64), (200, 10, 10)).save(png)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    truncated = truncate_file(small_video, tmp_path / "cut.mp4", 0.3)
    for path, expected in ((png, "PNG"), (empty, "empty"), (truncated, "trunc")):
        resp = _post(api, tenant, path, make_manifest(until="ingest"))
        assert resp.status_code == 422, (path, resp.text)
        assert expected.lower() in resp.json()["detail"].lower(), resp.text


def test_malformed_manifest_is_422_with_paths(api, make_tenant, small_video):
    tenant = make_tenant()
    manifest = make_manifest()
    manifest["cameras"]["fixed"]["intrinsics"]["fx"] = -1
    manifest["robot"]["capture_joint_positions"] = [0.0]
    resp = _post(api, tenant, small_video, manifest)
    assert resp.status_code == 422
    paths = {e["path"] for e in resp.json()["errors"]}
    assert {"cameras.fixed.intrinsics.fx", "robot"} <= paths
    assert _post(api, tenant, small_video, "{not json").status_code == 422


def test_upload_over_the_limit_is_413(settings, make_tenant, tmp_path):
    from tests.integration.conftest import start_api, stop_process

    server = start_api(tmp_path, DREAM_MAX_UPLOAD_BYTES=str(2 * 1024 * 1024))
    try:
        tenant = make_tenant()
        big = make_video(tmp_path / "big.mp4", frames=20, size=(640, 480), seed=1)
        padded = tmp_path / "padded.mp4"
        padded.write_bytes(big.read_bytes() + b"\0" * (3 * 1024 * 1024))
        resp = _post(server, tenant, padded, make_manifest(until="ingest"))
        assert resp.status_code == 413

        def chunks():  # no Content-Length: the limit must hold while streaming
            yield b'--B\r\nContent-Disposition: form-data; name="video"; filename="v.mp4"\r\n\r\n'
            data = padded.read_bytes()
            for i in range(0, len(data), 256 * 1024):
                yield data[i : i + 256 * 1024]
            yield b"\r\n--B--\r\n"

        streamed = httpx.post(
            f"{server.url}/v1/jobs",
            content=chunks(),
            timeout=60,
            headers={**tenant.headers, "Content-Type": "multipart/form-data; boundary=B"},
        )
        assert streamed.status_code == 413
    finally:
        stop_process(server.process)


def test_job_status_shows_stage_summary_and_costs(api, make_tenant, small_video, runtime):
    tenant = make_tenant()
    resp = _post(api, tenant, small_video, make_manifest())
    job = resp.json()
    assert [s["stage"] for s in job["stage_summary"]][:2] == ["ingest", "reconstruct"]
    assert job["stage_summary"][0]["state"] == "queued"
    assert job["costs"]["human_by_category"]["capture"] == pytest.approx(2.0, abs=0.1)
    _, rows = job_state(runtime, job["id"])
    assert sum(1 for r in rows if r.stage == "render") == 1  # target 8 demos -> one render shard


def test_dataset_endpoint_and_pull(api, workers, make_tenant, runtime, small_video, tmp_path):
    """GET /v1/jobs/{id}/dataset answers 409 until a completion manifest exists under
    datasets/{tenant}/{job}/, then lists every file with a presigned URL; `dream dataset
    pull` downloads and verifies them; other tenants get 404."""
    import os
    import sys
    from pathlib import Path

    tenant, bob = make_tenant(), make_tenant()
    workers.start("ingest", "ingest-ds")
    resp = _post(api, tenant, small_video, make_manifest(until="ingest"))
    job_id = resp.json()["id"]
    _wait_job(api, tenant, job_id)
    url = f"{api.url}/v1/jobs/{job_id}/dataset"
    early = httpx.get(url, headers=tenant.headers)
    assert early.status_code == 409 and "no published dataset" in early.json()["detail"]
    assert httpx.get(url, headers=bob.headers).status_code == 404

    with runtime.session() as s:
        tenant_id = s.get(Job, job_id).tenant_id
    prefix = f"datasets/{tenant_id}/{job_id}/"
    files = {"meta/info.json": b'{"fps": 20}', "data/chunk-000/file-000.parquet": b"x" * 1000}
    listing = []
    for path, data in files.items():
        runtime.store.put_bytes(prefix + path, data)
        listing.append(
            {"path": path, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        )
    done = {"repo_id": f"dream/{job_id}", "episodes": 2, "frames": 40, "fps": 20, "files": listing}
    runtime.store.put_bytes(prefix + "_dream_complete.json", json.dumps(done).encode())

    body = httpx.get(url, headers=tenant.headers).json()
    assert (body["repo_id"], body["episodes"], body["frames"]) == (f"dream/{job_id}", 2, 40)
    assert {f["path"] for f in body["files"]} == set(files)
    for f in body["files"]:
        assert httpx.get(f["url"]).content == files[f["path"]]

    dream = Path(sys.executable).with_name("dream")
    out_dir = tmp_path / "pulled"
    env = os.environ | {"DREAM_API_URL": api.url, "DREAM_API_KEY": tenant.key}
    proc = subprocess.run(
        [str(dream), "dataset", "pull", job_id, "--to", str(out_dir)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "2 episodes, 40 frames" in proc.stdout
    for path, data in files.items():
        assert (out_dir / path).read_bytes() == data


def test_deployment_stills_are_stored_with_the_job(api, make_tenant, runtime, small_video):
    import io

    from PIL import Image

    from services.workers.submission import still_key

    tenant = make_tenant()
    png = io.BytesIO()
    Image.new("RGB", (8, 6), (10, 20, 30)).save(png, format="PNG")
    manifest = json.dumps(make_manifest(until="ingest"))
    with open(small_video, "rb") as fh:
        resp = httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": (small_video.name, fh, "video/mp4"),
                "manifest": ("manifest.json", manifest, "application/json"),
                "fixed_still": ("fixed.png", png.getvalue(), "image/png"),
            },
            timeout=60,
        )
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]
    with runtime.session() as s:
        assert s.get(Job, job_id) is not None
    assert runtime.store.get_bytes(still_key(job_id, "fixed_still")) == png.getvalue()
    assert not runtime.store.exists(still_key(job_id, "wrist_still"))

    with open(small_video, "rb") as fh:
        bad = httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": (small_video.name, fh, "video/mp4"),
                "manifest": ("manifest.json", manifest, "application/json"),
                "wrist_still": ("wrist.png", b"GIF89a not a png", "image/png"),
            },
            timeout=60,
        )
    assert bad.status_code == 422 and "wrist_still is not a PNG or JPEG" in bad.text


def test_job_status_etag_answers_304_and_a_change_shows_within_the_ttl(
    api, make_tenant, small_video, runtime
):
    from services.api.job_status import STATUS_TTL_S
    from services.workers import orchestrator

    tenant = make_tenant()
    job_id = _post(api, tenant, small_video, make_manifest(until="ingest")).json()["id"]
    url = f"{api.url}/v1/jobs/{job_id}"
    first = httpx.get(url, headers=tenant.headers)
    etag = first.headers["etag"]
    assert first.status_code == 200 and first.json()["status"] == "queued"
    same = httpx.get(url, headers={**tenant.headers, "If-None-Match": etag})
    assert same.status_code == 304 and same.content == b"" and same.headers["etag"] == etag
    listed = httpx.get(f"{api.url}/v1/jobs", headers=tenant.headers)
    assert listed.headers["etag"] and listed.json()["items"][0]["status"] == "queued"
    # Another tenant's key never gets this tenant's cached report (the key holds the tenant).
    assert httpx.get(url, headers=make_tenant("other").headers).status_code == 404

    with runtime.session() as s:  # a change the API process does not see happen
        orchestrator.cancel_job(s, job=s.get(Job, job_id))
    # The bound is STATUS_TTL_S after the change; the slack is for a loaded machine (the
    # requests themselves take time), so the test checks the change shows, not the clock.
    deadline = time.monotonic() + STATUS_TTL_S + 5.0
    fresh = httpx.get(url, headers={**tenant.headers, "If-None-Match": etag})
    while fresh.status_code == 304 and time.monotonic() < deadline:
        time.sleep(0.05)
        fresh = httpx.get(url, headers={**tenant.headers, "If-None-Match": etag})
    assert fresh.status_code == 200 and fresh.json()["status"] == "cancelled"
    assert fresh.headers["etag"] != etag
    # The list page was cached a little after the report was: its TTL ends a little later.
    relisted = httpx.get(f"{api.url}/v1/jobs", headers=tenant.headers).json()
    while relisted["items"][0]["status"] != "cancelled" and time.monotonic() < deadline:
        time.sleep(0.05)
        relisted = httpx.get(f"{api.url}/v1/jobs", headers=tenant.headers).json()
    assert relisted["items"][0]["status"] == "cancelled"


def test_job_events_stream_pushes_the_change_then_done(api, make_tenant, small_video):
    tenant = make_tenant()
    job_id = _post(api, tenant, small_video, make_manifest(until="ingest")).json()["id"]
    seen: list[tuple[str, dict]] = []
    with httpx.Client(base_url=api.url, headers=tenant.headers, timeout=30) as client:
        with client.stream("GET", f"/v1/jobs/{job_id}/events") as resp:
            assert resp.status_code == 200
            assert resp.headers["content-type"].startswith("text/event-stream")
            for event, data in sse_events(resp.iter_lines()):
                seen.append((event, json.loads(data)))
                if event == "job" and len(seen) == 1:
                    assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 200
                if event == "done":
                    break
        missing = client.get("/v1/jobs/job_nosuch/events")
    assert [e for e, _ in seen] == ["job", "job", "done"]
    assert seen[0][1]["status"] == "queued" and seen[0][1]["id"] == job_id
    assert {s["state"] for s in seen[0][1]["stage_summary"]} == {"queued"}
    assert seen[1][1]["status"] == "cancelled" and seen[2][1] == {"status": "cancelled"}
    assert "stages" not in seen[0][1]  # the summary, not the whole report
    assert missing.status_code == 404


def test_cli_status_watch_follows_the_stream_to_the_end(api, make_tenant, small_video, runtime):
    import sys

    from bench._servers import child_env
    from services.workers import orchestrator

    tenant = make_tenant()
    job_id = _post(api, tenant, small_video, make_manifest(until="ingest")).json()["id"]
    watcher = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "status", job_id, "--watch",
         "--api", api.url, "--key", tenant.key],
        env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        first = watcher.stdout.readline()  # the first event is printed: the stream is open
        assert f"job {job_id}  queued" in first, first + watcher.stderr.read()
        with runtime.session() as s:
            orchestrator.cancel_job(s, job=s.get(Job, job_id))
        out, err = watcher.communicate(timeout=60)
    finally:
        watcher.kill()
    assert watcher.returncode == 1, err  # not succeeded
    assert f"job {job_id}  cancelled" in out
