"""A job with a user's own objects end to end, embedded (issue 21 acceptance): an uploaded
textured GLB cube (object_mesh.cube) and a banana orbit video (object_video.banana) in the
block_into_bowl workspace. The whole DAG runs -- object (the banana's SfM + splat + meshes),
ingest, reconstruct, align, decompose, taskspec, tamp, augment, render, assemble, publish --
and the dataset's episodes are drawn with the banana's own splat, not a mesh sampled into one.
1647 s on 2 cores at load 6-10 (the object stage 904 s of it, the inputs 161 s): slow."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("lerobot")

from services.core.manifest import parse_manifest
from services.store.models import StageRun
from services.workers.submission import UploadedObject, sha256_of_file
from tests.factories.object_job import GENERATION, TARGET_DEMOS, make_object_job_inputs

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(2400)]

# Every gate the object stage reports must pass (services/reconstruction/objects).
OBJECT_GATES = {"registered_fraction", "object_cluster_size", "extent_ratio_error"}


def object_parts(glb: Path, video: Path) -> dict[str, UploadedObject]:
    """The job's object parts as the API hands them to submit_job."""
    return {
        part: UploadedObject(part, path, path.stat().st_size, sha256_of_file(path), fmt, path.name)
        for part, path, fmt in (
            ("object_mesh.cube", glb, "glb"),
            ("object_video.banana", video, "mp4"),
        )
    }


def test_an_uploaded_mesh_and_an_object_video_make_a_dataset(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from services.dataset.contact_sheet import write_contact_sheet
    from services.renderer.ply import read_ply
    from services.workers.executor import open_embedded, run_embedded

    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    inputs = make_object_job_inputs(tmp_path / "inputs", **GENERATION)
    run = run_embedded(
        inputs.video,
        parse_manifest(inputs.manifest),
        workdir=tmp_path / "rt",
        show_progress=False,
        stills={
            name: (inputs.capture / f"{camera}_camera.png").read_bytes()
            for name, camera in (("fixed_still", "fixed"), ("wrist_still", "wrist"))
        },
        objects=object_parts(inputs.glb, inputs.banana_video),
    )
    assert (run.status, run.error) == ("succeeded", None), run.report
    rt = open_embedded(run.workdir)
    with rt.session() as s:
        rows = s.scalars(select(StageRun).where(StageRun.job_id == run.job_id)).all()
    by_stage = {r.stage: r for r in rows}
    assert {"object", "reconstruct", "decompose", "taskspec", "render", "publish"} <= set(by_stage)
    assert all(r.state == "succeeded" for r in rows), [(r.stage, r.state) for r in rows]

    # The object stage reconstructed the banana and every gate passed, at its size.
    obj = by_stage["object"].metrics
    assert obj["object"] == "banana"
    gates = {g["name"]: g for g in obj["gates"]}
    assert set(gates) >= OBJECT_GATES and all(g["passed"] for g in gates.values()), gates
    assert np.allclose(sorted(obj["extent_m"]), sorted(inputs.banana_size_m), rtol=0.3)

    # The scene names both uploads; the planner moved the cube, the banana was in the world.
    scene = json.loads(rt.store.get_bytes(f"jobs/{run.job_id}/taskspec/0/scene.json"))
    assets = {o["name"]: o["asset"] for o in scene["objects"]}
    assert assets["green_cube"] == "upload:cube" and assets["banana"] == "upload:banana"
    assert by_stage["tamp"].metrics["demos"] == 1

    # Rendering drew the reconstruction, with the banana's own splat (every Gaussian of the
    # object stage's splat.ply, not a mesh sampled into splats).
    render = [r for r in rows if r.stage == "render"]
    splat = tmp_path / "banana.ply"
    rt.store.get_file(f"jobs/{run.job_id}/object/0/splat.ply", splat)
    for row in render:
        assert row.metrics["splats"] == "reconstruction"
        assert row.metrics["captured_splats"] == {"banana": int(read_ply(splat).means.shape[0])}
    assert sum(r.metrics["episodes"] for r in render) == TARGET_DEMOS

    # The published dataset loads in lerobot with its episodes; its contact sheet is written.
    assert run.dataset_dir is not None
    dataset = LeRobotDataset(f"dream/{run.job_id}", root=run.dataset_dir)
    assert dataset.num_episodes == TARGET_DEMOS
    episodes, frames, sheet = write_contact_sheet(
        run.dataset_dir, f"dream/{run.job_id}", run.workdir / "contact_sheet.png"
    )
    assert episodes == TARGET_DEMOS and frames == len(dataset) > 0 and sheet.is_file()
