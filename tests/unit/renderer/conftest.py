"""Factories shared by the renderer tests: small cameras and seeded random Gaussian sets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.renderer import Camera, GaussianSet
from services.renderer.random_scene import random_gaussians_in_view


def make_camera(width: int = 96, height: int = 72, *, eye=(0.3, -0.2, -0.4), fx: float = 80.0):
    """A camera at `eye` looking at (0, 0, 2) with image-down along -y (OpenCV-like)."""
    return Camera.look_at(
        eye, (0.0, 0.0, 2.0), up=(0.0, -1.0, 0.0), width=width, height=height, fx=fx
    )


def make_scene(
    camera: Camera, count: int = 300, *, seed: int = 0, dtype=torch.float32, **kwargs
) -> GaussianSet:
    return random_gaussians_in_view(
        camera, count, np.random.default_rng(seed), dtype=dtype, **kwargs
    )


@pytest.fixture
def camera() -> Camera:
    return make_camera()
