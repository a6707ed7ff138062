"""Factories for the object-capture tests: a box on a textured plane as points, and a ring of
cameras looking at it (meters; the plane is z = 0)."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.camera import look_at
from services.renderer import Camera


def make_ring_cameras(
    n: int = 12, distance: float = 1.0, elevation_deg: float = 35.0, size=(96, 72)
):
    """n cameras on a circle around the origin at `distance`, looking at (0, 0, 0.05)."""
    w, h = size
    cams = []
    for k in range(n):
        az = 2 * np.pi * k / n
        el = np.radians(elevation_deg)
        eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        pose = look_at(eye, (0.0, 0.0, 0.05))
        cams.append(Camera(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2, w, h, pose))
    return cams


def box_surface_points(size, rng: np.random.Generator, count: int, *, bottom: bool = False):
    """Points on the surface of a box of `size` resting on z = 0, centred in x/y."""
    sx, sy, sz = size
    pts = rng.uniform([-sx / 2, -sy / 2, 0], [sx / 2, sy / 2, sz], (count, 3))
    faces = rng.integers(0, 5 + bottom, count)
    pts[faces == 0, 0] = -sx / 2
    pts[faces == 1, 0] = sx / 2
    pts[faces == 2, 1] = -sy / 2
    pts[faces == 3, 1] = sy / 2
    pts[faces == 4, 2] = sz
    pts[faces == 5, 2] = 0.0
    return pts


@pytest.fixture
def make_scene_points():
    """(means (N, 3), opacity (N,), object index) of a plane, a box and distractors."""

    def make(seed: int = 0, box=(0.3, 0.12, 0.08), with_object: bool = True):
        rng = np.random.default_rng(seed)
        table = np.column_stack(
            [rng.uniform(-1.2, 1.2, 6000), rng.uniform(-1.2, 1.2, 6000), rng.normal(0, 0.001, 6000)]
        )
        wall = np.column_stack(
            [np.full(800, 1.8), rng.uniform(-1.5, 1.5, 800), rng.uniform(0.0, 1.5, 800)]
        )
        floater = np.array([[0.2, -0.25, 0.4]])
        parts = [table, wall, floater]
        obj = box_surface_points(box, rng, 3000) if with_object else np.zeros((0, 3))
        parts.append(obj)
        means = np.vstack(parts)
        opacity = np.full(len(means), 0.9)
        start = len(means) - len(obj)
        return means, opacity, np.arange(start, len(means))

    return make
