"""Seeded random Gaussian scenes inside a camera's view frustum, for tests and benchmarks
(a stand-in for a trained splat with a controllable size, density and SH degree)."""

from __future__ import annotations

import numpy as np
import torch

from services.renderer.camera import Camera
from services.renderer.gaussians import SH_COEFFS_BY_DEGREE, GaussianSet


def random_gaussians_in_view(
    camera: Camera,
    count: int,
    rng: np.random.Generator,
    *,
    depth_range_m: tuple[float, float] = (1.0, 4.0),
    scale_range_m: tuple[float, float] = (0.005, 0.05),
    opacity_range: tuple[float, float] = (0.2, 0.95),
    sh_degree: int = 3,
    sh_rest_std: float = 0.15,
    overscan: float = 1.1,
    dtype: torch.dtype = torch.float32,
) -> GaussianSet:
    """`count` Gaussians with centres uniform over the camera frustum between the two
    depths (meters along the optical axis; `overscan` > 1 lets some straddle the border),
    log-uniform per-axis sizes (meters), random orientations and opacities, random colours
    as degree-0 SH plus `sh_rest_std`-sized higher bands. World frame, meters."""
    z = rng.uniform(*depth_range_m, count)
    half_w = overscan * (camera.width / 2.0)
    half_h = overscan * (camera.height / 2.0)
    u = camera.cx + rng.uniform(-half_w, half_w, count)
    v = camera.cy + rng.uniform(-half_h, half_h, count)
    cam = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
    world = cam @ camera.world_from_camera[:3, :3].T + camera.world_from_camera[:3, 3]
    log_scales = rng.uniform(np.log(scale_range_m[0]), np.log(scale_range_m[1]), (count, 3))
    quats = rng.normal(size=(count, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opacity = rng.uniform(*opacity_range, count)
    k = SH_COEFFS_BY_DEGREE[sh_degree]
    sh = rng.normal(0.0, sh_rest_std, (count, k, 3))
    sh[:, 0] = (rng.uniform(0.05, 0.95, (count, 3)) - 0.5) / 0.28209479177387814
    return GaussianSet(
        means=torch.as_tensor(world, dtype=dtype),
        log_scales=torch.as_tensor(log_scales, dtype=dtype),
        rotations=torch.as_tensor(quats, dtype=dtype),
        opacity_logits=torch.as_tensor(np.log(opacity / (1.0 - opacity)), dtype=dtype),
        sh=torch.as_tensor(sh, dtype=dtype),
    )
