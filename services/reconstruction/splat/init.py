"""Starting point of splat training: Gaussians seeded from SfM points (isotropic, sized by
their nearest neighbours, faint, coloured by the point colour) and the scene extent that
scales the learning rates and density-control thresholds (3DGS conventions)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import torch
from scipy.spatial import cKDTree

from services.renderer import Camera, GaussianSet
from services.renderer.gaussians import SH_COEFFS_BY_DEGREE, rgb_to_sh_dc

# Floor on the initial standard deviation (meters): coincident SfM points would otherwise
# give log(0).
MIN_INIT_SCALE_M = 1e-4


def scene_extent(cameras: Sequence[Camera]) -> float:
    """Radius of the camera rig in meters, as 3DGS defines it: 1.1 x the largest distance
    of a camera centre (world frame) from the centres' mean. A single camera gives 1.0 m, so
    learning rates stay finite."""
    if not cameras:
        raise ValueError("scene_extent needs at least one camera")
    centres = np.stack([c.position for c in cameras])
    radius = float(np.linalg.norm(centres - centres.mean(0), axis=1).max())
    return 1.1 * radius if radius > 1e-9 else 1.0


def gaussians_from_points(
    points: npt.ArrayLike,
    colors: npt.ArrayLike,
    *,
    sh_degree: int,
    opacity: float = 0.1,
    neighbours: int = 3,
) -> GaussianSet:
    """One isotropic Gaussian per point: centre at the point (M, 3) world meters, standard
    deviation the mean distance (meters) to its `neighbours` nearest other points, identity
    rotation, peak opacity `opacity`, SH degree-0 term reproducing `colors` (M, 3) in [0, 1]
    and zero higher bands up to `sh_degree`. float32 on the CPU."""
    xyz = np.asarray(points, dtype=np.float64)
    rgb = np.asarray(colors, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"init points must have shape (M, 3) with M >= 1, got {xyz.shape}")
    if rgb.shape != xyz.shape:
        raise ValueError(f"init colours must have shape {xyz.shape}, got {rgb.shape}")
    if not (np.isfinite(xyz).all() and np.isfinite(rgb).all()):
        raise ValueError("init points and colours must be finite")
    if sh_degree not in SH_COEFFS_BY_DEGREE:
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree}")
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    n = len(xyz)
    if n > 1:
        k = min(neighbours, n - 1)
        # k + 1 because the nearest neighbour of a point is the point itself.
        dist, _ = cKDTree(xyz).query(xyz, k=k + 1)
        scale = dist[:, 1:].reshape(n, k).mean(1)
    else:
        scale = np.full(1, 0.01)
    scale = np.maximum(scale, MIN_INIT_SCALE_M)
    sh = torch.zeros((n, SH_COEFFS_BY_DEGREE[sh_degree], 3), dtype=torch.float32)
    sh[:, 0] = rgb_to_sh_dc(torch.as_tensor(np.clip(rgb, 0.0, 1.0), dtype=torch.float32))
    rotations = torch.zeros((n, 4), dtype=torch.float32)
    rotations[:, 0] = 1.0
    return GaussianSet(
        means=torch.as_tensor(xyz, dtype=torch.float32),
        log_scales=torch.as_tensor(np.log(scale), dtype=torch.float32)[:, None].repeat(1, 3),
        rotations=rotations,
        opacity_logits=torch.full((n,), float(np.log(opacity / (1.0 - opacity)))),
        sh=sh,
    )
