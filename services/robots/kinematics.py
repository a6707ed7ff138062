"""Batched forward kinematics and TCP Jacobians of a RobotConfig (pytorch-kinematics), in the
robot base frame, meters."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from services.core.robot import RobotConfig


def _pk():
    try:
        import pytorch_kinematics
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(
            "batched kinematics need pytorch-kinematics: pip install 'pytorch-kinematics>=0.10'"
        ) from e
    return pytorch_kinematics


class RobotKinematics:
    """FK of every link, the TCP pose and its Jacobian for batches of arm configurations.

    Gripper joints are held at `config.gripper_open` unless a gripper batch is given; any
    other joint of the URDF stays at 0. All outputs are in the `config.base_link` frame.
    """

    def __init__(
        self, config: RobotConfig, device: str | torch.device = "cpu", dtype=torch.float64
    ) -> None:
        pk = _pk()
        self.config = config
        self.device = torch.device(device)
        self.dtype = dtype
        chain = _build_chain(pk, config.urdf.read_text(), dtype, self.device)
        names = chain.get_joint_parameter_names()
        missing = [j for j in (*config.arm_joints, *config.gripper_joints) if j not in names]
        if missing:
            raise ValueError(f"robot {config.name}: joints {missing} not movable in the URDF")
        self._arm_cols = torch.tensor([names.index(j) for j in config.arm_joints])
        self._gripper_cols = torch.tensor(
            [names.index(j) for j in config.gripper_joints], dtype=torch.long
        )
        self._n_joints = len(names)
        self._rest = torch.zeros(len(names), dtype=dtype, device=self.device)
        self._rest[self._gripper_cols] = torch.tensor(
            config.gripper_open, dtype=dtype, device=self.device
        )

        serial = pk.SerialChain(
            chain, config.ee_link, config.base_link, dtype=dtype, device=self.device
        )
        serial_names = serial.get_joint_parameter_names()
        if sorted(serial_names) != sorted(config.arm_joints):
            raise ValueError(
                f"robot {config.name}: joints from {config.base_link} to {config.ee_link} are "
                f"{serial_names}, arm_joints are {list(config.arm_joints)}"
            )
        self._serial_cols = torch.tensor([config.arm_joints.index(j) for j in serial_names])
        self._chain = chain
        self._serial = serial
        self.link_names: tuple[str, ...] = tuple(self._chain.get_frame_names(exclude_fixed=False))
        self._frame_index = [self._chain.frame_to_idx[n] for n in self.link_names]
        self._base_index = self._chain.frame_to_idx[config.base_link]
        self._base_is_root = self.link_names[0] == config.base_link
        self._ee_index = self._serial.frame_to_idx[config.ee_link]
        self._ee_T_tcp = _pose(config.tcp_xyz, config.tcp_wxyz, dtype, self.device)

    def link_poses(
        self, q: torch.Tensor, gripper: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Link name -> Tensor[B, 4, 4] link frame in the base frame.

        q: Tensor[B, n_arm] radians/meters in `config.arm_joints` order.
        gripper: optional Tensor[B, n_gripper] in `config.gripper_joints` order (else open).
        """
        q = self._check(q, len(self.config.arm_joints), "q")
        th = self._rest.expand(q.shape[0], self._n_joints).clone()
        th[:, self._arm_cols] = q
        if gripper is not None:
            gripper = self._check(gripper, len(self.config.gripper_joints), "gripper")
            if gripper.shape[0] != q.shape[0]:
                raise ValueError(f"gripper batch {gripper.shape[0]} != q batch {q.shape[0]}")
            th[:, self._gripper_cols] = gripper
        frames = self._chain.forward_kinematics_tensor(th)  # (n_frames, B, 4, 4)
        if not self._base_is_root:
            frames = torch.linalg.inv(frames[self._base_index]) @ frames
        return {name: frames[i] for name, i in zip(self.link_names, self._frame_index, strict=True)}

    def ee_pose(self, q: torch.Tensor) -> torch.Tensor:
        """Tensor[B, 4, 4]: the ee_link (flange) frame in the base frame."""
        q = self._check(q, len(self.config.arm_joints), "q")
        th = q[:, self._serial_cols]
        frames = self._serial.forward_kinematics_tensor(th)
        return frames[self._ee_index]

    def tcp_pose(self, q: torch.Tensor) -> torch.Tensor:
        """Tensor[B, 4, 4]: the tool centre point frame (ee_link * tcp offset), base frame."""
        return self.ee_pose(q) @ self._ee_T_tcp

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Tensor[B, 6, n_arm] geometric Jacobian of the TCP in the base frame: rows are the
        linear (m/rad) then angular (rad/rad) velocity; columns follow `config.arm_joints`."""
        q = self._check(q, len(self.config.arm_joints), "q")
        tcp = self._ee_T_tcp[:3, 3].expand(q.shape[0], 3)
        j_serial = self._serial.jacobian(q[:, self._serial_cols], locations=tcp)
        j = torch.empty_like(j_serial)
        j[:, :, self._serial_cols] = j_serial
        return j

    def _check(self, x: torch.Tensor, n: int, what: str) -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim != 2 or x.shape[1] != n:
            raise ValueError(f"{what} must have shape [B, {n}], got {list(x.shape)}")
        return x.to(device=self.device, dtype=self.dtype)


def _build_chain(pk, urdf: str, dtype, device):
    """pk.build_chain_from_urdf, with joint origins and axes rebuilt at `dtype`: pk parses
    them in float32 (about 1e-7 rad of error per joint, even after .to(float64))."""
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    quiet, core.on_error = core.on_error, lambda message: None  # unknown-tag chatter
    try:
        chain = pk.build_chain_from_urdf(urdf)
    finally:
        core.on_error = quiet
    exact = {}
    for joint in ET.fromstring(urdf).findall("joint"):
        origin = joint.find("origin")
        o = origin.attrib if origin is not None else {}
        t = np.eye(4)
        t[:3, :3] = Rotation.from_euler("xyz", _floats(o.get("rpy", "0 0 0"))).as_matrix()
        t[:3, 3] = _floats(o.get("xyz", "0 0 0"))
        axis_el = joint.find("axis")
        axis = np.array(_floats(axis_el.get("xyz") if axis_el is not None else "1 0 0"))
        norm = np.linalg.norm(axis)  # fixed joints may carry a zero axis
        exact[joint.get("name")] = (t, axis / norm if norm > 0 else None)

    def patch(frame) -> None:
        if frame.joint.name in exact:
            t, axis = exact[frame.joint.name]
            matrix = torch.tensor(t, dtype=dtype, device=device).unsqueeze(0)
            frame.joint.offset = pk.transforms.Transform3d(
                matrix=matrix, dtype=dtype, device=device
            )
            if axis is not None:
                frame.joint.axis = torch.tensor(axis, dtype=dtype, device=device)
        for child in frame.children:
            patch(child)

    root = chain._root.to(dtype=dtype, device=device)
    patch(root)
    return pk.Chain(root, dtype=dtype, device=device)


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split()]


def _pose(xyz, wxyz, dtype, device) -> torch.Tensor:
    """4x4 pose from meters and a wxyz quaternion."""
    t = torch.eye(4, dtype=dtype, device=device)
    q = torch.tensor(wxyz, dtype=dtype, device=device)
    t[:3, :3] = _pk().transforms.quaternion_to_matrix(q / q.norm())
    t[:3, 3] = torch.tensor(xyz, dtype=dtype, device=device)
    return t
