"""The robot registry: built-ins by name, user robots registered from a URDF (validated with
pybullet, errors naming the field), and the per-link visual mesh listing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from services.core.errors import InvalidInput
from services.robots import (
    get_robot,
    list_robots,
    register_robot_from_urdf,
    registry,
    robot_link_meshes,
)
from services.robots.builtin import panda as panda_module


@pytest.fixture(autouse=True)
def _restore_registry(monkeypatch):
    """Robots registered by a test do not outlive it."""
    monkeypatch.setattr(registry, "_ROBOTS", dict(registry._ROBOTS))


def make_arm_urdf(folder: Path, *, mesh: str = "meshes/box.obj") -> Path:
    """A 2-joint arm with one mesh visual (offset and rotated) and a prismatic finger."""
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    (folder / "meshes" / "box.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    inertial = (
        '<inertial><mass value="1"/>'
        '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    urdf = folder / "arm.urdf"
    urdf.write_text(
        f"""<robot name="toy">
  <link name="root">{inertial}</link>
  <link name="upper">{inertial}
    <visual><origin xyz="0 0 0.1" rpy="0 0 1.5707963267948966"/>
      <geometry><mesh filename="{mesh}" scale="2 2 2"/></geometry></visual>
  </link>
  <link name="hand">{inertial}</link>
  <link name="finger">{inertial}</link>
  <joint name="j1" type="revolute"><parent link="root"/><child link="upper"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="upper"/><child link="hand"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="1"/></joint>
  <joint name="grip" type="prismatic"><parent link="hand"/><child link="finger"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="10" velocity="1"/></joint>
</robot>
"""
    )
    return urdf


def toy_kwargs(**overrides):
    kwargs = {
        "arm_joints": ("j1", "j2"),
        "gripper_joints": ("grip",),
        "gripper_open": (0.04,),
        "gripper_closed": (0.0,),
        "ee_link": "hand",
        "home": (0.0, 0.5),
        "joint_velocity_limits": (1.0, 1.0),
        "tcp_xyz": (0.0, 0.0, 0.05),
    }
    return kwargs | overrides


def test_builtins_are_listed_and_unknown_names_are_refused():
    assert {"panda", "xarm7"} <= set(list_robots())
    with pytest.raises(InvalidInput, match=r"known: .*panda.*xarm7") as e:
        get_robot("ur5")
    assert e.value.errors[0]["path"] == "robot.name"


def test_register_from_urdf(tmp_path):
    urdf = make_arm_urdf(tmp_path)
    config = register_robot_from_urdf("toy", urdf, **toy_kwargs())
    assert get_robot("toy") is config
    assert config.base_link == "root" and config.urdf == urdf.resolve()
    again = register_robot_from_urdf("toy", urdf, **toy_kwargs(home=(0.1, 0.1)))
    assert get_robot("toy") is again


@pytest.mark.parametrize(
    ("overrides", "path", "message"),
    [
        ({"arm_joints": ("j1", "j9")}, "robot.arm_joints", "joint 'j9' not in URDF (has: j1, j2"),
        ({"arm_joints": ("j2", "j1")}, "robot.arm_joints", "not in kinematic order"),
        (
            {
                "arm_joints": ("j1", "j2", "grip"),
                "home": (0, 0, 0),
                "joint_velocity_limits": (1, 1, 1),
            },
            "robot.arm_joints",
            "not between",
        ),
        (
            {"arm_joints": ("j1",), "home": (0,), "joint_velocity_limits": (1,)},
            "robot.arm_joints",
            "joints ['j2'] between 'root' and 'hand' are missing",
        ),
        ({"gripper_joints": ("nope",)}, "robot.gripper_joints", "joint 'nope' not in URDF"),
        ({"ee_link": "palm"}, "robot.ee_link", "link 'palm' not in URDF (has: root, upper"),
        ({"wrist_camera_link": "cam"}, "robot.wrist_camera_link", "link 'cam' not in URDF"),
        ({"home": (0.0, 3.0)}, "robot.home", "joint 'j2': 3.0 outside its limits"),
        ({"home": (0.0,)}, "robot.home", "2 joints need 2 values, got 1"),
        ({"gripper_closed": (0.5,)}, "robot.gripper_closed", "outside its limits"),
        ({"joint_velocity_limits": (1.0, 0.0)}, "robot.joint_velocity_limits", "positive"),
    ],
)
def test_register_errors_name_the_field(tmp_path, overrides, path, message):
    urdf = make_arm_urdf(tmp_path)
    with pytest.raises(InvalidInput) as e:
        register_robot_from_urdf("bad", urdf, **toy_kwargs(**overrides))
    assert any(err["path"] == path and message in err["message"] for err in e.value.errors), (
        e.value.errors
    )
    assert path in str(e.value)
    with pytest.raises(InvalidInput):
        get_robot("bad")


def test_register_refuses_missing_or_broken_urdf_and_builtin_names(tmp_path):
    with pytest.raises(InvalidInput, match=r"robot\.urdf: no file at"):
        register_robot_from_urdf("gone", tmp_path / "missing.urdf", **toy_kwargs())
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(InvalidInput, match=r"robot\.urdf: pybullet could not load"):
        register_robot_from_urdf("broken", broken, **toy_kwargs())
    with pytest.raises(InvalidInput, match=r"robot\.name: 'panda' is a built-in robot"):
        register_robot_from_urdf("panda", make_arm_urdf(tmp_path), **toy_kwargs())


def test_link_meshes_of_a_user_robot(tmp_path):
    config = register_robot_from_urdf("toy_meshes", make_arm_urdf(tmp_path), **toy_kwargs())
    (mesh,) = robot_link_meshes(config)
    assert mesh.link == "upper"
    assert mesh.path == (tmp_path / "meshes" / "box.obj").resolve()
    assert mesh.scale == (2.0, 2.0, 2.0)
    expected = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1]])
    np.testing.assert_allclose(mesh.link_T_visual, expected, atol=1e-12)


def test_link_meshes_resolve_package_paths_and_report_missing_files(tmp_path):
    panda = panda_module.panda()
    meshes = robot_link_meshes(panda)
    assert {m.link for m in meshes} >= {"panda_link0", "panda_hand", "panda_leftfinger"}
    assert all(m.path.is_absolute() and m.path.is_file() for m in meshes)
    config = register_robot_from_urdf(
        "toy_missing", make_arm_urdf(tmp_path, mesh="package://meshes/box.obj"), **toy_kwargs()
    )
    assert robot_link_meshes(config)[0].path.is_file()
    (tmp_path / "meshes" / "box.obj").unlink()
    with pytest.raises(InvalidInput, match=r"robot\.urdf: mesh 'package://meshes/box\.obj'"):
        robot_link_meshes(config)
