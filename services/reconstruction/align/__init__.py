"""SIM(3) alignment of a reconstruction to the robot base frame: deployment-camera anchoring
(anchor), the robot-appearance method (surface, observations, icp, coarse, silhouette,
pose_search, appearance), the quality gates (gates) and the decision between them (scene)."""

from services.reconstruction.align.scene import (
    AlignmentResult,
    align_scene_to_robot,
    write_aligned_model,
)

__all__ = ["AlignmentResult", "align_scene_to_robot", "write_aligned_model"]
