"""Factories shared by the splat tests: a self-consistency scene (images rendered from a known
random Gaussian set, no SfM), a small training schedule, and the scene as a COLMAP model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from services.reconstruction.splat.params import SplatTrainParams
from services.renderer import Camera, GaussianSet, render
from services.renderer.gaussians import SH_C0

WIDTH, HEIGHT = 96, 72


def make_scene(seed: int = 0, *, gaussians: int = 1500, cameras: int = 16) -> dict:
    """A random ground-truth set filling a 1 m cube, rendered from a ring of cameras at
    1.8 m (96x72, fx 80 px), and an SfM-like start: a third of the true centres with 3 cm
    noise and random (wrong) colours."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.5, 0.5, (gaussians, 3))
    quats = rng.normal(size=(gaussians, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opacity = rng.uniform(0.5, 0.95, gaussians)
    sh = ((rng.uniform(0.05, 0.95, (gaussians, 3)) - 0.5) / SH_C0)[:, None, :]
    truth = GaussianSet(
        *(
            torch.as_tensor(a, dtype=torch.float32)
            for a in (
                means,
                np.log(rng.uniform(0.03, 0.08, (gaussians, 3))),
                quats,
                np.log(opacity / (1.0 - opacity)),
                sh,
            )
        )
    )
    rig = []
    for i in range(cameras):
        angle = 2.0 * math.pi * i / cameras
        eye = (1.8 * math.cos(angle), 1.8 * math.sin(angle), 0.6 + 0.3 * math.sin(3 * angle))
        rig.append(Camera.look_at(eye, (0, 0, 0), width=WIDTH, height=HEIGHT, fx=80.0))
    images = [render(truth, c, backend="numba").rgb.numpy() for c in rig]
    seeds = rng.choice(gaussians, gaussians // 3, replace=False)
    return {
        "images": images,
        "cameras": rig,
        "points": means[seeds] + rng.normal(0.0, 0.03, (len(seeds), 3)),
        "colors": rng.uniform(0.0, 1.0, (len(seeds), 3)),
    }


def small_params(**overrides) -> SplatTrainParams:
    """A schedule sized for 96x72 frames and a few hundred iterations."""
    values = {
        "iterations": 500,
        "max_width": 0,
        "max_gaussians": 3000,
        "sh_degree": 1,
        "sh_degree_interval": 250,
        "densify_from": 50,
        "densify_until": 400,
        "densify_interval": 50,
        "opacity_reset_interval": 0,
        "holdout_every": 4,
        "log_every": 50,
        "eval_every": 250,
    }
    return SplatTrainParams(**{**values, **overrides})


@pytest.fixture(scope="module")
def scene() -> dict:
    return make_scene()


def colmap_model(scene: dict, image_dir: Path):
    """The scene as a pycolmap Reconstruction (PINHOLE, true poses, the noisy seed points)
    with its frames written as PNGs."""
    pycolmap = pytest.importorskip("pycolmap")
    from PIL import Image

    model = pycolmap.Reconstruction()
    first = scene["cameras"][0]
    model.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="PINHOLE",
            width=first.width,
            height=first.height,
            params=[first.fx, first.fy, first.cx + 0.5, first.cy + 0.5],
            camera_id=1,
        )
    )
    image_dir.mkdir(parents=True, exist_ok=True)
    for i, (camera, image) in enumerate(zip(scene["cameras"], scene["images"], strict=True)):
        name = f"frame_{i:03d}.png"
        Image.fromarray(np.round(image * 255).astype(np.uint8)).save(image_dir / name)
        model.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
            pycolmap.Rigid3d(camera.camera_from_world[:3]),
        )
    for xyz, rgb in zip(scene["points"], scene["colors"], strict=True):
        model.add_point3D(xyz, pycolmap.Track(), np.round(rgb * 255).astype(np.uint8))
    return model
