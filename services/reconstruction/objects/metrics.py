"""An object reconstruction against its ground truth, both in the object frame (meters, resting
on z = 0): the yaw and x/y shift that best align them (the object frame's heading is the
footprint's major axis, so only defined up to a half turn), symmetric Chamfer as a fraction
of the true longest extent, the volume ratio, and the silhouette IoU of the reconstructed
splat against the true mesh from 8 views around it."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from services.core.camera import look_at
from services.renderer import Camera, GaussianSet, render, transform_gaussians


def sample_surface(vertices, faces, count: int, seed: int) -> npt.NDArray[np.float64]:
    """`count` points uniformly by area on a triangle mesh (vertices (V, 3), faces (F, 3))."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


def chamfer(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """Symmetric Chamfer distance (meters): the mean of the two mean nearest-neighbour
    distances, a -> b and b -> a."""
    return 0.5 * float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _yaw(theta: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def align_yaw(
    moving: npt.NDArray[np.float64], fixed: npt.NDArray[np.float64], *, iterations: int = 20
) -> npt.NDArray[np.float64]:
    """The 4x4 rotation about z plus x/y shift taking `moving` (N, 3) onto `fixed` (M, 3):
    a 5-degree yaw search for the smallest Chamfer, then ICP restricted to yaw and x/y
    (the support and the scale are shared, so z, tilt and scale stay)."""
    fixed_tree = cKDTree(fixed)
    best = min(
        np.radians(np.arange(0, 360, 5)),
        key=lambda t: fixed_tree.query(moving @ _yaw(t).T)[0].mean(),
    )
    pose = np.eye(4)
    pose[:3, :3] = _yaw(best)
    for _ in range(iterations):
        moved = moving @ pose[:3, :3].T + pose[:3, 3]
        _, idx = fixed_tree.query(moved)
        p, q = moved[:, :2], fixed[idx, :2]
        pc, qc = p.mean(0), q.mean(0)
        h = (p - pc).T @ (q - qc)
        u, _, vt = np.linalg.svd(h)
        r = vt.T @ u.T
        if np.linalg.det(r) < 0:
            vt[-1] *= -1
            r = vt.T @ u.T
        step = np.eye(4)
        step[:2, :2] = r
        step[:2, 3] = qc - r @ pc
        pose = step @ pose
    return pose


def eight_views(longest_m: float, centre_z: float, size: int = 128) -> list[Camera]:
    """Cameras every 45 degrees of azimuth at 30 degrees elevation, 2.5 longest extents from
    the object's centre, looking at it (object frame, OpenCV axes)."""
    distance = 2.5 * longest_m
    f = 0.5 * size / math.tan(math.radians(20))
    cams = []
    target = np.array([0.0, 0.0, centre_z])
    for k in range(8):
        az = math.radians(45 * k)
        el = math.radians(30)
        eye = target + distance * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        pose = look_at(eye, target)
        cams.append(Camera(f, f, (size - 1) / 2, (size - 1) / 2, size, size, pose))
    return cams


def mesh_silhouette(vertices, faces, camera: Camera) -> npt.NDArray[np.bool_]:
    """Pixels (H, W) covered by the mesh seen by `camera` (every triangle filled)."""
    from PIL import Image, ImageDraw

    pose = np.asarray(camera.world_from_camera)
    local = (np.asarray(vertices) - pose[:3, 3]) @ pose[:3, :3]
    z = np.maximum(local[:, 2], 1e-9)
    uv = np.stack(
        [camera.fx * local[:, 0] / z + camera.cx, camera.fy * local[:, 1] / z + camera.cy], 1
    )
    img = Image.new("1", (camera.width, camera.height), 0)
    draw = ImageDraw.Draw(img)
    # PIL fills pixel (i, j) when its centre (i, j) is inside: the renderer's convention.
    for tri in np.asarray(faces):
        draw.polygon([tuple(p) for p in uv[tri]], fill=1)
    return np.asarray(img, dtype=bool)


def silhouette_iou(
    splat: GaussianSet, vertices, faces, cameras: list[Camera], *, alpha: float = 0.5
) -> list[float]:
    """Per camera, IoU of the splat's silhouette (accumulated opacity > alpha, numba backend)
    with the mesh's."""
    out = []
    for cam in cameras:
        rendered = render(splat, cam, backend="numba").alpha.detach().cpu().numpy() > alpha
        truth = mesh_silhouette(vertices, faces, cam)
        union = np.logical_or(rendered, truth).sum()
        out.append(float(np.logical_and(rendered, truth).sum() / union) if union else 0.0)
    return out


def scale_ratio_to_truth(
    sfm_centres: npt.NDArray[np.float64], true_centres: npt.NDArray[np.float64], scale: float
) -> float:
    """The fitted metric scale (SfM units -> meters) over the truth's: the ratio of the
    same frames' camera centres' spread about their means, true (meters, (N, 3)) over SfM
    ((N, 3), SfM units), the least-squares scale of a similarity between the two clouds.
    Above 1 the reconstruction is too big by that factor in every axis, whatever its shape
    (its volume by the cube), so the volume ratio splits into the scale's part and the
    shape's."""
    a = np.asarray(sfm_centres, dtype=np.float64)
    b = np.asarray(true_centres, dtype=np.float64)
    if len(a) != len(b) or len(a) < 3:
        raise ValueError("need the same three or more frames' centres from both")
    spread_a = float(((a - a.mean(0)) ** 2).sum())
    if spread_a <= 0:
        raise ValueError("the SfM camera centres do not spread")
    return float(scale / np.sqrt(((b - b.mean(0)) ** 2).sum() / spread_a))


def compare_to_truth(
    mesh_vertices,
    mesh_faces,
    splat: GaussianSet,
    true_vertices,
    true_faces,
    *,
    samples: int = 20_000,
    seed: int = 0,
) -> dict[str, float | list[float]]:
    """The acceptance metrics of one reconstruction (object frame, meters) against the true
    mesh placed in its own object frame (centred in x/y, lowest point at z = 0):
    chamfer_fraction (symmetric Chamfer over the true longest extent), volume_ratio
    (reconstructed / true), silhouette_iou (8 views, mean and per view), and the yaw of the
    alignment found."""
    import trimesh

    true_v = np.asarray(true_vertices, dtype=np.float64).copy()
    lo, hi = true_v.min(0), true_v.max(0)
    true_v -= [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    longest = float((hi - lo).max())
    rec = sample_surface(mesh_vertices, mesh_faces, samples, seed)
    ref = sample_surface(true_v, true_faces, samples, seed + 1)
    pose = align_yaw(rec, ref)
    aligned = rec @ pose[:3, :3].T + pose[:3, 3]
    rec_volume = abs(trimesh.Trimesh(mesh_vertices, mesh_faces, process=False).volume)
    true_volume = abs(trimesh.Trimesh(true_v, true_faces, process=False).volume)
    moved = transform_gaussians(splat, pose)
    ious = silhouette_iou(moved, true_v, true_faces, eight_views(longest, (hi - lo)[2] / 2))
    return {
        "chamfer_m": chamfer(aligned, ref),
        "chamfer_fraction": chamfer(aligned, ref) / longest,
        "volume_ratio": float(rec_volume / true_volume),
        "silhouette_iou": float(np.mean(ious)),
        "silhouette_iou_per_view": [round(v, 4) for v in ious],
        "alignment_yaw_deg": float(math.degrees(math.atan2(pose[1, 0], pose[0, 0]))),
        "true_longest_m": longest,
    }
