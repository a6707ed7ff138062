"""Pure pose maths with numpy, the one home for it: quaternion orders (wxyz ours, xyzw
pybullet's), quaternion <-> rotation, `pose_matrix`, one `yaw_of`, and SE(3)/SIM(3): the `Sim3`
similarity, Umeyama's closed form, similarities from camera pairs and their errors."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

# How far from orthonormal (max abs entry of R^T R - I) a rotation may be before it is refused.
_ROTATION_TOLERANCE = 1e-6


def project_to_rotation(matrix: npt.ArrayLike) -> Array:
    """The rotation (3x3, det +1) closest to `matrix` in the Frobenius norm (SVD)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"need a 3x3 matrix, got shape {m.shape}")
    u, _, vt = np.linalg.svd(m)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    return u @ d @ vt


def rotation_angle_deg(rotation: npt.ArrayLike) -> float:
    """The angle (degrees, in [0, 180]) of a 3x3 rotation about its axis."""
    r = np.asarray(rotation, dtype=np.float64)
    # arccos of the trace loses precision near 0; atan2 of (sin, cos) does not.
    cos = (np.trace(r) - 1.0) / 2.0
    sin = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    return math.degrees(math.atan2(sin, cos))


IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)

# Two roundings of the same quaternion -> rotation formula run on the job path, and the demo
# dataset depends on each bit for bit (they differ in the last bit for most quaternions):
# "closed_form" (1 - 2 (y^2 + z^2), ...: TAMP particles, augmentation, render composition,
# reconstruction) and "scipy" (scipy's w^2 + x^2 - y^2 - z^2, ...: the capture generator,
# the pybullet world, the collision checker, the MJCF converter). Merging them changes the
# demo dataset: do it only together with a new demo baseline.
Rounding = Literal["closed_form", "scipy"]
# The same for the yaw (see `yaw_of`): scipy's Euler angles, or atan2 of scipy's matrix.
YawRounding = Literal["euler", "atan2"]


def wxyz_to_xyzw(q: Sequence[float]) -> list[float]:
    """A (w, x, y, z) quaternion in pybullet's and scipy's (x, y, z, w) order."""
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


def xyzw_to_wxyz(q: Sequence[float]) -> Array:
    """An (x, y, z, w) quaternion (pybullet, scipy) in our (w, x, y, z) order."""
    return np.array([q[3], q[0], q[1], q[2]], dtype=np.float64)


def rotation_from_wxyz(q: Sequence[float], *, rounding: Rounding = "closed_form") -> Array:
    """3x3 rotation of a quaternion (w, x, y, z); normalised first, so any non-zero q works.
    `rounding` picks which of the two last-bit roundings to reproduce (see `Rounding`)."""
    if rounding == "scipy":
        from scipy.spatial.transform import Rotation  # scipy: worker extra, not in the API

        return Rotation.from_quat(wxyz_to_xyzw(q)).as_matrix()
    if rounding != "closed_form":
        raise ValueError(f"rounding must be 'closed_form' or 'scipy', got {rounding!r}")
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_wxyz(rotation: npt.ArrayLike) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) with w >= 0 of a 3x3 rotation."""
    from scipy.spatial.transform import Rotation  # scipy: worker extra, not in the API

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def pose_matrix(
    position: Sequence[float],
    orientation_wxyz: Sequence[float] = IDENTITY_WXYZ,
    *,
    rounding: Rounding = "closed_form",
) -> Array:
    """4x4 rigid transform from a position (meters) and a quaternion (w, x, y, z), in
    whatever frame both are given (see `rotation_from_wxyz` for `rounding`)."""
    out = np.eye(4)
    out[:3, :3] = rotation_from_wxyz(orientation_wxyz, rounding=rounding)
    out[:3, 3] = position
    return out


def yaw_of(orientation_wxyz: npt.ArrayLike, *, rounding: YawRounding = "euler") -> float | Array:
    """Heading (radians, in [-pi, pi]) of a frame's x axis projected on the xy plane of the
    frame the quaternion (w, x, y, z) is given in (robot base / world: the table plane), i.e.
    atan2(R[1, 0], R[0, 0]): the first angle of intrinsic "ZYX" Euler angles, which holds for
    tilted objects too. One quaternion (4,) gives a float, a stack (N, 4) gives (N,).

    `rounding`: "euler" (scipy's as_euler("ZYX")) or "atan2" (atan2 of scipy's matrix), the
    same angle up to 1 ulp; placements keep "atan2" because the demo depends on its bits."""
    from scipy.spatial.transform import Rotation  # scipy: worker extra, not in the API

    q = np.asarray(orientation_wxyz, dtype=np.float64)
    rotation = Rotation.from_quat(q[..., [1, 2, 3, 0]])
    if rounding == "atan2":
        m = rotation.as_matrix()
        if q.ndim == 1:
            return math.atan2(m[1, 0], m[0, 0])
        return np.arctan2(m[..., 1, 0], m[..., 0, 0])
    if rounding != "euler":
        raise ValueError(f"rounding must be 'euler' or 'atan2', got {rounding!r}")
    yaw = rotation.as_euler("ZYX")[..., 0]
    return float(yaw) if q.ndim == 1 else yaw


def invert_rigid(pose: npt.ArrayLike) -> Array:
    """Inverse of a 4x4 rigid transform, without a general matrix inverse."""
    t = np.asarray(pose, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


@dataclass(frozen=True, eq=False)
class Sim3:
    """A similarity x -> scale * rotation @ x + translation, mapping a source frame into a
    target frame (name it `target_from_source`). scale is unitless (> 0), rotation a 3x3
    rotation matrix, translation (3,) in the target frame's units (meters when the target
    is the robot base frame)."""

    scale: float
    rotation: Array
    translation: Array

    def __post_init__(self) -> None:
        rotation = np.array(self.rotation, dtype=np.float64)
        translation = np.array(self.translation, dtype=np.float64).reshape(-1)
        if rotation.shape != (3, 3):
            raise ValueError(f"rotation must be 3x3, got shape {rotation.shape}")
        if translation.shape != (3,):
            raise ValueError(f"translation must have 3 entries, got {translation.shape}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be positive and finite, got {self.scale}")
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            raise ValueError("rotation and translation must be finite")
        off = np.abs(rotation.T @ rotation - np.eye(3)).max()
        if off > _ROTATION_TOLERANCE or np.linalg.det(rotation) < 0:
            raise ValueError(f"rotation is not a proper rotation (|R^T R - I| = {off:.2e})")
        rotation.setflags(write=False)
        translation.setflags(write=False)
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    @classmethod
    def identity(cls) -> Sim3:
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: npt.ArrayLike) -> Sim3:
        """From a 4x4 matrix [[s R, t], [0, 1]]; the rotation is re-orthonormalised."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"need a 4x4 matrix, got shape {m.shape}")
        det = np.linalg.det(m[:3, :3])
        if det <= 0:
            raise ValueError("the 3x3 block must have a positive determinant")
        scale = det ** (1.0 / 3.0)
        return cls(scale, project_to_rotation(m[:3, :3] / scale), m[:3, 3])

    def matrix(self) -> Array:
        """The 4x4 homogeneous matrix [[s R, t], [0, 1]]."""
        out = np.eye(4)
        out[:3, :3] = self.scale * self.rotation
        out[:3, 3] = self.translation
        return out

    def inverse(self) -> Sim3:
        """source_from_target."""
        r_inv = self.rotation.T
        return Sim3(1.0 / self.scale, r_inv, -(r_inv @ self.translation) / self.scale)

    def compose(self, other: Sim3) -> Sim3:
        """self ∘ other: apply `other` first (a_from_b.compose(b_from_c) = a_from_c)."""
        return Sim3(
            self.scale * other.scale,
            self.rotation @ other.rotation,
            self.scale * (self.rotation @ other.translation) + self.translation,
        )

    def __matmul__(self, other: Sim3) -> Sim3:
        return self.compose(other)

    def apply(self, points: npt.ArrayLike) -> Array:
        """Map points (N, 3) or (3,) from the source frame into the target frame."""
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ValueError(f"points must have 3 coordinates, got shape {p.shape}")
        return self.scale * (p @ self.rotation.T) + self.translation

    def apply_to_pose(self, source_from_camera: npt.ArrayLike) -> Array:
        """A camera pose (4x4 rigid, source frame) expressed in the target frame: the centre
        is mapped by the similarity, the orientation rotated; the result stays rigid."""
        pose = np.asarray(source_from_camera, dtype=np.float64)
        out = np.eye(4)
        out[:3, :3] = self.rotation @ pose[:3, :3]
        out[:3, 3] = self.apply(pose[:3, 3])
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: scale, rotation (3x3 rows), translation, orientation_wxyz, matrix."""
        return {
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "orientation_wxyz": list(rotation_to_wxyz(self.rotation)),
            "matrix": self.matrix().tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Sim3:
        return cls(float(data["scale"]), np.asarray(data["rotation"]), data["translation"])

    def __repr__(self) -> str:
        angle = rotation_angle_deg(self.rotation)
        t = ", ".join(f"{v:.4f}" for v in self.translation)
        return f"Sim3(scale={self.scale:.6f}, rotation={angle:.3f} deg, translation=[{t}])"


def _as_points(name: str, points: npt.ArrayLike) -> Array:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} must be finite")
    return p


def _as_weights(weights: npt.ArrayLike | None, n: int) -> Array:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (n,) or (w < 0).any() or not w.sum() > 0:
        raise ValueError(f"weights must be {n} non-negative values with a positive sum")
    return w / w.sum()


def umeyama(
    src: npt.ArrayLike,
    dst: npt.ArrayLike,
    *,
    with_scale: bool = True,
    weights: npt.ArrayLike | None = None,
) -> Sim3:
    """The similarity dst_from_src minimising sum w_i |s R src_i + t - dst_i|^2 (Umeyama 1991),
    over (N, 3) point pairs with N >= 3 in any consistent units; with_scale=False fixes s = 1.

    Raises ValueError when the points cannot determine it: fewer than 3 pairs, or src all
    at one point or on one line (the rotation about that line is then free)."""
    s_pts, d_pts = _as_points("src", src), _as_points("dst", dst)
    if s_pts.shape != d_pts.shape:
        raise ValueError(f"src {s_pts.shape} and dst {d_pts.shape} must have the same shape")
    if len(s_pts) < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {len(s_pts)}")
    w = _as_weights(weights, len(s_pts))
    mu_s, mu_d = w @ s_pts, w @ d_pts
    xs, xd = s_pts - mu_s, d_pts - mu_d
    var_s = float(w @ (xs * xs).sum(1))
    spread = np.linalg.svd(xs * np.sqrt(w)[:, None], compute_uv=False)
    if var_s <= 0 or spread[1] <= 1e-9 * spread[0]:
        raise ValueError("src points are coincident or collinear: the similarity is not defined")
    cov = (xd * w[:, None]).T @ xs
    u, sigma, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rotation = u @ np.diag(d) @ vt
    scale = float((sigma * d).sum() / var_s) if with_scale else 1.0
    if scale <= 0:
        raise ValueError("the best similarity has a non-positive scale (reflected data)")
    return Sim3(scale, rotation, mu_d - scale * rotation @ mu_s)


def mean_rotation(rotations: npt.ArrayLike, weights: npt.ArrayLike | None = None) -> Array:
    """The chordal L2 mean of (N, 3, 3) rotations: the rotation closest to their weighted sum."""
    r = np.asarray(rotations, dtype=np.float64)
    if r.ndim != 3 or r.shape[1:] != (3, 3) or len(r) == 0:
        raise ValueError(f"rotations must have shape (N, 3, 3) with N >= 1, got {r.shape}")
    w = _as_weights(weights, len(r))
    return project_to_rotation(np.einsum("n,nij->ij", w, r))


def sim3_from_camera_pairs(
    poses_in_a: Sequence[npt.ArrayLike] | npt.ArrayLike,
    poses_in_b: Sequence[npt.ArrayLike] | npt.ArrayLike,
    *,
    weights: npt.ArrayLike | None = None,
) -> Sim3:
    """The similarity b_from_a from N >= 2 cameras whose poses (4x4 `frame_from_camera`, OpenCV
    or any axes, the same camera in both lists) are known in frame a (e.g. the SfM model,
    arbitrary scale) and in frame b (e.g. the robot base frame, meters).

    Rotation: the chordal mean of R_b,i R_a,i^T (every camera's orientation votes). Scale and
    translation: least squares over the camera centres given that rotation,
    min sum w_i |s R c_a,i + t - c_b,i|^2. Raises ValueError for fewer than 2 cameras or
    centres that coincide in frame a (the scale is then undetermined)."""
    a = np.asarray(poses_in_a, dtype=np.float64)
    b = np.asarray(poses_in_b, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4) or a.shape != b.shape:
        raise ValueError(f"need two (N, 4, 4) pose stacks, got {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError(f"need at least 2 camera pairs to fix the scale, got {len(a)}")
    w = _as_weights(weights, len(a))
    # Orientations: each camera gives R_b = R R_a, hence R = R_b R_a^T.
    rotation = mean_rotation(np.einsum("nij,nkj->nik", b[:, :3, :3], a[:, :3, :3]), w)
    c_a, c_b = a[:, :3, 3], b[:, :3, 3]
    mu_a, mu_b = w @ c_a, w @ c_b
    xa, xb = (c_a - mu_a) @ rotation.T, c_b - mu_b
    spread = float(w @ (xa * xa).sum(1))
    if spread <= 1e-18 * max(1.0, float(np.abs(c_a).max())) ** 2:
        raise ValueError("camera centres coincide in frame a: the scale is undetermined")
    scale = float(w @ (xa * xb).sum(1)) / spread
    if scale <= 0:
        raise ValueError("camera centres are mirrored between the frames (negative scale)")
    return Sim3(scale, rotation, mu_b - scale * rotation @ mu_a)


@dataclass(frozen=True)
class Sim3Error:
    """How far an estimate is from a reference similarity, both target_from_source, measured
    in the target frame: relative = estimate ∘ reference^-1 maps the target frame onto
    itself. translation_m: how far it moves the target origin (meters when the target is
    the robot base frame); rotation_deg: its rotation angle; scale_error: |s_est / s_ref - 1|
    (a fraction: 0.005 is 0.5 %); max/rms_displacement_m: over the given points (target
    frame), None when none were given."""

    translation_m: float
    rotation_deg: float
    scale_error: float
    max_displacement_m: float | None = None
    rms_displacement_m: float | None = None

    @property
    def translation_mm(self) -> float:
        return 1000.0 * self.translation_m

    @property
    def scale_error_percent(self) -> float:
        return 100.0 * self.scale_error

    def to_dict(self) -> dict[str, Any]:
        out = {
            "translation_mm": self.translation_mm,
            "rotation_deg": self.rotation_deg,
            "scale_error_percent": self.scale_error_percent,
        }
        if self.max_displacement_m is not None:
            out["max_displacement_mm"] = 1000.0 * self.max_displacement_m
            out["rms_displacement_mm"] = 1000.0 * (self.rms_displacement_m or 0.0)
        return out


def sim3_error(
    estimate: Sim3, reference: Sim3, *, points: npt.ArrayLike | None = None
) -> Sim3Error:
    """The error of `estimate` against `reference` (see Sim3Error); `points` (N, 3) in the
    target frame, e.g. the robot's surface, add the displacement they undergo."""
    relative = estimate.compose(reference.inverse())
    max_d = rms_d = None
    if points is not None:
        p = _as_points("points", points)
        moved = np.linalg.norm(relative.apply(p) - p, axis=1)
        max_d, rms_d = float(moved.max()), float(np.sqrt((moved**2).mean()))
    return Sim3Error(
        translation_m=float(np.linalg.norm(relative.translation)),
        rotation_deg=rotation_angle_deg(relative.rotation),
        scale_error=abs(relative.scale - 1.0),
        max_displacement_m=max_d,
        rms_displacement_m=rms_d,
    )


@dataclass(frozen=True)
class PlaneFit:
    """A plane normal . x + offset = 0 (normal unit) and the indices of the points within the
    RANSAC threshold of it."""

    normal: Array
    offset: float
    inliers: npt.NDArray[np.int64]

    def facing(self, points: npt.ArrayLike) -> PlaneFit:
        """The same plane, its normal turned so that the mean of (N, 3) points (e.g. the
        cameras that look down on a support) lies on its positive side."""
        if float(np.mean(np.asarray(points, dtype=np.float64) @ self.normal + self.offset)) >= 0:
            return self
        return PlaneFit(-self.normal, -self.offset, self.inliers)


def _refine_plane(
    pts: Array, normal: Array, offset: float, threshold: float, rounds: int = 10
) -> tuple[Array, float, npt.NDArray[np.int64]]:
    """The plane re-estimated from the points near it by iteratively reweighted least squares
    (Cauchy weights at half the threshold, points beyond twice the threshold left out): the
    centre of the band of points rather than whichever triple's plane counted most inside
    it, which on a thick band is flat over a degree. Returns (normal, offset, inliers)."""
    sigma = 0.5 * threshold
    for _ in range(rounds):
        distance = pts @ normal + offset
        near = np.abs(distance) < 2.0 * threshold
        if int(near.sum()) < 3:
            break
        w = 1.0 / (1.0 + (distance[near] / sigma) ** 2)
        q = pts[near]
        centre = (w[:, None] * q).sum(0) / w.sum()
        _, sv, vt = np.linalg.svd((q - centre) * np.sqrt(w)[:, None], full_matrices=False)
        if sv[1] <= 1e-12 * max(sv[0], 1e-300):
            break
        new = vt[-1] if vt[-1] @ normal >= 0 else -vt[-1]
        moved = float(np.linalg.norm(new - normal))
        normal, offset = new, float(-new @ centre)
        if moved < 1e-9:
            break
    inliers = np.flatnonzero(np.abs(pts @ normal + offset) < threshold)
    return normal, offset, inliers


def ransac_plane(
    points: npt.ArrayLike,
    threshold: float,
    *,
    iterations: int = 2000,
    seed: int = 0,
    confidence: float = 0.99999,
    batch: int = 64,
) -> PlaneFit | None:
    """The dominant plane through (N, 3) points: RANSAC over point triples drawn from a seeded
    generator (most inliers within `threshold`, ties to the lower residual), the best then
    re-estimated from the band of points around it (`_refine_plane`). On the saved block
    splat of bench/objects.py (a table of 1,500 Gaussians among 7,400) the best triple's
    plane moved 0.4-0.9 deg with the seed and the iteration count at 1,485-1,595 inliers:
    counting is flat over a degree on a thick band, the band's centre is not. At most
    `iterations` triples, fewer once `confidence` that an all-inlier triple was drawn is
    reached. The same inputs give the same plane whatever the thread count (open3d's
    segment_plane draws its triples from threads in the order they run: measured here, 2
    answers in 30 calls on one cloud with 2 OpenMP threads). None with fewer than 3 points or
    none spanning a plane."""
    pts = _as_points("points", points)
    if len(pts) < 3 or not threshold > 0:
        return None
    rng = np.random.default_rng(seed)
    best: tuple[int, float] | None = None
    plane: tuple[Array, float] | None = None
    needed, drawn = iterations, 0
    while drawn < min(needed, iterations):
        count = min(batch, iterations - drawn)
        drawn += count
        triples = pts[rng.integers(0, len(pts), size=(count, 3))]
        normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
        norms = np.linalg.norm(normals, axis=1)
        ok = norms > 1e-12
        if not ok.any():
            continue
        normals = normals[ok] / norms[ok, None]
        offsets = -np.einsum("ij,ij->i", normals, triples[ok, 0])
        distance = np.abs(normals @ pts.T + offsets[:, None])
        within = distance < threshold
        counts = within.sum(1)
        residual = np.where(within, distance * distance, 0.0).sum(1) / np.maximum(counts, 1)
        order = np.lexsort((residual, -counts))[0]
        score = (int(counts[order]), float(residual[order]))
        if best is None or score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
            best = score
            plane = (normals[order], float(offsets[order]))
            ratio = best[0] / len(pts)
            if ratio >= 1.0:
                needed = drawn
            elif ratio > 0:
                needed = math.ceil(math.log(1 - confidence) / math.log(1 - ratio**3))
    if plane is None or best is None or best[0] < 3:
        return None
    normal, offset, inliers = _refine_plane(pts, plane[0], plane[1], threshold)
    return PlaneFit(normal, offset, inliers.astype(np.int64))
