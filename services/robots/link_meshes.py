"""The visual meshes of a robot's links, read from its URDF (for renderers and the
mesh -> Gaussians converter)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from services.core.errors import InvalidInput
from services.core.robot import RobotConfig


class LinkMesh(NamedTuple):
    link: str
    path: Path  # absolute
    scale: tuple[float, float, float]
    link_T_visual: np.ndarray  # 4x4, meters: mesh vertices (times scale) -> link frame


def robot_link_meshes(config: RobotConfig) -> list[LinkMesh]:
    """Every <visual> mesh of every link, in URDF order (primitive visuals are skipped).

    Place a mesh in the world with `world_T_link @ link_T_visual @ (scale * vertex)`.
    Raises InvalidInput (path robot.urdf) when a mesh file cannot be found.
    """
    root = ET.parse(config.urdf).getroot()
    meshes = []
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            origin = visual.find("origin")
            o = origin.attrib if origin is not None else {}
            t = np.eye(4)
            t[:3, 3] = [float(v) for v in o.get("xyz", "0 0 0").split()]
            rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
            t[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
            scale = tuple(float(v) for v in mesh.get("scale", "1 1 1").split())
            path = resolve_mesh_path(config.urdf, mesh.get("filename", ""))
            meshes.append(LinkMesh(link.get("name"), path, scale, t))
    return meshes


def resolve_mesh_path(urdf: Path, filename: str) -> Path:
    """A URDF mesh filename as an absolute path: absolute, file://, relative to the URDF's
    folder, or package://rest relative to the URDF's folder as pybullet reads it (then, for
    ROS-style package://PKG/rest, rest without PKG)."""
    name = filename.removeprefix("file://")
    candidates = [Path(name)] if Path(name).is_absolute() else []
    if name.startswith("package://"):
        rest = name.removeprefix("package://")
        candidates += [urdf.parent / rest, urdf.parent / rest.partition("/")[2]]
    elif not candidates:
        candidates.append(urdf.parent / name)
    for path in candidates:
        if path.is_file():
            return path.resolve()
    raise InvalidInput(
        f"robot.urdf: mesh {filename!r} not found (looked at {', '.join(map(str, candidates))})",
        errors=[{"path": "robot.urdf", "message": f"mesh {filename!r} not found"}],
    )
