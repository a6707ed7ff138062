"""The one public rasterisation entry point, `render`: checks its inputs, picks a backend
(torch reference, numba CPU, gsplat CUDA) and returns a `RenderOutput`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from services.renderer import _rules as rules
from services.renderer.camera import Camera
from services.renderer.gaussians import GaussianSet, subset

Backend = Literal["auto", "torch", "numba", "gsplat"]
BACKENDS: tuple[str, ...] = ("auto", "torch", "numba", "gsplat")


@dataclass(frozen=True)
class RenderStats:
    """What one frame cost: Gaussians that reached a tile, (tile, Gaussian) pairs, and the
    mean number of Gaussians blended per pixel (NaN where a backend does not count it)."""

    visible: int
    tile_pairs: int
    blended_per_pixel: float


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """rgb (H, W, 3) in [0, 1] with the background blended in; alpha (H, W) accumulated
    opacity; depth (H, W) expected camera-frame z in meters (sum w_i z_i / alpha, 0 where
    alpha is 0). Tensors on the Gaussians' device, in their dtype."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    stats: RenderStats


def _check_background(background: Sequence[float]) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in background)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"background must be three floats (r, g, b), got {background!r}") from exc
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"background must be three finite floats (r, g, b), got {background!r}")
    return values  # type: ignore[return-value]


def _pick_backend(backend: str, g: GaussianSet) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    cuda = g.device.type == "cuda"
    if backend == "auto":
        if cuda:
            from services.renderer._gsplat_raster import gsplat_available

            if gsplat_available():
                return "gsplat"
        return "numba"
    if backend == "numba" and g.device.type != "cpu":
        raise ValueError(
            f"backend='numba' renders CPU tensors, the Gaussians are on {g.device}; move them "
            "with g.to('cpu'), or use backend='gsplat' / 'auto' on CUDA"
        )
    if backend == "gsplat" and not cuda:
        raise ValueError(
            f"backend='gsplat' needs the Gaussians on a CUDA device, they are on {g.device}"
        )
    return backend


def _camera_z(g: GaussianSet, camera: Camera) -> torch.Tensor:
    t = torch.as_tensor(camera.camera_from_world, dtype=g.dtype, device=g.device)
    return g.means @ t[2, :3] + t[2, 3]


def render(
    gaussians: GaussianSet,
    camera: Camera,
    *,
    backend: Backend = "auto",
    background: Sequence[float] = (0.0, 0.0, 0.0),
    sh_degree: int | None = None,
    images_only: bool = False,
    near_m: float | None = None,
) -> RenderOutput:
    """Rasterise a Gaussian set (world frame, meters) for a pinhole camera.

    backend: 'torch' (reference, autograd), 'numba' (fast CPU forward + hand-written
    backward), 'gsplat' (CUDA), or 'auto' = gsplat for CUDA tensors when it imports, else
    numba (CUDA tensors then go through the CPU and back, keeping gradients).
    background: linear rgb in [0, 1] behind everything.  sh_degree: SH bands to evaluate
    (default: all the set has; lower degrees ignore the higher coefficients).
    Differentiable w.r.t. all Gaussian parameters through rgb and alpha on every backend
    (depth too on 'torch' and 'gsplat').
    images_only: the caller wants pixels, no gradient (call it under torch.no_grad()): the
    numba backend then blends in float32 in a vectorised pass, several times faster and
    within float32 rounding of its float64 blend (the other backends ignore it).
    near_m: leave out the Gaussians whose camera-frame z is at or below this (default and
    minimum: NEAR_PLANE_M); the numba backend culls them in its projection, without a
    copy of the set.  Raises
    ValueError on misuse; GsplatUnavailable (an ImportError) when gsplat is asked for and
    missing.
    """
    if not isinstance(gaussians, GaussianSet):
        raise ValueError(f"gaussians must be a GaussianSet, got {type(gaussians).__name__}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a Camera, got {type(camera).__name__}")
    bg = _check_background(background)
    if sh_degree is None:
        degree = gaussians.sh_degree
    elif isinstance(sh_degree, bool) or not isinstance(sh_degree, int):
        raise ValueError(f"sh_degree must be an int or None, got {sh_degree!r}")
    elif not 0 <= sh_degree <= gaussians.sh_degree:
        raise ValueError(
            f"sh_degree={sh_degree} but the Gaussians carry SH up to degree {gaussians.sh_degree}"
        )
    else:
        degree = sh_degree
    if images_only and torch.is_grad_enabled() and any(
        t.requires_grad for t in gaussians.tensors()
    ):
        raise ValueError("images_only renders without gradients: call it under torch.no_grad()")
    near = rules.NEAR_PLANE_M
    if near_m is not None:
        if not (isinstance(near_m, int | float) and math.isfinite(near_m) and near_m >= 0):
            raise ValueError(f"near_m must be a finite number >= 0, got {near_m!r}")
        near = max(float(near_m), rules.NEAR_PLANE_M)
    chosen = _pick_backend(backend, gaussians)
    target = gaussians.device
    if chosen == "torch":
        from services.renderer import _torch_raster as impl
    elif chosen == "numba":
        from services.renderer import _numba_raster as impl

        if target.type != "cpu":  # only reachable through 'auto' without gsplat
            gaussians = gaussians.to("cpu")
    else:
        from services.renderer import _gsplat_raster as impl
    if chosen == "numba":
        rgb, alpha, depth, stats = impl.rasterize(
            gaussians, camera, bg, degree, images_only, near
        )
    else:
        if near > rules.NEAR_PLANE_M:
            gaussians = subset(gaussians, _camera_z(gaussians, camera) > near)
        rgb, alpha, depth, stats = impl.rasterize(gaussians, camera, bg, degree)
    dtype = gaussians.dtype
    rgb, alpha, depth = (t.to(device=target, dtype=dtype) for t in (rgb, alpha, depth))
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth, stats=RenderStats(**stats))
