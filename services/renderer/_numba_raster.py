"""Fast CPU backend: runs the numba kernels for the forward pass and exposes their
hand-written backward as a torch.autograd.Function, so training can call loss.backward()."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch

from services.renderer import _numba_kernels as kernels
from services.renderer import _rules as rules
from services.renderer.camera import Camera
from services.renderer.gaussians import GaussianSet


@dataclass(frozen=True)
class _View:
    """Camera and blending settings in the flat form the kernels take."""

    view: np.ndarray  # (3, 4) camera_from_world rows
    campos: np.ndarray  # (3,) camera centre, world meters
    intr: np.ndarray  # (fx, fy, cx, cy)
    lims: np.ndarray  # Jacobian clamp limits, see rules.jacobian_limits
    width: int
    height: int
    background: np.ndarray  # (3,)
    n_coeffs: int
    near: float = rules.NEAR_PLANE_M  # Gaussians at or nearer than this camera z are culled

    @classmethod
    def of(
        cls, camera: Camera, background, sh_degree: int, near: float = rules.NEAR_PLANE_M
    ) -> _View:
        return cls(
            view=np.ascontiguousarray(camera.camera_from_world[:3]),
            campos=camera.position,
            intr=np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float64),
            lims=np.array(rules.jacobian_limits(camera), dtype=np.float64),
            width=camera.width,
            height=camera.height,
            background=np.asarray(background, dtype=np.float64),
            n_coeffs=(sh_degree + 1) ** 2,
            near=max(float(near), rules.NEAR_PLANE_M),
        )

    @property
    def tiles_x(self) -> int:
        return math.ceil(self.width / rules.TILE)

    @property
    def n_tiles(self) -> int:
        return self.tiles_x * math.ceil(self.height / rules.TILE)


@dataclass
class _ForwardState:
    """What the backward pass replays: visible Gaussians in depth order, render records and
    boxes, tile lists, and per pixel the final transmittance and last blended position."""

    order: np.ndarray
    record: np.ndarray
    box: np.ndarray
    tile_start: np.ndarray
    pair_gauss: np.ndarray
    trans: np.ndarray
    last: np.ndarray


def _arrays(tensors: tuple[torch.Tensor, ...]) -> tuple[np.ndarray, ...]:
    return tuple(t.detach().contiguous().numpy() for t in tensors)


def _project_and_bin(arrays: tuple[np.ndarray, ...], view: _View):
    """Render records and pixel boxes of every Gaussian, the visible ones in depth order and
    their per-tile lists: (order, record, box, tile_start, pair_gauss)."""
    means, log_scales, quats, logits, sh = arrays
    n = means.shape[0]
    record = np.empty((n, kernels.RECORD_WIDTH))
    box = np.empty((n, 4), np.int32)
    ok = np.zeros(n, np.bool_)
    if n:
        kernels.project_gaussians(
            means, log_scales, quats, logits, sh, view.n_coeffs, view.view, view.campos,
            view.intr, view.lims, view.width, view.height, view.near, record, box, ok,
        )  # fmt: skip
    visible = np.flatnonzero(ok)
    depth = record[visible, kernels.P_Z]
    # numpy's quicksort is ~6x faster than its stable sort; ties (common with float32
    # inputs) are then put back in index order, as the reference's stable sort has them.
    sort = np.argsort(depth, kind="quicksort")
    order = visible[sort]
    kernels.order_ties_by_index(depth[sort], order)
    tile_start, pair_gauss = kernels.bin_tiles(order, box, view.tiles_x, view.n_tiles)
    return order, record, box, tile_start, pair_gauss


def _stats(order: np.ndarray, pair_gauss: np.ndarray, count: np.ndarray) -> dict:
    return {
        "visible": len(order),
        "tile_pairs": len(pair_gauss),
        "blended_per_pixel": float(count.mean()),
    }


def _forward(arrays: tuple[np.ndarray, ...], view: _View):
    order, record, box, tile_start, pair_gauss = _project_and_bin(arrays, view)
    h, w = view.height, view.width
    rgb = np.empty((h, w, 3), np.float32)
    trans = np.empty((h, w))
    depth_img = np.empty((h, w), np.float32)
    last = np.empty((h, w), np.int32)
    count = np.empty((h, w), np.int32)
    # Tiles differ a lot in work; hand them out one at a time instead of in equal blocks.
    with numba.parallel_chunksize(1):
        kernels.blend_forward(
            tile_start, pair_gauss, record, box, w, h, view.tiles_x, view.background,
            kernels.EXP_TABLE, rgb, trans, depth_img, last, count,
        )  # fmt: skip
    state = _ForwardState(order, record, box, tile_start, pair_gauss, trans, last)
    stats = _stats(order, pair_gauss, count)
    return rgb, (1.0 - trans).astype(np.float32), depth_img, state, stats


def _forward_image(arrays: tuple[np.ndarray, ...], view: _View):
    """`_forward` for pixels only: projection, sort and binning as there, then the float32
    vectorised blend (`kernels.blend_image`); returns (rgb, alpha, depth, stats)."""
    order, record, box, tile_start, pair_gauss = _project_and_bin(arrays, view)
    h, w = view.height, view.width
    rgb = np.empty((h, w, 3), np.float32)
    trans = np.empty((h, w), np.float32)
    depth_img = np.empty((h, w), np.float32)
    count = np.empty((h, w), np.int32)
    with numba.parallel_chunksize(1):
        kernels.blend_image(
            tile_start, pair_gauss, record, box, w, h, view.tiles_x, view.background,
            rgb, trans, depth_img, count,
        )  # fmt: skip
    stats = _stats(order, pair_gauss, count)
    return rgb, 1.0 - trans, depth_img, stats


def _backward(arrays, view: _View, state: _ForwardState, grad_rgb, grad_alpha):
    means, log_scales, quats, logits, sh = arrays
    pair_grad = np.zeros((len(state.pair_gauss), kernels.GRAD_WIDTH))
    with numba.parallel_chunksize(1):
        kernels.blend_backward(
            state.tile_start, state.pair_gauss, state.record, state.box, view.width,
            view.height, view.tiles_x, view.background, kernels.EXP_TABLE, state.trans,
            state.last, grad_rgb, grad_alpha, pair_grad,
        )  # fmt: skip
    screen_grad = kernels.reduce_pair_grads(state.pair_gauss, pair_grad, len(means))
    grads = [np.zeros(a.shape, np.float32) for a in arrays]
    if len(state.order):
        kernels.project_backward(
            state.order, screen_grad, means, log_scales, quats, logits, sh, view.n_coeffs,
            view.view, view.campos, view.intr, view.lims, *grads,
        )  # fmt: skip
    return grads


class _NumbaRasterize(torch.autograd.Function):
    """rgb, alpha, depth = f(means, log_scales, rotations, opacity_logits, sh); gradients
    flow from rgb and alpha (depth is returned without a gradient). The forward statistics
    come back through `stats_box`, a dict the caller passes in."""

    @staticmethod
    def forward(ctx, means, log_scales, rotations, opacity_logits, sh, view: _View, stats_box):
        arrays = _arrays((means, log_scales, rotations, opacity_logits, sh))
        rgb, alpha, depth, state, stats = _forward(arrays, view)
        stats_box.update(stats)
        ctx.view = view
        ctx.state = state
        ctx.save_for_backward(means, log_scales, rotations, opacity_logits, sh)
        depth_t = torch.from_numpy(depth)
        ctx.mark_non_differentiable(depth_t)
        return torch.from_numpy(rgb), torch.from_numpy(alpha), depth_t

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha, _grad_depth):
        view, state = ctx.view, ctx.state
        h, w = view.height, view.width
        g_rgb = np.zeros((h, w, 3)) if grad_rgb is None else grad_rgb.double().contiguous().numpy()
        g_alpha = (
            np.zeros((h, w)) if grad_alpha is None else grad_alpha.double().contiguous().numpy()
        )
        grads = _backward(_arrays(ctx.saved_tensors), view, state, g_rgb, g_alpha)
        out = [
            torch.from_numpy(g) if need else None
            for g, need in zip(grads, ctx.needs_input_grad[:5], strict=True)
        ]
        return (*out, None, None)


def rasterize(
    g: GaussianSet,
    camera: Camera,
    background: tuple[float, float, float],
    sh_degree: int,
    images_only: bool = False,
    near_m: float = rules.NEAR_PLANE_M,
):
    """Render on the CPU with the numba kernels: (rgb, alpha, depth, stats) as float32
    tensors of shape (H, W, 3), (H, W), (H, W); differentiable w.r.t. every parameter
    (images_only: no gradient, blended in float32 by the vectorised kernel); Gaussians at
    or nearer than near_m (camera z) are culled in the projection."""
    tensors = tuple(t.float() for t in g.tensors())  # kernels read float32 inputs
    view = _View.of(camera, background, sh_degree, near_m)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        stats: dict = {}
        rgb, alpha, depth = _NumbaRasterize.apply(*tensors, view, stats)
        return rgb, alpha, depth, stats
    if images_only:
        rgb, alpha, depth, stats = _forward_image(_arrays(tensors), view)
        return torch.from_numpy(rgb), torch.from_numpy(alpha), torch.from_numpy(depth), stats
    rgb, alpha, depth, _, stats = _forward(_arrays(tensors), view)
    return torch.from_numpy(rgb), torch.from_numpy(alpha), torch.from_numpy(depth), stats
