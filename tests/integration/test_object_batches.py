"""Object uploads in batch lines against the real API, Postgres, Redis and MinIO (issue 21 item 1,
"the batch API accepts the same by upload id"): a mesh is an upload of its own (checked like an
object_mesh part), a line names it with "objects": {"object_mesh.<name>": ID} (a video upload
with object_video.<name>), each line's mismatches are its own 422, another tenant's upload id is
an unknown one, and a mesh line's job registers the copied mesh in a Celery worker."""

from __future__ import annotations

import json

import httpx
import pytest
import trimesh
from sqlalchemy import select

from services.store.models import StageRun
from services.workers.submission import object_part_key
from tests.factories.manifest import make_manifest
from tests.factories.object_job import CUBE_SIZE as SIZE
from tests.factories.object_job import make_textured_glb
from tests.integration.conftest import wait_for
from tests.integration.helpers import job_finished, job_state, post_raw_upload

NDJSON = {"Content-Type": "application/x-ndjson"}


def _post_batch(api, tenant, lines: list[dict]) -> httpx.Response:
    body = "\n".join(json.dumps(line) for line in lines)
    return httpx.post(
        f"{api.url}/v1/batches",
        content=body.encode(),
        headers={**tenant.headers, **NDJSON},
        timeout=120,
    )


def _manifest(name: str = "cube", **generation) -> dict:
    data = make_manifest(**generation)
    data["objects"][0]["asset"] = f"upload:{name}"
    data["objects"][0]["size_m"] = list(SIZE)
    return data


def _cancel(api, tenant, job_ids) -> None:
    """Jobs these tests make need not run: cancel them so no later test's worker picks them up."""
    for job_id in job_ids:
        httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=tenant.headers)


def test_a_mesh_is_an_upload_checked_like_an_object_mesh_part(api, make_tenant, tmp_path):
    tenant = make_tenant("mesh-upload")
    glb = make_textured_glb(tmp_path / "cube.glb").read_bytes()
    first = post_raw_upload(api, tenant, glb, "cube.glb")
    assert first.status_code == 201, first.text
    body = first.json()
    assert body["kind"] == "mesh" and body["probe"]["format"] == "glb"
    assert body["probe"]["volume"] > 0 and body["probe"]["textured"] is True
    assert post_raw_upload(api, tenant, glb, "again.glb").json()["upload_id"] == body["upload_id"]
    flat = tmp_path / "flat.ply"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).export(flat)
    refused = post_raw_upload(api, tenant, flat.read_bytes(), "flat.ply")
    assert refused.status_code == 422, refused.text
    assert "zero volume" in refused.json()["detail"]


def test_batch_lines_name_object_uploads_by_id_each_line_on_its_own(
    api, make_tenant, runtime, small_video, tmp_path
):
    alice, bob = make_tenant("objects-alice"), make_tenant("objects-bob")
    glb = make_textured_glb(tmp_path / "cube.glb").read_bytes()
    video = post_raw_upload(api, alice, small_video.read_bytes(), "capture.mp4").json()["upload_id"]
    mesh = post_raw_upload(api, alice, glb, "cube.glb").json()["upload_id"]
    bobs_glb = make_textured_glb(tmp_path / "b.glb", seed=1).read_bytes()
    bobs_mesh = post_raw_upload(api, bob, bobs_glb, "b.glb").json()["upload_id"]
    until = _manifest(until="ingest")
    extra = {"object_mesh.cube": mesh, "object_mesh.x": mesh}  # a part no object names
    lines = [
        {"upload": video, "manifest": until, "objects": {"object_mesh.cube": mesh}},
        {"upload": video, "manifest": until},  # upload:cube, no object
        {"upload": video, "manifest": until, "objects": {"object_mesh.cube": "no-such-id"}},
        {"upload": video, "manifest": until, "objects": {"object_mesh.cube": bobs_mesh}},
        {"upload": video, "manifest": until, "objects": {"object_video.cube": mesh}},
        {"upload": video, "manifest": until, "objects": extra},
        {"upload": video, "manifest": until, "objects": {"mesh.cube": mesh}},
        {"upload": video, "manifest": _manifest(), "objects": {"object_video.cube": video}},
    ]  # fmt: skip
    r = _post_batch(api, alice, lines)
    assert r.status_code == 201, r.text
    results = r.json()["results"]
    jobs = [res["job"]["id"] for res in results if res["job"]]
    try:
        assert [res["status"] for res in results] == [202, 422, 422, 422, 422, 422, 422, 202]
        errors = [{e["path"]: e["message"] for e in res["errors"]} for res in results]
        assert "object_mesh.cube" in errors[1]["manifest.objects.0.asset"]
        assert errors[2] == {"objects.object_mesh.cube": "unknown upload id 'no-such-id'"}
        # another tenant's upload is indistinguishable from a missing one
        assert errors[3] == {"objects.object_mesh.cube": f"unknown upload id {bobs_mesh!r}"}
        assert errors[4] == {"objects.object_video.cube": f"upload {mesh} is mesh, not video"}
        assert list(errors[5]) == ["objects.object_mesh.x"]
        assert "object_mesh.<name>" in errors[6]["objects"]
        mesh_job, video_job = jobs
        part = object_part_key(alice.tenant_id, mesh_job, "object_mesh.cube", "glb")
        assert runtime.store.get_bytes(part) == glb
        assert runtime.store.list(
            object_part_key(alice.tenant_id, video_job, "object_video.cube", "mp4")
        )
        with runtime.session() as s:
            stages = set(
                s.scalars(select(StageRun.stage).where(StageRun.job_id == video_job)).all()
            )
        assert {"object", "decompose", "render"} <= stages  # one object shard per object video
        # bob's upload was never copied into one of alice's jobs, nor bob given a job
        assert all("/sha256/" in k for k in runtime.store.list(f"uploads/{bob.tenant_id}/"))
    finally:
        _cancel(api, alice, jobs)


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_batch_lines_uploaded_mesh_is_registered_by_a_celery_worker(
    api, workers, make_tenant, runtime, small_video, tmp_path
):
    """Distributed: the line's job (until taskspec) runs in a Celery worker process, which
    builds the mesh copied from the upload into the job's object parts."""
    workers.start("ingest,taskspec", "objects-batch")
    tenant = make_tenant("objects-batch")
    video = post_raw_upload(api, tenant, small_video.read_bytes(), "capture.mp4").json()[
        "upload_id"
    ]
    glb = make_textured_glb(tmp_path / "cube.glb").read_bytes()
    mesh = post_raw_upload(api, tenant, glb, "cube.glb").json()["upload_id"]
    line = {
        "upload": video,
        "manifest": _manifest(until="taskspec", seed=5),
        "objects": {"object_mesh.cube": mesh},
    }
    r = _post_batch(api, tenant, [line])
    assert r.status_code == 201 and r.json()["results"][0]["status"] == 202, r.text
    job_id = r.json()["results"][0]["job"]["id"]
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=500, interval=2.0, what="job")
    _, rows = job_state(runtime, job_id)
    assert job.status == "succeeded", (
        job.error,
        [(r.stage, r.state, r.error) for r in rows],
        workers.log_of("objects-batch")[-3000:],
    )
    scene = json.loads(runtime.store.get_bytes(f"jobs/{job_id}/taskspec/0/scene.json"))
    assert scene["objects"][0]["asset"] == "upload:cube"
    assert any(r.stage == "taskspec" and r.worker_id for r in rows)
