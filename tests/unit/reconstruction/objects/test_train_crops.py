"""The object preset's schedule and the training views cut to the object (crop boxes around
the orbit centre, cameras shifted and rescaled to match the cropped, resampled frames)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from services.reconstruction.objects.params import ObjectParams, object_splat_preset
from services.reconstruction.objects.pipeline import object_crop_box, object_crops
from tests.unit.reconstruction.objects.conftest import make_ring_cameras

CENTRE = np.array([0.0, 0.0, 0.05])


def test_object_preset_schedule_fits_its_iterations():
    p = object_splat_preset()
    assert p.densify_from < p.densify_until < p.iterations
    assert p.sh_degree * p.sh_degree_interval < p.iterations  # every band trained
    assert p.eval_every % p.log_every == 0
    assert ObjectParams().train_crop_radius > 0  # the default trains on crops


def test_crop_box_is_centred_on_the_orbit_centre():
    cam = make_ring_cameras(1, distance=1.0, size=(160, 120))[0]
    x0, y0, x1, y1 = object_crop_box(cam, CENTRE, 0.2)
    (u, v), z = cam.project(CENTRE[None])[0][0], cam.project(CENTRE[None])[1][0]
    half = 0.2 * cam.fx / z
    assert abs((x0 + x1 - 1) / 2 - u) <= 1 and abs((y0 + y1 - 1) / 2 - v) <= 1
    assert 0 <= (x1 - x0) - 2 * half <= 3  # floor, ceil, end exclusive
    assert object_crop_box(cam, CENTRE, 5.0) == (0, 0, 160, 120)  # clipped to the frame
    behind = cam.position + (cam.position - CENTRE)
    assert object_crop_box(cam, behind, 0.2) is None


def test_crops_keep_pixels_and_projections(tmp_path):
    cams = make_ring_cameras(6, distance=1.0, size=(160, 120))
    rng = np.random.default_rng(0)
    paths, frames = [], []
    for k in range(len(cams)):
        frame = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        paths.append(tmp_path / f"f{k}.png")
        Image.fromarray(frame).save(paths[-1])
        frames.append(frame)
    # The ring looks at CENTRE from distance ~1: crops of 0.2 distances around it.
    images, crops = object_crops(paths, cams, 0.2, 0)
    point = CENTRE + np.array([0.01, -0.02, 0.01])
    for cam, crop, image, frame in zip(cams, crops, images, frames, strict=True):
        assert image.shape == (crop.height, crop.width, 3) and crop.width < cam.width
        x0, y0 = round(cam.cx - crop.cx), round(cam.cy - crop.cy)
        np.testing.assert_array_equal(
            (image * 255).round().astype(np.uint8),
            frame[y0 : y0 + crop.height, x0 : x0 + crop.width],
        )
        np.testing.assert_allclose(
            crop.project(point[None])[0], cam.project(point[None])[0] - [x0, y0]
        )
    # max_width 80 of 160: every crop resampled at half scale, its camera with it.
    half_images, half_crops = object_crops(paths, cams, 0.2, 80)
    for crop, half in zip(crops, half_crops, strict=True):
        assert (
            abs(half.width - crop.width / 2) <= 1
            and abs(half.fx - crop.fx * half.width / crop.width) < 1e-9
        )
        uv_full, uv_half = crop.project(point[None])[0][0], half.project(point[None])[0][0]
        np.testing.assert_allclose(
            uv_half, (uv_full + 0.5) * half.width / crop.width - 0.5, atol=1e-9
        )
    assert half_images[0].shape == (half_crops[0].height, half_crops[0].width, 3)
