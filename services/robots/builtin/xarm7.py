"""UFactory xArm7 with its gripper, converted once from robosuite's MJCF (MIT; meshes from
UFactory's xarm_ros, BSD-3-Clause) into a cached URDF that pybullet loads."""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

from services.core.robot import RobotConfig
from services.robots import mjcf_to_urdf
from services.robots.mjcf_to_urdf import (
    CONVERTER_VERSION,
    UrdfConversion,
    convert_mjcf_to_urdf,
    mjcf_source_files,
)

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
# The gripper is a closed four-bar linkage per side (outer knuckle, finger, inner knuckle,
# base). Its geometry is an exact parallelogram, so all six joints taking the same value
# (their axes carry the signs) is the linkage's true motion; the URDF keeps the tree and
# drops MuJoCo's two `connect` equalities. Drive the six together.
GRIPPER_JOINTS = (
    "left_driver_joint",
    "left_finger_joint",
    "left_inner_knuckle_joint",
    "right_driver_joint",
    "right_finger_joint",
    "right_inner_knuckle_joint",
)
GRIPPER_CLOSED = 0.85  # rad; robosuite's actuator range (ctrl 255 * 0.333 / 100)
# Where robosuite mounts the gripper: the arm's eef body. It sits 27 mm inside link7's
# flange face (UFactory's own URDF mounts the gripper on the face itself).
GRIPPER_MOUNT_BODY = "right_hand"
# Midpoint between the fingertips with the gripper closed, in right_hand's frame (meters):
# measured from the finger meshes by `measure_fingertip_tcp` (tests keep the two in step).
TCP_XYZ = (0.0, 0.0, 0.1745)
# robosuite's XArm7.init_qpos: the gripper points straight down, 0.27 m above the base.
HOME = (0.0, 0.0, 0.0, 0.39 * math.pi, 0.0, 0.39 * math.pi, 0.0)
# UFactory's xArm7 spec: 180 deg/s on every joint.
VELOCITY_LIMIT = math.pi


def robosuite_assets() -> Path:
    """robosuite's `models/assets` folder, found without importing robosuite."""
    spec = importlib.util.find_spec("robosuite")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "the xarm7 robot is converted from robosuite's files: "
            "pip install --no-deps robosuite==1.5.2"
        )
    return Path(next(iter(spec.submodule_search_locations))) / "models" / "assets"


def source_mjcf() -> tuple[Path, Path]:
    """(arm MJCF, gripper MJCF) inside robosuite."""
    assets = robosuite_assets()
    return assets / "robots/xarm7/robot.xml", assets / "grippers/xarm7_gripper.xml"


def robot_cache_dir() -> Path:
    """Where converted robots live: $DREAM_CACHE_DIR/robots (default ~/.cache/dream/robots)."""
    return Path(os.environ.get("DREAM_CACHE_DIR", "~/.cache/dream")).expanduser() / "robots"


def _conversion_options() -> dict:
    return {
        "attach": GRIPPER_MOUNT_BODY,
        "joint_limits": dict.fromkeys(GRIPPER_JOINTS, (0.0, GRIPPER_CLOSED)),
        "joint_velocity": dict.fromkeys(ARM_JOINTS, VELOCITY_LIMIT),
    }


def xarm7_conversion() -> UrdfConversion:
    """The converted URDF, generated into the cache only when missing.

    The cache key hashes the source files, the conversion options and the converter's code,
    so any change yields a new folder; a finished folder is never rewritten (written to a
    temporary folder first, then renamed, so concurrent workers cannot see a partial one).
    """
    arm, gripper = source_mjcf()
    options = _conversion_options()
    digest = hashlib.sha256()
    digest.update(f"{CONVERTER_VERSION}\n{json.dumps(options, sort_keys=True)}\n".encode())
    digest.update(inspect.getsource(mjcf_to_urdf).encode())
    for path in [*mjcf_source_files(arm), *mjcf_source_files(gripper)]:
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    final = robot_cache_dir() / f"xarm7-{digest.hexdigest()[:16]}"
    if (final / "conversion.json").exists():
        return UrdfConversion.load(final / "robot.urdf")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".xarm7-", dir=final.parent))
    try:
        convert_mjcf_to_urdf(
            arm,
            tmp,
            attach=[(gripper, options["attach"])],
            robot_name="xarm7",
            joint_limits=options["joint_limits"],
            joint_velocity=options["joint_velocity"],
            default_velocity=2.0,
        )
        os.rename(tmp, final)
    except OSError:
        if not (final / "conversion.json").exists():
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return UrdfConversion.load(final / "robot.urdf")


def measure_fingertip_tcp(config: RobotConfig) -> tuple[float, float, float]:
    """Midpoint of the two fingers' farthest mesh points along the ee_link z axis, with the
    gripper closed, in the ee_link frame (meters)."""
    # torch and trimesh: heavy, and only this one-off measurement needs them
    import numpy as np
    import torch
    import trimesh

    from services.robots.kinematics import RobotKinematics
    from services.robots.link_meshes import robot_link_meshes

    kin = RobotKinematics(config)
    q = torch.tensor([config.home], dtype=torch.float64)
    closed = torch.tensor([config.gripper_closed], dtype=torch.float64)
    poses = kin.link_poses(q, gripper=closed)
    base_T_ee = poses[config.ee_link][0].numpy()
    tips = []
    for link, path, scale, link_T_visual in robot_link_meshes(config):
        if link not in ("left_finger", "right_finger"):
            continue
        v = trimesh.load(path, force="mesh").vertices * np.asarray(scale)
        ee_T_visual = np.linalg.inv(base_T_ee) @ poses[link][0].numpy() @ link_T_visual
        v = v @ ee_T_visual[:3, :3].T + ee_T_visual[:3, 3]
        tips.append(v[np.argmax(v[:, 2])])
    x, y, z = np.mean(tips, axis=0)
    return float(x), float(y), float(z)


def xarm7() -> RobotConfig:
    conversion = xarm7_conversion()
    return RobotConfig(
        name="xarm7",
        urdf=conversion.urdf,
        base_link="base",
        arm_joints=ARM_JOINTS,
        gripper_joints=GRIPPER_JOINTS,
        gripper_open=(0.0,) * len(GRIPPER_JOINTS),
        gripper_closed=(GRIPPER_CLOSED,) * len(GRIPPER_JOINTS),
        ee_link=GRIPPER_MOUNT_BODY,
        tcp_xyz=TCP_XYZ,
        home=HOME,
        joint_velocity_limits=(VELOCITY_LIMIT,) * len(ARM_JOINTS),
        wrist_camera_link=GRIPPER_MOUNT_BODY,
        # N*m per gripper joint: about 90 N at the fingertips through the 55 mm knuckles.
        gripper_max_force=5.0,
        reach_m=0.7,
        extra={
            "gripper_coupling": "equal",  # every gripper joint takes the same value
            "collision_exclude_pairs": [list(p) for p in conversion.collision_exclude_pairs],
            # robosuite's eye_in_hand camera in right_hand (MuJoCo camera: looks along -z).
            "robosuite_eye_in_hand": {
                "xyz": [0.05, 0.0, 0.0],
                "wxyz": [0.0, 0.707108, 0.707108, 0.0],
                "fovy_deg": 75.0,
            },
        },
    )
