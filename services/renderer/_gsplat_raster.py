"""CUDA backend through gsplat, imported only when asked for, so CPU-only installs never
need it. Converts this package's conventions (integer pixel centres, log scales, opacity
logits) to gsplat's."""

from __future__ import annotations

import importlib
from types import ModuleType

import torch

from services.renderer import _rules as rules
from services.renderer.camera import Camera
from services.renderer.errors import GsplatUnavailable
from services.renderer.gaussians import GaussianSet

INSTALL_HINT = (
    "the gsplat backend needs the gsplat package and a CUDA device: install it with "
    "`pip install gsplat` (it compiles its CUDA kernels on first use; see "
    "https://docs.gsplat.studio), or render with backend='numba' (CPU) or 'torch'"
)


def load_gsplat() -> ModuleType:
    try:
        return importlib.import_module("gsplat")
    except ImportError as exc:
        raise GsplatUnavailable(f"{INSTALL_HINT} ({exc})") from exc


def gsplat_available() -> bool:
    try:
        load_gsplat()
    except GsplatUnavailable:
        return False
    return True


def rasterize(
    g: GaussianSet, camera: Camera, background: tuple[float, float, float], sh_degree: int
):
    """Render with gsplat.rasterization on g's CUDA device: (rgb, alpha, depth, stats)."""
    gsplat = load_gsplat()
    dtype, device = torch.float32, g.device
    view = torch.as_tensor(camera.camera_from_world, dtype=dtype, device=device)[None]
    # gsplat puts pixel centres at half-integers; ours are integers.
    ks = torch.tensor(
        [[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]],
        dtype=dtype,
        device=device,
    )[None]
    k = (sh_degree + 1) ** 2
    colors, alphas, meta = gsplat.rasterization(
        means=g.means.float(),
        quats=g.rotations.float(),
        scales=torch.exp(g.log_scales.float()),
        opacities=torch.sigmoid(g.opacity_logits.float()),
        colors=g.sh[:, :k].float(),
        viewmats=view,
        Ks=ks,
        width=camera.width,
        height=camera.height,
        near_plane=rules.NEAR_PLANE_M,
        eps2d=rules.LOWPASS_PX2,
        sh_degree=sh_degree,
        packed=False,
        tile_size=rules.TILE,
        backgrounds=torch.as_tensor(background, dtype=dtype, device=device)[None],
        render_mode="RGB+ED",
        rasterize_mode="classic",
    )
    isect = meta.get("isect_ids")
    radii = meta.get("radii")
    if radii is not None and radii.dim() == 3:  # newer gsplat: (C, N, 2) per-axis radii
        radii = radii.min(dim=-1).values
    stats = {
        "visible": int((radii > 0).sum()) if radii is not None else -1,
        "tile_pairs": int(isect.numel()) if isect is not None else -1,
        "blended_per_pixel": float("nan"),  # gsplat does not report it
    }
    return colors[0, ..., :3], alphas[0, ..., 0], colors[0, ..., 3], stats
