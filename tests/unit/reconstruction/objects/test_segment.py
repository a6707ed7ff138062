"""segment_object: the support plane, the biggest cluster over it, and multi-view consistency."""

from __future__ import annotations

import numpy as np
import pytest

from services.reconstruction.objects.params import SegmentationParams
from services.reconstruction.objects.segment import (
    orbit_centre,
    segment_object,
    visible_view_counts,
)
from tests.unit.reconstruction.objects.conftest import make_ring_cameras


def test_orbit_centre_is_where_the_cameras_look():
    centre = orbit_centre(make_ring_cameras(8))
    np.testing.assert_allclose(centre, [0.0, 0.0, 0.05], atol=1e-6)


def test_the_box_is_cut_from_the_table_and_the_wall_left_out(make_scene_points):
    means, opacity, box = make_scene_points()
    seg = segment_object(means, opacity, make_ring_cameras(), SegmentationParams())
    assert seg.plane is not None
    np.testing.assert_allclose(seg.plane.normal, [0, 0, 1], atol=0.01)
    kept = set(seg.kept.tolist())
    box_set = set(box.tolist())
    # nearly all of the box (its lowest 4 mm are below the grow height) and
    # nothing else but table points touching its rim
    assert len(kept & box_set) >= 0.9 * len(box_set)
    assert len(kept - box_set) <= 0.02 * len(kept)
    assert len(means) - 1 - len(box) not in kept  # the floater
    assert not any(i in kept for i in range(6000, 6800))  # the wall


def test_no_object_gives_an_empty_cluster(make_scene_points):
    means, opacity, _ = make_scene_points(with_object=False)
    seg = segment_object(means, opacity, make_ring_cameras(), SegmentationParams())
    assert seg.plane is not None
    assert len(seg.kept) == 0


def test_a_point_seen_in_front_only_once_is_not_consistent():
    cams = make_ring_cameras(6, size=(40, 30))
    # Every camera sees a surface 1.0 m away at every pixel.
    depths = [np.full((30, 40), 1.0) for _ in cams]
    at_surface = np.array([[0.0, 0.0, 0.05]])  # 1.0 m from every camera (the look-at point)
    counts = visible_view_counts(at_surface, cams, depths, tolerance=0.05)
    assert counts.tolist() == [6]
    # Move the point 0.3 m towards camera 0: in front of the surface for it, behind for the
    # opposite cameras.
    eye0 = np.asarray(cams[0].world_from_camera)[:3, 3]
    towards = at_surface + 0.3 * (eye0 - at_surface) / np.linalg.norm(eye0 - at_surface)
    assert visible_view_counts(towards, cams, depths, tolerance=0.05)[0] < 6


def _z_buffer(points, cams):
    """Per camera, the nearest point's depth at each pixel (0 where none lands)."""
    maps = []
    for cam in cams:
        pose = np.asarray(cam.world_from_camera)
        local = (points - pose[:3, 3]) @ pose[:3, :3]
        z = local[:, 2]
        u = np.rint(cam.fx * local[:, 0] / z + cam.cx).astype(int)
        v = np.rint(cam.fy * local[:, 1] / z + cam.cy).astype(int)
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        depth = np.full((cam.height, cam.width), np.inf)
        np.minimum.at(depth, (v[ok], u[ok]), z[ok])
        depth[np.isinf(depth)] = 0.0
        maps.append(depth)
    return maps


def test_gaussians_inside_the_object_are_kept_and_a_floater_dropped(make_scene_points):
    # peach seed 102: the hull seeds fill the object, never unoccluded; they are the object
    means, opacity, box = make_scene_points()
    rng = np.random.default_rng(5)
    core = rng.uniform([-0.125, -0.035, 0.025], [0.125, 0.035, 0.055], (300, 3))
    floater = np.array([[0.0, 0.0, 0.2]])  # over the box: unoccluded only from above
    means = np.vstack([means, core, floater])
    opacity = np.full(len(means), 0.9)
    cams = make_ring_cameras()
    depths = _z_buffer(means, cams)
    seg = segment_object(means, opacity, cams, SegmentationParams(), depths)
    kept = set(seg.kept.tolist())
    core_idx = set(range(len(means) - 301, len(means) - 1))
    in_cluster = np.isin(seg.cluster, list(core_idx))
    assert in_cluster.sum() == len(core_idx)
    # unoccluded in no view (the old rule, >= 2 views, dropped them all): kept
    assert np.mean(seg.visible_views[in_cluster] >= 2) < 0.1
    assert len(kept & core_idx) >= 0.8 * len(core_idx)
    assert len(means) - 1 not in kept
    assert len(kept & set(box.tolist())) >= 0.8 * len(box)


def test_a_gaussian_counts_as_seen_within_its_own_size_behind_the_surface():
    cams = make_ring_cameras(6, size=(40, 30))
    depths = [np.full((30, 40), 1.0) for _ in cams]
    centre = np.array([[0.0, 0.0, 0.05]])
    eye = np.array([np.asarray(c.world_from_camera)[:3, 3] for c in cams])
    # camera 0 sees the look-at point 0.971 m away: 6 cm further is 3 cm behind the surface
    behind = centre - 0.06 * (eye[0] - centre) / np.linalg.norm(eye[0] - centre)
    assert visible_view_counts(behind, cams[:1], depths[:1], tolerance=0.01).tolist() == [0]
    radius = np.array([0.02])
    seen = visible_view_counts(behind, cams[:1], depths[:1], tolerance=0.01 + 2 * radius)
    assert seen.tolist() == [1]
    with pytest.raises(ValueError, match="depth_tolerance_sigmas"):
        SegmentationParams(depth_tolerance_sigmas=-1.0)
