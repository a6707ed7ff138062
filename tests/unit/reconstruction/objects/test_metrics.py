"""The acceptance metrics: Chamfer, the yaw alignment, mesh silhouettes and splat IoU."""

from __future__ import annotations

import numpy as np
import pytest

from services.reconstruction.objects.metrics import (
    align_yaw,
    chamfer,
    compare_to_truth,
    eight_views,
    mesh_silhouette,
    sample_surface,
)
from services.renderer import mesh_to_gaussians
from services.synthetic.world import box_mesh


def _resting_box(size):
    v, f = box_mesh(size)
    return v + np.array([0.0, 0.0, size[2] / 2]), f


def test_chamfer_is_zero_on_itself_and_at_most_the_shift():
    v, f = _resting_box((0.1, 0.05, 0.04))
    pts = sample_surface(v, f, 4000, seed=0)
    assert chamfer(pts, pts) == 0.0
    shifted = chamfer(pts, pts + np.array([0.01, 0, 0]))
    # the x faces move by the full shift, the others slide in their own plane
    assert 0.001 < shifted <= 0.01


def test_align_yaw_undoes_a_turn_and_shift():
    v, f = _resting_box((0.12, 0.04, 0.03))
    pts = sample_surface(v, f, 3000, seed=1)
    c, s = np.cos(0.7), np.sin(0.7)
    moved = pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0.01, -0.005, 0]
    pose = align_yaw(moved, pts)
    back = moved @ pose[:3, :3].T + pose[:3, 3]
    assert chamfer(back, pts) < 0.002


def test_mesh_silhouette_covers_the_projected_box():
    v, f = _resting_box((0.1, 0.1, 0.1))
    cam = eight_views(0.1, 0.05)[0]
    sil = mesh_silhouette(v, f, cam)
    assert 0.05 < sil.mean() < 0.7
    assert sil[cam.height // 2, cam.width // 2]
    assert not sil[0, 0]


def test_compare_to_truth_scores_a_good_and_a_wrong_reconstruction():
    import trimesh

    v, f = _resting_box((0.1, 0.06, 0.05))
    mesh = trimesh.Trimesh(v, f)
    # A splat of the true surface, as reconstruct_object would write (object frame).
    splat = mesh_to_gaussians(mesh, spacing_m=0.003)
    good = compare_to_truth(v, f, splat, v + np.array([0.3, 0.2, 0.0]), f, samples=4000)
    # 4000 samples a side leave about 1 % of sampling noise (20k, the default, about 0.5 %)
    assert good["chamfer_fraction"] < 0.02
    assert good["volume_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert good["silhouette_iou"] > 0.85
    fat_v, fat_f = _resting_box((0.1, 0.1, 0.1))
    bad = compare_to_truth(fat_v, fat_f, splat, v, f, samples=4000)
    assert bad["volume_ratio"] > 2.0
    assert bad["chamfer_fraction"] > 0.05


def test_the_scale_against_the_truth_cameras_is_the_ratio_of_their_spreads():
    from scipy.spatial.transform import Rotation

    from services.reconstruction.objects.metrics import scale_ratio_to_truth

    rng = np.random.default_rng(3)
    sfm = rng.normal(size=(40, 3))
    # The truth: the same cameras 0.05 m per SfM unit, turned and moved.
    true = 0.05 * sfm @ Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix().T + [1.0, 2.0, 0.5]
    assert scale_ratio_to_truth(sfm, true, 0.0535) == pytest.approx(1.07)
    assert scale_ratio_to_truth(sfm, true, 0.05) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="three or more"):
        scale_ratio_to_truth(sfm[:2], true[:2], 0.05)
