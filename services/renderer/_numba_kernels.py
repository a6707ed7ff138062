"""Compiled (numba) kernels of the fast CPU rasteriser: per-Gaussian projection and its
hand-written gradient, depth-ordered tile binning, and the per-tile forward and backward
blending loops. Same rules as the torch reference (`_torch_raster`), float64 inside."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from services.renderer import _rules as rules
from services.renderer.gaussians import SH_C0, SH_C1, SH_C2, SH_C3

LOWPASS = rules.LOWPASS_PX2
CUT_SQ = rules.SIGMA_CUT_SQ
ALPHA_MAX = rules.ALPHA_MAX
ALPHA_MIN = rules.ALPHA_MIN
T_MIN = rules.TRANSMITTANCE_MIN
TILE = rules.TILE
MARGIN = rules.BOX_MARGIN_PX
C10 = SH_C1
C20, C21, C22, C23, C24 = SH_C2
C30, C31, C32, C33, C34, C35, C36 = SH_C3
CHUNK = 256  # Gaussians per parallel work item (amortises scratch allocation)
# Floating-point licences for the hot loops: contraction (FMA), reciprocal and reassociation,
# but no finite-math assumptions, so comparisons behave exactly as written.
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}
# exp(-q/2) on [0, CUT_SQ] from a linearly interpolated table: libm's exp was half of the
# blending time; the table's relative error is below 7e-7 (float32 output rounds at 6e-8
# relative, and the gradient check tolerance is 1e-3).
EXP_TABLE_SIZE = 2048
EXP_TABLE_INV_STEP = EXP_TABLE_SIZE / CUT_SQ
EXP_TABLE = np.exp(-0.5 * np.arange(EXP_TABLE_SIZE + 2) * (CUT_SQ / EXP_TABLE_SIZE))

# Per-Gaussian render record (row i = Gaussian i): pixel centre, conic, opacity, colour,
# camera z, cut-off Mahalanobis distance squared.
P_U, P_V, P_A, P_B, P_C, P_OP, P_R, P_G, P_BL, P_Z, P_QCUT = range(11)
RECORD_WIDTH = 11
GATHER = 32  # records gathered per batch by the blending loops
# Per-(tile, Gaussian) gradient record written by the backward blend.
G_U, G_V, G_A, G_B, G_C, G_OP, G_R, G_G, G_BL = range(9)
GRAD_WIDTH = 9


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _sh_basis(x, y, z, n_coeffs, out):
    out[0] = SH_C0
    if n_coeffs > 1:
        out[1] = -C10 * y
        out[2] = C10 * z
        out[3] = -C10 * x
    if n_coeffs > 4:
        xx, yy, zz = x * x, y * y, z * z
        out[4] = C20 * x * y
        out[5] = C21 * y * z
        out[6] = C22 * (2.0 * zz - xx - yy)
        out[7] = C23 * x * z
        out[8] = C24 * (xx - yy)
    if n_coeffs > 9:
        out[9] = C30 * y * (3.0 * xx - yy)
        out[10] = C31 * x * y * z
        out[11] = C32 * y * (4.0 * zz - xx - yy)
        out[12] = C33 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
        out[13] = C34 * x * (4.0 * zz - xx - yy)
        out[14] = C35 * z * (xx - yy)
        out[15] = C36 * x * (xx - 3.0 * yy)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _sh_basis_grad(x, y, z, n_coeffs, gx, gy, gz):
    """d basis_k / d(x, y, z) of the polynomial basis (direction components independent)."""
    gx[0] = 0.0
    gy[0] = 0.0
    gz[0] = 0.0
    if n_coeffs > 1:
        gx[1], gy[1], gz[1] = 0.0, -C10, 0.0
        gx[2], gy[2], gz[2] = 0.0, 0.0, C10
        gx[3], gy[3], gz[3] = -C10, 0.0, 0.0
    if n_coeffs > 4:
        xx, yy, zz = x * x, y * y, z * z
        gx[4], gy[4], gz[4] = C20 * y, C20 * x, 0.0
        gx[5], gy[5], gz[5] = 0.0, C21 * z, C21 * y
        gx[6], gy[6], gz[6] = -2.0 * C22 * x, -2.0 * C22 * y, 4.0 * C22 * z
        gx[7], gy[7], gz[7] = C23 * z, 0.0, C23 * x
        gx[8], gy[8], gz[8] = 2.0 * C24 * x, -2.0 * C24 * y, 0.0
    if n_coeffs > 9:
        gx[9], gy[9], gz[9] = 6.0 * C30 * x * y, C30 * (3.0 * xx - 3.0 * yy), 0.0
        gx[10], gy[10], gz[10] = C31 * y * z, C31 * x * z, C31 * x * y
        gx[11] = -2.0 * C32 * x * y
        gy[11] = C32 * (4.0 * zz - xx - 3.0 * yy)
        gz[11] = 8.0 * C32 * y * z
        gx[12] = -6.0 * C33 * x * z
        gy[12] = -6.0 * C33 * y * z
        gz[12] = C33 * (6.0 * zz - 3.0 * xx - 3.0 * yy)
        gx[13] = C34 * (4.0 * zz - 3.0 * xx - yy)
        gy[13] = -2.0 * C34 * x * y
        gz[13] = 8.0 * C34 * x * z
        gx[14], gy[14], gz[14] = 2.0 * C35 * x * z, -2.0 * C35 * y * z, C35 * (xx - yy)
        gx[15], gy[15], gz[15] = C36 * (3.0 * xx - 3.0 * yy), -6.0 * C36 * x * y, 0.0


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _rotation(qw, qx, qy, qz, rot):
    """Unit-normalise a wxyz quaternion into rot (3, 3); returns the normalised quaternion
    and the input norm."""
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    norm = max(norm, 1e-12)
    w, x, y, z = qw / norm, qx / norm, qy / norm, qz / norm
    rot[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    rot[0, 1] = 2.0 * (x * y - w * z)
    rot[0, 2] = 2.0 * (x * z + w * y)
    rot[1, 0] = 2.0 * (x * y + w * z)
    rot[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    rot[1, 2] = 2.0 * (y * z - w * x)
    rot[2, 0] = 2.0 * (x * z - w * y)
    rot[2, 1] = 2.0 * (y * z + w * x)
    rot[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return w, x, y, z, norm


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _covariance_terms(i, means, log_scales, quats, view, intr, lims, rot, mmat, sigma, tmat):
    """Camera point, Jacobian rows T = J W and 3D covariance of Gaussian i; fills rot (R),
    mmat (R S), sigma (R S S^T R^T), tmat (J W). Returns (X, Y, Z, rx, ry, x_in, y_in, quat)."""
    mx, my, mz = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
    px = view[0, 0] * mx + view[0, 1] * my + view[0, 2] * mz + view[0, 3]
    py = view[1, 0] * mx + view[1, 1] * my + view[1, 2] * mz + view[1, 3]
    pz = view[2, 0] * mx + view[2, 1] * my + view[2, 2] * mz + view[2, 3]
    fx, fy = intr[0], intr[1]
    inv_z = 1.0 / pz
    rx = px * inv_z
    x_in = True
    if rx < -lims[0]:
        rx = -lims[0]
        x_in = False
    elif rx > lims[1]:
        rx = lims[1]
        x_in = False
    ry = py * inv_z
    y_in = True
    if ry < -lims[2]:
        ry = -lims[2]
        y_in = False
    elif ry > lims[3]:
        ry = lims[3]
        y_in = False
    j00 = fx * inv_z
    j02 = -fx * rx * inv_z
    j11 = fy * inv_z
    j12 = -fy * ry * inv_z
    for k in range(3):
        tmat[0, k] = j00 * view[0, k] + j02 * view[2, k]
        tmat[1, k] = j11 * view[1, k] + j12 * view[2, k]
    w, x, y, z, norm = _rotation(
        np.float64(quats[i, 0]),
        np.float64(quats[i, 1]),
        np.float64(quats[i, 2]),
        np.float64(quats[i, 3]),
        rot,
    )
    for c in range(3):
        s = math.exp(np.float64(log_scales[i, c]))
        for r in range(3):
            mmat[r, c] = rot[r, c] * s
    for r in range(3):
        for c in range(r, 3):
            acc = mmat[r, 0] * mmat[c, 0] + mmat[r, 1] * mmat[c, 1] + mmat[r, 2] * mmat[c, 2]
            sigma[r, c] = acc
            sigma[c, r] = acc
    return px, py, pz, rx, ry, x_in, y_in, w, x, y, z, norm


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _cov2d(tmat, sigma):
    a = 0.0
    b = 0.0
    c = 0.0
    for r in range(3):
        for k in range(3):
            s = sigma[r, k]
            a += tmat[0, r] * s * tmat[0, k]
            b += tmat[0, r] * s * tmat[1, k]
            c += tmat[1, r] * s * tmat[1, k]
    return a + LOWPASS, b, c + LOWPASS


@njit(parallel=True, cache=True, fastmath=FAST, error_model="numpy")
def project_gaussians(
    means, log_scales, quats, logits, sh, n_coeffs, view, campos, intr, lims, width, height,
    near, record, box, ok,
):  # fmt: skip
    """Fill each Gaussian's render record (see `_torch_raster.project`) and inclusive pixel
    box (x0, x1, y0, y1); ok[i] says whether Gaussian i is beyond the near plane (camera z
    > near, at least rules.NEAR_PLANE_M), alive and overlaps the image."""
    n = means.shape[0]
    n_chunks = (n + CHUNK - 1) // CHUNK
    for chunk in prange(n_chunks):
        rot = np.empty((3, 3))
        mmat = np.empty((3, 3))
        sigma = np.empty((3, 3))
        tmat = np.empty((2, 3))
        basis = np.empty(16)
        for i in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            ok[i] = False
            pz = (
                view[2, 0] * means[i, 0] + view[2, 1] * means[i, 1] + view[2, 2] * means[i, 2]
                + view[2, 3]
            )  # fmt: skip
            if not pz > near:
                continue
            px, py, pz, _, _, _, _, _, _, _, _, _ = _covariance_terms(
                i, means, log_scales, quats, view, intr, lims, rot, mmat, sigma, tmat
            )
            a, b, c = _cov2d(tmat, sigma)
            det = a * c - b * b
            if not det > 0.0:
                continue
            u = intr[0] * px / pz + intr[2]
            v = intr[1] * py / pz + intr[3]
            op = 1.0 / (1.0 + math.exp(-np.float64(logits[i])))
            if not op > ALPHA_MIN:
                continue
            q_cut = min(CUT_SQ, 2.0 * math.log(op / ALPHA_MIN))
            half_x = math.sqrt(q_cut * a) + MARGIN
            half_y = math.sqrt(q_cut * c) + MARGIN
            if not (math.isfinite(u) and math.isfinite(v)):
                continue
            # clamp before rounding so far-off extents never overflow the int conversion
            x0 = math.ceil(min(max(u - half_x, 0.0), width))
            x1 = math.floor(min(max(u + half_x, -1.0), width - 1.0))
            y0 = math.ceil(min(max(v - half_y, 0.0), height))
            y1 = math.floor(min(max(v + half_y, -1.0), height - 1.0))
            if not (x0 <= x1 and y0 <= y1):
                continue
            record[i, P_U] = u
            record[i, P_V] = v
            record[i, P_A] = c / det
            record[i, P_B] = -b / det
            record[i, P_C] = a / det
            record[i, P_OP] = op
            record[i, P_Z] = pz
            record[i, P_QCUT] = q_cut
            box[i, 0] = x0
            box[i, 1] = x1
            box[i, 2] = y0
            box[i, 3] = y1
            dx = means[i, 0] - campos[0]
            dy = means[i, 1] - campos[1]
            dz = means[i, 2] - campos[2]
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            _sh_basis(dx / dn, dy / dn, dz / dn, n_coeffs, basis)
            for ch in range(3):
                acc = 0.5
                for k in range(n_coeffs):
                    acc += basis[k] * sh[i, k, ch]
                record[i, P_R + ch] = max(acc, 0.0)
            ok[i] = True


@njit(cache=True, fastmath=FAST, error_model="numpy")
def order_ties_by_index(sorted_keys, order):
    """Within runs of equal keys, put `order` (Gaussian indices) in ascending order, which
    turns an unstable depth sort into the stable one the reference uses."""
    n = order.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and sorted_keys[j] == sorted_keys[i]:
            j += 1
        if j - i > 1:
            order[i:j].sort()
        i = j


@njit(cache=True, error_model="numpy")
def bin_tiles(order, box, tiles_x, n_tiles):
    """Counting sort of (tile, Gaussian) pairs by tile; visiting Gaussians front to back
    (`order`) keeps every tile's list depth-sorted. Returns (tile_start (n_tiles + 1,),
    pair_gauss (P,) Gaussian indices)."""
    n = order.shape[0]
    tiles = np.empty((n, 4), np.int64)  # tile rectangles in depth order: one random read each
    tile_start = np.zeros(n_tiles + 1, np.int64)
    for r in range(n):
        i = order[r]
        tiles[r, 0] = box[i, 0] // TILE
        tiles[r, 1] = box[i, 1] // TILE
        tiles[r, 2] = box[i, 2] // TILE
        tiles[r, 3] = box[i, 3] // TILE
        for ty in range(tiles[r, 2], tiles[r, 3] + 1):
            for tx in range(tiles[r, 0], tiles[r, 1] + 1):
                tile_start[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        tile_start[t + 1] += tile_start[t]
    cursor = tile_start[:-1].copy()
    pair_gauss = np.empty(tile_start[n_tiles], np.int32)
    for r in range(n):
        i = order[r]
        for ty in range(tiles[r, 2], tiles[r, 3] + 1):
            for tx in range(tiles[r, 0], tiles[r, 1] + 1):
                t = ty * tiles_x + tx
                pair_gauss[cursor[t]] = i
                cursor[t] += 1
    return tile_start, pair_gauss


@njit(inline="always", cache=True, error_model="numpy")
def _tile_rect(tile, tiles_x, width, height):
    """Inclusive pixel rectangle (x0, y0, x1, y1) of a tile (row-major tile index)."""
    ty = tile // tiles_x
    x0 = (tile - ty * tiles_x) * TILE
    y0 = ty * TILE
    return x0, y0, min(x0 + TILE, width) - 1, min(y0 + TILE, height) - 1


@njit(inline="always", cache=True, error_model="numpy")
def _gather(record, box, pair_gauss, first, count, step, local, local_box):
    """Copy `count` records and boxes of a tile list into the local batch buffers, from pair
    index `first` on, walking by `step` (+1 front to back, -1 back to front). Tile lists jump
    around the depth-sorted records: a batch gathered first keeps many cache misses in flight
    instead of one at a time."""
    for m in range(count):
        i = pair_gauss[first + step * m]
        for f in range(RECORD_WIDTH):
            local[m, f] = record[i, f]
        for f in range(4):
            local_box[m, f] = box[i, f]


@njit(inline="always", cache=True, fastmath=FAST, error_model="numpy")
def _row_span(u, v, ca, cb, cc, q_cut, inv_a, py, gx0, gx1):
    """The columns (xa, xb) of row py inside a Gaussian's cut ellipse (q <= q_cut, widened by
    MARGIN) and within [gx0, gx1]; xa > xb when the row misses it."""
    dy = v - py
    disc = cb * cb * dy * dy - ca * (cc * dy * dy - q_cut)
    if disc < 0.0:
        return 1, 0
    mid = u + cb * dy * inv_a
    half = math.sqrt(disc) * inv_a + MARGIN
    return max(gx0, math.ceil(mid - half)), min(gx1, math.floor(mid + half))


@njit(parallel=True, cache=True, fastmath=FAST, error_model="numpy")
def blend_forward(
    tile_start, pair_gauss, record, box, width, height, tiles_x, background, table,
    out_rgb, out_trans, out_depth, out_last, out_count,
):  # fmt: skip
    """Front-to-back blending per tile, Gaussian-major: each Gaussian visits only the pixels
    of its ellipse inside the tile, skipping rows whose pixels have all terminated.
    Row spans solve a dx^2 + 2 b dy dx + c dy^2 = q_cut for dx = u - px (widened by a
    small margin; the per-pixel tests decide), and exp(-q/2) comes from EXP_TABLE (both
    written inline: numba does not inline small jitted helpers into parallel loops).
    out_last holds, per pixel, the tile-list position of the last blended Gaussian (-1 if
    none), which the backward pass starts from. Each row span's alphas come first from a
    branch-free loop (vectorised; the same arithmetic, so the same values) and the blend then
    runs over them in order."""
    n_tiles = tile_start.shape[0] - 1
    for tile in prange(n_tiles):
        x0, y0, x1, y1 = _tile_rect(tile, tiles_x, width, height)
        tile_w = x1 - x0 + 1
        n_pix = tile_w * (y1 - y0 + 1)
        trans = np.ones(TILE * TILE)  # running transmittance; 0 marks a finished pixel
        t_done = np.ones(TILE * TILE)  # transmittance at which a finished pixel stopped
        acc = np.zeros((TILE * TILE, 4))
        last = np.full(TILE * TILE, -1, np.int32)
        count = np.zeros(TILE * TILE, np.int32)
        row_alive = np.full(TILE, tile_w, np.int64)
        n_done = 0
        start = tile_start[tile]
        end = tile_start[tile + 1]
        local = np.empty((GATHER, RECORD_WIDTH))
        local_box = np.empty((GATHER, 4), np.int64)
        span_alpha = np.empty(TILE)
        for k in range(start, end):
            slot = (k - start) % GATHER
            if slot == 0:
                _gather(record, box, pair_gauss, k, min(GATHER, end - k), 1, local, local_box)
            u = local[slot, P_U]
            v = local[slot, P_V]
            ca = local[slot, P_A]
            cb = local[slot, P_B]
            cc = local[slot, P_C]
            op = local[slot, P_OP]
            col0 = local[slot, P_R]
            col1 = local[slot, P_G]
            col2 = local[slot, P_BL]
            cz = local[slot, P_Z]
            q_cut = local[slot, P_QCUT]
            inv_a = 1.0 / ca
            kl = np.int32(k - start)
            gx0 = max(local_box[slot, 0], x0)
            gx1 = min(local_box[slot, 1], x1)
            for py in range(max(local_box[slot, 2], y0), min(local_box[slot, 3], y1) + 1):
                if row_alive[py - y0] == 0:
                    continue
                xa, xb = _row_span(u, v, ca, cb, cc, q_cut, inv_a, py, gx0, gx1)
                if xa > xb:
                    continue
                dy = v - py
                row = (py - y0) * TILE - x0
                b_dy = 2.0 * cb * dy
                c_dy = cc * dy * dy
                n_span = xb - xa + 1
                # Two passes over the row's span: the alphas first, in a branch-free loop the
                # compiler vectorises (alpha 0 where q > CUT_SQ, which the test below skips as
                # it skips alpha < ALPHA_MIN), then the sequential blend.
                for m in range(n_span):
                    dx = u - (xa + m)
                    q = (ca * dx + b_dy) * dx + c_dy
                    s_q = min(q, CUT_SQ) * EXP_TABLE_INV_STEP
                    j_q = int(s_q)
                    g0 = table[j_q]
                    a_m = min(op * (g0 + (table[j_q + 1] - g0) * (s_q - j_q)), ALPHA_MAX)
                    span_alpha[m] = a_m if q <= CUT_SQ else 0.0
                for m in range(n_span):
                    lp = row + xa + m
                    t = trans[lp]
                    alpha = span_alpha[m]
                    if t <= 0.0 or alpha < ALPHA_MIN:
                        continue
                    t_next = t * (1.0 - alpha)
                    if t_next < T_MIN:
                        trans[lp] = 0.0
                        t_done[lp] = t
                        n_done += 1
                        row_alive[py - y0] -= 1
                        continue
                    w = alpha * t
                    acc[lp, 0] += w * col0
                    acc[lp, 1] += w * col1
                    acc[lp, 2] += w * col2
                    acc[lp, 3] += w * cz
                    trans[lp] = t_next
                    last[lp] = kl
                    count[lp] += 1
            if n_done == n_pix:
                break
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                lp = (py - y0) * TILE + px - x0
                t = trans[lp] if trans[lp] > 0.0 else t_done[lp]
                for ch in range(3):
                    out_rgb[py, px, ch] = acc[lp, ch] + t * background[ch]
                out_trans[py, px] = t
                out_depth[py, px] = acc[lp, 3] / (1.0 - t) if t < 1.0 else 0.0
                out_last[py, px] = last[lp]
                out_count[py, px] = count[lp]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _exp_half_neg32(q):
    """exp(-q/2) in float32 for q in [0, CUT_SQ]: exp(-q/32) from its Taylor series to the
    6th power (remainder below 2e-8 on [0, 0.29]), squared four times (relative error
    below 1e-6), all multiply-adds, so a loop of them vectorises (no table gather, no
    libm call)."""
    z = q * np.float32(1.0 / 32.0)
    e = np.float32(1.0 / 720.0)
    e = e * -z + np.float32(1.0 / 120.0)
    e = e * -z + np.float32(1.0 / 24.0)
    e = e * -z + np.float32(1.0 / 6.0)
    e = e * -z + np.float32(0.5)
    e = e * -z + np.float32(1.0)
    e = e * -z + np.float32(1.0)
    e = e * e
    e = e * e
    e = e * e
    return e * e


@njit(parallel=True, cache=True, fastmath=FAST, error_model="numpy")
def blend_image(
    tile_start, pair_gauss, record, box, width, height, tiles_x, background,
    out_rgb, out_trans, out_depth, out_count,
):  # fmt: skip
    """`blend_forward` for images only (no backward replay): the same rules in float32, each
    row span in one branch-free loop over unsigned indices (selects instead of jumps, exp by
    `_exp_half_neg32`), which the compiler vectorises. Values agree with `blend_forward` to
    float32 rounding (tests/unit/renderer/test_raster.py)."""
    f32 = np.float32
    u64 = np.uint64
    n_tiles = tile_start.shape[0] - 1
    cut = f32(CUT_SQ)
    a_max = f32(ALPHA_MAX)
    a_min = f32(ALPHA_MIN)
    t_min = f32(T_MIN)
    for tile in prange(n_tiles):
        x0, y0, x1, y1 = _tile_rect(tile, tiles_x, width, height)
        tile_w = x1 - x0 + 1
        n_pix = tile_w * (y1 - y0 + 1)
        # running transmittance; a finished pixel keeps its final one negated
        trans = np.ones(TILE * TILE, np.float32)
        acc_r = np.zeros(TILE * TILE, np.float32)
        acc_g = np.zeros(TILE * TILE, np.float32)
        acc_b = np.zeros(TILE * TILE, np.float32)
        acc_z = np.zeros(TILE * TILE, np.float32)
        count = np.zeros(TILE * TILE, np.int32)
        row_alive = np.full(TILE, tile_w, np.int64)
        row_lo = np.empty(TILE, np.int64)  # per row of the tile: the span's first and
        row_hi = np.empty(TILE, np.int64)  # last column (tile coordinates)
        n_done = 0
        for k in range(tile_start[tile], tile_start[tile + 1]):
            i = pair_gauss[k]
            u = record[i, P_U]
            v = record[i, P_V]
            ca = record[i, P_A]
            cb = record[i, P_B]
            cc = record[i, P_C]
            op = f32(record[i, P_OP])
            col0 = f32(record[i, P_R])
            col1 = f32(record[i, P_G])
            col2 = f32(record[i, P_BL])
            cz = f32(record[i, P_Z])
            ca32 = f32(ca)
            q_cut = record[i, P_QCUT]
            inv_a = 1.0 / ca
            gx0 = max(box[i, 0], x0)
            gx1 = min(box[i, 1], x1)
            ya = max(box[i, 2], y0) - y0
            yb = min(box[i, 3], y1) - y0
            # Every row's span first, in one fixed-width loop (vectorised: sqrt, rounding);
            # rows outside the box or missing the ellipse get an empty span (lo > hi).
            for r in range(TILE):
                dy = v - (y0 + r)
                disc = cb * cb * dy * dy - ca * (cc * dy * dy - q_cut)
                mid = u + cb * dy * inv_a
                half = math.sqrt(max(disc, 0.0)) * inv_a + MARGIN
                keep = (r >= ya) & (r <= yb) & (disc >= 0.0)
                row_lo[r] = max(gx0, math.ceil(mid - half)) - x0 if keep else TILE
                row_hi[r] = min(gx1, math.floor(mid + half)) - x0 if keep else -1
            for py in range(ya + y0, yb + y0 + 1):
                lo = row_lo[py - y0]
                hi = row_hi[py - y0]
                if hi < lo or row_alive[py - y0] == 0:
                    continue
                # The whole tile row in fixed-width lanes masked to the span: a constant
                # trip count vectorises without a scalar remainder (spans average ~13 px).
                dy = v - py
                base = u64((py - y0) * TILE)
                dx0 = f32(u - x0)
                b_dy = f32(2.0 * cb * dy)
                c_dy = f32(cc * dy * dy)
                n_fin = 0
                for m in range(TILE):
                    lp = base + u64(m)
                    dx = dx0 - f32(m)
                    q = (ca32 * dx + b_dy) * dx + c_dy
                    alpha = min(op * _exp_half_neg32(min(max(q, f32(0.0)), cut)), a_max)
                    t = trans[lp]
                    in_span = (m >= lo) & (m <= hi)
                    valid = in_span & (q <= cut) & (alpha >= a_min) & (t > f32(0.0))
                    t_next = t * (f32(1.0) - alpha)
                    fin = valid & (t_next < t_min)  # stops unblended (3DGS)
                    blend = valid & (t_next >= t_min)
                    w = alpha * t if blend else f32(0.0)
                    acc_r[lp] += w * col0
                    acc_g[lp] += w * col1
                    acc_b[lp] += w * col2
                    acc_z[lp] += w * cz
                    trans[lp] = -t if fin else (t_next if blend else t)
                    count[lp] += np.int32(blend)
                    n_fin += np.int64(fin)
                n_done += n_fin
                row_alive[py - y0] -= n_fin
            if n_done == n_pix:
                break
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                lp = (py - y0) * TILE + px - x0
                t = np.float64(abs(trans[lp]))
                out_rgb[py, px, 0] = acc_r[lp] + t * background[0]
                out_rgb[py, px, 1] = acc_g[lp] + t * background[1]
                out_rgb[py, px, 2] = acc_b[lp] + t * background[2]
                out_trans[py, px] = t
                out_depth[py, px] = acc_z[lp] / (1.0 - t) if t < 1.0 else 0.0
                out_count[py, px] = count[lp]


@njit(parallel=True, cache=True, fastmath=FAST, error_model="numpy")
def blend_backward(
    tile_start, pair_gauss, record, box, width, height, tiles_x, background, table,
    trans_final, last_index, grad_rgb, grad_alpha, pair_grad,
):  # fmt: skip
    """Back-to-front replay of `blend_forward` per tile. Writes, per (tile, Gaussian) pair,
    dL/d(u, v, conic A, B, C, opacity, colour rgb) into pair_grad (one row per pair, so
    tiles never write the same memory)."""
    n_tiles = tile_start.shape[0] - 1
    for tile in prange(n_tiles):
        x0, y0, x1, y1 = _tile_rect(tile, tiles_x, width, height)
        trans = np.ones(TILE * TILE)
        t_fin = np.ones(TILE * TILE)
        behind = np.zeros((TILE * TILE, 3))  # colour blended behind the current Gaussian
        g_pix = np.zeros((TILE * TILE, 4))  # dL/drgb, dL/dalpha
        last = np.full(TILE * TILE, -1, np.int32)
        max_last = -1
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                lp = (py - y0) * TILE + px - x0
                trans[lp] = trans_final[py, px]
                t_fin[lp] = trans_final[py, px]
                for ch in range(3):
                    g_pix[lp, ch] = grad_rgb[py, px, ch]
                g_pix[lp, 3] = grad_alpha[py, px]
                last[lp] = last_index[py, px]
                max_last = max(max_last, last_index[py, px])
        start = tile_start[tile]
        local = np.empty((GATHER, RECORD_WIDTH))
        local_box = np.empty((GATHER, 4), np.int64)
        for kl in range(max_last, -1, -1):
            k = start + kl
            slot = (max_last - kl) % GATHER
            if slot == 0:  # gather the next batch, walking the list backwards
                _gather(record, box, pair_gauss, k, min(GATHER, kl + 1), -1, local, local_box)
            u = local[slot, P_U]
            v = local[slot, P_V]
            ca = local[slot, P_A]
            cb = local[slot, P_B]
            cc = local[slot, P_C]
            op = local[slot, P_OP]
            col0 = local[slot, P_R]
            col1 = local[slot, P_G]
            col2 = local[slot, P_BL]
            q_cut = local[slot, P_QCUT]
            inv_a = 1.0 / ca
            gu = gv = ga = gb = gc = gop = gr = gg = gbl = 0.0
            gx0 = max(local_box[slot, 0], x0)
            gx1 = min(local_box[slot, 1], x1)
            for py in range(max(local_box[slot, 2], y0), min(local_box[slot, 3], y1) + 1):
                xa, xb = _row_span(u, v, ca, cb, cc, q_cut, inv_a, py, gx0, gx1)
                if xa > xb:
                    continue
                dy = v - py
                row = (py - y0) * TILE - x0
                b_dy = 2.0 * cb * dy
                c_dy = cc * dy * dy
                for px in range(xa, xb + 1):
                    lp = row + px
                    if kl > last[lp]:
                        continue
                    dx = u - px
                    q = (ca * dx + b_dy) * dx + c_dy
                    if q > CUT_SQ:
                        continue
                    s_q = q * EXP_TABLE_INV_STEP
                    j_q = int(s_q)
                    g0 = table[j_q]
                    gauss = g0 + (table[j_q + 1] - g0) * (s_q - j_q)
                    raw = op * gauss
                    alpha = min(raw, ALPHA_MAX)
                    if alpha < ALPHA_MIN:
                        continue
                    inv_one_minus = 1.0 / (1.0 - alpha)
                    t_before = trans[lp] * inv_one_minus
                    w = alpha * t_before
                    d0 = g_pix[lp, 0]
                    d1 = g_pix[lp, 1]
                    d2 = g_pix[lp, 2]
                    gr += w * d0
                    gg += w * d1
                    gbl += w * d2
                    tf = t_fin[lp]
                    # C = sum_i c_i a_i T_i + T_N bg; A = 1 - T_N:
                    # dC/da_i = c_i T_i - (behind_i + T_N bg) / (1 - a_i), dA/da_i = T_N / (1 - a_i)
                    g_alpha = (
                        d0 * col0 * t_before
                        + d1 * col1 * t_before
                        + d2 * col2 * t_before
                        - (
                            d0 * (behind[lp, 0] + tf * background[0])
                            + d1 * (behind[lp, 1] + tf * background[1])
                            + d2 * (behind[lp, 2] + tf * background[2])
                            - g_pix[lp, 3] * tf
                        )
                        * inv_one_minus
                    )
                    behind[lp, 0] += w * col0
                    behind[lp, 1] += w * col1
                    behind[lp, 2] += w * col2
                    trans[lp] = t_before
                    if raw > ALPHA_MAX:
                        continue  # clamped: alpha does not depend on the parameters here
                    gop += gauss * g_alpha
                    g_q = -0.5 * raw * g_alpha
                    gu += g_q * 2.0 * (ca * dx + cb * dy)
                    gv += g_q * 2.0 * (cc * dy + cb * dx)
                    ga += g_q * dx * dx
                    gb += g_q * 2.0 * dx * dy
                    gc += g_q * dy * dy
            pair_grad[k, G_U] = gu
            pair_grad[k, G_V] = gv
            pair_grad[k, G_A] = ga
            pair_grad[k, G_B] = gb
            pair_grad[k, G_C] = gc
            pair_grad[k, G_OP] = gop
            pair_grad[k, G_R] = gr
            pair_grad[k, G_G] = gg
            pair_grad[k, G_BL] = gbl


@njit(cache=True, fastmath=FAST, error_model="numpy")
def reduce_pair_grads(pair_gauss, pair_grad, n):
    """Sum the per-pair gradients of each Gaussian (sequential: pairs of one Gaussian live
    in different tiles)."""
    out = np.zeros((n, GRAD_WIDTH))
    for k in range(pair_gauss.shape[0]):
        i = pair_gauss[k]
        for j in range(GRAD_WIDTH):
            out[i, j] += pair_grad[k, j]
    return out


@njit(parallel=True, cache=True, fastmath=FAST, error_model="numpy")
def project_backward(
    order, screen_grad, means, log_scales, quats, logits, sh, n_coeffs, view, campos, intr,
    lims, g_means, g_log_scales, g_quats, g_logits, g_sh,
):  # fmt: skip
    """Chain dL/d(u, v, conic, opacity, colour) of each visible Gaussian back to its
    parameters: the reverse of `project_gaussians` (EWA covariance, quaternion
    normalisation, sigmoid, SH basis and view direction)."""
    n = order.shape[0]
    n_chunks = (n + CHUNK - 1) // CHUNK
    for chunk in prange(n_chunks):
        rot = np.empty((3, 3))
        mmat = np.empty((3, 3))
        sigma = np.empty((3, 3))
        tmat = np.empty((2, 3))
        g2 = np.empty((2, 2))
        g_t = np.empty((2, 3))
        g_sigma = np.empty((3, 3))
        g_m = np.empty((3, 3))
        basis = np.empty(16)
        bx = np.empty(16)
        by = np.empty(16)
        bz = np.empty(16)
        for r in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            i = order[r]
            gu = screen_grad[i, G_U]
            gv = screen_grad[i, G_V]
            px, py, pz, rx, ry, x_in, y_in, qw, qx, qy, qz, qnorm = _covariance_terms(
                i, means, log_scales, quats, view, intr, lims, rot, mmat, sigma, tmat
            )
            fx, fy = intr[0], intr[1]
            a, b, c = _cov2d(tmat, sigma)
            det = a * c - b * b
            det2 = det * det
            gca = screen_grad[i, G_A]
            gcb = screen_grad[i, G_B]
            gcc = screen_grad[i, G_C]
            # conic (c, -b, a) / det -> covariance entries (b is the single off-diagonal)
            g_a = (-c * c * gca + b * c * gcb - b * b * gcc) / det2
            g_b = (2.0 * b * c * gca - (a * c + b * b) * gcb + 2.0 * a * b * gcc) / det2
            g_c = (-b * b * gca + a * b * gcb - a * a * gcc) / det2
            g2[0, 0] = g_a
            g2[0, 1] = 0.5 * g_b
            g2[1, 0] = 0.5 * g_b
            g2[1, 1] = g_c
            # cov2d = T Sigma T^T: dL/dSigma = T^T G T, dL/dT = 2 G T Sigma
            for r in range(3):
                for k in range(3):
                    g_sigma[r, k] = tmat[0, r] * (
                        g2[0, 0] * tmat[0, k] + g2[0, 1] * tmat[1, k]
                    ) + tmat[1, r] * (g2[1, 0] * tmat[0, k] + g2[1, 1] * tmat[1, k])
            for r in range(2):
                for k in range(3):
                    acc = 0.0
                    for j in range(3):
                        acc += (g2[r, 0] * tmat[0, j] + g2[r, 1] * tmat[1, j]) * sigma[j, k]
                    g_t[r, k] = 2.0 * acc
            # Sigma = M M^T with M = R S: dL/dM = 2 dL/dSigma M
            for r in range(3):
                for k in range(3):
                    g_m[r, k] = 2.0 * (
                        g_sigma[r, 0] * mmat[0, k]
                        + g_sigma[r, 1] * mmat[1, k]
                        + g_sigma[r, 2] * mmat[2, k]
                    )
            for k in range(3):
                s = math.exp(np.float64(log_scales[i, k]))
                g_s = g_m[0, k] * rot[0, k] + g_m[1, k] * rot[1, k] + g_m[2, k] * rot[2, k]
                g_log_scales[i, k] = g_s * s
            s0 = math.exp(np.float64(log_scales[i, 0]))
            s1 = math.exp(np.float64(log_scales[i, 1]))
            s2 = math.exp(np.float64(log_scales[i, 2]))
            r00, r01, r02 = g_m[0, 0] * s0, g_m[0, 1] * s1, g_m[0, 2] * s2
            r10, r11, r12 = g_m[1, 0] * s0, g_m[1, 1] * s1, g_m[1, 2] * s2
            r20, r21, r22 = g_m[2, 0] * s0, g_m[2, 1] * s1, g_m[2, 2] * s2
            gw = 2.0 * (-qz * r01 + qy * r02 + qz * r10 - qx * r12 - qy * r20 + qx * r21)
            gx = 2.0 * (
                qy * r01 + qz * r02 + qy * r10 - 2.0 * qx * r11 - qw * r12 + qz * r20
                + qw * r21 - 2.0 * qx * r22
            )  # fmt: skip
            gy = 2.0 * (
                -2.0 * qy * r00 + qx * r01 + qw * r02 + qx * r10 + qz * r12 - qw * r20
                + qz * r21 - 2.0 * qy * r22
            )  # fmt: skip
            gz = 2.0 * (
                -2.0 * qz * r00 - qw * r01 + qx * r02 + qw * r10 - 2.0 * qz * r11 + qy * r12
                + qx * r20 + qy * r21
            )  # fmt: skip
            dot = qw * gw + qx * gx + qy * gy + qz * gz
            g_quats[i, 0] = (gw - qw * dot) / qnorm
            g_quats[i, 1] = (gx - qx * dot) / qnorm
            g_quats[i, 2] = (gy - qy * dot) / qnorm
            g_quats[i, 3] = (gz - qz * dot) / qnorm
            # T = J W -> dL/dJ for the four non-zero Jacobian entries
            g_j00 = g_t[0, 0] * view[0, 0] + g_t[0, 1] * view[0, 1] + g_t[0, 2] * view[0, 2]
            g_j02 = g_t[0, 0] * view[2, 0] + g_t[0, 1] * view[2, 1] + g_t[0, 2] * view[2, 2]
            g_j11 = g_t[1, 0] * view[1, 0] + g_t[1, 1] * view[1, 1] + g_t[1, 2] * view[1, 2]
            g_j12 = g_t[1, 0] * view[2, 0] + g_t[1, 1] * view[2, 1] + g_t[1, 2] * view[2, 2]
            inv_z = 1.0 / pz
            inv_z2 = inv_z * inv_z
            # J00 = fx/Z, J02 = -fx rx/Z with rx = X/Z unless clamped (then constant)
            g_px = gu * fx * inv_z
            g_py = gv * fy * inv_z
            g_pz = -gu * fx * px * inv_z2 - gv * fy * py * inv_z2
            g_pz += -g_j00 * fx * inv_z2 - g_j11 * fy * inv_z2
            g_pz += g_j02 * fx * rx * inv_z2 + g_j12 * fy * ry * inv_z2
            if x_in:
                g_px += -g_j02 * fx * inv_z2
                g_pz += g_j02 * fx * px * inv_z2 * inv_z
            if y_in:
                g_py += -g_j12 * fy * inv_z2
                g_pz += g_j12 * fy * py * inv_z2 * inv_z
            gmx = view[0, 0] * g_px + view[1, 0] * g_py + view[2, 0] * g_pz
            gmy = view[0, 1] * g_px + view[1, 1] * g_py + view[2, 1] * g_pz
            gmz = view[0, 2] * g_px + view[1, 2] * g_py + view[2, 2] * g_pz
            # opacity = sigmoid(logit)
            op = 1.0 / (1.0 + math.exp(-np.float64(logits[i])))
            g_logits[i] = screen_grad[i, G_OP] * op * (1.0 - op)
            # colour = max(0.5 + sum_k sh_k basis_k(dir), 0), dir = (mean - campos) / |.|
            ddx = means[i, 0] - campos[0]
            ddy = means[i, 1] - campos[1]
            ddz = means[i, 2] - campos[2]
            dn = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
            ux, uy, uz = ddx / dn, ddy / dn, ddz / dn
            _sh_basis(ux, uy, uz, n_coeffs, basis)
            _sh_basis_grad(ux, uy, uz, n_coeffs, bx, by, bz)
            g_ux = 0.0
            g_uy = 0.0
            g_uz = 0.0
            for ch in range(3):
                g_col = screen_grad[i, G_R + ch]
                raw = 0.5
                for k in range(n_coeffs):
                    raw += basis[k] * sh[i, k, ch]
                if raw < 0.0:
                    g_col = 0.0
                for k in range(n_coeffs):
                    g_sh[i, k, ch] = g_col * basis[k]
                    coeff = g_col * sh[i, k, ch]
                    g_ux += coeff * bx[k]
                    g_uy += coeff * by[k]
                    g_uz += coeff * bz[k]
            dot = ux * g_ux + uy * g_uy + uz * g_uz
            g_means[i, 0] = gmx + (g_ux - ux * dot) / dn
            g_means[i, 1] = gmy + (g_uy - uy * dot) / dn
            g_means[i, 2] = gmz + (g_uz - uz * dot) / dn


@njit(cache=True, error_model="numpy")
def composite_over_background(
    fg_rgb, fg_alpha, fg_depth, bg_rgb, bg_trans, bg_own, bg_depth_cut, colour, out
):  # fmt: skip
    """The fixed camera's frame as uint8 (H, W, 3): the moving layer (fg_* float32, rendered
    over black) blended in front of the static background layer (bg_* float64, rendered
    once) where fg_depth <= bg_depth_cut (the background's depth plus the margin, float32)
    or nothing of the background is there, else behind it. Float64 per pixel and no
    fast-math, so it is the same arithmetic as the torch expression it replaces
    (kept in tests/unit/renderer/test_compose.py), rounded to uint8 as `_to_uint8` rounds."""
    h, w = fg_alpha.shape
    for y in range(h):
        for x in range(w):
            ft = 1.0 - np.float64(fg_alpha[y, x])
            bt = bg_trans[y, x]
            front = fg_depth[y, x] <= bg_depth_cut[y, x] or bt >= 1.0
            for ch in range(3):
                f = np.float64(fg_rgb[y, x, ch])
                if front:
                    v = f + ft * bg_rgb[y, x, ch]
                else:
                    v = bg_own[y, x, ch] + bt * (f + ft * colour[ch])
                v = min(max(v, 0.0), 1.0)
                out[y, x, ch] = np.uint8(v * 255.0 + 0.5)


@njit(cache=True, error_model="numpy")
def rgb_to_uint8(rgb, out):
    """float32 (H, W, 3) colours in one pass to uint8: clamp to [0, 1], x 255 + 0.5,
    truncate; no fast-math, so it rounds as the numpy expression it replaces
    (`compose._to_uint8`) does, value for value."""
    flat = rgb.reshape(-1)
    dst = out.reshape(-1)
    lo = np.float32(0.0)
    hi = np.float32(1.0)
    for k in range(flat.shape[0]):
        v = min(max(flat[k], lo), hi)
        dst[k] = np.uint8(v * np.float32(255.0) + np.float32(0.5))
