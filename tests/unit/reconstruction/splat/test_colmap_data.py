"""COLMAP model -> training data: cameras project like COLMAP's own."""

from __future__ import annotations

import numpy as np

from services.reconstruction.splat.colmap_data import camera_from_colmap, colmap_training_data
from tests.unit.reconstruction.splat.conftest import colmap_model


def test_colmap_cameras_project_like_colmap(scene, tmp_path):
    model = colmap_model(scene, tmp_path / "images")
    data = colmap_training_data(model, tmp_path / "images")
    assert [p.name for p in data.image_paths] == [f"frame_{i:03d}.png" for i in range(16)]
    points = scene["points"][:20]
    for image, camera in zip(sorted(model.images.values(), key=lambda im: im.name),
                             data.cameras, strict=True):  # fmt: skip
        colmap_uv = np.array([image.project_point(p) for p in points])
        ours, _ = camera.project(points)
        np.testing.assert_allclose(ours + 0.5, colmap_uv, atol=1e-9)  # COLMAP: centres at .5
    rigid = model.images[1].cam_from_world()
    again = camera_from_colmap(model.cameras[1], rigid.matrix())
    np.testing.assert_allclose(again.world_from_camera, data.cameras[0].world_from_camera)
    mine, truth = np.lexsort(data.points.T), np.lexsort(scene["points"].T)  # dict order differs
    np.testing.assert_allclose(data.points[mine], scene["points"][truth])
    np.testing.assert_allclose(data.colors[mine], np.round(scene["colors"][truth] * 255) / 255)
