"""SfM on a capture filmed with a rolling shutter (30 ms top-to-bottom readout, the capture
generator's bands of rows each rendered where the camera was at their time): given the
frames' times, run_sfm estimates the readout and refines the model for it, and the cameras
end up closer to the truth than COLMAP's global-shutter model of the same frames.

Measured (xarm7 textured, seed 0, 48 of 120 frames at 480x360): readout 27.9 ms; cameras
4.6 mm / 0.245 deg off the best similarity to the truth without the refinement, 1.7 mm /
0.081 deg with it (1.6 mm / 0.078 deg on the same scene filmed with a global shutter). About
two and a half minutes: the capture renders 8 bands per frame."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from services.core.manifest import FrameSamplingParams, parse_manifest
from services.reconstruction.evaluation import camera_pairs, fit_truth_robustly
from services.reconstruction.frames import frame_times, sample_frames
from services.reconstruction.sfm import SfmParams, run_sfm
from services.synthetic.capture import synthesize_capture
from services.synthetic.photometric import Photometric
from tests.factories.paths import EXAMPLES

pytestmark = pytest.mark.timeout(900)
READOUT_S = 0.03


@pytest.fixture(scope="module")
def rolling(tmp_path_factory):
    root = tmp_path_factory.mktemp("rolling")
    capture = synthesize_capture(
        EXAMPLES / "block_into_bowl" / "manifest.json",
        root / "capture",
        seed=0,
        frames=120,
        size=(480, 360),
        textured_robot=True,
        photometric=Photometric(rolling_shutter_ms=1000 * READOUT_S),
    )
    sampled = sample_frames(capture.video, root / "frames", FrameSamplingParams(frame_count=48))
    intrinsics = parse_manifest(capture.manifest.read_text()).cameras.capture.intrinsics
    times = frame_times(sampled.frames)
    refined = run_sfm(root / "frames", root / "sfm", intrinsics=intrinsics, frame_times=times)
    plain = run_sfm(
        root / "frames",
        root / "sfm_global",
        intrinsics=intrinsics,
        frame_times=times,
        params=SfmParams(rolling_shutter=False),
    )
    truth = json.loads(capture.ground_truth.read_text())
    source_index = {f.file: f.source_frame_index for f in sampled.frames}
    return refined, plain, truth, source_index, times


def cameras_off(sfm, truth, source_index) -> dict:
    return fit_truth_robustly(camera_pairs(sfm, truth, source_index)).inlier_cameras


def test_the_readout_is_estimated_and_the_model_refined(rolling):
    refined, plain, _, _, times = rolling
    assert times is not None and len(times) == 48
    assert refined.success and plain.success
    shutter = refined.report.rolling_shutter
    assert shutter["applied"] and shutter["estimated"], shutter
    assert shutter["readout_ms"] == pytest.approx(1000 * READOUT_S, rel=0.2)
    assert plain.report.rolling_shutter is None
    # The refined model is what every later stage loads.
    assert refined.load_model().num_reg_images() == plain.load_model().num_reg_images()


def test_the_refined_cameras_are_closer_to_the_truth(rolling):
    refined, plain, truth, source_index, _ = rolling
    after = cameras_off(refined, truth, source_index)
    before = cameras_off(plain, truth, source_index)
    assert before["median_mm"] > 3.0, before  # the bend this test is about
    assert after["median_mm"] < 0.6 * before["median_mm"], (before, after)
    assert after["median_deg"] < 0.6 * before["median_deg"], (before, after)
    assert after["median_mm"] < 2.5 and after["median_deg"] < 0.12, after
