"""Pure-torch reference rasteriser: EWA projection, SH colour, 16x16 tiles, depth-sorted
front-to-back alpha blending. Differentiable by autograd; the ground truth for the fast
backends, slow by design."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.checkpoint import checkpoint

from services.renderer import _rules as rules
from services.renderer.camera import Camera
from services.renderer.gaussians import GaussianSet, quaternion_to_matrix, sh_basis


def project(g: GaussianSet, camera: Camera, sh_degree: int) -> dict[str, torch.Tensor]:
    """Per-Gaussian screen-space quantities for the Gaussians in front of the near plane.

    Returns ids (M,) into g, uv (M, 2) pixels, conic (M, 3) = (A, B, C) of the inverse 2D
    covariance (q = A dx^2 + 2 B dx dy + C dy^2), cov2d (M, 3) = (a, b, c), opacity (M,),
    colour (M, 3) and depth (M,) camera-frame z in meters.
    """
    dtype, device = g.dtype, g.device
    cam_from_world = torch.as_tensor(camera.camera_from_world, dtype=dtype, device=device)
    rot_w, trans_w = cam_from_world[:3, :3], cam_from_world[:3, 3]
    p_all = g.means @ rot_w.T + trans_w
    ids = torch.nonzero(p_all[:, 2].detach() > rules.NEAR_PLANE_M).squeeze(1)
    p = p_all[ids]
    x, y, z = p.unbind(-1)
    u = camera.fx * x / z + camera.cx
    v = camera.fy * y / z + camera.cy

    # EWA: Jacobian of the perspective map at the (field-of-view clamped) centre.
    x_neg, x_pos, y_neg, y_pos = rules.jacobian_limits(camera)
    rx = torch.clamp(x / z, -x_neg, x_pos)
    ry = torch.clamp(y / z, -y_neg, y_pos)
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [camera.fx / z, zeros, -camera.fx * rx / z, zeros, camera.fy / z, -camera.fy * ry / z],
        dim=-1,
    ).reshape(-1, 2, 3)
    r = quaternion_to_matrix(g.rotations[ids])
    m = r * torch.exp(g.log_scales[ids])[:, None, :]
    sigma = m @ m.transpose(1, 2)
    t = jac @ rot_w
    cov = t @ sigma @ t.transpose(1, 2)
    a = cov[:, 0, 0] + rules.LOWPASS_PX2
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + rules.LOWPASS_PX2
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)

    opacity = torch.sigmoid(g.opacity_logits[ids])
    campos = torch.as_tensor(camera.position, dtype=dtype, device=device)
    d = g.means[ids] - campos
    dirs = d / d.norm(dim=-1, keepdim=True)
    k = (sh_degree + 1) ** 2
    raw = 0.5 + torch.einsum("nk,nkc->nc", sh_basis(dirs, sh_degree), g.sh[ids, :k])
    colour = torch.clamp(raw, min=0.0)
    return {
        "ids": ids,
        "uv": torch.stack([u, v], dim=-1),
        "conic": conic,
        "cov2d": torch.stack([a, b, c], dim=-1),
        "opacity": opacity,
        "colour": colour,
        "depth": z,
    }


def pixel_boxes(
    uv: np.ndarray, cov2d: np.ndarray, opacity: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive pixel boxes (M, 4) = (x0, x1, y0, y1) holding every pixel a Gaussian can
    reach (the exact axis extents of its cut-off ellipse), and a mask of non-empty ones."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q_cut = np.minimum(rules.SIGMA_CUT_SQ, 2.0 * np.log(opacity / rules.ALPHA_MIN))
    alive = opacity > rules.ALPHA_MIN
    q_cut = np.where(alive, q_cut, 0.0)
    half_x = np.sqrt(q_cut * cov2d[:, 0]) + rules.BOX_MARGIN_PX
    half_y = np.sqrt(q_cut * cov2d[:, 2]) + rules.BOX_MARGIN_PX
    # Clip before the int cast so huge far-off extents cannot overflow.
    box = np.stack(
        [
            np.clip(np.ceil(uv[:, 0] - half_x), 0, width),
            np.clip(np.floor(uv[:, 0] + half_x), -1, width - 1),
            np.clip(np.ceil(uv[:, 1] - half_y), 0, height),
            np.clip(np.floor(uv[:, 1] + half_y), -1, height - 1),
        ],
        axis=1,
    ).astype(np.int64)
    ok = alive & (box[:, 0] <= box[:, 1]) & (box[:, 2] <= box[:, 3]) & np.isfinite(uv).all(1)
    return box, ok


def bin_tiles(box: np.ndarray, order: np.ndarray, tiles_x: int, n_tiles: int):
    """Tile lists in depth order: (tile_start (n_tiles + 1,), entries (P,) indices into the
    projected arrays) for Gaussians visited in `order` (front to back)."""
    b = box[order] // rules.TILE
    w = b[:, 1] - b[:, 0] + 1
    h = b[:, 3] - b[:, 2] + 1
    counts = w * h
    rank = np.repeat(np.arange(len(order)), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    tx = b[rank, 0] + offset % w[rank]
    ty = b[rank, 2] + offset // w[rank]
    tile = ty * tiles_x + tx
    sort = np.argsort(tile, kind="stable")  # stable: keeps depth order inside each tile
    tile_start = np.searchsorted(tile[sort], np.arange(n_tiles + 1))
    return tile_start, order[rank[sort]]


def composite_tile(
    pix: torch.Tensor,
    uv: torch.Tensor,
    conic: torch.Tensor,
    opacity: torch.Tensor,
    colour: torch.Tensor,
    depth: torch.Tensor,
    background: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Blend M depth-sorted Gaussians over P pixel centres (P, 2): returns rgb (P, 3),
    transmittance (P,), weighted depth sum (P,) and contributions per pixel (P,)."""
    dx = uv[None, :, 0] - pix[:, 0:1]
    dy = uv[None, :, 1] - pix[:, 1:2]
    q = conic[:, 0] * dx * dx + 2.0 * conic[:, 1] * dx * dy + conic[:, 2] * dy * dy
    alpha = torch.clamp(opacity * torch.exp(-0.5 * q), max=rules.ALPHA_MAX)
    valid = (q <= rules.SIGMA_CUT_SQ) & (alpha >= rules.ALPHA_MIN)
    alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
    # A pixel stops at the first Gaussian that would take it below the minimum
    # transmittance (that one is not blended); since transmittance only falls, the
    # blended set is a prefix of each pixel's list.
    with torch.no_grad():
        keep = torch.cumprod(1.0 - alpha, dim=1) >= rules.TRANSMITTANCE_MIN
    alpha = alpha * keep
    trans = torch.cumprod(1.0 - alpha, dim=1)
    before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
    weight = alpha * before
    t_final = trans[:, -1]
    rgb = weight @ colour + t_final[:, None] * background
    return rgb, t_final, weight @ depth, (alpha > 0).sum(dim=1)


def rasterize(
    g: GaussianSet, camera: Camera, background: tuple[float, float, float], sh_degree: int
):
    """Render with the reference: (rgb (H, W, 3), alpha (H, W), depth (H, W), stats)."""
    dtype, device = g.dtype, g.device
    width, height = camera.width, camera.height
    proj = project(g, camera, sh_degree)
    box, ok = pixel_boxes(
        proj["uv"].detach().cpu().double().numpy(),
        proj["cov2d"].detach().cpu().double().numpy(),
        proj["opacity"].detach().cpu().double().numpy(),
        width,
        height,
    )
    depth_np = proj["depth"].detach().cpu().numpy()
    visible = np.nonzero(ok)[0]
    order = visible[np.argsort(depth_np[visible], kind="stable")]
    tiles_x, tiles_y = math.ceil(width / rules.TILE), math.ceil(height / rules.TILE)
    tile_start, entries = bin_tiles(box, order, tiles_x, tiles_x * tiles_y)

    bg = torch.as_tensor(background, dtype=dtype, device=device)
    rgb = bg.expand(height * width, 3).clone()
    trans = torch.ones(height * width, dtype=dtype, device=device)
    depth_sum = torch.zeros(height * width, dtype=dtype, device=device)
    contributions = 0
    entries_t = torch.as_tensor(entries, device=device)
    use_checkpoint = torch.is_grad_enabled() and any(t.requires_grad for t in g.tensors())
    pieces: list[tuple[torch.Tensor, ...]] = []
    for tile in range(tiles_x * tiles_y):
        lo, hi = int(tile_start[tile]), int(tile_start[tile + 1])
        if lo == hi:
            continue
        ty, tx = divmod(tile, tiles_x)
        xs = torch.arange(tx * rules.TILE, min((tx + 1) * rules.TILE, width), device=device)
        ys = torch.arange(ty * rules.TILE, min((ty + 1) * rules.TILE, height), device=device)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        flat = (gy * width + gx).reshape(-1)
        pix = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1).to(dtype)
        sel = entries_t[lo:hi]
        args = (
            pix,
            proj["uv"][sel],
            proj["conic"][sel],
            proj["opacity"][sel],
            proj["colour"][sel],
            proj["depth"][sel],
            bg,
        )
        # Checkpointing keeps autograd memory to one tile's (P, M) matrices at a time.
        if use_checkpoint:
            out = checkpoint(composite_tile, *args, use_reentrant=False)
        else:
            out = composite_tile(*args)
        pieces.append((flat, *out))
    if pieces:
        flat = torch.cat([p[0] for p in pieces])
        rgb = rgb.index_copy(0, flat, torch.cat([p[1] for p in pieces]))
        trans = trans.index_copy(0, flat, torch.cat([p[2] for p in pieces]))
        depth_sum = depth_sum.index_copy(0, flat, torch.cat([p[3] for p in pieces]))
        contributions = int(sum(int(p[4].sum()) for p in pieces))
    alpha = 1.0 - trans
    safe = torch.where(alpha > 0, alpha, torch.ones_like(alpha))
    depth = torch.where(alpha > 0, depth_sum / safe, torch.zeros_like(depth_sum))
    stats = {
        "visible": len(order),
        "tile_pairs": len(entries),
        "blended_per_pixel": contributions / (width * height),
    }
    return (
        rgb.reshape(height, width, 3),
        alpha.reshape(height, width),
        depth.reshape(height, width),
        stats,
    )
