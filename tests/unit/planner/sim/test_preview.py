"""Unit tests of the scene preview (services/planner/sim/preview.py): the exact camera model
and the files `dream scene compose` writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from services.core.camera import pose_to_matrix, project_points
from services.core.errors import InvalidInput
from services.core.manifest import Intrinsics
from services.core.scene import SceneDescription
from services.planner.sim.preview import render_preview, write_scene_preview
from tests.factories.scene import error_paths, make_manifest_dict, make_scene, with_object


def test_preview_uses_the_exact_camera_model(tmp_path):
    scene = make_scene()
    png = render_preview(scene, tmp_path / "preview.png")
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    intr: Intrinsics = scene.cameras.fixed.intrinsics
    assert image.shape == (intr.height, intr.width, 3)
    camera = pose_to_matrix(scene.cameras.fixed.extrinsics)
    # The top face centre of the blue block lands on blue pixels; 2.5 cm beside the block
    # (on the table) the colour is not blue.
    (u, v), (u_off, v_off) = project_points([[0.5, 0.1, 0.04], [0.5, 0.145, 0.0]], intr, camera)
    r, g, b = image[round(v), round(u)]
    assert b > r + 60 and b > g + 40
    r, g, b = image[round(v_off), round(u_off)]
    assert not (b > r + 60 and b > g + 40)


def test_write_scene_preview_writes_scene_and_preview(tmp_path):
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict()))
    scene_path, preview_path = write_scene_preview(manifest_path, tmp_path / "out")
    scene = SceneDescription.model_validate_json(scene_path.read_text())
    assert scene == make_scene()
    assert Image.open(preview_path).size == (320, 240)


def test_write_scene_preview_refuses_an_invalid_manifest_scene(tmp_path):
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict(objects=with_object(0, asset="x"))))
    with pytest.raises(InvalidInput) as exc:
        write_scene_preview(manifest_path, tmp_path / "out")
    assert error_paths(exc) == ["objects[0].asset"]
    assert not (tmp_path / "out" / "scene.json").exists()


def test_write_scene_preview_resolves_mesh_paths_next_to_the_manifest(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(30.0, 30.0, 30.0)).export(tmp_path / "crate.obj")  # mm
    objects = with_object(0, asset="crate.obj", size_m=[0.03, 0.03, 0.03])
    objects[0]["initial_pose"] = {"position": [0.5, 0.1, 0.015]}
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict(objects=objects)))
    scene_path, _ = write_scene_preview(manifest_path, tmp_path / "out")
    scene = SceneDescription.model_validate_json(scene_path.read_text())
    assert scene.objects[0].asset == str(tmp_path / "crate.obj")


