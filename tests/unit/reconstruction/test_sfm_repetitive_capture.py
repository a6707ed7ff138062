"""SfM on a capture with repetitive textures (brick walls, a tiled table): the frames that reach
splat training are the ones registered where they were filmed (within 2 cm of their true
pose under the robust ground-truth fit), and frames registered off the camera's path are
dropped from the model and counted, shown by moving two real frames 3 m away.

Measured (seed 7, 480x360, 48 of 120 frames): pycolmap registers all 48 frames where they
belong (median 3.3 mm, max 9 mm from the truth), so the filter drops none there; at 320x240 or
over a shorter (faster) orbit the same scene gives 2-4 cm drift that no trajectory test sees
(see the report of issue 16, item 6). About a minute of SfM."""

from __future__ import annotations

import json

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from services.core.manifest import FrameSamplingParams, parse_manifest  # noqa: E402
from services.reconstruction.evaluation import (  # noqa: E402
    camera_pairs,
    fit_truth,
    fit_truth_robustly,
    ground_truth_report,
    per_frame_camera_errors,
)
from services.reconstruction.frames import sample_frames  # noqa: E402
from services.reconstruction.sfm import (  # noqa: E402
    SfmParams,
    drop_misregistered_frames,
    list_frames,
    run_sfm,
)
from services.synthetic.capture import synthesize_capture  # noqa: E402
from services.synthetic.photometric import Photometric  # noqa: E402
from tests.factories.paths import EXAMPLES  # noqa: E402

# The capture and SfM of the shared fixture: about a minute alone on 2 cores, 3.5 min or more
# when the machine is shared.
pytestmark = pytest.mark.timeout(900)
MAX_FRAME_ERROR_MM = 20.0


@pytest.fixture(scope="module")
def repetitive(tmp_path_factory):
    root = tmp_path_factory.mktemp("repetitive")
    capture = synthesize_capture(
        EXAMPLES / "block_into_bowl" / "manifest.json",
        root / "capture",
        seed=7,
        frames=120,
        size=(480, 360),
        photometric=Photometric(wall_material="brick", table_material="tiles"),
    )
    sampled = sample_frames(
        capture.video, root / "frames", FrameSamplingParams(frame_count=48, blur_ratio=0.0)
    )
    manifest = parse_manifest(capture.manifest.read_text())
    sfm = run_sfm(root / "frames", root / "sfm", intrinsics=manifest.cameras.capture.intrinsics)
    truth = json.loads(capture.ground_truth.read_text())
    source_index = {f.file: f.source_frame_index for f in sampled.frames}
    return sfm, truth, source_index


def test_no_frame_far_from_its_true_pose_reaches_splat_training(repetitive):
    sfm, truth, source_index = repetitive
    assert sfm.success, sfm.reason
    model = sfm.load_model()
    kept = {img.name for img in model.images.values() if img.has_pose}
    report = sfm.report
    # The report counts what the model lost: kept + dropped = what SfM registered.
    assert len(kept) == report.registered
    assert not kept & set(report.misregistered_frames)
    assert report.misregistered == len(report.misregistered_frames)
    pairs = camera_pairs(sfm, truth, source_index)
    fit = fit_truth_robustly(pairs)
    position_mm, _ = per_frame_camera_errors(fit.robot_base_from_sfm, pairs.in_sfm, pairs.in_robot)
    worst = {n: round(float(e), 1) for n, e in zip(pairs.names, position_mm, strict=True) if e > 10}
    assert position_mm.max() < MAX_FRAME_ERROR_MM, worst
    assert report.registered >= 0.8 * report.frames


def test_frames_moved_off_the_path_in_a_real_model_are_dropped(repetitive):
    sfm, _, _ = repetitive
    model = sfm.load_model()
    names = list_frames(sfm.image_dir)
    by_name = {img.name: img for img in model.images.values() if img.has_pose}
    before_points = model.num_points3D()
    moved = [n for n in names if n in by_name][10:12]
    for name in moved:
        image = by_name[name]
        pose = image.cam_from_world()
        # 3 m (in model units: the path's own length sets the scale) and 20 degrees away.
        centres = np.array([img.projection_center() for img in by_name.values()])
        span = float(np.linalg.norm(centres.max(0) - centres.min(0)))
        angle = np.radians(20.0)
        turn = np.array(
            [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        )
        rotation = turn @ pose.rotation.matrix()
        centre = image.projection_center() + np.array([span, -span, 0.2 * span])
        image.frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(rotation), -rotation @ centre
        )
    dropped = drop_misregistered_frames(model, names, SfmParams())
    assert dropped == moved
    assert model.num_reg_images() == len(by_name) - 2
    assert 0 < model.num_points3D() <= before_points


class _Estimate:
    """An AlignmentResult's estimates, as alignment_errors reads them: only the final one."""

    def __init__(self, robot_base_from_sfm):
        self.robot_base_from_sfm = robot_base_from_sfm
        self.anchor = None
        self.robot = None


def test_the_ground_truth_report_carries_the_fit_and_per_frame_camera_errors(repetitive):
    sfm, truth, source_index = repetitive
    fit = fit_truth(sfm, truth, source_index)
    report = ground_truth_report(sfm, _Estimate(fit.robot_base_from_sfm), truth, source_index)
    assert report["final"]["translation_m"] == pytest.approx(0.0, abs=1e-9)
    assert report["truth_fit"]["frames"] == sfm.report.registered
    assert report["truth_fit"]["outliers"] == len(report["truth_fit"]["outlier_frames"])
    cameras = report["final"]["cameras"]
    assert cameras["frames"] == sfm.report.registered
    assert cameras["median_mm"] <= cameras["p95_mm"] <= cameras["max_mm"] < MAX_FRAME_ERROR_MM
