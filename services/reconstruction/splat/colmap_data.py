"""A COLMAP model in splat-training form: registered frames' image paths, their renderer cameras
(COLMAP pinhole -> integer pixel centres, SfM world frame) and the SfM points with colours."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from PIL import Image

from services.core.geometry import invert_rigid
from services.renderer import Camera

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class ColmapTrainingData:
    """Registered frames of a COLMAP model in training form: image paths sorted by name
    (time order), their cameras (OpenCV convention, SfM world frame) and the SfM points
    (M, 3) with colours (M, 3) in [0, 1]."""

    image_paths: list[Path]
    cameras: list[Camera]
    points: np.ndarray
    colors: np.ndarray
    warnings: list[str] = field(default_factory=list)


def camera_from_colmap(colmap_camera, cam_from_world: np.ndarray) -> Camera:
    """A renderer Camera from a pycolmap camera and the image's 3x4 (or 4x4) cam_from_world
    rigid transform: intrinsics with the principal point moved from COLMAP's convention
    (first pixel centre at 0.5) to integer pixel centres, pose inverted to world_from_camera.
    Distortion parameters are ignored (pinhole)."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(cam_from_world, dtype=np.float64)[:3, :4]
    world_from_camera = invert_rigid(m)
    return Camera(
        fx=float(colmap_camera.focal_length_x),
        fy=float(colmap_camera.focal_length_y),
        cx=float(colmap_camera.principal_point_x) - 0.5,
        cy=float(colmap_camera.principal_point_y) - 0.5,
        width=int(colmap_camera.width),
        height=int(colmap_camera.height),
        world_from_camera=world_from_camera,
    )


def colmap_training_data(model, images_dir: str | Path) -> ColmapTrainingData:
    """Cameras, image paths and SfM points of every registered image of `model` (a
    pycolmap.Reconstruction or the path of a COLMAP sparse model folder) whose file is in
    images_dir."""
    if not isinstance(model, pycolmap.Reconstruction):
        path = Path(model)
        if not path.is_dir():
            raise ValueError(f"no COLMAP model folder at {path}")
        model = pycolmap.Reconstruction(str(path))
    images_dir = Path(images_dir)
    warnings: list[str] = []
    paths, cameras = [], []
    for image in sorted(model.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        path = images_dir / image.name
        if not path.is_file():
            raise ValueError(f"registered image {image.name} is not in {images_dir}")
        colmap_camera = model.cameras[image.camera_id]
        if colmap_camera.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            note = f"camera {image.camera_id} is {colmap_camera.model_name}: distortion ignored"
            if note not in warnings:
                warnings.append(note)
        rigid = image.cam_from_world
        rigid = rigid() if callable(rigid) else rigid
        camera = camera_from_colmap(colmap_camera, rigid.matrix())
        with Image.open(path) as im:
            size = im.size
        if size != (camera.width, camera.height):
            camera = camera.scaled(*size)  # frames resized after SfM: same field of view
        paths.append(path)
        cameras.append(camera)
    if not cameras:
        raise ValueError("the COLMAP model has no registered images")
    pts = list(model.points3D.values())
    if not pts:
        raise ValueError("the COLMAP model has no 3D points to initialise the splat from")
    points = np.array([p.xyz for p in pts], dtype=np.float64)
    colors = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    for note in warnings:
        log.warning("colmap_training_data: %s", note)
    return ColmapTrainingData(paths, cameras, points, colors, warnings)
