"""Reconstruction against ground truth: the true robot_base_from_sfm of a synthetic capture
(fitted to its frames' true camera poses) and each alignment estimate's error against it."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.core.geometry import Sim3, invert_rigid, sim3_error, sim3_from_camera_pairs


def truth_from_camera_poses(sfm, ground_truth: dict, source_index: dict[str, int]) -> Sim3:
    """robot_base_from_sfm fitted to every registered frame's SfM pose vs its true pose
    (ground_truth.json of `dream capture synth`; source_index: frame file -> video frame)."""
    model = sfm.load_model()
    in_sfm, in_robot = [], []
    for image in model.images.values():
        if image.has_pose and image.name in source_index:
            cam_from_sfm = np.eye(4)
            cam_from_sfm[:3, :] = image.cam_from_world().matrix()
            in_sfm.append(invert_rigid(cam_from_sfm))
            frame = ground_truth["frames"][source_index[image.name]]
            in_robot.append(np.array(frame["robot_base_from_camera"]))
    return sim3_from_camera_pairs(np.stack(in_sfm), np.stack(in_robot))


def alignment_errors(alignment, truth: Sim3) -> dict[str, dict[str, Any]]:
    """sim3_error of the final, anchoring and robot-appearance estimates of `alignment` (an
    AlignmentResult) against `truth`, those that exist."""
    errors = {}
    for name, estimate in (
        ("final", alignment.robot_base_from_sfm),
        ("anchoring", getattr(alignment.anchor, "robot_base_from_sfm", None)),
        ("robot_appearance", getattr(alignment.robot, "robot_base_from_sfm", None)),
    ):
        if estimate is not None:
            errors[name] = sim3_error(estimate, truth).__dict__
    return errors
