"""Uploads and batch submissions against the real API, Postgres, Redis and MinIO: content-addressed
uploads deduplicated per tenant, batches answered line by line (idempotency, bad lines, the line
limit), each job's own stills beside one shared video, tenant isolation, and
`dream submit --batch --watch` running its jobs on a worker."""

from __future__ import annotations

import hashlib
import io
import json
import shutil

import httpx
import pytest
from PIL import Image
from sqlalchemy import func, select

from services.store.models import Batch, IdempotencyKey, Job
from services.workers.submission import still_key
from tests.factories.manifest import make_manifest
from tests.integration.helpers import run_dream as _dream

NDJSON = {"Content-Type": "application/x-ndjson"}


def _png(colour=(10, 20, 30)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), colour).save(buf, format="PNG")
    return buf.getvalue()


def _upload(api, tenant, data: bytes, filename: str = "capture.mp4") -> httpx.Response:
    return httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": filename},
        content=data,
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )


def _post_batch(api, tenant, lines: list, content_type=NDJSON) -> httpx.Response:
    body = "\n".join(line if isinstance(line, str) else json.dumps(line) for line in lines)
    return httpx.post(
        f"{api.url}/v1/batches",
        content=body.encode(),
        headers={**tenant.headers, **content_type},
        timeout=120,
    )


def _jobs_of(runtime, tenant) -> list[Job]:
    with runtime.session() as s:
        return list(s.scalars(select(Job).where(Job.tenant_id == tenant.tenant_id)).all())


def _cancel_all(api, tenant, runtime) -> None:
    """Jobs these tests make need not run: cancel them so no later test's worker picks them up."""
    for job in _jobs_of(runtime, tenant):
        httpx.post(f"{api.url}/v1/jobs/{job.id}/cancel", headers=tenant.headers)


def _line(upload_id: str, key: str | None, seed: int, **extra) -> dict:
    line = {"upload": upload_id, "manifest": make_manifest(until="ingest", seed=seed), **extra}
    if key is not None:
        line["idempotency_key"] = key
    return line


def test_uploads_are_content_addressed_and_deduplicated_per_tenant(
    api, make_tenant, runtime, small_video
):
    alice, bob = make_tenant("alice"), make_tenant("bob")
    data = small_video.read_bytes()
    first = _upload(api, alice, data)
    assert first.status_code == 201, first.text
    body = first.json()
    assert body["sha256"] == hashlib.sha256(data).hexdigest() and body["size"] == len(data)
    assert body["kind"] == "video" and body["filename"] == "capture.mp4"
    assert (body["probe"]["width"], body["probe"]["height"]) == (320, 240)
    again = _upload(api, alice, data, filename="renamed.mp4")
    assert again.status_code == 200 and again.json()["upload_id"] == body["upload_id"]
    assert runtime.store.list(f"uploads/{alice.tenant_id}/sha256/") == [
        f"uploads/{alice.tenant_id}/sha256/{body['sha256']}/video"
    ]

    theirs = _upload(api, bob, data)  # the same bytes from another tenant: its own upload
    assert theirs.status_code == 201 and theirs.json()["upload_id"] != body["upload_id"]
    own = httpx.get(f"{api.url}/v1/uploads/{body['upload_id']}", headers=alice.headers)
    assert own.status_code == 200 and own.json()["sha256"] == body["sha256"]
    assert (
        httpx.get(f"{api.url}/v1/uploads/{body['upload_id']}", headers=bob.headers).status_code
        == 404
    )

    still = _upload(api, alice, _png(), filename="fixed.png")
    assert still.status_code == 201 and still.json()["kind"] == "image"
    text = _upload(api, alice, b"hello, I am not a video at all")
    assert text.status_code == 422 and "found text" in text.json()["detail"]
    with small_video.open("rb") as fh:
        multipart = httpx.post(
            f"{api.url}/v1/uploads", headers=alice.headers, files={"video": fh}, timeout=60
        )
    assert multipart.status_code == 415 and "curl -T" in multipart.json()["detail"]


def test_a_batch_of_50_lines_with_5_repeated_keys_makes_45_jobs(
    api, make_tenant, runtime, small_video
):
    tenant = make_tenant()
    video = _upload(api, tenant, small_video.read_bytes()).json()
    still = _upload(api, tenant, _png(), filename="fixed.png").json()
    stills = {"fixed": still["upload_id"], "wrist": None}
    lines = [_line(video["upload_id"], f"k-{i}", seed=i, stills=stills) for i in range(45)]
    lines += [lines[i] for i in (3, 7, 11, 19, 44)]  # the same key with the same line: replayed
    try:
        resp = _post_batch(api, tenant, lines)
        assert resp.status_code == 201, resp.text
        batch = resp.json()
        assert resp.headers["Location"] == f"/v1/batches/{batch['batch_id']}"
        results = batch["results"]
        assert [r["line"] for r in results] == list(range(1, 51))
        assert [r["status"] for r in results] == [202] * 45 + [200] * 5
        assert [r["replayed"] for r in results[45:]] == [True] * 5
        by_line = {r["line"]: r["job"]["id"] for r in results}
        assert [by_line[46 + n] for n in range(5)] == [by_line[i + 1] for i in (3, 7, 11, 19, 44)]
        assert len(set(by_line.values())) == 45
        assert batch["counts"] == {"queued": 45} and batch["done"] is False

        jobs = _jobs_of(runtime, tenant)
        assert len(jobs) == 45
        # Every job reads the one stored video; each has its own copy of its stills.
        assert {j.upload_key for j in jobs} == {
            f"uploads/{tenant.tenant_id}/sha256/{video['sha256']}/video"
        }
        assert {j.upload_sha256 for j in jobs} == {video["sha256"]}
        assert runtime.store.get_bytes(still_key(jobs[0].id, "fixed_still")) == _png()
        assert not runtime.store.exists(still_key(jobs[0].id, "wrist_still"))
        assert all(runtime.store.exists(still_key(j.id, "fixed_still")) for j in jobs)
        with runtime.session() as s:
            keys = s.scalar(
                select(func.count())
                .select_from(IdempotencyKey)
                .where(IdempotencyKey.tenant_id == tenant.tenant_id)
            )
        assert keys == 45

        # The whole batch again: every line replays, no job is added.
        replay = _post_batch(api, tenant, lines).json()
        assert {r["status"] for r in replay["results"]} == {200}
        assert len(_jobs_of(runtime, tenant)) == 45

        _cancel_all(api, tenant, runtime)
        status = httpx.get(f"{api.url}/v1/batches/{batch['batch_id']}", headers=tenant.headers)
        assert status.status_code == 200
        report = status.json()
        assert report["counts"] == {"cancelled": 45} and report["done"] is True
        assert len(report["results"]) == 50 and report["line_count"] == 50
        assert all(r["job"]["shards"] >= 1 for r in report["results"])
    finally:
        _cancel_all(api, tenant, runtime)


def test_bad_lines_get_their_own_answer_and_do_not_stop_the_others(
    api, make_tenant, runtime, small_video, tmp_path
):
    tenant = make_tenant()
    video = _upload(api, tenant, small_video.read_bytes()).json()["upload_id"]
    still = _upload(api, tenant, _png(), filename="fixed.png").json()["upload_id"]
    other_still = _upload(api, tenant, _png((200, 0, 0)), filename="other.png").json()
    bad_manifest = make_manifest(until="ingest")
    bad_manifest["cameras"]["fixed"]["intrinsics"]["fx"] = -1
    lines = [
        _line(video, "same-key", seed=1, stills={"fixed": still}),  # 1: 202
        _line("0" * 32, "k-2", seed=2),  # 2: unknown upload id
        '{"upload": "' + video + '", "manifest": {',  # 3: malformed JSON
        {"upload": video, "manifest": bad_manifest, "idempotency_key": "k-4"},  # 4: manifest
        _line(video, "same-key", seed=99, stills={"fixed": still}),  # 5: key reused, other line
        _line(video, "k-6", seed=6, stills={"fixed": video}),  # 6: a video given as a still
        _line(video, "k-7", seed=7, stills={"fixed": other_still["upload_id"]}),  # 7: 202
        _line(video, None, seed=8, stills={"fixed": still}),  # 8: 202, no key
    ]
    try:
        resp = _post_batch(api, tenant, lines)
        assert resp.status_code == 201, resp.text
        results = {r["line"]: r for r in resp.json()["results"]}
        assert {n: r["status"] for n, r in results.items()} == {
            1: 202,
            2: 422,
            3: 422,
            4: 422,
            5: 422,
            6: 422,
            7: 202,
            8: 202,
        }
        assert results[2]["errors"] == [
            {"path": "upload", "message": f"unknown upload id {'0' * 32!r}"}
        ]
        assert "malformed JSON" in results[3]["errors"][0]["message"]
        assert "manifest.cameras.fixed.intrinsics.fx" in {e["path"] for e in results[4]["errors"]}
        assert results[5]["errors"][0]["path"] == "idempotency_key"
        assert "different line" in results[5]["errors"][0]["message"]
        assert results[6]["errors"] == [
            {"path": "stills.fixed", "message": f"upload {video} is video, not image"}
        ]
        # The same video with another still than line 1's: a job with its own still.
        assert results[7]["errors"] == []
        job_of = {n: results[n]["job"]["id"] for n in (1, 7, 8)}
        assert runtime.store.get_bytes(still_key(job_of[1], "fixed_still")) == _png()
        assert runtime.store.get_bytes(still_key(job_of[7], "fixed_still")) == _png((200, 0, 0))
        assert runtime.store.get_bytes(still_key(job_of[8], "fixed_still")) == _png()
        jobs = _jobs_of(runtime, tenant)
        assert sorted(j.id for j in jobs) == sorted(job_of.values())
        with runtime.session() as s:  # refused lines left no key behind
            keys = set(
                s.scalars(
                    select(IdempotencyKey.key).where(IdempotencyKey.tenant_id == tenant.tenant_id)
                ).all()
            )
        assert keys == {"same-key", "k-7"}

        wrong_type = _post_batch(api, tenant, lines[:1], {"Content-Type": "application/json"})
        assert wrong_type.status_code == 415
        empty = _post_batch(api, tenant, ["", "  "])
        assert empty.status_code == 422 and "no lines" in empty.json()["detail"]
    finally:
        _cancel_all(api, tenant, runtime)


def test_jobs_of_one_video_keep_their_own_stills_whatever_came_first(
    api, make_tenant, runtime, small_video
):
    """A first job without stills does not fix the video's stills: later lines with the same
    video may add a fixed still, a wrist still, or other ones, each job reading only its own."""
    tenant = make_tenant()
    video = _upload(api, tenant, small_video.read_bytes()).json()["upload_id"]
    red, blue, green = (
        _upload(api, tenant, _png(c), filename=f"{i}.png").json()["upload_id"]
        for i, c in enumerate([(200, 0, 0), (0, 0, 200), (0, 200, 0)])
    )
    lines = [
        _line(video, "k-1", seed=1),
        _line(video, "k-2", seed=2, stills={"fixed": red}),
        _line(video, "k-3", seed=3, stills={"fixed": blue, "wrist": green}),
    ]
    try:
        results = _post_batch(api, tenant, lines).json()["results"]
        assert [r["status"] for r in results] == [202, 202, 202], results
        first, second, third = (r["job"]["id"] for r in results)
        assert runtime.store.list(f"jobs/{first}/stills/") == []
        assert runtime.store.get_bytes(still_key(second, "fixed_still")) == _png((200, 0, 0))
        assert not runtime.store.exists(still_key(second, "wrist_still"))
        assert runtime.store.get_bytes(still_key(third, "fixed_still")) == _png((0, 0, 200))
        assert runtime.store.get_bytes(still_key(third, "wrist_still")) == _png((0, 200, 0))
    finally:
        _cancel_all(api, tenant, runtime)


def test_a_batch_over_the_line_limit_is_413_and_makes_no_job(
    api, make_tenant, runtime, settings, small_video
):
    tenant = make_tenant()
    video = _upload(api, tenant, small_video.read_bytes()).json()["upload_id"]
    valid = [_line(video, f"k-{i}", seed=i) for i in range(3)]
    lines = valid + ["{}"] * (settings.max_batch_lines + 1 - len(valid))
    resp = _post_batch(api, tenant, lines)
    assert resp.status_code == 413, resp.text
    assert "DREAM_MAX_BATCH_LINES" in resp.json()["detail"]
    assert _jobs_of(runtime, tenant) == []
    with runtime.session() as s:
        batches = s.scalar(
            select(func.count()).select_from(Batch).where(Batch.tenant_id == tenant.tenant_id)
        )
    assert batches == 0


def test_batches_and_uploads_are_tenant_isolated(api, make_tenant, runtime, small_video):
    alice, bob = make_tenant("alice"), make_tenant("bob")
    video = _upload(api, alice, small_video.read_bytes()).json()["upload_id"]
    try:
        batch = _post_batch(api, alice, [_line(video, "k", seed=1)]).json()
        assert batch["results"][0]["status"] == 202
        url = f"{api.url}/v1/batches/{batch['batch_id']}"
        assert httpx.get(url, headers=alice.headers).status_code == 200
        assert httpx.get(url, headers=bob.headers).status_code == 404
        theirs = _post_batch(api, bob, [_line(video, "k", seed=1)]).json()
        assert theirs["results"][0]["status"] == 422
        assert theirs["results"][0]["errors"][0]["message"] == f"unknown upload id {video!r}"
        assert _jobs_of(runtime, bob) == []
        assert httpx.get(f"{api.url}/v1/batches/{batch['batch_id']}").status_code == 401
    finally:
        _cancel_all(api, alice, runtime)


def test_dream_submit_batch_watch_runs_the_jobs_and_a_rerun_makes_none(
    api, workers, make_tenant, runtime, small_video, tmp_path
):
    """Two capture directories as `dream capture synth` lays them out (the same video, other
    manifests): each file is uploaded once, the jobs run ingest on a worker from the shared
    upload, and running the command again replays both lines."""
    tenant = make_tenant()
    workers.start("ingest", "batch-ingest")
    captures = tmp_path / "captures"
    for i in range(2):
        d = captures / f"capture-{i}"
        d.mkdir(parents=True)
        shutil.copy(small_video, d / "capture.mp4")
        manifest = make_manifest(until="ingest", seed=i, ingest={"frame_count": 8})
        (d / "manifest.json").write_text(json.dumps(manifest))
        (d / "fixed_camera.png").write_bytes(_png())
    args = ("submit", "--batch", str(captures), "--api", api.url, "--key", tenant.key)
    run = _dream(*args, "--watch")
    out = run.stdout + run.stderr
    assert run.returncode == 0, out + workers.log_of("batch-ingest")[-3000:]
    # The video once, the still once (the second directory's copies have the same bytes).
    assert out.count(" bytes, new)") == 2 and "already stored" not in out, out
    assert out.count(" 202  job ") == 2 and "succeeded=2" in out, out
    jobs = _jobs_of(runtime, tenant)
    assert [j.status for j in jobs] == ["succeeded", "succeeded"]
    for job in jobs:
        assert runtime.store.exists(f"jobs/{job.id}/ingest/0/probe.json")

    again = _dream(*args)
    assert again.returncode == 0, again.stdout + again.stderr
    assert again.stdout.count(" 200  job ") == 2 and again.stdout.count("(replayed)") == 2
    assert len(_jobs_of(runtime, tenant)) == 2


def test_a_line_whose_broker_send_fails_leaves_no_job_no_line_and_keeps_the_uploads(
    api, make_tenant, runtime, small_video
):
    from services.core.manifest import parse_manifest
    from services.store import repo
    from services.store.models import Upload
    from services.workers.submission import (
        BrokerUnavailable,
        StoredUpload,
        submit_job_from_upload,
    )

    tenant = make_tenant()
    upload_id = _upload(api, tenant, small_video.read_bytes()).json()["upload_id"]
    still_id = _upload(api, tenant, _png(), filename="fixed.png").json()["upload_id"]
    with runtime.session() as s:
        video = StoredUpload.from_record(s.get(Upload, upload_id))
        still = StoredUpload.from_record(s.get(Upload, still_id))
        batch_id = repo.create_batch(s, tenant_id=tenant.tenant_id, line_count=1).id

    def broken_broker(refs):
        made.extend({ref.job_id for ref in refs})
        raise ConnectionError("redis is down")

    made: list[str] = []

    with pytest.raises(BrokerUnavailable):
        submit_job_from_upload(
            runtime,
            tenant_id=tenant.tenant_id,
            manifest=parse_manifest(make_manifest(until="ingest")),
            video=video,
            stills={"fixed_still": still},
            idempotency_key="k-broker",
            enqueue=broken_broker,
            on_created=lambda s, job_id: repo.add_batch_line(
                s, batch_id=batch_id, line=1, status=202, job_id=job_id
            ),
        )
    assert _jobs_of(runtime, tenant) == []
    with runtime.session() as s:
        assert repo.list_batch_lines(s, batch_id=batch_id) == []
        assert repo.get_idempotency_key(s, tenant_id=tenant.tenant_id, key="k-broker") is None
    assert runtime.store.exists(video.key)  # shared by other jobs: never deleted with one
    assert runtime.store.exists(still.key)
    assert len(made) == 1 and runtime.store.list(f"jobs/{made[0]}/stills/") == []
