"""The watertight visual mesh of a segmented object: screened Poisson (open3d) on the object's
Gaussian centres in the object frame, closed at the bottom by the footprint projected onto
the support, then clipped to z >= 0, its largest piece kept and decimated."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class ObjectMesh:
    """vertices (V, 3) and faces (F, 3) in the object frame (meters)."""

    vertices: npt.NDArray[np.float64]
    faces: npt.NDArray[np.int64]
    watertight: bool
    volume_m3: float | None


def _voxel_down(points: npt.NDArray[np.float64], voxel: float) -> npt.NDArray[np.float64]:
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def poisson_object_mesh(
    points: npt.NDArray[np.float64], *, depth: int = 7, max_faces: int = 2000
) -> ObjectMesh:
    """Mesh points (N, 3, object frame, meters, support at z = 0). Normals: k-nearest-neighbour
    planes oriented consistently, then flipped outward as a whole (the mean over points of
    normal . (p - centroid) positive); the bottom cap (every point projected to z = 0, on a
    grid of 1 % of the longest extent) points down."""
    import open3d as o3d
    import trimesh

    points = points[points[:, 2] >= 0]
    longest = float(np.ptp(points, axis=0).max())
    voxel = 0.01 * longest
    body = _voxel_down(points, voxel)
    cap = _voxel_down(np.column_stack([points[:, :2], np.zeros(len(points))]), voxel)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(body))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    cloud.orient_normals_consistent_tangent_plane(12)
    normals = np.asarray(cloud.normals)
    if np.mean(np.sum(normals * (body - body.mean(0)), axis=1)) < 0:
        normals = -normals
    all_points = np.vstack([body, cap])
    all_normals = np.vstack([normals, np.tile([0.0, 0.0, -1.0], (len(cap), 1))])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(all_points))
    cloud.normals = o3d.utility.Vector3dVector(all_normals)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth)
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels = np.asarray(labels)
    if len(counts) > 1:
        mesh.remove_triangles_by_mask(labels != int(np.argmax(counts)))
        mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) > max_faces:
        mesh = mesh.simplify_quadric_decimation(max_faces)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    vertices = np.asarray(mesh.vertices).copy()
    vertices[:, 2] = np.maximum(vertices[:, 2], 0.0)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    tm = trimesh.Trimesh(vertices, faces, process=True)
    trimesh.repair.fix_normals(tm)
    watertight = bool(tm.is_watertight)
    volume = float(abs(tm.volume)) if watertight else None
    return ObjectMesh(np.asarray(tm.vertices), np.asarray(tm.faces), watertight, volume)


def write_obj(path, vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> None:
    """A plain Wavefront OBJ (meters)."""
    lines = ["# object-capture mesh, object frame, meters\n"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces]
    with open(path, "w") as fh:
        fh.writelines(lines)
