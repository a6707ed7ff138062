"""Convex decomposition of object meshes for collision: one hull for nearly convex shapes,
CoACD for small watertight meshes, pybullet's V-HACD for dense or open scans (CoACD takes
15-50 s on those on two cores, V-HACD about 1-2 s)."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.core.stdio import redirect_fd


@dataclass(frozen=True)
class DecompositionParams:
    """convex_ratio: a part whose volume is at least this fraction of its convex hull's is
    kept as that one hull. coacd_max_faces: larger meshes, and meshes that are not
    watertight, go to V-HACD. The rest are the
    two tools' own knobs (moderate: a bowl keeps its cavity, a mug its inside)."""

    convex_ratio: float = 0.97
    coacd_max_faces: int = 2500
    coacd_threshold: float = 0.1
    coacd_max_hulls: int = 16
    vhacd_resolution: int = 100_000
    vhacd_concavity: float = 0.001

    def __post_init__(self) -> None:
        if not 0.5 <= self.convex_ratio <= 1.0:
            raise ValueError("convex_ratio must be in [0.5, 1]")
        if not 0.01 <= self.coacd_threshold <= 1.0:
            raise ValueError("coacd_threshold must be in [0.01, 1]")
        if self.coacd_max_hulls < 1 or self.coacd_max_faces < 4:
            raise ValueError("coacd_max_hulls and coacd_max_faces must be positive")


def convex_pieces(mesh, params: DecompositionParams = DecompositionParams()) -> list[npt.NDArray]:
    """Vertex arrays (N_i, 3) of convex pieces whose union approximates `mesh` (a
    trimesh.Trimesh, in its own frame and units). Deterministic (CoACD seed 0)."""
    hull = mesh.convex_hull
    if mesh.is_volume and mesh.volume >= params.convex_ratio * hull.volume:
        return [np.asarray(hull.vertices, dtype=np.float64)]
    if mesh.is_watertight and len(mesh.faces) <= params.coacd_max_faces:
        return _coacd(mesh, params)
    return _vhacd(mesh, params)


def _coacd(mesh, params: DecompositionParams) -> list[npt.NDArray]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
        threshold=params.coacd_threshold,
        max_convex_hull=params.coacd_max_hulls,
        preprocess_mode="off",  # watertight input: the manifold pass only costs time
        seed=0,
    )
    return [np.asarray(vertices, dtype=np.float64) for vertices, _faces in parts]


def _vhacd(mesh, params: DecompositionParams) -> list[npt.NDArray]:
    import pybullet as p

    with tempfile.TemporaryDirectory(prefix="dream-vhacd-") as tmp:
        source, target = Path(tmp) / "in.obj", Path(tmp) / "out.obj"
        mesh.export(source, include_texture=False, include_normals=False)
        client = p.connect(p.DIRECT)
        try:
            with redirect_fd(1):  # V-HACD prints its progress with printf
                p.vhacd(
                    str(source),
                    str(target),
                    str(Path(tmp) / "vhacd.log"),
                    resolution=params.vhacd_resolution,
                    concavity=params.vhacd_concavity,
                    physicsClientId=client,
                )
        finally:
            p.disconnect(client)
        return obj_object_vertices(target)


def obj_object_vertices(path: Path) -> list[npt.NDArray]:
    """Vertices of each `o` object of a Wavefront OBJ, in file order (V-HACD's output)."""
    vertices: list[list[float]] = []
    groups: list[list[int]] = []
    current: list[int] | None = None
    with open(path) as fh:
        for line in fh:
            if line.startswith("o "):
                current = []
                groups.append(current)
            elif line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
                if current is None:
                    current = []
                    groups.append(current)
                current.append(len(vertices) - 1)
    table = np.asarray(vertices, dtype=np.float64)
    return [table[g] for g in groups if len(g) >= 4]
