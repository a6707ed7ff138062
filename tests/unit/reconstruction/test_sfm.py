"""Unit tests of services/reconstruction/sfm.py that need no real capture: parameter
validation, the OpenCV -> COLMAP intrinsics conversion, and infeasible inputs coming back as
results (too few frames, featureless frames) rather than exceptions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.core.errors import InvalidInput
from services.core.manifest import Intrinsics
from services.reconstruction.sfm import SfmParams, colmap_pinhole_params, list_frames, run_sfm

pytest.importorskip("pycolmap")


def write_frames(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images):
        Image.fromarray(image).save(folder / f"frame_{k:04d}.png")
    (folder / "frames.json").write_text("{}")  # ingest writes this beside the frames
    return folder


def test_params_are_validated():
    SfmParams()
    with pytest.raises(ValueError, match="mapper"):
        SfmParams(mapper="magic")
    with pytest.raises(ValueError, match="sequential_overlap"):
        SfmParams(sequential_overlap=0)
    with pytest.raises(ValueError, match="min_registered_images"):
        SfmParams(min_registered_images=1)
    with pytest.raises(ValueError, match="sift_peak_threshold"):
        SfmParams(sift_peak_threshold=0.0)


def test_a_lower_peak_threshold_finds_more_features_in_weak_texture(tmp_path: Path):
    import sqlite3

    from scipy import ndimage

    rng = np.random.default_rng(1)
    # Low-contrast blotches: a plain table's weak texture.
    base = ndimage.gaussian_filter(rng.normal(size=(120, 160)), 2.0)
    image = np.clip(128 + 40 * base / base.std() * 0.15, 0, 255).astype(np.uint8)
    folder = write_frames(tmp_path / "frames", [np.stack([image] * 3, -1)] * 3)

    def keypoints(threshold):
        out = tmp_path / f"sfm_{threshold}"
        run_sfm(folder, out, params=SfmParams(sift_peak_threshold=threshold, rolling_shutter=False))
        with sqlite3.connect(out / "database.db") as db:
            return sum(rows for (rows,) in db.execute("select rows from keypoints"))

    default, lower = keypoints(None), keypoints(0.002)
    assert lower > 1.5 * max(default, 1), (default, lower)


def test_intrinsics_move_to_colmaps_pixel_convention_and_scale_with_the_frames():
    intr = Intrinsics(width=640, height=480, fx=500.0, fy=502.0, cx=319.5, cy=239.5)
    assert colmap_pinhole_params(intr, 640, 480) == [500.0, 502.0, 320.0, 240.0]
    # Frames downscaled by 2 at ingest: the continuous pixel grid scales, centres shift.
    assert colmap_pinhole_params(intr, 320, 240) == [250.0, 251.0, 160.0, 120.0]
    with_distortion = intr.model_copy(update={"distortion": [0.1, -0.01, 0.0, 0.0]})
    assert colmap_pinhole_params(with_distortion, 640, 480)[4:] == [0.1, -0.01, 0.0, 0.0]
    with pytest.raises(InvalidInput, match="aspect ratio"):
        colmap_pinhole_params(intr, 640, 360)


def test_frames_are_listed_in_name_order_without_side_files(tmp_path: Path):
    folder = write_frames(tmp_path / "frames", [np.zeros((8, 8, 3), np.uint8)] * 3)
    assert list_frames(folder) == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]


def test_too_few_frames_is_a_result_with_a_reason(tmp_path: Path):
    folder = write_frames(tmp_path / "frames", [np.zeros((32, 32, 3), np.uint8)] * 2)
    result = run_sfm(folder, tmp_path / "sfm")
    assert not result.success and result.status == "too_few_frames"
    assert "only 2 frame(s)" in result.reason
    assert result.report.registered_fraction == 0.0
    assert (tmp_path / "sfm" / "sfm_report.json").is_file()


def test_featureless_frames_build_no_model(tmp_path: Path):
    rng = np.random.default_rng(0)
    # Flat grey with faint noise: SIFT finds (almost) nothing, so no pair can initialise.
    images = [
        np.clip(128 + rng.normal(scale=0.3, size=(96, 128, 3)), 0, 255).astype(np.uint8)
        for _ in range(4)
    ]
    folder = write_frames(tmp_path / "frames", images)
    result = run_sfm(folder, tmp_path / "sfm", params=SfmParams(num_threads=1))
    assert not result.success
    assert result.status in ("no_model", "too_few_registered")
    assert result.model_path is None
    with pytest.raises(ValueError, match="no model"):
        result.load_model()


def test_a_missing_folder_is_misuse(tmp_path: Path):
    with pytest.raises(InvalidInput, match="no frames folder"):
        run_sfm(tmp_path / "nowhere", tmp_path / "sfm")
