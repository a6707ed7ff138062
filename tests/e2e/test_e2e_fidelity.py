"""A slice of the fidelity sweep (bench/fidelity.py, issue 16) end to end: a plain white xArm7
filmed with shadows and glossy highlights (the capture generator's photometric options), no
deployment-camera stills, through ingest sampling, pycolmap SfM and align_scene_to_robot
(pose search, GrabCut masks, the silhouette term). The job either succeeds within the issue's
bound for a plain arm without stills (5 mm / 0.5 deg / 0.5 % against the robust truth fit) or
is refused with a reason that names the real cause; it never succeeds outside the bound
(32 frames at 480x360). And a textured Panda on a plain, textureless table without stills,
found on the cameras' level (no support plane), within a textured arm's bound (640x480)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("open3d")

from services.core.geometry import sim3_error
from services.core.manifest import FrameSamplingParams, Intrinsics, parse_manifest
from services.reconstruction.align import align_scene_to_robot
from services.reconstruction.evaluation import camera_pairs, fit_truth_robustly
from services.reconstruction.frames import frame_times, sample_frames
from services.reconstruction.sfm import run_sfm
from services.synthetic.capture import synthesize_capture
from services.synthetic.photometric import Photometric

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1200)]

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "block_into_bowl" / "manifest.json"
FRAMES = 32
SIZE = (480, 360)
SEED = 3
# The acceptance for a plain arm without stills (mm, deg, % scale).
PLAIN_NO_STILLS_MAX = (5.0, 0.5, 0.5)
# Gates that may refuse a plain arm's no-stills estimate, each with its own reason.
REFUSING_GATES = {
    "alignment_estimate",
    "robot_points",
    "alignment_residual_mm",
    "alignment_inlier_ratio",
    "robot_spread_mm",
    "robot_spread_deg",
    "mask_agreement_iou",
}


def _reconstructed(tmp_path: Path, sampling: FrameSamplingParams, *, truth_intrinsics: bool,
                   rolling_times: bool, **capture_options):
    """A synthetic capture of the example through ingest sampling and SfM: (the SfM result, the
    manifest, the robust truth fit of robot_base_from_sfm). truth_intrinsics: SfM gets the
    renderer's own intrinsics instead of the manifest's; rolling_times: the frames' times
    (SfM's rolling-shutter refinement)."""
    capture = synthesize_capture(EXAMPLE, tmp_path / "capture", **capture_options)
    ground_truth = json.loads(capture.ground_truth.read_text())
    manifest = parse_manifest(json.loads(capture.manifest.read_text()))
    sampled = sample_frames(capture.video, tmp_path / "frames", sampling)
    intrinsics = (
        Intrinsics(**ground_truth["frames"][0]["intrinsics"])
        if truth_intrinsics
        else manifest.cameras.capture.intrinsics
    )
    sfm = run_sfm(
        tmp_path / "frames",
        tmp_path / "sfm",
        intrinsics=intrinsics,
        frame_times=frame_times(sampled.frames) if rolling_times else None,
    )
    assert sfm.success, sfm.reason
    pairs = camera_pairs(sfm, ground_truth, {f.file: f.source_frame_index for f in sampled.frames})
    return sfm, manifest, fit_truth_robustly(pairs).robot_base_from_sfm


def test_a_plain_arm_without_stills_is_within_the_bound_or_refused(tmp_path: Path):
    sfm, manifest, truth = _reconstructed(
        tmp_path,
        FrameSamplingParams(frame_count=FRAMES, blur_ratio=0.0),
        truth_intrinsics=True,
        rolling_times=False,
        seed=SEED,
        robot="xarm7",
        frames=FRAMES,
        size=SIZE,
        textured_robot=False,
        photometric=Photometric(shadows=True, specular=0.8),
    )

    result = align_scene_to_robot(sfm, manifest, {})
    error = (
        None
        if result.robot_base_from_sfm is None
        else sim3_error(result.robot_base_from_sfm, truth)
    )
    print(f"\nplain xarm7, shadows + specular, no stills: {result.status}: {result.reason}; "
          f"{error and error.to_dict()}")  # fmt: skip
    if result.success:
        mm, deg, percent = PLAIN_NO_STILLS_MAX
        assert error.translation_mm <= mm, error.to_dict()
        assert error.rotation_deg <= deg, error.to_dict()
        assert error.scale_error_percent <= percent, error.to_dict()
        assert result.method == "robot_appearance"
    else:
        assert result.status in {"gate_failed", "no_estimate"}, result.reason
        assert {g.name for g in result.failed_gates} & REFUSING_GATES, result.reason
        # The robot is in every frame: a refusal must not blame its absence (issue 16 item 5).
        assert "not in view" not in result.reason, result.reason


# The acceptance for a textured arm's robot-appearance estimate (mm, deg, % scale).
TEXTURED_MAX = (3.0, 0.3, 0.3)


def test_a_textured_arm_on_a_plain_table_is_found_on_the_cameras_level(tmp_path: Path):
    # A textureless table gives no support plane (the biggest planes are walls and a patch of
    # the Panda's base 36 deg off level): the pose search stands the robot on the level the
    # cameras were held to, and the estimate is within the textured bound (measured 0.9 mm /
    # 0.10 deg / 0.08 %; refused before). The bench's case: 48 of 120 frames at 640x480.
    sfm, manifest, truth = _reconstructed(
        tmp_path,
        FrameSamplingParams(frame_count=48),
        truth_intrinsics=False,
        rolling_times=True,
        seed=0,
        robot="panda",
        frames=120,
        size=(640, 480),
        textured_robot=True,
        photometric=Photometric(table_material="plain"),
    )

    result = align_scene_to_robot(sfm, manifest, {})
    assert result.success, result.reason
    assert result.method == "robot_appearance" and result.robot.initial_source == "pose_search"
    assert "level the cameras were held to" in result.reason, result.reason
    searched = result.robot.rounds[0]["pose_search"]
    assert searched["support"] == "cameras", searched
    error = sim3_error(result.robot_base_from_sfm, truth)
    mm, deg, percent = TEXTURED_MAX
    assert error.translation_mm <= mm and error.rotation_deg <= deg, error.to_dict()
    assert error.scale_error_percent <= percent, error.to_dict()
