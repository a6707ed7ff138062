"""The object cut from its support in an SfM-frame splat: the orbit centre the cameras look at,
the dominant plane near it (RANSAC), the biggest cluster of Gaussians over that plane (DBSCAN,
grown down to the plane), cleaned by multi-view consistency (unoccluded in enough views)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.core.geometry import ransac_plane
from services.reconstruction.objects.params import SegmentationParams
from services.renderer import Camera


@dataclass(frozen=True)
class SupportPlane:
    """A plane n . x + d = 0 (SfM frame), n unit and pointing towards the cameras."""

    normal: npt.NDArray[np.float64]
    offset: float
    inliers: int

    def height(self, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Signed distance (N,) of points (N, 3) above the plane, SfM units."""
        return points @ self.normal + self.offset


@dataclass(frozen=True)
class Segmentation:
    """plane: the support; scale_ref: median camera distance to the orbit centre (SfM units,
    the unit every threshold is a fraction of); centre: the orbit centre (3,); cluster: index
    of the object's Gaussians (before cleaning); kept: those that passed multi-view
    consistency; visible_views: per cluster Gaussian, views it was unoccluded in."""

    plane: SupportPlane | None
    scale_ref: float
    centre: npt.NDArray[np.float64]
    cluster: npt.NDArray[np.int64]
    kept: npt.NDArray[np.int64]
    visible_views: npt.NDArray[np.int64]


def orbit_centre(cameras: Sequence[Camera]) -> npt.NDArray[np.float64]:
    """The point (3,) nearest, in least squares, to every camera's optical axis: what the
    person filming walked around."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        pose = np.asarray(cam.world_from_camera)
        axis = pose[:3, 2] / np.linalg.norm(pose[:3, 2])
        proj = np.eye(3) - np.outer(axis, axis)
        a += proj
        b += proj @ pose[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


def fit_support_plane(
    points: npt.NDArray[np.float64],
    camera_centres: npt.NDArray[np.float64],
    threshold: float,
    *,
    iterations: int = 2000,
    seed: int = 0,
) -> SupportPlane | None:
    """RANSAC plane (seeded, `ransac_plane`) through points (N, 3), its normal turned towards
    the mean camera centre; None with fewer than 50 points."""
    if len(points) < 50:
        return None
    fit = ransac_plane(points, threshold, iterations=iterations, seed=seed)
    if fit is None:
        return None
    fit = fit.facing(camera_centres)
    return SupportPlane(fit.normal, float(fit.offset), len(fit.inliers))


def _clusters(points: npt.NDArray[np.float64], eps: float, min_points: int) -> npt.NDArray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.cluster_dbscan(eps, min_points, print_progress=False))


def segment_object(
    means: npt.NDArray[np.float64],
    opacity: npt.NDArray[np.float64],
    cameras: Sequence[Camera],
    params: SegmentationParams,
    depth_maps: Sequence[npt.NDArray[np.float64]] | None = None,
    radii: npt.NDArray[np.float64] | None = None,
) -> Segmentation:
    """The object's Gaussians among `means` (N, 3, SfM frame) with peak `opacity` (N,), seen
    by `cameras`. depth_maps: the full splat's rendered depth per camera (H, W, at the
    cameras' size; 0 = nothing) for the consistency test; without them every cluster
    Gaussian is kept. radii: each Gaussian's largest standard deviation (N,, SfM units):
    a Gaussian counts as seen up to depth_tolerance_sigmas of them behind the rendered
    surface too (its centre lies under the surface it draws). Kept: the cluster less the
    floaters, those unoccluded in 1..min_visible_views-1 views; one unoccluded in no view is
    inside the object (the hull seeds fill it) and is kept. Returns an empty cluster when no
    plane or object is found."""
    centre = orbit_centre(cameras)
    centres = np.array([np.asarray(c.world_from_camera)[:3, 3] for c in cameras])
    scale_ref = float(np.median(np.linalg.norm(centres - centre, axis=1)))
    empty = np.zeros(0, dtype=np.int64)
    solid = np.flatnonzero(
        (opacity >= params.min_opacity)
        & (np.linalg.norm(means - centre, axis=1) <= 2 * params.zone_radius * scale_ref)
    )
    plane = fit_support_plane(
        means[solid],
        centres,
        params.plane_threshold * scale_ref,
        iterations=params.ransac_iterations,
        seed=params.seed,
    )
    if plane is None:
        return Segmentation(None, scale_ref, centre, empty, empty, empty)
    height = plane.height(means[solid])
    # Horizontal distance to the orbit centre's foot on the plane.
    foot = centre - plane.height(centre[None])[0] * plane.normal
    offsets = means[solid] - foot
    horizontal = offsets - np.outer(offsets @ plane.normal, plane.normal)
    in_zone = np.linalg.norm(horizontal, axis=1) <= params.zone_radius * scale_ref
    seeds = solid[in_zone & (height >= params.seed_height * scale_ref)]
    if len(seeds) < params.cluster_min_points:
        return Segmentation(plane, scale_ref, centre, empty, empty, empty)
    eps = params.cluster_eps * scale_ref
    labels = _clusters(means[seeds], eps, params.cluster_min_points)
    if labels.max() < 0:
        return Segmentation(plane, scale_ref, centre, empty, empty, empty)
    biggest = np.bincount(labels[labels >= 0]).argmax()
    core = seeds[labels == biggest]
    # Grow down to the support: the object's lower rim sits below the seed height.
    low = solid[
        in_zone
        & (height >= params.grow_height * scale_ref)
        & (height < params.seed_height * scale_ref)
    ]
    if len(low):
        from scipy.spatial import cKDTree

        near = cKDTree(means[core]).query(means[low], distance_upper_bound=eps)[0]
        core = np.union1d(core, low[np.isfinite(near)])
    cluster = np.sort(core)
    if depth_maps is None:
        visible = np.full(len(cluster), len(cameras), dtype=np.int64)
    else:
        tolerance = np.full(len(cluster), params.depth_tolerance * scale_ref)
        if radii is not None:
            tolerance += params.depth_tolerance_sigmas * np.asarray(radii)[cluster]
        visible = visible_view_counts(means[cluster], cameras, depth_maps, tolerance)
    kept = cluster[(visible >= params.min_visible_views) | (visible == 0)]
    return Segmentation(plane, scale_ref, centre, cluster, kept, visible)


def visible_view_counts(
    points: npt.NDArray[np.float64],
    cameras: Sequence[Camera],
    depth_maps: Sequence[npt.NDArray[np.float64]],
    tolerance: float | npt.NDArray[np.float64],
) -> npt.NDArray[np.int64]:
    """Per point (N, 3), the number of cameras it lands inside of with its depth no more than
    `tolerance` (SfM units; one for all or (N,), one per point) behind the rendered depth
    there: where it is what the camera sees. A floater in front of the surface in one view
    and behind it in all others scores at most one."""
    counts = np.zeros(len(points), dtype=np.int64)
    tol = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), (len(points),))
    for cam, depth in zip(cameras, depth_maps, strict=True):
        pose = np.asarray(cam.world_from_camera)
        local = (points - pose[:3, 3]) @ pose[:3, :3]
        z = local[:, 2]
        h, w = depth.shape
        sx, sy = w / cam.width, h / cam.height
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint((cam.fx * local[:, 0] / z + cam.cx) * sx).astype(np.int64, copy=False)
            v = np.rint((cam.fy * local[:, 1] / z + cam.cy) * sy).astype(np.int64, copy=False)
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen = np.zeros(len(points), dtype=bool)
        d = depth[v[inside], u[inside]]
        seen[inside] = (d > 0) & (z[inside] <= d + tol[inside])
        counts += seen
    return counts
