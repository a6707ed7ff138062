"""The file format a DREAM dataset shares with its readers (the evaluator in the twin): the
LeRobot feature keys, the pose fields of `observation.environment_state` and the columns DREAM
adds to lerobot's per-episode metadata (JSON text)."""

from __future__ import annotations

FRONT_IMAGE = "observation.images.front"
WRIST_IMAGE = "observation.images.wrist"
STATE = "observation.state"
ENVIRONMENT_STATE = "observation.environment_state"
ACTION = "action"
# One object's pose in observation.environment_state: xyz meters + wxyz, robot base frame.
POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
# Episode metadata columns in meta/episodes/*.parquet: the trial index, its seed sequence and
# the initial layout ({"objects": {name: pose}, "arm_q": [...], "gripper_command": g}).
EPISODE_METADATA_COLUMNS = {
    "trial": "dream/trial",
    "seed": "dream/trial_seed",
    "initial_layout": "dream/initial_layout",
}

__all__ = [
    "ACTION",
    "ENVIRONMENT_STATE",
    "EPISODE_METADATA_COLUMNS",
    "FRONT_IMAGE",
    "POSE_FIELDS",
    "STATE",
    "WRIST_IMAGE",
]
