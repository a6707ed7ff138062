"""Users' own objects against the real Postgres, Redis and MinIO (issue 21 item 1): a mesh part
over a limit, unreadable, flat or not a mesh, and a manifest naming `upload:x` without its part,
are each a 422 naming the part (nothing stored); a job with one uploaded textured GLB plans,
augments and renders with it embedded, and runs through the API into Celery workers."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select

from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.store.models import Job, StageRun
from services.workers.submission import (
    UploadedObject,
    UploadedVideo,
    object_part_key,
    submit_job,
)
from tests.factories.manifest import make_manifest
from tests.factories.object_job import CUBE_SIZE, make_textured_glb
from tests.integration.conftest import start_api, stop_process, wait_for
from tests.integration.helpers import enqueue_strict, job_finished, job_state

pytest.importorskip("pybullet")

# A cheap DAG that resolves the uploaded object in every stage that uses assets.
PLANNING_DAG = [
    DagNode("taskspec", Queue.TASKSPEC, (), 1),
    DagNode("tamp", Queue.TAMP, ("taskspec",), 1),
    DagNode("augment", Queue.AUGMENT, ("tamp",), 1),
    DagNode("render", Queue.RENDER, ("augment",), 1),
]
SIZE = CUBE_SIZE


def object_manifest(**generation) -> dict:
    """The demo manifest with its block replaced by the uploaded mesh `cube`."""
    data = make_manifest(**generation)
    data["objects"][0]["asset"] = "upload:cube"
    data["objects"][0]["size_m"] = list(SIZE)
    return data


@pytest.fixture(scope="module")
def strict_api(settings, tmp_path_factory):
    """An API whose meshes may have at most 200 triangles."""
    server = start_api(tmp_path_factory.mktemp("api-objects"), DREAM_MAX_MESH_TRIANGLES="200")
    yield server
    stop_process(server.process)


def _post(api, tenant, video: Path, manifest: dict, **parts: tuple[str, bytes]):
    with video.open("rb") as fh:
        files = {
            "video": ("capture.mp4", fh, "video/mp4"),
            "manifest": ("manifest.json", json.dumps(manifest), "application/json"),
            **{
                part: (name, data, "application/octet-stream")
                for part, (name, data) in parts.items()
            },
        }
        return httpx.post(f"{api.url}/v1/jobs", headers=tenant.headers, files=files, timeout=120)


def _jobs_of(runtime, tenant) -> int:
    with runtime.session() as s:
        return s.scalar(select(func.count()).where(Job.tenant_id == tenant.tenant_id))


def test_bad_object_parts_are_422_naming_the_part(
    strict_api, make_tenant, runtime, small_video, tmp_path
):
    tenant = make_tenant("objects-bad")
    sphere = tmp_path / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=2).export(sphere)  # 320 triangles > 200
    flat = tmp_path / "flat.ply"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).export(flat)
    cases = {
        "over a limit": (sphere.name, sphere.read_bytes(), "DREAM_MAX_MESH_TRIANGLES"),
        "unreadable": ("cube.glb", b"glTF" + b"\x02\x00\x00\x00" + b"\xff" * 300, "unreadable"),
        "zero volume": (flat.name, flat.read_bytes(), "zero volume"),
        "not a mesh": ("cube.glb", b"\x89PNG\r\n\x1a\n" + b"\0" * 64, "not a mesh"),
    }
    for case, (filename, data, expected) in cases.items():
        r = _post(
            strict_api,
            tenant,
            small_video,
            object_manifest(),
            **{"object_mesh.cube": (filename, data)},
        )
        assert r.status_code == 422, (case, r.text)
        body = r.json()
        assert expected in body["detail"], (case, body)
        assert body["errors"][0]["path"] == "body.object_mesh.cube", (case, body)
    # upload:cube with no part, and a part no object names.
    r = _post(strict_api, tenant, small_video, object_manifest())
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["path"] == "objects.0.asset"
    assert "object_mesh.cube" in r.json()["errors"][0]["message"]
    glb = make_textured_glb(tmp_path / "cube.glb").read_bytes()
    r = _post(
        strict_api, tenant, small_video, make_manifest(), **{"object_mesh.cube": ("c.glb", glb)}
    )
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["path"] == "body.object_mesh.cube"
    assert _jobs_of(runtime, tenant) == 0


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_an_uploaded_glb_is_planned_augmented_and_rendered_embedded(
    tmp_path, small_video, monkeypatch
):
    from services.assets import get_asset
    from services.workers.executor import local_tenant_id, open_embedded, run_embedded

    glb = make_textured_glb(tmp_path / "cube.glb")
    manifest = parse_manifest(
        object_manifest(
            source_demos=1, target_demos=1, width=64, height=48, fps=10, seed=5,
            replay_check_episodes=0,
        )
    )  # fmt: skip
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    obj = UploadedObject("object_mesh.cube", glb, glb.stat().st_size, "0" * 64, "glb", glb.name)
    run = run_embedded(
        small_video,
        manifest,
        workdir=tmp_path / "rt",
        show_progress=False,
        objects={obj.part: obj},
        dag=PLANNING_DAG,
    )
    assert (run.status, run.error) == ("succeeded", None)
    rt = open_embedded(run.workdir)
    tenant_id = local_tenant_id(rt)
    assert rt.store.list(object_part_key(tenant_id, run.job_id, "object_mesh.cube", "glb"))
    with rt.session() as s:
        rows = {
            r.stage: r for r in s.scalars(select(StageRun).where(StageRun.job_id == run.job_id))
        }
    assert rows["tamp"].metrics["demos"] == 1
    assert rows["render"].metrics["episodes"] == 1
    assert rows["render"].metrics["splats"] == "mesh fallback"
    scene = json.loads(rt.store.get_bytes(f"jobs/{run.job_id}/taskspec/0/scene.json"))
    assert scene["objects"][0]["asset"] == "upload:cube"
    asset = get_asset("upload:cube")  # registered in this process by the embedded shards
    assert np.allclose(asset.native_size_m, SIZE, atol=1e-6) and asset.collision_meshes


def test_embedded_runs_refuse_object_parts_that_do_not_match_the_manifest(tmp_path, small_video):
    """run_embedded checks the parts like the API does, before anything is stored."""
    from services.core.errors import InvalidInput
    from services.workers.executor import run_embedded

    glb = make_textured_glb(tmp_path / "cube.glb")
    obj = UploadedObject("object_mesh.mug", glb, glb.stat().st_size, "0" * 64, "glb", glb.name)
    with pytest.raises(InvalidInput) as caught:
        run_embedded(
            small_video,
            parse_manifest(object_manifest()),
            workdir=tmp_path / "rt",
            show_progress=False,
            objects={obj.part: obj},
        )
    paths = {e["path"] for e in caught.value.errors}
    assert paths == {"objects.0.asset", "body.object_mesh.mug"}, caught.value.errors
    assert not (tmp_path / "rt").exists()


@pytest.mark.e2e
@pytest.mark.timeout(1200)
def test_an_uploaded_glb_runs_through_the_api_and_celery_workers(
    api, workers, make_tenant, runtime, small_video, tmp_path
):
    """Distributed: the multipart job (until taskspec) and the planning DAG (taskspec, tamp,
    augment, render of one episode) run in a Celery worker process that registers the
    uploaded mesh itself from the object store."""
    workers.start("ingest,taskspec,tamp,augment,render", "objects")
    tenant = make_tenant("objects-celery")
    glb = make_textured_glb(tmp_path / "cube.glb")
    generation = {"source_demos": 1, "target_demos": 1, "width": 64, "height": 48, "fps": 10}
    generation |= {"seed": 5, "replay_check_episodes": 0}
    r = _post(
        api,
        tenant,
        small_video,
        object_manifest(until="taskspec", **generation),
        **{"object_mesh.cube": ("cube.glb", glb.read_bytes())},
    )
    assert r.status_code == 202, r.text
    api_job = r.json()["id"]
    assert runtime.store.list(object_part_key(tenant.tenant_id, api_job, "object_mesh.cube", "glb"))
    obj = UploadedObject("object_mesh.cube", glb, glb.stat().st_size, "1" * 64, "glb", glb.name)
    planned = submit_job(
        runtime,
        tenant_id=tenant.tenant_id,
        manifest=parse_manifest(object_manifest(**generation)),
        video=UploadedVideo.from_path(small_video),
        enqueue=enqueue_strict,
        dag=PLANNING_DAG,
        objects={obj.part: obj},
    ).job_id
    for job_id in (api_job, planned):
        job = wait_for(
            lambda job_id=job_id: job_finished(runtime, job_id),
            timeout=1000,
            interval=2.0,
            what=f"job {job_id}",
        )
        _, rows = job_state(runtime, job_id)
        assert job.status == "succeeded", (
            job.error,
            [(r.stage, r.state, r.error) for r in rows],
            workers.log_of("objects")[-3000:],
        )
    scene = json.loads(runtime.store.get_bytes(f"jobs/{api_job}/taskspec/0/scene.json"))
    assert scene["objects"][0]["asset"] == "upload:cube"
    rows = {r.stage: r for r in job_state(runtime, planned)[1]}
    assert rows["render"].metrics["episodes"] == 1 and rows["render"].worker_id
