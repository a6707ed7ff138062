"""The MJCF -> URDF converter on a small model that uses what MuJoCo's semantics make subtle:
nested default classes, childclass, degrees, every orientation form, joint anchors and refs,
several joints in one body, fromto geoms, full inertias. MuJoCo's own FK is the reference."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")
p = pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from services.core.robot import RobotConfig  # noqa: E402
from services.robots.kinematics import RobotKinematics  # noqa: E402
from services.robots.mjcf_to_urdf import convert_mjcf_to_urdf  # noqa: E402

INERTIAL = '<inertial pos="0.01 0 0.02" mass="0.3" diaginertia="3e-3 2e-3 1e-3" quat="1 0.2 0 0"/>'
TOY = f"""<mujoco model="toy">
  <compiler meshdir="assets"/>
  <default>
    <joint damping="0.5"/>
    <geom contype="0" conaffinity="0" group="1"/>
    <default class="arm">
      <joint axis="0 1 0" range="-90 90"/>
      <geom type="box" size="0.02 0.03 0.04"/>
      <default class="wrist">
        <joint axis="1 0 0"/>
      </default>
    </default>
    <default class="pad">
      <geom type="box" size="0.01 0.01 0.01" contype="1" conaffinity="1" group="0"/>
    </default>
  </default>
  <asset><mesh name="tet" file="tet.obj" scale="2 2 2"/></asset>
  <worldbody>
    <body name="base">
      {INERTIAL}
      <geom type="mesh" mesh="tet"/>
      <body name="a" pos="0 0 0.1" euler="10 20 30" childclass="arm">
        {INERTIAL}
        <joint name="ja"/>
        <geom/>
        <body name="b" pos="0.2 0 0" axisangle="1 1 0 45">
          <inertial pos="0 0.01 0" mass="0.2" fullinertia="3e-3 2.5e-3 2e-3 4e-4 -2e-4 1e-4"/>
          <joint name="jb" class="wrist" pos="0.05 0.01 0" ref="15"/>
          <body name="c" pos="0 0.1 0" xyaxes="0 1 0 -1 0 0">
            {INERTIAL}
            <joint name="jc1" axis="0 0 1"/>
            <joint name="jc2" type="slide" axis="1 0 0" range="-0.1 0.1" pos="0.02 0 0"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.01"/>
            <body name="d" pos="0 0 0.15" zaxis="0 1 1">
              {INERTIAL}
              <joint name="jd" class="main" axis="0 0 1"/>
              <geom class="pad"/>
              <body name="tip" pos="0 0 0.05" quat="0 0 0 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="ja" ctrlrange="-7 7" gear="2"/></actuator>
</mujoco>
"""
JOINTS = ("ja", "jb", "jc1", "jc2", "jd")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    folder = tmp_path_factory.mktemp("toy")
    (folder / "assets").mkdir()
    (folder / "assets" / "tet.obj").write_text(
        "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    mjcf = folder / "toy.xml"
    mjcf.write_text(TOY)
    conversion = convert_mjcf_to_urdf(mjcf, folder / "out")
    return mujoco.MjModel.from_xml_path(str(mjcf)), conversion


def _reference(model, q):
    data = mujoco.MjData(model)
    for name, value in zip(JOINTS, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    out = {}
    for b in range(1, model.nbody):
        t = np.eye(4)
        t[:3, :3] = data.xmat[b].reshape(3, 3)
        t[:3, 3] = data.xpos[b]
        out[model.body(b).name] = t
    return out


def _configs(n):
    rng = np.random.default_rng(5)
    lo = np.array([-np.pi / 2, -np.pi, -np.pi, -0.1, -np.pi])
    return rng.uniform(lo, -lo, size=(n, len(JOINTS)))


def test_pybullet_fk_of_converted_toy_matches_mujoco(toy):
    model, conversion = toy
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(
            str(conversion.urdf),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,  # else pybullet derives it from collisions
            physicsClientId=client,
        )
        infos = [
            p.getJointInfo(body, i, physicsClientId=client)
            for i in range(p.getNumJoints(body, physicsClientId=client))
        ]
        joints = {i[1].decode(): i for i in infos}
        links = {i[12].decode(): i[0] for i in infos}
        assert joints["ja"][8:11] == pytest.approx((-np.pi / 2, np.pi / 2, 14.0))
        assert joints["jd"][8] > joints["jd"][9]  # continuous: no limits
        assert joints["jc2"][2] == p.JOINT_PRISMATIC and joints["ja"][6] == 0.5  # damping
        for q in _configs(20):
            for name, value in zip(JOINTS, q, strict=True):
                p.resetJointState(body, joints[name][0], value, physicsClientId=client)
            for name, expected in _reference(model, q).items():
                if name == "base":
                    continue
                state = p.getLinkState(
                    body, links[name], computeForwardKinematics=True, physicsClientId=client
                )
                np.testing.assert_allclose(state[4], expected[:3, 3], atol=1e-6)
                rot = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
                np.testing.assert_allclose(rot, expected[:3, :3], atol=1e-6)
        for name in ("b", "d"):
            b = model.body(name).id
            dyn = p.getDynamicsInfo(body, links[name], physicsClientId=client)
            assert dyn[0] == pytest.approx(model.body_mass[b])
            np.testing.assert_allclose(dyn[3], model.body_ipos[b], atol=1e-9)
            np.testing.assert_allclose(sorted(dyn[2]), sorted(model.body_inertia[b]), rtol=1e-6)
    finally:
        p.disconnect(physicsClientId=client)


def test_batched_fk_of_converted_toy_matches_mujoco(toy):
    model, conversion = toy
    config = RobotConfig(
        name="toy", urdf=conversion.urdf, base_link="base", arm_joints=JOINTS,
        gripper_joints=(), gripper_open=(), gripper_closed=(), ee_link="tip",
        home=(0.0,) * 5, joint_velocity_limits=(1.0,) * 5,
    )  # fmt: skip
    qs = _configs(30)
    poses = RobotKinematics(config).link_poses(torch.from_numpy(qs))
    for k, q in enumerate(qs):
        for name, expected in _reference(model, q).items():
            np.testing.assert_allclose(poses[name][k].numpy(), expected, atol=1e-12)


def test_geoms_become_visuals_and_collisions_by_class(toy):
    _, conversion = toy
    root = ET.parse(conversion.urdf).getroot()
    link = {el.get("name"): el for el in root.findall("link")}
    mesh = link["base"].find("visual/geometry/mesh")
    assert mesh.get("scale") == "2.0 2.0 2.0"
    assert (conversion.urdf.parent / mesh.get("filename")).is_file()
    assert link["base"].find("collision") is None  # contype/conaffinity 0 from the main class
    assert link["a"].find("visual/geometry/box").get("size") == "0.04 0.06 0.08"
    capsule = link["c"].find("visual/geometry/capsule")
    assert float(capsule.get("length")) == pytest.approx(0.1)
    assert link["c"].find("visual/origin").get("xyz") == "0.0 0.0 0.05"
    assert link["d"].find("visual") is None and link["d"].find("collision/geometry/box") is not None


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace(INERTIAL, "", 2), "moving body 'a' has no <inertial>"),
        (lambda s: s.replace("</worldbody>", '<body name="z"/></worldbody>'), "exactly one"),
        (lambda s: s.replace('name="jd" class="main"', 'name="jd" type="ball"'), "'ball'"),
    ],
)
def test_unsupported_input_is_refused(tmp_path, edit, message):
    mjcf = tmp_path / "toy.xml"
    mjcf.write_text(edit(TOY))
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "tet.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=message):
        convert_mjcf_to_urdf(mjcf, tmp_path / "out")


def test_attach_needs_an_existing_body(tmp_path, toy):
    _, conversion = toy
    mjcf = conversion.urdf.parent.parent / "toy.xml"
    with pytest.raises(ValueError, match="no body named nowhere"):
        convert_mjcf_to_urdf(mjcf, tmp_path / "out", attach=[(mjcf, "nowhere")])
