"""Reconstruction against ground truth: the true robot_base_from_sfm of a synthetic capture,
fitted robustly to its frames' true camera poses (frames SfM put in the wrong place are left
out and counted), and each alignment estimate's error against it, as a SIM(3) error and as
per-frame camera errors (what a frame's pose under the estimate is off by, in the robot base
frame)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from services.core.geometry import (
    Sim3,
    invert_rigid,
    rotation_angle_deg,
    sim3_error,
    sim3_from_camera_pairs,
)

# A frame is an outlier of the truth fit when its camera is off by more than the median
# plus this many robust standard deviations (1.4826 MAD) of all frames' errors, and more than
# the floors below (a frame 1 mm off among frames 0.2 mm off is still a good frame).
OUTLIER_SIGMAS = 6.0
OUTLIER_FLOOR_MM = 5.0
OUTLIER_FLOOR_DEG = 0.5


@dataclass(frozen=True)
class CameraPairs:
    """The registered frames that have a true pose: names, SfM-frame poses (N, 4, 4,
    sfm_from_camera) and true poses (N, 4, 4, robot_base_from_camera, meters)."""

    names: tuple[str, ...]
    in_sfm: npt.NDArray[np.float64]
    in_robot: npt.NDArray[np.float64]


@dataclass(frozen=True)
class TruthFit:
    """The true robot_base_from_sfm and how it was fitted: `frames` registered frames with a
    true pose, `outliers` (names) left out because their camera was off the others' fit,
    and the per-frame camera errors of the fit on the frames kept (`inlier_cameras`)."""

    robot_base_from_sfm: Sim3
    frames: int
    outliers: tuple[str, ...]
    inlier_cameras: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "outliers": len(self.outliers),
            "outlier_frames": list(self.outliers),
            "inlier_cameras": self.inlier_cameras,
            "robot_base_from_sfm": self.robot_base_from_sfm.to_dict(),
        }


def camera_pairs(
    sfm, ground_truth: dict, source_index: dict[str, int], pose_key: str = "robot_base_from_camera"
) -> CameraPairs:
    """Every registered frame's SfM pose beside its true pose (ground_truth.json of `dream
    capture synth`, or of `dream capture synth-object` with pose_key "table_from_camera";
    source_index: frame file -> video frame)."""
    model = sfm.load_model()
    names, in_sfm, in_robot = [], [], []
    for image in sorted(model.images.values(), key=lambda img: img.name):
        if image.has_pose and image.name in source_index:
            cam_from_sfm = np.eye(4)
            cam_from_sfm[:3, :] = image.cam_from_world().matrix()
            names.append(image.name)
            in_sfm.append(invert_rigid(cam_from_sfm))
            frame = ground_truth["frames"][source_index[image.name]]
            in_robot.append(np.array(frame[pose_key], dtype=np.float64))
    if len(names) < 2:
        raise ValueError(f"need at least 2 registered frames with a true pose, got {len(names)}")
    return CameraPairs(tuple(names), np.stack(in_sfm), np.stack(in_robot))


def per_frame_camera_errors(
    estimate: Sim3, in_sfm: npt.ArrayLike, in_robot: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Each frame's camera under `estimate` (robot_base_from_sfm) against its true pose:
    (position error in mm, view rotation error in degrees), both (N,)."""
    in_sfm, in_robot = np.asarray(in_sfm), np.asarray(in_robot)
    posed = np.stack([estimate.apply_to_pose(p) for p in in_sfm])
    position_mm = 1000.0 * np.linalg.norm(posed[:, :3, 3] - in_robot[:, :3, 3], axis=1)
    angle_deg = np.array(
        [rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(posed, in_robot, strict=True)]
    )
    return position_mm, angle_deg


def summarise_camera_errors(position_mm: npt.ArrayLike, angle_deg: npt.ArrayLike) -> dict:
    """Median, 95th percentile and maximum of per-frame camera errors (mm, degrees), and how
    many frames are more than 20 mm off."""
    position_mm, angle_deg = np.asarray(position_mm), np.asarray(angle_deg)
    if not len(position_mm):
        return {"frames": 0}
    return {
        "frames": len(position_mm),
        "median_mm": round(float(np.median(position_mm)), 3),
        "p95_mm": round(float(np.percentile(position_mm, 95)), 3),
        "max_mm": round(float(position_mm.max()), 3),
        "median_deg": round(float(np.median(angle_deg)), 4),
        "p95_deg": round(float(np.percentile(angle_deg, 95)), 4),
        "max_deg": round(float(angle_deg.max()), 4),
        "over_20mm": int((position_mm > 20.0).sum()),
    }


def fit_truth_robustly(pairs: CameraPairs) -> TruthFit:
    """robot_base_from_sfm from the camera pairs, robust to frames SfM registered in the
    wrong place: least median of squares over deterministic candidate fits (all frames and
    overlapping blocks of consecutive frames), then refitted on the frames whose camera error
    is within the median + OUTLIER_SIGMAS robust deviations (and the floors), until the
    kept set stops changing. A least-squares fit over every frame would let two frames 3 m
    off move the answer by decimetres."""
    n = len(pairs.names)
    candidates = [np.arange(n)]
    block = max(5, n // 4)
    for start in range(0, max(1, n - block + 1), max(1, block // 2)):
        candidates.append(np.arange(start, min(n, start + block)))
    best, best_score = None, np.inf
    for idx in candidates:
        if len(idx) < 3:
            continue
        try:
            fit = sim3_from_camera_pairs(pairs.in_sfm[idx], pairs.in_robot[idx])
        except ValueError:
            continue
        position_mm, _ = per_frame_camera_errors(fit, pairs.in_sfm, pairs.in_robot)
        score = float(np.median(position_mm))
        if score < best_score:
            best, best_score = fit, score
    if best is None:
        best = sim3_from_camera_pairs(pairs.in_sfm, pairs.in_robot)
    keep = np.ones(n, dtype=bool)
    for _ in range(10):
        position_mm, angle_deg = per_frame_camera_errors(best, pairs.in_sfm, pairs.in_robot)
        new_keep = (position_mm <= _outlier_threshold(position_mm, OUTLIER_FLOOR_MM)) & (
            angle_deg <= _outlier_threshold(angle_deg, OUTLIER_FLOOR_DEG)
        )
        if new_keep.sum() < 2:
            break
        best = sim3_from_camera_pairs(pairs.in_sfm[new_keep], pairs.in_robot[new_keep])
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    position_mm, angle_deg = per_frame_camera_errors(best, pairs.in_sfm, pairs.in_robot)
    return TruthFit(
        robot_base_from_sfm=best,
        frames=n,
        outliers=tuple(name for name, k in zip(pairs.names, keep, strict=True) if not k),
        inlier_cameras=summarise_camera_errors(position_mm[keep], angle_deg[keep]),
    )


def _outlier_threshold(errors: npt.NDArray[np.float64], floor: float) -> float:
    median = float(np.median(errors))
    mad = float(np.median(np.abs(errors - median)))
    return max(median + OUTLIER_SIGMAS * 1.4826 * mad, floor)


def fit_truth(sfm, ground_truth: dict, source_index: dict[str, int]) -> TruthFit:
    """fit_truth_robustly on the registered frames of `sfm` (see camera_pairs)."""
    return fit_truth_robustly(camera_pairs(sfm, ground_truth, source_index))


def truth_from_camera_poses(sfm, ground_truth: dict, source_index: dict[str, int]) -> Sim3:
    """robot_base_from_sfm fitted robustly to the registered frames' SfM poses vs their true
    poses (fit_truth; frames registered in the wrong place are left out)."""
    return fit_truth(sfm, ground_truth, source_index).robot_base_from_sfm


def alignment_errors(
    alignment, truth: Sim3, pairs: CameraPairs | None = None
) -> dict[str, dict[str, Any]]:
    """sim3_error of the final, anchoring and robot-appearance estimates of `alignment` (an
    AlignmentResult) against `truth`, those that exist; with `pairs`, each also carries
    "cameras": its per-frame camera errors over every registered frame (mm, degrees)."""
    errors = {}
    for name, estimate in (
        ("final", alignment.robot_base_from_sfm),
        ("anchoring", getattr(alignment.anchor, "robot_base_from_sfm", None)),
        ("robot_appearance", getattr(alignment.robot, "robot_base_from_sfm", None)),
    ):
        if estimate is not None:
            errors[name] = dict(sim3_error(estimate, truth).__dict__)
            if pairs is not None:
                position_mm, angle_deg = per_frame_camera_errors(
                    estimate, pairs.in_sfm, pairs.in_robot
                )
                errors[name]["cameras"] = summarise_camera_errors(position_mm, angle_deg)
    return errors


def ground_truth_report(
    sfm, alignment, ground_truth: dict, source_index: dict[str, int]
) -> dict[str, Any]:
    """What `dream reconstruct --ground-truth` reports: each estimate's SIM(3) error against
    the robust truth fit with its per-frame camera errors, and how the truth was fitted
    ("truth_fit": frames, outliers left out and their names)."""
    pairs = camera_pairs(sfm, ground_truth, source_index)
    fit = fit_truth_robustly(pairs)
    return alignment_errors(alignment, fit.robot_base_from_sfm, pairs) | {
        "truth_fit": fit.to_dict()
    }
