"""Grasp sampling streams for the particle optimiser: antipodal parallel-jaw grasps on an
object's mesh (surface points, ray along the inward normal, friction-cone test) and
top-down grasps for small box-like objects. All poses in the OBJECT frame, meters, wxyz.

Gripper (TCP) frame convention: z is the approach axis (from the palm towards the object),
y the closing axis (finger to finger), x = y cross z; the TCP sits between the fingertips."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import trimesh
from scipy.spatial.transform import Rotation

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GraspSet:
    """N gripper poses in the object frame: positions (N, 3) m (TCP), orientations (N, 4)
    wxyz, widths (N,) m (jaw opening needed), scores (N,) in [0, 1] (higher is better).
    contacts (N, 2, 3) m and normals (N, 2, 3) (outward, unit) of the two contact points
    where known (antipodal sampling), else None."""

    positions: Array
    orientations_wxyz: Array
    widths: Array
    scores: Array
    contacts: Array | None = None
    normals: Array | None = None

    def __post_init__(self) -> None:
        n = len(self.positions)
        shapes = {
            "positions": (self.positions, (n, 3)),
            "orientations_wxyz": (self.orientations_wxyz, (n, 4)),
            "widths": (self.widths, (n,)),
            "scores": (self.scores, (n,)),
        }
        if self.contacts is not None:
            shapes["contacts"] = (self.contacts, (n, 2, 3))
        if self.normals is not None:
            shapes["normals"] = (self.normals, (n, 2, 3))
        for name, (value, shape) in shapes.items():
            if np.shape(value) != shape:
                raise ValueError(f"GraspSet.{name} has shape {np.shape(value)}, expected {shape}")

    def __len__(self) -> int:
        return len(self.positions)

    def rotation_matrices(self) -> Array:
        """(N, 3, 3) gripper axes as columns (x, y = closing, z = approach), object frame."""
        if len(self) == 0:
            return np.zeros((0, 3, 3))
        return Rotation.from_quat(self.orientations_wxyz[:, [1, 2, 3, 0]]).as_matrix()


def _empty(with_contacts: bool) -> GraspSet:
    z = np.zeros
    return GraspSet(
        z((0, 3)),
        z((0, 4)),
        z(0),
        z(0),
        z((0, 2, 3)) if with_contacts else None,
        z((0, 2, 3)) if with_contacts else None,
    )


def _frames_to_wxyz(closing: Array, approach: Array) -> Array:
    """(N, 4) wxyz of frames with y = closing, z = approach (both unit, orthogonal)."""
    x = np.cross(closing, approach)
    mats = np.stack([x, closing, approach], axis=-1)
    xyzw = Rotation.from_matrix(mats).as_quat()
    wxyz = xyzw[:, [3, 0, 1, 2]]
    # One sign per rotation keeps outputs reproducible (q and -q are the same rotation).
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz


def _perpendicular(v: Array) -> Array:
    """(N, 3) unit vectors perpendicular to the unit rows of v."""
    helper = np.where(np.abs(v[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(v, helper)
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def cast_rays(
    origins: Array,
    directions: Array,
    triangles: Array,
    min_distance: float,
    chunk: int = 1 << 20,
) -> tuple[Array, npt.NDArray[np.int64]]:
    """Moller-Trumbore ray casting, vectorised over rays x triangles (collision meshes are
    small): distance along each unit ray to its first triangle beyond min_distance (inf
    where none) and that triangle's index. Plain numpy so no spatial-index package is
    needed."""
    n, f = len(origins), len(triangles)
    best = np.full(n, np.inf)
    best_face = np.zeros(n, dtype=np.int64)
    v0 = triangles[:, 0]
    e1 = triangles[:, 1] - v0
    e2 = triangles[:, 2] - v0
    rows = max(1, chunk // max(f, 1))
    for lo in range(0, n, rows):
        o = origins[lo : lo + rows, None, :]
        d = directions[lo : lo + rows, None, :]
        pvec = np.cross(d, e2[None])
        det = np.einsum("rfk,fk->rf", pvec, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = o - v0[None]
            u = np.einsum("rfk,rfk->rf", tvec, pvec) * inv
            qvec = np.cross(tvec, e1[None])
            v = np.einsum("rfk,rk->rf", qvec, d[:, 0]) * inv
            t = np.einsum("rfk,fk->rf", qvec, e2) * inv
            hit = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1)
            hit &= t > min_distance
        t = np.where(hit, t, np.inf)
        face = np.argmin(t, axis=1)
        best[lo : lo + rows] = t[np.arange(len(t)), face]
        best_face[lo : lo + rows] = face
    return best, best_face


def sample_antipodal_grasps(
    mesh: trimesh.Trimesh,
    *,
    n: int,
    rng: np.random.Generator,
    max_width_m: float,
    friction_coef: float = 0.5,
    min_width_m: float = 0.0,
    rotations_per_pair: int = 4,
    max_pairs: int | None = None,
) -> GraspSet:
    """Antipodal grasps on `mesh` (object frame, meters; a closed, outward-oriented mesh).

    Samples n surface points (area-weighted, from `rng`), casts a ray from each along its
    inward normal to the first opposite surface, and keeps pairs whose closing axis lies
    inside both contacts' friction cones (half-angle atan(friction_coef)) with width in
    [min_width_m, max_width_m]. Each kept pair yields `rotations_per_pair` grasps with the
    TCP at the contacts' midpoint, the closing axis along the pair and the approach axis
    rotated about it in equal steps from a random start. Score: 1 at perfectly opposed
    normals, 0 at the cone's edge. At most max_pairs pairs are kept (all when None).
    Returns an empty GraspSet when no pair qualifies."""
    if n < 1 or rotations_per_pair < 1:
        raise ValueError("n and rotations_per_pair must be >= 1")
    if not (max_width_m > 0 and min_width_m >= 0 and friction_coef > 0):
        raise ValueError("max_width_m and friction_coef must be > 0, min_width_m >= 0")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a non-empty trimesh.Trimesh")
    areas = mesh.area_faces
    faces = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)
    tri = mesh.triangles[faces]
    points = np.einsum("ni,nij->nj", bary, tri)
    normals = mesh.face_normals[faces]

    # Start just inside the surface so the ray does not hit its own triangle.
    eps = 1e-6 * max(float(mesh.scale), 1e-3)
    origins = points - normals * eps
    dist, hit_face = cast_rays(origins, -normals, mesh.triangles, eps)
    rays = np.flatnonzero(np.isfinite(dist))
    if len(rays) == 0:
        return _empty(True)
    p1, n1 = points[rays], normals[rays]
    p2 = origins[rays] - normals[rays] * dist[rays, None]
    n2 = mesh.face_normals[hit_face[rays]]

    axis = p2 - p1
    width = np.linalg.norm(axis, axis=1)
    ok = (width >= max(min_width_m, 1e-9)) & (width <= max_width_m)
    axis = axis / np.maximum(width, 1e-12)[:, None]
    cone = math.atan(friction_coef)
    # The closing axis must lie in each contact's friction cone, around the inward normal.
    ang1 = np.arccos(np.clip(np.einsum("ij,ij->i", -n1, axis), -1, 1))
    ang2 = np.arccos(np.clip(np.einsum("ij,ij->i", n2, axis), -1, 1))
    ok &= (ang1 <= cone) & (ang2 <= cone)
    idx = np.flatnonzero(ok)
    if max_pairs is not None:
        idx = idx[:max_pairs]
    if len(idx) == 0:
        return _empty(True)
    p1, p2, n1, n2, axis, width = p1[idx], p2[idx], n1[idx], n2[idx], axis[idx], width[idx]
    score = 1.0 - np.maximum(ang1[idx], ang2[idx]) / cone

    k = rotations_per_pair
    m = len(idx)
    u = _perpendicular(axis)
    v = np.cross(axis, u)
    start = rng.uniform(0.0, 2 * math.pi, size=m)
    angles = start[:, None] + np.arange(k)[None, :] * (2 * math.pi / k)
    approach = (
        np.cos(angles)[..., None] * u[:, None, :] + np.sin(angles)[..., None] * v[:, None, :]
    ).reshape(-1, 3)
    closing = np.repeat(axis, k, axis=0)
    return GraspSet(
        positions=np.repeat((p1 + p2) / 2, k, axis=0),
        orientations_wxyz=_frames_to_wxyz(closing, approach),
        widths=np.repeat(width, k),
        scores=np.repeat(score, k),
        contacts=np.repeat(np.stack([p1, p2], axis=1), k, axis=0),
        normals=np.repeat(np.stack([n1, n2], axis=1), k, axis=0),
    )


def top_down_grasps(
    size_m, n: int, *, max_width_m: float = 0.08, depth_fraction: float = 0.25
) -> GraspSet:
    """Top-down grasps of an upright box-like object of extents size_m (3,) centred on the
    object frame's origin: approach along the object's -z, TCP on the z axis
    `depth_fraction` of the height below the top, closing axis turned in n equal yaw steps
    over [0, pi). Width is the box's extent across the jaws at that yaw; grasps wider than
    max_width_m are dropped. Score favours the narrow, face-aligned directions."""
    size = np.asarray(size_m, dtype=np.float64)
    if size.shape != (3,) or np.any(size <= 0) or n < 1:
        raise ValueError("size_m must be 3 positive extents and n >= 1")
    yaw = np.arange(n) * (math.pi / n)
    closing = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=1)
    approach = np.tile([0.0, 0.0, -1.0], (n, 1))
    # Extent of the box along the closing direction.
    widths = np.abs(closing[:, 0]) * size[0] + np.abs(closing[:, 1]) * size[1]
    z = size[2] / 2 - depth_fraction * size[2]
    positions = np.tile([0.0, 0.0, z], (n, 1))
    face = np.maximum(np.abs(closing[:, 0]), np.abs(closing[:, 1]))  # 1 along a face normal
    narrow = min(size[0], size[1]) / np.maximum(widths, 1e-12)
    scores = np.clip(0.5 * narrow + 0.5 * (face - math.sqrt(0.5)) / (1 - math.sqrt(0.5)), 0, 1)
    keep = widths <= max_width_m
    return GraspSet(
        positions=positions[keep],
        orientations_wxyz=_frames_to_wxyz(closing[keep], approach[keep]),
        widths=widths[keep],
        scores=scores[keep],
    )


__all__ = ["GraspSet", "cast_rays", "sample_antipodal_grasps", "top_down_grasps"]
