"""Gaussian-splat rendering: the scene model, 3DGS .ply files, cameras, rasterisation
backends behind `render`, and mesh -> Gaussians conversion. Pure stage code (no I/O
frameworks); heavy backends (numba kernels, gsplat) load on first use."""

from services.renderer.camera import Camera
from services.renderer.errors import GsplatUnavailable
from services.renderer.gaussians import (
    GaussianSet,
    concat_gaussians,
    rotate_sh,
    sh_rotation_matrices,
    subset,
    transform_gaussians,
)
from services.renderer.mesh_gaussians import mesh_to_gaussians
from services.renderer.ply import read_ply, read_ply_bytes, write_ply, write_ply_bytes
from services.renderer.raster import BACKENDS, RenderOutput, RenderStats, render

__all__ = [
    "BACKENDS",
    "Camera",
    "GaussianSet",
    "GsplatUnavailable",
    "RenderOutput",
    "RenderStats",
    "concat_gaussians",
    "mesh_to_gaussians",
    "read_ply",
    "read_ply_bytes",
    "render",
    "rotate_sh",
    "sh_rotation_matrices",
    "subset",
    "transform_gaussians",
    "write_ply",
    "write_ply_bytes",
]
