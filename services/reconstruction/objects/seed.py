"""Extra splat seeds for an object capture: points of a coarse photo-consistent hull above the
support plane. SfM finds few points on a weakly textured object (a uniformly coloured block:
26 Gaussians left on it after training, peach: 180), and 3DGS densification grows nothing
where it has no seed, so the object is missing from the splat. A point of the volume above
the support that every camera sees in the same colour is on or inside the object (or on the
table); a point in the air sees a different piece of background from each view. The
consistent ones seed the splat with their mean colour."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.reconstruction.objects.segment import fit_support_plane, orbit_centre
from services.renderer import Camera


@dataclass(frozen=True)
class HullSeeds:
    """points (M, 3, SfM frame) and colors (M, 3, [0, 1]) of the photo-consistent candidates;
    candidates: how many were tested; plane_found: whether a support plane was fitted."""

    points: npt.NDArray[np.float64]
    colors: npt.NDArray[np.float64]
    candidates: int
    plane_found: bool


def _small_images(paths: Sequence[Path], width: int) -> list[npt.NDArray[np.float64]]:
    from PIL import Image

    out = []
    for path in paths:
        with Image.open(path) as im:
            im = im.convert("RGB")
            height = max(1, round(im.height * width / im.width))
            out.append(np.asarray(im.resize((width, height), Image.BILINEAR), np.float64) / 255)
    return out


def hull_seed_points(
    sfm_points: npt.NDArray[np.float64],
    cameras: Sequence[Camera],
    image_paths: Sequence[Path],
    *,
    count: int = 4000,
    radius: float = 0.4,
    height: float = 0.5,
    max_std: float = 0.07,
    min_height: float = 0.02,
    min_view_fraction: float = 0.6,
    plane_threshold: float = 0.006,
    seed: int = 0,
    image_width: int = 160,
) -> HullSeeds:
    """Up to `count` seeds: candidates drawn uniformly (seeded) in the cylinder of `radius`
    and `height` (fractions of the median camera distance to the orbit centre) standing on
    the support plane (RANSAC on sfm_points) under the orbit centre, from min_height up (the
    table itself has SfM points; just above it, uniform wood looks consistent too), kept
    when they land inside at least min_view_fraction of the views and the colour they land
    on varies by at most max_std (per-channel standard deviation, mean over channels,
    [0, 1]) across them; beyond `count`, the most consistent."""
    empty = HullSeeds(np.zeros((0, 3)), np.zeros((0, 3)), 0, False)
    if count <= 0 or not cameras:
        return empty
    centre = orbit_centre(cameras)
    centres = np.array([np.asarray(c.world_from_camera)[:3, 3] for c in cameras])
    scale_ref = float(np.median(np.linalg.norm(centres - centre, axis=1)))
    near = sfm_points[np.linalg.norm(sfm_points - centre, axis=1) <= scale_ref]
    plane = fit_support_plane(near, centres, plane_threshold * scale_ref, seed=seed)
    if plane is None:
        return empty
    n = plane.normal
    foot = centre - plane.height(centre[None])[0] * n
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    rng = np.random.default_rng(seed)
    total = 12 * count
    r = radius * scale_ref * np.sqrt(rng.random(total))
    phi = rng.uniform(0, 2 * np.pi, total)
    h = scale_ref * rng.uniform(min_height, height, total)
    cand = foot + np.outer(r * np.cos(phi), u) + np.outer(r * np.sin(phi), v) + np.outer(h, n)
    images = _small_images(image_paths, image_width)
    total_c = np.zeros((total, 3))
    total_sq = np.zeros((total, 3))
    views = np.zeros(total, dtype=np.int64)
    for cam, img in zip(cameras, images, strict=True):
        pose = np.asarray(cam.world_from_camera)
        local = (cand - pose[:3, 3]) @ pose[:3, :3]
        z = local[:, 2]
        hh, ww = img.shape[:2]
        sx, sy = ww / cam.width, hh / cam.height
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.rint((cam.fx * local[:, 0] / z + cam.cx) * sx)
            py = np.rint((cam.fy * local[:, 1] / z + cam.cy) * sy)
        inside = (z > 0) & (px >= 0) & (px < ww) & (py >= 0) & (py < hh)
        colour = img[py[inside].astype(np.int64), px[inside].astype(np.int64)]
        total_c[inside] += colour
        total_sq[inside] += colour**2
        views += inside
    seen = views >= max(3, min_view_fraction * len(cameras))
    mean = total_c / np.maximum(views, 1)[:, None]
    std = np.sqrt(np.maximum(total_sq / np.maximum(views, 1)[:, None] - mean**2, 0)).mean(1)
    keep = np.flatnonzero(seen & (std <= max_std))
    if len(keep) > count:  # the most consistent: inside the object before the air around it
        keep = np.sort(keep[np.argsort(std[keep], kind="stable")[:count]])
    return HullSeeds(cand[keep], mean[keep], total, True)
