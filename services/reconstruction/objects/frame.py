"""The object frame of a segmented object: z along the support normal with the support at
z = 0 (the object resting face down), x along the footprint's major axis, origin at the
footprint's bounding-box centre; and the metric scale from the size the user gave."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.reconstruction.objects.segment import SupportPlane


@dataclass(frozen=True)
class ObjectFrame:
    """object_from_sfm: 4x4 rigid transform (SfM units); scale: SfM units -> meters (applied
    after the rigid part, x_object = scale * (R x + t)); extent_m: measured (x, y, z) extent
    of the object's points in meters."""

    object_from_sfm: npt.NDArray[np.float64]
    scale: float
    extent_m: tuple[float, float, float]

    def apply(self, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Points (N, 3) from the SfM frame into the object frame (meters)."""
        r, t = self.object_from_sfm[:3, :3], self.object_from_sfm[:3, 3]
        return self.scale * (points @ r.T + t)


def object_frame(
    points: npt.NDArray[np.float64],
    plane: SupportPlane,
    size_m: Sequence[float],
    *,
    percentile: float = 0.5,
    covariances: npt.NDArray[np.float64] | None = None,
    reach_sigmas: float = 0.0,
) -> ObjectFrame:
    """The object frame of the object's points (N, 3, SfM frame) resting on `plane`, scaled so
    the measured extents match `size_m` (meters): one value = the longest extent; three = the
    least-squares single scale over the sorted extents (the proportions are left to the
    extent gate). Extents are taken between the `percentile` and 100 - `percentile`
    percentiles (stray Gaussians do not stretch them); z from the plane up; x along the
    longer side of the footprint's smallest box (footprint_axis), y across it. With the
    points' covariances (N, 3, 3) each point reaches `reach_sigmas` of its standard deviation
    along an axis beyond its centre: a splat's surface Gaussians sit inside the surface
    they draw (peach seed 102: median 1.7 mm inside, the extent 5 % short on centres)."""
    n = plane.normal
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    flat = np.stack([points @ e1, points @ e2], axis=1)
    major = footprint_axis(flat, percentile)
    x_axis = major[0] * e1 + major[1] * e2
    y_axis = np.cross(n, x_axis)
    rot = np.stack([x_axis, y_axis, n])  # rows: object axes in SfM coordinates
    local = points @ rot.T
    reach = np.zeros_like(local)
    if covariances is not None and reach_sigmas > 0:
        # The standard deviation along each object axis a: sqrt(a^T Sigma a).
        variances = np.einsum("ai,nij,aj->na", rot, covariances, rot)
        reach = reach_sigmas * np.sqrt(np.maximum(variances, 0.0))
    lo = np.percentile(local[:, :2] - reach[:, :2], percentile, axis=0)
    hi = np.percentile(local[:, :2] + reach[:, :2], 100 - percentile, axis=0)
    centre_xy = (lo + hi) / 2
    # The plane n . x + d = 0 is z = -d in these coordinates.
    t = np.array([-centre_xy[0], -centre_xy[1], plane.offset])
    top = float(np.percentile(local[:, 2] + reach[:, 2] + plane.offset, 100 - percentile))
    extent = np.array([hi[0] - lo[0], hi[1] - lo[1], max(top, 1e-12)])
    scale = metric_scale(extent, size_m)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, t
    return ObjectFrame(pose, scale, tuple(float(v) for v in scale * extent))


def footprint_axis(
    flat: npt.NDArray[np.float64], percentile: float = 0.5, step_deg: float = 1.0
) -> npt.NDArray[np.float64]:
    """The unit 2-vector along the longer side of the smallest-area box around the footprint
    points (N, 2), extents between the `percentile` and 100 - `percentile` percentiles, over
    headings every step_deg in a quarter turn. The footprint's principal axis is no heading
    for a square or round one (its covariance is isotropic): block seed 103's was 17 deg off
    its faces, the box along it 52 mm wide for a 40 mm block, and the scale from it 0.82 of
    the truth."""
    angles = np.radians(np.arange(0.0, 90.0, step_deg))
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    along = flat @ dirs.T  # (N, A): coordinate along each heading
    across = flat @ np.stack([-dirs[:, 1], dirs[:, 0]], axis=1).T

    def spread(values: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        lo, hi = np.percentile(values, [percentile, 100 - percentile], axis=0)
        return hi - lo

    a, b = spread(along), spread(across)
    best = int(np.argmin(a * b))
    d = dirs[best]
    return d if a[best] >= b[best] else np.array([-d[1], d[0]])


def metric_scale(extent: npt.NDArray[np.float64], size_m: Sequence[float]) -> float:
    """SfM units -> meters from measured extents (3,) and the given size: one value is the
    longest extent; three: argmin_s sum (s e_i - m_i)^2 over both sorted."""
    size = np.asarray(size_m, dtype=np.float64)
    if size.ndim != 1 or len(size) not in (1, 3) or not np.all(size > 0):
        raise ValueError("size_m must be one or three positive lengths (meters)")
    if len(size) == 1:
        return float(size[0] / extent.max())
    e, m = np.sort(extent), np.sort(size)
    return float(e @ m / (e @ e))


def extent_ratio_error(extent_m: Sequence[float], size_m: Sequence[float]) -> float | None:
    """Largest relative deviation of the measured proportions (sorted extents over the
    longest) from size_m's; None when only the longest extent was given."""
    if len(size_m) != 3:
        return None
    e = np.sort(np.asarray(extent_m, dtype=np.float64))
    m = np.sort(np.asarray(size_m, dtype=np.float64))
    e, m = e / e[-1], m / m[-1]
    return float(np.max(np.abs(e - m) / m))
