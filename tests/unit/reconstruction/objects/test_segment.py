"""segment_object: the support plane, the biggest cluster over it, and multi-view consistency."""

from __future__ import annotations

import numpy as np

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
