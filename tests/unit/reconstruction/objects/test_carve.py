"""The carved visual mesh (a splat seen from a ring of cameras becomes one watertight mesh
resting on z = 0 whose size follows the object's; the unseen underside is closed), the cut of
support-like Gaussians and floaters, and cameras moved into the object frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from services.core.camera import look_at
from services.reconstruction.objects.frame import object_frame
from services.reconstruction.objects.mesh import (
    carve_occupancy,
    carved_object_mesh,
    inside_occupancy,
)
from services.reconstruction.objects.params import ObjectParams
from services.reconstruction.objects.pipeline import (
    cap_scales,
    object_camera,
    reaching_outside,
    support_like,
)
from services.reconstruction.objects.segment import SupportPlane
from services.renderer import Camera, GaussianSet, mesh_to_gaussians, subset
from tests.unit.reconstruction.objects.conftest import make_ring_cameras

SIZE = (0.12, 0.06, 0.05)


@pytest.fixture(scope="module")
def box_splat_and_cameras():
    box = trimesh.creation.box(SIZE)
    box.apply_translation([0.0, 0.0, SIZE[2] / 2])
    splat = mesh_to_gaussians(box, count=8000, seed=0)
    cams = make_ring_cameras(24, distance=0.4, elevation_deg=35, size=(160, 120))
    cams += make_ring_cameras(4, distance=0.4, elevation_deg=65, size=(160, 120))
    return splat, cams


BOUNDS = (np.array([-0.08, -0.05, 0.0]), np.array([0.08, 0.05, 0.07]))


def test_the_carved_box_is_watertight_and_of_its_size(box_splat_and_cameras):
    splat, cams = box_splat_and_cameras
    mesh = carved_object_mesh(splat, cams, BOUNDS, resolution=48, max_faces=1500)
    assert mesh.watertight
    assert len(mesh.faces) <= 1500
    assert mesh.vertices[:, 2].min() >= 0.0
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), SIZE, rtol=0.15)
    assert mesh.volume_m3 == pytest.approx(np.prod(SIZE), rel=0.3)


def test_a_camera_looking_away_carves_nothing(box_splat_and_cameras):
    splat, cams = box_splat_and_cameras
    up = look_at(np.array([0.0, 0.0, 0.5]), (0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0))
    away = [Camera(cams[0].fx, cams[0].fy, cams[0].cx, cams[0].cy, 120, 90, up)]
    occupied, _, _ = carve_occupancy(splat, away, BOUNDS, resolution=16, min_free_views=1)
    assert occupied.all()
    occupied, _, voxel = carve_occupancy(splat, cams, BOUNDS, resolution=16, min_free_views=1)
    assert occupied.sum() * voxel**3 == pytest.approx(np.prod(SIZE), rel=0.6)


def test_a_small_gap_in_the_splat_is_not_carved_into_a_tunnel(box_splat_and_cameras):
    # The splat misses a 16-mm patch of both end faces on one line of sight: a camera on that
    # line sees the background through the box (a hole in its silhouette). Carving takes it
    # for empty space unless small silhouette holes count as solid.
    splat, cams = box_splat_and_cameras
    means = splat.means.numpy()
    gap = (np.abs(means[:, 0]) > SIZE[0] / 2 - 0.005) & (
        np.hypot(means[:, 1], means[:, 2] - SIZE[2] / 2) < 0.008
    )
    holed = subset(splat, torch.as_tensor(np.flatnonzero(~gap)))
    side = [
        Camera(180.0, 180.0, 79.5, 59.5, 160, 120, look_at(eye, (0.0, 0.0, SIZE[2] / 2)))
        for eye in ([0.4, 0.0, SIZE[2] / 2], [0.4, 0.004, SIZE[2] / 2])
    ]
    centre = np.array([[0.0, 0.0, SIZE[2] / 2]])
    for fraction, solid in ((0.0, False), (0.02, True)):
        occupied, origin, voxel = carve_occupancy(
            holed, cams + side, BOUNDS, resolution=48, min_free_views=2, width=160,
            alpha=0.5, max_hole_fraction=fraction,
        )  # fmt: skip
        assert inside_occupancy(centre, occupied, origin, voxel, dilation=0)[0] == solid
        assert occupied.sum() * voxel**3 == pytest.approx(np.prod(SIZE), rel=0.3)


def test_flat_low_gaussians_are_the_support_and_standing_ones_the_object():
    # A disc flat on the table, the same disc standing on its edge, the flat one up high.
    quarter_turn_about_x = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # thin axis -> y
    splat = GaussianSet(
        means=torch.tensor([[0.0, 0.0, 0.002], [0.0, 0.0, 0.002], [0.0, 0.0, 0.03]]),
        log_scales=torch.log(torch.tensor([[0.004, 0.004, 0.0002]] * 3)),
        rotations=torch.tensor(
            [[1.0, 0.0, 0.0, 0.0], quarter_turn_about_x, [1.0, 0.0, 0.0, 0.0]], dtype=torch.float32
        ),
        opacity_logits=torch.zeros(3),
        sh=torch.zeros(3, 1, 3),
    )
    assert support_like(splat, 0.04).tolist() == [True, False, False]


def test_inside_occupancy_grows_by_the_dilation():
    occupied = np.zeros((8, 8, 8), dtype=bool)
    occupied[3:5, 3:5, 0:2] = True
    points = np.array([[3.5, 3.5, 0.5], [5.5, 3.5, 0.5], [6.5, 3.5, 0.5], [-1.0, 0.0, 0.0]])
    assert inside_occupancy(points, occupied, np.zeros(3), 1.0, dilation=0).tolist() == [
        True, False, False, False,
    ]  # fmt: skip
    assert inside_occupancy(points, occupied, np.zeros(3), 1.0, dilation=1).tolist() == [
        True, True, False, False,
    ]  # fmt: skip


def test_an_object_camera_sees_a_point_where_the_sfm_camera_does():
    plane = SupportPlane(np.array([0.0, 0.6, 0.8]), -0.1, 100)
    rng = np.random.default_rng(3)
    points = rng.normal(0.0, 0.2, (50, 3))
    frame = object_frame(points, plane, (0.3,))
    cam = make_ring_cameras(1, distance=2.0)[0]
    moved = object_camera(cam, frame)

    def project(c, p):
        pose = np.asarray(c.world_from_camera)
        local = (p - pose[:3, 3]) @ pose[:3, :3]
        return np.column_stack([local[:, 0] / local[:, 2], local[:, 1] / local[:, 2]])

    np.testing.assert_allclose(project(moved, frame.apply(points)), project(cam, points), atol=1e-9)


def test_cap_scales_bounds_every_gaussian_and_keeps_the_small_ones(box_splat_and_cameras):
    splat, _ = box_splat_and_cameras
    assert cap_scales(splat, 0.0) is splat  # 0: off
    wide = GaussianSet(
        splat.means, splat.log_scales + 2.0, splat.rotations, splat.opacity_logits, splat.sh
    )
    capped = cap_scales(wide, 0.004)
    scales = torch.exp(capped.log_scales)
    assert float(scales.max()) <= 0.004 * (1 + 1e-6)
    small = torch.exp(wide.log_scales) < 0.004
    torch.testing.assert_close(scales[small], torch.exp(wide.log_scales)[small])
    assert torch.equal(capped.means, wide.means)
    with pytest.raises(ValueError, match="max_scale_fraction"):
        ObjectParams(max_scale_fraction=1.5)
    with pytest.raises(ValueError, match="seed_points"):
        ObjectParams(seed_points=-1)


def test_only_gaussians_reaching_out_of_the_hull_are_capped():
    # A flat Gaussian lying on a face stays inside the carved box whatever its size; one as
    # wide standing off the face reaches out of it and is the only one capped.
    occupied = np.zeros((40, 40, 40), dtype=bool)
    occupied[5:35, 5:35, 0:30] = True  # a 30 mm cube of 1 mm voxels, origin at 0
    origin, voxel = np.zeros(3), 0.001
    flat_on_top = [0.02, 0.02, 0.0295]
    tilted_out = [0.02, 0.02, 0.025]
    means = torch.tensor([flat_on_top, tilted_out], dtype=torch.float32)
    # Both 6 mm along two axes and 0.2 mm thin; the second turned 90 deg about x, so one
    # of its wide axes is vertical and reaches 12 mm up at 2 sigma, 7 mm above the top.
    log_scales = torch.log(torch.tensor([[0.006, 0.006, 0.0002]] * 2))
    half = float(np.sqrt(0.5))
    rotations = torch.tensor([[1.0, 0.0, 0.0, 0.0], [half, half, 0.0, 0.0]])
    splat = GaussianSet(means, log_scales, rotations, torch.zeros(2), torch.zeros(2, 1, 3))
    rim = reaching_outside(splat, occupied, origin, voxel)
    assert rim.tolist() == [False, True]
    capped = torch.exp(cap_scales(splat, 0.002, rim).log_scales)
    torch.testing.assert_close(capped[0], torch.exp(log_scales[0]))
    assert float(capped[1].max()) <= 0.002 * (1 + 1e-6)


def test_a_hole_in_the_near_surface_carves_the_inside_only_by_depth(box_splat_and_cameras):
    # block / peach: where the splat misses a piece of its surface, the rendered depth is
    # the far side's; carving by it empties the inside, by silhouettes it does not.
    splat, cams = box_splat_and_cameras
    keep = torch.nonzero(splat.means[:, 0] < SIZE[0] / 2 - 0.004)[:, 0]
    holed = GaussianSet(*(t[keep] for t in (
        splat.means, splat.log_scales, splat.rotations, splat.opacity_logits, splat.sh
    )))  # fmt: skip
    box_volume = float(np.prod(SIZE))

    def volume(**kw):
        occupied, _, voxel = carve_occupancy(holed, cams, BOUNDS, resolution=32, **kw)
        return occupied.sum() * voxel**3

    by_depth = volume(min_free_views=2, depth_views=1)
    by_silhouette = volume(min_free_views=2, depth_views=0, fill_holes=True)
    # 32^3 voxels of 5 mm and 28 views: the visual hull is a bit larger than the box
    assert box_volume <= by_silhouette <= 1.5 * box_volume
    assert by_depth < 0.85 * by_silhouette
    with pytest.raises(ValueError, match="carve_min_free_views"):
        ObjectParams(carve_min_free_views=0)
