"""The whole DAG on Celery: a small synthetic capture posted as curl would post it (multipart:
video, manifest, both deployment stills), every stage -- ingest, reconstruct, align,
decompose, taskspec, tamp, augment, render, assemble, publish -- run by real worker processes
(one per pool family, each a prefork parent + child) over the real Postgres, Redis and MinIO,
the dataset pulled with `dream dataset pull` and loaded by lerobot with the expected episode
count."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("lerobot")

from services.synthetic.capture import synthesize_capture
from tests.integration.conftest import ROOT, wait_for
from tests.integration.helpers import run_dream

pytestmark = pytest.mark.e2e

EXAMPLE = ROOT / "examples" / "block_into_bowl"
TARGET_DEMOS = 4
# Worker processes by pool family: the reconstruction pool, the planning pools, the output pools.
POOLS = {
    "heavy": "ingest,reconstruction",
    "planning": "taskspec,tamp,augment",
    "output": "render,assemble",
}


def _post_capture(api, tenant, capture: Path, manifest: dict) -> str:
    with (
        (capture / "capture.mp4").open("rb") as video,
        (capture / "fixed_camera.png").open("rb") as fixed,
        (capture / "wrist_camera.png").open("rb") as wrist,
    ):
        resp = httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": ("capture.mp4", video, "video/mp4"),
                "manifest": ("manifest.json", json.dumps(manifest), "application/json"),
                "fixed_still": ("fixed.png", fixed, "image/png"),
                "wrist_still": ("wrist.png", wrist, "image/png"),
            },
            timeout=120,
        )
    assert resp.status_code == 202, resp.text
    return resp.json()["id"]


def _queue_of(job: dict, stage: str) -> str:
    return next(row["queue"] for row in job["stages"] if row["stage"] == stage)


@pytest.mark.timeout(1800)
def test_the_whole_dag_runs_on_celery_and_the_dataset_loads_in_lerobot(
    api, workers, make_tenant, tmp_path
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    capture = tmp_path / "capture"
    synthesize_capture(EXAMPLE / "scene.json", capture, seed=0, frames=120)
    manifest = json.loads((capture / "manifest.json").read_text())
    manifest.setdefault("generation", {}).update(
        {
            "source_demos": 2,
            "target_demos": TARGET_DEMOS,
            "width": 160,
            "height": 120,
            "splat_preset": "smoke",
            "seed": 3,
        }
    )
    for name, queues in POOLS.items():
        workers.start(queues, name)
    tenant = make_tenant("celery-e2e")
    job_id = _post_capture(api, tenant, capture, manifest)

    def finished():
        job = httpx.get(f"{api.url}/v1/jobs/{job_id}", headers=tenant.headers, timeout=30).json()
        return job if job["status"] in ("succeeded", "failed", "cancelled") else None

    job = wait_for(finished, timeout=1500, interval=2.0, what=f"job {job_id}")
    ran_on = {row["stage"]: row["worker_id"] for row in job["stages"]}
    assert job["status"] == "succeeded", (
        job.get("error"),
        [(r["stage"], r["shard"], r["state"], r.get("error")) for r in job["stages"]],
        {name: workers.log_of(name)[-3000:] for name in POOLS},
    )
    assert {"ingest", "reconstruct", "align", "decompose", "tamp", "render", "publish"} <= set(
        ran_on
    )
    # Every stage ran in a worker process (host:pid), the pool families in different ones.
    by_family = {
        name: {w for stage, w in ran_on.items() if _queue_of(job, stage) in queues.split(",")}
        for name, queues in POOLS.items()
    }
    assert all(by_family.values()) and None not in set(ran_on.values()), by_family
    assert not set.intersection(*by_family.values()), by_family

    out = tmp_path / "pulled"
    pulled = run_dream(
        "dataset", "pull", job_id, "--to", str(out), timeout=300,
        DREAM_API_URL=api.url, DREAM_API_KEY=tenant.key,
    )  # fmt: skip
    assert pulled.returncode == 0, pulled.stderr
    info = json.loads((out / "meta" / "info.json").read_text())
    dataset = LeRobotDataset(f"dream/{job_id}", root=out)
    assert dataset.num_episodes == TARGET_DEMOS == info["total_episodes"]
    assert len(dataset) == info["total_frames"] > 0
    frame = dataset[0]
    assert any(k.startswith("observation.images.") for k in frame)
