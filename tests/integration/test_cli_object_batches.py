"""`dream submit --batch` carrying a user's object files (issue 21) against the real API,
Postgres, Redis and MinIO: a .jsonl line's "objects" and a capture directory's
object_mesh.<name>.<ext> files are uploaded through /v1/uploads first and sent by id, the job
holds the mesh as its object part, and a rerun replays the line (bad "objects" lines:
tests/unit/cli/test_submit_batch_objects.py)."""

from __future__ import annotations

import json
import shutil

import httpx
from sqlalchemy import select

from services.store.models import Job
from services.workers.submission import object_part_key
from tests.factories.manifest import make_manifest
from tests.factories.object_job import CUBE_SIZE, make_textured_glb
from tests.integration.helpers import run_dream as _dream


def _cube_manifest(seed: int) -> dict:
    data = make_manifest(until="ingest", seed=seed, ingest={"frame_count": 8})
    data["objects"][0].update(asset="upload:cube", size_m=list(CUBE_SIZE))
    return data


def _jobs_of(runtime, tenant) -> list[Job]:
    with runtime.session() as s:
        return list(s.scalars(select(Job).where(Job.tenant_id == tenant.tenant_id)).all())


def test_dream_submit_batch_uploads_object_files_and_sends_their_ids(
    api, make_tenant, runtime, small_video, tmp_path
):
    tenant = make_tenant("cli-objects")
    glb = make_textured_glb(tmp_path / "cube.glb")
    shutil.copy(small_video, tmp_path / "capture.mp4")
    (tmp_path / "manifest.json").write_text(json.dumps(_cube_manifest(seed=1)))
    lines = tmp_path / "batch.jsonl"
    line = {"video": "capture.mp4", "manifest": "manifest.json"}
    lines.write_text(json.dumps(line | {"objects": {"object_mesh.cube": "cube.glb"}}) + "\n")
    # A capture directory: the object file by its part name.
    capture = tmp_path / "captures" / "capture-0"
    capture.mkdir(parents=True)
    shutil.copy(small_video, capture / "capture.mp4")
    (capture / "manifest.json").write_text(json.dumps(_cube_manifest(seed=2)))
    shutil.copy(glb, capture / "object_mesh.cube.glb")
    auth = ("--api", api.url, "--key", tenant.key)
    try:
        run = _dream("submit", "--batch", str(lines), *auth)
        out = run.stdout + run.stderr
        assert run.returncode == 0, out
        assert out.count(" bytes, new)") == 2 and " 202  job " in out, out  # video + mesh
        directory = _dream("submit", "--batch", str(tmp_path / "captures"), *auth)
        out = directory.stdout + directory.stderr
        assert directory.returncode == 0, out
        assert out.count("already stored") == 2 and " 202  job " in out, out  # same bytes
        jobs = _jobs_of(runtime, tenant)
        assert len(jobs) == 2
        for job in jobs:
            part = object_part_key(tenant.tenant_id, job.id, "object_mesh.cube", "glb")
            assert runtime.store.get_bytes(part) == glb.read_bytes()
        # The same line again: replayed, no new job (the key covers the object's bytes).
        again = _dream("submit", "--batch", str(lines), *auth)
        assert again.returncode == 0 and "(replayed)" in again.stdout, again.stdout
        assert len(_jobs_of(runtime, tenant)) == 2
    finally:
        for job in _jobs_of(runtime, tenant):
            httpx.post(f"{api.url}/v1/jobs/{job.id}/cancel", headers=tenant.headers)
