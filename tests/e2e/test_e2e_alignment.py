"""Marker-free alignment end to end on synthetic captures: pybullet film -> ingest frame
sampler -> pycolmap SfM -> align_scene_to_robot (deployment-still anchoring + robot
appearance, cross-checked and gated), compared with the capture's ground truth (truth = the
similarity fitted to all registered SfM camera poses vs their true poses).

Measured here (block_into_bowl, xarm7, seed 11, 32 frames at 480x360, deterministic SfM):
- textured robot, true intrinsics: 32/32 registered; final (anchoring) 1.4 mm / 0.11 deg /
  0.10 %; robot appearance alone 2.7 mm / 0.56 deg / 0.18 % from 362 robot points.
- plain white robot, true intrinsics: final 2.1 mm / 0.23 deg / 0.15 %; robot appearance
  6.1 mm / 1.0 deg / 0.65 % from 171 noisy points (multi-threaded SfM runs: up to 1.8 deg).
- textured robot, intrinsics estimated by SfM (focal about 0.3-1 % off, which distorts the
  whole model): final 6.6 mm / 0.33 deg / 0.46 %, robot 7.7 mm / 0.64 deg / 0.69 % (other
  seeds and examples: up to 9.9 mm / 0.57 deg / 1.2 %).
Thresholds: the issue's acceptance for the final estimate with true intrinsics (5 mm,
0.5 deg, 0.5 %: 2-4x the measured error); about twice the worst measured error otherwise.
The robot-appearance method is limited by how few and noisy the SfM points on the arm are.
About 20 s per case on 2 cores."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")
pytest.importorskip("open3d")

from services.core.geometry import (
    Sim3,
    Sim3Error,
    sim3_error,
)
from services.core.manifest import FrameSamplingParams, Intrinsics, parse_manifest
from services.reconstruction.align import (
    AlignmentResult,
    align_scene_to_robot,
    write_aligned_model,
)
from services.reconstruction.evaluation import truth_from_camera_poses
from services.reconstruction.frames import sample_frames
from services.reconstruction.sfm import SfmResult, run_sfm
from services.synthetic.capture import synthesize_capture

pytestmark = pytest.mark.e2e

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "block_into_bowl" / "manifest.json"
FRAMES = 32
SIZE = (480, 360)
SEED = 11
# The acceptance for the final (combined) estimate.
FINAL_MAX = (5.0, 0.5, 0.5)  # mm, deg, %
# The robot-appearance method alone: about twice the worst measured error.
ROBOT_MAX_TEXTURED = (6.0, 1.2, 0.7)
ROBOT_MAX_WHITE = (12.0, 3.0, 2.0)
# A plain arm with one good still (issue 16): 5 mm / 0.5 deg / 0.5 %.
PLAIN_ONE_STILL_MAX = (5.0, 0.5, 0.5)
# Capture intrinsics estimated by SfM: about 0.3-1 % focal error distorts the whole model.
ESTIMATED_MAX = (15.0, 1.0, 2.0)


@dataclass
class Case:
    capture: Path
    manifest: object
    sfm: SfmResult
    truth: Sim3
    alignment: AlignmentResult
    ground_truth: dict
    source_index: dict


def reconstruct(
    work: Path,
    *,
    textured: bool,
    given_intrinsics: bool,
    example: Path = EXAMPLE,
    robot: str | None = None,
    seed: int = SEED,
) -> Case:
    capture = work / "capture"
    synthesize_capture(
        example, capture, seed=seed, robot=robot, frames=FRAMES, size=SIZE, textured_robot=textured
    )
    ground_truth = json.loads((capture / "ground_truth.json").read_text())
    manifest = parse_manifest(json.loads((capture / "manifest.json").read_text()))
    report = sample_frames(
        capture / "capture.mp4",
        work / "frames",
        FrameSamplingParams(frame_count=FRAMES, blur_ratio=0.0),
    )
    source_index = {f.file: f.source_frame_index for f in report.frames}
    intrinsics = Intrinsics(**ground_truth["frames"][0]["intrinsics"]) if given_intrinsics else None
    sfm = run_sfm(work / "frames", work / "sfm", intrinsics=intrinsics)
    assert sfm.success, sfm.reason
    alignment = align_scene_to_robot(
        sfm,
        manifest,
        {"fixed": capture / "fixed_camera.png", "wrist": capture / "wrist_camera.png"},
        out_dir=work / "align",
    )
    truth = truth_from_camera_poses(sfm, ground_truth, source_index)
    return Case(capture, manifest, sfm, truth, alignment, ground_truth, source_index)


@pytest.fixture(scope="module")
def textured(tmp_path_factory) -> Case:
    return reconstruct(tmp_path_factory.mktemp("textured"), textured=True, given_intrinsics=True)


@pytest.fixture(scope="module")
def white(tmp_path_factory) -> Case:
    return reconstruct(tmp_path_factory.mktemp("white"), textured=False, given_intrinsics=True)


@pytest.fixture(scope="module")
def textured_estimated(tmp_path_factory) -> Case:
    work = tmp_path_factory.mktemp("estimated")
    return reconstruct(work, textured=True, given_intrinsics=False)


def assert_within(error: Sim3Error, limits: tuple[float, float, float], what: str) -> None:
    mm, deg, percent = limits
    measured = error.to_dict()
    assert error.translation_mm <= mm, (what, measured)
    assert error.rotation_deg <= deg, (what, measured)
    assert error.scale_error_percent <= percent, (what, measured)


@pytest.mark.parametrize(
    ("case_name", "final_max", "robot_max"),
    [
        ("textured", FINAL_MAX, ROBOT_MAX_TEXTURED),
        ("white", FINAL_MAX, ROBOT_MAX_WHITE),
        ("textured_estimated", ESTIMATED_MAX, ESTIMATED_MAX),
    ],
)
def test_both_methods_recover_the_robot_base_frame(case_name, final_max, robot_max, request):
    case: Case = request.getfixturevalue(case_name)
    report = case.sfm.report
    result = case.alignment
    final = sim3_error(result.robot_base_from_sfm, case.truth)
    anchored = sim3_error(result.anchor.robot_base_from_sfm, case.truth)
    robot = sim3_error(result.robot.robot_base_from_sfm, case.truth)
    print(
        f"\n{case_name}: registered {report.registered}/{report.frames}, "
        f"reprojection {report.mean_reprojection_error_px:.2f} px, "
        f"final {final.to_dict()}, anchored {anchored.to_dict()}, robot {robot.to_dict()}, "
        f"robot points {result.robot.robot_points}, timings {result.timings_s}"
    )
    assert report.registered >= 0.9 * report.frames
    assert result.success, result.reason
    assert result.method == "anchoring"
    assert all(g.passed for g in result.gates), [g.message for g in result.gates]
    assert_within(final, final_max, "final")
    assert_within(robot, robot_max, "robot appearance")
    # The reported disagreement is what the two estimates' errors imply.
    assert result.disagreement.translation_mm == pytest.approx(
        sim3_error(
            result.robot.robot_base_from_sfm, result.anchor.robot_base_from_sfm
        ).translation_mm
    )
    saved = json.loads((case.sfm.out_dir.parent / "align" / "alignment.json").read_text())
    assert saved["status"] == "ok" and saved["method"] == "anchoring"


def test_swapped_stills_fail_with_a_reason(textured: Case):
    capture = textured.capture
    result = align_scene_to_robot(
        textured.sfm,
        textured.manifest,
        {"fixed": capture / "wrist_camera.png", "wrist": capture / "fixed_camera.png"},
    )
    assert not result.success
    assert result.failed_gates, result.reason
    assert result.reason


# Gates a no-stills estimate may be refused by: its own uncertainty against the 3 mm /
# 0.3 deg / 0.3 % a textured arm's estimate must meet (QualityGates.max_robot_spread_*), and
# the GrabCut masks it was then refined on.
UNCERTAIN = {"robot_spread_mm", "robot_spread_deg", "robot_spread_percent", "mask_agreement_iou"}


def assert_found_and_judged(result, truth) -> None:
    """A no-stills alignment of a textured arm: the pose search found the robot (the estimate
    within ROBOT_MAX_TEXTURED) and the job either succeeded or was refused only because the
    estimate is too uncertain to use alone."""
    assert result.robot is not None and result.robot.robot_base_from_sfm is not None
    assert result.robot.initial_source == "pose_search"
    found = sim3_error(result.robot.robot_base_from_sfm, truth)
    assert_within(found, ROBOT_MAX_TEXTURED, "no stills")
    if result.success:
        assert result.method == "robot_appearance" and "no stills" in result.reason
    else:
        assert {g.name for g in result.failed_gates} <= UNCERTAIN, result.reason
        assert "upload both deployment-camera stills" in result.reason


def test_without_stills_the_pose_search_finds_the_robot(textured: Case):
    result = align_scene_to_robot(textured.sfm, textured.manifest, {})
    error = sim3_error(result.robot.robot_base_from_sfm, textured.truth)
    print(f"\nno stills: {result.reason}; {error.to_dict()}; {result.timings_s}")
    # The robot-appearance method alone, so its limits: measured 2.7 mm / 0.56 deg / 0.18 %
    # on this 32-frame capture (bootstrap 0.34 deg / 0.33 % of scale: refused since the
    # spread gates ask for the textured bound), 0.7 mm / 0.05 deg / 0.06 % on 48 frames at
    # 640x480.
    assert_found_and_judged(result, textured.truth)


def test_without_stills_a_plain_robot_is_either_close_or_refused(white: Case):
    # 170-420 noisy points on a plain white arm: the search may land far off, and then the
    # estimate's bootstrap spread must say so before anything is planned on it.
    result = align_scene_to_robot(white.sfm, white.manifest, {})
    error = None
    if result.robot_base_from_sfm is not None:
        error = sim3_error(result.robot_base_from_sfm, white.truth).to_dict()
    print(f"\nplain robot, no stills: {result.reason}; {error}")
    if result.success:
        assert_within(sim3_error(result.robot_base_from_sfm, white.truth), ROBOT_MAX_WHITE, "")
    else:
        assert {g.name for g in result.failed_gates} & {"robot_spread_mm", "robot_spread_deg"}


def test_the_fixed_still_alone_is_enough_for_a_textured_robot(textured: Case):
    result = align_scene_to_robot(
        textured.sfm, textured.manifest, {"fixed": textured.capture / "fixed_camera.png"}
    )
    print(f"\nfixed still only: {result.reason}")
    assert result.success, result.reason
    assert result.method == "robot_appearance"
    assert result.robot.initial_source == "one_still"
    assert "the fixed still fixed the pose" in result.reason
    assert_within(sim3_error(result.robot_base_from_sfm, textured.truth), ROBOT_MAX_TEXTURED, "one")


def test_the_fixed_still_alone_is_not_enough_for_a_plain_robot(white: Case):
    result = align_scene_to_robot(
        white.sfm, white.manifest, {"fixed": white.capture / "fixed_camera.png"}
    )
    error = None
    if result.robot_base_from_sfm is not None:
        error = sim3_error(result.robot_base_from_sfm, white.truth)
    print(f"\nplain robot, fixed still only: {result.reason}; {error and error.to_dict()}")
    # The still fixes the pose up to scale; the robot's outline (GrabCut masks) or its few
    # points the scale: within the bound for a plain arm, or refused with a reason.
    if result.success:
        assert result.robot.initial_source == "one_still"
        assert_within(error, PLAIN_ONE_STILL_MAX, "plain, fixed still")
    else:
        assert result.status == "gate_failed"
        assert {g.name for g in result.failed_gates} & {"robot_spread_mm", "robot_spread_deg"}


def test_a_plain_robot_with_a_featureless_wrist_still_uses_the_fixed_one(
    white: Case, tmp_path: Path
):
    # Issue 16's acceptance: a good fixed still beside a wrist still that sees no texture (its
    # view blurred away, as bench/align.py and bench/fidelity.py --weak-wrist make it): the
    # fixed still and the robot model align it within 5 mm / 0.5 deg / 0.5 %, or it is refused
    # with the wrist still's own reason, never a generic one.
    from PIL import Image, ImageFilter

    featureless = tmp_path / "wrist_featureless.png"
    wrist = Image.open(white.capture / "wrist_camera.png")
    wrist.filter(ImageFilter.GaussianBlur(12)).save(featureless)
    result = align_scene_to_robot(
        white.sfm,
        white.manifest,
        {"fixed": white.capture / "fixed_camera.png", "wrist": featureless},
    )
    error = None
    if result.robot_base_from_sfm is not None:
        error = sim3_error(result.robot_base_from_sfm, white.truth)
    print(f"\nplain robot, featureless wrist still: {result.reason}; {error and error.to_dict()}")
    wrist_still = next(s for s in result.anchor.stills if s.name == "wrist")
    assert not wrist_still.success and wrist_still.reason.startswith("wrist still: only")
    assert "wrist still: only" in result.reason, result.reason
    assert "upload both" not in result.reason, result.reason
    if result.success:
        assert result.method == "robot_appearance"
        assert result.robot.initial_source == "one_still"
        assert "the fixed still fixed the pose" in result.reason
        assert_within(error, PLAIN_ONE_STILL_MAX, "plain, fixed still + featureless wrist")
    else:
        assert result.status == "gate_failed", result.reason


def test_the_aligned_model_lives_in_the_robot_base_frame(textured: Case, tmp_path: Path):
    final = textured.alignment.robot_base_from_sfm
    out = write_aligned_model(textured.sfm.model_path, final, tmp_path / "aligned")
    import pycolmap

    aligned = pycolmap.Reconstruction(str(out))
    errors = []
    for image in aligned.images.values():
        true_pose = textured.ground_truth["frames"][textured.source_index[image.name]]
        true_centre = np.array(true_pose["robot_base_from_camera"])[:3, 3]
        errors.append(np.linalg.norm(image.projection_center() - true_centre))
    assert len(errors) == textured.sfm.report.registered
    assert 1000 * float(np.median(errors)) < 5.0, errors


@pytest.mark.parametrize(
    ("example", "robot", "seed"),
    [
        ("fruit_packing", "panda", 12),
        ("block_into_bowl", "panda", 13),
        ("fruit_packing", "xarm7", 13),
    ],
)
def test_other_robots_examples_and_seeds_align_with_and_without_stills(
    example, robot, seed, tmp_path: Path
):
    # With the block_into_bowl / xarm7 / seed 11 cases above: both robots, both examples,
    # three seeds (the bench sweeps all twelve at full size).
    path = EXAMPLE.parents[1] / example / "manifest.json"
    case = reconstruct(
        tmp_path, textured=True, given_intrinsics=True, example=path, robot=robot, seed=seed
    )
    report = case.sfm.report
    assert report.registered >= 0.9 * report.frames
    assert case.alignment.success, case.alignment.reason
    final = sim3_error(case.alignment.robot_base_from_sfm, case.truth)
    robot_alone = sim3_error(case.alignment.robot.robot_base_from_sfm, case.truth)
    no_stills = align_scene_to_robot(case.sfm, case.manifest, {})
    print(
        f"\n{example} {robot} {seed}: final {final.to_dict()}, robot {robot_alone.to_dict()}, "
        f"no stills {no_stills.reason}"
    )
    assert_within(final, FINAL_MAX, "final")
    assert_within(robot_alone, ROBOT_MAX_TEXTURED, "robot appearance")
    assert_found_and_judged(no_stills, case.truth)
