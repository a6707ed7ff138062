"""Synthetic object captures: one library object resting on a textured table, filmed along a
seeded hand-held orbit around it with pybullet's TinyRenderer (as services.synthetic.capture
films a workspace), written as capture.mp4 plus ground_truth.json (mesh path, pose, size)."""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.assets import color_from_name, get_asset
from services.assets import rgba as color_rgba
from services.core.camera import Matrix4
from services.core.errors import InvalidInput
from services.core.scene import Support
from services.synthetic import textures as tex
from services.synthetic.capture import FPS, _encode_video, _intrinsics_dict, _rounded
from services.synthetic.orbit import HandHeldOrbit, phone_intrinsics

OBJECT_GROUND_TRUTH_VERSION = 1
# The table the object rests on: its top face is the plane z = 0 of the table frame.
_TABLE = Support(size_m=(1.2, 0.9, 0.04), center_xy=(0.0, 0.0), top_z=0.0)


@dataclass(frozen=True)
class ObjectCaptureResult:
    """What synthesize_object_capture wrote (paths inside out_dir) and what it cost (s)."""

    out_dir: Path
    video: Path
    ground_truth: Path
    asset: str
    seed: int
    frames: int
    size: tuple[int, int]
    render_s: float
    total_s: float

    def summary(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "video": self.video.name,
            "asset": self.asset,
            "seed": self.seed,
            "frames": self.frames,
            "size": list(self.size),
            "render_s": round(self.render_s, 2),
            "total_s": round(self.total_s, 2),
        }


def _object_texture(rng: np.random.Generator, rgb: tuple[float, float, float]) -> tex.Rgb:
    """The object's colour modulated by blotchy fractal noise and small spots (the surface
    detail a real fruit or painted block carries, which SfM and splat training need)."""
    noise = tex.fractal_noise(rng, (256, 384), base_cells=6, octaves=5)
    base = np.asarray(rgb[:3]) * 255.0
    img = base[None, None, :] * (0.55 + 0.7 * noise[..., None])
    spots = rng.random((256, 384)) < 0.004
    img[spots] *= 0.35
    return np.clip(img, 0, 255).astype(np.uint8)


def _yaw_pose(yaw: float, translation: tuple[float, float, float]) -> Matrix4:
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    out[:3, 3] = translation
    return out


def synthesize_object_capture(
    asset_name: str,
    out_dir: str | Path,
    *,
    seed: int,
    size_m: tuple[float, float, float] | None = None,
    duration_s: float = 15.0,
    size: tuple[int, int] = (480, 360),
) -> ObjectCaptureResult:
    """Film library asset `asset_name` (at `size_m`, meters, asset frame; default its native
    size) resting on a textured table at a seeded yaw, along a seeded hand-held orbit of about
    340 degrees around it, and write out_dir/capture.mp4 (H.264, 30 fps, `size` pixels) and
    out_dir/ground_truth.json: the asset's mesh path (asset frame, native size), the per-axis
    scale, table_from_object (4x4; the table top is z = 0 of the table frame, meters), the
    video intrinsics and per-frame camera-to-table poses (OpenCV axes). Deterministic for a
    seed. Raises InvalidInput on an unknown asset or a bad duration, size or seed."""
    import pybullet as p

    from services.synthetic.world import CaptureWorld

    started = time.perf_counter()
    width, height = size
    if not 1.0 <= duration_s <= 60.0:
        raise InvalidInput("duration_s must be between 1 and 60 seconds")
    if width % 2 or height % 2 or not (32 <= width <= 1920 and 32 <= height <= 1920):
        raise InvalidInput(f"size must be even and 32-1920 pixels per side, got {width}x{height}")
    if not 0 <= seed < 2**63:
        raise InvalidInput("seed must be a non-negative integer")
    try:
        asset = get_asset(asset_name)
    except Exception as exc:
        raise InvalidInput(f"unknown asset {asset_name!r}: {exc}") from None
    dims = tuple(float(v) for v in (size_m or asset.native_size_m))
    scale = asset.scale_for(dims)
    pose_seed, path_seed, camera_seed, world_seed = np.random.SeedSequence(seed).spawn(4)
    pose_rng = np.random.default_rng(pose_seed)
    table_from_object = _yaw_pose(
        pose_rng.uniform(-math.pi, math.pi),
        (pose_rng.uniform(-0.05, 0.05), pose_rng.uniform(-0.05, 0.05), dims[2] / 2),
    )
    longest = max(dims)
    distance = (max(0.12, 2.2 * longest), max(0.16, 3.0 * longest))
    centre = table_from_object[:3, 3].copy()
    aim = centre - np.array([0.0, 0.0, dims[2] / 4])
    orbit = HandHeldOrbit.draw(
        np.random.default_rng(path_seed),
        centre=centre,
        aim=aim,
        duration_s=duration_s,
        distance_m=distance,
    )
    # All the way round (a user walks around the object), leaving a gap so the last frame is
    # not the first; the wobble amplitudes are for a workspace a metre away: scale them down.
    direction = math.copysign(1.0, orbit.arc_rad)
    shrink = distance[0] / 0.9
    orbit = dataclasses.replace(
        orbit,
        arc_rad=direction * math.radians(340.0),
        sway=_scaled(orbit.sway, shrink),
        tremor=_scaled(orbit.tremor, shrink),
        aim_wobble=_scaled(orbit.aim_wobble, shrink),
    )
    intrinsics = phone_intrinsics(np.random.default_rng(camera_seed), width, height)
    frames = round(duration_s * FPS)

    world_rng = np.random.default_rng(world_seed)
    world = CaptureWorld(client=p.connect(p.DIRECT), world_from_base=np.eye(4))
    try:
        with tempfile.TemporaryDirectory(prefix="dream-object-capture-") as tmp:
            scratch = Path(tmp)
            world._add_room(world_rng, scratch, _TABLE)
            world._add_table(world_rng, scratch, _TABLE)
            import trimesh

            mesh = trimesh.load(asset.visual_mesh, force="mesh")
            vertices = np.asarray(mesh.vertices) * scale
            color = color_rgba(color_from_name(asset_name) or asset.default_color)
            world._add_mesh(
                scratch,
                "object",
                vertices,
                np.asarray(mesh.faces),
                table_from_object,
                _object_texture(world_rng, color[:3]),
                None,
            )
        t0 = time.perf_counter()
        poses = [orbit.pose_at(i / FPS) for i in range(frames)]
        images = [world.render(pose, intrinsics)[0] for pose in poses]
        render_s = time.perf_counter() - t0
    finally:
        world.close()

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    video = out / "capture.mp4"
    _encode_video(video, images, FPS)
    truth = {
        "version": OBJECT_GROUND_TRUTH_VERSION,
        "seed": seed,
        "asset": asset_name,
        "mesh_path": str(asset.visual_mesh),
        "mesh_frame": "asset frame at native size: meters, z up, bounding-box centre at 0",
        "size_m": list(dims),
        "scale": [float(v) for v in scale],
        "table_from_object": _rounded(table_from_object),
        "support_plane": "z = 0 of the table frame, +z up",
        "fps": FPS,
        "size": [width, height],
        "camera_axes": "OpenCV: x right, y down, z forward",
        "frames": [
            {
                "index": i,
                "intrinsics": _intrinsics_dict(intrinsics),
                "table_from_camera": _rounded(pose),
            }
            for i, pose in enumerate(poses)
        ],
    }
    truth_path = out / "ground_truth.json"
    truth_path.write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return ObjectCaptureResult(
        out_dir=out,
        video=video,
        ground_truth=truth_path,
        asset=asset_name,
        seed=seed,
        frames=frames,
        size=(width, height),
        render_s=render_s,
        total_s=time.perf_counter() - started,
    )


def _scaled(wobble, factor: float):
    return dataclasses.replace(wobble, amplitudes=wobble.amplitudes * factor)


def true_object_mesh(
    truth: dict[str, Any], *, frame: str = "table"
) -> tuple[npt.NDArray, npt.NDArray]:
    """The ground-truth mesh of an object capture (vertices (V, 3), faces (F, 3), meters):
    frame "table": as filmed, the table top at z = 0; "object": unturned, centred in x/y and
    resting on z = 0 (the frame a reconstruction is compared in)."""
    import trimesh

    mesh = trimesh.load(truth["mesh_path"], force="mesh")
    vertices = np.asarray(mesh.vertices) * np.asarray(truth["scale"])
    pose = np.asarray(truth["table_from_object"])
    if frame == "object":
        return vertices + np.array([0.0, 0.0, pose[2, 3]]), np.asarray(mesh.faces)
    return vertices @ pose[:3, :3].T + pose[:3, 3], np.asarray(mesh.faces)
