"""The Gaussian scene model (`GaussianSet`) and the operations on whole sets: concatenation,
subsets, device moves and rigid / similarity transforms that rotate means, covariances and
spherical-harmonic colour together."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt
import torch

# Real SH constants of the reference 3DGS code (degree 0..3). The basis below is the one its
# `eval_sh` uses, signs included, so coefficients in a 3DGS .ply mean the same here.
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
SH_COEFFS_BY_DEGREE = {0: 1, 1: 4, 2: 9, 3: 16}
DTYPES = (torch.float32, torch.float64)


def sh_degree_of(num_coeffs: int) -> int:
    """SH degree for K coefficients per channel (1, 4, 9, 16 -> 0..3)."""
    for degree, k in SH_COEFFS_BY_DEGREE.items():
        if k == num_coeffs:
            return degree
    raise ValueError(f"SH coefficient count must be one of 1, 4, 9, 16, got {num_coeffs}")


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis of the 3DGS convention at unit directions.

    dirs: (..., 3) unit vectors (x, y, z) in the frame the coefficients live in.
    Returns (..., (degree+1)^2); colour = 0.5 + sum_k sh[k] * basis[k], clamped at 0.
    """
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2.0 * zz - xx - yy),
            SH_C2[3] * x * z,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3.0 * xx - yy),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4.0 * zz - xx - yy),
            SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            SH_C3[4] * x * (4.0 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=-1)


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Degree-0 coefficient that reproduces a view-independent colour in [0, 1]."""
    return (rgb - 0.5) / SH_C0


@dataclass(frozen=True, eq=False)
class GaussianSet:
    """N anisotropic 3D Gaussians in one frame (meters), all tensors on one device.

    means: (N, 3) centres.  log_scales: (N, 3) natural log of the per-axis standard
    deviations (meters) in the Gaussian's own frame.  rotations: (N, 4) quaternions wxyz
    (renderers normalise them, so a raw optimiser parameter is accepted).  opacity_logits:
    (N,) logit of the peak opacity.  sh: (N, K, 3) SH coefficients per colour channel,
    K in {1, 4, 9, 16} (degree 0..3), 3DGS convention.  dtype float32 (float64 is
    accepted so the torch reference can serve as a high-precision gradient check).
    """

    means: torch.Tensor
    log_scales: torch.Tensor
    rotations: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor

    def __post_init__(self) -> None:
        fields = {
            "means": self.means,
            "log_scales": self.log_scales,
            "rotations": self.rotations,
            "opacity_logits": self.opacity_logits,
            "sh": self.sh,
        }
        for name, value in fields.items():
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"GaussianSet.{name} must be a torch.Tensor, got {type(value)}")
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ValueError(
                f"GaussianSet.means must have shape (N, 3), got {tuple(self.means.shape)}"
            )
        n = self.means.shape[0]
        expected = {"log_scales": (3,), "rotations": (4,), "opacity_logits": ()}
        for name, tail in expected.items():
            if tuple(fields[name].shape) != (n, *tail):
                want = ", ".join(["N", *map(str, tail)]) if tail else "N,"
                raise ValueError(
                    f"GaussianSet.{name} must have shape ({want}) with N = {n} (from means), "
                    f"got {tuple(fields[name].shape)}"
                )
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(
                f"GaussianSet.sh must have shape (N, K, 3), got {tuple(self.sh.shape)}"
            )
        sh_degree_of(self.sh.shape[1])
        dtype, device = self.means.dtype, self.means.device
        if dtype not in DTYPES:
            raise ValueError(f"GaussianSet tensors must be float32 (or float64), got {dtype}")
        for name, value in fields.items():
            if value.dtype != dtype:
                raise ValueError(f"GaussianSet.{name} is {value.dtype}, means is {dtype}")
            if value.device != device:
                raise ValueError(f"GaussianSet.{name} is on {value.device}, means on {device}")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None):
        """The same set on another device and/or dtype (autograd-tracked like Tensor.to)."""
        return GaussianSet(*(t.to(device=device, dtype=dtype) for t in self.tensors()))

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """(means, log_scales, rotations, opacity_logits, sh), the constructor's order."""
        return (self.means, self.log_scales, self.rotations, self.opacity_logits, self.sh)

    def detach(self) -> GaussianSet:
        return GaussianSet(*(t.detach() for t in self.tensors()))

    def with_sh_degree(self, degree: int) -> GaussianSet:
        """Truncate or zero-pad the SH coefficients to `degree` (0..3)."""
        k = SH_COEFFS_BY_DEGREE.get(degree)
        if k is None:
            raise ValueError(f"SH degree must be 0..3, got {degree}")
        sh = self.sh[:, :k]
        if sh.shape[1] < k:
            pad = sh.new_zeros((len(self), k - sh.shape[1], 3))
            sh = torch.cat([sh, pad], dim=1)
        return GaussianSet(self.means, self.log_scales, self.rotations, self.opacity_logits, sh)


def subset(g: GaussianSet, index: torch.Tensor | npt.ArrayLike) -> GaussianSet:
    """The Gaussians selected by a boolean mask (N,) or an integer index array."""
    idx = torch.as_tensor(index, device=g.device)
    if idx.dtype == torch.bool and idx.shape != (len(g),):
        raise ValueError(f"boolean mask must have shape ({len(g)},), got {tuple(idx.shape)}")
    if idx.dtype != torch.bool and idx.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"index must be a boolean mask or integers, got {idx.dtype}")
    return GaussianSet(*(t[idx] for t in g.tensors()))


def concat_gaussians(sets: Sequence[GaussianSet]) -> GaussianSet:
    """One set holding all Gaussians of `sets` in order; SH degrees are zero-padded to the
    highest degree present (a missing band means no view dependence)."""
    if not sets:
        raise ValueError("concat_gaussians needs at least one GaussianSet")
    degree = max(s.sh_degree for s in sets)
    padded = [s if s.sh_degree == degree else s.with_sh_degree(degree) for s in sets]
    dtypes = {s.dtype for s in padded}
    devices = {s.device for s in padded}
    if len(dtypes) > 1 or len(devices) > 1:
        raise ValueError(f"cannot concatenate sets of dtypes {dtypes} on devices {devices}")
    columns = zip(*(s.tensors() for s in padded), strict=True)
    return GaussianSet(*(torch.cat(parts, dim=0) for parts in columns))


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of wxyz quaternions, broadcasting over leading dims."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz quaternions (any norm > 0) -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(r: npt.ArrayLike) -> np.ndarray:
    """3x3 rotation matrix -> unit wxyz quaternion with w >= 0 (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rotation_of(matrix: npt.ArrayLike, *, what: str = "matrix") -> tuple[np.ndarray, np.ndarray]:
    """Split a 4x4 rigid transform into (R 3x3, t 3); raises ValueError when it is not one."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{what} must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{what} has non-finite entries")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{what} must have last row [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
        raise ValueError(
            f"{what} rotation block must be a proper rotation (orthonormal, det +1); pass "
            "uniform scale separately"
        )
    return r, m[:3, 3].copy()


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


@lru_cache(maxsize=1)
def _sh_fit_directions() -> tuple[np.ndarray, np.ndarray]:
    dirs = _fibonacci_sphere(64)
    return dirs, sh_basis(torch.from_numpy(dirs), 3).numpy()


def sh_rotation_matrices(rotation: npt.ArrayLike) -> list[np.ndarray]:
    """Wigner-D matrices of the real 3DGS SH basis for bands 1..3 under a 3x3 rotation R.

    Returns [D1 (3x3), D2 (5x5), D3 (7x7)] such that coefficients c of band l in the old
    frame become D_l @ c in the rotated frame: colour_new(R d) == colour_old(d) for every
    unit direction d. Each band is closed under rotation: basis_l(R^T d) = M_l basis_l(d),
    and D_l = M_l^T, found exactly by least squares over 64 well-spread directions (exact to
    float64 rounding, no Euler-angle singularities).
    """
    r = np.asarray(rotation, dtype=np.float64)
    dirs, _ = _sh_fit_directions()
    rotated = sh_basis(torch.from_numpy(dirs @ r), 3).numpy()  # rows: basis(R^T d_i)
    # The least-squares solution through the fit basis' pseudo-inverses (computed once).
    pinvs = _sh_fit_pinvs()
    return [pinv @ rotated[:, lo:hi] for pinv, (lo, hi) in zip(pinvs, _BANDS, strict=True)]


_BANDS = ((1, 4), (4, 9), (9, 16))


@lru_cache(maxsize=1)
def _sh_fit_pinvs() -> tuple[np.ndarray, ...]:
    _, basis = _sh_fit_directions()
    return tuple(np.linalg.pinv(basis[:, lo:hi]) for lo, hi in _BANDS)


def sh_rotation_blocks(rotations: npt.ArrayLike, num_coeffs: int) -> np.ndarray:
    """`sh_rotation_matrices` for a batch of 3x3 rotations (L, 3, 3), as the block-diagonal
    matrix of the bands below num_coeffs: (L, K - 1, K - 1), the same fit in one pass."""
    r = np.asarray(rotations, dtype=np.float64)
    k = num_coeffs
    out = np.zeros((len(r), max(k - 1, 0), max(k - 1, 0)))
    if k == 1:
        return out
    dirs, _ = _sh_fit_directions()
    rotated = sh_basis(torch.from_numpy(np.einsum("dj,ljk->ldk", dirs, r)), 3).numpy()
    for pinv, (lo, hi) in zip(_sh_fit_pinvs(), _BANDS, strict=True):
        if hi > k:
            break
        out[:, lo - 1 : hi - 1, lo - 1 : hi - 1] = pinv @ rotated[:, :, lo:hi]
    return out


def rotate_sh(sh: torch.Tensor, rotation: npt.ArrayLike) -> torch.Tensor:
    """SH coefficients (N, K, 3) expressed in a frame rotated by R (3x3)."""
    k = sh.shape[1]
    if k == 1:
        return sh
    # One block-diagonal product for all bands present (the bands do not mix).
    d = np.zeros((k - 1, k - 1))
    for mat, (lo, hi) in zip(sh_rotation_matrices(rotation), _BANDS, strict=True):
        if hi > k:
            break
        d[lo - 1 : hi - 1, lo - 1 : hi - 1] = mat
    d_t = torch.as_tensor(d, dtype=sh.dtype, device=sh.device)
    n = sh.shape[0]
    rest = (d_t @ sh[:, 1:].permute(1, 0, 2).reshape(k - 1, n * 3)).reshape(k - 1, n, 3)
    return torch.cat([sh[:, :1], rest.permute(1, 0, 2)], dim=1)


def transform_gaussians(g: GaussianSet, matrix: npt.ArrayLike, scale: float = 1.0) -> GaussianSet:
    """Apply x' = scale * R x + t to a set: means, orientations, sizes and SH colour.

    matrix: 4x4 rigid transform [R t; 0 1] (R proper rotation) from the set's frame to the
    target frame, translation in target-frame meters; scale: uniform factor (> 0) applied
    before the translation, e.g. a SIM(3) alignment's scale. View-dependent colour is
    rotated with Wigner-D matrices so each Gaussian looks the same from the moved camera.
    """
    if not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"scale must be a positive finite number, got {scale}")
    r, t = rotation_of(matrix, what="transform")
    r_t = torch.as_tensor(r, dtype=g.dtype, device=g.device)
    t_t = torch.as_tensor(t, dtype=g.dtype, device=g.device)
    q_r = torch.as_tensor(matrix_to_quaternion(r), dtype=g.dtype, device=g.device)
    return GaussianSet(
        means=scale * g.means @ r_t.T + t_t,
        log_scales=g.log_scales + math.log(scale),
        rotations=quaternion_multiply(q_r.expand_as(g.rotations), g.rotations),
        opacity_logits=g.opacity_logits,
        sh=rotate_sh(g.sh, r),
    )
