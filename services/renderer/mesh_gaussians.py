"""Mesh -> Gaussians: area-weighted surface samples become flat Gaussian discs tangent to
the surface, coloured from the texture, vertex or face colours. Used for object assets
and as the documented fallback for robot links (their URDF visual meshes)."""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh
from trimesh.visual.color import uv_to_interpolated_color

from services.renderer.gaussians import SH_COEFFS_BY_DEGREE, GaussianSet, rgb_to_sh_dc

DEFAULT_RGB = (0.7, 0.7, 0.7)  # meshes without any colour information render grey


def _sample_colours(mesh: trimesh.Trimesh, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Linear rgb in [0, 1] (n, 3) at barycentric samples on the given faces."""
    visual = mesh.visual
    n = len(faces)
    if visual.kind == "texture":
        uv = getattr(visual, "uv", None)
        material = visual.material
        factor = np.ones(4)
        base = getattr(material, "baseColorFactor", None)
        if base is not None:
            factor = np.asarray(base, dtype=np.float64) / 255.0
        # A glTF (PBR) material keeps its texture as baseColorTexture, an OBJ one as image.
        image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
        if uv is not None and image is not None:
            corner_uv = np.asarray(uv, dtype=np.float64)[mesh.faces[faces]]  # (n, 3, 2)
            sample_uv = np.einsum("nk,nkd->nd", bary, corner_uv)
            rgba = uv_to_interpolated_color(sample_uv, image).astype(np.float64) / 255.0
            return np.clip(rgba[:, :3] * factor[:3], 0.0, 1.0)
        main = np.asarray(material.main_color, dtype=np.float64)[:3] / 255.0
        return np.tile(main, (n, 1))
    if visual.kind == "vertex":
        corner = np.asarray(visual.vertex_colors, dtype=np.float64)[mesh.faces[faces], :3]
        return np.einsum("nk,nkc->nc", bary, corner) / 255.0
    if visual.kind == "face":
        return np.asarray(visual.face_colors, dtype=np.float64)[faces, :3] / 255.0
    return np.tile(np.asarray(DEFAULT_RGB), (n, 1))


def _quaternions_z_to(normals: np.ndarray) -> np.ndarray:
    """wxyz quaternions of the shortest rotations taking +z onto each unit normal."""
    nx, ny, nz = normals.T
    q = np.stack([1.0 + nz, -ny, nx, np.zeros_like(nz)], axis=1)
    flipped = nz < -1.0 + 1e-9  # normal = -z: the shortest arc is ambiguous, turn about x
    q[flipped] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def mesh_to_gaussians(
    mesh: trimesh.Trimesh,
    *,
    spacing_m: float | None = None,
    count: int | None = None,
    seed: int | np.random.Generator = 0,
    opacity: float = 0.98,
    tangent_sigma_ratio: float = 0.9,
    normal_sigma_ratio: float = 0.05,
    sh_degree: int = 0,
) -> GaussianSet:
    """Sample a triangle mesh (its own frame, meters) into Gaussians.

    Give exactly one of spacing_m (mean distance between samples, meters; count = area /
    spacing^2) or count (then spacing = sqrt(area / count)). Samples are area-weighted and
    deterministic for a seed / numpy Generator. Each Gaussian is a disc on its face: std
    `tangent_sigma_ratio * spacing` in the tangent plane, `normal_sigma_ratio * spacing`
    along the face normal, peak `opacity`, view-independent colour (SH degree 0, padded
    with zeros up to `sh_degree`). Returns a float32 CPU GaussianSet in the mesh frame.
    """
    if (spacing_m is None) == (count is None):
        raise ValueError("give exactly one of spacing_m or count")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a trimesh.Trimesh with at least one face")
    area = float(mesh.area)
    if not area > 0:
        raise ValueError("mesh has zero surface area")
    if spacing_m is not None:
        if not (spacing_m > 0 and math.isfinite(spacing_m)):
            raise ValueError(f"spacing_m must be positive, got {spacing_m}")
        count = max(1, math.ceil(area / spacing_m**2))
    elif count is None or count < 1:
        raise ValueError(f"count must be a positive integer, got {count}")
    spacing = math.sqrt(area / count)
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    if sh_degree not in SH_COEFFS_BY_DEGREE:
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    points, faces, bary = trimesh.sample.sample_surface(
        mesh, int(count), return_barycentric=True, seed=rng
    )
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[faces]
    rgb = _sample_colours(mesh, faces, bary)
    sigma_t = tangent_sigma_ratio * spacing
    sigma_n = max(normal_sigma_ratio * spacing, 1e-6)
    n = len(points)
    sh = np.zeros((n, SH_COEFFS_BY_DEGREE[sh_degree], 3))
    sh[:, 0] = rgb_to_sh_dc(torch.from_numpy(rgb)).numpy()
    log_scales = np.tile(np.log([sigma_t, sigma_t, sigma_n]), (n, 1))
    return GaussianSet(
        means=torch.as_tensor(points, dtype=torch.float32),
        log_scales=torch.as_tensor(log_scales, dtype=torch.float32),
        rotations=torch.as_tensor(_quaternions_z_to(normals), dtype=torch.float32),
        opacity_logits=torch.full((n,), math.log(opacity / (1.0 - opacity))),
        sh=torch.as_tensor(sh, dtype=torch.float32),
    )
