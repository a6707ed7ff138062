"""reconstruct_object: one object-capture video to a metric object splat, a watertight visual
mesh and convex collision pieces in the object frame, with gates a user can act on (the
`object` stage's code, also run by `dream object reconstruct` and bench/objects.py)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from services.core.errors import StageError
from services.reconstruction.align.gates import GateResult, failure_message
from services.reconstruction.frames import frame_times, run_ingest
from services.reconstruction.objects.collision import collision_pieces
from services.reconstruction.objects.frame import ObjectFrame, extent_ratio_error, object_frame
from services.reconstruction.objects.mesh import (
    carve_occupancy,
    inside_occupancy,
    occupancy_mesh,
    poisson_object_mesh,
    write_obj,
)
from services.reconstruction.objects.params import ObjectGates, ObjectParams, ObjectResult
from services.reconstruction.objects.seed import hull_seed_points
from services.reconstruction.objects.segment import Segmentation, orbit_centre, segment_object
from services.reconstruction.sfm import load_sfm_result, run_sfm
from services.reconstruction.splat.colmap_data import colmap_training_data
from services.reconstruction.splat.trainer import train_splats
from services.renderer import (
    Camera,
    GaussianSet,
    read_ply,
    render,
    subset,
    transform_gaussians,
    write_ply,
)
from services.renderer.gaussians import quaternion_to_matrix

# progress(fraction of the work done in [0, 1], what it is doing)
Progress = Callable[[float, str], None]
NO_OBJECT = "no object separates from the support"
FILM_HINT = (
    "film the object alone in the middle of a flat, textured surface (a table, not a cloth), "
    "walking all the way round it at about 2-3 object lengths, the object filling a third "
    "of the frame"
)


def _quiet(fraction: float, message: str) -> None:
    """The default progress: report nothing."""


def registered_gate(gates: ObjectGates, registered: int, frames: int) -> GateResult:
    value = registered / max(frames, 1)
    passed = value >= gates.min_registered_fraction
    message = (
        f"registered frames {registered} of {frames} ({100 * value:.0f} %) "
        f"{'>=' if passed else '<'} {100 * gates.min_registered_fraction:.0f} %"
    )
    if not passed:
        message += (
            ": SfM could not place most frames; film slower, with the textured surface in view"
        )
    return GateResult(
        "registered_fraction", value, gates.min_registered_fraction, "min", passed, message
    )


def cluster_gate(gates: ObjectGates, count: int) -> GateResult:
    passed = count >= gates.min_object_gaussians
    message = (
        f"object cluster {count} Gaussians {'>=' if passed else '<'} {gates.min_object_gaussians}"
    )
    if not passed:
        message = f"{NO_OBJECT} ({message}): {FILM_HINT}"
    return GateResult(
        "object_cluster_size",
        float(count),
        float(gates.min_object_gaussians),
        "min",
        passed,
        message,
    )


def watertight_gate(watertight: bool) -> GateResult:
    message = (
        "visual mesh is watertight"
        if watertight
        else (
            "visual mesh is not watertight: the object's surface has holes (parts never filmed); "
            "film it from higher and lower, all the way round"
        )
    )
    return GateResult("mesh_watertight", float(watertight), 1.0, "min", watertight, message)


def extent_gate(
    gates: ObjectGates, extent_m: Sequence[float], size_m: Sequence[float]
) -> GateResult:
    error = extent_ratio_error(extent_m, size_m)
    measured = " x ".join(f"{100 * v:.1f}" for v in extent_m)
    if error is None:
        return GateResult(
            "extent_ratio_error", None, gates.max_extent_ratio_error, "max", True,
            f"measured {measured} cm; only the longest extent given, proportions not checked",
        )  # fmt: skip
    passed = error <= gates.max_extent_ratio_error
    given = " x ".join(f"{100 * v:.1f}" for v in size_m)
    message = (
        f"measured extent {measured} cm vs size_m {given} cm: proportions off by "
        f"{100 * error:.0f} % {'<=' if passed else '>'} {100 * gates.max_extent_ratio_error:.0f} %"
    )
    if not passed:
        message += (
            ": the segmentation failed (it kept part of the support or of something else, or "
            "lost part of the object); check size_m, then film the object alone on a plain "
            "flat surface with nothing else near it"
        )
    return GateResult(
        "extent_ratio_error", error, gates.max_extent_ratio_error, "max", passed, message
    )


def _scaled_camera(cam: Camera, width: int) -> Camera:
    s = width / cam.width
    height = max(1, round(cam.height * s))
    return Camera(
        cam.fx * s, cam.fy * s, (cam.cx + 0.5) * s - 0.5, (cam.cy + 0.5) * s - 0.5,
        width, height, cam.world_from_camera,
    )  # fmt: skip


def rendered_depths(splat: GaussianSet, cameras: Sequence[Camera], width: int = 160) -> list:
    """The full splat's expected depth (H, W, SfM units; 0 where empty) from each camera, at
    `width` pixels (numba backend)."""
    out = []
    with torch.no_grad():
        for cam in cameras:
            small = _scaled_camera(cam, width)
            result = render(splat, small, backend="numba")
            depth = result.depth.cpu().numpy().astype(np.float64)
            depth[result.alpha.cpu().numpy() < 0.5] = 0.0
            out.append(depth)
    return out


def object_crop_box(
    cam: Camera, centre: np.ndarray, radius: float
) -> tuple[int, int, int, int] | None:
    """The pixel box (x0, y0, x1, y1, end exclusive) of `cam` around a sphere of `radius` at
    `centre` (world frame, SfM units), clipped to the frame; None when the centre is behind
    the camera or the box misses the frame."""
    uv, z = cam.project(centre[None])
    if not (z[0] > 0 and np.isfinite(uv).all()):
        return None
    (u, v), half = uv[0], radius * max(cam.fx, cam.fy) / float(z[0])
    x0, y0 = max(0, int(np.floor(u - half))), max(0, int(np.floor(v - half)))
    x1, y1 = min(cam.width, int(np.ceil(u + half)) + 1), min(cam.height, int(np.ceil(v + half)) + 1)
    return (x0, y0, x1, y1) if x1 - x0 >= 8 and y1 - y0 >= 8 else None


def object_crops(
    image_paths: Sequence[Path], cameras: Sequence[Camera], radius: float, max_width: int
) -> tuple[list[np.ndarray], list[Camera]]:
    """Training views cut to the object: each frame cropped to object_crop_box around the
    orbit centre, `radius` times the median camera distance to it (the whole frame where the
    box misses), and resampled at the scale a max_width-wide frame has (the object keeps the
    pixels it has on a full frame; the rest of the room is never drawn), with each camera's
    principal point shifted and rescaled to match. Images (H, W, 3) float32 in [0, 1]."""
    centre = orbit_centre(cameras)
    reach = radius * float(np.median([np.linalg.norm(c.position - centre) for c in cameras]))
    images, crops = [], []
    for path, cam in zip(image_paths, cameras, strict=True):
        box = object_crop_box(cam, centre, reach) or (0, 0, cam.width, cam.height)
        scale = min(1.0, max_width / cam.width) if max_width else 1.0
        with Image.open(path) as im:
            part = im.convert("RGB").crop(box)
        x0, y0, x1, y1 = box
        size = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
        if size != part.size:
            part = part.resize(size, Image.Resampling.BILINEAR)
        cropped = Camera(
            cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, x1 - x0, y1 - y0, cam.world_from_camera
        )
        images.append(np.asarray(part, dtype=np.float32) / 255.0)
        crops.append(cropped.scaled(*size))
    return images, crops


def covariances(splat: GaussianSet) -> np.ndarray:
    """Each Gaussian's covariance (N, 3, 3, float64): R diag(s^2) R^T."""
    rot = quaternion_to_matrix(splat.rotations.detach().double()).cpu().numpy()
    var = np.exp(2 * splat.log_scales.detach().double().cpu().numpy())
    return np.einsum("nij,nj,nkj->nik", rot, var, rot)


def _opacity(splat: GaussianSet) -> np.ndarray:
    return torch.sigmoid(splat.opacity_logits).detach().cpu().numpy().astype(np.float64)


def object_splat(
    splat: GaussianSet,
    seg: Segmentation,
    frame: ObjectFrame,
    *,
    max_height: float = 0.25,
    min_cos: float = 0.8,
):
    """The object's Gaussians in the object frame (meters): the segmentation's kept ones (the
    cluster less floaters) less the support_like ones (max_height, min_cos)."""
    moved, lying = _kept_in_frame(splat, seg.kept, frame, max_height=max_height, min_cos=min_cos)
    return subset(moved, torch.as_tensor(np.flatnonzero(~lying)))


def _kept_in_frame(
    splat: GaussianSet, kept: np.ndarray, frame: ObjectFrame, *, max_height: float, min_cos: float
) -> tuple[GaussianSet, np.ndarray]:
    """The `kept` Gaussians moved into the object frame (meters) and which of them are
    support_like (max_height, min_cos)."""
    part = subset(splat, torch.as_tensor(kept))
    # ObjectFrame scales after the translation, transform_gaussians before it.
    matrix = frame.object_from_sfm.copy()
    matrix[:3, 3] *= frame.scale
    moved = transform_gaussians(part, matrix, frame.scale)
    return moved, support_like(moved, frame.extent_m[2], max_height=max_height, min_cos=min_cos)


def support_like(
    splat: GaussianSet, height_m: float, *, max_height: float = 0.25, min_cos: float = 0.8
) -> np.ndarray:
    """Per Gaussian (object frame, meters), whether it is a piece of the support grown into
    the cluster: centred in the lowest `max_height` of the object's height and lying flat
    (its thinnest axis within acos(min_cos) of the vertical). Such discs are the table's
    texture and the object's shadow; the object's own Gaussians there stand on its sides."""
    q = torch.nn.functional.normalize(splat.rotations.detach().double(), dim=1)
    w, x, y, z = q.unbind(1)
    # Third row of the rotation matrix of each wxyz quaternion: the z of each local axis.
    z_of_axes = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)
    thinnest = splat.log_scales.detach().argmin(dim=1)
    vertical = z_of_axes.gather(1, thinnest[:, None])[:, 0].abs().cpu().numpy()
    low = splat.means.detach()[:, 2].cpu().numpy() < max_height * height_m
    return low & (vertical >= min_cos)


def cap_scales(
    splat: GaussianSet, max_scale_m: float, which: np.ndarray | None = None
) -> GaussianSet:
    """The splat with every Gaussian's standard deviations capped at max_scale_m (none when
    0), or only those of the Gaussians `which` (bool (N,)) marks: the few large ones trained
    on the object's rim widen its outline."""
    if max_scale_m <= 0:
        return splat
    scales = splat.log_scales.detach()
    capped = torch.clamp(scales, max=float(np.log(max_scale_m)))
    if which is not None:
        capped = torch.where(torch.as_tensor(which)[:, None], capped, scales)
    return dataclasses.replace(splat, log_scales=capped)


def reaching_outside(
    splat: GaussianSet,
    occupied: np.ndarray,
    origin: np.ndarray,
    voxel: float,
    *,
    sigmas: float = 2.0,
) -> np.ndarray:
    """Per Gaussian (object frame), whether the ends of its principal axes at `sigmas`
    standard deviations fall outside the carved occupancy (grown by a voxel): what draws
    beyond the object's visual hull. A uniform face's few large flat Gaussians lie along the
    surface and stay inside (block seed 103: capping every Gaussian left holes in its
    faces, silhouette IoU 0.947 -> 0.871)."""
    rot = quaternion_to_matrix(splat.rotations.detach().double()).cpu().numpy()
    std = np.exp(splat.log_scales.detach().double().cpu().numpy())
    means = splat.means.detach().double().cpu().numpy()
    outside = np.zeros(len(means), dtype=bool)
    for axis in range(3):
        offset = sigmas * rot[:, :, axis] * std[:, axis : axis + 1]
        for sign in (1.0, -1.0):
            ends = means + sign * offset
            outside |= ~inside_occupancy(ends, occupied, origin, voxel)
    return outside


def object_camera(cam: Camera, frame: ObjectFrame) -> Camera:
    """An SfM-frame camera moved into the object frame (meters)."""
    r, t = frame.object_from_sfm[:3, :3], frame.object_from_sfm[:3, 3]
    pose = np.asarray(cam.world_from_camera, dtype=np.float64)
    moved = np.eye(4)
    moved[:3, :3] = r @ pose[:3, :3]
    moved[:3, 3] = frame.scale * (r @ pose[:3, 3] + t)
    return Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, moved)


def _carving_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box the object is carved in (object frame, meters): its Gaussians' 0.5-99.5
    percentile box grown by 8 % of the longest extent (z from the support)."""
    lo, hi = np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)
    margin = 0.08 * float((hi - lo).max())
    return np.array([lo[0] - margin, lo[1] - margin, 0.0]), hi + margin


def _measured_frame(
    splat: GaussianSet,
    means: np.ndarray,
    seg: Segmentation,
    size: tuple[float, ...],
    params: ObjectParams,
) -> ObjectFrame:
    """The object frame and scale from the segmented Gaussians: each reaching
    params.extent_reach_sigmas of its standard deviation beyond its centre, and with
    params.extent_without_support the support-like ones (support_like: the table's texture
    and shadow grown into the cluster, which object_splat drops) left out of the extents."""
    kept = np.asarray(seg.kept)

    def frame_of(index: np.ndarray) -> ObjectFrame:
        cov = None
        if params.extent_reach_sigmas > 0:
            cov = covariances(subset(splat, torch.as_tensor(index)))
        return object_frame(
            means[index], seg.plane, size, covariances=cov, reach_sigmas=params.extent_reach_sigmas
        )

    frame = frame_of(kept)
    if not params.extent_without_support:
        return frame
    _, lying = _kept_in_frame(
        splat, kept, frame,
        max_height=params.segmentation.support_flat_height,
        min_cos=params.segmentation.support_flat_cos,
    )  # fmt: skip
    return frame_of(kept[~lying]) if (~lying).sum() >= 3 else frame


def _write_report(out_dir: Path, body: dict[str, Any]) -> Path:
    path = out_dir / "report.json"
    path.write_text(json.dumps(body, indent=2, default=str) + "\n", encoding="utf-8")
    return path


def _train_capture_splat(data, params: ObjectParams, report: dict[str, Any]):
    """The whole capture's splat (SfM frame), seeded from the SfM points and the
    photo-consistent hull, trained on views cropped to the object (train_crop_radius);
    records the seeds and training pixels in `report`."""
    seeds = hull_seed_points(
        data.points, data.cameras, data.image_paths,
        count=params.seed_points, max_std=params.seed_max_std, seed=params.segmentation.seed,
    )  # fmt: skip
    report["hull_seeds"] = {"points": len(seeds.points), "candidates": seeds.candidates}
    images, train_cameras, splat_params = data.image_paths, data.cameras, params.splat
    if params.train_crop_radius > 0:
        images, train_cameras = object_crops(
            data.image_paths, data.cameras, params.train_crop_radius, params.splat.max_width
        )
        splat_params = dataclasses.replace(params.splat, max_width=0)  # resampled already
    report["train_pixels"] = int(sum(c.width * c.height for c in train_cameras))
    return train_splats(
        images, train_cameras,
        np.concatenate([data.points, seeds.points]), np.concatenate([data.colors, seeds.colors]),
        splat_params,
    )  # fmt: skip


def reconstruct_object(
    video: Path,
    size_m: tuple[float, ...],
    out_dir: Path,
    params: ObjectParams | None = None,
    *,
    progress: Progress = _quiet,
    reuse_work: bool = False,
) -> ObjectResult:
    """Reconstruct the object filmed in `video` (alone on a flat surface, filmed around it) at
    size `size_m` (meters: its longest extent, or all three) into out_dir: splat.ply and
    visual.obj (watertight) in the object frame (meters, centred in x/y, resting face down on
    z = 0), collision/piece_NNN.obj (convex) and report.json (gates with measured values,
    passed, reason; timings; params). Work files go under out_dir/work.

    Returns passed False with the failed gates' reasons (registered frames, watertightness,
    extent proportions). Raises StageError when no object separates from the support
    (report.json written first), InvalidInput on an unreadable video, ValueError on a bad
    size_m. reuse_work: take the SfM model and trained splat an earlier call left under
    out_dir/work (the segmentation, meshing and collision run again with `params`: how
    bench/objects.py --reuse-work measures those settings without retraining)."""
    params = params or ObjectParams()
    size = tuple(float(v) for v in size_m)
    if len(size) not in (1, 3) or not all(v > 0 for v in size):
        raise ValueError("size_m must be one or three positive lengths (meters)")
    out_dir = Path(out_dir)
    work = out_dir / "work"
    work.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    gates: list[GateResult] = []
    report: dict[str, Any] = {"video": str(video), "size_m": list(size), "params": params.to_dict()}
    started = time.perf_counter()

    def finish(passed: bool, reason: str, **fields: Any) -> ObjectResult:
        timings["total_s"] = time.perf_counter() - started
        report.update(
            passed=passed, reason=reason, gates=[g.to_dict() for g in gates], timings_s=timings
        )
        report.update({k: v for k, v in fields.items() if k in ("extent_m", "scale")})
        _write_report(out_dir, report)
        return ObjectResult(passed, reason, tuple(gates), out_dir, timings_s=timings, **fields)

    t = time.perf_counter()
    progress(0.02, "sampling frames")
    ingest = run_ingest(video, work, params.frames)
    frames_dir = work / "frames"
    timings["ingest_s"] = time.perf_counter() - t
    n_frames = len(ingest.report.frames)
    t = time.perf_counter()
    progress(0.08, f"SfM on {n_frames} frames")
    saved_splat = work / "scene_splat.ply"
    reuse = reuse_work and saved_splat.exists() and (work / "sfm" / "sfm_report.json").exists()
    if reuse:
        sfm = load_sfm_result(work / "sfm", frames_dir)
    else:
        # Frame times let SfM estimate a phone's rolling-shutter readout (applied only when it
        # is significant: a global-shutter orbit estimates ~0 ms and is left as it was).
        sfm = run_sfm(
            frames_dir,
            work / "sfm",
            params=params.sfm,
            frame_times=frame_times(ingest.report.frames),
        )
    timings["sfm_s"] = time.perf_counter() - t
    registered = sfm.report.registered if sfm.success else 0
    gates.append(registered_gate(params.gates, registered, n_frames))
    report["sfm"] = sfm.report.to_dict()
    if not gates[-1].passed:
        return finish(False, f"object quality gate failed: {failure_message(gates)}")
    model = sfm.load_model()
    t = time.perf_counter()
    progress(0.25, "training the splat")
    data = colmap_training_data(model, frames_dir)
    if reuse:
        splat = read_ply(saved_splat)
        report["splat"] = {"reused": str(saved_splat)}
    else:
        trained = _train_capture_splat(data, params, report)
        report["splat"] = {
            k: v for k, v in trained.to_dict().items() if k not in ("history", "params")
        }
        if not trained.success:
            return finish(False, f"splat training failed: {trained.reason}")
        splat = trained.gaussians
        write_ply(splat, saved_splat)  # the whole capture, SfM frame
    timings["splat_s"] = time.perf_counter() - t
    t = time.perf_counter()
    progress(0.8, "separating the object from the support")
    cameras = data.cameras
    means = splat.means.detach().cpu().numpy().astype(np.float64)
    depths = rendered_depths(splat, cameras)
    radii = splat.log_scales.detach().max(dim=1).values.exp().cpu().numpy().astype(np.float64)
    seg = segment_object(means, _opacity(splat), cameras, params.segmentation, depths, radii)
    timings["segment_s"] = time.perf_counter() - t
    report["segmentation"] = {
        "support_plane_inliers": None if seg.plane is None else seg.plane.inliers,
        "cluster": len(seg.cluster),
        "kept_after_consistency": len(seg.kept),
        "scale_ref_sfm_units": seg.scale_ref,
    }
    gates.append(cluster_gate(params.gates, len(seg.kept)))
    if seg.plane is None or not gates[-1].passed:
        result = finish(
            False,
            gates[-1].message if seg.plane else f"{NO_OBJECT}: no support plane found: {FILM_HINT}",
        )
        raise StageError(result.reason)
    frame = _measured_frame(splat, means, seg, size, params)
    gates.append(extent_gate(params.gates, frame.extent_m, size))
    obj_splat = object_splat(
        splat, seg, frame,
        max_height=params.segmentation.support_flat_height,
        min_cos=params.segmentation.support_flat_cos,
    )  # fmt: skip
    t = time.perf_counter()
    progress(0.85, "meshing")
    if params.mesh_method == "carve":
        occupied, origin, voxel = carve_occupancy(
            obj_splat,
            [object_camera(cam, frame) for cam in cameras],
            _carving_bounds(frame.apply(means[seg.kept])),
            resolution=params.mesh_resolution,
            width=params.carve_width,
            min_free_views=params.carve_min_free_views,
            alpha=params.carve_alpha,
            max_hole_fraction=params.carve_hole_fraction,
            depth_views=params.carve_depth_views,
            fill_holes=True,
        )
        mesh = occupancy_mesh(occupied, origin, voxel, max_faces=params.mesh_max_faces)
        # Gaussians centred where every view agrees there is nothing are floaters.
        inside = inside_occupancy(obj_splat.means.detach().cpu().numpy(), occupied, origin, voxel)
        report["floaters_cropped"] = int((~inside).sum())
        obj_splat = subset(obj_splat, torch.as_tensor(np.flatnonzero(inside)))
        rim = reaching_outside(obj_splat, occupied, origin, voxel) if params.cap_rim_only else None
        report["rim_capped"] = None if rim is None else int(rim.sum())
    else:
        rim = None
        mesh = poisson_object_mesh(
            frame.apply(means[seg.kept]), depth=params.mesh_depth, max_faces=params.mesh_max_faces
        )
    obj_splat = cap_scales(obj_splat, params.max_scale_fraction * max(frame.extent_m), rim)
    splat_ply = Path(write_ply(obj_splat, out_dir / "splat.ply"))
    visual = out_dir / "visual.obj"
    write_obj(visual, mesh.vertices, mesh.faces)
    timings["mesh_s"] = time.perf_counter() - t
    gates.append(watertight_gate(mesh.watertight))
    report["mesh"] = {
        "method": params.mesh_method,
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        "volume_m3": mesh.volume_m3,
        "extent_m": [float(v) for v in np.ptp(mesh.vertices, axis=0)],
    }
    pieces: list[Path] = []
    if mesh.watertight:
        t = time.perf_counter()
        progress(0.9, "convex decomposition")
        pieces = collision_pieces(
            visual, out_dir / "collision", timeout_s=params.collision_timeout_s
        )
        timings["collision_s"] = time.perf_counter() - t
        report["collision_pieces"] = [p.name for p in pieces]
    failed = [g for g in gates if not g.passed]
    reason = f"object quality gate failed: {failure_message(gates)}" if failed else "reconstructed"
    return finish(
        not failed, reason, splat_ply=splat_ply, visual_mesh=visual, collision_meshes=tuple(pieces),
        extent_m=frame.extent_m, scale=frame.scale,
    )  # fmt: skip
