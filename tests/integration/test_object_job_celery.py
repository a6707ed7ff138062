"""A job with a user's own objects on Celery (issue 21 acceptance, distributed): the
block_into_bowl capture posted as curl would post it, with an uploaded textured GLB
(object_mesh.cube) and a banana orbit (object_video.banana) as multipart parts; the whole DAG
-- object on the reconstruction pool, then ingest ... publish -- runs in real worker processes
(one per pool family) over the real Postgres, Redis and MinIO, the renders draw the banana with
its own splat, and the pulled dataset loads in lerobot. 1262 s on 2 cores at load 5-7 (the object
stage 624 s of it): slow."""

from __future__ import annotations

import json

import httpx
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("lerobot")

from tests.factories.object_job import GENERATION, TARGET_DEMOS, make_object_job_inputs
from tests.integration.conftest import wait_for
from tests.integration.helpers import run_dream

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(3600)]

POOLS = {
    "heavy": "ingest,reconstruction",
    "planning": "taskspec,tamp,augment",
    "output": "render,assemble",
}


def test_a_job_with_an_uploaded_mesh_and_an_object_video_runs_on_celery(
    api, workers, make_tenant, tmp_path
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    inputs = make_object_job_inputs(tmp_path / "inputs", **GENERATION)
    for name, queues in POOLS.items():
        workers.start(queues, name)
    tenant = make_tenant("objects-dag")
    capture = inputs.capture
    with (
        inputs.video.open("rb") as video,
        (capture / "fixed_camera.png").open("rb") as fixed,
        (capture / "wrist_camera.png").open("rb") as wrist,
        inputs.glb.open("rb") as glb,
        inputs.banana_video.open("rb") as orbit,
    ):
        resp = httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": ("capture.mp4", video, "video/mp4"),
                "manifest": ("manifest.json", json.dumps(inputs.manifest), "application/json"),
                "fixed_still": ("fixed.png", fixed, "image/png"),
                "wrist_still": ("wrist.png", wrist, "image/png"),
                "object_mesh.cube": ("cube.glb", glb, "model/gltf-binary"),
                "object_video.banana": ("banana.mp4", orbit, "video/mp4"),
            },
            timeout=300,
        )
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]

    def finished():
        job = httpx.get(f"{api.url}/v1/jobs/{job_id}", headers=tenant.headers, timeout=30).json()
        return job if job["status"] in ("succeeded", "failed", "cancelled") else None

    job = wait_for(finished, timeout=3300, interval=5.0, what=f"job {job_id}")
    assert job["status"] == "succeeded", (
        job.get("error"),
        [(r["stage"], r["shard"], r["state"], r.get("error")) for r in job["stages"]],
        {name: workers.log_of(name)[-3000:] for name in POOLS},
    )
    stages = {(r["stage"], r["shard"]): r for r in job["stages"]}
    obj = stages[("object", 0)]
    assert obj["queue"] == "reconstruction" and obj["worker_id"]
    assert obj["metrics"]["object"] == "banana"
    assert all(g["passed"] for g in obj["metrics"]["gates"]), obj["metrics"]["gates"]
    renders = [r for (stage, _), r in stages.items() if stage == "render"]
    assert renders and all(r["worker_id"] for r in renders)
    for r in renders:  # the banana drawn with its captured splat, in another process
        assert r["metrics"]["splats"] == "reconstruction"
        assert set(r["metrics"]["captured_splats"]) == {"banana"}
        assert r["metrics"]["captured_splats"]["banana"] > 0

    out = tmp_path / "pulled"
    pulled = run_dream(
        "dataset", "pull", job_id, "--to", str(out), timeout=300,
        DREAM_API_URL=api.url, DREAM_API_KEY=tenant.key,
    )  # fmt: skip
    assert pulled.returncode == 0, pulled.stderr
    dataset = LeRobotDataset(f"dream/{job_id}", root=out)
    assert dataset.num_episodes == TARGET_DEMOS
