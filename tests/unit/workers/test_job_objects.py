"""Unit tests of a job's uploaded objects on a worker (services/workers/job_objects.py): an
`object` stage output (object frame resting on z = 0) is registered as a library asset centred
on its bounding box with its convex pieces, its splat recentred the same way and scaled to the
scene object's size, and an `upload:` name with neither part nor capture fails the shard."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from services.assets import get_asset
from services.core.errors import StageError
from services.core.manifest import parse_manifest
from services.renderer.mesh_gaussians import mesh_to_gaussians
from services.renderer.ply import write_ply
from services.scene.compose import compose_scene
from services.workers.executor import open_embedded
from services.workers.job_objects import captured_object_splats, register_job_objects
from services.workers.registry import ShardContext
from tests.factories.manifest import make_manifest

SIZE = (0.06, 0.05, 0.08)


def capture_output(directory, size=SIZE):
    """What the `object` stage writes, from a real mesh: a box resting on z = 0, centred in
    x/y, its splat sampled from it, one convex piece."""
    box = trimesh.creation.box(extents=size)
    box.apply_translation([0.0, 0.0, size[2] / 2])
    (directory / "collision").mkdir(parents=True)
    box.export(directory / "visual.obj")
    box.convex_hull.export(directory / "collision" / "piece_000.obj")
    write_ply(mesh_to_gaussians(box, spacing_m=0.01, seed=0), directory / "splat.ply")
    (directory / "report.json").write_text(json.dumps({"passed": True, "gates": []}))
    (directory / "object.json").write_text(json.dumps({"name": "jar", "object": "blue_block"}))


def make_ctx(tmp_path, rt, stage="render", size=SIZE):
    data = make_manifest()
    data["objects"][0]["asset"] = "upload:jar"
    data["objects"][0]["size_m"] = list(size)
    return ShardContext(
        job_id="j",
        tenant_id="t",
        stage=stage,
        shard=0,
        shards=1,
        attempt=1,
        manifest=parse_manifest(data),
        upload_key="uploads/t/j/capture.mp4",
        store=rt.store,
        workdir=tmp_path / "work",
        stage_shards={"object": 1, stage: 1},
    )


def test_a_capture_is_registered_centred_and_its_splat_replaces_the_mesh(tmp_path, monkeypatch):
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    rt = open_embedded(tmp_path / "rt")
    out = tmp_path / "out"
    capture_output(out)
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        rt.store.put_file(f"jobs/j/object/0/{path.relative_to(out).as_posix()}", path)
    rt.store.put_bytes("uploads/t/j/objects/object_video.jar.mp4", b"video bytes")
    (tmp_path / "work").mkdir()
    ctx = make_ctx(tmp_path, rt)
    registered = register_job_objects(ctx)
    assert list(registered) == ["blue_block"] and registered["blue_block"].splat.is_file()
    asset = get_asset("upload:jar")
    assert np.allclose(asset.native_size_m, SIZE, atol=1e-6)
    visual = trimesh.load(asset.visual_mesh, force="mesh")
    assert np.allclose(visual.bounds.mean(axis=0), 0.0, atol=1e-6)  # the library's frame
    [hull] = asset.collision_hulls
    assert np.allclose(hull.min(axis=0), -np.asarray(SIZE) / 2, atol=1e-6)
    scene = compose_scene(ctx.manifest)
    splats = captured_object_splats(ctx, scene)
    means = splats["blue_block"].means.numpy()
    centre = (means.max(axis=0) + means.min(axis=0)) / 2  # samples reach every face
    assert np.allclose(centre, 0.0, atol=1e-3)  # not resting on z = 0 any more
    assert np.allclose(np.ptp(means, axis=0), SIZE, atol=5e-3)
    # The same capture for a twice-as-large object: the splat is scaled with it.
    big = make_ctx(tmp_path, rt, stage="augment", size=tuple(2 * v for v in SIZE))
    splats = captured_object_splats(big, compose_scene(big.manifest))
    extent = np.ptp(splats["blue_block"].means.numpy(), axis=0)
    assert np.allclose(extent, np.multiply(SIZE, 2), atol=1e-2)


def test_an_upload_name_without_part_or_capture_fails_the_shard(tmp_path, monkeypatch):
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    rt = open_embedded(tmp_path / "rt")
    (tmp_path / "work").mkdir()
    with pytest.raises(StageError, match=r"neither object_mesh\.jar nor a reconstructed"):
        register_job_objects(make_ctx(tmp_path, rt))
