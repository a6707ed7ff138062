"""The built-in xArm7: its converted URDF reproduces robosuite's MJCF (arm + gripper mounted on
right_hand) in MuJoCo and in pybullet; the gripper linkage, TCP and cache behave."""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")
p = pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")
pytest.importorskip("trimesh")
if importlib.util.find_spec("robosuite") is None:  # never imported: only its files are used
    pytest.skip("pip install --no-deps robosuite==1.5.2", allow_module_level=True)

from services.robots.builtin import xarm7 as xarm7_module  # noqa: E402
from services.robots.kinematics import RobotKinematics  # noqa: E402

N_CONFIGS = 50


@pytest.fixture(scope="module")
def xarm7(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DREAM_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield xarm7_module.xarm7()


@pytest.fixture(scope="module")
def source_model():
    """robosuite's arm MJCF with the gripper merged under right_hand, the way robosuite's
    ManipulatorModel.add_gripper does (sites dropped: their names clash without robosuite's
    prefixes; the default element's stray `group` attribute dropped: MuJoCo rejects it)."""
    arm_path, gripper_path = xarm7_module.source_mjcf()
    arm = ET.parse(arm_path).getroot()
    gripper = ET.parse(gripper_path).getroot()
    for mesh in arm.iter("mesh"):
        mesh.set("file", str(arm_path.parent / mesh.get("file")))
    defaults = arm.find("default")
    if defaults is None:
        defaults = ET.SubElement(arm, "default")
    for cls in gripper.find("default"):
        cls.attrib.pop("group", None)
        defaults.append(cls)
    assets = arm.find("asset")
    names = {a.get("name") for a in assets}
    for asset in gripper.find("asset"):
        if asset.get("name") in names:
            continue
        if asset.tag == "mesh":
            asset.set("file", str(gripper_path.parent / asset.get("file")))
        assets.append(asset)
    hand = arm.find(f".//body[@name='{xarm7_module.GRIPPER_MOUNT_BODY}']")
    hand.extend(gripper.find("worldbody").findall("body"))
    for element in hand.iter("body"):
        for tag in ("site", "camera"):
            for child in element.findall(tag):
                element.remove(child)
    return mujoco.MjModel.from_xml_string(ET.tostring(arm, encoding="unicode"))


@pytest.fixture(scope="module")
def bullet(xarm7):
    client = p.connect(p.DIRECT)
    body = p.loadURDF(str(xarm7.urdf), useFixedBase=True, physicsClientId=client)
    infos = [
        p.getJointInfo(body, i, physicsClientId=client)
        for i in range(p.getNumJoints(body, physicsClientId=client))
    ]
    joints = {info[1].decode(): info[0] for info in infos}
    links = {info[12].decode(): info[0] for info in infos}
    yield client, body, joints, links
    p.disconnect(physicsClientId=client)


def _random_configs(model, rng, n):
    """n x njnt joint values within limits; the (unlimited) gripper joints in 0 .. 0.85."""
    lo = np.where(model.jnt_limited, model.jnt_range[:, 0], 0.0)
    hi = np.where(model.jnt_limited, model.jnt_range[:, 1], xarm7_module.GRIPPER_CLOSED)
    return rng.uniform(lo, hi, size=(n, model.njnt))


def _mujoco_poses(model, qs):
    """body name -> (n, 4, 4) world poses for each row of qs (joint order of the model)."""
    data = mujoco.MjData(model)
    out = {model.body(b).name: np.zeros((len(qs), 4, 4)) for b in range(1, model.nbody)}
    for k, q in enumerate(qs):
        data.qpos[model.jnt_qposadr] = q
        mujoco.mj_kinematics(model, data)
        for b in range(1, model.nbody):
            t = out[model.body(b).name][k]
            t[:3, :3] = data.xmat[b].reshape(3, 3)
            t[:3, 3] = data.xpos[b]
            t[3, 3] = 1.0
    return out


def _errors(a, b):
    return np.abs(a[..., :3, 3] - b[..., :3, 3]).max(), np.abs(
        a[..., :3, :3] - b[..., :3, :3]
    ).max()


def test_every_source_body_becomes_a_link(xarm7, source_model, bullet):
    _, _, _, links = bullet
    bodies = {source_model.body(b).name for b in range(1, source_model.nbody)}
    assert bodies - {"base"} <= set(links)
    for name in ("link7", "right_hand", "xarm_gripper_base_link", "left_finger", "right_finger"):
        assert name in bodies


def test_urdf_fk_equals_source_mjcf_fk(xarm7, source_model):
    """pytorch-kinematics on the URDF vs MuJoCo on the source, every body incl. the flange."""
    qs = _random_configs(source_model, np.random.default_rng(7), N_CONFIGS)
    ref = _mujoco_poses(source_model, qs)
    names = [source_model.joint(j).name for j in range(source_model.njnt)]
    arm = [names.index(j) for j in xarm7.arm_joints]
    grip = [names.index(j) for j in xarm7.gripper_joints]
    kin = RobotKinematics(xarm7)
    poses = kin.link_poses(torch.from_numpy(qs[:, arm]), gripper=torch.from_numpy(qs[:, grip]))
    for body, expected in ref.items():
        pos_err, rot_err = _errors(poses[body].numpy(), expected)
        assert pos_err < 1e-9 and rot_err < 1e-9, (body, pos_err, rot_err)


def test_pybullet_fk_equals_source_mjcf_fk(xarm7, source_model, bullet):
    client, body, joints, links = bullet
    qs = _random_configs(source_model, np.random.default_rng(8), N_CONFIGS)
    ref = _mujoco_poses(source_model, qs)
    names = [source_model.joint(j).name for j in range(source_model.njnt)]
    worst = (0.0, 0.0)
    for k, q in enumerate(qs):
        for name, value in zip(names, q, strict=True):
            p.resetJointState(body, joints[name], value, physicsClientId=client)
        for name, expected in ref.items():
            if name == "base":
                continue
            state = p.getLinkState(
                body, links[name], computeForwardKinematics=True, physicsClientId=client
            )
            got = np.eye(4)
            got[:3, :3] = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
            got[:3, 3] = state[4]
            worst = np.maximum(worst, _errors(got, expected[k]))
    assert worst[0] < 1e-6 and worst[1] < 1e-6, worst


def _link_pose(client, body, link):
    state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    t = np.eye(4)
    t[:3, :3] = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
    t[:3, 3] = state[4]
    return t


def test_gripper_linkage_closes_when_all_six_joints_move_together(xarm7, bullet):
    """With every gripper joint at the same value the MJCF's `connect` equalities (finger to
    inner knuckle) hold exactly, and the fingers close from about 89 mm to almost touching."""
    client, body, joints, links = bullet
    _, gripper_path = xarm7_module.source_mjcf()
    connects = ET.parse(gripper_path).getroot().findall("equality/connect")
    assert len(connects) == 2

    def set_gripper(value):
        for j in xarm7.gripper_joints:
            p.resetJointState(body, joints[j], value, physicsClientId=client)

    set_gripper(0.0)
    anchors = []
    for c in connects:
        finger, knuckle = c.get("body1"), c.get("body2")
        a = np.append(np.array(c.get("anchor").split(), float), 1.0)
        world = _link_pose(client, body, links[finger]) @ a
        anchors.append(
            (finger, knuckle, a, np.linalg.inv(_link_pose(client, body, links[knuckle])) @ world)
        )
    gaps = []
    for value in np.linspace(0.0, xarm7_module.GRIPPER_CLOSED, 6):
        set_gripper(value)
        for finger, knuckle, a_finger, a_knuckle in anchors:
            on_finger = _link_pose(client, body, links[finger]) @ a_finger
            on_knuckle = _link_pose(client, body, links[knuckle]) @ a_knuckle
            assert np.linalg.norm(on_finger - on_knuckle) < 1e-6, (value, finger)
        left = _link_pose(client, body, links["left_finger"])[:3, 3]
        right = _link_pose(client, body, links["right_finger"])[:3, 3]
        gaps.append(np.linalg.norm(left - right))
    assert all(np.diff(gaps) < 0)


def test_finger_gap_open_and_closed(xarm7):
    """Inner faces of the finger meshes: about 89 mm apart open, under 5 mm closed."""
    import trimesh

    from services.robots.link_meshes import robot_link_meshes

    kin = RobotKinematics(xarm7)
    meshes = {m.link: m for m in robot_link_meshes(xarm7) if m.link.endswith("_finger")}
    q = torch.tensor([xarm7.home], dtype=torch.float64)
    for targets, lo, hi in ((xarm7.gripper_open, 0.080, 0.095), (xarm7.gripper_closed, 0.0, 0.005)):
        poses = kin.link_poses(q, gripper=torch.tensor([targets], dtype=torch.float64))
        ee_inv = np.linalg.inv(poses[xarm7.ee_link][0].numpy())
        ys = {}
        for link, m in meshes.items():
            t = ee_inv @ poses[link][0].numpy() @ m.link_T_visual
            v = trimesh.load(m.path, force="mesh").vertices @ t[:3, :3].T + t[:3, 3]
            ys[link] = v[:, 1]
        gap = ys["left_finger"].min() - ys["right_finger"].max()
        assert lo < gap < hi, (targets, gap)


def test_tcp_is_the_measured_fingertip_centre(xarm7):
    measured = xarm7_module.measure_fingertip_tcp(xarm7)
    np.testing.assert_allclose(measured, xarm7.tcp_xyz, atol=1e-4)


def test_home_points_the_gripper_down(xarm7):
    kin = RobotKinematics(xarm7)
    tcp = kin.tcp_pose(torch.tensor([xarm7.home], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(tcp[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    assert 0.2 < tcp[2, 3] < 0.4 and 0.4 < tcp[0, 3] < 0.55


def test_conversion_is_cached_and_regenerated_only_when_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path))
    first = xarm7_module.xarm7_conversion()
    assert first.urdf.parent.parent == tmp_path / "robots"
    assert first.urdf.parent.name.startswith("xarm7-")
    stamp = first.urdf.stat().st_mtime_ns
    again = xarm7_module.xarm7_conversion()
    assert again == first and again.urdf.stat().st_mtime_ns == stamp
    assert [d.name for d in (tmp_path / "robots").iterdir()] == [first.urdf.parent.name]
    (first.urdf.parent / "conversion.json").unlink()
    first.urdf.unlink()
    for f in sorted(first.urdf.parent.rglob("*"), reverse=True):
        f.rmdir() if f.is_dir() else f.unlink()
    first.urdf.parent.rmdir()
    regenerated = xarm7_module.xarm7_conversion()
    assert regenerated.urdf.is_file()
    assert ("left_inner_knuckle", "left_finger") in regenerated.collision_exclude_pairs


def test_config_facts(xarm7):
    assert xarm7.arm_joints == tuple(f"joint{i}" for i in range(1, 8))
    assert len(xarm7.gripper_joints) == 6
    assert xarm7.gripper_open == (0.0,) * 6 and xarm7.gripper_closed == (0.85,) * 6
    assert xarm7.joint_velocity_limits == pytest.approx((np.pi,) * 7)
    assert xarm7.ee_link == "right_hand" and xarm7.wrist_camera_link == "right_hand"


def test_collision_hulls_are_small_and_within_a_millimetre_of_the_mesh(xarm7):
    import trimesh
    from scipy.spatial import ConvexHull

    from services.robots.mjcf_to_urdf import HULL_MAX_VERTICES, HULL_TOLERANCE_M

    root = ET.parse(xarm7.urdf).getroot()
    collisions = root.findall(".//collision/geometry/mesh")
    visuals = {m.get("filename") for m in root.findall(".//visual/geometry/mesh")}
    assert collisions and all(m.get("filename").endswith(".hull.stl") for m in collisions)
    for mesh in collisions:
        hull = trimesh.load(xarm7.urdf.parent / mesh.get("filename"), force="mesh")
        assert len(hull.vertices) <= HULL_MAX_VERTICES
        full = mesh.get("filename").replace(".hull.stl", ".stl")
        assert full in visuals or (xarm7.urdf.parent / full).exists()
        points = trimesh.load(xarm7.urdf.parent / full, force="mesh").vertices
        planes = ConvexHull(hull.vertices).equations
        outside = (points @ planes[:, :3].T + planes[:, 3]).max(axis=1)
        if len(hull.vertices) < HULL_MAX_VERTICES:
            assert outside.max() <= HULL_TOLERANCE_M + 1e-9
        assert outside.max() <= 3 * HULL_TOLERANCE_M
