"""Batched FK (pytorch-kinematics) against pybullet for both built-in robots: every link, the
TCP, and the TCP Jacobian against finite differences."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

p = pytest.importorskip("pybullet")
pytest.importorskip("pytorch_kinematics")

from services.robots.builtin import panda as panda_module  # noqa: E402
from services.robots.builtin import xarm7 as xarm7_module  # noqa: E402
from services.robots.kinematics import RobotKinematics  # noqa: E402

N_CONFIGS = 100


@pytest.fixture(scope="module", params=["xarm7", "panda"])
def robot(request, tmp_path_factory):
    if request.param == "xarm7" and importlib.util.find_spec("robosuite") is None:
        pytest.skip("pip install --no-deps robosuite==1.5.2")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DREAM_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        config = xarm7_module.xarm7() if request.param == "xarm7" else panda_module.panda()
    client = p.connect(p.DIRECT)
    body = p.loadURDF(str(config.urdf), useFixedBase=True, physicsClientId=client)
    infos = [
        p.getJointInfo(body, i, physicsClientId=client)
        for i in range(p.getNumJoints(body, physicsClientId=client))
    ]
    yield config, client, body, infos
    p.disconnect(physicsClientId=client)


def _arm_configs(config, infos, rng, n):
    limits = {info[1].decode(): (info[8], info[9]) for info in infos}
    lo, hi = np.array([limits[j] for j in config.arm_joints]).T
    return rng.uniform(lo, hi, size=(n, len(config.arm_joints)))


def _bullet_links(config, client, body, infos, q):
    """link name -> 4x4 pose after setting the arm to q and the gripper to open."""
    index = {info[1].decode(): info[0] for info in infos}
    for name, value in zip(config.arm_joints, q, strict=True):
        p.resetJointState(body, index[name], value, physicsClientId=client)
    for name, value in zip(config.gripper_joints, config.gripper_open, strict=True):
        p.resetJointState(body, index[name], value, physicsClientId=client)
    out = {}
    for info in infos:
        state = p.getLinkState(body, info[0], computeForwardKinematics=True, physicsClientId=client)
        t = np.eye(4)
        t[:3, :3] = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
        t[:3, 3] = state[4]
        out[info[12].decode()] = t
    return out


def test_link_poses_match_pybullet(robot):
    config, client, body, infos = robot
    qs = _arm_configs(config, infos, np.random.default_rng(11), N_CONFIGS)
    kin = RobotKinematics(config)
    poses = kin.link_poses(torch.from_numpy(qs))
    assert set(poses) == {config.base_link, *(info[12].decode() for info in infos)}
    pos_err = rot_err = 0.0
    for k, q in enumerate(qs):
        for link, expected in _bullet_links(config, client, body, infos, q).items():
            got = poses[link][k].numpy()
            pos_err = max(pos_err, np.abs(got[:3, 3] - expected[:3, 3]).max())
            rot_err = max(rot_err, np.abs(got[:3, :3] - expected[:3, :3]).max())
    assert pos_err < 1e-6 and rot_err < 1e-6, (pos_err, rot_err)


def test_tcp_matches_pybullet_ee_link_with_tcp_offset(robot):
    config, client, body, infos = robot
    qs = _arm_configs(config, infos, np.random.default_rng(12), N_CONFIGS)
    tcp = RobotKinematics(config).tcp_pose(torch.from_numpy(qs)).numpy()
    ee_T_tcp = np.eye(4)
    w, x, y, z = config.tcp_wxyz
    ee_T_tcp[:3, :3] = np.reshape(p.getMatrixFromQuaternion((x, y, z, w)), (3, 3))
    ee_T_tcp[:3, 3] = config.tcp_xyz
    for k, q in enumerate(qs):
        expected = _bullet_links(config, client, body, infos, q)[config.ee_link] @ ee_T_tcp
        np.testing.assert_allclose(tcp[k], expected, atol=1e-6)


def test_jacobian_matches_finite_differences(robot):
    config, _, _, infos = robot
    kin = RobotKinematics(config)
    q = torch.from_numpy(_arm_configs(config, infos, np.random.default_rng(13), 5))
    jac = kin.jacobian(q)
    assert jac.shape == (5, 6, len(config.arm_joints))
    h = 1e-6
    for i in range(len(config.arm_joints)):
        dq = torch.zeros_like(q)
        dq[:, i] = h
        plus, minus = kin.tcp_pose(q + dq), kin.tcp_pose(q - dq)
        linear = (plus[:, :3, 3] - minus[:, :3, 3]) / (2 * h)
        skew = (plus[:, :3, :3] - minus[:, :3, :3]) / (2 * h) @ kin.tcp_pose(q)[:, :3, :3].mT
        angular = torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], dim=1)
        torch.testing.assert_close(jac[:, :3, i], linear, atol=1e-6, rtol=0)
        torch.testing.assert_close(jac[:, 3:, i], angular, atol=1e-6, rtol=0)


def test_gripper_values_move_only_gripper_links(robot):
    config, _, _, infos = robot
    kin = RobotKinematics(config)
    q = torch.from_numpy(_arm_configs(config, infos, np.random.default_rng(14), 3))
    opened = kin.link_poses(q)
    closed = kin.link_poses(q, gripper=torch.tensor([config.gripper_closed] * 3))
    moved = {link for link in opened if not torch.allclose(opened[link], closed[link])}
    assert moved and config.ee_link not in moved and config.base_link not in moved


def test_misuse_raises(robot):
    config, *_ = robot
    kin = RobotKinematics(config)
    n = len(config.arm_joints)
    with pytest.raises(ValueError, match=rf"\[B, {n}\]"):
        kin.tcp_pose(torch.zeros(n))
    with pytest.raises(ValueError, match=r"\[B, "):
        kin.link_poses(torch.zeros(2, n + 1))
    with pytest.raises(TypeError):
        kin.jacobian(np.zeros((1, n)))
