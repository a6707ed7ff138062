"""Rolling-shutter bundle adjustment (issue 16): a phone's sensor reads its rows one after
another, so in a hand-held video each row sees the camera a little further along its path.
COLMAP models a global shutter; fitted to such frames its model bends (fidelity run 3: 30 ms
readout put every camera 4-6 mm / 0.25 deg off the best similarity, against 1.5-1.9 mm /
0.08 deg with a global shutter, and every alignment on it 5-6 mm / 0.5-0.65 deg off).

This refines the sparse model with each observation seen from the camera where it was at its
row's readout time: the frame's pose is its middle row's, and a row a fraction u of the image
height below the middle is read u * readout later, when the camera has moved by its velocity
(taken from the neighbouring frames' poses, which a hand-held video's smooth path gives) times
that time. Poses, points and the readout time itself (unless it is given) are refined together
by robust least squares. A global-shutter capture estimates a readout near zero and is left as
it was (see RollingShutterParams.min_readout_s).

`refine` works on arrays; `observations_from_model` reads them from a pycolmap Reconstruction
(sfm.py writes the refined poses and points back)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class RollingShutterParams:
    """readout_s: the sensor's top-to-bottom readout time in seconds when known; None
    estimates it. min_readout_s: an estimate below this is taken as a global shutter and the
    model is left as SfM made it (measured: a global-shutter capture estimates 2 ms, a 30 ms
    rolling shutter 28 ms). max_readout_s bounds the estimate (phone sensors read out in
    10-35 ms). loss_px: the Huber scale in pixels. max_iterations: Levenberg-Marquardt
    steps per round; outer_rounds: rounds, each re-deriving the velocities from the refined
    poses. min_observations: fewer and the refinement is not attempted. min_readout_sigmas:
    an estimated readout is applied only when it is this many standard errors (the
    Gauss-Newton covariance with poses and points marginalised) from zero: measured, 30 / 20 /
    10 ms captures estimate 27.9 +- 0.6 / 16.9 +- 0.6 / 9.0 +- 0.6 ms (45 / 29 / 15 sigmas),
    a global-shutter scene 2.0 +- 0.6 ms (3), and the seed-102 peach object orbit (intrinsics
    estimated, a global shutter) 13.1 +- 2.0 ms (6.5): the covariance is optimistic where
    the model misfits for another reason, hence the wide margin."""

    readout_s: float | None = None
    min_readout_s: float = 0.005
    max_readout_s: float = 0.05
    loss_px: float = 1.0
    max_iterations: int = 30
    outer_rounds: int = 2
    min_observations: int = 500
    min_readout_sigmas: float = 10.0

    def __post_init__(self) -> None:
        if self.readout_s is not None and not 0.0 <= self.readout_s <= 0.1:
            raise ValueError("readout_s must be in [0, 0.1]")
        if not 0.0 < self.max_readout_s <= 0.1:
            raise ValueError("max_readout_s must be in (0, 0.1]")
        if self.min_readout_s < 0 or self.max_iterations < 1 or self.outer_rounds < 1:
            raise ValueError("min_readout_s >= 0, max_iterations and outer_rounds >= 1")


@dataclass(frozen=True)
class RollingShutterFit:
    """What the refinement found: the readout time (s; estimated or given), whether the
    model was replaced, RMS reprojection error (px) of the global-shutter model and of the
    rolling-shutter one, and the problem's sizes."""

    applied: bool
    readout_s: float
    estimated: bool
    rms_before_px: float
    rms_after_px: float
    images: int
    points: int
    observations: int
    reason: str = ""
    readout_sigma_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "applied": self.applied,
            "readout_ms": round(1000.0 * self.readout_s, 2),
            "estimated": self.estimated,
            "rms_before_px": round(self.rms_before_px, 4),
            "rms_after_px": round(self.rms_after_px, 4),
            "images": self.images,
            "points": self.points,
            "observations": self.observations,
            "readout_sigma_ms": round(1000.0 * self.readout_sigma_s, 2),
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Observations:
    """The sparse model as arrays. rotations (N, 3, 3) and centers (N, 3): each image's
    cam_from_world rotation and camera centre in the world; times (N,) in seconds;
    points (M, 3); image / point (K,) indices of each observation; normalized (K, 2) its
    undistorted normalized image coordinates; rows (K,) its row as a fraction of the height
    minus 0.5 (-0.5 top, +0.5 bottom); focal (K,) its image's focal length in pixels."""

    rotations: npt.NDArray[np.float64]
    centers: npt.NDArray[np.float64]
    times: npt.NDArray[np.float64]
    points: npt.NDArray[np.float64]
    image: npt.NDArray[np.int64]
    point: npt.NDArray[np.int64]
    normalized: npt.NDArray[np.float64]
    rows: npt.NDArray[np.float64]
    focal: npt.NDArray[np.float64]


def rodrigues(vectors: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation matrices (K, 3, 3) of rotation vectors (K, 3)."""
    return Rotation.from_rotvec(vectors).as_matrix()


def velocities(
    rotations: npt.NDArray[np.float64],
    centers: npt.NDArray[np.float64],
    times: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Each image's angular velocity (rotation vector per second, in the camera frame,
    left-multiplied onto cam_from_world) and centre velocity (model units per second), by
    differences to its neighbours in time (central where it has two)."""
    order = np.argsort(times)
    n = len(times)
    omega = np.zeros((n, 3))
    velocity = np.zeros((n, 3))
    for rank, i in enumerate(order):
        lo = order[max(rank - 1, 0)]
        hi = order[min(rank + 1, n - 1)]
        dt = times[hi] - times[lo]
        if lo == hi or dt <= 0:
            continue
        # R_hi = exp(w dt) R_lo  ->  w = log(R_hi R_lo^T) / dt (camera frame of lo ~ of i).
        delta = rotations[hi] @ rotations[lo].T
        omega[i] = Rotation.from_matrix(delta).as_rotvec() / dt
        velocity[i] = (centers[hi] - centers[lo]) / dt
    return omega, velocity


class _Layout:
    """Where each unknown sits in the parameter vector x: rotation updates (3N), centres
    (3N), the readout when it is estimated (1), then the points (3M). The poses (and the
    readout) come first so the points' block is last for the Schur complement."""

    def __init__(self, n: int, m: int, estimate: bool) -> None:
        self.n, self.m, self.estimate = n, m, estimate
        self.poses = 6 * n + (1 if estimate else 0)
        self.size = self.poses + 3 * m

    def pack(self, obs: Observations, tau: float) -> npt.NDArray[np.float64]:
        parts = [np.zeros(3 * self.n), obs.centers.ravel()]
        parts += [[tau]] if self.estimate else []
        return np.concatenate([*parts, obs.points.ravel()])

    def delta(self, x):
        return x[: 3 * self.n].reshape(self.n, 3)

    def centers(self, x):
        return x[3 * self.n : 6 * self.n].reshape(self.n, 3)

    def points(self, x):
        return x[self.poses :].reshape(self.m, 3)

    def tau(self, x, readout: float | None) -> float:
        return float(x[6 * self.n]) if self.estimate else float(readout)


def _reprojection(
    x, obs: Observations, layout: _Layout, motion, readout
) -> npt.NDArray[np.float64]:
    """(K, 2) reprojection residuals in pixels; motion = (angular, centre) velocities."""
    omega, velocity = motion
    i, j = obs.image, obs.point
    shift = obs.rows * layout.tau(x, readout)
    rotation = (
        rodrigues(shift[:, None] * omega[i]) @ rodrigues(layout.delta(x))[i] @ obs.rotations[i]
    )
    center = layout.centers(x)[i] + shift[:, None] * velocity[i]
    cam = np.einsum("kab,kb->ka", rotation, layout.points(x)[j] - center)
    z = np.where(np.abs(cam[:, 2]) < 1e-9, 1e-9, cam[:, 2])
    return (cam[:, :2] / z[:, None] - obs.normalized) * obs.focal[:, None]


def _jacobian(x, obs: Observations, layout: _Layout, motion, readout, residual) -> csr_matrix:
    """The (2K, P) Jacobian of _reprojection by forward differences in ten evaluations: an
    observation depends on one image's six parameters, one point's three and the readout,
    so one coordinate of every image (or every point) is stepped at once and each
    observation's change is its own image's (point's) derivative."""
    n, m, k = layout.n, layout.m, len(obs.image)
    rows, cols, vals = [], [], []
    r0 = residual.ravel()
    obs_rows = np.arange(2 * k)

    def add(columns, per_observation, step: float) -> None:
        probe = x.copy()
        probe[columns] += step
        d = (_reprojection(probe, obs, layout, motion, readout).ravel() - r0) / step
        rows.append(obs_rows)
        cols.append(np.repeat(per_observation, 2))
        vals.append(d)

    scale = max(1.0, float(np.abs(layout.centers(x)).max(initial=0.0)))
    for d in range(3):
        add(3 * np.arange(n) + d, 3 * obs.image + d, 1e-6)
        add(3 * n + 3 * np.arange(n) + d, 3 * n + 3 * obs.image + d, 1e-6 * scale)
        add(layout.poses + 3 * np.arange(m) + d, layout.poses + 3 * obs.point + d, 1e-6 * scale)
    if layout.estimate:
        add(np.array([6 * n]), np.full(k, 6 * n), 1e-6)
    return csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(2 * k, layout.size),
    )


def _reduce(normal, diagonal, poses: int):
    """The Schur complement of (normal with `diagonal` on its diagonal) on the points: their
    block is 3x3 block-diagonal (a point's observations touch only that point), so it
    inverts point by point, leaving a dense system over the poses (and the readout).
    Returns (reduced (P, P) dense, pose-point block, inverse point block)."""
    normal = normal.tocsr().astype(np.float64)
    normal.setdiag(diagonal)
    a = normal[:poses, :poses].toarray()
    b = normal[:poses, poses:]
    c = normal[poses:, poses:].tocoo()
    m = (normal.shape[0] - poses) // 3
    blocks = np.zeros((m, 3, 3))
    blocks[c.row // 3, c.row % 3, c.col % 3] = c.data
    blocks += np.eye(3) * 1e-12
    inverse = np.linalg.inv(blocks)
    rows = np.repeat(np.arange(3 * m), 3)
    cols = (np.arange(3 * m) // 3 * 3)[:, None] + np.arange(3)
    c_inv = csr_matrix((inverse.reshape(-1), (rows, cols.reshape(-1))), shape=(3 * m, 3 * m))
    return a - (b @ c_inv @ b.T).toarray(), b, c_inv


def _schur_solve(normal, diagonal, gradient, poses: int) -> npt.NDArray[np.float64]:
    """Solve (normal with `diagonal` on its diagonal) step = gradient (see _reduce)."""
    reduced, b, c_inv = _reduce(normal, diagonal, poses)
    g_pose, g_point = gradient[:poses], gradient[poses:]
    step_pose = np.linalg.solve(reduced, g_pose - b @ (c_inv @ g_point))
    step_point = c_inv @ (g_point - b.T @ step_pose)
    return np.concatenate([step_pose, step_point])


def _normal_equations(
    x, obs: Observations, layout: _Layout, motion, readout, params, residual=None
):
    """(normal matrix J^T W J, gradient J^T W r, residual (K, 2), weights (2K,)) at x, with
    the Huber loss's IRLS weights; the pose prior is added by the caller. `residual`: the
    reprojection residual at x when the caller already has it."""
    if residual is None:
        residual = _reprojection(x, obs, layout, motion, readout)
    norm = np.linalg.norm(residual, axis=1)
    s = params.loss_px
    weight = np.repeat(np.where(norm <= s, 1.0, s / np.maximum(norm, 1e-12)), 2)
    jac = _jacobian(x, obs, layout, motion, readout, residual)
    jtw = jac.T.multiply(weight).tocsr()
    return jtw @ jac, jtw @ residual.ravel(), residual, weight


def _readout_sigma(
    obs: Observations, layout: _Layout, motion, tau: float, params, prior_weight
) -> float:
    """The readout's standard error (s) at the solution: the Gauss-Newton covariance of the
    readout with poses and points marginalised (inverse Schur complement), scaled by the
    weighted residual variance."""
    x = layout.pack(obs, tau)
    normal, _, residual, weight = _normal_equations(x, obs, layout, motion, None, params)
    prior = np.zeros(layout.size)
    prior[: 6 * layout.n] = prior_weight**2
    reduced, _, _ = _reduce(normal, normal.diagonal() + prior, layout.poses)
    dof = max(residual.size - layout.size, 1)
    variance = float((weight * residual.ravel() ** 2).sum()) / dof
    covariance = np.linalg.pinv(reduced)
    return float(np.sqrt(max(covariance[6 * layout.n, 6 * layout.n], 0.0) * variance))


def _solve(x0, obs: Observations, layout: _Layout, motion, readout, params, prior_weight):
    """Levenberg-Marquardt on the Huber-weighted reprojection error (IRLS weights), with a
    weak prior pulling every pose towards where SfM put it: it pins the similarity the
    images cannot see (seven free directions) without moving what they constrain."""
    anchor = x0.copy()
    prior = np.zeros(layout.size)
    prior[: 6 * layout.n] = prior_weight**2
    s = params.loss_px

    def cost(x, residual) -> float:
        norm = np.linalg.norm(residual, axis=1)
        huber = np.where(norm <= s, norm**2, 2 * s * norm - s**2)
        return float(huber.sum() + (prior * (x - anchor) ** 2).sum())

    x = x0.copy()
    residual = _reprojection(x, obs, layout, motion, readout)
    current = cost(x, residual)
    damping = 1e-4
    for _ in range(params.max_iterations):
        normal, gradient, _, _ = _normal_equations(
            x, obs, layout, motion, readout, params, residual
        )
        gradient = gradient + prior * (x - anchor)
        base = normal.diagonal() + prior
        relative = 0.0
        for _ in range(10):
            step = -_schur_solve(
                normal, base + damping * np.maximum(base, 1e-9), gradient, layout.poses
            )
            candidate = x + step
            if layout.estimate:
                candidate[6 * layout.n] = np.clip(
                    candidate[6 * layout.n], 0.0, params.max_readout_s
                )
            r = _reprojection(candidate, obs, layout, motion, readout)
            c = cost(candidate, r)
            if c < current:
                relative = (current - c) / max(current, 1e-12)
                x, residual, current = candidate, r, c
                damping = max(damping / 3.0, 1e-9)
                break
            damping *= 4.0
        if relative < 1e-7:
            break
    return x


def _with(obs: Observations, layout: _Layout, x) -> Observations:
    return Observations(
        rotations=rodrigues(layout.delta(x)) @ obs.rotations,
        centers=layout.centers(x).copy(),
        times=obs.times,
        points=layout.points(x).copy(),
        image=obs.image,
        point=obs.point,
        normalized=obs.normalized,
        rows=obs.rows,
        focal=obs.focal,
    )


def _rms(residual: npt.NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def refine(
    obs: Observations, params: RollingShutterParams
) -> tuple[Observations, RollingShutterFit]:
    """Rolling-shutter bundle adjustment of `obs` (see the module docstring): the refined
    observations (rotations, centers, points) and the fit. Deterministic."""
    n, m, k = len(obs.rotations), len(obs.points), len(obs.image)
    estimate = params.readout_s is None
    fixed = _Layout(n, m, False)
    still = (np.zeros((n, 3)), np.zeros((n, 3)))
    before = _rms(_reprojection(fixed.pack(obs, 0.0), obs, fixed, still, 0.0)) if k else 0.0
    if k < params.min_observations or n < 3:
        fit = RollingShutterFit(False, 0.0, estimate, before, before, n, m, k,
                                reason=f"too few observations ({k}) or images ({n})")  # fmt: skip
        return obs, fit
    # The prior is weak: a hundredth of a focal length in pixels per radian (or model
    # unit) of pull on each pose, against hundreds of observations per image.
    prior_weight = 1e-2 * float(np.median(obs.focal))
    layout = _Layout(n, m, estimate)
    current = obs
    tau = 0.5 * params.max_readout_s if estimate else float(params.readout_s)
    for _ in range(params.outer_rounds):
        motion = velocities(current.rotations, current.centers, current.times)
        x = _solve(layout.pack(current, tau), current, layout, motion,
                   None if estimate else tau, params, prior_weight)  # fmt: skip
        tau = layout.tau(x, tau)
        current = _with(current, layout, x)
        if estimate and tau < 0.5 * params.min_readout_s:
            # A global shutter: another round (velocities from the refined poses) would not
            # lift the readout over the threshold, and costs as much again.
            break
    motion = velocities(current.rotations, current.centers, current.times)
    after = _rms(_reprojection(fixed.pack(current, 0.0), current, fixed, motion, tau))
    sigma = _readout_sigma(current, layout, motion, tau, params, prior_weight) if estimate else 0.0
    fit = RollingShutterFit(True, tau, estimate, before, after, n, m, k, readout_sigma_s=sigma)
    if tau < params.min_readout_s:
        reason = "readout below the global-shutter threshold"
        return obs, dataclasses.replace(fit, applied=False, reason=reason)
    if estimate and tau < params.min_readout_sigmas * sigma:
        reason = (
            f"readout {1000 * tau:.1f} ms not significant (standard error {1000 * sigma:.1f} ms, "
            f"need {params.min_readout_sigmas:g} of them): the camera moved too little between "
            "frames to measure it"
        )
        return obs, dataclasses.replace(fit, applied=False, reason=reason)
    return current, fit


def _no_observations() -> Observations:
    three = np.zeros((0, 3))
    none, ints = np.zeros(0), np.zeros(0, dtype=np.int64)
    return Observations(np.zeros((0, 3, 3)), three, none, three, ints, ints, np.zeros((0, 2)),
                        none, none)  # fmt: skip


def observations_from_model(
    model, frame_times: Mapping[str, float]
) -> tuple[Observations, list, list]:
    """The registered images of a pycolmap Reconstruction whose name has a time, as
    Observations, with the image ids and point ids in their array order."""
    images = [
        img
        for img in sorted(model.images.values(), key=lambda im: im.name)
        if img.has_pose and img.name in frame_times
    ]
    index = {img.image_id: a for a, img in enumerate(images)}
    point_ids = sorted(model.points3D.keys())
    point_index = {pid: b for b, pid in enumerate(point_ids)}
    rotations, centers, times = [], [], []
    image_idx, point_idx, normalized, rows, focal = [], [], [], [], []
    for img in images:
        pose = img.cam_from_world()
        rotation = np.asarray(pose.rotation.matrix())
        rotations.append(rotation)
        centers.append(-rotation.T @ np.asarray(pose.translation))
        times.append(frame_times[img.name])
        camera = img.camera
        xy, ids = [], []
        for p2d in img.points2D:
            if p2d.has_point3D() and p2d.point3D_id in point_index:
                xy.append(p2d.xy)
                ids.append(point_index[p2d.point3D_id])
        if not xy:
            continue
        xy = np.asarray(xy, dtype=np.float64)
        normalized.append(np.asarray(camera.cam_from_img(xy), dtype=np.float64))
        image_idx.append(np.full(len(xy), index[img.image_id]))
        point_idx.append(np.asarray(ids))
        rows.append(xy[:, 1] / camera.height - 0.5)
        focal.append(
            np.full(len(xy), float(np.mean(camera.focal_length_x + camera.focal_length_y) / 2))
        )
    if not image_idx:
        return _no_observations(), [], []
    image_idx, point_idx = np.concatenate(image_idx), np.concatenate(point_idx)
    # Only points seen from two of these images constrain anything.
    seen = np.bincount(point_idx, minlength=len(point_ids)) >= 2
    keep = seen[point_idx]
    renumber = np.cumsum(seen) - 1
    point_ids = [pid for pid, s in zip(point_ids, seen, strict=True) if s]
    obs = Observations(
        rotations=np.stack(rotations),
        centers=np.stack(centers),
        times=np.asarray(times, dtype=np.float64),
        points=np.array([np.asarray(model.points3D[pid].xyz) for pid in point_ids]).reshape(-1, 3),
        image=image_idx[keep].astype(np.int64),
        point=renumber[point_idx[keep]].astype(np.int64),
        normalized=np.concatenate(normalized)[keep],
        rows=np.concatenate(rows)[keep],
        focal=np.concatenate(focal)[keep],
    )
    return obs, [img.image_id for img in images], point_ids
