"""object_frame and the metric scale: the support at z = 0, x along the long side, size_m."""

from __future__ import annotations

import numpy as np
import pytest

from services.reconstruction.objects.frame import extent_ratio_error, metric_scale, object_frame
from services.reconstruction.objects.segment import SupportPlane
from tests.unit.reconstruction.objects.conftest import box_surface_points


def _tilted(points, angle=0.4, shift=(0.3, -0.2, 1.0), scale=3.0):
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array(
        [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    )
    return scale * points @ rot.T + shift, rot


def test_a_box_in_an_arbitrary_sfm_frame_comes_back_resting_and_metric():
    rng = np.random.default_rng(3)
    box = box_surface_points((0.2, 0.06, 0.04), rng, 4000) + np.array([0.05, 0.02, 0.0])
    sfm, rot = _tilted(box)
    normal = rot @ [0.0, 0.0, 1.0]
    plane = SupportPlane(normal, float(-normal @ [0.3, -0.2, 1.0]), 0)
    frame = object_frame(sfm, plane, (0.2,))
    np.testing.assert_allclose(frame.scale, 1 / 3, rtol=0.02)
    local = frame.apply(sfm)
    assert abs(local[:, 2].min()) < 1e-3  # resting on z = 0
    np.testing.assert_allclose(frame.extent_m, (0.2, 0.06, 0.04), rtol=0.03)
    np.testing.assert_allclose((local.min(0) + local.max(0))[:2] / 2, 0.0, atol=2e-3)


@pytest.mark.parametrize("yaw_deg", [17.0, 30.0, 45.0])
def test_a_cube_is_measured_along_its_faces_at_any_heading(yaw_deg):
    # A square footprint has no principal axis; measured along the wrong heading the box
    # around it is up to 41 % wider, and the scale follows (block seed 103: 0.82).
    rng = np.random.default_rng(5)
    t = np.radians(yaw_deg)
    yaw = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    cube = box_surface_points((0.04, 0.04, 0.04), rng, 6000) @ yaw.T
    sfm, rot = _tilted(cube, scale=2.0)
    normal = rot @ [0.0, 0.0, 1.0]
    plane = SupportPlane(normal, float(-normal @ [0.3, -0.2, 1.0]), 0)
    frame = object_frame(sfm, plane, (0.04, 0.04, 0.04))
    np.testing.assert_allclose(frame.scale, 0.5, rtol=0.02)
    np.testing.assert_allclose(frame.extent_m, (0.04, 0.04, 0.04), rtol=0.03)
    assert extent_ratio_error(frame.extent_m, (0.04, 0.04, 0.04)) < 0.03


def test_metric_scale_from_one_or_three_lengths():
    extent = np.array([2.0, 1.0, 0.5])
    assert metric_scale(extent, (0.4,)) == pytest.approx(0.2)
    assert metric_scale(extent, (0.1, 0.2, 0.4)) == pytest.approx(0.2)
    with pytest.raises(ValueError):
        metric_scale(extent, (0.1, 0.2))


def test_a_banana_measured_as_a_cube_is_off_in_proportion():
    banana = (0.18, 0.05, 0.03)
    assert extent_ratio_error((0.181, 0.049, 0.031), banana) < 0.1
    assert extent_ratio_error((0.18, 0.17, 0.16), banana) > 1.0
    assert extent_ratio_error((0.18, 0.17, 0.16), (0.18,)) is None


def test_the_scale_leaves_out_the_skirt_and_reaches_past_the_centres():
    # A 4 cm cube of round Gaussians (sigma 1 mm, centred 1 mm inside its faces) with a flat
    # skirt of the table grown into its cluster on one side: measured on the centres with
    # the skirt it comes out too small in scale; leaving out the support-like discs and
    # reaching 1 sigma past the centres it is metric.
    import torch

    from services.reconstruction.objects.params import ObjectParams
    from services.reconstruction.objects.pipeline import _measured_frame
    from services.reconstruction.objects.segment import Segmentation
    from services.renderer import GaussianSet

    rng = np.random.default_rng(8)
    cube = box_surface_points((0.038, 0.038, 0.039), rng, 3000) + np.array([0.0, 0.0, 0.0005])
    skirt = np.c_[rng.uniform(0.02, 0.03, 300), rng.uniform(-0.02, 0.02, 300), np.full(300, 1e-4)]
    means = np.concatenate([cube, skirt])
    scales = np.concatenate([np.full((3000, 3), 0.001), np.tile([0.003, 0.003, 1e-5], (300, 1))])
    splat = GaussianSet(
        means=torch.tensor(means, dtype=torch.float32),
        log_scales=torch.log(torch.tensor(scales, dtype=torch.float32)),
        rotations=torch.tensor([[1.0, 0.0, 0.0, 0.0]] * len(means)),
        opacity_logits=torch.zeros(len(means)),
        sh=torch.zeros(len(means), 1, 3),
    )
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0, 0)
    seg = Segmentation(plane, 1.0, np.zeros(3), np.arange(len(means)), np.arange(len(means)),
                       np.zeros(len(means), dtype=np.int64))  # fmt: skip
    size = (0.04, 0.04, 0.04)
    plain = ObjectParams(extent_reach_sigmas=0.0, extent_without_support=False)
    measured = ObjectParams(extent_reach_sigmas=1.0, extent_without_support=True)
    assert _measured_frame(splat, means, seg, size, plain).scale < 0.95
    assert _measured_frame(splat, means, seg, size, measured).scale == pytest.approx(1.0, abs=0.02)
