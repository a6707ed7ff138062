"""The watertight visual mesh of a segmented object. Default: space carving of the object
splat by what every camera sees of it (silhouette and depth), closed by marching cubes
(carve_occupancy, occupancy_mesh). Kept for comparison: screened Poisson (open3d) on the
Gaussian centres, closed at the bottom by the footprint projected onto the support."""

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


def _close_and_decimate(mesh, max_faces: int) -> ObjectMesh:
    """trimesh check of an open3d mesh; quadric decimation to max_faces only when the result
    stays watertight (it can pinch thin parts into non-manifold edges)."""
    import trimesh

    def as_trimesh(m):
        m.remove_duplicated_vertices()
        m.remove_degenerate_triangles()
        m.remove_unreferenced_vertices()
        tm = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=True)
        trimesh.repair.fix_normals(tm)
        return tm

    full = as_trimesh(mesh)
    best = full
    if len(full.faces) > max_faces:
        small = as_trimesh(mesh.simplify_quadric_decimation(max_faces))
        if small.is_watertight or not full.is_watertight:
            best = small
    watertight = bool(best.is_watertight)
    volume = float(abs(best.volume)) if watertight else None
    return ObjectMesh(np.asarray(best.vertices), np.asarray(best.faces), watertight, volume)


def _small_holes(mask: npt.NDArray[np.bool_], max_fraction: float) -> npt.NDArray[np.bool_]:
    """The pixels of the holes in a silhouette `mask` (H, W) that are each smaller than
    max_fraction of its area (none when 0)."""
    if max_fraction <= 0:
        return np.zeros_like(mask)
    from scipy import ndimage

    holes = ndimage.binary_fill_holes(mask) & ~mask
    labels, count = ndimage.label(holes)
    if count == 0:
        return holes
    sizes = np.bincount(labels.ravel())
    small = sizes <= max_fraction * mask.sum()
    small[0] = False
    return small[labels]


def carve_occupancy(
    splat,
    cameras,
    bounds_m: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
    *,
    resolution: int = 96,
    width: int = 160,
    min_free_views: int = 1,
    alpha: float = 0.8,
    depth_views: int = 1,
    fill_holes: bool = False,
    max_hole_fraction: float = 0.0,
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64], float]:
    """Space carving of the object splat (object frame, meters, support at z = 0) by what the
    cameras (object frame) see of it: a voxel of the cube grid over bounds_m (lo, hi) is free
    when, in at least min_free_views views, it projects outside the splat's silhouette
    (accumulated opacity < alpha), or in at least depth_views views in front of its
    rendered depth by more than two voxels (0 = silhouettes only: where the splat misses a
    piece of the near surface, the depth there is the far side's and carves the inside
    away; a uniformly coloured block or peach). Voxels never seen free stay solid: the
    unseen underside and inside close the volume; fill_holes also fills enclosed voids.
    max_hole_fraction: a hole in a view's silhouette smaller than this fraction of the
    silhouette's area is a gap in the splat, not in the object: it counts as solid, with no
    depth vote (0 = holes carve; a through-hole in one face's splat, seen from neighbouring
    views, otherwise carves a tunnel through the object).
    Returns (occupancy (R, R, R) bool, x/y/z index order; grid origin (3,); voxel size m)."""
    import torch

    from services.renderer import render

    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds_m)
    side = float((hi - lo).max())
    voxel = side / resolution
    origin = np.array([(lo[0] + hi[0] - side) / 2, (lo[1] + hi[1] - side) / 2, 0.0])
    c = (np.arange(resolution) + 0.5) * voxel
    grid = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1).reshape(-1, 3) + origin
    free = np.zeros(len(grid), dtype=np.int32)
    ahead_votes = np.zeros(len(grid), dtype=np.int32)
    with torch.no_grad():
        for cam in cameras:
            s = width / cam.width
            small = type(cam)(
                cam.fx * s, cam.fy * s, (cam.cx + 0.5) * s - 0.5, (cam.cy + 0.5) * s - 0.5,
                width, max(1, round(cam.height * s)), cam.world_from_camera,
            )  # fmt: skip
            out = render(splat, small, backend="numba")
            a = out.alpha.cpu().numpy().reshape(small.height, small.width)
            d = out.depth.cpu().numpy().reshape(small.height, small.width).astype(np.float64)
            pose = np.asarray(cam.world_from_camera)
            local = (grid - pose[:3, 3]) @ pose[:3, :3]
            z = local[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.rint(small.fx * local[:, 0] / z + small.cx)
                v = np.rint(small.fy * local[:, 1] / z + small.cy)
            inside = (z > 0) & (u >= 0) & (u < small.width) & (v >= 0) & (v < small.height)
            ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
            mask = a >= alpha
            gaps = _small_holes(mask, max_hole_fraction)
            solid = (mask | gaps)[vi, ui]
            ahead = (z[inside] < d[vi, ui] - 2 * voxel) & ~gaps[vi, ui]
            free[np.flatnonzero(inside)] += ~solid
            ahead_votes[np.flatnonzero(inside)] += solid & ahead
    carved = free >= min_free_views
    if depth_views > 0:
        carved |= ahead_votes >= depth_views
    occupied = (~carved).reshape(resolution, resolution, resolution)
    if fill_holes:
        from scipy import ndimage

        occupied = ndimage.binary_fill_holes(occupied)
    return occupied, origin, voxel


def carved_object_mesh(
    splat,
    cameras,
    bounds_m: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]],
    *,
    resolution: int = 96,
    max_faces: int = 2000,
    smoothing_voxels: float = 1.0,
) -> ObjectMesh:
    """The watertight visual mesh of an object splat (object frame, meters, support at z = 0)
    seen by `cameras` (object frame): carve_occupancy, its largest connected part, smoothed
    (Gaussian, smoothing_voxels) and closed by marching cubes (open3d), bottom on z = 0."""
    occupied, origin, voxel = carve_occupancy(splat, cameras, bounds_m, resolution=resolution)
    return occupancy_mesh(
        occupied, origin, voxel, max_faces=max_faces, smoothing_voxels=smoothing_voxels
    )


def inside_occupancy(
    points: npt.NDArray[np.float64],
    occupied: npt.NDArray[np.bool_],
    origin: npt.NDArray[np.float64],
    voxel: float,
    *,
    dilation: int = 1,
) -> npt.NDArray[np.bool_]:
    """Per point (N, 3, the grid's frame), whether it falls in the occupied grid grown by
    `dilation` voxels (carve_occupancy's grid; outside the grid is outside)."""
    from scipy import ndimage

    grown = ndimage.binary_dilation(occupied, iterations=dilation) if dilation else occupied
    idx = np.floor((np.asarray(points) - origin) / voxel).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(occupied.shape)), axis=1)
    out = np.zeros(len(idx), dtype=bool)
    out[ok] = grown[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return out


def occupancy_mesh(
    occupied: npt.NDArray[np.bool_],
    origin: npt.NDArray[np.float64],
    voxel: float,
    *,
    max_faces: int = 2000,
    smoothing_voxels: float = 1.0,
) -> ObjectMesh:
    """carve_occupancy's grid to a watertight mesh: its largest connected part, smoothed
    (Gaussian, smoothing_voxels) and closed by marching cubes (open3d), bottom on z = 0."""
    import open3d as o3d
    from scipy import ndimage

    labels, count = ndimage.label(occupied)
    if count == 0:
        return ObjectMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), False, None)
    sizes = np.bincount(labels.ravel())[1:]
    solid = labels == 1 + int(np.argmax(sizes))
    # Two empty layers round the grid (below z = 0 too) so marching cubes closes the surface.
    pad = 2
    field = np.pad(solid.astype(np.float64), pad)
    field = ndimage.gaussian_filter(field, smoothing_voxels) if smoothing_voxels > 0 else field
    field[:, :, :pad] = 0.0
    n = field.shape[0]
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        n * voxel, n, 4 * voxel, o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
        (origin - pad * voxel).reshape(3, 1),
    )  # fmt: skip
    tsdf = np.clip(2.0 * (0.5 - field), -1.0, 1.0).ravel()
    volume.inject_volume_tsdf(o3d.utility.Vector2dVector(np.stack([tsdf, np.ones_like(tsdf)], 1)))
    mesh = volume.extract_triangle_mesh()
    vertices = np.asarray(mesh.vertices)
    vertices[:, 2] = np.maximum(vertices[:, 2], 0.0)
    mesh.vertices = o3d.utility.Vector3dVector(vertices)
    return _close_and_decimate(mesh, max_faces)
