"""hull_seed_points: extra splat seeds inside a uniformly coloured object SfM has no points on,
from views ray-cast here (a red box on a randomly textured table, meters, z up)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from services.reconstruction.objects.seed import hull_seed_points
from tests.unit.reconstruction.objects.conftest import make_ring_cameras

BOX = np.array([0.3, 0.2, 0.15])  # resting on z = 0, centred in x/y
RED = np.array([0.85, 0.1, 0.1])


def _table_colour(x, y, texture):
    cells = texture.shape[0]
    i = np.clip(((x + 2) / 4 * cells).astype(int), 0, cells - 1)
    j = np.clip(((y + 2) / 4 * cells).astype(int), 0, cells - 1)
    return texture[i, j]


def _render(cam, texture, with_box: bool):
    """Ray-cast one view: the box's slab hit before the table plane z = 0."""
    pose = np.asarray(cam.world_from_camera)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    d = rays.reshape(-1, 3) @ pose[:3, :3].T
    o = pose[:3, 3]
    t_table = np.where(d[:, 2] < 0, -o[2] / np.where(d[:, 2] == 0, -1, d[:, 2]), np.inf)
    hit = o + t_table[:, None] * d
    img = _table_colour(hit[:, 0], hit[:, 1], texture)
    if with_box:
        lo, hi = np.array([-BOX[0] / 2, -BOX[1] / 2, 0]), np.array([BOX[0] / 2, BOX[1] / 2, BOX[2]])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        near = np.minimum(t1, t2).max(1)
        far = np.maximum(t1, t2).min(1)
        box = (near <= far) & (near > 0) & (near < t_table)
        img[box] = RED
    return (img.reshape(cam.height, cam.width, 3) * 255).astype(np.uint8)


def _views(tmp_path, with_box: bool):
    rng = np.random.default_rng(3)
    texture = rng.uniform(0.1, 0.9, (64, 64, 3))
    cams = make_ring_cameras(12, distance=1.0, elevation_deg=35.0)
    paths = []
    for k, cam in enumerate(cams):
        path = tmp_path / f"view_{k:02d}.png"
        Image.fromarray(_render(cam, texture, with_box)).save(path)
        paths.append(path)
    # SfM points: the textured table only (the uniform box gives none).
    table = np.column_stack(
        [rng.uniform(-0.8, 0.8, 400), rng.uniform(-0.8, 0.8, 400), np.zeros(400)]
    )
    return table, cams, paths


def test_seeds_fill_a_textureless_box_sfm_has_no_points_on(tmp_path):
    table, cams, paths = _views(tmp_path, with_box=True)
    seeds = hull_seed_points(table, cams, paths, count=1500, image_width=96)
    assert seeds.plane_found
    assert len(seeds.points) >= 300
    margin = 0.03
    inside = np.all(
        (np.abs(seeds.points[:, :2]) <= BOX[:2] / 2 + margin)
        & (seeds.points[:, 2:] <= BOX[2] + margin),
        axis=1,
    )
    assert inside.mean() >= 0.9
    # their colour is the box's
    np.testing.assert_allclose(np.median(seeds.colors[inside], axis=0), RED, atol=0.05)
    # deterministic for its seed
    again = hull_seed_points(table, cams, paths, count=1500, image_width=96)
    np.testing.assert_array_equal(seeds.points, again.points)


def test_no_object_gives_almost_no_seeds(tmp_path):
    table, cams, paths = _views(tmp_path, with_box=False)
    seeds = hull_seed_points(table, cams, paths, count=1500, image_width=96)
    assert seeds.plane_found
    assert len(seeds.points) <= 30


def test_no_plane_no_seeds(tmp_path):
    table, cams, paths = _views(tmp_path, with_box=True)
    seeds = hull_seed_points(table[:20], cams, paths, count=1500, image_width=96)
    assert not seeds.plane_found and len(seeds.points) == 0
