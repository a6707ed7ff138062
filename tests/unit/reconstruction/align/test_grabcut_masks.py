"""Masks without a learned model: GrabCut seeded by the projected robot recovers a plain arm's
outline, and an estimate refined on them either meets the bound or is refused (issue 16
item 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from services.core.geometry import sim3_error
from services.reconstruction.align.gates import (
    QualityGates,
    check_reconstruction_gates,
    failed_gates,
)
from services.reconstruction.align.grabcut_masks import (
    GrabCutMasks,
    GrabCutParams,
    grabcut_refine,
    refine_with_image_masks,
)
from services.reconstruction.align.observations import ModelObservations
from services.reconstruction.align.params import RobotAlignParams
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    make_observations,
    make_robot_surface,
    perturbed,
)

pytest.importorskip("open3d")
pytest.importorskip("cv2")

# The bound for a plain arm without stills: mm, deg, %.
BOUND = (5.0, 0.5, 0.5)
# A coarser silhouette grid and fewer evaluations than a job uses keep these tests fast.
FAST = RobotAlignParams(image_mask_silhouette_side=80, silhouette_max_evals=250)


def wood(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A brownish, smoothly varying table texture (H, W, 3) uint8."""
    noise = ndimage.gaussian_filter(rng.normal(size=shape), 3.0)
    noise = (noise - noise.min()) / (np.ptp(noise) + 1e-12)
    base = np.array([150.0, 105.0, 60.0])
    return np.clip(base + 70 * (noise[..., None] - 0.5), 0, 255).astype(np.uint8)


def film(observations, surface, tmp_path: Path, rng, *, camouflaged: bool = False) -> Path:
    """One frame per view: the posed robot at the truth, plain white with mild shading and
    sensor noise, over a wooden table (camouflaged: painted with the table's texture)."""
    for view in observations.views:
        robot = surface.silhouette(view, ROBOT_FROM_SFM)
        image = wood(robot.shape, rng).astype(np.float64)
        if camouflaged:
            paint = wood(robot.shape, rng).astype(np.float64)
        else:
            shade = ndimage.gaussian_filter(rng.normal(size=robot.shape), 8.0)
            paint = np.repeat((225 + 400 * shade)[..., None], 3, axis=2)
        image[robot] = paint[robot]
        image += rng.normal(scale=4.0, size=image.shape)
        frame = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))
        frame.save(tmp_path / view.name, format="PNG")
    return tmp_path


def plain_arm(observations: ModelObservations, is_robot, rng, keep: int = 60, noise_m=0.004):
    """The model as a plain arm reconstructs: only `keep` points on the robot, noisy."""
    robot_idx = rng.choice(np.flatnonzero(is_robot), keep, replace=False)
    kept = np.sort(np.r_[robot_idx, np.flatnonzero(~is_robot)])
    xyz = observations.xyz.copy()
    robot_frame = ROBOT_FROM_SFM.apply(xyz[robot_idx])
    xyz[robot_idx] = ROBOT_FROM_SFM.inverse().apply(
        robot_frame + rng.normal(scale=noise_m, size=robot_frame.shape)
    )
    old_to_new = -np.ones(len(xyz), dtype=np.int64)
    old_to_new[kept] = np.arange(len(kept))
    obs = np.isin(observations.obs_point, kept)
    return ModelObservations(
        views=observations.views,
        point_ids=observations.point_ids[kept],
        xyz=xyz[kept],
        obs_point=old_to_new[observations.obs_point[obs]],
        obs_view=observations.obs_view[obs],
        obs_xy=observations.obs_xy[obs],
    )


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_grabcut_recovers_a_plain_arm_outline_from_an_offset_projection(tmp_path):
    rng = np.random.default_rng(3)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng, size=(320, 240))
    frames = film(observations, surface, tmp_path, rng)
    start = perturbed(ROBOT_FROM_SFM, mm=15.0, deg=1.5, percent=1.5)
    masks = GrabCutMasks(frames, surface, start, GrabCutParams())
    before, after = [], []
    for view in observations.views:
        truth = surface.silhouette(view, ROBOT_FROM_SFM)
        before.append(iou(surface.silhouette(view, start), truth))
        after.append(iou(masks(view), truth))
    # The colour evidence moves the outline onto the arm the frames show.
    assert np.mean(after) > 0.9 and np.mean(after) > np.mean(before) + 0.05, (before, after)
    summary = masks.summary()
    assert summary["refined_views"] == len(observations.views)
    assert 0 < summary["min_iou"] <= summary["mean_iou"] < 1


def test_a_projection_over_the_whole_frame_is_left_unrefined():
    # A pose-search estimate far off can put the robot over every pixel of a frame (found by
    # the fidelity sweep's test): GrabCut has no background to model and raised; the frame
    # keeps its projection and is not counted in the agreement.
    image = np.random.default_rng(0).integers(0, 255, (90, 120, 3), dtype=np.uint8)
    whole = np.ones((90, 120), dtype=bool)
    assert grabcut_refine(image, whole, stride=2) is None
    almost = whole.copy()
    almost[0, :3] = False
    assert grabcut_refine(image, almost, stride=2) is None
    half = whole.copy()
    half[:, :60] = False
    assert grabcut_refine(image, half, stride=2) is not None


@pytest.mark.parametrize("camouflaged", [False, True], ids=["white_on_wood", "camouflaged"])
def test_a_plain_arm_without_stills_meets_the_bound_or_is_refused(tmp_path, camouflaged):
    rng = np.random.default_rng(5)
    surface = make_robot_surface()
    observations, is_robot = make_observations(surface, rng, size=(320, 240))
    frames = film(observations, surface, tmp_path, rng, camouflaged=camouflaged)
    model = plain_arm(observations, is_robot, rng)
    # Where the pose search + point ICP leave a plain arm (measured 6-8 mm, 0.6-0.8 deg).
    start = perturbed(ROBOT_FROM_SFM, mm=8.0, deg=0.8, percent=0.8)
    result = refine_with_image_masks(model, surface, start, frames, FAST)
    gates = check_reconstruction_gates(QualityGates(), robot=result, robot_is_final=True)
    accepted = result.success and not failed_gates(gates)
    error = sim3_error(result.robot_base_from_sfm, ROBOT_FROM_SFM) if result.success else None
    if accepted:
        # Never succeeds outside the bound.
        assert error.translation_mm <= BOUND[0], (error.to_dict(), result.spread)
        assert error.rotation_deg <= BOUND[1], (error.to_dict(), result.spread)
        assert error.scale_error_percent <= BOUND[2], (error.to_dict(), result.spread)
    if not camouflaged:
        # With a visible outline the masks move the estimate towards the truth. Here (8 views
        # of 320x240 on an 80-cell grid) the restarted term does not find the same answer
        # again, so the spread gate refuses it: the case a split of the views into halves
        # let through 5.2 mm / 0.59 deg / 0.79 % off (spread 0.6 mm).
        assert result.mask_agreement_iou > 0.85, result.mask_agreement_iou
        before = sim3_error(start, ROBOT_FROM_SFM)
        assert error.translation_mm < before.translation_mm, error.to_dict()
        assert error.scale_error_percent < before.scale_error_percent, error.to_dict()
